"""One table of the scripted expert's success for all 34 tasks x 4 scenes, merged from the JSON files of
`bench/expert_tasks.py` (startable tasks) and `bench/expert_chained_tasks.py` (tasks after a prefix).

    python bench/expert_table.py docs/cpu/expert_tasks_a.json docs/cpu/expert_chained_b.json \
        --out merged.json

Files are read in the order given and a later file's cell replaces an earlier one's, so list the
oldest first: a rerun of some cells then overrides just those. Each cell of the merged JSON names the
file it came from. Prints a markdown table (successes / episodes, or / attempts for prefix tasks; bold
below --goal) and the totals. Nothing is simulated here.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import benchlib  # puts the repo root on sys.path

SCENES = "ABCD"
KINDS = {"expert_tasks": "episodes", "expert_chained_tasks": "attempts"}


def merge(paths: list[str]) -> dict[str, dict[str, dict]]:
    """{scene: {task: {successes, n, source}}} from the files in order (later cells win)."""
    cells: dict[str, dict[str, dict]] = {s: {} for s in SCENES}
    for path in paths:
        doc = json.loads(Path(path).read_text())
        kind = doc.get("benchmark")
        if kind not in KINDS:
            raise SystemExit(f"{path}: not an expert_tasks or expert_chained_tasks result ({kind=})")
        for scene, per_task in doc["per_scene"].items():
            for task, r in per_task.items():
                cells[scene][task] = dict(successes=r["successes"], n=r[KINDS[kind]], source=Path(path).name)
    return cells


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("files", nargs="+", help="result JSONs, oldest first")
    p.add_argument("--goal", type=float, default=0.9, help="cells below this rate are printed bold")
    p.add_argument("--out", default=None, help="write the merged cells as JSON")
    args = p.parse_args(argv)

    from rftf_jax.tasks import symbolic

    cells = merge(args.files)
    unknown = sorted({t for s in SCENES for t in cells[s]} - set(symbolic.TASK_IDS))
    if unknown:
        raise SystemExit(f"unknown tasks in the files: {unknown}")
    print("| task | " + " | ".join(SCENES) + " |")
    print("|---|" + "---|" * len(SCENES))
    below, total_s, total_n, n_cells = [], 0, 0, 0
    for task in symbolic.TASK_IDS:
        row = []
        for scene in SCENES:
            c = cells[scene].get(task)
            if c is None or c["n"] == 0:
                row.append("-")
                continue
            text = f"{c['successes']}/{c['n']}"
            if c["successes"] < args.goal * c["n"]:
                below.append((task, scene, text))
                text = f"**{text}**"
            row.append(text)
            total_s, total_n, n_cells = total_s + c["successes"], total_n + c["n"], n_cells + 1
        print(f"| {task} | " + " | ".join(row) + " |")
    rate = total_s / max(total_n, 1)
    print(f"\n{n_cells} cells, {total_s} of {total_n} ({rate:.1%}); below {args.goal:.0%}: {below or 'none'}")
    if args.out:
        summary = dict(cells=n_cells, successes=total_s, n=total_n, rate=rate, goal=args.goal, below=below)
        doc = dict(benchmark="expert_table", meta=benchlib.meta(), files=args.files, summary=summary)
        doc["per_scene"] = cells
        Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
