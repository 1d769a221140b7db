"""Every benchmark in one command, in a few minutes: the preset for one GPU (`bench/gpu.sh` runs it) or a
tiny CPU check.

    python bench/suite.py --preset gpu --out-dir OUT/bench       # ~5-6 min on one H100
    python bench/suite.py --preset cpu --out-dir /tmp/bench       # tiny sizes, to see that it all runs

Two groups, each run by benchlib.run_jobs (every job its own process; jobs compile in waves of at most
--wave processes at once, then run one at a time, alone on the device; on 2026-12-16 an H200 host
compiling all 14 pipeline jobs at once finished 6 in 290 s: XLA's GPU compiler runs a thread pool per
process, so many at once starve each other):
  1. the fine-tuning budget (1000 episodes: 1 iteration of 1000 envs x 360 steps) and the 1000-chain
     evaluation (360 steps a subtask), both timed end to end from process start, compile included;
     the two compile side by side (2 of 16 cores), then run one after the other.
  2. the pipeline at 4096 envs x 100 steps (physics and iteration first: the >= 0.75 ratio; then env,
     rollout, value), the sweep of physics and iteration over 1024..32768 envs at 25 steps, and one traced
     iteration (the profile).
Writes into --out-dir: finetune_budget.json, eval_1000.json, pipeline.json (rows, ratios, the sweep),
suite.json (every job's state, times, log tail) and profile_iteration.tar.gz (the jax.profiler trace,
when under 15 MiB). A deadline keeps the whole under --deadline + --grace seconds: jobs not started by
--deadline are skipped (and say so), a running one is killed at --deadline + --grace.
"""

from __future__ import annotations

import argparse
import json
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import benchlib
import pipeline

BENCH = Path(__file__).resolve().parent
# the two rows of the >= 0.75 goal first, so a deadline cuts the others
RATIO_FIRST = ["physics", "iteration", "env", "rollout", "value"]

PRESETS = {
    "gpu": {
        "budget": ["--episodes", "1000", "--num-envs", "1000", "--horizon", "360"],
        "eval": ["--num-sequences", "1000", "--max-steps", "360"],
        "main": {"num_envs": 4096, "horizon": 100, "what": RATIO_FIRST},
        "sweep": {"sizes": [1024, 4096, 16384, 32768], "horizon": 25, "what": ["physics", "iteration"]},
        "profile": {"num_envs": 4096, "horizon": 25},
        "common": ["--reps", "2", "--max-timed-s", "8", "--max-minibatch", "102400"],
        "model": [],
    },
    "cpu": {
        "budget": ["--episodes", "4", "--num-envs", "2", "--horizon", "3"],
        "eval": ["--num-sequences", "4", "--max-steps", "5"],
        "main": {"num_envs": 2, "horizon": 3, "what": ["physics", "value", "iteration"]},
        "sweep": {"sizes": [2, 4], "horizon": 2, "what": ["physics"]},
        "profile": {"num_envs": 2, "horizon": 2},
        "common": ["--reps", "1", "--max-timed-s", "5"],
        "model": ["--tiny"],
    },
}


def _load(path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def _tar_profile(src: Path, tar: Path, limit: int = 15 * 2**20) -> str:
    """The trace directory as a tarball under `limit` bytes: all of it, else the perfetto trace alone
    (ui.perfetto.dev opens it), else nothing (the summary in pipeline.json stays)."""
    for pick in (lambda p: True, lambda p: p.name == "perfetto_trace.json.gz"):
        with tarfile.open(tar, "w:gz") as tf:
            for f in sorted(src.rglob("*")):
                if f.is_file() and pick(f):
                    tf.add(f, arcname=str(Path("profile_iteration") / f.relative_to(src)))
        if tar.stat().st_size <= limit:
            return tar.name
    size = tar.stat().st_size
    tar.unlink()
    return f"left out: {size / 2**20:.1f} MiB even with the perfetto trace alone"


def _with(argv: list[str], flag: str, value: str) -> list[str]:
    """argv with flag's value replaced (or appended)."""
    out = list(argv)
    if flag in out:
        out[out.index(flag) + 1] = value
        return out
    return [*out, flag, value]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="gpu", choices=sorted(PRESETS))
    p.add_argument("--out-dir", required=True)
    p.add_argument("--deadline", type=float, default=420.0, help="no job starts after this (s from start)")
    p.add_argument("--grace", type=float, default=90.0, help="a running job is killed this long after")
    p.add_argument("--checkpoint", default=None, help="a policy checkpoint for every benchmark")
    p.add_argument("--skip", default="", help="comma list of groups to leave out: end2end,pipeline")
    p.add_argument("--wave", type=int, default=4, help="jobs compiling at once")
    args = p.parse_args(argv)
    if args.wave < 1:
        p.error("--wave must be >= 1")
    pre = PRESETS[args.preset]
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    model = pre["model"] + (["--checkpoint", args.checkpoint] if args.checkpoint else [])
    skip = set(filter(None, args.skip.split(",")))
    suite = {"preset": args.preset, "deadline_s": args.deadline, "grace_s": args.grace, "groups": {}}

    def run(jobs, tmp, allocator):
        statuses = []
        for i in range(0, len(jobs), args.wave):
            statuses += benchlib.run_jobs(
                jobs[i : i + args.wave],
                log_dir=tmp,
                parallel=True,
                deadline_s=args.deadline,
                grace_s=args.grace,
                t_start=t0,
                allocator=allocator,
            )
        return statuses

    with tempfile.TemporaryDirectory(prefix="bench_suite_") as tmp:
        if "end2end" not in skip:
            jobs = [
                benchlib.Job(
                    "finetune_budget",
                    [
                        str(BENCH / "finetune_budget.py"),
                        *pre["budget"],
                        *model,
                        "--out",
                        str(out / "finetune_budget.json"),
                    ],
                    str(out / "finetune_budget.json"),
                ),
                benchlib.Job(
                    "eval_1000",
                    [
                        str(BENCH / "eval_chains.py"),
                        *pre["eval"],
                        *model,
                        "--out",
                        str(out / "eval_1000.json"),
                    ],
                    str(out / "eval_1000.json"),
                ),
            ]
            t_group = time.monotonic()
            statuses = run(jobs, tmp, None)  # JAX's own allocator (no preallocation), as a user runs
            suite["groups"]["end2end"] = {"wall_s": round(time.monotonic() - t_group, 1), "jobs": statuses}
            benchlib.write_json(out / "suite.json", suite)

        if "pipeline" not in skip:
            common = pre["common"] + model
            main_, sweep, prof = pre["main"], pre["sweep"], pre["profile"]
            jobs = [pipeline.job(w, main_["num_envs"], main_["horizon"], common, tmp) for w in main_["what"]]
            for b in sweep["sizes"]:
                jobs += [pipeline.job(w, b, sweep["horizon"], common, tmp) for w in sweep["what"]]
            prof_dir = Path(tmp) / "profile"
            prof_argv = [*_with(common, "--reps", "0"), "--profile", str(prof_dir)]
            jobs.append(
                pipeline.job("iteration", prof["num_envs"], prof["horizon"], prof_argv, tmp, tag="_profile")
            )
            t_group = time.monotonic()
            statuses = run(jobs, tmp, "platform")
            result = pipeline.merge(jobs, statuses, parallel=True)
            suite["groups"]["pipeline"] = {"wall_s": round(time.monotonic() - t_group, 1), "jobs": statuses}
            # the profiled row is not a measurement row
            result["profile"] = [
                r.get("profile") for r in result["rows"] if r.get("job", "").endswith("_profile")
            ]
            result["rows"] = [r for r in result["rows"] if not r.get("job", "").endswith("_profile")]
            result["summary"] = pipeline.summarize(result["rows"])
            benchlib.write_json(out / "pipeline.json", result)
            if prof_dir.exists():
                suite["profile_tar"] = _tar_profile(prof_dir, out / "profile_iteration.tar.gz")
            pipeline.print_table(result["rows"])

    suite["wall_s"] = round(time.monotonic() - t0, 1)
    benchlib.write_json(out / "suite.json", suite)
    report(out)
    return 0


def report(out: Path) -> None:
    """The goals, from the JSON files."""
    print("\n## goals")
    b = _load(out / "finetune_budget.json")
    if b:
        print(
            f"- fine-tuning budget ({b['settings']['episodes']} episodes): end to end {b['end_to_end_s']} s "
            f"(goal < 60: {'met' if b['goal']['met'] else 'MISSED'}); timeline {b['timeline_s']}"
        )
    e = _load(out / "eval_1000.json")
    if e:
        print(
            f"- {e['settings']['num_sequences']}-chain evaluation: end to end {e['end_to_end_s']} s "
            f"({e['chunks_run']} chunk(s) of {e['chunk_s']} s; goal < 60: "
            f"{'met' if e['goal']['end_to_end_met'] else 'MISSED'}); projected worst case (5 chunks) "
            f"{e['projected_worst_case_s']} s; timeline {e['timeline_s']}"
        )
    pj = _load(out / "pipeline.json")
    if pj:
        for size, s in pj["summary"]["by_size"].items():
            g = s.get("goal_iteration_vs_physics")
            if g:
                print(
                    f"- {size}: iteration / physics = {g['ratio']} (goal >= {g['target']}: "
                    f"{'met' if g['met'] else 'MISSED'}); ratios {s['ratio_to_physics']}"
                )
            if "iteration_split" in s and len(s["iteration_split"]) > 2:
                print(f"  iteration split at {size} (s): {s['iteration_split']}")
        for h, curves in pj["summary"]["curves"].items():
            for what, pts in curves.items():
                print(f"- sweep {h} {what}: " + ", ".join(f"{b_}: {v:,.0f}" for b_, v in pts))
    s = _load(out / "suite.json")
    if s:
        bad = [
            f"{j['job']}: {j['state']}" for g in s["groups"].values() for j in g["jobs"] if j["state"] != "ok"
        ]
        print(f"- suite wall {s.get('wall_s')} s; not ok: {bad or 'none'}")


if __name__ == "__main__":
    sys.exit(main())
