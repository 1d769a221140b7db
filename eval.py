"""Long-horizon CALVIN evaluation: `python eval.py --expert --env D --num-sequences 1000 --seeds 0 1 2`.

Runs CALVIN's evaluation chains (5 instructions each, evaluation phrasings only, a chain stops at its
first failure, 360 steps a subtask), all chains in parallel, and reports L1..L5 and Avg. Len. per seed
and as mean/std, as JSON (--out, rewritten after every seed with `complete` false until the last) and
as a markdown table. `--expert` evaluates the scripted expert (an upper bound), `--checkpoint` a
policy checkpoint (behaviour cloning's or fine-tuning's).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    who = p.add_mutually_exclusive_group()
    who.add_argument("--expert", action="store_true", help="evaluate the scripted expert")
    who.add_argument("--checkpoint", default=None, help="policy checkpoint directory")
    p.add_argument("--env", default="D", help="the scene to evaluate in (default D)")
    p.add_argument("--num-sequences", type=int, default=1000)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--max-steps", type=int, default=360, help="steps allowed per subtask")
    p.add_argument(
        "--sample",
        action="store_true",
        help="draw the policy's actions from its distribution (default: greedy, as CALVIN's policies act)",
    )
    p.add_argument("--impl", default=None, choices=("jax", "warp"))
    p.add_argument("--show-chains", type=int, default=0, help="only print the first N chains and exit")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    p.add_argument(
        "--deterministic", action="store_true", help="bit-for-bit repeatable GPU runs (~20%% slower)"
    )
    args = p.parse_args(argv)
    if args.deterministic:
        from rftf_jax import determinism

        determinism.request()
    from rftf_jax import jaxcache

    jaxcache.enable()

    from rftf_jax.envs import layouts

    if args.env not in layouts.SCENES or len(args.env) != 1:
        p.error(f"--env must be one scene of {layouts.SCENES}, got {args.env!r}")
    from rftf_jax.tasks import chains

    if args.show_chains:
        for state, tasks in chains.eval_sequences(1000)[: args.show_chains]:
            print(state, "->", ", ".join(tasks))
        return 0
    if not args.expert and args.checkpoint is None:
        p.error("choose --expert or --checkpoint")
    if args.expert and args.sample:
        p.error("--sample applies to a policy checkpoint, not to the expert")
    if args.checkpoint is not None:
        if not os.path.isdir(args.checkpoint):
            p.error(f"checkpoint directory not found: {args.checkpoint}")
        from rftf_jax import bc

        try:
            init, act = bc.policy(*bc.load_policy(args.checkpoint), sample=args.sample)
        except (FileNotFoundError, ValueError, KeyError) as err:
            p.error(f"cannot load a policy from {args.checkpoint}: {err}")
    else:
        from rftf_jax import experts

        init, act = experts.as_policy()

    import jax

    from rftf_jax import checkpoint, evaluate
    from rftf_jax.envs import make_env

    env = make_env(args.env, impl=args.impl, batch=args.num_sequences)
    run = evaluate.make_evaluator(env, init, act, max_steps=args.max_steps)
    setups = evaluate.eval_setups(args.num_sequences, args.env)
    keys = [f"L{k}" for k in range(1, 6)] + ["avg_len"]
    per_seed = {}
    for seed in args.seeds:
        t0 = time.perf_counter()
        print(f"seed {seed}: {args.num_sequences} chains in scene {args.env}")
        done, diverged = run(jax.random.PRNGKey(seed), *setups, progress=True, with_diverged=True)
        res = evaluate.summarize(np.asarray(done), np.asarray(setups[2]))
        res["diverged"] = int(np.sum(diverged))  # chains stopped by a non-finite simulation
        res["wall_s"] = round(time.perf_counter() - t0, 1)
        per_seed[str(seed)] = res
        print(f"seed {seed}: " + "  ".join(f"{k} {res[k]:.3f}" for k in keys) + f"  ({res['wall_s']} s)")
        if args.out:  # after every seed, so that a run cut short keeps the seeds it finished
            checkpoint.write_json(args.out, _result(args, env, per_seed, keys))
    result = _result(args, env, per_seed, keys)
    mean, std = result["mean"], result["std"]
    print("| seed | " + " | ".join(keys) + " | wall (s) |")
    print("|---" * (len(keys) + 2) + "|")
    for seed, r in per_seed.items():
        print(f"| {seed} | " + " | ".join(f"{r[k]:.3f}" for k in keys) + f" | {r['wall_s']} |")
    print("| mean | " + " | ".join(f"{mean[k]:.3f} +- {std[k]:.3f}" for k in keys) + " | |")
    return 0


def _result(args, env, per_seed: dict, keys: list[str]) -> dict:
    import jax

    from rftf_jax import determinism

    return {
        "policy": "expert" if args.expert else args.checkpoint,
        "scene": args.env,
        "num_sequences": args.num_sequences,
        "max_steps": args.max_steps,
        "actions": "sampled" if args.sample else "greedy",
        "impl": env.impl,
        "device": str(jax.devices()[0].device_kind),
        "deterministic_ops": determinism.requested(),
        "seeds": list(args.seeds),
        "complete": len(per_seed) == len(args.seeds),  # False in the file written after each seed
        "per_seed": per_seed,
        "mean": {k: float(np.mean([r[k] for r in per_seed.values()])) for k in keys},
        "std": {k: float(np.std([r[k] for r in per_seed.values()])) for k in keys},
    }


if __name__ == "__main__":
    sys.exit(main())
