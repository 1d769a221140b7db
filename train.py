"""rftf-jax command line: `python train.py --stage <stage> [--env ABC] ...`.

Stages land one by one (see the issues); what exists now:
  scenes  build the four scenes, run a short scripted motion in a batch that mixes them, print a summary.
  demos   run the scripted experts in batched episodes and write a demonstration dataset (--out).
  bc      behaviour-clone the base policy on a dataset's successful episodes (--data), checkpoints in --out.
  value   train the value model on a dataset's successful episodes (--data), checkpoints in --out.
  ppo     RFTF fine-tuning of a BC policy (--init) with a value model (--value) in --env; --reward sparse
          for the ablation.
"""

from __future__ import annotations

import argparse
import sys

STAGES = ("scenes", "demos", "bc", "value", "ppo")
PLANNED = ("all",)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--stage", default="scenes", help=f"one of {', '.join(STAGES)}")
    parser.add_argument("--env", default="ABCD", help="scene subset of ABCD (default: all four)")
    parser.add_argument("--num-envs", type=int, default=8, help="envs in the batch (default: 8)")
    parser.add_argument("--steps", type=int, default=60, help="control steps (default: 60)")
    parser.add_argument("--impl", default=None, choices=("jax", "warp"), help="MJX implementation")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="scenes: summary JSON; demos: dataset directory")
    parser.add_argument("--episodes", type=int, default=64, help="demos: episodes to write")
    parser.add_argument("--batch", type=int, default=16, help="demos: envs per compiled rollout")
    parser.add_argument("--horizon", type=int, default=360, help="demos: step limit of an episode")
    parser.add_argument("--overwrite", action="store_true", help="demos: replace an existing dataset")
    parser.add_argument("--data", default=None, help="bc, value: the demonstration dataset directory")
    parser.add_argument("--steps-bc", type=int, default=None, help="bc: optimiser steps (preset's default)")
    parser.add_argument("--init", default=None, help="value, ppo: base policy (BC) checkpoint")
    parser.add_argument("--value", default=None, help="ppo: value-model checkpoint")
    parser.add_argument("--reward", default="dense", choices=("dense", "sparse"), help="ppo: reward")
    parser.add_argument(
        "--preset", default="paper", choices=("paper", "tiny"), help="value: model/training size"
    )
    args = parser.parse_args(argv)
    if args.stage in PLANNED:
        parser.error(f"stage {args.stage!r} is not implemented yet (tracked in the issues)")
    if args.stage not in STAGES:
        parser.error(f"unknown stage {args.stage!r}; choose one of {', '.join(STAGES)}")

    if args.stage == "demos":
        return _demos(parser, args)
    if args.stage == "value":
        return _value(parser, args)
    if args.stage == "bc":
        return _bc(parser, args)
    if args.stage == "ppo":
        return _ppo(parser, args)

    from rftf_jax.envs import demo

    try:
        summary = demo.run(args.env, args.num_envs, args.steps, args.impl, args.seed)
    except ValueError as err:
        parser.error(str(err))
    demo.print_summary(summary)
    if args.out:
        demo.write_json(summary, args.out)
    return 0


def _demos(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    import json

    from rftf_jax import demos

    try:
        from rftf_jax import experts
    except ImportError as err:
        parser.error(f"the scripted experts are not available yet ({err}); see the demonstrations issue")
    out = args.out or f"runs/demos/{args.env}"
    cfg = demos.DemoConfig(
        scenes=args.env,
        episodes=args.episodes,
        batch=args.batch,
        horizon=args.horizon,
        seed=args.seed,
        impl=args.impl,
    )

    def act(key, task_id, phrasing_id, state, carry):
        return experts.expert_act(key, task_id, state, carry)

    try:
        summary = demos.generate(cfg, out, experts.expert_init, act, overwrite=args.overwrite)
    except (ValueError, FileExistsError) as err:
        parser.error(str(err))
    print(json.dumps(summary, indent=2))
    return 0


def _bc(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    import dataclasses
    import json

    from rftf_jax import bc, data, models

    if args.data is None:
        parser.error("--data <dataset directory> is required for --stage bc")
    cfg = bc.BCConfig(seed=args.seed)
    if args.preset == "tiny":
        cfg = bc.BCConfig(
            batch=64, lr=1e-3, steps=300, save_every=100, seed=args.seed, model=models.ModelConfig.tiny()
        )
    if args.steps_bc:
        cfg = dataclasses.replace(cfg, steps=args.steps_bc)
    out = args.out or f"runs/bc/{args.env}"
    try:
        summary = bc.train_bc(cfg, args.data, out)
    except (FileNotFoundError, data.DatasetFormatError, ValueError) as err:
        parser.error(str(err))
    print(json.dumps(summary, indent=2))
    return 0


def _value(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    import json

    from rftf_jax import data, models, value_train

    if args.data is None:
        parser.error("--data <dataset directory> is required for --stage value")
    cfg = value_train.ValueTrainConfig(seed=args.seed)
    if args.preset == "tiny":
        cfg = value_train.ValueTrainConfig(
            windows=8, lr=1e-3, seed=args.seed, model=models.ModelConfig.tiny()
        )
    out = args.out or f"runs/value/{args.env}"
    try:
        init = None
        if args.init is not None:
            from rftf_jax import bc

            init, mcfg = bc.load_policy(args.init)
            cfg = value_train.ValueTrainConfig(**{**cfg.__dict__, "model": mcfg})
        summary = value_train.train_value(cfg, args.data, out, init_params=init)
    except (FileNotFoundError, data.DatasetFormatError, ValueError) as err:
        parser.error(str(err))
    print(json.dumps(summary, indent=2))
    return 0


def _ppo(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from rftf_jax import bc, finetune, value_train
    from rftf_jax.envs import PlaytableEnv, make_env, parse_scenes

    if args.init is None or args.value is None:
        parser.error("--stage ppo needs --init <BC checkpoint> and --value <value-model checkpoint>")
    try:
        scenes = parse_scenes(args.env)
        policy, mcfg = bc.load_policy(args.init)
        value, vcfg = value_train.load_value(args.value)
    except (FileNotFoundError, ValueError) as err:
        parser.error(str(err))
    if mcfg != vcfg:
        parser.error("the policy and value checkpoints were made with different model configs")
    cfg = finetune.FinetuneConfig(dense=args.reward == "dense")
    if args.preset == "tiny":
        cfg = finetune.FinetuneConfig(num_envs=8, horizon=60, lr=1e-4, dense=args.reward == "dense")
    iterations = max(1, -(-args.episodes // cfg.num_envs))
    out = args.out or f"runs/ppo/{args.env}-{args.reward}"
    env = make_env(scenes, impl=args.impl)
    ids = [PlaytableEnv.scene_id(s) for s in scenes]
    finetune.train_ppo(env, cfg, mcfg, ids, policy, value, out, iterations, seed=args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
