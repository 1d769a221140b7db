"""Single-task success against BC's demonstration budget, from `bench/task_eval.py` files: a point per
file (one BC seed of one budget), the mean and spread over seeds per budget, and the curve
(`plots.budget_curve`, the 40-85% band of the base-policy issue shaded).

    python bench/budget_curve.py --points D:5:k5.json D:20:k20s0.json D:20:k20s1.json D:all:all.json \\
        ABC:20:abc_k20.json --out curve.png --json curve.json

A point is SCENES:K:FILE: SCENES labels the curve (the scenes the file was scored in, checked against
the file's --env), K the demonstrations per task (`train.py --stage bc --demos-per-task K`) or `all`.
Files of one curve must score the same setups (episodes per task, split, seed), so that its points
differ only by the checkpoint. Prints a table of the means; the JSON holds the points and the means.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import benchlib  # noqa: F401  (puts the repo root on sys.path)

# what must agree between the files of one curve (bench/task_eval.py's settings)
SAME_SETUPS = ("episodes", "split", "seed", "max_steps", "sample", "tasks")


def parse_point(text: str) -> tuple[str, int | None, Path]:
    """SCENES:K:FILE -> (scenes, K or None for all, file)."""
    scenes, k, path = (text.split(":", 2) + ["", ""])[:3]
    if not scenes or not path or not (k == "all" or k.isdigit() and int(k) > 0):
        raise argparse.ArgumentTypeError(
            f"a point is SCENES:K:FILE with K a positive count or 'all'; got {text!r}"
        )
    return scenes, None if k == "all" else int(k), Path(path)


def load_points(specs: list[tuple[str, int | None, Path]]) -> list[dict]:
    """The points of `specs`, each read from its task_eval file; ValueError where a file is another
    benchmark's, was scored in other scenes than its label says, or scored other setups than the first
    file of its curve."""
    points, first = [], {}
    for scenes, k, path in specs:
        d = json.loads(path.read_text())
        if d.get("benchmark") != "task_eval":
            raise ValueError(f"{path} is not a bench/task_eval.py file (benchmark {d.get('benchmark')!r})")
        settings = d["settings"]
        if settings["env"] != scenes:
            raise ValueError(f"{path} was scored in {settings['env']!r}, not {scenes!r}")
        same = {key: settings.get(key) for key in SAME_SETUPS}
        ref = first.setdefault(scenes, (path, same))
        if same != ref[1]:
            raise ValueError(f"{path} scored other setups than {ref[0]}: {same} against {ref[1]}")
        points.append({"scenes": scenes, "budget": k, "success": d["mean_task_success"],
                       "episodes": d["episodes"], "checkpoint": settings.get("checkpoint"),
                       "file": str(path)})  # fmt: skip
    return points


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--points", nargs="+", type=parse_point, required=True, help="SCENES:K:FILE ...")
    p.add_argument("--out", required=True, help="the figure (PNG)")
    p.add_argument("--json", default=None, help="points and means as JSON")
    p.add_argument("--title", default="")
    args = p.parse_args(argv)
    try:
        points = load_points(args.points)
    except (OSError, ValueError, KeyError) as err:
        p.error(str(err))

    from rftf_jax import plots

    means = plots.budget_means(points)
    for scenes, rows in means.items():
        for r in rows:
            k = "all" if r["budget"] is None else r["budget"]
            print(f"{scenes:>4}  {k!s:>4} a task  {r['mean']:.3f} +- {r['std']:.3f}  ({r['n']} seeds)")
    plots.budget_curve(points, args.out, title=args.title)
    if args.json:
        Path(args.json).write_text(json.dumps({"points": points, "means": means}, indent=1) + "\n")
    print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
