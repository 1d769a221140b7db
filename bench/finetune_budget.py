"""The paper's fine-tuning budget, end to end: `--episodes` episodes of RFTF fine-tuning (iterations of
--num-envs envs), timed from process start (imports, env, params, compile, the iterations).

    python bench/finetune_budget.py --episodes 1000 --num-envs 1000 --horizon 360 --out budget.json
    python bench/finetune_budget.py --tiny --episodes 2 --num-envs 2 --horizon 3 --out /tmp/b.json

The iteration is finetune.make_train_iteration, compiled ahead of time (so the compile is timed apart),
then called ceil(episodes / num_envs) times with the KL-coefficient update between calls, as
finetune.train_ppo does; train_ppo's checkpointing and logging are left out. Parameters are randomly
initialised (or --checkpoint): episodes end at success, which random parameters rarely reach, so every
episode runs the full horizon, the worst case.
"""

from __future__ import annotations

import time

T_START = time.perf_counter()

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402

import benchlib  # noqa: E402  (puts the repo root on sys.path)
import jax  # noqa: E402

GOAL_S = 60.0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--num-envs", type=int, default=1000)
    p.add_argument("--horizon", type=int, default=360)
    p.add_argument("--scenes", default="D", help="scenes to fine-tune in (the paper's D, or ABC)")
    p.add_argument("--impl", default=None, choices=("jax", "warp"))
    p.add_argument("--tiny", action="store_true", help="the tiny (CPU test) model")
    p.add_argument("--checkpoint", default=None, help="a policy checkpoint instead of random params")
    p.add_argument("--epochs", type=int, default=None)
    p.add_argument("--minibatches", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--profile", default=None, help="trace one more iteration (jax.profiler) into this dir")
    p.add_argument("--out", default=None)
    benchlib.add_cache_arg(p)
    args = p.parse_args(argv)
    cache = benchlib.enable_cache(args)

    from pipeline import minibatches_for

    from rftf_jax import finetune, models
    from rftf_jax.envs import PlaytableEnv, make_env

    import_s = time.perf_counter() - T_START
    t0 = time.perf_counter()
    phases = benchlib.Phases()
    with phases("env"):
        env = make_env(args.scenes, impl=args.impl, batch=args.num_envs)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(args.seed), 3)
    with phases("params"):
        if args.checkpoint:
            from rftf_jax import bc

            policy, mcfg = bc.load_policy(args.checkpoint)
        else:
            mcfg = models.ModelConfig.tiny() if args.tiny else models.ModelConfig()
            policy = models.init_policy(k1, mcfg)
        value = models.init_value_from_policy(k2, policy, mcfg)
        jax.block_until_ready((policy, value))
    base = finetune.FinetuneConfig()
    n = args.num_envs * args.horizon
    cfg = finetune.FinetuneConfig(
        num_envs=args.num_envs,
        horizon=args.horizon,
        epochs=args.epochs or base.epochs,
        minibatches=minibatches_for(n, args.minibatches or base.minibatches, None),
    )
    scene_ids = [PlaytableEnv.scene_id(s) for s in env.scenes]
    with phases("iteration"):
        step = finetune.make_train_iteration(env, cfg, mcfg, scene_ids)
    with phases("state"):
        state = finetune.init_state(cfg, policy, value, k3)
        jax.block_until_ready(state)
    setup_s = time.perf_counter() - t0

    before = benchlib.compile_snapshot()
    t0 = time.perf_counter()
    lowered = step.lower(state)
    lower_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    compile_events = benchlib.compile_delta(before)

    benchlib.gate()
    iterations = math.ceil(args.episodes / args.num_envs)
    rows = []
    t_run = time.perf_counter()
    for _ in range(iterations):
        t0 = time.perf_counter()
        state, metrics = compiled(state)
        m = finetune.scalars(metrics)  # waits for the iteration
        state = finetune.adapt_kl(state, m["kl"], cfg)
        m["iteration_s"] = round(time.perf_counter() - t0, 3)
        rows.append(m)
    jax.block_until_ready(state)
    run_s = time.perf_counter() - t_run
    end_to_end_s = time.perf_counter() - T_START - benchlib.GATE.waited_s
    profile = None
    if args.profile:
        with jax.profiler.trace(args.profile, create_perfetto_trace=True):
            state, metrics = compiled(state)
            jax.block_until_ready(metrics)
        profile = {"dir": args.profile, "summary": benchlib.summarize_trace(args.profile)}
    env_steps = int(sum(r["env_steps"] for r in rows))
    result = {
        "benchmark": "finetune_budget",
        "meta": benchlib.meta(),
        "settings": {
            "compilation_cache": cache,
            "episodes": iterations * args.num_envs,
            "episodes_asked": args.episodes,
            "iterations": iterations,
            "scenes": env.scenes,
            "impl": env.impl,
            "finetune_config": dataclasses.asdict(cfg),
            "model": dataclasses.asdict(mcfg),
            "params": args.checkpoint or "random-init",
            "seed": args.seed,
        },
        "notes": [
            "end_to_end_s: from process start (imports included) to the last iteration's results, compile "
            "included, less any wait for the runner's go (gate_wait_s); no checkpointing.",
            "Random parameters rarely succeed, so the episodes run the full horizon (the worst case).",
        ],
        "timeline_s": {
            "imports": round(import_s, 3),
            "setup (env, params, state)": round(setup_s, 3),
            "lower": round(lower_s, 3),
            "compile": round(compile_s, 3),
            "run": round(run_s, 3),
        },
        "setup_phases": phases.table,
        "compile_events": compile_events,
        "gate_wait_s": round(benchlib.GATE.waited_s, 3),
        "end_to_end_s": round(end_to_end_s, 3),
        "env_steps": env_steps,
        "env_steps_per_s_run": round(env_steps / run_s, 1),
        "episodes_per_s_end_to_end": round(iterations * args.num_envs / end_to_end_s, 2),
        "goal": {"target_s": GOAL_S, "met": end_to_end_s < GOAL_S},
        "memory_planned": benchlib.compiled_memory(compiled),
        "memory_stats": benchlib.memory_stats(),
        "iterations": rows,
        "profile": profile,
    }
    print(
        f"{iterations * args.num_envs} episodes ({iterations} x {args.num_envs} envs, "
        f"horizon {args.horizon}): "
        f"end to end {end_to_end_s:.1f} s (imports {import_s:.1f}, setup {setup_s:.1f}, lower {lower_s:.1f}, "
        f"compile {compile_s:.1f}, run {run_s:.1f}); {env_steps / run_s:,.0f} env steps/s in the run",
        file=sys.stderr,
        flush=True,
    )
    if args.out:
        benchlib.write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
