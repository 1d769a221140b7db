"""BC steps per second with `chunk` steps per device call (`bc.train_bc(..., chunk=K)`), on a dataset
from the pipeline (e.g. results/paper/demos/ABC), the paper preset's BC config, same steps for each K:

    python bench/bc_chunk.py --data runs/paper/demos/ABC --chunks 1 20 --steps 600 --out bc_chunk.json

Each K trains fresh runs (checkpoint at the end only) in temporary directories: --warmup steps
twice (the first fills the compilation cache), then --steps; the steady rate is the steps between
the two last runs over the difference of their wall-clock, so start-up, compilation (now a cache
hit) and the final checkpoint cancel.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import benchlib  # noqa: F401  (puts the repo root on sys.path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="a demonstration dataset (e.g. results/paper/demos/ABC)")
    p.add_argument("--preset", default="paper", help="whose BC config (model, batch, layout mix)")
    p.add_argument("--chunks", type=int, nargs="+", default=[1, 20])
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--warmup", type=int, default=100, help="steps of the short run (compile + warm-up)")
    p.add_argument("--out", default=None, help="JSON file")
    args = p.parse_args(argv)
    if any(k < 1 for k in args.chunks) or args.warmup >= args.steps:
        p.error("chunks must be >= 1 and --warmup below --steps")

    from rftf_jax import bc, jaxcache, pipeline

    jaxcache.enable()
    base = pipeline.get_preset(args.preset).bc
    rows = []
    for k in args.chunks:
        walls = {}
        for n in (args.warmup, args.warmup, args.steps):  # the first: compile into the cache
            cfg = dataclasses.replace(base, steps=n, save_every=n)
            with tempfile.TemporaryDirectory() as tmp:
                t0 = time.perf_counter()
                info = bc.train_bc(cfg, args.data, Path(tmp) / "bc", progress=False, chunk=k)
                walls[n] = time.perf_counter() - t0
        rate = (args.steps - args.warmup) / (walls[args.steps] - walls[args.warmup])
        rows.append({"chunk": k, "steps": args.steps, "wall_s": round(walls[args.steps], 2),
                     "warmup_wall_s": round(walls[args.warmup], 2), "steady_steps_per_s": round(rate, 1),
                     "final_nll": info["metrics"]["nll"]})  # fmt: skip
        print(
            f"chunk {k}: {rate:.1f} steps/s steady, {walls[args.steps]:.1f} s for {args.steps} steps",
            flush=True,
        )
    out = {"meta": benchlib.meta(), "settings": vars(args) | {"bc": dataclasses.asdict(base)}, "rows": rows}
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
