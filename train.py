"""rftf-jax command line: `python train.py --stage <stage> [--env ABC] ...`.

Stages land one by one (see the issues); what exists now:
  scenes  build the four scenes, run a short scripted motion in a batch that mixes them, print a summary.
"""

from __future__ import annotations

import argparse
import sys

STAGES = ("scenes",)
PLANNED = ("demos", "bc", "value", "ppo", "all")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--stage", default="scenes", help=f"one of {', '.join(STAGES)}")
    parser.add_argument("--env", default="ABCD", help="scene subset of ABCD (default: all four)")
    parser.add_argument("--num-envs", type=int, default=8, help="envs in the batch (default: 8)")
    parser.add_argument("--steps", type=int, default=60, help="control steps (default: 60)")
    parser.add_argument("--impl", default=None, choices=("jax", "warp"), help="MJX implementation")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="write the summary as JSON here")
    args = parser.parse_args(argv)
    if args.stage in PLANNED:
        parser.error(f"stage {args.stage!r} is not implemented yet (tracked in the issues)")
    if args.stage not in STAGES:
        parser.error(f"unknown stage {args.stage!r}; choose one of {', '.join(STAGES)}")

    from rftf_jax.envs import demo

    try:
        summary = demo.run(args.env, args.num_envs, args.steps, args.impl, args.seed)
    except ValueError as err:
        parser.error(str(err))
    demo.print_summary(summary)
    if args.out:
        demo.write_json(summary, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
