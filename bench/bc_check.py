"""Can behaviour cloning learn a few tasks? Expert demonstrations of the chosen tasks in one scene,
a BC run on them, then closed-loop single-task success on those tasks (training and evaluation
phrasings). A small, controlled check of the BC objective and its settings, before a full run.

    python bench/bc_check.py --out-dir runs/bc_check                      # 3 tasks, ~15 min on 2 CPU cores
    python bench/bc_check.py --mean-weight none --out-dir runs/bc_nll     # the plain-likelihood loss

The dataset is reused when --out-dir already holds one made with the same settings (delete it to
regenerate). Writes <out-dir>/bc_check.json and prints a per-task table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import benchlib  # puts the repo root on sys.path

DEFAULT_TASKS = ("open_drawer", "move_slider_left", "turn_on_led")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default="A", help="demonstration scenes, a subset of ABCD")
    p.add_argument("--eval-scene", default=None, help="scenes of the closed-loop check (default --scene)")
    p.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS), help="task names, or 'all' (startable)")
    p.add_argument("--batch", type=int, default=32, help="demonstration envs per rollout")
    p.add_argument("--episodes", type=int, default=192, help="demonstration setups (all tasks)")
    p.add_argument("--horizon", type=int, default=120, help="step limit of demos and evaluation")
    p.add_argument("--eval-horizon", type=int, default=None, help="step limit of the evaluation (--horizon)")
    p.add_argument("--steps", type=int, default=3000, help="BC optimiser steps")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--mean-weight", default="30", help="bc.BCConfig.mean_weight, or 'none'")
    p.add_argument("--schedule", default="constant", choices=("cosine", "constant"), help="BCConfig.schedule")
    p.add_argument("--clip-norm", default="none", help="bc.BCConfig.clip_norm, or 'none'")
    p.add_argument("--gripper-lookahead", type=int, default=0, help="0 off (BCConfig default 3)")
    p.add_argument("--eval-episodes", type=int, default=16, help="per task and phrasing split")
    p.add_argument("--action-noise", type=float, default=0.0, help="experts.ExpertConfig.action_noise")
    p.add_argument("--goal-jitter", type=float, default=0.0, help="experts.ExpertConfig.goal_jitter (m)")
    p.add_argument("--timing-jitter", type=int, default=0, help="experts.ExpertConfig.timing_jitter")
    p.add_argument("--exec-noise", type=float, default=0.0, help="demos.DemoConfig.exec_noise (DART)")
    p.add_argument("--absolute-obs", action="store_true", help="models.ModelConfig(ee_relative=False)")
    p.add_argument("--no-absolute-xy", action="store_true", help="models.ModelConfig(absolute_xy=False)")
    p.add_argument("--no-joints", action="store_true", help="models.ModelConfig(joint_angles=False)")
    p.add_argument("--handle-tokens", action="store_true", help="models.ModelConfig(handle_tokens=True)")
    p.add_argument("--layout-mix", type=float, default=0.0, help="bc.BCConfig.layout_mix (probability)")
    p.add_argument(
        "--ema-decay", type=float, default=None,
        help="bc.BCConfig.ema_decay: also score the last parameters beside the average (closed_loop_raw)",
    )  # fmt: skip
    p.add_argument("--impl", default=None, choices=("jax", "warp"))
    p.add_argument("--seed", type=int, default=0, help="demonstrations (and BC unless --bc-seed)")
    p.add_argument("--bc-seed", type=int, default=None, help="BC's init and batches, and the evaluation")
    p.add_argument("--out-dir", default="runs/bc_check")
    args = p.parse_args(argv)
    t0 = time.perf_counter()

    import jax

    from rftf_jax import bc, data, demos, evaluate, experts, jaxcache, models
    from rftf_jax.envs import PlaytableEnv, layouts, make_env
    from rftf_jax.tasks import symbolic

    jaxcache.enable()
    tasks = None if args.tasks == ["all"] else tuple(args.tasks)
    eval_scenes = args.eval_scene or args.scene
    try:
        demos.task_mask(tasks)
        args.scene, eval_scenes = layouts.parse_scenes(args.scene), layouts.parse_scenes(eval_scenes)
        scenes = layouts.parse_scenes("".join(set(args.scene + eval_scenes)))
    except ValueError as err:
        p.error(str(err))
    weight = None if args.mean_weight.lower() == "none" else float(args.mean_weight)
    out = Path(args.out_dir)
    env = make_env(scenes, impl=args.impl)
    dcfg = demos.DemoConfig(
        scenes=args.scene,
        episodes=args.episodes,
        batch=min(args.batch, args.episodes),
        horizon=args.horizon,
        chains=False,
        seed=args.seed,
        tasks=tasks,
        impl=env.impl,
        expert=experts.ExpertConfig(
            action_noise=args.action_noise, goal_jitter=args.goal_jitter, timing_jitter=args.timing_jitter
        ),
        exec_noise=args.exec_noise,
    )

    noise = (args.action_noise, args.goal_jitter, args.timing_jitter)
    name = "demos_noise_" + "_".join(f"{v:g}" for v in noise) if any(noise) else "demos"
    path = out / (name + (f"_exec{args.exec_noise:g}" if args.exec_noise else ""))
    wanted = json.loads(json.dumps(dataclasses.asdict(dcfg) | {"impl": env.impl}))
    same = path.exists() and data.Dataset.open(path).meta.get("config") == wanted
    demo_info = None
    if not same:
        demo_info = demos.generate(dcfg, path, overwrite=True, env=env)
    mcfg = models.ModelConfig(
        ee_relative=not args.absolute_obs,
        absolute_xy=not args.no_absolute_xy,
        joint_angles=not args.no_joints,
        handle_tokens=args.handle_tokens,
    )
    bc_seed = args.seed if args.bc_seed is None else args.bc_seed
    clip = None if args.clip_norm.lower() == "none" else float(args.clip_norm)
    bcfg = bc.BCConfig(batch=256, lr=args.lr, steps=args.steps, save_every=args.steps, seed=bc_seed,
                       model=mcfg, mean_weight=weight, schedule=args.schedule, clip_norm=clip,
                       gripper_lookahead=args.gripper_lookahead, layout_mix=args.layout_mix,
                       ema_decay=args.ema_decay)  # fmt: skip
    obs = ("abs" if args.absolute_obs else "rel") + ("_noxy" if args.no_absolute_xy else "")
    obs += ("_nojoints" if args.no_joints else "") + ("_handles" if args.handle_tokens else "")
    opt = f"{args.schedule}_clip{args.clip_norm}"
    opt += f"_ga{args.gripper_lookahead}" if args.gripper_lookahead else ""
    opt += f"_mix{args.layout_mix:g}" if args.layout_mix else ""
    opt += f"_ema{args.ema_decay:g}" if args.ema_decay else ""
    ckpt = out / f"bc_{obs}_{opt}_lr{args.lr:g}_w{args.mean_weight}_s{args.steps}_seed{bc_seed}_{path.name}"
    bc_info = bc.train_bc(bcfg, path, ckpt)
    run = evaluate.make_chain_evaluator(
        env, lambda prm: bc.greedy_policy(prm, mcfg), args.eval_horizon or args.horizon
    )
    task_ids = None if tasks is None else [symbolic.TASK_IDS[t] for t in tasks]

    setups = {
        split: evaluate.task_setups(
            jax.random.PRNGKey(bc_seed + 5),
            args.eval_episodes,
            [PlaytableEnv.scene_id(s) for s in eval_scenes],
            task_ids,
            split=split,
        )
        for split in ("train", "eval")
    }

    def closed_loop_of(params) -> dict:
        """Success per phrasing split on the same setups and keys (paired across parameters)."""
        key = jax.random.PRNGKey(bc_seed + 6)
        return {split: evaluate.single_task_success(run, params, key, su) for split, su in setups.items()}

    closed_loop = closed_loop_of(bc.load_policy(ckpt)[0])
    extra = {}
    if args.ema_decay:
        extra["closed_loop_raw"] = closed_loop_of(bc.load_policy(ckpt, ema=False)[0])
    result = {
        "benchmark": "bc_check",
        "meta": benchlib.meta(),
        "settings": vars(args),
        "demos": demo_info or {"reused": str(path)},
        "bc": bc_info,
        "closed_loop": closed_loop,
        **extra,
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    benchlib.write_json(out / "bc_check.json", result)
    print("| task | train phrasings | eval phrasings |\n|---|---|---|")
    for t in closed_loop["train"]["per_task"]:
        tr, ev = (closed_loop[s]["per_task"][t] for s in ("train", "eval"))
        print(f"| {t} | {tr:.2f} | {ev:.2f} |")
    if extra:
        raw = extra["closed_loop_raw"]
        print("the last parameters:", {s: round(raw[s]["mean_task_success"], 3) for s in raw})
    print(f"bc: {bc_info['metrics']}; wall {result['wall_s']} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
