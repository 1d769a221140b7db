"""Demonstrations: the scripted experts in batched episodes, written as a dataset (`train.py --stage demos`).

Each episode is one task from a random CALVIN initial state, in a scene drawn from the chosen subset,
with a random training phrasing; it ends at success or after `horizon` steps. Failed episodes are kept
(marked) so expert success rates can be read off the dataset; the value and behaviour-cloning samplers
use successful episodes only.

Seven tasks apply in no CALVIN initial state: place_in_slider, place_in_drawer, stack_block (they need
a held block), unstack_block (a stack) and lift_{red,blue,pink}_block_drawer (a block in the drawer).
In CALVIN's evaluation chains they follow other tasks, so their demonstrations do the same: the expert
first runs an unrecorded *prefix* chain from the initial state (`chain_for`), and the recorded episode
(and the success rule's start state) begins at the step the prefix's last rule holds, as the next
instruction of an evaluation chain would (`rollout.episode` with `prefix_task_ids`):

  place_in_slider, place_in_drawer, stack_block:  lift_X_block_table  -> task   (X held at the start)
  unstack_block:                                  lift_X_block_table, stack_block -> unstack_block
  lift_X_block_drawer:                            lift_X_block_table, place_in_drawer -> lift_X_block_drawer

`chain_tables()` finds, with the symbolic state (`symbolic.apply_task`), every (initial state, task,
block X) for which the whole chain applies; `sample_setups` draws uniformly among all (initial state,
task) pairs, those applicable at reset and those reachable by a chain alike (so a chained task gets the
share its number of start states gives it: 192 pairs for place_in_slider, 96 for place_in_drawer,
stack_block and unstack_block, 48 for each lift from the drawer, 96 for most reset tasks), and picks X
uniformly among the blocks that work.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from rftf_jax import data, experts, rollout
from rftf_jax.envs import layouts, make_env
from rftf_jax.tasks import instructions, symbolic


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """Settings of `generate`.

    Attributes:
      scenes: subset of "ABCD".
      episodes: how many episodes to write.
      batch: envs per compiled rollout.
      horizon: step limit of an episode (CALVIN: 360).
      seed: PRNG seed.
      val_fraction: share of episodes (per task) in the validation split.
      impl: MJX implementation (None: the machine's default).
      settle_steps: resting steps after each reset before the episode (and the rules' start state)
        begins: the reset state has no block contacts yet (`rollout.settle`).
      chains: also demonstrate the seven tasks that need a prefix chain (module docstring).
      tasks: only these task names (None: every task); setups stay uniform among their pairs.
      start_steps: scan steps allowed for the prefix chains of one and of two tasks: batches that
        hold chained episodes run horizon + these steps. An episode whose prefix is not done by the
        end of the scan is dropped (counted in the summary's `prefix_failed`); one whose prefix took
        more than these steps keeps fewer than `horizon` steps for its task.
      single_program: run every batch with the rollout of the longest prefix class in the dataset:
        one compilation instead of one per class, for the extra start steps in batches without
        chains. On a GPU compiling dominates (H200: ~110 s a program against ~6 s of extra steps a
        batch of 1024); on a CPU the steps do.
      expert: the scripted expert's options (`experts.ExpertConfig`) when `generate` runs it (its
        default, no expert functions given). Action noise and goal jitter make demonstrations that
        leave the expert's clean path and come back (the recorded action is the one executed), what
        behaviour cloning needs to recover from its own errors (docs/results.md).
      exec_noise: std of the execution noise (`rollout.perturb`, DART): the env executes the
        expert's action plus noise and the dataset records the clean action, so the labels stay
        noise-free while the states leave the clean path. Works with any expert.
    """

    scenes: str = "ABC"
    episodes: int = 64
    batch: int = 16
    horizon: int = 360
    seed: int = 0
    val_fraction: float = 0.1
    impl: str | None = None
    settle_steps: int = rollout.SETTLE_STEPS
    chains: bool = True
    start_steps: tuple[int, int] = (150, 250)
    tasks: tuple[str, ...] | None = None
    single_program: bool = False
    expert: experts.ExpertConfig = experts.ExpertConfig()
    exec_noise: float = 0.0


PREFIX_LEN = 2  # the longest prefix chain
HELD_START = ("place_in_slider", "place_in_drawer", "stack_block")
COLORS = ("red", "blue", "pink")


def chain_for(task: str, block: str) -> tuple[str, ...] | None:
    """The prefix chain that demonstrates `task` with block `block` ("red", "blue", "pink") lifted
    first; () for the tasks that need none (those an initial state admits); None where that block
    cannot be the one (a lift from the drawer of another block)."""
    lift = f"lift_{block}_block_table"
    if task in HELD_START:
        return (lift,)
    if task == "unstack_block":
        return (lift, "stack_block")
    if task.startswith("lift_") and task.endswith("_drawer"):
        return (lift, "place_in_drawer") if f"_{block}_" in task else None
    return ()


@functools.lru_cache(maxsize=1)
def chain_tables() -> tuple[np.ndarray, np.ndarray]:
    """Which (initial state, task) pairs demos sample, and with which prefix.

    Returns:
      table: bool [192, 34], the task applies at reset or after a prefix chain (`chain_for`) that
        applies step by step from that initial state.
      prefix: int32 [192, 34, 3, PREFIX_LEN], per block X (red, blue, pink) the prefix task ids,
        left-padded with -1; all -1 for a reset task (as option X = 0 only); all -2 where that
        option is not usable.
    Read-only arrays.
    """
    states = symbolic.initial_states()
    reset_table = symbolic.initial_applicability_table()
    table = np.array(reset_table)
    prefix = np.full(table.shape + (len(COLORS), PREFIX_LEN), -2, np.int32)
    prefix[reset_table, 0] = -1  # a reset task: no prefix (option X = 0 only)
    for t, task in enumerate(symbolic.TASK_NAMES):
        if reset_table[:, t].any():
            continue
        for x, color in enumerate(COLORS):
            chain = chain_for(task, color)
            if not chain:
                continue
            ids = [-1] * (PREFIX_LEN - len(chain)) + [symbolic.TASK_IDS[c] for c in chain]
            for i, state in enumerate(states):
                for c in chain:
                    if not symbolic.applicable(state, c):
                        break
                    state = symbolic.apply_task(state, c)
                else:
                    if symbolic.applicable(state, task):
                        prefix[i, t, x] = ids
        table[:, t] = (prefix[:, t, :, 0] > -2).any(axis=1)
    for a in (table, prefix):
        a.setflags(write=False)
    return table, prefix


def setup_tables(chains: bool) -> tuple[np.ndarray, np.ndarray]:
    """The (initial state, task) pairs setups are drawn from: `chain_tables()`, or with `chains=False`
    those that apply at reset (`symbolic.initial_applicability_table()`) with no prefix options (one
    option of all -1, the others marked unusable with -2)."""
    if chains:
        return chain_tables()
    table = np.asarray(symbolic.initial_applicability_table())
    prefix = np.full(table.shape + (len(COLORS), PREFIX_LEN), -1, np.int32)
    prefix[:, :, 1:] = -2
    return table, prefix


def sample_setups(key: jax.Array, n: int, scene_ids: jax.Array, chains: bool = True, task_mask=None):
    """n random setups: scene [n], initial state codes [n, 8], task [n], training phrasing [n] and
    prefix task ids [n, PREFIX_LEN] (left-padded with -1; all -1 for a task that applies at reset).
    task_mask: optional [num_tasks] bool, the tasks to draw from (None: all).

    (initial state, task) pairs are uniform among those of `chain_tables()` (with `chains=False`:
    among those that apply at reset, as `symbolic.initial_applicability_table()`).
    """
    k_scene, k_pair, k_phr, k_x = jax.random.split(key, 4)
    codes = jnp.asarray(symbolic.initial_state_codes())
    table, prefix = (jnp.asarray(a) for a in setup_tables(chains))
    if task_mask is not None:
        table = table & jnp.asarray(task_mask, bool)[None, :]
    state_idx, task = symbolic.sample_task_pairs(k_pair, n, codes, table)
    options = prefix[state_idx, task]  # [n, 3, PREFIX_LEN]
    usable = options[:, :, 0] > -2
    x = jax.random.categorical(k_x, jnp.where(usable, 0.0, -jnp.inf), axis=-1)
    pre = jnp.take_along_axis(options, x[:, None, None], axis=1)[:, 0]
    scenes = jax.random.choice(k_scene, scene_ids, (n,))
    ids, counts = instructions.phrasing_index("train")
    phrasing = instructions.sample_phrasing_ids(k_phr, task, ids, counts)
    return scenes.astype(jnp.int32), codes[state_idx], task, phrasing, pre.astype(jnp.int32)


task_mask = symbolic.task_mask  # DemoConfig.tasks -> [num_tasks] bool (None stays None)


def prefix_class(prefix: np.ndarray) -> np.ndarray:
    """[n] the number of real prefix tasks of each setup (0, 1 or 2)."""
    return (np.asarray(prefix) >= 0).sum(axis=-1)


class DemoRunner:
    """Compiled batched expert rollouts for demonstrations: one compilation per prefix class (no
    prefix; a prefix of one task; of two), each made on first use.

    `runner(key, scene_ids, init_codes, task_ids, phrasing_ids, prefix_task_ids)` -> Episodes (numpy)
    runs a batch with the class its longest prefix needs (`cfg.start_steps`).
    """

    def __init__(
        self,
        env,
        expert_init,
        expert_act,
        horizon: int,
        start_steps=(150, 250),
        settle_steps=rollout.SETTLE_STEPS,
        exec_noise: float = 0.0,
    ):
        self.env, self.init, self.act, self.horizon = env, expert_init, expert_act, horizon
        self.start_steps = tuple(start_steps)
        self.settle_steps = settle_steps
        self.exec_noise = exec_noise
        self._fns = {}

    def fn(self, cls: int):
        if cls not in self._fns:
            steps = 0 if cls == 0 else self.start_steps[cls - 1]
            self._fns[cls] = rollout.make_rollout(
                self.env, self.init, self.act, self.horizon, steps, self.settle_steps, self.exec_noise
            )
        return self._fns[cls]

    def __call__(self, key, scene_ids, init_codes, task_ids, phrasing_ids, prefix_task_ids, cls=None):
        """`cls`: the program to run (at least the batch's longest prefix class; None: that class)."""
        need = int(prefix_class(prefix_task_ids).max())
        cls = need if cls is None else cls
        if cls < need:
            raise ValueError(f"prefix class {cls} cannot run a batch that needs {need}")
        args = (key, scene_ids, init_codes, task_ids, phrasing_ids)
        eps, _ = self.fn(cls)(*args) if cls == 0 else self.fn(cls)(*args, jnp.asarray(prefix_task_ids))
        return jax.tree.map(np.asarray, eps)


@functools.lru_cache(maxsize=4)
def _runner(env, expert_init, expert_act, horizon, start_steps, settle_steps, exec_noise) -> DemoRunner:
    # Shared between datasets made with one env in one process (the pipeline's ABC and D): each
    # DemoRunner compiles its own rollouts, and MJX Warp programs miss the persistent cache.
    return DemoRunner(env, expert_init, expert_act, horizon, start_steps, settle_steps, exec_noise)


def generate(
    cfg: DemoConfig, out: str, expert_init=None, expert_act=None, overwrite: bool = False, env=None
) -> dict:
    """Runs the experts and writes the dataset to `out`; returns a summary dict.

    `expert_init` / `expert_act` (policy interface, `experts.as_policy`) default to the scripted
    expert with `cfg.expert`; other experts may be given (then `cfg.expert` must stay the default).

    `env` (optional) is an existing environment whose scenes include `cfg.scenes`: scenes are data
    to it, so one env (and one compilation per batch shape) can serve several datasets.

    All `cfg.episodes` setups are drawn first and sorted by prefix class, so that batches without
    prefix chains (most) run the plain `horizon`-step rollout and only the others pay for the prefix
    steps. Episodes whose prefix chain never completed are not written (`prefix_failed`), nor are
    those whose simulation went non-finite (`diverged`, `EnvState.diverged`).
    """
    scenes = layouts.parse_scenes(cfg.scenes)
    if cfg.episodes < 1 or cfg.batch < 1:
        raise ValueError("episodes and batch must be positive")
    mask = task_mask(cfg.tasks)
    if mask is not None:
        if not setup_tables(cfg.chains)[0][:, mask].any():
            raise ValueError(f"no setup admits the tasks {cfg.tasks} (chains={cfg.chains})")
    if expert_init is None and expert_act is None:
        expert_init, expert_act = experts.as_policy(cfg.expert)
    elif expert_init is None or expert_act is None:
        raise ValueError("give both expert_init and expert_act, or neither (the scripted expert)")
    elif cfg.expert != experts.ExpertConfig():
        raise ValueError("cfg.expert configures the scripted expert, not the expert functions given")
    if env is None:
        env = make_env(scenes, impl=cfg.impl)
    elif not set(scenes) <= set(env.scenes):
        raise ValueError(f"the env holds scenes {env.scenes}, not all of {scenes}")
    runner = _runner(
        env, expert_init, expert_act, cfg.horizon, tuple(cfg.start_steps), cfg.settle_steps, cfg.exec_noise
    )
    scene_ids = jnp.asarray([env.scene_id(s) for s in scenes], jnp.int32)
    key, k_setup = jax.random.split(jax.random.PRNGKey(cfg.seed))
    setups = jax.tree.map(
        np.asarray,
        jax.jit(sample_setups, static_argnums=(1, 3))(k_setup, cfg.episodes, scene_ids, cfg.chains, mask),
    )
    classes = prefix_class(setups[4])
    order = np.argsort(classes, kind="stable")
    cls = int(classes.max()) if cfg.single_program else None
    setups = [a[order] for a in setups]
    n_batches = -(-cfg.episodes // cfg.batch)
    t0 = time.perf_counter()
    done, written, successes, steps, prefix_failed = 0, 0, 0, 0, 0
    diverged_tasks = collections.Counter()  # task name -> episodes dropped as diverged
    config = dataclasses.asdict(cfg) | {"impl": env.impl}
    with data.DatasetWriter(out, val_fraction=cfg.val_fraction, split_seed=cfg.seed, config=config,
                            overwrite=overwrite) as writer:  # fmt: skip
        for b in range(n_batches):
            key, k_run = jax.random.split(key)
            rows = np.arange(b * cfg.batch, (b + 1) * cfg.batch)
            keep = int(np.sum(rows < cfg.episodes))
            rows = np.minimum(rows, cfg.episodes - 1)  # the last batch is padded with repeats
            eps = runner(k_run, *(a[rows] for a in setups), cls=cls)
            started = eps.start_step[:keep] >= 0
            stable = ~eps.diverged[:keep]
            sl = np.flatnonzero(started & stable)
            prefix_failed += int(np.sum(~started))
            diverged_tasks.update(symbolic.TASK_NAMES[t] for t in eps.task_id[:keep][started & ~stable])
            if sl.size:
                writer.add_batch(
                    robot_obs=eps.robot_obs[sl],
                    scene_obs=eps.scene_obs[sl],
                    layout=eps.layout[sl],
                    actions=eps.actions[sl],
                    valid=eps.valid[sl],
                    scene=eps.scene_id[sl],
                    task=eps.task_id[sl],
                    phrasing=eps.phrasing_id[sl],
                    success=eps.success[sl],
                    seed=np.full(sl.size, cfg.seed * 1_000_003 + b),
                )
            done += keep
            written += sl.size
            successes += int(eps.success[sl].sum())
            steps += int(eps.length[sl].sum())
            rate = done / (time.perf_counter() - t0)
            eta = (cfg.episodes - done) / max(rate, 1e-9)
            rate_ok = successes / max(written, 1)
            print(
                f"\rbatch {b + 1}/{n_batches}  {written} episodes  success {rate_ok:.1%}  "
                f"prefix failed {prefix_failed}  diverged {diverged_tasks.total()}  {rate:.2f} episodes/s  "
                f"eta {eta:.0f} s",
                end="",
                flush=True,
            )
    print()
    ds = data.Dataset.open(out)
    return {
        "path": str(out),
        "episodes": ds.num_episodes,
        "steps": ds.num_steps,
        "bytes": ds.nbytes,
        "expert_success": successes / max(written, 1),
        "prefix_failed": prefix_failed,
        "diverged": diverged_tasks.total(),
        "diverged_tasks": dict(diverged_tasks),
        "wall_s": round(time.perf_counter() - t0, 1),
        "impl": env.impl,
        "backend": jax.default_backend(),
    }
