"""The value model's learning rate: validation ordering accuracy per epoch for several learning rates on
one demonstration dataset, everything else as the preset's value stage (32 windows of 8 frames).

    python bench/value_sweep.py --data DATASET --lrs 1e-5,1e-4,3e-4,1e-3 --epochs 4 --steps-per-epoch 50 \
        --init BC_CHECKPOINT --out value_sweep.json

Each learning rate trains from the same start (the base policy's encoders and backbone with --init,
else a fresh policy) in its own directory under --work-dir, which is kept, so a rerun resumes it.
The accuracy is `value_train.evaluate_ordering` on the validation split: all frame pairs of each
successful episode, pooled. Writes JSON and prints one row per learning rate.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import benchlib  # puts the repo root on sys.path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="demonstration dataset directory")
    p.add_argument("--lrs", default="1e-5,1e-4,3e-4,1e-3", help="comma-separated learning rates")
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--steps-per-epoch", type=int, default=50)
    p.add_argument("--init", default=None, help="base policy (BC) checkpoint; default: a fresh policy")
    p.add_argument("--preset", default="paper", choices=("paper", "tiny"), help="model and window sizes")
    p.add_argument("--work-dir", default="runs/value_sweep", help="one checkpoint directory per lr")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    try:
        lrs = [float(x) for x in args.lrs.split(",")]
    except ValueError:
        p.error(f"--lrs must be comma-separated numbers, got {args.lrs!r}")

    from rftf_jax import bc, jaxcache, pipeline, value_train

    jaxcache.enable()
    cfg = pipeline.get_preset(args.preset).value
    init = None
    if args.init:
        init, mcfg = bc.load_policy(args.init)
        cfg = dataclasses.replace(cfg, model=mcfg)
    rows = {}
    for lr in lrs:
        run_cfg = dataclasses.replace(cfg, lr=lr, epochs=args.epochs, steps_per_epoch=args.steps_per_epoch)
        t0 = time.perf_counter()
        r = value_train.train_value(run_cfg, args.data, f"{args.work_dir}/lr{lr:g}", init_params=init)
        rows[f"{lr:g}"] = {
            "val_ordering_accuracy": [e["ordering_accuracy"] for e in r["epochs"]],
            "val_spearman": [e["spearman"] for e in r["epochs"]],
            "val_episodes": r["epochs"][-1]["episodes"] if r["epochs"] else 0,
            "wall_s": round(time.perf_counter() - t0, 1),
        }
        print(f"\nlr {lr:g}: " + " ".join(f"{a:.3f}" for a in rows[f"{lr:g}"]["val_ordering_accuracy"]))
    result = {
        "benchmark": "value_sweep",
        "meta": benchlib.meta(),
        "settings": {
            "data": args.data,
            "init": args.init,
            "preset": args.preset,
            "windows": cfg.windows,
            "window": cfg.window,
            "epochs": args.epochs,
            "steps_per_epoch": args.steps_per_epoch,
        },
        "lrs": rows,
    }
    if args.out:
        benchlib.write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
