"""Throughput of the fine-tuning pipeline stage by stage, at the same batch and horizon, in env steps/s.

    physics    mjx.step only (bench/physics.py's scan): horizon x n_substeps physics steps per env, no
               IK, policy or bookkeeping. env steps/s = num_envs * horizon / time.
    env        rftf_jax.rollout with uniform random actions and no network: reset, IK, the substeps,
               the kinematics refresh, task info, the success rule, padding.
    rollout    the same with the fine-tuning policy in the loop (policy_apply + sample_action each step,
               as in finetune.py).
    value      value_apply over all num_envs x (horizon + 1) states of an iteration in one batch, as
               finetune.py scores them (env steps/s = num_envs * horizon / time).
    iteration  finetune.make_train_iteration: sampling, rollout, value scoring, rewards, advantages,
               old and reference log-probs, epochs x minibatches PPO updates (env steps from its
               metrics).

Each is compiled ahead of time (lower and compile timed apart), run once, then up to --reps more times
(see bench/benchlib.py). Episodes end at success; with randomly initialised parameters (the default;
--checkpoint loads a policy) a success is rare, so nearly every episode runs the full horizon: the worst
case for throughput. The JSON holds device, versions, settings, one row per (benchmark, num_envs) with
compile time and memory, and a summary (ratios to physics, the time split of an iteration, the sweep).

    python bench/pipeline.py --num-envs 4096 --horizon 100 --out pipeline.json          # all five
    python bench/pipeline.py --what iteration --num-envs 4096 --horizon 100 --out it.json
    python bench/pipeline.py --what physics,iteration --sweep 1024,4096,16384,32768 --horizon 25 \\
        --parallel-compile --out sweep.json                                                # for plot.py
    python bench/pipeline.py --tiny --num-envs 2 --horizon 3 --out /tmp/p.json             # CPU check

--parallel-compile runs every (benchmark, num_envs) in its own process, compiles them all at once and
times them one at a time; --isolate runs them one process after another; --profile DIR traces one more
call of each benchmark (jax.profiler) and adds a summary of where the time went.
"""

from __future__ import annotations

import time

T_START = time.perf_counter()

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import benchlib  # noqa: E402  (puts the repo root on sys.path)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

WHATS = ("physics", "env", "rollout", "value", "iteration")
GOAL_RATIO = 0.75

NOTES = [
    "Episodes end at success. With randomly initialised parameters a success is rare, so nearly every "
    "episode runs the full horizon: the worst case for throughput. env_steps counts the steps taken "
    "(Episodes.length, or the iteration's env_steps metric); a vmapped batch computes all "
    "num_envs x horizon steps either way.",
    "physics: mjx.step only (no IK, policy or bookkeeping), horizon x n_substeps physics steps an env.",
    "env: the rollout with uniform random actions and no network; rollout: with the fine-tuning policy.",
    "value: one batch of num_envs x (horizon + 1) states, as finetune.py scores them.",
    "compile_overhead_s = lower_s + compile_s + first_call_s - best_s; memory_planned is XLA's plan for "
    "the program, memory_stats the process's allocator (peak over the process; None on the CPU).",
]


@dataclasses.dataclass
class Ctx:
    env: object
    mcfg: object
    policy: dict
    value: dict
    scene_ids: jax.Array
    table: jax.Array
    phr_ids: jax.Array
    phr_counts: jax.Array
    codes: jax.Array
    applicable: jax.Array
    policy_source: str
    seed: int


def make_ctx(
    scenes: str = "ABCD",
    impl: str | None = None,
    tiny: bool = False,
    checkpoint=None,
    seed=0,
    batch=None,
    env_overrides: dict | None = None,
):
    from rftf_jax import models
    from rftf_jax.envs import EnvConfig, PlaytableEnv, make_env
    from rftf_jax.tasks import instructions, symbolic

    env = make_env(scenes, impl=impl, config=EnvConfig(**(env_overrides or {})), batch=batch)
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    if checkpoint:
        from rftf_jax import bc

        policy, mcfg = bc.load_policy(checkpoint)
    else:
        mcfg = models.ModelConfig.tiny() if tiny else models.ModelConfig()
        policy = models.init_policy(k1, mcfg)
    value = models.init_value_from_policy(k2, policy, mcfg)
    phr_ids, phr_counts = (jnp.asarray(x) for x in instructions.phrasing_index("train"))
    return Ctx(
        env=env,
        mcfg=mcfg,
        policy=policy,
        value=value,
        scene_ids=jnp.asarray([PlaytableEnv.scene_id(s) for s in env.scenes], jnp.int32),
        table=jnp.asarray(instructions.embedding_table()),
        phr_ids=phr_ids,
        phr_counts=phr_counts,
        codes=jnp.asarray(symbolic.initial_state_codes()),
        applicable=jnp.asarray(symbolic.initial_applicability_table()),
        policy_source=str(checkpoint) if checkpoint else "random-init",
        seed=seed,
    )


def settings_of(ctx: Ctx) -> dict:
    return {
        "scenes": ctx.env.scenes,
        "impl": ctx.env.impl,
        "n_substeps": ctx.env.n_substeps,
        "timestep": float(ctx.env.mj_model.opt.timestep),
        "env_config": dataclasses.asdict(ctx.env.config),
        "model": dataclasses.asdict(ctx.mcfg),
        "num_params": int(sum(x.size for x in jax.tree.leaves(ctx.policy))),
        "policy": ctx.policy_source,
        "seed": ctx.seed,
    }


def episode_setups(ctx: Ctx, num_envs: int, key):
    """What finetune.py samples for an iteration: scenes, initial state codes, tasks, phrasings [B]."""
    from rftf_jax.tasks import instructions, symbolic

    @jax.jit
    def sample(key):
        k_setup, k_scene, k_phr = jax.random.split(key, 3)
        idx, task = symbolic.sample_task_pairs(k_setup, num_envs, ctx.codes, ctx.applicable)
        scenes = jax.random.choice(k_scene, ctx.scene_ids, (num_envs,))
        phrasing = instructions.sample_phrasing_ids(k_phr, task, ctx.phr_ids, ctx.phr_counts)
        return scenes, ctx.codes[idx], task, phrasing

    return sample(key)


def network_policy(ctx: Ctx, params):
    """finetune.py's rollout policy: a stochastic action from the current params each step."""
    from rftf_jax import bc

    return bc.policy(params, ctx.mcfg, sample=True)


def random_policy(action_size: int):
    def init(key, task_id, state):
        return ()

    def act(key, task_id, phrasing_id, s, carry):
        return jax.random.uniform(key, (action_size,), minval=-1.0, maxval=1.0), carry

    return init, act


def _finite(tree) -> bool:
    return bool(all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(tree)))


def minibatches_for(n_steps: int, default: int, max_minibatch: int | None) -> int:
    """Minibatches for an iteration of n_steps: `default` if it divides n_steps, else the largest
    divisor below it; with max_minibatch, the fewest (at least that many) that divide n_steps into
    minibatches of at most max_minibatch steps."""
    want = max(default, math.ceil(n_steps / max_minibatch)) if max_minibatch else default
    if max_minibatch:
        m = want
        while n_steps % m:
            m += 1
        return m
    return max(d for d in range(1, want + 1) if n_steps % d == 0)


def bench_one(ctx: Ctx, what: str, num_envs: int, horizon: int, opts: dict) -> dict:
    """One benchmark at one size: its row (see the module docstring)."""
    from rftf_jax import finetune, models, rollout

    env, b, t = ctx.env, num_envs, horizon
    key = jax.random.PRNGKey(ctx.seed + 7)
    timing = dict(reps=opts.get("reps", 2), max_timed_s=opts.get("max_timed_s", 10.0))
    prof = opts.get("profile")
    if prof:
        timing["profile_dir"] = str(Path(prof) / f"{what}_{b}x{t}")
    t_setup = time.perf_counter()
    extra = {}
    if what == "physics":
        import physics

        ids, data = physics.initial_states(env, b, ctx.seed)
        fn = physics.mjx_rollout_fn(env, t * env.n_substeps)
        args = (ids, data)
        setup_s = benchlib.since(t_setup)
        row = benchlib.time_program(
            fn,
            args,
            count=lambda out: b * t,
            next_args=lambda out, a: (a[0], out),
            check=lambda out: {"finite": _finite(out.qpos)},
            **timing,
        )
        row["physics_steps_per_s"] = round(b * t * env.n_substeps / row["best_s"], 1)
    elif what in ("env", "rollout"):
        fixed = random_policy(env.action_size) if what == "env" else None
        setups = episode_setups(ctx, b, jax.random.PRNGKey(ctx.seed + 1))

        def run(params, key, scenes, codes, tasks, phrasings):
            init, act = fixed or network_policy(ctx, params)
            eps, final = rollout.rollout(env, init, act, key, scenes, codes, tasks, phrasings, t)
            return eps, final.obs

        fn = jax.jit(run)
        args = (ctx.policy, key, *setups)
        setup_s = benchlib.since(t_setup)
        row = benchlib.time_program(
            fn,
            args,
            count=lambda out: int(out[0].length.sum()),
            next_args=lambda out, a: (a[0], jax.random.split(a[1])[0], *a[2:]),
            check=lambda out: {
                "finite": _finite((out[0].robot_obs, out[0].scene_obs)),
                "success_rate": float(out[0].success.mean()),
                "episode_length": float(out[0].length.mean()),
                "computed_env_steps": b * t,
            },
            **timing,
        )
    elif what == "value":
        mcfg = ctx.mcfg
        ks = jax.random.split(key, 4)
        _, _, _, phrasing = episode_setups(ctx, b, jax.random.PRNGKey(ctx.seed + 1))
        instr = ctx.table[phrasing]
        obs = [jax.random.normal(k, (b, t + 1, d)) for k, d in zip(ks[1:], (15, 24, 12), strict=True)]
        fn = jax.jit(
            lambda vp, i, r, s, lay: models.value_apply(
                vp, models.PolicyInput.flatten_frames(i, r, s, lay), mcfg
            )
        )
        args = (ctx.value, instr, *obs)
        setup_s = benchlib.since(t_setup)
        row = benchlib.time_program(
            fn, args, count=lambda out: b * t, check=lambda out: {"finite": _finite(out)}, **timing
        )
        row["states_per_s"] = round(b * (t + 1) / row["best_s"], 1)
    elif what == "iteration":
        base = finetune.FinetuneConfig()
        n = b * t
        cfg = finetune.FinetuneConfig(
            num_envs=b,
            horizon=t,
            epochs=opts.get("epochs") or base.epochs,
            minibatches=minibatches_for(
                n, opts.get("minibatches") or base.minibatches, opts.get("max_minibatch")
            ),
        )
        step = finetune.make_train_iteration(env, cfg, ctx.mcfg, [int(s) for s in ctx.scene_ids])
        state = finetune.init_state(cfg, ctx.policy, ctx.value, key)
        setup_s = benchlib.since(t_setup)
        extra["finetune_config"] = dataclasses.asdict(cfg)
        row = benchlib.time_program(
            step,
            (state,),
            count=lambda out: int(out[1]["env_steps"]),
            next_args=lambda out, a: (out[0],),
            check=lambda out: {
                "metrics": finetune.scalars(out[1]),
                "finite": bool(all(np.isfinite(v) for v in finetune.scalars(out[1]).values())),
                "computed_env_steps": n,
            },
            **timing,
        )
    else:
        raise ValueError(f"unknown benchmark {what!r}; choose from {', '.join(WHATS)}")
    out = {"what": what, "num_envs": b, "horizon": t, "setup_s": setup_s, **row, **extra}
    print(
        f"{what:>9} {b:>6} x {t:<4} {out['env_steps_per_s']:>12,.0f} env steps/s  "
        f"(best {out['best_s']} s, compile {out['compile_s']} s, lower {out['lower_s']} s)",
        file=sys.stderr,
        flush=True,
    )
    return out


# ---------------------------------------------------------------------------------------------------
# Summary


def summarize(rows: list[dict]) -> dict:
    """Ratios to physics and the split of an iteration for every (num_envs, horizon) with those rows;
    the throughput curves by benchmark and horizon (the sweep)."""
    groups: dict[tuple, dict] = {}
    for r in rows:
        groups.setdefault((r["num_envs"], r["horizon"]), {})[r["what"]] = r
    by_size = {}
    for (b, t), g in sorted(groups.items()):
        s = {"env_steps_per_s": {w: g[w]["env_steps_per_s"] for w in WHATS if w in g}}
        if "physics" in g:
            p = g["physics"]["env_steps_per_s"]
            s["ratio_to_physics"] = {
                w: round(g[w]["env_steps_per_s"] / p, 3) for w in WHATS if w in g and w != "physics"
            }
            if "iteration" in g:
                ratio = s["ratio_to_physics"]["iteration"]
                s["goal_iteration_vs_physics"] = {
                    "target": GOAL_RATIO,
                    "ratio": ratio,
                    "met": ratio >= GOAL_RATIO,
                }
        if "iteration" in g:
            it = g["iteration"]["best_s"]
            split = {"iteration_s": it}
            for w in ("physics", "env", "rollout", "value"):
                if w in g:
                    # the same B x T steps as one iteration (steps taken may differ slightly)
                    split[f"{w}_s"] = round(g[w]["best_s"], 4)
            if "rollout" in g and "value" in g:
                split["rest_s (logp old/ref, PPO updates, rewards)"] = round(
                    it - g["rollout"]["best_s"] - g["value"]["best_s"], 4
                )
            s["iteration_split"] = split
        s["compile_s"] = {w: g[w]["compile_s"] for w in WHATS if w in g}
        s["planned_peak_gb"] = {
            w: round(g[w]["memory_planned"]["planned_peak_bytes"] / 1e9, 3)
            for w in WHATS
            if w in g and g[w].get("memory_planned")
        }
        by_size[f"{b}x{t}"] = s
    curves: dict[str, dict[str, list]] = {}
    for r in sorted(rows, key=lambda r: r["num_envs"]):
        curves.setdefault(f"horizon_{r['horizon']}", {}).setdefault(r["what"], []).append(
            [r["num_envs"], r["env_steps_per_s"]]
        )
    return {"by_size": by_size, "curves": curves}


def print_table(rows: list[dict]) -> None:
    print("\n| what | envs | horizon | env steps/s | best call (s) | compile (s) | planned peak (GB) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        mem = r.get("memory_planned") or {}
        peak = mem.get("planned_peak_bytes")
        print(
            f"| {r['what']} | {r['num_envs']} | {r['horizon']} | {r['env_steps_per_s']:,.0f} | "
            f"{r['best_s']} | {r['compile_s']} | {'-' if peak is None else round(peak / 1e9, 2)} |"
        )


# ---------------------------------------------------------------------------------------------------
# Jobs (one process per benchmark and size)


def common_argv(args) -> list[str]:
    out = ["--reps", str(args.reps), "--max-timed-s", str(args.max_timed_s), "--scenes", args.scenes]
    out += ["--seed", str(args.seed)]
    for flag in ("impl", "checkpoint", "epochs", "minibatches", "max_minibatch", "profile"):
        v = getattr(args, flag)
        if v is not None:
            out += [f"--{flag.replace('_', '-')}", str(v)]
    if args.tiny:
        out.append("--tiny")
    return out + benchlib.solver_argv(args)


def job(what: str, num_envs: int, horizon: int, extra_argv: list[str], tmp_dir: str, tag: str = ""):
    name = f"{what}_{num_envs}x{horizon}{tag}"
    out = str(Path(tmp_dir) / f"{name}.json")
    argv = [str(Path(__file__).resolve()), "--what", what, "--num-envs", str(num_envs)]
    argv += ["--horizon", str(horizon), *extra_argv, "--out", out]
    return benchlib.Job(name, argv, out)


def merge(jobs, statuses, parallel: bool) -> dict:
    """One result from the jobs' JSON files (rows in job order) and the runner's statuses."""
    import json

    rows, first = [], None
    for j, st in zip(jobs, statuses, strict=True):
        if st["state"] != "ok":
            continue
        with open(j.out) as f:
            res = json.load(f)
        first = first or res
        for r in res["rows"]:
            r["job"] = j.name
            if parallel:
                r["compiled_alongside"] = len(jobs) - 1
            if st.get("gpu_memory_sampled"):
                r["gpu_memory_sampled"] = st["gpu_memory_sampled"]
            rows.append(r)
    result = {
        "benchmark": "pipeline",
        "meta": (first or {}).get("meta"),  # (not benchlib.meta(): the runner must not take the GPU)
        "settings": (first or {}).get("settings"),
        "mode": "parallel-compile" if parallel else "isolated",
        "notes": NOTES
        + (
            [
                "parallel-compile: all jobs compiled at once (compile_s is contended: an upper bound), then "
                "ran one at a time, alone on the device, with XLA's platform allocator."
            ]
            if parallel
            else []
        ),
        "rows": rows,
        "summary": summarize(rows),
        "jobs": [{k: v for k, v in st.items() if k != "argv"} for st in statuses],
    }
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--what", default=None, help=f"comma list of {','.join(WHATS)} (default: all)")
    p.add_argument("--num-envs", type=int, default=4096)
    p.add_argument("--horizon", type=int, default=100)
    p.add_argument("--sweep", default=None, help="comma list of num_envs (replaces --num-envs)")
    p.add_argument("--reps", type=int, default=2, help="steady calls after the first, at most")
    p.add_argument("--max-timed-s", type=float, default=10.0, help="stop the reps once calls add up to this")
    p.add_argument("--scenes", default="ABCD")
    p.add_argument("--impl", default=None, choices=("jax", "warp"))
    p.add_argument("--tiny", action="store_true", help="the tiny (CPU test) model")
    p.add_argument("--checkpoint", default=None, help="a policy checkpoint instead of random params")
    p.add_argument("--epochs", type=int, default=None, help="iteration: PPO epochs (FinetuneConfig's)")
    p.add_argument("--minibatches", type=int, default=None, help="iteration: minibatches (FinetuneConfig's)")
    p.add_argument("--max-minibatch", type=int, default=None, help="iteration: more minibatches above this")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--profile", default=None, help="trace one more call of each benchmark into DIR/<what>_<B>x<T>"
    )
    p.add_argument("--parallel-compile", action="store_true", help="a process each, compiled at once")
    p.add_argument("--isolate", action="store_true", help="a process each, one after another")
    p.add_argument("--deadline", type=float, default=None, help="runner: start no job after this (s)")
    p.add_argument("--out", default=None)
    benchlib.add_solver_args(p)
    args = p.parse_args(argv)
    whats = (args.what or ",".join(WHATS)).split(",")
    for w in whats:
        if w not in WHATS:
            p.error(f"unknown benchmark {w!r}; choose from {', '.join(WHATS)}")
    sizes = [int(x) for x in args.sweep.split(",")] if args.sweep else [args.num_envs]

    if args.parallel_compile or args.isolate:
        with tempfile.TemporaryDirectory(prefix="bench_jobs_") as tmp:
            jobs = [job(w, b, args.horizon, common_argv(args), tmp) for b in sizes for w in whats]
            statuses = benchlib.run_jobs(
                jobs, log_dir=tmp, parallel=args.parallel_compile, deadline_s=args.deadline
            )
            result = merge(jobs, statuses, args.parallel_compile)
    else:
        ctx = make_ctx(
            args.scenes,
            args.impl,
            args.tiny,
            args.checkpoint,
            args.seed,
            batch=max(sizes),
            env_overrides=benchlib.solver_overrides(args),
        )
        opts = vars(args)
        result = {
            "benchmark": "pipeline",
            "meta": benchlib.meta(),
            "settings": {**settings_of(ctx), "reps": args.reps, "max_timed_s": args.max_timed_s},
            "mode": "in-process",
            "notes": NOTES,
            "rows": [],
        }
        for b in sizes:
            for w in whats:
                try:
                    result["rows"].append(bench_one(ctx, w, b, args.horizon, opts))
                except Exception as err:  # an OOM at one size must not lose the others
                    if os.environ.get(benchlib.GATE_ENV) == "1" or len(sizes) * len(whats) == 1:
                        raise
                    result.setdefault("errors", []).append(
                        {"what": w, "num_envs": b, "error": repr(err)[:2000]}
                    )
                    print(f"{w} at {b} envs failed: {err!r}"[:2000], file=sys.stderr, flush=True)
                result["summary"] = summarize(result["rows"])
                result["process_s"] = benchlib.since(T_START)
                if args.out:
                    benchlib.write_json(args.out, result)
    print_table(result["rows"])
    for size, s in result["summary"]["by_size"].items():
        if "ratio_to_physics" in s:
            print(f"{size}: ratio to physics {s['ratio_to_physics']}")
    if args.out:
        benchlib.write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
