"""Follow the scripted expert through chains of `expert_chained_tasks.py`, step by step, and record
what it and the blocks did, to see where a chain that one MJX implementation fails goes wrong.

    python bench/expert_trace.py --impl jax --tasks stack_block --scenes D --episodes 4 --seed 1 \\
        --out /tmp/trace_jax.npz

The chains are the benchmark's for the same --tasks/--scenes/--episodes/--seed (same initial states,
prefixes and reset keys), so a trace under `--impl jax` and one under `--impl warp` follow the same
chains. --only keeps a subset of them (indices into the benchmark's order). Prints, per chain, every
change of subtask and expert waypoint with the step, the tcp, the gripper opening and the worked
block's position, then the blocks' final positions and contacts; --out saves the per-step arrays.
"""

from __future__ import annotations

import argparse
import sys
import time

import benchlib  # puts the repo root on sys.path
import expert_chained_tasks as ect


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    chained = ect.chained_tasks()
    p.add_argument("--tasks", nargs="+", default=chained, choices=chained)
    p.add_argument("--scenes", default="D")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--only", type=int, nargs="+", default=None, help="chain indices to keep")
    p.add_argument("--max-steps", type=int, default=360)
    p.add_argument("--impl", default=None, choices=("jax", "warp"))
    p.add_argument("--out", default=None, help=".npz of the per-step arrays")
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from rftf_jax import evaluate, experts, jaxcache, rollout
    from rftf_jax.envs import make_env
    from rftf_jax.tasks import rules, symbolic

    jaxcache.enable()
    benchlib.check_scenes(p, args.scenes)
    rows, scene_ids, codes, tasks, lengths = ect.sample_chains(
        args.tasks, args.scenes, args.episodes, args.seed
    )
    # the per-chain reset keys as the benchmark's evaluator derives them from its seed
    keys, _ = evaluate.chain_keys(jax.random.PRNGKey(args.seed), len(rows))
    keep = np.arange(len(rows)) if args.only is None else np.asarray(args.only)
    if keep.min() < 0 or keep.max() >= len(rows):
        p.error(f"--only: indices must be in 0..{len(rows) - 1}")
    rows, tasks, lengths = [rows[k] for k in keep], tasks[keep], jnp.asarray(lengths[keep])
    env = make_env(args.scenes, impl=args.impl, batch=len(rows))
    init, act = experts.as_policy()
    begin, step = evaluate.make_chain_stepper(env, lambda prm: (init, act), args.max_steps)
    cs = begin((), keys[keep], jnp.asarray(scene_ids[keep]), jnp.asarray(codes[keep]), jnp.asarray(tasks),
               lengths, jnp.full(tasks.shape, -1, jnp.int32))  # fmt: skip

    def record(c):
        i = c.env.info
        return {
            "index": c.index, "done": c.done, "program": c.policy.program, "phase": c.policy.phase,
            "tcp": i.tcp_pos, "width": i.gripper_width, "blocks": i.block_pos, "contacts": i.contacts,
            "diverged": c.env.diverged,
        }  # fmt: skip

    trace = [jax.tree.map(np.asarray, record(cs))]
    key = jax.random.PRNGKey(args.seed + 1)  # the noise-free expert draws no randomness per step
    t0 = time.perf_counter()
    limit = rollout.SETTLE_STEPS + int(lengths.max()) * args.max_steps  # the chains settle first
    for t in range(limit):
        key, k = jax.random.split(key)
        cs = step((), cs, k)
        trace.append(jax.tree.map(np.asarray, record(cs)))
        ended = int(trace[-1]["done"].sum())
        if t % 20 == 0 or ended == len(rows):
            print(f"\r  step {t + 1}/{limit}  ended {ended}/{len(rows)}  "
                  f"{time.perf_counter() - t0:.0f} s", end="", flush=True)  # fmt: skip
        if ended == len(rows):
            break
    print()
    tr = {k: np.stack([x[k] for x in trace]) for k in trace[0]}
    if args.out:
        np.savez_compressed(args.out, keep=keep, tasks=tasks, lengths=np.asarray(lengths), **tr)
        print(f"wrote {args.out}")
    names = ("red", "blue", "pink")
    for n, (s, task, pre, _) in enumerate(rows):
        done = int(tr["index"][-1, n])
        print(f"\nchain {keep[n]} ({s}: {' -> '.join((*pre, task))}): completed {done} of {int(lengths[n])}")
        last = None
        for t in range(tr["index"].shape[0]):
            cur = (int(tr["index"][t, n]), int(tr["program"][t, n]), int(tr["phase"][t, n]))
            if cur != last and not (t > 0 and tr["done"][t - 1, n]):
                sub = symbolic.TASK_NAMES[int(tasks[n, min(cur[0], evaluate.CHAIN_LENGTH - 1)])]
                blk = tr["blocks"][t, n]
                print(f"  t={t:4d} {sub:24s} {experts.PROGRAM_NAMES[cur[1]]:>8s}/{cur[2]:<2d} "
                      f"tcp={np.round(tr['tcp'][t, n], 3)} w={tr['width'][t, n]:.3f} "
                      + " ".join(f"{names[b]}={np.round(blk[b], 3)}" for b in range(3)))  # fmt: skip
                last = cur
        end = int(np.argmax(tr["done"][:, n])) if tr["done"][:, n].any() else tr["index"].shape[0] - 1
        print(f"  end t={end}: diverged={bool(tr['diverged'][end, n])}")
        for b in range(3):
            touching = [rules.SURFACES[j] for j in np.flatnonzero(tr["contacts"][end, n, b])]
            print(f"    {names[b]:5s} at {np.round(tr['blocks'][end, n, b], 4)} touching {touching}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
