"""CALVIN's long-horizon evaluation, end to end: N chains of 5 in parallel (rftf_jax.evaluate), with the
wall time from process start (imports, env, compile, the run) and where it went.

    python bench/eval_chains.py --num-sequences 1000 --max-steps 360 --out eval.json
    python bench/eval_chains.py --tiny --num-sequences 4 --max-steps 5 --out /tmp/e.json   # CPU check

The policy is the greedy network policy (bc.greedy_policy) with randomly initialised parameters (or
--checkpoint), or --policy expert. The evaluator's two programs (start of the chains, a chunk of
max_steps steps) are compiled ahead of time first, so the compile is timed apart (--no-precompile
leaves it to the first call, as eval.py does; the end-to-end time counts it either way). A random
policy fails every chain's first subtask after the settling steps and max_steps more, so the run is
rollout.SETTLE_STEPS + max_steps steps of the SETTLE_STEPS + 5 * max_steps a chain can take: the
best case. A chunk stops once every chain has ended, so the time is counted per step run;
`projected_worst_case_s` adds the steps up to that worst case at the measured time per step: every
chain running all 5 subtasks to the step limit (a trained policy lies in between).
"""

from __future__ import annotations

import time

T_START = time.perf_counter()

import argparse  # noqa: E402
import contextlib  # noqa: E402
import dataclasses  # noqa: E402
import io  # noqa: E402
import re  # noqa: E402
import sys  # noqa: E402

import benchlib  # noqa: E402  (puts the repo root on sys.path)
import jax  # noqa: E402
import numpy as np  # noqa: E402

GOAL_S = 60.0


def _find_jitted(fn, names=("begin", "chunk"), depth=3) -> dict:
    """The evaluator's jitted programs, looked up by name in its (nested) closures."""
    found = {}
    for name, cell in zip(fn.__code__.co_freevars, fn.__closure__ or (), strict=False):
        obj = cell.cell_contents
        if name in names and hasattr(obj, "lower"):
            found[name] = obj
        elif callable(obj) and hasattr(obj, "__code__") and depth > 0:
            found = {**_find_jitted(obj, names, depth - 1), **found}
    return found


def _run_counting_steps(run, lead, key, setups):
    """run(*lead, key, ...) with its progress lines captured: (completed, control steps run)."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        completed = np.asarray(run(*lead, key, *setups, progress=True))
    steps = re.findall(r"steps (\d+)/", buf.getvalue())
    return completed, (int(steps[-1]) if steps else None)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-sequences", type=int, default=1000)
    p.add_argument("--max-steps", type=int, default=360)
    p.add_argument("--scene", default="D")
    p.add_argument("--impl", default=None, choices=("jax", "warp"))
    p.add_argument("--policy", default="network", choices=("network", "expert"))
    p.add_argument("--tiny", action="store_true", help="the tiny (CPU test) model")
    p.add_argument("--checkpoint", default=None, help="a policy checkpoint instead of random params")
    p.add_argument("--reps", type=int, default=0, help="steady runs after the first (new seeds)")
    p.add_argument("--no-precompile", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--profile", default=None, help="trace one more run (jax.profiler) into this directory")
    p.add_argument("--out", default=None)
    benchlib.add_cache_arg(p)
    args = p.parse_args(argv)
    cache = benchlib.enable_cache(args)
    t_imports = time.perf_counter()

    from rftf_jax import bc, evaluate, models, rollout
    from rftf_jax.envs import make_env

    import_s = time.perf_counter() - T_START
    t0 = time.perf_counter()
    phases = benchlib.Phases()
    with phases("env"):
        env = make_env(args.scene, impl=args.impl, batch=args.num_sequences)
    with phases("params"):
        if args.policy == "expert":
            from rftf_jax import experts

            init, act = experts.as_policy()
            mcfg, source = None, "scripted expert"
        else:
            if args.checkpoint:
                params, mcfg = bc.load_policy(args.checkpoint)
            else:
                mcfg = models.ModelConfig.tiny() if args.tiny else models.ModelConfig()
                params = models.init_policy(jax.random.PRNGKey(args.seed), mcfg)
            jax.block_until_ready(params)
            init, act = bc.greedy_policy(params, mcfg)
            source = args.checkpoint or "random-init"
    lead = ()  # the run's arguments before the key
    with phases("evaluator"):
        if args.policy == "network" and hasattr(evaluate, "make_chain_evaluator"):
            # parameters as an argument (one compile for every checkpoint), not as constants
            run = evaluate.make_chain_evaluator(env, lambda prm: bc.greedy_policy(prm, mcfg), args.max_steps)
            lead, evaluator = (params,), "make_chain_evaluator"
        else:
            run = evaluate.make_evaluator(env, init, act, max_steps=args.max_steps)
            evaluator = "make_evaluator"
    with phases("chains"):
        setups = evaluate.eval_setups(args.num_sequences, args.scene)
        jax.block_until_ready(setups)
    setup_s = time.perf_counter() - t0

    key = jax.random.PRNGKey(args.seed)
    compile_info = {"precompiled": False}
    before = benchlib.compile_snapshot()
    t0 = time.perf_counter()
    if not args.no_precompile:
        inner = _find_jitted(run)
        begin, chunk = inner.get("begin"), inner.get("chunk")
        if begin is not None and chunk is not None:
            # the same arguments as run() gives them (evaluate.py), so its calls find these programs;
            # make_evaluator's run passes () as the parameters
            prm = lead[0] if lead else ()
            keys, k_rest = evaluate.chain_keys(key, setups[0].shape[0])
            lengths = jax.device_put(np.full(setups[0].shape, evaluate.CHAIN_LENGTH, np.int32))
            phrasings = jax.device_put(np.full(setups[2].shape, -1, np.int32))
            begin_c = begin.lower(prm, keys, *setups, lengths, phrasings).compile()
            # the jitted call, not begin_c's: with committed parameters (a checkpoint's) its outputs are
            # committed as the run's are, and chunk's program is keyed on that too
            cs = begin(prm, keys, *setups, lengths, phrasings)
            chunk_c = chunk.lower(prm, cs, jax.random.split(k_rest)[1]).compile()
            compile_info = {
                "precompiled": True,
                "memory_planned": {
                    "begin": benchlib.compiled_memory(begin_c),
                    "chunk": benchlib.compiled_memory(chunk_c),
                },
            }
            del cs
        else:
            compile_info["note"] = (
                "evaluate.make_evaluator changed: begin/chunk not found; compiled in the run"
            )
    precompile_s = time.perf_counter() - t0
    compile_info["precompile_s"] = round(precompile_s, 3)
    compile_info["events"] = benchlib.compile_delta(before)

    benchlib.gate()
    before = benchlib.compile_snapshot()
    t0 = time.perf_counter()
    completed, steps = _run_counting_steps(run, lead, key, setups)
    run_s = time.perf_counter() - t0
    run_compiles = benchlib.compile_delta(before)
    end_to_end_s = time.perf_counter() - T_START - benchlib.GATE.waited_s
    if compile_info["precompiled"]:
        # Where the run compiled again (its jit cache did not see the ahead-of-time programs), the
        # precompile was extra work that eval.py would not do: leave it out of the end-to-end time.
        pre = compile_info["events"]["backend_compile_s"]
        compile_info["reused_by_run"] = run_compiles["backend_compile_s"] < 0.25 * pre
        if not compile_info["reused_by_run"]:
            end_to_end_s -= precompile_s
    summary = evaluate.summarize(completed, np.asarray(setups[2]))

    steady = []
    for r in range(args.reps):
        t0 = time.perf_counter()
        c2, n2 = _run_counting_steps(run, lead, jax.random.PRNGKey(args.seed + 1 + r), setups)
        steady.append({"run_s": round(time.perf_counter() - t0, 3), "steps": n2, "avg_len": float(c2.mean())})
    profile = None
    if args.profile:
        with jax.profiler.trace(args.profile, create_perfetto_trace=True):
            _run_counting_steps(run, lead, jax.random.PRNGKey(args.seed + 99), setups)
        profile = {"dir": args.profile, "summary": benchlib.summarize_trace(args.profile)}

    # The run's time less any compile in it, per control step it ran (a chunk is max_steps of them).
    exec_s = run_s - run_compiles["backend_compile_s"] - run_compiles["trace_s"] - run_compiles["to_mlir_s"]
    chunk_s = exec_s / steps * args.max_steps if steps else None
    env_steps = args.num_sequences * (steps or 0)
    worst_steps = rollout.SETTLE_STEPS + evaluate.CHAIN_LENGTH * args.max_steps
    worst_s = end_to_end_s + (worst_steps - steps) * chunk_s / args.max_steps if steps else None
    result = {
        "benchmark": "eval_chains",
        "meta": benchlib.meta(),
        "settings": {
            "compilation_cache": cache,
            "num_sequences": args.num_sequences,
            "max_steps": args.max_steps,
            "scene": args.scene,
            "impl": env.impl,
            "policy": args.policy,
            "params": source,
            "evaluator": evaluator,
            "model": dataclasses.asdict(mcfg) if mcfg else None,
            "seed": args.seed,
        },
        "notes": [
            "end_to_end_s: from process start (imports included) to the chains' results, compile "
            "included, less any wait for the runner's go (gate_wait_s).",
            "A chain ends at its first failed subtask; with random parameters that is the first, after "
            "the settling steps and max_steps more (best case). chunk_s is the time per step run times "
            "max_steps; projected_worst_case_s adds the steps up to settling + 5 * max_steps at that "
            "rate (all chains running every subtask to the step limit).",
        ],
        "timeline_s": {
            "imports": round(import_s, 3),
            "argparse_and_start": round(t_imports - T_START, 3),
            "setup (env, params, evaluator, chains)": round(setup_s, 3),
            "precompile": round(precompile_s, 3),
            "run": round(run_s, 3),
        },
        "setup_phases": phases.table,
        "compile": compile_info,
        "compile_in_run": run_compiles,
        "gate_wait_s": round(benchlib.GATE.waited_s, 3),
        "end_to_end_s": round(end_to_end_s, 3),
        "steps_run": steps,
        "chunks_run": None if steps is None else round(steps / args.max_steps, 3),
        "chunk_s": None if chunk_s is None else round(chunk_s, 3),
        "env_steps": env_steps,
        "env_steps_per_s": round(env_steps / exec_s, 1) if steps else None,
        "projected_worst_case_s": None if worst_s is None else round(worst_s, 3),
        "goal": {
            "target_s": GOAL_S,
            "end_to_end_met": end_to_end_s < GOAL_S,
            "worst_case_met": None if worst_s is None else worst_s < GOAL_S,
        },
        "steady_runs": steady,
        "memory_stats": benchlib.memory_stats(),
        "results": {k: v for k, v in summary.items() if k != "per_task"},
        "profile": profile,
    }
    print(
        f"{args.num_sequences} chains x {args.max_steps} steps: end to end {end_to_end_s:.1f} s "
        f"(imports {import_s:.1f}, setup {setup_s:.1f}, precompile {precompile_s:.1f}, run {run_s:.1f}; "
        f"{steps} steps, {chunk_s if chunk_s is None else round(chunk_s, 2)} s a chunk); "
        f"projected worst case {result['projected_worst_case_s']} s; avg len {summary['avg_len']:.3f}",
        file=sys.stderr,
        flush=True,
    )
    if args.out:
        benchlib.write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
