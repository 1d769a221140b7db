"""One PPO minibatch's gradient, the two ways: differentiated with respect to all the policy's
parameters through `models.policy_apply` (what `finetune.py` did before 4cb1405: the frozen groups'
gradients computed, then zeroed by the optimiser), against the frozen context once
(`models.encode_context`) and the gradient of the action group alone on it
(`models.action_head_apply`, what the iteration does now).

    python bench/ppo_minibatch.py --batch 8192 --out F.json        # the paper model
    python bench/ppo_minibatch.py --tiny --batch 16                 # CPU check

Rows: "full" (value and gradient of the loss, all parameters), "action" (the same loss on a fixed
context, the action group only) and "context" (the context of the batch, which the iteration
computes once and reads in every epoch). The loss is the negative 1000-bin log-probability of
fixed actions, the part of PPO's loss the network enters; both ways check that their action-group
gradients agree (`max_abs_grad_diff`).

2-core CPU, session 49, the paper model, one minibatch of 8,192 frames (best of 3 and of 5): full
12,680 and 11,805 ms, action 1,629 and 1,507 ms, context 1,395 and 1,353 ms
(docs/cpu/ppo_minibatch_8192_2026-12-25.json).
"""

from __future__ import annotations

import argparse

import benchlib  # noqa: F401  (puts the repo root on sys.path)
import jax
import jax.numpy as jnp

from rftf_jax import distributions, finetune, models


def programs(cfg: models.ModelConfig, params: dict, x: models.PolicyInput, actions: jax.Array):
    """The three jitted functions and their arguments: {name: (fn, args)}."""
    trainable, frozen = models.split_trainable(params, finetune.TRAINABLE)

    def full_loss(p, x, a):
        return -distributions.action_log_prob(*models.policy_apply(p, x, cfg), a).mean()

    def action_loss(trainable, ctx, a):
        out = models.action_head_apply({**frozen, **trainable}, ctx, cfg)
        return -distributions.action_log_prob(*out, a).mean()

    context = jax.jit(lambda p, x: jax.lax.stop_gradient(models.encode_context(p, x, cfg)))
    ctx = context(params, x)
    return {
        "full": (jax.jit(jax.value_and_grad(full_loss)), (params, x, actions)),
        "action": (jax.jit(jax.value_and_grad(action_loss)), (trainable, ctx, actions)),
        "context": (context, (params, x)),
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=8192, help="frames in the minibatch")
    p.add_argument("--tiny", action="store_true", help="the CPU-test model")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    cfg = models.ModelConfig.tiny() if args.tiny else models.ModelConfig()
    k_p, k_x, k_a = jax.random.split(jax.random.PRNGKey(0), 3)
    params = models.init_policy(k_p, cfg)
    shapes = models.dummy_input(cfg, args.batch)
    leaves, treedef = jax.tree.flatten(shapes)
    keys = jax.random.split(k_x, len(leaves))
    x = jax.tree.unflatten(
        treedef, [jax.random.normal(k, a.shape) for k, a in zip(keys, leaves, strict=True)]
    )
    arm = jax.random.uniform(k_a, (args.batch, distributions.ARM_DIMS), minval=-0.9, maxval=0.9)
    actions = jnp.concatenate([arm, jnp.ones((args.batch, 1))], axis=1)
    rows, grads = [], {}
    for name, (fn, fn_args) in programs(cfg, params, x, actions).items():
        # `check` sees the last call's output: the gradients, kept out of the row
        row = benchlib.time_program(
            fn, fn_args, count=lambda _: args.batch, reps=args.reps, check=lambda o: {"out": o}
        )
        out = row.pop("out")
        if name != "context":
            grads[name] = models.split_trainable(out[1], finetune.TRAINABLE)[0]
        rows.append({"program": name, "batch": args.batch, **row})
        print(f"{name:8s} {1000 * row['best_s']:9.1f} ms (compile {row['compile_s']:.1f} s)", flush=True)
    diff = jax.tree.map(lambda a, b: float(jnp.abs(a - b).max()), grads["full"], grads["action"])
    by = {r["program"]: r["best_s"] for r in rows}
    result = {
        "benchmark": "ppo_minibatch",
        "meta": benchlib.meta(),
        "settings": {"batch": args.batch, "tiny": args.tiny, "reps": args.reps, "model": vars(cfg)},
        "rows": rows,
        "max_abs_grad_diff": max(jax.tree.leaves(diff)),
        "full_over_action": round(by["full"] / by["action"], 3),
    }
    print(
        f"full / action: {result['full_over_action']}, gradients differ by {result['max_abs_grad_diff']:.2e}"
    )
    if args.out:
        benchlib.write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
