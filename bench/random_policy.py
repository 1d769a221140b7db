"""Writes a behaviour-cloning checkpoint of a randomly initialised policy, so that a benchmark can
start from a checkpoint as eval.py does (`bc.load_policy`: no model init compiled or run) rather than
initialise parameters in the timed process (on a GPU, the init program's compile is part of the
start-up otherwise).

    python bench/random_policy.py --out /tmp/random_policy [--tiny] [--seed 0]
    python bench/eval_chains.py --checkpoint /tmp/random_policy ...
"""

from __future__ import annotations

import argparse
import time

import benchlib  # noqa: F401  (puts the repo root on sys.path)
import jax

from rftf_jax import bc, checkpoint, models


def main(argv=None) -> str:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="checkpoint folder (created; must not hold one)")
    p.add_argument("--tiny", action="store_true", help="the tiny model instead of the paper's")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if checkpoint.latest_step(args.out) is not None:
        raise SystemExit(f"{args.out} already holds a checkpoint")
    t0 = time.perf_counter()
    mcfg = models.ModelConfig.tiny() if args.tiny else models.ModelConfig()
    cfg = bc.BCConfig(model=mcfg, steps=0, seed=args.seed)
    state = bc.initial_state(cfg, jax.random.PRNGKey(args.seed))
    checkpoint.save(args.out, 0, state, bc.run_config(cfg, "random-init (bench/random_policy.py)"))
    size = "tiny" if args.tiny else "paper"
    print(f"random {size} policy -> {args.out} in {time.perf_counter() - t0:.1f} s")
    return args.out


if __name__ == "__main__":
    main()
