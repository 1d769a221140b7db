"""rftf-jax command line: `python train.py --stage <stage> [--env ABC] ...`.

  all     the whole protocol (demos -> bc -> value -> ppo in ABC and D, dense and sparse -> evaluation in
          D) at --preset tiny (CPU, minutes) or paper-k20 (the default; one GPU), into results/<preset>/;
          finished steps are skipped on a rerun, interrupted ones resume.
  scenes  build the four scenes, run a short scripted motion in a batch that mixes them, print a summary.
  demos   run the scripted experts in batched episodes and write a demonstration dataset (--out).
  bc      behaviour-clone the base policy on a dataset's successful episodes (--data), checkpoints in --out.
  value   train the value model on a dataset's successful episodes (--data), checkpoints in --out.
  ppo     RFTF fine-tuning of a BC policy (--init) with a value model (--value) in --env; --reward sparse
          for the ablation.
  report  the summary (summary.md, summary.json, figures) of the steps a `--stage all` run has finished
          so far (--out, default results/<preset>), the rest marked 'not run'; runs nothing.

Without --data / --init / --value, the single stages read what `--stage all` (or the stages before) wrote
under results/<preset>/: demos/ABC, bc, value.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

STAGES = ("all", "scenes", "demos", "bc", "value", "ppo", "report")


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
    parser.add_argument(
        "--out", default=None, help="scenes: summary JSON; demos: dataset directory; all: results directory"
    )
    parser.add_argument("--episodes", type=int, default=64, help="demos: episodes to write")
    parser.add_argument("--batch", type=int, default=16, help="demos: envs per compiled rollout")
    parser.add_argument("--horizon", type=int, default=360, help="demos: step limit of an episode")
    parser.add_argument("--overwrite", action="store_true", help="demos: replace an existing dataset")
    parser.add_argument(
        "--action-noise", type=float, default=0.0, help="demos: std of the noise on the expert's actions"
    )
    parser.add_argument("--goal-jitter", type=float, default=0.0, help="demos: std (m) of the goal offset")
    parser.add_argument(
        "--exec-noise", type=float, default=0.0, help="demos: std of the execution noise (DART; clean labels)"
    )
    parser.add_argument(
        "--tasks", nargs="+", default=None, help="demos, ppo: only these tasks (names; default: all)"
    )
    parser.add_argument("--data", default=None, help="bc, value: the demonstration dataset directory")
    parser.add_argument("--steps-bc", type=int, default=None, help="bc: optimiser steps (preset's default)")
    parser.add_argument(
        "--demos-per-task", type=int, default=None,
        help="bc: only the first K successful episodes of each task (default: all; the pipeline's bc-kK)",
    )  # fmt: skip
    parser.add_argument(
        "--ema-decay", type=float, default=None,
        help="bc: keep a moving average of the parameters with this decay and load the policy as it",
    )  # fmt: skip
    parser.add_argument("--init", default=None, help="value, ppo: base policy (BC) checkpoint")
    parser.add_argument("--value", default=None, help="ppo: value-model checkpoint")
    parser.add_argument("--reward", default="dense", choices=("dense", "sparse"), help="ppo: reward")
    parser.add_argument(
        "--lr", type=float, default=None, help="ppo: action-head learning rate (default: the preset's)"
    )
    parser.add_argument(
        "--kl-estimator", default=None, choices=("k3", "k2"),
        help="ppo: the KL penalty's estimator (default: the preset's, k3; k2 grows as d^2, not exp(d))",
    )  # fmt: skip
    parser.add_argument("--kl-coef", type=float, default=None,
                        help="ppo: initial KL coefficient (default: the preset's; 0: none)")  # fmt: skip
    parser.add_argument("--kl-target", type=float, default=None,
                        help="ppo: the adaptive KL coefficient's target (default: the preset's)")  # fmt: skip
    parser.add_argument(
        "--adv-norm", default=None, choices=("none", "batch", "task"),
        help="ppo: centre and scale the advantages over the batch or per task (default: the preset's, none)",
    )  # fmt: skip
    parser.add_argument(
        "--preset",
        default="paper-k20",  # pipeline.DEFAULT_PRESET (not imported here: --help stays fast)
        choices=("paper", "paper-tuned", "paper-k20", "paper-token", "paper-rel", "paper-handles", "tiny"),
        help="model and training sizes (default paper-k20: the default base policy, BC on 20 demonstrations "
        "a task; rftf_jax/pipeline.py, PRESETS)",
    )
    parser.add_argument(
        "--devices", default="1", help="ppo, all: devices to split the env batch over: N or 'all' (default 1)"
    )
    parser.add_argument("--coordinator", default=None, help="multi-host: HOST:PORT of process 0")
    parser.add_argument("--num-processes", type=int, default=None, help="multi-host: process count")
    parser.add_argument("--process-id", type=int, default=None, help="multi-host: this process's index")
    parser.add_argument(
        "--deterministic",
        action="store_true",
        help="bit-for-bit repeatable GPU runs (XLA deterministic ops, ~20%% slower; rftf_jax/determinism.py)",
    )
    parser.add_argument(
        "--until", default=None, help="all: stop after this step (see results/<preset>/stages)"
    )
    parser.add_argument(
        "--finetune-seed", type=int, default=None,
        help="all: the fine-tuning runs' seed (default: --seed); another repeats fine-tuning from one base",
    )  # fmt: skip
    parser.add_argument(
        "--ppo-scenes", choices=("ABC,D", "ABC", "D"), default=None, metavar="{ABC,D|ABC|D}",
        help="all: the settings to fine-tune in (default ABC,D); D alone halves another --finetune-seed",
    )  # fmt: skip
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="all: processes running independent steps at once (default: 2 on a CPU with 2+ cores, else 1)",
    )
    args = parser.parse_args(argv)
    if (args.workers or 1) > 1:
        # before JAX starts a backend: on a GPU each process would otherwise take 75% of its memory,
        # and the second worker would find too little (the started workers inherit this)
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    if args.deterministic:
        from rftf_jax import determinism

        determinism.request()  # before JAX starts a backend; the workers inherit it
    from rftf_jax import jaxcache, parallel

    try:  # before any other JAX call
        multi = parallel.initialize_distributed(args.coordinator, args.num_processes, args.process_id)
    except ValueError as err:
        parser.error(str(err))
    jaxcache.enable()
    if args.stage not in STAGES:
        parser.error(f"unknown stage {args.stage!r}; choose one of {', '.join(STAGES)}")
    try:
        n = None if args.devices == "all" or multi is not None else int(args.devices)
        args.mesh = None if n == 1 else parallel.make_mesh(n)
    except ValueError as err:
        parser.error(f"--devices: {err}")
    results = Path("results") / args.preset
    for flag, sub in (("data", "demos/ABC"), ("init", "bc"), ("value", "value")):
        if getattr(args, flag) is None and (results / sub).exists():
            setattr(args, flag, str(results / sub))

    if args.stage == "all":
        return _all(parser, args)
    if args.stage == "report":
        from rftf_jax import pipeline

        try:
            pipeline.report(args.out or results)
        except FileNotFoundError as err:
            parser.error(str(err))
        return 0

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


def _all(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    from rftf_jax import pipeline

    workers = args.workers
    if workers is None:
        # MJX Warp's step keeps one CPU core busy (docs/results.md): a second worker takes another
        import jax

        cpu = jax.default_backend() == "cpu" and args.mesh is None
        workers = min(2, os.cpu_count() or 1) if cpu else 1
    preset = None  # the named one
    changes = {}
    if args.finetune_seed is not None:
        changes["finetune_seed"] = args.finetune_seed
    if args.ppo_scenes is not None:
        changes["ppo_scenes"] = tuple(args.ppo_scenes.split(","))
    if changes:
        import dataclasses

        preset = dataclasses.replace(pipeline.get_preset(args.preset, args.seed), **changes)
    try:
        pipeline.run(
            args.preset, out=args.out, seed=args.seed, impl=args.impl, until=args.until, mesh=args.mesh,
            workers=workers, preset=preset,
        )  # fmt: skip
    except (pipeline.StageConfigError, pipeline.WorkerError, ValueError) as err:
        parser.error(str(err))
    return 0


def _demos(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    import json

    from rftf_jax import demos, experts

    out = args.out or f"runs/demos/{args.env}"
    cfg = demos.DemoConfig(
        scenes=args.env,
        episodes=args.episodes,
        batch=args.batch,
        horizon=args.horizon,
        seed=args.seed,
        impl=args.impl,
        expert=experts.ExpertConfig(action_noise=args.action_noise, goal_jitter=args.goal_jitter),
        exec_noise=args.exec_noise,
        tasks=None if args.tasks is None else tuple(args.tasks),
    )
    try:
        summary = demos.generate(cfg, out, overwrite=args.overwrite)
    except (ValueError, FileExistsError) as err:
        parser.error(str(err))
    print(json.dumps(summary, indent=2))
    return 0


def _bc(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    import dataclasses
    import json

    from rftf_jax import bc, data, pipeline

    if args.data is None:
        parser.error(
            f"--data <dataset directory> is required for --stage bc (none in results/{args.preset}/demos/ABC)"
        )
    cfg = pipeline.get_preset(args.preset, args.seed).bc
    if args.steps_bc:
        cfg = dataclasses.replace(cfg, steps=args.steps_bc)
    if args.demos_per_task is not None:
        if args.demos_per_task < 1:
            parser.error(f"--demos-per-task must be at least 1, got {args.demos_per_task}")
        cfg = dataclasses.replace(cfg, demos_per_task=args.demos_per_task)
    try:
        if args.ema_decay is not None:
            cfg = dataclasses.replace(cfg, ema_decay=args.ema_decay)
    except ValueError as err:
        parser.error(str(err))
    out = args.out or f"runs/bc/{args.env}"
    try:
        summary = bc.train_bc(cfg, args.data, out)
    except (FileNotFoundError, data.DatasetFormatError, ValueError) as err:
        parser.error(str(err))
    print(json.dumps(summary, indent=2))
    return 0


def _value(parser: argparse.ArgumentParser, args: argparse.Namespace) -> int:
    import json

    from rftf_jax import data, pipeline, value_train

    if args.data is None:
        parser.error(
            "--data <dataset directory> is required for --stage value "
            f"(none in results/{args.preset}/demos/ABC)"
        )
    cfg = pipeline.get_preset(args.preset, args.seed).value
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
    import dataclasses

    from rftf_jax import bc, finetune, pipeline, value_train
    from rftf_jax.envs import PlaytableEnv, make_env, parse_scenes

    for flag in ("lr", "kl_coef", "kl_target"):
        if getattr(args, flag) is not None and not getattr(args, flag) >= 0:
            parser.error(f"--{flag.replace('_', '-')} must be >= 0, got {getattr(args, flag)}")
    if args.init is None or args.value is None:
        parser.error(
            "--stage ppo needs --init <BC checkpoint> and --value <value-model checkpoint> "
            f"(none found in results/{args.preset}/bc, results/{args.preset}/value)"
        )
    try:
        scenes = parse_scenes(args.env)
        policy, mcfg = bc.load_policy(args.init)
        value, vcfg = value_train.load_value(args.value)
    except (FileNotFoundError, ValueError) as err:
        parser.error(str(err))
    if mcfg != vcfg:
        parser.error("the policy and value checkpoints were made with different model configs")
    tasks = None if args.tasks is None else tuple(args.tasks)
    cfg = dataclasses.replace(
        pipeline.get_preset(args.preset, args.seed).ppo, dense=args.reward == "dense", tasks=tasks
    )
    # lr 0 keeps the policy as it is (the same setups and keys, no learning); kl_coef 0 stays 0 (the
    # adaptive rule only scales it): no KL penalty
    flags = {"lr": args.lr, "kl_estimator": args.kl_estimator, "advantage_norm": args.adv_norm,
             "kl_coef": args.kl_coef, "kl_target": args.kl_target}  # fmt: skip
    cfg = dataclasses.replace(cfg, **{k: v for k, v in flags.items() if v is not None})
    iterations = max(1, -(-args.episodes // cfg.num_envs))
    out = args.out or f"runs/ppo/{args.env}-{args.reward}"
    env = make_env(scenes, impl=args.impl, batch=cfg.num_envs)
    ids = [PlaytableEnv.scene_id(s) for s in scenes]
    try:
        finetune.train_ppo(
            env, cfg, mcfg, ids, policy, value, out, iterations, seed=args.seed, mesh=args.mesh
        )
    except ValueError as err:  # e.g. envs not divisible by the device count, an unknown task
        parser.error(str(err))
    return 0


if __name__ == "__main__":
    sys.exit(main())
