"""Does the env rollout repeat bit for bit? The same compiled rollout (uniform random actions, the
fine-tuning iteration's reset and settling, IK, substeps, rules) called --calls times on the same inputs
in one process, each call's states compared with the first call's.

    python bench/determinism.py --num-envs 4096 --horizon 100 --out det.json
    XLA_FLAGS=--xla_gpu_deterministic_ops=true python bench/determinism.py ... --out det_flag.json
    python bench/determinism.py --tiny --num-envs 2 --horizon 3 --out /tmp/d.json          # CPU check

Why: the `paper` preset's rebuilds on GPUs gave a different base every time (26.3-35.9% in D) from the
same config, while the CPU repeats the tiny pipeline exactly. Within one process the program and the
inputs are fixed, so any difference is the device's order of floating-point operations (atomics in
scatter-adds, autotuned kernels), the first suspect. Writes JSON: per call the rate and, against the
first call, whether every array is equal, the largest absolute difference in robot_obs / scene_obs, and
the share of envs whose episode differs anywhere, and a digest of the first call's arrays so that
processes (a second run, another flag) can be compared; XLA_FLAGS are recorded in `meta`.
"""

from __future__ import annotations

import argparse
import sys
import time

import benchlib  # puts the repo root on sys.path

# what a call's episodes are compared and digested by
FIELDS = ("robot_obs", "scene_obs", "length", "success")


def compare(a, b) -> dict:
    """Episodes a, b (rollout.Episode, leading axis envs) -> how far b is from a."""
    import numpy as np

    out = {"identical": True, "envs_differing": 0}
    differs = None
    for name in FIELDS:
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        same = x == y
        if not same.all():
            out["identical"] = False
        env_differs = ~same.reshape(same.shape[0], -1).all(axis=1)
        differs = env_differs if differs is None else differs | env_differs
        if x.dtype.kind == "f":
            out[f"max_abs_diff_{name}"] = float(np.abs(x.astype(np.float64) - y).max())
    out["envs_differing"] = int(differs.sum())
    out["envs"] = int(differs.shape[0])
    return out


def digest(eps) -> str:
    """sha256 of an episode batch's observations, lengths and successes (to compare processes)."""
    import hashlib

    import numpy as np

    h = hashlib.sha256()
    for name in FIELDS:
        h.update(np.ascontiguousarray(np.asarray(getattr(eps, name))).tobytes())
    return h.hexdigest()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-envs", type=int, default=4096)
    p.add_argument("--horizon", type=int, default=100)
    p.add_argument("--calls", type=int, default=3)
    p.add_argument("--scenes", default="ABCD")
    p.add_argument("--impl", default=None, choices=("jax", "warp"))
    p.add_argument("--tiny", action="store_true", help="the tiny model (only its sizes enter here)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    benchlib.add_solver_args(p)
    args = p.parse_args(argv)
    if args.calls < 2:
        p.error("--calls must be at least 2 (the first is the reference)")

    import jax
    import pipeline

    from rftf_jax import rollout

    ctx = pipeline.make_ctx(
        args.scenes,
        impl=args.impl,
        tiny=args.tiny,
        seed=args.seed,
        batch=args.num_envs,
        env_overrides=benchlib.solver_overrides(args),
    )
    env = ctx.env
    setups = pipeline.episode_setups(ctx, args.num_envs, jax.random.PRNGKey(args.seed + 1))
    init, act = pipeline.random_policy(env.action_size)

    @jax.jit
    def run(key, scenes, codes, tasks, phrasings):
        eps, _ = rollout.rollout(env, init, act, key, scenes, codes, tasks, phrasings, args.horizon)
        return eps

    key = jax.random.PRNGKey(args.seed + 7)
    t0 = time.perf_counter()
    compiled = run.lower(key, *setups).compile()
    compile_s = time.perf_counter() - t0
    calls, first = [], None
    for i in range(args.calls):
        t0 = time.perf_counter()
        eps = jax.block_until_ready(compiled(key, *setups))
        row = {"call": i, "s": round(time.perf_counter() - t0, 3)}
        row["env_steps_per_s"] = round(int(eps.length.sum()) / row["s"], 1)
        if first is None:
            first = jax.device_get(eps)
            row["digest"] = digest(first)
        else:
            row.update(compare(first, jax.device_get(eps)))
        calls.append(row)
        print(row, file=sys.stderr, flush=True)
    repeats = all(c.get("identical", True) for c in calls)
    result = {
        "benchmark": "determinism",
        "meta": benchlib.meta(),
        "settings": {**pipeline.settings_of(ctx), "num_envs": args.num_envs, "horizon": args.horizon},
        "compile_s": round(compile_s, 3),
        "calls": calls,
        "repeats_bit_for_bit": repeats,
        "digest": calls[0]["digest"],
        "best_env_steps_per_s": max(c["env_steps_per_s"] for c in calls),
    }
    size = f"{args.calls} calls of {args.num_envs} x {args.horizon}"
    print(f"repeats bit for bit: {repeats} ({size})", flush=True)
    if args.out:
        benchlib.write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
