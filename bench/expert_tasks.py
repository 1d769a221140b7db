"""The scripted expert's success per task and scene (noise off): N episodes of every task that some
CALVIN initial state admits, in each scene, all in one batch, each from a random applicable initial
state, ending at success or after --max-steps steps.

    python bench/expert_tasks.py --episodes 50 --out expert_tasks.json      # the issue's table (GPU)
    python bench/expert_tasks.py --episodes 1 --scenes D --max-steps 5      # CPU check of the plumbing

Episodes run as chains of length 1 through the CALVIN evaluator (rftf_jax.evaluate), so a subtask's
rule is checked against the state its episode began in, exactly as in the long-horizon evaluation.
Tasks that no initial state admits (unstack_block, lift_*_block_drawer, place/stack from a lifted
block) need a prefix task and are left out here; `python train.py --stage demos` chains them.
Writes JSON (per scene and task: successes, episodes, rate) and prints a markdown table.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import benchlib  # puts the repo root on sys.path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=50, help="episodes per task and scene")
    p.add_argument("--scenes", default="ABCD")
    p.add_argument("--max-steps", type=int, default=360)
    p.add_argument("--impl", default=None, choices=("jax", "warp"))
    p.add_argument("--tasks", nargs="+", default=None, help="task names (default: every startable one)")
    p.add_argument("--ik-limit-passes", type=int, default=None, help="EnvConfig.ik_limit_passes (0: clip)")
    p.add_argument("--no-caps", action="store_true", help="JAX implementation without the XML's contact caps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    benchlib.add_solver_args(p)
    args = p.parse_args(argv)
    t_start = time.perf_counter()

    import jax
    import jax.numpy as jnp
    import numpy as np

    from rftf_jax import evaluate, experts, jaxcache
    from rftf_jax.envs import EnvConfig, make_env
    from rftf_jax.envs.playtable import PlaytableEnv
    from rftf_jax.tasks import symbolic

    jaxcache.enable()
    benchlib.check_scenes(p, args.scenes)
    tasks = None
    if args.tasks:
        unknown = [t for t in args.tasks if t not in symbolic.TASK_IDS]
        if unknown:
            p.error(f"unknown tasks {unknown}")
        tasks = [symbolic.TASK_IDS[t] for t in args.tasks]
    keys = jax.random.split(jax.random.PRNGKey(args.seed), len(args.scenes) + 1)
    parts = [
        evaluate.task_setups(k, args.episodes, [PlaytableEnv.scene_id(s)], tasks, split="eval")
        for k, s in zip(keys[1:], args.scenes, strict=True)
    ]
    setups = [jnp.concatenate(x) for x in zip(*parts, strict=True)]
    scene_ids, codes, tasks, lengths, phrasings = evaluate.single_task_chains(*setups)
    cfg = EnvConfig(contact_caps=not args.no_caps, **benchlib.solver_overrides(args))
    if args.ik_limit_passes is not None:
        cfg = dataclasses.replace(cfg, ik_limit_passes=args.ik_limit_passes)
    env = make_env(args.scenes, impl=args.impl, config=cfg, batch=scene_ids.shape[0])
    run = evaluate.make_evaluator(env, *experts.as_policy(), max_steps=args.max_steps)
    t0 = time.perf_counter()
    done, diverged = run(
        keys[0], scene_ids, codes, tasks, progress=True, lengths=lengths, phrasings=phrasings,
        with_diverged=True,
    )  # fmt: skip
    run_s = time.perf_counter() - t0
    success, diverged = np.asarray(done) >= 1, np.asarray(diverged)
    sid, tid = np.asarray(scene_ids), np.asarray(tasks[:, 0])
    table = {}
    for s in args.scenes:
        rows = {}
        for t in np.unique(tid):
            m = (sid == PlaytableEnv.scene_id(s)) & (tid == t)
            rows[symbolic.TASK_NAMES[t]] = {
                "successes": int(success[m].sum()),
                "episodes": int(m.sum()),
                "rate": float(success[m].mean()),
                "diverged": int(diverged[m].sum()),
            }
        table[s] = rows
    result = {
        "benchmark": "expert_tasks",
        "meta": benchlib.meta(),
        "device": str(jax.devices()[0].device_kind),
        "impl": env.impl,
        "settings": {
            "episodes": args.episodes,
            "scenes": args.scenes,
            "max_steps": args.max_steps,
            "contact_caps": not args.no_caps,
            "solver": {k: getattr(env.mj_model.opt, k) for k in ("iterations", "ls_iterations", "tolerance")},
        },
        "seed": args.seed,
        "run_s_with_compile": round(run_s, 1),
        "wall_s": round(time.perf_counter() - t_start, 1),
        "tasks_at_least_90": {
            s: int(sum(r["rate"] >= 0.9 for r in rows.values())) for s, rows in table.items()
        },
        "per_scene": table,
    }
    names = list(next(iter(table.values())))
    print("| task | " + " | ".join(args.scenes) + " |")
    print("|---" * (len(args.scenes) + 1) + "|")
    for n in names:
        print(f"| {n} | " + " | ".join(f"{table[s][n]['rate']:.2f}" for s in args.scenes) + " |")
    print(f"tasks >= 0.90: {result['tasks_at_least_90']} of {len(names)}; wall {result['wall_s']} s")
    if args.out:
        benchlib.write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
