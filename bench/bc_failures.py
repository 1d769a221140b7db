"""Where does a policy fail on a block task? Greedy single-task episodes, then per-episode facts read
off the trajectory: how close the tcp came to the task's block, when the gripper first closed and how
far from the block, the narrowest grip, how high the block rose, and the tcp's yaw.

    python bench/bc_failures.py --checkpoint runs/bc_check/bc_rel_... --task lift_red_block_table

Prints one line per episode and writes --out (JSON) if given. ~3 min on 2 CPU cores for 12 episodes.
"""

from __future__ import annotations

import argparse
import sys

import benchlib  # puts the repo root on sys.path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="a BC (or fine-tuned) policy checkpoint")
    p.add_argument("--task", required=True, help="a block task, e.g. lift_red_block_table")
    p.add_argument("--scene", default="A")
    p.add_argument("--episodes", type=int, default=12)
    p.add_argument("--horizon", type=int, default=360)
    p.add_argument("--split", default="train", choices=("train", "eval"), help="instruction phrasings")
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--impl", default=None, choices=("jax", "warp"))
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    import jax
    import numpy as np

    from rftf_jax import bc, evaluate, jaxcache, rollout
    from rftf_jax.demos import COLORS
    from rftf_jax.envs import PlaytableEnv, make_env
    from rftf_jax.models import NUM_FIXTURES
    from rftf_jax.tasks import symbolic

    jaxcache.enable()
    colors = [c for c in COLORS if f"_{c}_" in args.task]
    if args.task not in symbolic.TASK_IDS or not colors:
        p.error(f"{args.task!r} is not a block task")
    try:
        params, mcfg = bc.load_policy(args.checkpoint)
    except (FileNotFoundError, ValueError) as err:
        p.error(str(err))
    env = make_env(args.scene, impl=args.impl)
    run = rollout.make_rollout(env, *bc.greedy_policy(params, mcfg), args.horizon)
    setups = evaluate.task_setups(
        jax.random.PRNGKey(args.seed), args.episodes, [PlaytableEnv.scene_id(args.scene)],
        [symbolic.TASK_IDS[args.task]], split=args.split,
    )  # fmt: skip
    eps = jax.tree.map(np.asarray, run(jax.random.PRNGKey(args.seed + 1), *setups)[0])
    b0 = NUM_FIXTURES + 6 * COLORS.index(colors[0])  # the block's scene_obs: pos (3), euler (3)
    rows = []
    for i in range(args.episodes):
        n = int(eps.length[i])
        robot, scene, grip = eps.robot_obs[i, : n + 1], eps.scene_obs[i, : n + 1], eps.actions[i, :n, -1]
        block = scene[:, b0 : b0 + 3]
        dist = np.linalg.norm(robot[:, :3] - block, axis=-1)
        closed = grip < 0
        t_close = int(np.argmax(closed)) if closed.any() else None
        rows.append({
            "success": bool(eps.success[i]), "length": n,
            "min_dist": round(float(dist.min()), 4), "t_min_dist": int(dist.argmin()),
            "t_first_close": t_close,
            "dist_at_close": None if t_close is None else round(float(dist[t_close]), 4),
            "close_steps": int(closed.sum()), "min_grip_width": round(float(robot[:, 6].min()), 4),
            "block_rise": round(float(block[:, 2].max() - block[0, 2]), 4),
            "tcp_yaw_start": round(float(robot[0, 5]), 2), "tcp_yaw_end": round(float(robot[-1, 5]), 2),
            "block_yaw_start": round(float(scene[0, b0 + 5]), 2),
        })  # fmt: skip
        print(i, rows[-1])
    never = sum(r["t_first_close"] is None and not r["success"] for r in rows)
    summary = {"success": sum(r["success"] for r in rows), "failed_never_closed": never}
    print(f"{summary['success']} of {args.episodes} succeed; {never} failures never close the gripper")
    if args.out:
        result = {"benchmark": "bc_failures", "meta": benchlib.meta(), "settings": vars(args)}
        benchlib.write_json(args.out, {**result, "summary": summary, "episodes": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
