"""Demonstrations: the scripted experts in batched episodes, written as a dataset (`train.py --stage demos`).

Each episode is one task from a random CALVIN initial state in which it applies, in a scene drawn from
the chosen subset, with a random training phrasing; it ends at success or after `horizon` steps.
Failed episodes are kept (marked) so expert success rates can be read off the dataset; the value and
behaviour-cloning samplers use successful episodes only.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from rftf_jax import data, rollout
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
    """

    scenes: str = "ABC"
    episodes: int = 64
    batch: int = 16
    horizon: int = 360
    seed: int = 0
    val_fraction: float = 0.1
    impl: str | None = None


def sample_setups(key: jax.Array, n: int, scene_ids: jax.Array):
    """n random (scene, initial state, applicable task, training phrasing): [n], [n, 8], [n], [n]."""
    k_scene, k_pair, k_phr = jax.random.split(key, 3)
    codes = jnp.asarray(symbolic.initial_state_codes())
    table = jnp.asarray(symbolic.initial_applicability_table())
    state_idx, task = symbolic.sample_task_pairs(k_pair, n, codes, table)
    scenes = jax.random.choice(k_scene, scene_ids, (n,))
    ids, counts = instructions.phrasing_index("train")
    phrasing = instructions.sample_phrasing_ids(k_phr, task, ids, counts)
    return scenes.astype(jnp.int32), codes[state_idx], task, phrasing


def generate(cfg: DemoConfig, out: str, expert_init, expert_act, overwrite: bool = False) -> dict:
    """Runs the experts and writes the dataset to `out`; returns a summary dict."""
    scenes = layouts.parse_scenes(cfg.scenes)
    if cfg.episodes < 1 or cfg.batch < 1:
        raise ValueError("episodes and batch must be positive")
    env = make_env(scenes, impl=cfg.impl)
    run = rollout.make_rollout(env, expert_init, expert_act, cfg.horizon)
    scene_ids = jnp.asarray([env.scene_id(s) for s in scenes], jnp.int32)
    key = jax.random.PRNGKey(cfg.seed)
    n_batches = -(-cfg.episodes // cfg.batch)
    t0 = time.perf_counter()
    written, successes, steps = 0, 0, 0
    config = dataclasses.asdict(cfg) | {"impl": env.impl}
    with data.DatasetWriter(out, val_fraction=cfg.val_fraction, split_seed=cfg.seed, config=config,
                            overwrite=overwrite) as writer:  # fmt: skip
        for b in range(n_batches):
            key, k_setup, k_run = jax.random.split(key, 3)
            sc, init, task, phrasing = sample_setups(k_setup, cfg.batch, scene_ids)
            eps, _ = run(k_run, sc, init, task, phrasing)
            eps = jax.tree.map(np.asarray, eps)
            keep = min(cfg.batch, cfg.episodes - written)
            sl = slice(0, keep)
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
                seed=np.full(keep, cfg.seed * 1_000_003 + b),
            )
            written += keep
            successes += int(eps.success[sl].sum())
            steps += int(eps.length[sl].sum())
            rate = written / (time.perf_counter() - t0)
            eta = (cfg.episodes - written) / max(rate, 1e-9)
            print(
                f"\rbatch {b + 1}/{n_batches}  {written} episodes  success {successes / written:.1%}  "
                f"{rate:.2f} episodes/s  eta {eta:.0f} s",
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
        "wall_s": round(time.perf_counter() - t0, 1),
        "impl": env.impl,
        "backend": jax.default_backend(),
    }
