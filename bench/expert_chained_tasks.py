"""The scripted expert on the seven tasks that no CALVIN initial state admits (lift_*_block_drawer,
place_in_slider, place_in_drawer, stack_block, unstack_block), each after the shortest prefix of
tasks that makes it applicable, so that they get a success rate per scene like the other 27.

    python bench/expert_chained_tasks.py --episodes 50 --scenes ABCD --out /tmp/chained.json

Per (scene, task): `episodes` chains, each from a uniform random (CALVIN initial state, prefix) pair
among those whose symbolic result admits the task (prefix of one task, or two where one is not
enough: unstack_block needs a lift and a stack). The rate is the task's success over the chains
whose prefix succeeded (the attempts); the prefix's own rate is reported beside it.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time

import benchlib  # puts the repo root on sys.path


def chained_tasks() -> list[str]:
    """The tasks that no CALVIN initial state admits (a block held, stacked or in the drawer)."""
    import numpy as np

    from rftf_jax.tasks import symbolic

    never = ~np.asarray(symbolic.initial_applicability_table()).any(axis=0)
    return [symbolic.TASK_NAMES[t] for t in np.flatnonzero(never)]


def prefixes(task: str, max_len: int = 2) -> list[tuple[int, tuple[str, ...]]]:
    """(initial state index, prefix) pairs of the shortest prefix length whose result admits `task`."""
    from rftf_jax.tasks import symbolic

    # the initial states are the first rows of the transition table, in initial_states() order
    step = symbolic.transition_table().tolist()
    target = symbolic.task_id(task)
    for n in range(1, max_len + 1):
        found = []
        for i in range(len(symbolic.initial_state_codes())):
            for pre in itertools.product(range(symbolic.NUM_TASKS), repeat=n):
                s = i
                for t in pre:
                    s = step[s][t]
                    if s < 0:
                        break
                else:
                    if step[s][target] >= 0:
                        found.append((i, tuple(symbolic.TASK_NAMES[t] for t in pre)))
        if found:
            return found
    raise ValueError(f"no prefix of at most {max_len} tasks admits {task}")


def sample_chains(task_names, scenes: str, episodes: int, seed: int):
    """The benchmark's chains for these arguments, in its order: (rows, scene_ids [N], codes [N, 8],
    tasks [N, 5], lengths [N]) as numpy arrays, rows[k] = (scene letter, task, prefix, initial code
    row [8]). The same arguments give the same chains (what `expert_trace.py` relies on to follow one
    of them)."""
    import numpy as np

    from rftf_jax import evaluate
    from rftf_jax.envs.playtable import PlaytableEnv
    from rftf_jax.tasks import symbolic

    rng = np.random.default_rng(seed)
    codes0 = symbolic.initial_state_codes()
    rows = []
    for task in task_names:
        cands = prefixes(task)
        for s in scenes:
            for j in rng.integers(len(cands), size=episodes):
                i, pre = cands[j]
                rows.append((s, task, pre, codes0[i]))
    n_chain = evaluate.CHAIN_LENGTH
    tasks = np.zeros((len(rows), n_chain), np.int32)
    lengths = np.zeros(len(rows), np.int32)
    for r, (_, task, pre, _) in enumerate(rows):
        seq = [symbolic.TASK_IDS[t] for t in (*pre, task)]
        tasks[r] = seq + [seq[-1]] * (n_chain - len(seq))
        lengths[r] = len(seq)
    scene_ids = np.asarray([PlaytableEnv.scene_id(s) for s, *_ in rows], np.int32)
    codes = np.stack([c for *_, c in rows]).astype(np.int32)
    return rows, scene_ids, codes, tasks, lengths


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=50, help="chains per task and scene")
    p.add_argument("--scenes", default="ABCD")
    chained = chained_tasks()
    p.add_argument("--tasks", nargs="+", default=chained, choices=chained)
    p.add_argument("--max-steps", type=int, default=360)
    p.add_argument("--impl", default=None, choices=("jax", "warp"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    t_start = time.perf_counter()

    import jax
    import jax.numpy as jnp
    import numpy as np

    from rftf_jax import evaluate, experts, jaxcache
    from rftf_jax.envs import make_env

    jaxcache.enable()
    benchlib.check_scenes(p, args.scenes)
    rows, scene_ids, codes, tasks, lengths = sample_chains(args.tasks, args.scenes, args.episodes, args.seed)
    env = make_env(args.scenes, impl=args.impl, batch=len(rows))
    run = evaluate.make_evaluator(env, *experts.as_policy(), max_steps=args.max_steps)
    t0 = time.perf_counter()
    completed, diverged = run(
        jax.random.PRNGKey(args.seed), jnp.asarray(scene_ids), jnp.asarray(codes), jnp.asarray(tasks),
        progress=True, lengths=jnp.asarray(lengths), with_diverged=True,
    )  # fmt: skip
    run_s = time.perf_counter() - t0
    completed, diverged = np.asarray(completed), np.asarray(diverged)
    table = {}
    for s in args.scenes:
        table[s] = {}
        for task in args.tasks:
            m = np.array([r[0] == s and r[1] == task for r in rows])
            pos = lengths[m] - 1  # the task's index in its chain
            tried = completed[m] >= pos
            won = completed[m] > pos
            table[s][task] = {
                "chains": int(m.sum()),
                "attempts": int(tried.sum()),
                "successes": int(won.sum()),
                "rate": float(won.sum() / max(tried.sum(), 1)),
                "prefix_rate": float(tried.mean()),
                "diverged": int(diverged[m].sum()),
                "prefixes": sorted({"+".join(rows[k][2]) for k in np.flatnonzero(m)}),
                # chain indices (the order `expert_trace.py --only` takes) of the task's misses
                "missed": np.flatnonzero(m)[tried & ~won].tolist(),
            }
    result = {
        "benchmark": "expert_chained_tasks",
        "meta": benchlib.meta(),
        "device": str(jax.devices()[0].device_kind),
        "impl": env.impl,
        "settings": {"episodes": args.episodes, "scenes": args.scenes, "max_steps": args.max_steps},
        "seed": args.seed,
        "run_s_with_compile": round(run_s, 1),
        "wall_s": round(time.perf_counter() - t_start, 1),
        "per_scene": table,
    }
    print("| task | " + " | ".join(args.scenes) + " |")
    print("|---" * (len(args.scenes) + 1) + "|")
    for t in args.tasks:
        cells = [f"{table[s][t]['successes']}/{table[s][t]['attempts']}" for s in args.scenes]
        print(f"| {t} | " + " | ".join(cells) + " |")
    print(f"wall {result['wall_s']} s")
    if args.out:
        benchlib.write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
