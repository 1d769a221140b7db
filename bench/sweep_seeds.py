"""Training-seed spread of `bench/ppo_sweep.py` rows: is a difference between two runs larger than
what another fine-tuning seed moves?

    python bench/sweep_seeds.py A/sweep.jsonl B/sweep.jsonl --episodes 5000 \
        --pair dense-lr0.001-normtask-k2-klc0 sparse-lr0.001-normtask-k2-klc0 --out F.json

Rows of several sweeps on the same evaluation setups (the same `--seed`, `--eval-every`,
`--eval-episodes`) are pooled; a run's name loses its `-seedS` suffix and the seed comes from the
row's `train_seed` (rows written before that key: the sweep's `--seed`, `--default-seed`). For each
evaluation mode it gives, per training seed, each run's success and its paired difference from the
base (per episode, mean +- standard error), and the pair's difference (first minus second); then
over the seeds the mean, the standard deviation between seeds and the standard error of the mean
from that spread. Each run is also reported over all its seeds (`by_run`), those without the other
run's row of the same seed included. Two sweeps' base rows (the same checkpoint and setups, perhaps
another machine) are averaged per episode; their disagreement is reported.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import benchlib  # noqa: F401  (puts the repo root on sys.path)
import numpy as np

from rftf_jax.plots import RUN_SEED


def load_rows(paths, default_seed: int = 0) -> list[dict]:
    """Every row of the given sweep.jsonl files, with `base_run` (the name without `-seedS`) and
    `train_seed` set."""
    rows = []
    for path in paths:
        for line in Path(path).read_text().splitlines():
            r = json.loads(line)
            m = RUN_SEED.search(r["run"])
            r["base_run"] = r["run"][: m.start()] if m else r["run"]
            r.setdefault("train_seed", int(m.group(1)) if m else default_seed)
            r["source"] = str(path)
            rows.append(r)
    return rows


def paired(a, b) -> tuple[float, float]:
    """Mean and standard error (points) of a - b per episode; a, b: [N] success (0/1)."""
    d = np.asarray(a, float) - np.asarray(b, float)
    return 100 * float(d.mean()), 100 * float(d.std(ddof=1) / np.sqrt(len(d)))


def spread(values) -> dict:
    """Mean, std between seeds and the standard error of the mean from it, of per-seed values."""
    v = np.asarray(values, float)
    std = float(v.std(ddof=1)) if len(v) > 1 else float("nan")
    return {"mean": float(v.mean()), "std": std, "se": std / np.sqrt(len(v)), "n": len(v)}


def report(rows: list[dict], episodes: int, first: str, second: str) -> dict:
    bases = [r for r in rows if r["run"] == "base"]
    if not bases:
        raise ValueError("no base row in the sweeps")
    modes = [m for m in bases[0]["eval"] if all(m in b["eval"] for b in bases)]
    at: dict[tuple[str, int], dict] = {}
    for r in rows:
        if r["run"] == "base" or r.get("episodes") != episodes:
            continue
        key = (r["base_run"], r["train_seed"])
        if key in at:
            raise ValueError(f"two rows of {key[0]!r}, seed {key[1]}, at {episodes} episodes "
                             f"({at[key]['source']}, {r['source']}); pass one of them")  # fmt: skip
        at[key] = r
    sizes = {len(r["eval"][m]["success"]) for r in [*bases, *at.values()] for m in r["eval"]}
    if len(sizes) != 1:
        raise ValueError(f"rows score different numbers of episodes {sorted(sizes)}: not the same setups")
    seeds = sorted({s for (run, s) in at if run == first} & {s for (run, s) in at if run == second})
    if not seeds:
        raise ValueError(f"no training seed has both {first!r} and {second!r} at {episodes} episodes")
    out = {"episodes": episodes, "first": first, "second": second, "seeds": seeds, "modes": {}}
    for m in modes:
        base_eps = np.mean([b["eval"][m]["success"] for b in bases], axis=0)
        per_seed = []
        for s in seeds:
            a, b = (at[(run, s)]["eval"][m]["success"] for run in (first, second))
            per_seed.append({
                "seed": s,
                first: 100 * float(np.mean(a)),
                second: 100 * float(np.mean(b)),
                f"{first} - base": paired(a, base_eps),
                f"{second} - base": paired(b, base_eps),
                "difference": paired(a, b),
            })  # fmt: skip
        # each run over all its seeds, paired with the other run or not
        by_run = {}
        for run in (first, second):
            runs = [(s, at[(name, s)]["eval"][m]["success"]) for (name, s) in sorted(at) if name == run]
            by_run[run] = {
                "seeds": [s for s, _ in runs],
                "success": [100 * float(np.mean(a)) for _, a in runs],
                "minus_base": [paired(a, base_eps) for _, a in runs],
            }
            by_run[run]["over_seeds"] = spread([d[0] for d in by_run[run]["minus_base"]])
        out["modes"][m] = {
            "by_run": by_run,
            "base": 100 * float(base_eps.mean()),
            "base_rows": [100 * float(np.mean(b["eval"][m]["success"])) for b in bases],
            "per_seed": per_seed,
            "over_seeds": {
                k: spread([p[k][0] if isinstance(p[k], tuple) else p[k] for p in per_seed])
                for k in (first, second, f"{first} - base", f"{second} - base", "difference")
            },
        }
    return out


def print_table(rep: dict) -> None:
    first, second = rep["first"], rep["second"]
    diffs = (f"{first} - base", f"{second} - base", "difference")
    for m, r in rep["modes"].items():
        print(f"\n{m}: base {r['base']:.1f}% (rows: {', '.join(f'{x:.1f}' for x in r['base_rows'])})")
        print(f"| seed | {first} | {second} | first - base | second - base | first - second |")
        print("|---|---|---|---|---|---|")
        for p in r["per_seed"]:
            cells = [
                f"{p[first]:.1f}",
                f"{p[second]:.1f}",
                *(f"{p[k][0]:+.1f} +- {p[k][1]:.1f}" for k in diffs),
            ]
            print(f"| {p['seed']} | " + " | ".join(cells) + " |")
        o = r["over_seeds"]
        cells = [f"{o[first]['mean']:.1f}", f"{o[second]['mean']:.1f}"]
        cells += [f"{o[k]['mean']:+.1f} (std {o[k]['std']:.1f})" for k in diffs]
        print(f"| mean of {len(r['per_seed'])} | " + " | ".join(cells) + " |")
        for run, b in r["by_run"].items():
            if len(b["seeds"]) > len(r["per_seed"]):
                o = b["over_seeds"]
                each = ", ".join(f"{x:.1f}" for x in b["success"])
                o_txt = f"minus base {o['mean']:+.1f} (std {o['std']:.1f})"
                print(f"{run} alone, seeds {b['seeds']}: {each}; {o_txt}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sweeps", nargs="+", help="sweep.jsonl files (the same evaluation setups)")
    p.add_argument("--episodes", type=int, required=True, help="the evaluation point to compare")
    p.add_argument("--pair", nargs=2, required=True, metavar=("A", "B"), help="run names without -seedS")
    p.add_argument("--default-seed", type=int, default=0, help="the seed of rows without train_seed")
    p.add_argument("--out", default=None, help="write the report as JSON here")
    args = p.parse_args(argv)
    try:
        rep = report(load_rows(args.sweeps, args.default_seed), args.episodes, *args.pair)
    except (ValueError, OSError, KeyError) as err:
        p.error(str(err))
    rep["sweeps"] = args.sweeps
    print_table(rep)
    if args.out:
        Path(args.out).write_text(json.dumps(rep, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
