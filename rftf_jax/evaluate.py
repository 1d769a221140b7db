"""CALVIN's long-horizon evaluation, every chain in its own env, all stepped together.

Each env holds one chain of 5 tasks, the subtask it is on, the state at which that subtask began and a
step counter. A subtask succeeds when its rule fires against that start state; the next instruction
then begins from the state reached. A subtask that has not succeeded after `max_steps` steps ends its
chain. The policy is the same (init, act) pair as in `rftf_jax.rollout`; its carry is re-initialised at
every new subtask. Instructions come from the evaluation phrasings only.
"""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from rftf_jax.envs.playtable import EnvState, PlaytableEnv, SceneInfo, where_state
from rftf_jax.rollout import PolicyAct, PolicyInit
from rftf_jax.tasks import chains, instructions, rules, symbolic

CHAIN_LENGTH = chains.CHAIN_LENGTH
MAX_STEPS = 360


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
      done: [] bool, the chain has ended (a failure, or all 5 done).
    """

    env: EnvState
    policy: Any
    tasks: jax.Array
    phrasings: jax.Array
    index: jax.Array
    start_info: SceneInfo
    steps: jax.Array
    done: jax.Array


def advance(index, steps, done, succeeded, max_steps: int, chain_length: int = CHAIN_LENGTH):
    """The chain bookkeeping of one control step (pure, scalar or batched).

    Args:
      index: int32, current subtask; steps: int32, steps on it before this one; done: bool.
      succeeded: bool, the current subtask's rule fired after this step.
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
    be shown between compiled calls."""
    eval_ids, eval_counts = (jnp.asarray(x) for x in instructions.phrasing_index("eval"))

    def start(key, scene_id, codes, tasks):
        k_reset, k_phr, k_init = jax.random.split(key, 3)
        s0 = env.reset(k_reset, scene_id, codes)
        phrasings = instructions.sample_phrasing_ids(k_phr, tasks, eval_ids, eval_counts)
        return ChainState(
            env=s0,
            policy=init(k_init, tasks[0], s0),
            tasks=tasks,
            phrasings=phrasings,
            index=jnp.int32(0),
            start_info=s0.info,
            steps=jnp.int32(0),
            done=jnp.bool_(False),
        )

    def one_step(c: ChainState, key) -> ChainState:
        k_act, k_init = jax.random.split(key)
        i = jnp.minimum(c.index, CHAIN_LENGTH - 1)
        task, phrasing = c.tasks[i], c.phrasings[i]
        action, pcarry = act(k_act, task, phrasing, c.env, c.policy)
        nxt = env.step(c.env, action)
        ok = rules.success(task, c.start_info, nxt.info)
        index, steps, done, switched = advance(c.index, c.steps, c.done, ok, max_steps)
        live = ~c.done
        new_env = where_state(live, nxt, c.env)
        next_task = c.tasks[jnp.minimum(index, CHAIN_LENGTH - 1)]
        fresh = init(k_init, next_task, nxt)
        policy = jax.tree.map(lambda f, p: jnp.where(switched, f, p), fresh, pcarry)
        policy = jax.tree.map(lambda p, old: jnp.where(live, p, old), policy, c.policy)
        start_info = jax.tree.map(lambda a, b: jnp.where(switched, a, b), nxt.info, c.start_info)
        return c.replace(
            env=new_env, policy=policy, index=index, start_info=start_info, steps=steps, done=done
        )

    @jax.jit
    def begin(key, scene_ids, codes, tasks):
        keys = jax.random.split(key, scene_ids.shape[0])
        return jax.vmap(start)(keys, scene_ids, codes, tasks)

    @jax.jit
    def chunk(cs: ChainState, key) -> ChainState:
        def body(c, k):
            keys = jax.random.split(k, c.index.shape[0])
            return jax.vmap(one_step)(c, keys), None

        cs, _ = jax.lax.scan(body, cs, jax.random.split(key, max_steps))
        return cs

    def run(key, scene_ids, codes, tasks, progress: bool = False):
        k0, key = jax.random.split(key)
        cs = begin(k0, scene_ids, codes, tasks)
        t0 = time.perf_counter()
        for n in range(CHAIN_LENGTH):
            key, k = jax.random.split(key)
            cs = chunk(cs, k)
            if progress:
                done = int(jnp.sum(cs.done))
                print(
                    f"\r  steps {(n + 1) * max_steps}/{CHAIN_LENGTH * max_steps}  chains ended {done}/"
                    f"{cs.done.shape[0]}  {time.perf_counter() - t0:.0f} s",
                    end="",
                    flush=True,
                )
            if bool(jnp.all(cs.done)):
                break
        if progress:
            print()
        return cs.index

    return run


def eval_setups(num: int, scene: str):
    """CALVIN's first `num` evaluation chains in one scene: scene ids [N], init codes [N, 8], tasks [N, 5]."""
    codes, tasks = chains.eval_sequences_arrays(num)
    sid = PlaytableEnv.scene_id(scene)
    return jnp.full(codes.shape[0], sid, jnp.int32), jnp.asarray(codes), jnp.asarray(tasks)
