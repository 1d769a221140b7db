"""CALVIN's long-horizon evaluation, every chain in its own env, all stepped together.

Each env holds one chain of 5 tasks, the subtask it is on, the state at which that subtask began and a
step counter. A subtask succeeds when its rule fires against that start state; the next instruction
then begins from the state reached. A subtask that has not succeeded after `max_steps` steps ends its
chain. The policy is the same (init, act) pair as in `rftf_jax.rollout`; its carry is re-initialised at
every new subtask. Instructions come from the evaluation phrasings only.

A chain starts from the reset state settled by `rollout.SETTLE_STEPS` resting steps, as demonstrations
and fine-tuning do; they are the first steps the chunks take (`ChainState.settling`), so the start
program holds no physics step and only the chunk program compiles one. A chunk (up to `max_steps`
steps, a `lax.while_loop`) stops once every chain has ended, so the steps that the settling pushes
past a chunk's end, and the rest of the chunk in which the last chain ends, cost nothing.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from rftf_jax import rollout
from rftf_jax.envs.playtable import EnvState, PlaytableEnv, SceneInfo, where_state
from rftf_jax.rollout import PolicyAct, PolicyInit
from rftf_jax.tasks import chains, instructions, rules, symbolic

CHAIN_LENGTH = chains.CHAIN_LENGTH
MAX_STEPS = 360

# params -> (init, act): builds the policy pair from parameters inside a trace.
PolicyFn = Callable[[Any], tuple[PolicyInit, PolicyAct]]


@struct.dataclass
class ChainState:
    """One env working through one chain.

    Attributes:
      env: the env state.
      policy: the policy's carry for the current subtask.
      tasks, phrasings: [5] int32, the chain's task ids and evaluation phrasing ids.
      index: [] int32, the current subtask (== completed while the chain runs).
      start_info: the SceneInfo at which the current subtask began.
      steps: [] int32, steps spent on the current subtask.
      done: [] bool, the chain has ended (a failure, or all `length` done).
      length: [] int32, subtasks in this chain (5 in CALVIN; 1 for single-task evaluation; 0 for
        padding, ended from the start).
      settling: [] int32, resting steps left before the first subtask begins; while > 0 a step
        rests (`rollout.settle`'s action) and counts for nothing.
      init_key: [2] the key the policy's carry is first initialised with, at the settled state.
    """

    env: EnvState
    policy: Any
    tasks: jax.Array
    phrasings: jax.Array
    index: jax.Array
    start_info: SceneInfo
    steps: jax.Array
    done: jax.Array
    length: jax.Array
    settling: jax.Array
    init_key: jax.Array


def advance(index, steps, done, succeeded, max_steps: int, chain_length: int = CHAIN_LENGTH):
    """The chain bookkeeping of one control step (pure, scalar or batched).

    Args:
      index: int32, current subtask; steps: int32, steps on it before this one; done: bool.
      succeeded: bool, the current subtask's rule fired after this step.
      max_steps: steps allowed per subtask; chain_length: subtasks in the chain (int, or int32 per
        chain).
    Returns:
      (index, steps, done, switched): switched is True where a new subtask begins.
    """
    live = ~done
    steps = jnp.where(live, steps + 1, steps)
    win = live & succeeded
    index = jnp.where(win, index + 1, index)
    switched = win & (index < chain_length)
    failed = live & ~succeeded & (steps >= max_steps)
    done = done | failed | (win & (index >= chain_length))
    steps = jnp.where(win, 0, steps)
    return index, steps, done, switched


def summarize(completed: np.ndarray, tasks: np.ndarray) -> dict:
    """L1..L5, Avg. Len. and per-task success from the completed counts [N] and chains [N, 5]."""
    completed = np.asarray(completed)
    tasks = np.asarray(tasks)
    levels = {f"L{k}": float((completed >= k).mean()) for k in range(1, CHAIN_LENGTH + 1)}
    attempts = np.zeros(symbolic.NUM_TASKS, int)
    wins = np.zeros(symbolic.NUM_TASKS, int)
    for i in range(CHAIN_LENGTH):
        tried = completed >= i
        np.add.at(attempts, tasks[tried, i], 1)
        np.add.at(wins, tasks[tried & (completed > i), i], 1)
    per_task = {
        symbolic.TASK_NAMES[t]: {"attempts": int(attempts[t]), "success": float(wins[t] / attempts[t])}
        for t in range(symbolic.NUM_TASKS)
        if attempts[t]
    }
    return {
        **levels,
        "avg_len": float(completed.mean()),
        "num_chains": int(completed.size),
        "per_task": per_task,
    }


def make_evaluator(env: PlaytableEnv, init: PolicyInit, act: PolicyAct, max_steps: int = MAX_STEPS):
    """A jitted (key, scene_ids [N], init_codes [N, 8], tasks [N, 5]) -> completed [N] int32 that runs
    every chain to its end: at most 5 * max_steps control steps, in chunks of `max_steps` so progress can
    be shown between compiled calls. The policy's parameters are compile-time constants here; to
    evaluate several checkpoints with one compilation use `make_chain_evaluator`."""
    run = make_chain_evaluator(env, lambda params: (init, act), max_steps)

    def run_chains(
        key, scene_ids, codes, tasks, progress: bool = False, lengths=None, phrasings=None,
        with_diverged: bool = False, with_state: bool = False,
    ):  # fmt: skip
        return run((), key, scene_ids, codes, tasks, progress, lengths, phrasings, with_diverged, with_state)

    return run_chains


@functools.partial(jax.jit, static_argnums=1)  # one program, not three eager splits
def chain_keys(key: jax.Array, n: int) -> tuple[jax.Array, jax.Array]:
    """(keys [n, 2], key): the per-chain keys (each chain's reset and phrasings) that an evaluator's
    `run` derives from one key, and the key it goes on to step with. Passing the keys of replicas of
    one seed's chains as `run`'s [N, 2] key reproduces that seed's evaluation inside a larger batch."""
    k0, key = jax.random.split(key)
    return jax.random.split(k0, n), key


def _chain_fns(env: PlaytableEnv, policy_fn: PolicyFn, max_steps: int):
    """(begin, step): the jitted batched start of N chains and one control step of all N (the key
    split into one per chain), shared by the evaluator's chunks and `make_chain_stepper`."""
    eval_ids, eval_counts = jax.device_put(instructions.phrasing_index("eval"))

    def start(params, key, scene_id, codes, tasks, length, phrasings):
        init, _ = policy_fn(params)
        k_reset, k_phr, k_init = jax.random.split(key, 3)
        # the chunk's settling steps recompute the contacts, so the start compiles no physics
        s0 = env.reset(k_reset, scene_id, codes, forward=rollout.SETTLE_STEPS == 0)
        sampled = instructions.sample_phrasing_ids(k_phr, tasks, eval_ids, eval_counts)
        phrasings = jnp.where(phrasings < 0, sampled, phrasings)
        # policy and start_info are placeholders until the settling steps end (`one_step`); settled
        # as in demonstrations and fine-tuning, because the rules that ask what a block touched at the
        # start (lift, push) cannot hold against the unsettled reset state (`rollout.settle`)
        return ChainState(
            env=s0,
            policy=init(k_init, tasks[0], s0),
            tasks=tasks,
            phrasings=phrasings,
            index=jnp.int32(0),
            start_info=s0.info,
            steps=jnp.int32(0),
            done=length <= 0,
            length=length,
            settling=jnp.int32(rollout.SETTLE_STEPS),
            init_key=k_init,
        )

    def one_step(params, c: ChainState, key) -> ChainState:
        init, act = policy_fn(params)
        k_act, k_init = jax.random.split(key)
        i = jnp.minimum(c.index, CHAIN_LENGTH - 1)
        task, phrasing = c.tasks[i], c.phrasings[i]
        action, pcarry = act(k_act, task, phrasing, c.env, c.policy)
        settling = c.settling > 0
        settled = c.settling == 1  # the state after this step is the first subtask's start
        nxt = env.step(c.env, rollout.settling_action(env, settling, action))
        nxt = nxt.replace(step=jnp.where(settled, jnp.zeros_like(nxt.step), nxt.step))
        ok = rules.success(task, c.start_info, nxt.info) & ~nxt.diverged
        index, steps, done, switched = advance(c.index, c.steps, c.done | settling, ok, max_steps, c.length)
        done = jnp.where(settling, c.done, done)
        live = ~c.done
        new_env = where_state(live, nxt, c.env)
        next_task = c.tasks[jnp.minimum(index, CHAIN_LENGTH - 1)]
        fresh = init(jnp.where(settled, c.init_key, k_init), next_task, nxt)
        begins = switched | settled
        where = rollout.tree_where
        policy = where(live, where(begins, fresh, where(settling, c.policy, pcarry)), c.policy)
        start_info = where(begins, nxt.info, c.start_info)
        return c.replace(
            env=new_env, policy=policy, index=index, start_info=start_info, steps=steps, done=done,
            settling=jnp.maximum(c.settling - 1, 0),
        )  # fmt: skip

    # One start program for every call: per-chain keys [N, 2] (one key is split outside), lengths and
    # phrasings always given; each variant compiled anew. keep_unused: a greedy policy's start reads
    # no parameters, and pruned ones would leave the outputs uncommitted beside committed (restored)
    # parameters, while chunk's outputs are committed: chunk's program, keyed on that, compiled twice.
    @functools.partial(jax.jit, keep_unused=True)
    def begin(params, keys, scene_ids, codes, tasks, lengths, phrasings):
        env.check_batch(scene_ids.shape[0])
        fn = jax.vmap(start, in_axes=(None, 0, 0, 0, 0, 0, 0))
        return fn(params, keys, scene_ids, codes, tasks, lengths, phrasings)

    def step(params, cs: ChainState, key) -> ChainState:
        keys = jax.random.split(key, cs.index.shape[0])
        return jax.vmap(one_step, in_axes=(None, 0, 0))(params, cs, keys)

    return begin, step


def make_chain_stepper(env: PlaytableEnv, policy_fn: PolicyFn, max_steps: int = MAX_STEPS):
    """The evaluator's parts, one control step per call, for tracing chains step by step (e.g.
    `bench/expert_trace.py`); the same functions as `make_chain_evaluator` runs in its chunks.

    Returns (begin, step):
      begin(params, keys [N, 2], scene_ids [N], init_codes [N, 8], tasks [N, 5], lengths [N],
        phrasings [N, 5]) -> ChainState [N] (the reset, as the evaluator starts);
      step(params, chain_state, key) -> ChainState [N], one control step of every chain (the first
        `rollout.SETTLE_STEPS` settle the reset).
    """
    begin, step = _chain_fns(env, policy_fn, max_steps)
    return begin, jax.jit(step)


def make_chain_evaluator(env: PlaytableEnv, policy_fn: PolicyFn, max_steps: int = MAX_STEPS):
    """Like `make_evaluator`, with the parameters as an argument: policy_fn(params) -> (init, act) is
    called inside the trace, so every checkpoint of one architecture shares one compilation.

    Returns run(params, key, scene_ids [N], init_codes [N, 8], tasks [N, 5], progress=False) ->
    completed [N] int32.
    """
    begin, step = _chain_fns(env, policy_fn, max_steps)

    @functools.partial(jax.jit, donate_argnums=1)
    def chunk(params, cs: ChainState, key) -> tuple[ChainState, jax.Array]:
        """Up to max_steps steps of every chain -> (ChainState [N], steps run [] int32). It stops
        once every chain has ended, so the chunk that the last chain ends in (and the one that only
        the settling steps spill into) costs only the steps it needs."""
        keys = jax.random.split(key, max_steps)

        def body(carry):
            t, c = carry
            return t + 1, step(params, c, keys[t])

        def going(carry):
            t, c = carry
            return (t < max_steps) & ~jnp.all(c.done)

        t, cs = jax.lax.while_loop(going, body, (jnp.int32(0), cs))
        return cs, t

    def run(
        params, key, scene_ids, codes, tasks, progress: bool = False, lengths=None, phrasings=None,
        with_diverged: bool = False, with_state: bool = False,
    ):  # fmt: skip
        """key: one PRNG key, or [N, 2] keys, one per chain, for its reset and phrasings (several
        seeds' replicas in one batch). lengths [N] (default 5) and phrasings [N, 5] (default: sampled
        evaluation phrasings; -1 entries are sampled too) let single-task evaluation and padding share
        the compilation. with_diverged: return (completed, diverged [N] bool), the chains whose
        physics went non-finite (they stop there, as at a failure; `EnvState.diverged`).
        with_state: return the final ChainState [N] instead (a chain that failed is frozen in the
        state it failed in, its policy carry included)."""
        key = jnp.asarray(key)
        if key.ndim == 2:  # per-chain keys as they are
            keys, key = key, jax.random.fold_in(key[0], 1)
        else:
            keys, key = chain_keys(key, scene_ids.shape[0])
        # defaults made on the host: an eager jnp.full compiles a program per shape
        if lengths is None:
            lengths = jax.device_put(np.full(scene_ids.shape, CHAIN_LENGTH, np.int32))
        if phrasings is None:
            phrasings = jax.device_put(np.full(tasks.shape, -1, np.int32))
        cs = begin(
            params,
            keys,
            scene_ids,
            codes,
            tasks,
            jnp.asarray(lengths, jnp.int32),
            jnp.asarray(phrasings, jnp.int32),
        )
        t0 = time.perf_counter()
        # one chunk of max_steps per subtask of the longest chain, and enough for the settling steps
        # host-side reductions: an eager jnp.max/sum/all would compile a program each
        chunks = int(np.asarray(cs.length).max()) + -(-rollout.SETTLE_STEPS // max_steps)
        ran = 0
        for _ in range(chunks):
            key, k = jax.random.split(key)
            cs, t = chunk(params, cs, k)
            ran += int(t)
            if progress:
                done = int(np.asarray(cs.done).sum())
                print(
                    f"\r  steps {ran}/{chunks * max_steps}  "
                    f"chains ended {done}/"
                    f"{cs.done.shape[0]}  {time.perf_counter() - t0:.0f} s",
                    end="",
                    flush=True,
                )
            if bool(np.asarray(cs.done).all()):
                break
        if progress:
            print()
        if with_state:
            return cs
        return (cs.index, cs.env.diverged) if with_diverged else cs.index

    return run


def task_setups(key: jax.Array, episodes_per_task: int, scene_ids, tasks=None, split: str = "eval"):
    """Single-task evaluation setups: `episodes_per_task` episodes of every task that applies in some
    CALVIN initial state (or of `tasks`), each from a random such state, in a random scene of
    `scene_ids`, with a random phrasing of `split`.

    Returns scene_ids [N], init_codes [N, 8], task_ids [N], phrasing_ids [N] (int32), N = tasks *
    episodes_per_task, grouped by task.
    """
    table = np.asarray(symbolic.initial_applicability_table())
    if tasks is None:
        tasks = [t for t in range(symbolic.NUM_TASKS) if table[:, t].any()]
    missing = [symbolic.TASK_NAMES[t] for t in tasks if not table[:, t].any()]
    if missing:
        raise ValueError(f"no CALVIN initial state admits {missing}")
    task_ids = np.repeat(np.asarray(tasks, np.int32), episodes_per_task)
    host = (symbolic.initial_state_codes(), table[:, task_ids].T, np.asarray(scene_ids, np.int32), task_ids)
    return _draw_task_setups(key, *jax.device_put(host), *jax.device_put(instructions.phrasing_index(split)))


@jax.jit
def _draw_task_setups(key, codes, applicable, scene_ids, task_ids, ids, counts):
    """`task_setups`' random draws as one program (eagerly, each jnp op compiles its own).

    applicable: bool [N, S], which initial states admit each episode's task.
    """
    k_state, k_scene, k_phr = jax.random.split(key, 3)
    # a uniform applicable state per episode: Gumbel-argmax over that task's applicable rows
    state_idx = jax.random.categorical(k_state, jnp.where(applicable, 0.0, -jnp.inf), axis=-1)
    scenes = jax.random.choice(k_scene, scene_ids, (task_ids.shape[0],))
    phrasing = instructions.sample_phrasing_ids(k_phr, task_ids, ids, counts)
    return scenes.astype(jnp.int32), codes[state_idx], task_ids, phrasing


def single_task_chains(scene_ids, codes, task_ids, phrasing_ids, pad_to: int | None = None):
    """Single-task episodes as chains of length 1, so `make_chain_evaluator`'s compilation serves them:
    completed >= 1 is success. Rows beyond the episodes (up to `pad_to`) are length-0 padding.

    Returns (scene_ids [P], codes [P, 8], tasks [P, 5], lengths [P], phrasings [P, 5]), P = pad_to or N.
    """
    n = int(task_ids.shape[0])
    p = n if pad_to is None else int(pad_to)
    if p < n:
        raise ValueError(f"pad_to {p} is smaller than the {n} episodes")
    pad = lambda x: jnp.concatenate([jnp.asarray(x), jnp.repeat(jnp.asarray(x)[:1], p - n, axis=0)])
    tasks = jnp.repeat(pad(task_ids)[:, None], CHAIN_LENGTH, axis=1).astype(jnp.int32)
    phrasings = jnp.repeat(pad(phrasing_ids)[:, None], CHAIN_LENGTH, axis=1).astype(jnp.int32)
    lengths = (jnp.arange(p) < n).astype(jnp.int32)
    return pad(scene_ids).astype(jnp.int32), pad(codes).astype(jnp.int32), tasks, lengths, phrasings


def summarize_tasks(success, task_ids) -> dict:
    """Per-task success rate and the mean over tasks from success [N] and task_ids [N]."""
    success, task_ids = np.asarray(success), np.asarray(task_ids)
    per_task = {symbolic.TASK_NAMES[t]: float(success[task_ids == t].mean()) for t in np.unique(task_ids)}
    return {
        "mean_task_success": float(np.mean(list(per_task.values()))),
        "episodes": int(success.size),
        "per_task": per_task,
    }


def single_task_success(run, params, key, setups, pad_to: int | None = None, progress: bool = False) -> dict:
    """Single-task evaluation: the episodes of `setups` (`task_setups`' four arrays) run as chains of
    length 1 by `run` (a `make_chain_evaluator`), padded to `pad_to` rows so that evaluations of other
    sizes share its compilation; `key` drives the resets and the policy.

    Returns `summarize_tasks`' dict plus "success" (N bools, in the setups' order) and "diverged" (the
    episodes whose physics went non-finite; each counts as a failure).
    """
    n = int(setups[2].shape[0])
    sc, codes, tasks, lengths, phr = single_task_chains(*setups, pad_to=pad_to)
    done, diverged = run(
        params, key, sc, codes, tasks, progress=progress, lengths=lengths, phrasings=phr, with_diverged=True
    )
    success = np.asarray(done)[:n] >= 1
    return summarize_tasks(success, setups[2]) | {
        "success": success.tolist(),
        "diverged": int(np.sum(np.asarray(diverged)[:n])),
    }


def eval_setups(num: int, scene: str):
    """CALVIN's first `num` evaluation chains in one scene: scene ids [N], init codes [N, 8], tasks [N, 5]."""
    codes, tasks = chains.eval_sequences_arrays(num)
    sid = PlaytableEnv.scene_id(scene)
    return jax.device_put((np.full(codes.shape[0], sid, np.int32), codes, tasks))
