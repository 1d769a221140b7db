"""Where a control step's device time goes, from the timeline of a GPU trace of the env rollout.

    python bench/trace_steps.py trace_env_4096x25.json.gz --out split.json

A trace of `bench/pipeline.py --what env --profile DIR` (`scripts/gpu_profile.sh`) holds one call: every
control step runs the IK, then `n_substeps` x `mjx.step` (each with its constraint solver's loop), then
the kinematics refresh, task info, observations and the rollout's bookkeeping. The kernels inside CUDA
graphs carry only their graph (`hlo_op` = `command_buffer_N`), so this reads the structure off the
timeline instead of the named scopes: consecutive kernels of one graph launch are one segment; a control
step starts at each launch of `--step-start`, a substep at the first of a run of `--substep-start`
launches and ends at the next `--substep-end`, and each `--solver-check` launch is one test of the
solver loop's condition (iterations = checks - 1). The defaults are the graph and instruction names
of session 35's H200 trace (docs/gpu/2026-12-24-h200-s35/); another compile numbers them differently
(read them off `--list`, which prints the first control step's segments).

Times are the traced call's (the profiler slowed it: 1.66 s against 1.37 s untraced, session 35);
the shares are what to read.
"""

from __future__ import annotations

import argparse
import gzip
import json
import statistics
import sys
from pathlib import Path


def load_gpu_events(path: str) -> list[dict]:
    """The device's kernel and memcpy events ('X'), in time order."""
    with gzip.open(path) as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    gpu = {
        e["pid"]
        for e in events
        if e.get("ph") == "M" and e.get("name") == "process_name" and "GPU" in e["args"].get("name", "")
    }
    out = [e for e in events if e.get("ph") == "X" and e.get("pid") in gpu and "dur" in e]
    return sorted(out, key=lambda e: e["ts"])


def segments(events: list[dict]) -> list[dict]:
    """Launches: a run of kernels of one CUDA graph (rising node ids), or of one instruction."""
    segs: list[dict] = []
    prev_op, prev_node = None, -1
    for e in events:
        args = e.get("args") or {}
        op = str(args.get("hlo_op", e.get("name")))
        node = int(args.get("cuda_graph_node_id") or -1)
        graph = op.startswith("command_buffer")
        if segs and op == prev_op and (node > prev_node if graph else True):
            s = segs[-1]
            s["kernels"] += 1
            s["busy_us"] += e["dur"]
            s["end"] = e["ts"] + e["dur"]
        else:
            segs.append(
                {"op": op, "kernels": 1, "busy_us": e["dur"], "ts": e["ts"], "end": e["ts"] + e["dur"]}
            )
        prev_op, prev_node = op, node
    return segs


def _part(segs: list[dict], t0: float, t1: float) -> dict:
    """The launches `segs` over the interval [t0, t1) of the timeline (gaps between launches included)."""
    return {
        "span_us": t1 - t0,
        "busy_us": sum(s["busy_us"] for s in segs),
        "kernels": sum(s["kernels"] for s in segs),
        "launches": len(segs),
    }


def _substep(sub: list[dict], solver_check: str) -> dict:
    """One substep's launches split into `setup` (up to the solver's first check), `solver` (first to
    last check) and `rest`; the solver's iterations are its checks less one."""
    checks = [n for n, s in enumerate(sub) if s["op"] == solver_check]
    lo, hi = (checks[0], checks[-1] + 1) if checks else (len(sub), len(sub))
    t_lo = sub[lo]["ts"] if lo < len(sub) else sub[-1]["end"]
    t_hi = sub[hi - 1]["end"] if hi > lo else t_lo
    return {
        "solver_iterations": max(len(checks) - 1, 0),
        "setup": _part(sub[:lo], sub[0]["ts"], t_lo),
        "solver": _part(sub[lo:hi], t_lo, t_hi),
        "rest": _part(sub[hi:], t_hi, sub[-1]["end"]),
    }


def split(segs: list[dict], step_start: str, substep_start: str, substep_end: str, solver_check: str) -> dict:
    """Per control step: `before` (the IK and the action, up to the first substep), `physics` (first
    substep start to last substep end), `after` (to the next step's start); per substep: `setup` (up
    to the solver's first check), `solver` (first to last check), `rest`. The parts tile the timeline
    from the first step's start, so a gap between launches counts for the part it falls in; the
    shares are of the steps' whole span."""
    starts = [i for i, s in enumerate(segs) if s["op"] == step_start]
    if not starts:
        raise SystemExit(f"no launch of {step_start!r} in the trace; see --list")
    steps, subs = [], []
    for k, a in enumerate(starts):
        b = starts[k + 1] if k + 1 < len(starts) else len(segs)
        seg = segs[a:b]
        end = segs[b]["ts"] if b < len(segs) else seg[-1]["end"]
        first = next((i for i, s in enumerate(seg) if s["op"] == substep_start), None)
        last = max((i for i, s in enumerate(seg) if s["op"] == substep_end), default=None)
        if first is None or last is None:
            continue
        t_phys, t_after = seg[first]["ts"], seg[last]["end"]
        steps.append(
            {
                "before": _part(seg[:first], seg[0]["ts"], t_phys),
                "physics": _part(seg[first : last + 1], t_phys, t_after),
                "after": _part(seg[last + 1 :], t_after, end),
            }
        )
        i = first
        while i <= last:
            if seg[i]["op"] == substep_start and (i == first or seg[i - 1]["op"] != substep_start):
                j = next(j for j in range(i, last + 1) if seg[j]["op"] == substep_end)
                subs.append(_substep(seg[i : j + 1], solver_check))
                i = j + 1
            else:
                i += 1
    total = sum(sum(p["span_us"] for p in st.values()) for st in steps)

    def share(rows, key):
        return round(sum(r[key]["span_us"] for r in rows) / max(total, 1e-9), 4)

    iters = [s["solver_iterations"] for s in subs]
    by_iter = {}
    for n in sorted(set(iters)):
        spans = [s["solver"]["span_us"] for s in subs if s["solver_iterations"] == n]
        by_iter[str(n)] = {
            "substeps": len(spans),
            "median_solver_span_us": round(statistics.median(spans), 1),
        }
    return {
        "control_steps": len(steps),
        "substeps": len(subs),
        "span_ms": round(total / 1e3, 3),
        "share_of_span": {
            "before_physics": share(steps, "before"),
            "physics": share(steps, "physics"),
            "after_physics": share(steps, "after"),
            "substep_setup": share(subs, "setup"),
            "substep_solver": share(subs, "solver"),
            "substep_rest": share(subs, "rest"),
        },
        # what of `physics` falls between one substep's end and the next one's start (the loop's
        # own launches and the idle gaps)
        "between_substeps_share": round(
            share(steps, "physics") - sum(share(subs, k) for k in ("setup", "solver", "rest")), 4
        ),
        "kernels_per_control_step": {
            k: statistics.median([st[k]["kernels"] for st in steps]) for k in ("before", "physics", "after")
        },
        "solver_iterations": {
            "mean": round(statistics.mean(iters), 3) if iters else None,
            "histogram": {str(n): iters.count(n) for n in sorted(set(iters))},
            "by_count": by_iter,
        },
        "median_step_us": {
            k: round(statistics.median([st[k]["span_us"] for st in steps]), 1)
            for k in ("before", "physics", "after")
        },
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("trace", help="a perfetto_trace.json.gz of the env benchmark")
    p.add_argument("--step-start", default="command_buffer_202", help="the launch that opens a control step")
    p.add_argument("--substep-start", default="command_buffer_269", help="the first launch of a substep")
    p.add_argument("--substep-end", default="command_buffer_652", help="the last launch of a substep")
    p.add_argument("--solver-check", default="while.423", help="the solver loop's condition")
    p.add_argument("--list", action="store_true", help="print the segments of the first 2,000 launches")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    if not Path(args.trace).exists():
        p.error(f"no trace at {args.trace}")
    segs = segments(load_gpu_events(args.trace))
    if args.list:
        for s in segs[:2000]:
            print(f"{s['op']:<32} {s['kernels']:5d} kernels {s['busy_us']:10.1f} us")
        return 0
    result = {
        "trace": str(args.trace),
        "markers": {
            k: getattr(args, k) for k in ("step_start", "substep_start", "substep_end", "solver_check")
        },
        **split(segs, args.step_start, args.substep_start, args.substep_end, args.solver_check),
    }
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
