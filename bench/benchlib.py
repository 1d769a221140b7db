"""Shared harness of the benchmarks in bench/: metadata, AOT timing, memory, profiles, and the runner
that compiles several benchmark processes at once and then times them one at a time.

Timing a program (`time_program`): lower (trace) and compile it ahead of time, so the compile time is
measured on its own, then run it once ("first call") and `reps` more times ("steady"; stopping early
once the timed calls add up to `max_timed_s`). `compile_overhead_s` = lower + compile + first call -
best steady call: what the first call of a plain `jax.jit` costs beyond a warm one. Memory: what XLA
planned for the compiled program (`memory_analysis`: arguments + outputs - aliased + temporaries) and,
where the backend reports it, the process's `peak_bytes_in_use` (monotonic over the process, so exact
per benchmark only when each benchmark has its own process; None on the CPU).

The runner (`run_jobs`, used by `pipeline.py --parallel-compile` and `suite.py`): each job is a
benchmark process started with BENCH_GATE=1. It builds and compiles, prints BENCH_READY on stdout and
waits on stdin. Once every job is ready (a barrier, so no compile overlaps a timed run), the runner
lets them run one at a time in the given order, and samples the GPU memory each one uses (nvidia-smi).
Compiling N programs at once on a 16-core host costs about the longest compile instead of the sum;
the compile times then measured are contended (an upper bound), and the rows say so. The jobs use
XLA's platform allocator (plain cudaMalloc / cudaFree), so memory taken while compiling is returned
and waiting processes do not hold memory the running one needs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gzip
import json
import os
import platform
import queue
import re
import shutil
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # run from a checkout without installing it
    sys.path.insert(0, str(REPO))

GATE_ENV = "BENCH_GATE"
READY = "BENCH_READY"
_PROTO = sys.stdout
if os.environ.get(GATE_ENV) == "1":
    sys.stdout = sys.stderr  # stdout is the runner's protocol channel; prints go to the log

# ---------------------------------------------------------------------------------------------------
# Compile events (jax.monitoring): trace, lowering and backend-compile durations, summed by name. JAX is
# imported on first use, so the runner and the gate cost no JAX import.

_EVENTS: dict[str, float] = defaultdict(float)
_COUNTS: dict[str, int] = defaultdict(int)
_LISTENING = []


def _on_event(name, duration, **kwargs):
    if name.startswith("/jax/core/compile/") or name.startswith("/jax/compilation_cache/"):
        _EVENTS[name] += float(duration)
        _COUNTS[name] += 1


def _jax():
    import jax

    if not _LISTENING:
        jax.monitoring.register_event_duration_secs_listener(_on_event)
        _LISTENING.append(True)
    return jax


BACKEND_COMPILE = "/jax/core/compile/backend_compile_duration"
TRACE = "/jax/core/compile/jaxpr_trace_duration"
TO_MLIR = "/jax/core/compile/jaxpr_to_mlir_module_duration"


def compile_snapshot() -> dict:
    _jax()
    return {"s": dict(_EVENTS), "n": dict(_COUNTS)}


def compile_delta(before: dict) -> dict:
    """Compile work since `before`: {"backend_compile_s", "backend_compiles", "trace_s", "lower_s"}."""
    now = compile_snapshot()
    d = lambda k: now["s"].get(k, 0.0) - before["s"].get(k, 0.0)
    return {
        "backend_compile_s": round(d(BACKEND_COMPILE), 3),
        "backend_compiles": now["n"].get(BACKEND_COMPILE, 0) - before["n"].get(BACKEND_COMPILE, 0),
        "trace_s": round(d(TRACE), 3),
        "to_mlir_s": round(d(TO_MLIR), 3),
    }


class Phases:
    """Wall time and compile work of named phases of a benchmark's setup, in the order run.

    with phases("env"): ...  then phases.table: {"env": {"s": ..., "backend_compile_s": ..., ...}, ...}
    (device work a phase queues may finish in a later one, unless it blocks).
    """

    def __init__(self):
        self.table: dict[str, dict] = {}

    @contextlib.contextmanager
    def __call__(self, name: str):
        before, t0 = compile_snapshot(), time.perf_counter()
        yield
        self.table[name] = {"s": round(time.perf_counter() - t0, 3), **compile_delta(before)}


# ---------------------------------------------------------------------------------------------------
# Metadata


def check_scenes(parser, scenes: str) -> None:
    """Exits through `parser.error` unless `scenes` is a non-empty string of scene letters (A-D)."""
    from rftf_jax.envs import layouts

    if not scenes or any(s not in layouts.SCENES for s in scenes):
        parser.error(f"--scenes must be letters of {layouts.SCENES}, got {scenes!r}")


SOLVER_FLAGS = {
    "solver_iterations": (int, "EnvConfig.solver_iterations: Newton iterations a substep (XML: 6)"),
    "ls_iterations": (int, "EnvConfig.ls_iterations: line-search steps an iteration (XML: 8)"),
    "solver_tolerance": (float, "EnvConfig.solver_tolerance (XML: 1e-8)"),
}


def add_cache_arg(parser) -> None:
    """--cache DIR: JAX's persistent compilation cache in DIR (default off, so compiles are timed)."""
    parser.add_argument(
        "--cache", default=None, help="persistent compilation cache directory (default: off; a rerun loads)"
    )


def enable_cache(args) -> str | None:
    """Turns the persistent cache on when --cache was given; its directory or None."""
    if not args.cache:
        return None
    from rftf_jax import jaxcache

    return jaxcache.enable(args.cache)


def add_solver_args(parser) -> None:
    """--solver-iterations, --ls-iterations, --solver-tolerance: the env's solver options."""
    for name, (kind, text) in SOLVER_FLAGS.items():
        parser.add_argument(f"--{name.replace('_', '-')}", type=kind, default=None, help=text)


def solver_overrides(args) -> dict:
    """The EnvConfig fields the solver flags set (those given)."""
    return {k: getattr(args, k) for k in SOLVER_FLAGS if getattr(args, k) is not None}


def solver_argv(args) -> list[str]:
    """The solver flags given, as argv (for a benchmark's subprocesses)."""
    return [x for k, v in solver_overrides(args).items() for x in (f"--{k.replace('_', '-')}", str(v))]


def _version(mod: str):
    try:
        from importlib.metadata import version

        return version(mod)
    except Exception:
        return None


def git_commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10
        )
        sha = out.stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        return (sha + ("+dirty" if dirty else "")) or None
    except Exception:
        return None


def meta() -> dict:
    """Device, versions and environment of this process."""
    jax = _jax()
    dev = jax.devices()[0]
    env_keys = (
        "RFTF_MJX_IMPL",
        "XLA_FLAGS",
        "XLA_PYTHON_CLIENT_PREALLOCATE",
        "XLA_PYTHON_CLIENT_MEM_FRACTION",
        "XLA_PYTHON_CLIENT_ALLOCATOR",
        "JAX_DEFAULT_MATMUL_PRECISION",
        GATE_ENV,
    )
    return {
        "device": str(dev),
        "device_kind": str(dev.device_kind),
        "backend": jax.default_backend(),
        "num_devices": jax.device_count(),
        "host": platform.node(),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "git_commit": git_commit(),
        "versions": {
            "python": platform.python_version(),
            **{
                m: _version(m)
                for m in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "warp-lang", "flax", "optax", "numpy")
            },
        },
        "env": {k: os.environ[k] for k in env_keys if k in os.environ},
        "memory_limit_bytes": (memory_stats() or {}).get("bytes_limit"),
    }


# ---------------------------------------------------------------------------------------------------
# Memory


def memory_stats() -> dict | None:
    """The first device's allocator stats (None where the backend has none, e.g. the CPU)."""
    try:
        stats = _jax().devices()[0].memory_stats()
    except Exception:
        return None
    if not stats:
        return None
    keep = ("peak_bytes_in_use", "bytes_in_use", "bytes_limit", "largest_alloc_size", "num_allocs")
    return {k: int(stats[k]) for k in keep if k in stats}


def compiled_memory(compiled) -> dict | None:
    """XLA's memory plan of a compiled program, bytes; `planned_peak_bytes` = arguments + outputs -
    aliased (donated) + temporaries."""
    try:
        m = compiled.memory_analysis()
    except Exception:
        return None
    if m is None:
        return None
    out = {
        "argument_bytes": int(m.argument_size_in_bytes),
        "output_bytes": int(m.output_size_in_bytes),
        "alias_bytes": int(m.alias_size_in_bytes),
        "temp_bytes": int(m.temp_size_in_bytes),
        "code_bytes": int(m.generated_code_size_in_bytes),
    }
    out["planned_peak_bytes"] = (
        out["argument_bytes"] + out["output_bytes"] - out["alias_bytes"] + out["temp_bytes"]
    )
    return out


# ---------------------------------------------------------------------------------------------------
# The gate (runner protocol)


class _Gate:
    waited_s = 0.0
    opened = False


GATE = _Gate()


def gate() -> None:
    """Under the runner (BENCH_GATE=1): report ready and wait for "go" (once per process). A "skip" or
    a closed stdin ends the process. Elsewhere: nothing."""
    if os.environ.get(GATE_ENV) != "1" or GATE.opened:
        return
    t0 = time.perf_counter()
    print(READY, file=_PROTO, flush=True)
    line = sys.stdin.readline().strip()
    GATE.waited_s += time.perf_counter() - t0
    GATE.opened = True
    if line != "go":
        print(f"runner said {line!r}: not running", file=sys.stderr, flush=True)
        sys.exit(3)


# ---------------------------------------------------------------------------------------------------
# Timing


def block(x):
    return _jax().block_until_ready(x)


def time_program(
    fn,
    args: tuple,
    *,
    count,
    reps: int = 2,
    max_timed_s: float = 10.0,
    next_args=None,
    profile_dir: str | None = None,
    check=None,
) -> dict:
    """Compile `fn` (a jax.jit function) for `args` ahead of time, then time it.

    Args:
      count: out -> env steps done by one call (an int).
      reps: steady calls after the first, at most; stop once the timed calls (first included) add up
        to `max_timed_s`. If the first call alone takes longer, it is the measurement
        (`timed_on_first_call`).
      next_args: (out, args) -> the next call's args (for donated or chained state); default: same args.
      profile_dir: trace one more call into this directory (jax.profiler) and summarise it.
      check: out -> dict of extra fields (finite checks, metrics), from the last call.
    """
    before = compile_snapshot()
    t0 = time.perf_counter()
    lowered = fn.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    row = {
        "lower_s": round(t1 - t0, 3),
        "compile_s": round(t2 - t1, 3),
        "memory_planned": compiled_memory(compiled),
    }
    gate()
    step_args = args
    t0 = time.perf_counter()
    out = block(compiled(*step_args))
    first = time.perf_counter() - t0
    steps = count(out)
    row["first_call_s"] = round(first, 4)
    times = []
    total = first
    while len(times) < reps and total < max_timed_s:
        step_args = next_args(out, step_args) if next_args else step_args
        t0 = time.perf_counter()
        out = block(compiled(*step_args))
        times.append(time.perf_counter() - t0)
        total += times[-1]
        steps = count(out)
    best = min(times) if times else first
    row.update(
        {
            "steady_s": [round(t, 4) for t in times],
            "best_s": round(best, 4),
            "median_s": round(sorted(times)[len(times) // 2], 4) if times else round(first, 4),
            "timed_on_first_call": not times,
            "env_steps": int(steps),
            "env_steps_per_s": round(steps / best, 1),
            "compile_overhead_s": round(row["lower_s"] + row["compile_s"] + first - best, 3),
            "compile_events": compile_delta(before),
            "memory_stats": memory_stats(),
        }
    )
    if check is not None:
        row.update(check(out))
    if profile_dir:
        step_args = next_args(out, step_args) if next_args else step_args
        Path(profile_dir).mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        try:
            with _jax().profiler.trace(profile_dir, create_perfetto_trace=True):
                out = block(compiled(*step_args))
            row["profile"] = {
                "dir": str(profile_dir),
                "traced_call_s": round(time.perf_counter() - t0, 3),
                "summary": summarize_trace(profile_dir, op_names=hlo_op_names(compiled.as_text())),
            }
        except Exception as err:  # no profiler (e.g. CUPTI missing) must not lose the row
            row["profile"] = {"dir": str(profile_dir), "error": repr(err)[:1000]}
    return row


# ---------------------------------------------------------------------------------------------------
# Profiles


_HLO_OP = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?metadata=\{[^}]*?op_name=\"([^\"]*)\"")


def hlo_op_names(hlo_text: str) -> dict[str, str]:
    """{instruction name: its JAX op_name} from a compiled module's HLO text (`compiled.as_text()`).

    A trace's kernels carry only the instruction's name (`hlo_op`, e.g. `loop_fusion.12`); its
    metadata's op_name holds the JAX path, `jax.named_scope`s included (`jit(run)/while/body/env_ik/
    dot_general`). A fusion carries the metadata of the op it was built around. On a GPU, kernels run
    inside a CUDA graph have the graph's `command_buffer_N` as their `hlo_op` and the fusion's name
    with `_` for `.` as their event name (`loop_fusion_12`, session 35's H200 trace), so each name is
    also keyed that way."""
    out = {}
    for line in hlo_text.splitlines():
        m = _HLO_OP.match(line)
        if m:
            out[m.group(1)] = m.group(2)
    for name, path in list(out.items()):
        out.setdefault(re.sub(r"[.\-]", "_", name), path)
    return out


def _scope_name(part: str) -> str:
    """A path component without JAX's transformation wrappers: `vmap(env_ik)` -> `env_ik`."""
    while (m := re.fullmatch(r"(?:vmap|jvp|transpose|remat|checkpoint)\((.*)\)", part)) is not None:
        part = m.group(1)
    return part


def summarize_trace(log_dir: str, top: int = 25, op_names: dict[str, str] | None = None) -> dict | None:
    """Where the time went in a jax.profiler trace (its perfetto_trace.json.gz): total duration by
    event name, for the device's timelines (GPU streams) and the host's, plus, where events carry an
    XLA op annotation (`tf_op` / `long_name` / `hlo_op`), by its first path components.

    With `op_names` ({hlo_op: op_name}, `hlo_op_names`), also `device_by_scope` (and `host_by_scope`,
    where the host ran the ops, as on the CPU, or launched them): the time under each component of the
    op's JAX path, inclusive as in a flame graph (a kernel of `.../vmap(env_ik)/dot_general` counts for
    `env_ik` and for each scope above it), and the time of events whose instruction was not found."""
    files = sorted(Path(log_dir).rglob("perfetto_trace.json.gz"), key=lambda p: p.stat().st_mtime)
    if not files:
        return None
    try:
        with gzip.open(files[-1]) as f:
            data = json.load(f)
    except Exception as err:  # a broken trace must not lose the benchmark
        return {"error": repr(err)}
    events = data["traceEvents"] if isinstance(data, dict) else data
    pname, tname = {}, {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            pname[e["pid"]] = e["args"].get("name", "")
        if e.get("ph") == "M" and e.get("name") == "thread_name":
            tname[(e["pid"], e.get("tid"))] = e["args"].get("name", "")
    by_name = {"device": defaultdict(float), "host": defaultdict(float)}
    by_op = defaultdict(float)
    count = defaultdict(int)
    busy = defaultdict(float)
    by_scope = {"device": defaultdict(float), "host": defaultdict(float)}
    unmatched = defaultdict(float)
    for e in events:
        if e.get("ph") != "X" or "dur" not in e:
            continue
        proc = pname.get(e["pid"], "")
        side = "host" if proc.startswith("/host") or not proc else "device"
        dur = float(e["dur"])  # microseconds
        by_name[side][e.get("name", "?")] += dur
        count[(side, e.get("name", "?"))] += 1
        args = e.get("args") or {}
        hlo_op = args.get("hlo_op")
        # a CPU trace nests the ops of a loop's body inside the loop's own event: count them once
        if op_names is not None and hlo_op and not re.match(r"(while|conditional|call)\b", str(hlo_op)):
            path = op_names.get(str(e.get("name"))) or op_names.get(str(hlo_op))
            if path is None:
                unmatched[side] += dur
            else:
                for part in {_scope_name(p) for p in path.split("/")} - {""}:
                    by_scope[side][part] += dur
        if side == "device":
            busy[(proc, tname.get((e["pid"], e.get("tid")), ""))] += dur
            op = args.get("tf_op") or args.get("long_name") or args.get("hlo_op")
            if op:
                parts = [p for p in str(op).split("/") if p]
                by_op["/".join(parts[:4])] += dur

    def top_of(d, side=None, n=top):
        items = sorted(d.items(), key=lambda kv: -kv[1])[:n]
        if side is None:
            return [{"name": k, "ms": round(v / 1e3, 3)} for k, v in items]
        return [{"name": k, "ms": round(v / 1e3, 3), "count": count[(side, k)]} for k, v in items]

    scopes = {}
    for side in ("device", "host") if op_names is not None else ():
        if by_scope[side] or unmatched[side]:
            scopes[f"{side}_by_scope"] = top_of(by_scope[side], None, 2 * top)
            scopes[f"{side}_unmatched_ms"] = round(unmatched[side] / 1e3, 3)
    return {
        "file": str(files[-1]),
        "device_total_ms": round(sum(by_name["device"].values()) / 1e3, 3),
        "device_timelines": [
            {"process": p, "thread": t, "busy_ms": round(v / 1e3, 3)}
            for (p, t), v in sorted(busy.items(), key=lambda kv: -kv[1])[:8]
        ],
        "device_by_name": top_of(by_name["device"], "device"),
        "device_by_op_scope": top_of(by_op),
        "host_by_name": top_of(by_name["host"], "host")[:10],
        **scopes,
    }


# ---------------------------------------------------------------------------------------------------
# Output


def write_json(path: str | os.PathLike, obj: dict) -> None:
    from rftf_jax import checkpoint

    checkpoint.write_json(path, obj)


def report(result: dict, out: str | os.PathLike | None) -> None:
    """Prints a benchmark's result without its `meta` (versions, host) and writes all of it to `out`
    as JSON when given."""
    print(json.dumps({k: v for k, v in result.items() if k != "meta"}, indent=1))
    if out:
        write_json(out, result)


def since(t0: float) -> float:
    return round(time.perf_counter() - t0, 3)


# ---------------------------------------------------------------------------------------------------
# The runner


@dataclasses.dataclass
class Job:
    """A benchmark process: `argv` (after the Python interpreter), which writes its JSON to `out`."""

    name: str
    argv: list[str]
    out: str


def _gpu_memory_used(pid: int | None = None) -> int | None:
    """Bytes of GPU memory in use: by process `pid` (nvidia-smi's compute apps) or on the whole GPU 0."""
    if shutil.which("nvidia-smi") is None:
        return None
    try:
        if pid is not None:
            out = subprocess.run(
                ["nvidia-smi", "--query-compute-apps=pid,used_memory", "--format=csv,noheader,nounits"],
                capture_output=True,
                text=True,
                timeout=10,
            ).stdout
            for line in out.splitlines():
                parts = [p.strip() for p in line.split(",")]
                if len(parts) == 2 and parts[0] == str(pid) and parts[1].isdigit():
                    return int(parts[1]) * 2**20
            return None
        out = subprocess.run(
            ["nvidia-smi", "--query-gpu=memory.used", "--format=csv,noheader,nounits", "-i", "0"],
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
        return int(out.splitlines()[0]) * 2**20
    except Exception:
        return None


class _Sampler(threading.Thread):
    """Samples a process's (else the GPU's) used memory every `period` s; keeps the peak."""

    def __init__(self, pid: int, period: float = 0.5):
        super().__init__(daemon=True)
        self.pid, self.period = pid, period
        self.stop = threading.Event()
        self.peak_proc = None
        self.peak_gpu = None
        self.base_gpu = _gpu_memory_used()

    def run(self):
        while not self.stop.is_set():
            p = _gpu_memory_used(self.pid)
            g = _gpu_memory_used()
            if p is not None:
                self.peak_proc = max(self.peak_proc or 0, p)
            if g is not None:
                self.peak_gpu = max(self.peak_gpu or 0, g)
            self.stop.wait(self.period)

    def result(self) -> dict | None:
        if self.base_gpu is None and self.peak_proc is None:
            return None
        return {
            "process_peak_bytes": self.peak_proc,
            "gpu_used_before_bytes": self.base_gpu,
            "gpu_used_peak_bytes": self.peak_gpu,
        }


def _reader(stream, lines: queue.Queue, log):
    for raw in iter(stream.readline, ""):
        if raw.strip() == READY:
            lines.put(READY)
        else:
            log.write(raw)
            log.flush()
    lines.put(None)


def _tail(path: Path, n: int = 25) -> str:
    try:
        return "".join(path.read_text(errors="replace").splitlines(keepends=True)[-n:])
    except OSError:
        return ""


def run_jobs(
    jobs: list[Job],
    *,
    log_dir: str,
    parallel: bool = True,
    deadline_s: float | None = None,
    grace_s: float = 120.0,
    compile_timeout_s: float = 900.0,
    t_start: float | None = None,
    echo_tail: int = 6,
    allocator: str | None = "platform",
) -> list[dict]:
    """Runs `jobs` (see the module docstring) and returns one status dict per job, in order.

    parallel: start all at once, barrier when all are compiled, then one at a time (else: one process
      after another, each alone from start to end).
    deadline_s: seconds after `t_start` (default: now) after which no job starts (it is "skipped";
      in parallel mode none is started to compile either);
      a running job is killed at deadline_s + grace_s ("timeout").
    allocator: XLA_PYTHON_CLIENT_ALLOCATOR of parallel jobs ("platform": memory goes back on free;
      None: JAX's default pool, which has peak statistics). Parallel jobs never preallocate.
    """
    t_start = time.monotonic() if t_start is None else t_start
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    late = lambda: deadline_s is not None and time.monotonic() - t_start > deadline_s
    hard_left = lambda: None if deadline_s is None else t_start + deadline_s + grace_s - time.monotonic()
    statuses = [{"job": j.name, "argv": j.argv, "out": j.out, "state": "pending"} for j in jobs]

    def finish(i, proc, log_path, t_go, sampler=None):
        left = hard_left()
        try:
            rc = proc.wait(timeout=None if left is None else max(left, 1.0))
            statuses[i]["state"] = "ok" if rc == 0 and Path(jobs[i].out).exists() else "failed"
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = proc.wait()
            statuses[i]["state"] = "timeout"
        if sampler is not None:
            sampler.stop.set()
            sampler.join(timeout=15)
            statuses[i]["gpu_memory_sampled"] = sampler.result()
        statuses[i]["rc"] = rc
        statuses[i]["run_wall_s"] = round(time.monotonic() - t_go, 2)
        statuses[i]["log_tail"] = _tail(log_path, 40 if statuses[i]["state"] != "ok" else echo_tail)
        print(
            f"[{time.monotonic() - t_start:6.0f} s] {jobs[i].name}: {statuses[i]['state']} "
            f"(rc {rc}, {statuses[i]['run_wall_s']} s)",
            flush=True,
        )
        tail = statuses[i]["log_tail"]
        if statuses[i]["state"] == "ok":  # just the benchmark's own result line(s)
            keep = lambda ln: ("env steps/s" in ln or "end to end" in ln) and not ln.startswith("|")
            tail = "".join(ln for ln in tail.splitlines(True) if keep(ln))
        if tail:
            print("    " + tail.rstrip().replace("\n", "\n    "), flush=True)

    if not parallel:
        for i, job in enumerate(jobs):
            if late():
                statuses[i]["state"] = "skipped"
                print(f"{job.name}: skipped (deadline)", flush=True)
                continue
            log_path = log_dir / f"{job.name}.log"
            with open(log_path, "w") as log:
                t_go = time.monotonic()
                proc = subprocess.Popen([sys.executable, *job.argv], stdout=log, stderr=log, env=env)
                sampler = _Sampler(proc.pid)
                sampler.start()
                finish(i, proc, log_path, t_go, sampler)
        return statuses

    if late():  # compiling now could only end in "skipped" at the barrier
        for i, job in enumerate(jobs):
            statuses[i]["state"] = "skipped"
            print(f"{job.name}: skipped (deadline)", flush=True)
        return statuses
    genv = dict(env, **{GATE_ENV: "1", "XLA_PYTHON_CLIENT_PREALLOCATE": "false"})
    if allocator:
        genv["XLA_PYTHON_CLIENT_ALLOCATOR"] = allocator
    procs, queues, logs = [], [], []
    for job in jobs:
        log_path = log_dir / f"{job.name}.log"
        log = open(log_path, "w")
        proc = subprocess.Popen(
            [sys.executable, *job.argv],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=log,
            env=genv,
            text=True,
            bufsize=1,
        )
        q = queue.Queue()
        threading.Thread(target=_reader, args=(proc.stdout, q, log), daemon=True).start()
        procs.append(proc)
        queues.append(q)
        logs.append((log, log_path))
    print(f"[{time.monotonic() - t_start:6.0f} s] started {len(jobs)} jobs; compiling", flush=True)
    ready = [False] * len(jobs)
    ended = [False] * len(jobs)
    t_compile = time.monotonic()
    while not all(r or e for r, e in zip(ready, ended, strict=True)):
        if time.monotonic() - t_compile > compile_timeout_s or (hard_left() is not None and hard_left() < 0):
            break
        for i, q in enumerate(queues):
            if ready[i] or ended[i]:
                continue
            try:
                msg = q.get(timeout=0.05)
            except queue.Empty:
                continue
            if msg == READY:
                ready[i] = True
                statuses[i]["ready_after_s"] = round(time.monotonic() - t_compile, 1)
                print(f"[{time.monotonic() - t_start:6.0f} s] {jobs[i].name} compiled", flush=True)
            elif msg is None:
                ended[i] = True
    print(f"[{time.monotonic() - t_start:6.0f} s] {sum(ready)}/{len(jobs)} compiled; timing", flush=True)
    for i, (job, proc) in enumerate(zip(jobs, procs, strict=True)):
        log, log_path = logs[i]
        if not ready[i]:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            statuses[i]["state"] = "failed" if ended[i] else "compile-timeout"
            statuses[i]["rc"] = proc.returncode
            statuses[i]["log_tail"] = _tail(log_path, 40)
            print(f"{job.name}: {statuses[i]['state']}\n{statuses[i]['log_tail']}", flush=True)
            continue
        if late():
            try:
                proc.stdin.write("skip\n")
                proc.stdin.flush()
            except OSError:
                pass
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
            statuses[i]["state"] = "skipped"
            print(f"{job.name}: skipped (deadline)", flush=True)
            continue
        sampler = _Sampler(proc.pid)
        sampler.start()
        t_go = time.monotonic()
        try:
            proc.stdin.write("go\n")
            proc.stdin.flush()
        except OSError:
            pass
        finish(i, proc, log_path, t_go, sampler)
    for log, _ in logs:
        log.close()
    return statuses
