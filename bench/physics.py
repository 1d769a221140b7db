"""Physics-only throughput: the batched MJX step of the playtable vs native MuJoCo on all CPU cores.

Same model, same batch, same controls: B envs (scenes cycling A, B, C, D in MJX; native uses the
scene-D MjModel, whose cost equals the others') start from `env.reset` states and hold their initial
joint targets plus fixed noise for `--steps` physics steps. MJX is timed after two warm-up calls
(a jitted scan can retrace once on weak types); native MuJoCo runs `mujoco.rollout` with one MjData
per thread. Writes JSON (device, versions, settings, results) and prints a markdown table.

    python bench/physics.py --batch 1024 4096 16384 --steps 100 --out docs/bench_physics.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import benchlib  # noqa: F401  (puts the repo root on sys.path)
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx, rollout

from rftf_jax.envs import EnvConfig, make_env, warp_available


def mjx_rollout_fn(env, steps: int):
    def one(scene_id, d):
        return mjx.step(env.model_for_scene(scene_id), d)

    @jax.jit
    def run(scene_ids, data):
        def body(d, _):
            return jax.vmap(one)(scene_ids, d), None

        data, _ = jax.lax.scan(body, data, None, length=steps)
        return data

    return run


def initial_states(env, batch: int, seed: int):
    keys = jax.random.split(jax.random.PRNGKey(seed), batch)
    ids = jnp.arange(batch, dtype=jnp.int32) % 4
    state = jax.jit(jax.vmap(env.reset))(keys, ids)
    noise = 0.05 * jax.random.normal(jax.random.PRNGKey(seed + 1), (batch, 7))
    ctrl = state.data.ctrl.at[:, :7].add(noise)
    return ids, state.data.replace(ctrl=ctrl)


def bench_mjx(impl: str, batch: int, steps: int, reps: int, seed: int, caps: bool = True) -> dict:
    env = make_env("ABCD", impl=impl, config=EnvConfig(contact_caps=caps), batch=batch)
    ids, data = initial_states(env, batch, seed)
    run = mjx_rollout_fn(env, steps)
    t0 = time.perf_counter()
    out = jax.block_until_ready(run(ids, data))
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(run(ids, out))
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = jax.block_until_ready(run(ids, out))
        times.append(time.perf_counter() - t0)
    finite = bool(jnp.all(jnp.isfinite(out.qpos)))
    best = min(times)
    return {
        "what": f"mjx-{impl}" + ("" if caps else "-nocaps"),
        "batch": batch,
        "steps": steps,
        "compile_and_first_call_s": round(compile_s, 2),
        "best_s": round(best, 4),
        "steps_per_s": round(batch * steps / best),
        "finite": finite,
    }


def native_states(m: mujoco.MjModel, data, spec: int) -> np.ndarray:
    """[B, mj_stateSize(m, spec)]: the batched mjx.Data's qpos, qvel, mocap_pos and ctrl as native
    MuJoCo states of `spec` (ctrl is kept only where `spec` holds it, e.g. mjSTATE_INTEGRATION)."""
    d = mujoco.MjData(m)
    fields = ("qpos", "qvel", "mocap_pos", "ctrl")
    arrays = [np.asarray(getattr(data, f), np.float64) for f in fields]
    out = np.empty((arrays[0].shape[0], mujoco.mj_stateSize(m, spec)))
    for i in range(len(out)):
        for f, a in zip(fields, arrays, strict=True):
            getattr(d, f)[:] = a[i]
        mujoco.mj_getState(m, d, out[i], spec)
    return out


def bench_native(batch: int, steps: int, reps: int, seed: int, nthread: int) -> dict:
    env = make_env("D", impl="jax")
    ids, data = initial_states(env, batch, seed)
    m = env.mj_model_for("D")
    state0 = native_states(m, data, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    control = np.repeat(np.asarray(data.ctrl, np.float64)[:, None], steps, axis=1)
    datas = [mujoco.MjData(m) for _ in range(nthread)]
    times = []
    with rollout.Rollout(nthread=nthread) as r:
        r.rollout(m, datas, state0, control)  # warm-up
        for _ in range(reps):
            t0 = time.perf_counter()
            final, _ = r.rollout(m, datas, state0, control)
            times.append(time.perf_counter() - t0)
    best = min(times)
    return {
        "what": f"native-mujoco-{nthread}-threads",
        "batch": batch,
        "steps": steps,
        "best_s": round(best, 4),
        "steps_per_s": round(batch * steps / best),
        "finite": bool(np.isfinite(final).all()),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, nargs="+", default=[64])
    p.add_argument("--steps", type=int, default=100, help="physics steps per timed call")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--impl", nargs="+", default=None, help="MJX implementations (default: all available)")
    p.add_argument("--threads", type=int, default=os.cpu_count(), help="native MuJoCo threads")
    p.add_argument("--no-native", action="store_true")
    p.add_argument("--compare-caps", action="store_true", help="also time the JAX impl without contact caps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    impls = args.impl or (["jax", "warp"] if warp_available() else ["jax"])
    rows = []
    for batch in args.batch:
        for impl in impls:
            rows.append(bench_mjx(impl, batch, args.steps, args.reps, args.seed))
            print(json.dumps(rows[-1]), flush=True)
            if impl == "jax" and args.compare_caps:
                rows.append(bench_mjx(impl, batch, args.steps, args.reps, args.seed, caps=False))
                print(json.dumps(rows[-1]), flush=True)
        if not args.no_native:
            rows.append(bench_native(batch, args.steps, args.reps, args.seed, args.threads))
            print(json.dumps(rows[-1]), flush=True)
    result = {
        "benchmark": "physics",
        "device": str(jax.devices()[0].device_kind),
        "backend": jax.default_backend(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "versions": {
            "jax": jax.__version__,
            "mujoco": mujoco.__version__,
            "python": platform.python_version(),
        },
        "timestep": float(make_env("A", impl="jax").mj_model.opt.timestep),
        "rows": rows,
    }
    print("\n| what | batch | physics steps/s | best call (s) |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['what']} | {r['batch']} | {r['steps_per_s']:,} | {r['best_s']} |")
    if args.out:
        benchlib.write_json(args.out, result)


if __name__ == "__main__":
    main()
