"""A short scripted motion in a batch that mixes scenes: the CPU-sized main job for now.

Every env reaches above its button, presses it and lifts again, so the run shows the batched
physics, the IK and the LED logic working in each scene.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from rftf_jax.envs import layouts, make_env, scripted


def run(scenes: str, num_envs: int, steps: int, impl: str | None, seed: int) -> dict:
    """Builds the env, runs `steps` control steps of a scripted button press in `num_envs` envs
    whose scenes cycle through `scenes`, and returns a summary dict."""
    scenes = layouts.parse_scenes(scenes)
    if num_envs < 1 or steps < 1:
        raise ValueError("--num-envs and --steps must be positive")
    t0 = time.perf_counter()
    env = make_env(scenes, impl=impl)
    ids = jnp.asarray([env.scene_id(scenes[i % len(scenes)]) for i in range(num_envs)], jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(seed), num_envs)
    reset = jax.jit(jax.vmap(env.reset))
    state = reset(keys, ids)
    cap = state.obs.layout[:, 6:9]
    yaw = state.target_euler[:, 2]
    press_at = max(1, steps // 3)

    def policy(state, t):
        depth = jnp.where((t >= press_at) & (t < 2 * press_at), 0.012 + 0.0115 - 0.018, 0.08)
        goal = cap + jnp.stack([jnp.zeros_like(depth), jnp.zeros_like(depth), depth])
        return jax.vmap(scripted.servo_action, in_axes=(0, 0, 0, None))(state, goal, yaw, -1.0)

    @jax.jit
    def step(state, t):
        return jax.vmap(env.step)(state, policy(state, t))

    state = step(state, jnp.int32(0))
    jax.block_until_ready(state)
    t_compile = time.perf_counter() - t0
    t1 = time.perf_counter()
    for t in range(1, steps):
        state = step(state, jnp.int32(t))
        if t % 10 == 0 or t == steps - 1:
            jax.block_until_ready(state)
            rate = t * num_envs / (time.perf_counter() - t1)
            eta = (steps - 1 - t) * num_envs / max(rate, 1e-9)
            print(f"\rstep {t + 1}/{steps}  {rate:8.1f} env-steps/s  eta {eta:5.1f} s", end="", flush=True)
    print()
    jax.block_until_ready(state)
    wall = time.perf_counter() - t1
    finite = all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(state) if x.dtype.kind == "f")
    per_scene = {}
    for s in scenes:
        mask = np.asarray(ids) == env.scene_id(s)
        per_scene[s] = {
            "envs": int(mask.sum()),
            "led_on": int(np.asarray(state.info.led)[mask].sum()),
            "block_height_min": float(np.asarray(state.info.block_pos)[mask][..., 2].min()),
        }
    return {
        "scenes": scenes,
        "num_envs": num_envs,
        "steps": steps,
        "impl": env.impl,
        "backend": jax.default_backend(),
        "physics_substeps": env.n_substeps,
        "compile_and_first_step_s": round(t_compile, 2),
        "steps_wall_s": round(wall, 2),
        "env_steps_per_s": round((steps - 1) * num_envs / max(wall, 1e-9), 1),
        "all_finite": finite,
        "per_scene": per_scene,
    }


def print_summary(summary: dict) -> None:
    print(
        f"{summary['num_envs']} envs of scenes {summary['scenes']} on {summary['backend']} "
        f"(MJX {summary['impl']}, {summary['physics_substeps']} substeps a control step)"
    )
    print(
        f"compile + first step {summary['compile_and_first_step_s']} s; "
        f"{summary['steps']} steps at {summary['env_steps_per_s']} env-steps/s; "
        f"all finite: {summary['all_finite']}"
    )
    print("| scene | envs | LED on after one press | lowest block z (m) |")
    print("|---|---|---|---|")
    for s, row in summary["per_scene"].items():
        print(f"| {s} | {row['envs']} | {row['led_on']} | {row['block_height_min']:.3f} |")


def write_json(summary: dict, path: str) -> None:
    from rftf_jax import checkpoint

    checkpoint.write_json(path, summary)
