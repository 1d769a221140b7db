"""Does RFTF's fine-tuning move a base policy that has room to improve? A small, controlled check of
the whole method on a few tasks in one scene, sized for a CPU: expert demonstrations of the tasks
(DART), a BC base policy on them, the value model from it, then PPO fine-tuning with the dense
temporal-feedback reward and with the sparse success-only reward, and closed-loop single-task
success of the base and of both fine-tuned policies on the same setups (evaluation phrasings, and
the fine-tuning phrasings).

    python bench/rftf_check.py --stage all                      # everything, one process
    python bench/rftf_check.py --stage base                     # demos, BC, value model, base policy
    python bench/rftf_check.py --stage ppo --reward dense       # then these two side by side
    python bench/rftf_check.py --stage ppo --reward sparse
    python bench/rftf_check.py --stage report                   # the table, rftf_check.json

Every stage reuses what <out-dir> already holds for the same settings (the dataset, checkpoints,
which resume, and the per-policy evaluations), so the stages can run in separate processes, one a
core. The fine-tuning draws only the chosen tasks (`FinetuneConfig.tasks`), with fine-tuning
phrasings; the evaluation setups are the same draw for every policy, so the comparison is paired.
A fine-tuning run with other PPO settings (--lr, --iterations, --num-envs, --epochs, --minibatches)
gets its own name (ppo-dense-iterations6-lr0.001) beside the default ones, sharing the base stage;
`--stage report` lists them all.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import benchlib  # puts the repo root on sys.path

DEFAULT_TASKS = ("lift_red_block_table", "rotate_red_block_right", "push_red_block_left")
# the fine-tuning settings: a run that changes one of them gets its own directory (ppo-dense-lr0.001)
# and evaluation, while the base policy's evaluation is shared by every run
PPO_KEYS = ("num_envs", "iterations", "lr", "epochs", "minibatches")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--stage", default="all", choices=("all", "base", "ppo", "report"))
    p.add_argument("--reward", default="dense", choices=("dense", "sparse"), help="--stage ppo: the reward")
    p.add_argument("--scene", default="A", help="scene of demonstrations, fine-tuning and evaluation")
    p.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS), help="task names")
    p.add_argument("--episodes", type=int, default=192, help="demonstration setups (all tasks)")
    p.add_argument("--demo-horizon", type=int, default=120, help="step limit of a demonstration")
    p.add_argument("--bc-steps", type=int, default=3000, help="BC optimiser steps (batch 256, lr 1e-3)")
    p.add_argument("--value-steps", type=int, default=150, help="value-model optimiser steps (32 windows)")
    p.add_argument("--value-lr", type=float, default=3e-4)
    p.add_argument("--num-envs", type=int, default=24, help="fine-tuning episodes per iteration")
    p.add_argument("--iterations", type=int, default=10, help="fine-tuning iterations")
    p.add_argument("--horizon", type=int, default=360, help="step limit of fine-tuning and evaluation")
    p.add_argument("--lr", type=float, default=1e-4, help="fine-tuning learning rate (action head)")
    p.add_argument("--epochs", type=int, default=4, help="PPO epochs per iteration")
    p.add_argument("--minibatches", type=int, default=8, help="PPO minibatches per epoch")
    p.add_argument("--eval-episodes", type=int, default=16, help="per task and phrasing split")
    p.add_argument("--impl", default=None, choices=("jax", "warp"))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out-dir", default="runs/rftf_check")
    args = p.parse_args(argv)
    t0 = time.perf_counter()

    import jax
    import numpy as np

    from rftf_jax import (
        bc,
        checkpoint,
        data,
        demos,
        evaluate,
        finetune,
        jaxcache,
        models,
        pipeline,
        value_train,
    )
    from rftf_jax.envs import PlaytableEnv, layouts, make_env
    from rftf_jax.tasks import symbolic

    jaxcache.enable()
    tasks = tuple(args.tasks)
    try:
        symbolic.task_mask(tasks)
        scene = layouts.parse_scenes(args.scene)
    except ValueError as err:
        p.error(str(err))
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mcfg = models.ModelConfig()
    scene_ids = [PlaytableEnv.scene_id(s) for s in scene]
    task_ids = [symbolic.TASK_IDS[t] for t in tasks]
    ppo_cfg = lambda reward: finetune.FinetuneConfig(  # noqa: E731
        num_envs=args.num_envs, horizon=args.horizon, lr=args.lr, epochs=args.epochs,
        minibatches=args.minibatches, dense=reward == "dense", tasks=tasks,
    )  # fmt: skip
    paths = {"demos": out / "demos", "bc": out / "bc", "value": out / "value"}
    eval_path = lambda name: out / f"eval_{name}.json"  # noqa: E731
    settings = {k: v for k, v in vars(args).items() if k not in ("stage", "reward")}
    base_settings = {k: v for k, v in settings.items() if k not in PPO_KEYS}
    changed = [k for k in PPO_KEYS if getattr(args, k) != p.get_default(k)]
    ppo_name = lambda reward: f"ppo-{reward}" + "".join(f"-{k}{getattr(args, k):g}" for k in changed)  # noqa: E731

    env = None

    def get_env():
        nonlocal env
        if env is None:
            env = make_env(scene, impl=args.impl, batch=max(args.num_envs, args.eval_episodes * len(tasks)))
        return env

    def evaluate_policy(name: str, params) -> dict:
        """Single-task success on the same setups for every policy (keys from --seed only)."""
        if eval_path(name).exists():
            saved = json.loads(eval_path(name).read_text())
            if saved["settings"] == (base_settings if name == "base" else settings):
                print(f"{name}: evaluation reused from {eval_path(name)}")
                return saved
        t = time.perf_counter()
        run = evaluate.make_chain_evaluator(get_env(), lambda prm: bc.greedy_policy(prm, mcfg), args.horizon)
        result = {"policy": name, "settings": base_settings if name == "base" else settings}
        for split in ("eval", "train"):
            setups = evaluate.task_setups(
                jax.random.PRNGKey(args.seed + 5), args.eval_episodes, scene_ids, task_ids, split=split
            )
            result[split] = evaluate.single_task_success(
                run, params, jax.random.PRNGKey(args.seed + 6), setups
            )
        result["wall_s"] = round(time.perf_counter() - t, 1)
        benchlib.write_json(eval_path(name), result)
        ev, tr = (result[k]["mean_task_success"] for k in ("eval", "train"))
        print(f"{name}: eval phrasings {ev:.3f}, train phrasings {tr:.3f}")
        return result

    def base_stage():
        dcfg = demos.DemoConfig(
            scenes=scene, episodes=args.episodes, batch=min(32, args.episodes), horizon=args.demo_horizon,
            chains=False, seed=args.seed, tasks=tasks, impl=get_env().impl,
            expert=pipeline.DEMO_EXPERT, exec_noise=pipeline.DEMO_EXEC_NOISE,
        )  # fmt: skip
        wanted = json.loads(json.dumps(dataclasses.asdict(dcfg)))
        if not (paths["demos"].exists() and data.Dataset.open(paths["demos"]).meta.get("config") == wanted):
            demos.generate(dcfg, paths["demos"], overwrite=True, env=get_env())
        bcfg = bc.BCConfig(batch=256, lr=1e-3, steps=args.bc_steps, save_every=args.bc_steps, seed=args.seed,
                           model=mcfg)  # fmt: skip
        bc.train_bc(bcfg, paths["demos"], paths["bc"])
        policy, _ = bc.load_policy(paths["bc"])
        steps = max(1, args.value_steps // 3)
        vcfg = value_train.ValueTrainConfig(lr=args.value_lr, epochs=3, steps_per_epoch=steps, seed=args.seed,
                                            model=mcfg)  # fmt: skip
        value_train.train_value(vcfg, paths["demos"], paths["value"], init_params=policy)
        evaluate_policy("base", policy)

    def ppo_stage(reward: str):
        for k in ("bc", "value"):
            if not paths[k].exists():
                p.error(f"no {k} checkpoint in {paths[k]}: run --stage base first")
        policy, _ = bc.load_policy(paths["bc"])
        value, _ = value_train.load_value(paths["value"])
        finetune.train_ppo(
            get_env(), ppo_cfg(reward), mcfg, scene_ids, policy, value, out / ppo_name(reward),
            args.iterations, seed=args.seed,
        )  # fmt: skip
        tuned, _ = bc.load_policy(out / ppo_name(reward))
        evaluate_policy(ppo_name(reward), tuned)

    def report():
        names = ["base"] + sorted(f.stem[len("eval_") :] for f in out.glob("eval_ppo-*.json"))
        rows = {n: json.loads(eval_path(n).read_text()) for n in names if eval_path(n).exists()}
        base = rows.get("base")
        value_log = checkpoint.run_log(out / "value")
        value_epochs = checkpoint.read_log(value_log)
        finetune_logs = {}
        for name in names[1:]:
            log = checkpoint.run_log(out / name)
            if log.exists():
                finetune_logs[name] = checkpoint.read_log(log)
        result = {
            "benchmark": "rftf_check", "meta": benchlib.meta(), "settings": settings,
            "value": value_epochs, "finetune": finetune_logs, "policies": {},
        }  # fmt: skip
        head = ["policy", *tasks, "mean, eval phrasings", "mean, train phrasings", "paired vs base (eval)"]
        print("| " + " | ".join(head) + " |")
        print("|---" * (len(tasks) + 4) + "|")
        for name, r in rows.items():
            ev, tr = r["eval"], r["train"]
            paired = ""
            if base is not None and name != "base":
                a, b = np.asarray(base["eval"]["success"]), np.asarray(ev["success"])
                paired = f"+{int((~a & b).sum())} / -{int((a & ~b).sum())}"
            keep = ("mean_task_success", "per_task")
            result["policies"][name] = {
                "eval": {k: ev[k] for k in keep}, "train": {k: tr[k] for k in keep}, "paired": paired,
            }  # fmt: skip
            cells = " | ".join(f"{ev['per_task'][t]:.2f}" for t in tasks)
            means = f"{ev['mean_task_success']:.3f} | {tr['mean_task_success']:.3f}"
            print(f"| {name} | {cells} | {means} | {paired} |")
        benchlib.write_json(out / "rftf_check.json", result)

    if args.stage in ("all", "base"):
        base_stage()
    if args.stage == "ppo":
        ppo_stage(args.reward)
    if args.stage == "all":
        ppo_stage("dense")
        ppo_stage("sparse")
    if args.stage in ("all", "report"):
        report()
    print(f"wall {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
