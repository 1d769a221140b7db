"""How far fine-tuned policies' outputs moved from their base: on N frames of a demonstration dataset,
the mean |change| of the arm mean (also in units of the base's std), of the log-std and of the
gripper's close probability, the demonstrated actions' 1000-bin log-likelihood under each policy, and
the relative change of each action-group parameter (the frozen groups must not change at all).

    python bench/policy_shift.py --base results/paper/bc --tuned results/paper/ppo/D-dense \\
        results/paper/ppo/D-sparse --data runs/demos/ABC --frames 4096 --out shift.json

A fine-tuning run whose evaluations did not move can be told apart from one that moved the policy in
a direction the evaluations do not see (docs/results.md, session 29).
"""

from __future__ import annotations

import argparse
import sys
import time

import benchlib  # puts the repo root on sys.path


def shift(base_out, tuned_out) -> dict:
    """Output changes of one tuned policy: each *_out is (mean [N, 6], log_std [N, 6], logit [N])."""
    import jax
    import jax.numpy as jnp

    (mb, lb, gb), (mt, lt, gt) = base_out, tuned_out
    return {
        "mean_abs_dmean": float(jnp.abs(mt - mb).mean()),
        "mean_abs_dmean_over_std": float((jnp.abs(mt - mb) / jnp.exp(lb)).mean()),
        "mean_log_std_base": float(lb.mean()),
        "mean_log_std_tuned": float(lt.mean()),
        "frac_log_std_lower": float((lt < lb).mean()),
        "mean_abs_dgripper_prob": float(jnp.abs(jax.nn.sigmoid(gt) - jax.nn.sigmoid(gb)).mean()),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--base", required=True, help="the base policy's checkpoint (bc stage)")
    p.add_argument("--tuned", nargs="+", required=True, help="fine-tuned checkpoints (ppo stage)")
    p.add_argument("--data", required=True, help="a demonstration dataset directory (frames to score)")
    p.add_argument("--frames", type=int, default=4096)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    t0 = time.perf_counter()

    import jax
    import jax.numpy as jnp

    from rftf_jax import bc, checkpoint, data, distributions, models
    from rftf_jax.tasks import instructions

    try:
        base, mcfg = bc.load_policy(args.base)
        tuned = {path: bc.load_policy(path) for path in args.tuned}
        ds = data.Dataset.open(args.data)
    except (ValueError, FileNotFoundError) as err:
        p.error(str(err))
    for path, (_, cfg) in tuned.items():
        if cfg != mcfg:
            p.error(f"{path} was made with another model config than {args.base}")
    # the frames and labels the base was cloned on (its gripper label looks ahead as in its BC run)
    lookahead = checkpoint.load_config(args.base).get("gripper_lookahead", 0)
    sampler = data.ChunkSampler(
        ds, "train", mcfg.history, batch_size=args.frames, gripper_lookahead=lookahead
    )
    sampler.reseed(args.seed, 0)
    batch = sampler.sample()
    x = bc.policy_inputs(batch, jnp.asarray(instructions.embedding_table()))
    action = jnp.asarray(batch["action"])
    apply = jax.jit(lambda prm: models.policy_apply(prm, x, mcfg))
    base_out = apply(base)
    logp = lambda out: float(distributions.action_log_prob(*out, action).mean())  # noqa: E731
    rows = {}
    for path, (params, _) in tuned.items():
        out = apply(params)
        rel = jax.tree.map(
            lambda a, b: float(jnp.linalg.norm(a - b) / (jnp.linalg.norm(b) + 1e-12)),
            params["action"],
            base["action"],
        )
        diff = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), params, base)
        frozen = [v for g, sub in diff.items() if g != "action" for v in jax.tree.leaves(sub)]
        rows[path] = {
            **shift(base_out, out),
            "demo_logp_base": logp(base_out),
            "demo_logp_tuned": logp(out),
            "action_param_rel_change": rel,
            "frozen_max_abs_change": max(frozen, default=0.0),
        }
        r = rows[path]
        print(
            f"{path}: |d mean| {r['mean_abs_dmean']:.4f} ({r['mean_abs_dmean_over_std']:.3f} std), "
            f"log-std {r['mean_log_std_base']:.3f} -> {r['mean_log_std_tuned']:.3f}, "
            f"|d p(close)| {r['mean_abs_dgripper_prob']:.4f}, demo log-lik {r['demo_logp_base']:.2f} -> "
            f"{r['demo_logp_tuned']:.2f}, frozen groups max |change| {r['frozen_max_abs_change']:.1e}"
        )
    result = {
        "benchmark": "policy_shift",
        "meta": benchlib.meta(),
        "settings": vars(args),
        "frames": int(action.shape[0]),
        "tuned": rows,
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    if args.out:
        benchlib.write_json(args.out, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
