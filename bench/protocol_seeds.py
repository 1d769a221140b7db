"""Fine-tuning-seed spread of the protocol's comparisons: runs of one preset that share a base and
differ in their fine-tuning seed (`train.py --stage all --finetune-seed N`, `FT_SEED=` with `FROM=`
in scripts/gpu_paper.sh), pooled.

    python bench/protocol_seeds.py results/paper-k20 runs/k20-ft1 runs/k20-ft2 --out F.json

For each run it takes the paired differences of `pipeline.comparisons()` (dense - sparse, D - ABC,
each fine-tuned policy - base) on the shared CALVIN chains (Avg. Len.) and single-task episodes in D
from the run's summary.json; then over the runs, the mean, the standard deviation between fine-tuning
seeds and the standard error of the mean from that spread, and in how many seeds the difference is
positive. The evaluation's own standard errors say nothing of the seed; this does. Beside it, the
standard error the same mean would have from the evaluations' errors alone (sqrt(sum se_i^2) / n):
with few seeds the spread's estimate is rough, and a spread no wider than this one says the seed
added little. The runs must share their base (the `bc` and `value` stamps' hashes) and their
evaluation setups (the base's chain and single-task stamps), and no fine-tuning seed may come twice.

The fine-tuning curves (the summary's, from `ppo/<run>.metrics.jsonl`) are pooled too: per run and
iteration the mean and se over the seeds of the training rollouts' success, and of its dense - sparse
difference, which is paired (a seed's dense and sparse runs draw the same setups every iteration).
`--figure` draws them (`plots.seed_curves`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import benchlib  # noqa: F401  (puts the repo root on sys.path)
import numpy as np

from rftf_jax import pipeline

# stamps that must be the same in every pooled run: the base, and the base's evaluations (the setups)
SHARED = ("bc", "value", "eval-base", "tasks-bc-all-D")


def load_run(root: str | Path) -> dict:
    """A protocol run's fine-tuning seed, shared stamps' hashes and paired differences (its
    summary.json's, which `pipeline.run` and `train.py --stage report` write).

    Returns {"dir", "finetune_seed", "shared": {step: hash}, "paired": {"avg_len": {comparison:
    {"mean", "se", "n"}}, "single_task_D": {...}}, "curves": {run: [metrics row per iteration]}};
    raises ValueError for a run without them.
    """
    root = Path(root)
    preset, summary = root / "preset.json", root / "summary.json"
    if not preset.exists():
        raise ValueError(f"{root} has no preset.json: not a protocol run (train.py --stage all --out)")
    if not summary.exists():
        raise ValueError(f"{root} has no summary.json: write it with train.py --stage report --out {root}")
    shared = {}
    for name in SHARED:
        path = root / "stages" / f"{name}.json"
        if not path.exists():
            raise ValueError(f"{root} has no {name} stamp: run it to the end first")
        shared[name] = json.loads(path.read_text())["hash"]
    seed = json.loads(preset.read_text())["seed"]
    s = json.loads(summary.read_text())
    return {
        "dir": str(root),
        "finetune_seed": seed if s.get("finetune_seed") is None else s["finetune_seed"],
        "shared": shared,
        "paired": s["paired"],
        "curves": s["finetune"]["curves"],  # the summary's copy of each ppo/<run> metrics log
    }


def _over_seeds(x: np.ndarray) -> tuple[list[float], list[float] | None]:
    """[seeds, points] -> the mean and the se over seeds (std ddof 1 / sqrt(seeds); None for one)."""
    se = None if len(x) < 2 else (x.std(axis=0, ddof=1) / np.sqrt(len(x))).tolist()
    return x.mean(axis=0).tolist(), se


def pool_curves(runs: list[dict]) -> dict:
    """Per fine-tuning run that every seed has (with the same episode counts), the training success
    rate's mean and se over the seeds at each iteration; and per setting with both rewards the
    paired dense - sparse difference, likewise. Returns {name: {"episodes", "mean", "se", "seeds"}},
    the differences named "<ppo-S-dense> - <ppo-S-sparse>"."""
    success = {}  # name -> [seeds, iterations], for the runs every seed has on one episode grid
    out = {}
    for name in sorted(set.intersection(*(set(r["curves"]) for r in runs))):
        rows = [r["curves"][name] for r in runs]
        episodes = [x["episodes"] for x in rows[0]]
        if not episodes or any([x["episodes"] for x in rs] != episodes for rs in rows):
            continue  # empty, or cut at another iteration in some seed: nothing to pool point by point
        success[name] = np.array([[x["success_rate"] for x in rs] for rs in rows], dtype=np.float64)
        out[name] = {"episodes": episodes}
    for name in [n for n in success if n.endswith("-dense")]:
        other = name.removesuffix("-dense") + "-sparse"
        if other in success and out[name]["episodes"] == out[other]["episodes"]:
            success[f"{name} - {other}"] = success[name] - success[other]  # paired within each seed
            out[f"{name} - {other}"] = {"episodes": out[name]["episodes"]}
    for name, x in success.items():
        mean, se = _over_seeds(x)
        out[name] |= {"mean": mean, "se": se, "seeds": len(runs)}
    return out


def pool(runs: list[dict]) -> dict:
    """Per comparison and measure: each seed's paired mean, then over the seeds mean, std (ddof 1),
    se = std / sqrt(seeds) (None for one seed), eval_se = sqrt(sum of the seeds' paired se^2) / seeds
    (the mean's error from the evaluations alone) and how many are positive. A comparison missing in
    some run is pooled over the runs that have it."""
    if len({r["finetune_seed"] for r in runs}) != len(runs):
        raise ValueError(f"a fine-tuning seed comes twice: {[r['finetune_seed'] for r in runs]}")
    for r in runs[1:]:
        for step, h in r["shared"].items():
            if h != runs[0]["shared"][step]:
                raise ValueError(
                    f"{r['dir']} and {runs[0]['dir']} differ in their {step} stamp: "
                    "not the same base or setups"
                )
    out = {}
    for measure in ("avg_len", "single_task_D"):
        out[measure] = {}
        for a, b in pipeline.comparisons():
            key = f"{a} - {b}"
            per = {r["finetune_seed"]: r["paired"][measure][key] for r in runs if key in r["paired"][measure]}
            if not per:
                continue
            means = np.array([v["mean"] for v in per.values()])
            std = float(means.std(ddof=1)) if means.size > 1 else None  # one seed: no spread
            out[measure][key] = {
                "per_seed": {str(s): v for s, v in per.items()},
                "mean": float(means.mean()),
                "std": std,
                "se": None if std is None else std / float(np.sqrt(means.size)),
                "eval_se": float(np.sqrt(sum(v["se"] ** 2 for v in per.values()))) / means.size,
                "seeds": int(means.size),
                "positive": int((means > 0).sum()),
            }
    return out


def render(pooled: dict) -> str:
    """A markdown table: each comparison's per-seed means and their mean +- se over the seeds."""
    lines = [
        "| comparison | measure | per fine-tuning seed | mean +- se over seeds | eval. se | positive |",
        "|---|---|---|---|---|---|",
    ]
    for measure, rows in pooled.items():
        for key, v in rows.items():
            seeds = ", ".join(f"{s}: {p['mean']:+.3f}" for s, p in v["per_seed"].items())
            over = f"{v['mean']:+.3f}" + ("" if v["se"] is None else f" +- {v['se']:.3f}")
            n = f"{v['positive']} of {v['seeds']}"
            lines.append(f"| {key} | {measure} | {seeds} | {over} | {v['eval_se']:.3f} | {n} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", help="protocol run directories (train.py --stage all --out)")
    parser.add_argument("--out", default=None, help="write the pooled differences as JSON here")
    parser.add_argument("--figure", default=None, help="draw the pooled fine-tuning curves here (PNG)")
    args = parser.parse_args(argv)
    try:
        runs = [load_run(d) for d in args.runs]
        pooled = pool(runs)
    except ValueError as err:
        parser.error(str(err))
    curves = pool_curves(runs)
    print(render(pooled), end="")
    if args.out:
        result = {"runs": [{k: r[k] for k in ("dir", "finetune_seed")} for r in runs], **pooled}
        Path(args.out).write_text(json.dumps({**result, "curves": curves}, indent=2) + "\n")
    if args.figure:
        from rftf_jax import plots

        print(f"figure: {plots.seed_curves(curves, args.figure)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
