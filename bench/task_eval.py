"""Single-task success of a policy checkpoint: N episodes of every task that a CALVIN initial state
admits (or of --tasks), each from a random such state in a random scene of --env, with a random
phrasing of --split, all in one batch; the pipeline's `tasks-*` step (rftf_jax/pipeline.py) for any
checkpoint, at any size.

    python bench/task_eval.py --checkpoint results/paper/bc --env D --episodes 4 --out task_eval.json

Prints the per-task table and writes JSON (per-task rates, the mean over tasks, diverged episodes,
and each episode's success in the setups' order: the setups and keys depend only on --seed,
--episodes, --env, --tasks and --split, so two checkpoints' files pair episode by episode).
--sample draws the actions from the policy's distribution instead of acting greedily.
"""

from __future__ import annotations

import argparse
import sys
import time

import benchlib  # puts the repo root on sys.path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="policy checkpoint (bc or ppo stage)")
    p.add_argument("--env", default="D", help="scenes, a subset of ABCD")
    p.add_argument("--episodes", type=int, default=4, help="episodes per task")
    p.add_argument("--tasks", nargs="+", default=None, help="task names (default: all startable)")
    p.add_argument("--split", default="eval", choices=("eval", "train"), help="phrasings")
    p.add_argument("--max-steps", type=int, default=360)
    p.add_argument("--sample", action="store_true", help="sampled actions (default: greedy)")
    p.add_argument(
        "--raw", action="store_true", help="a BC run with ema_decay: its last parameters, not the average"
    )
    p.add_argument("--impl", default=None, choices=("jax", "warp"))
    p.add_argument("--seed", type=int, default=0, help="as the pipeline's tasks-* steps (seed + 17, + 18)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    t0 = time.perf_counter()

    import jax

    from rftf_jax import bc, evaluate, jaxcache
    from rftf_jax.envs import PlaytableEnv, layouts, make_env
    from rftf_jax.tasks import symbolic

    jaxcache.enable()
    try:
        scenes = layouts.parse_scenes(args.env)
        symbolic.task_mask(None if args.tasks is None else tuple(args.tasks))
        params, mcfg = bc.load_policy(args.checkpoint, ema=not args.raw)
    except (ValueError, FileNotFoundError) as err:
        p.error(str(err))
    task_ids = None if args.tasks is None else [symbolic.TASK_IDS[t] for t in args.tasks]
    ids = [PlaytableEnv.scene_id(s) for s in scenes]
    key = jax.random.PRNGKey(args.seed + 17)
    setups = evaluate.task_setups(key, args.episodes, ids, task_ids, args.split)
    n = int(setups[2].shape[0])
    env = make_env(scenes, impl=args.impl, batch=n)
    policy_fn = lambda prm: bc.policy(prm, mcfg, sample=args.sample)  # noqa: E731
    run = evaluate.make_chain_evaluator(env, policy_fn, args.max_steps)
    t_run = time.perf_counter()
    summary = evaluate.single_task_success(
        run, params, jax.random.PRNGKey(args.seed + 18), setups, progress=True
    )
    result = {
        "benchmark": "task_eval",
        "meta": benchlib.meta(),
        "settings": vars(args) | {"impl": env.impl},
        **summary,
        "run_s_with_compile": round(time.perf_counter() - t_run, 1),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    print("| task | success |\n|---|---|")
    for t, rate in summary["per_task"].items():
        print(f"| {t} | {rate:.2f} |")
    mean, div = summary["mean_task_success"], result["diverged"]
    print(f"mean over tasks {mean:.3f} ({n} episodes, {div} diverged); wall {result['wall_s']} s")
    if args.out:
        benchlib.write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
