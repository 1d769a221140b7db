"""Where does a policy fail on a task? Greedy single-task episodes, then per-episode facts read off
the trajectory. Block tasks: how close the tcp came to the task's block, when the gripper first closed
and how far from the block, the narrowest grip, how high the block rose, and the tcp's yaw. Fixture
tasks (slider, drawer, LED button, lightbulb switch): how close the tcp came to the fixture's handle
and when, the tcp's offset from the handle there, and how far the fixture's joint travelled.

    python bench/bc_failures.py --checkpoint runs/bc_check/bc_rel_... --task lift_red_block_table
    python bench/bc_failures.py --checkpoint ... --task turn_off_lightbulb --scene D

Prints one line per episode and writes --out (JSON) if given. ~3 min on 2 CPU cores for 12 episodes.
"""

from __future__ import annotations

import argparse
import sys

import benchlib  # puts the repo root on sys.path

# the scene_obs index of each layout handle's joint (layout: drawer, slider, button, switch; scene_obs:
# slider, drawer, button, switch)
_HANDLE_JOINT = (1, 0, 2, 3)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="a BC (or fine-tuned) policy checkpoint")
    p.add_argument("--task", required=True, help="a block or fixture task, e.g. lift_red_block_table")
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
    if args.task not in symbolic.TASK_IDS:
        p.error(f"{args.task!r} is not a task")
    # the fixture a task moves, as BC's layout augmentation reads it: (its handle, its joint)
    used = np.flatnonzero(bc.handles_used()[symbolic.TASK_IDS[args.task]])
    fixture = (int(used[0]), _HANDLE_JOINT[used[0]]) if not colors and used.size else None
    if not (colors or fixture):
        p.error(f"{args.task!r} is not a block or fixture task")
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
    rows = []
    for i in range(args.episodes) if fixture else ():
        n = int(eps.length[i])
        robot, scene = eps.robot_obs[i, : n + 1], eps.scene_obs[i, : n + 1]
        handle = eps.layout[i, : n + 1].reshape(n + 1, -1, 3)[:, fixture[0]]
        offset = robot[:, :3] - handle
        dist = np.linalg.norm(offset, axis=-1)
        t = int(dist.argmin())
        joint = scene[:, fixture[1]]
        rows.append({
            "success": bool(eps.success[i]), "length": n,
            "min_dist": round(float(dist.min()), 4), "t_min_dist": t,
            "offset_at_min": [round(float(v), 3) for v in offset[t]],
            "handle": [round(float(v), 3) for v in handle[0]],
            "tcp_end": [round(float(v), 3) for v in robot[-1, :3]],
            "joint_start": round(float(joint[0]), 4), "joint_end": round(float(joint[-1]), 4),
            "joint_travel": round(float(np.abs(joint - joint[0]).max()), 4),
        })  # fmt: skip
        print(i, rows[-1])
    b0 = NUM_FIXTURES + 6 * COLORS.index(colors[0]) if colors else 0  # the block's pos (3), euler (3)
    for i in range(args.episodes) if colors else ():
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
    summary = {"success": sum(r["success"] for r in rows)}
    if colors:
        summary["failed_never_closed"] = sum(r["t_first_close"] is None and not r["success"] for r in rows)
        print(f"{summary['success']} of {args.episodes} succeed; "
              f"{summary['failed_never_closed']} failures never close the gripper")  # fmt: skip
    else:
        fails = [r for r in rows if not r["success"]]
        med = float(np.median([r["min_dist"] for r in fails])) if fails else None
        summary["failed_median_min_dist"] = med
        print(f"{summary['success']} of {args.episodes} succeed; failures came within a median "
              f"{summary['failed_median_min_dist']} m of the handle")  # fmt: skip
    if args.out:
        result = {"benchmark": "bc_failures", "meta": benchlib.meta(), "settings": vars(args)}
        benchlib.write_json(args.out, {**result, "summary": summary, "episodes": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
