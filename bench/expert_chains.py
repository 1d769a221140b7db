"""Where does the scripted expert fail inside CALVIN chains? Runs the first N evaluation chains with the
expert and, for every subtask that ended its chain, reads the state it failed in: the task before it,
the expert's program phase, whether the task's block is in the hand, the tcp, drawer and slider.

    python bench/expert_chains.py --num-sequences 64 --out /tmp/expert_chains.json

Prints success per (previous task, task) pair for the tasks that failed, one line per failure, and
writes --out (JSON) if given. Single-task rates are in docs/experts.md; this is the chained start.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import sys

import benchlib  # puts the repo root on sys.path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--num-sequences", type=int, default=64)
    p.add_argument("--max-steps", type=int, default=360)
    p.add_argument("--scene", default="D")
    p.add_argument(
        "--of",
        type=int,
        default=1000,
        help="take the first N of CALVIN's chains for this many "
        "(its chains for other counts are not a prefix of the 1000)",
    )
    p.add_argument("--ik-limit-passes", type=int, default=None, help="EnvConfig.ik_limit_passes (0: clip)")
    p.add_argument("--posture-gain", type=float, default=None, help="EnvConfig.posture_gain")
    p.add_argument("--warp-max-envs", type=int, default=None, help="EnvConfig.warp_max_envs (default: batch)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--impl", default=None, choices=("jax", "warp"))
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    import jax
    import numpy as np

    from rftf_jax import evaluate, experts, jaxcache
    from rftf_jax.envs import EnvConfig, make_env
    from rftf_jax.tasks import symbolic

    jaxcache.enable()
    cfg = EnvConfig().for_batch(args.num_sequences)
    if args.warp_max_envs:
        cfg = dataclasses.replace(cfg, warp_max_envs=args.warp_max_envs)
    if args.ik_limit_passes is not None:
        cfg = dataclasses.replace(cfg, ik_limit_passes=args.ik_limit_passes)
    if args.posture_gain is not None:
        cfg = dataclasses.replace(cfg, posture_gain=args.posture_gain)
    env = make_env(args.scene, impl=args.impl, config=cfg)
    expert = experts.as_policy(experts.ExpertConfig(env_config=cfg))
    run = evaluate.make_evaluator(env, *expert, max_steps=args.max_steps)
    every = evaluate.eval_setups(max(args.of, args.num_sequences), args.scene)
    setups = [x[: args.num_sequences] for x in every]
    cs = jax.tree.map(np.asarray, run(jax.random.PRNGKey(args.seed), *setups, with_state=True))
    names = symbolic.TASK_NAMES
    pairs = collections.defaultdict(lambda: [0, 0])  # (prev, task) -> [attempts, wins]
    rows = []
    for i in range(args.num_sequences):
        done = int(cs.index[i])
        for j in range(min(done + 1, evaluate.CHAIN_LENGTH)):
            prev = names[cs.tasks[i, j - 1]] if j else "(reset)"
            pairs[prev, names[cs.tasks[i, j]]][0] += 1
            pairs[prev, names[cs.tasks[i, j]]][1] += int(j < done)
        if done == evaluate.CHAIN_LENGTH:
            continue
        info, es = cs.env.info, cs.policy
        b = int(es.block[i])
        held = bool(experts._only_robot(info.contacts[i])[b])
        rows.append({
            "chain": i, "index": done, "prev": names[cs.tasks[i, done - 1]] if done else "(reset)",
            "task": names[cs.tasks[i, done]], "program": experts.PROGRAM_NAMES[int(es.program[i])],
            "phase": int(es.phase[i]), "t_phase": int(es.t_phase[i]), "block": b, "held": held,
            "block_pos": np.round(info.block_pos[i, b], 3).tolist(),
            "block_start": np.round(cs.start_info.block_pos[i, b], 3).tolist(),
            "tcp": np.round(info.tcp_pos[i], 3).tolist(), "drawer": round(float(info.drawer[i]), 3),
            "slider": round(float(info.slider[i]), 3), "diverged": bool(cs.env.diverged[i]),
        })  # fmt: skip
        print(rows[-1])
    failed = {t for _, t in pairs if any(r["task"] == t for r in rows)}
    print("\nsuccess by (previous task, task), for the tasks that failed somewhere:")
    for (prev, task), (n, w) in sorted(pairs.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        if task in failed:
            print(f"  {task:28s} after {prev:28s} {w}/{n}")
    completed = cs.index
    print(f"\nAvg. Len. {completed.mean():.3f} over {args.num_sequences} chains")
    if args.out:
        result = {"benchmark": "expert_chains", "meta": benchlib.meta(), "settings": vars(args)}
        pair_rows = [{"prev": a, "task": b, "attempts": n, "wins": w} for (a, b), (n, w) in pairs.items()]
        benchlib.write_json(
            args.out, {**result, "avg_len": float(completed.mean()), "pairs": pair_rows, "failures": rows}
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
