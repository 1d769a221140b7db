"""Long-horizon CALVIN evaluation: `python eval.py --checkpoint <dir> --env D` (not implemented yet;
tracked in the issues). For now it prints the first evaluation chains so the protocol can be checked."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--show-chains", type=int, default=3, help="print the first N evaluation chains")
    parser.add_argument("--checkpoint", default=None)
    args = parser.parse_args(argv)
    if args.checkpoint is not None:
        parser.error("policy evaluation is not implemented yet (tracked in the issues)")
    from rftf_jax.tasks import chains

    for state, tasks in chains.eval_sequences(1000)[: args.show_chains]:
        print(state, "->", ", ".join(tasks))
    return 0


if __name__ == "__main__":
    sys.exit(main())
