"""A fine-tuning sweep on fixed evaluation setups: RFTF runs (reward and learning rate per run) from one
base policy and value model, each scored every --eval-every episodes by single-task success in D
(evaluation phrasings, the same setups and keys for every policy, the base included), so that runs
and checkpoints pair episode by episode.

    python bench/ppo_sweep.py --bc results/paper/bc --value results/paper/value \\
        --runs dense:3e-4 sparse:3e-4 dense:1e-4 --episodes 3000 --eval-every 1000 --out-dir sweep/
    python bench/ppo_sweep.py --bc B --value V --smoke --runs dense:1e-3 --episodes 4 --eval-every 2 \
        --eval-episodes 1 --out-dir /tmp/s  # 2 envs x 3 steps, 3-step evaluations: that it runs (CPU)

Every run uses the paper preset's fine-tuning config (rftf_jax/pipeline.py) apart from the reward, the
lr and the advantage norm (a run REWARD:LR:NORM, NORM none, batch or task; --kl-estimator for all
runs), fine-tunes in --env (fine-tuning phrasings), and shares one compiled iteration with the others
of its norm (reward and lr are arguments of the program, `finetune.make_train_iteration`). The
evaluation acts with sampled actions (the policy fine-tuning trains; `--greedy` adds greedy scoring)
on the setups of the pipeline's tasks-* steps (seed + 17, + 18), padded as there so the compiled
evaluator is shared.

Writes `<out-dir>/sweep.jsonl`, one row per evaluation point as it ends (so a run cut short keeps
what finished; `<out-dir>/sweep.png` draws them at the end, `plots.sweep_curves`): run, reward, lr,
episodes, the last iteration's metrics, and per evaluation mode the mean over tasks, per-task rates
and each episode's success. `--deadline S` (seconds from process start) starts a step (a chunk of
fine-tuning and its evaluation) only when it would end by then if it took as long as the longest step
so far (`step_fits`; a GPU call's timeout would otherwise cut a step, compile and all). Run again
with the same --out-dir, it continues: the evaluation points already in sweep.jsonl are skipped
(fine-tuning resumes from each run's last checkpoint), so a sweep may span several GPU calls on one
warm machine, or grow by new --runs. `--train-seeds 0 1 2` repeats every run with each fine-tuning
seed on the same evaluation setups (all runs of one seed, then the next): the spread between
training runs, against which the paired differences between rewards can be read.
"""

from __future__ import annotations

import time

T_START = time.perf_counter()

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import benchlib  # noqa: E402  (puts the repo root on sys.path)


def parse_run(text: str) -> tuple[str, float, str]:
    """REWARD:LR[:NORM] -> (reward, lr, advantage norm, "none" when not given)."""
    parts = text.split(":")
    reward, lr, norm = (parts + ["none"])[:3] if len(parts) in (2, 3) else ("", "", "")
    if reward not in ("dense", "sparse") or not lr or norm not in ("none", "batch", "task"):
        raise argparse.ArgumentTypeError(
            f"a run is REWARD:LR[:NORM] with REWARD dense or sparse, NORM none, batch or task; got {text!r}"
        )
    return reward, float(lr), norm


def step_fits(elapsed: float, longest: float, deadline: float | None) -> bool:
    """Whether a step may start `elapsed` seconds in: one as long as the `longest` so far (0 before the
    first) must end by `deadline` (None: no limit). The longest is usually a run's first, which
    compiles, so a later run's first (a new program when its settings differ) is judged by it."""
    return deadline is None or elapsed + longest <= deadline


def built(impl: str | None, batch: int, max_steps: int, mcfg, modes: tuple[str, ...]):
    """The env and the chain evaluators (one per mode) of a sweep's settings -> (env, {mode: run}),
    kept for the process: a later `main` call with the same settings (a test, a notebook) reuses
    their traced and compiled programs, and through the same env `finetune`'s memo of the iteration,
    where a new env would trace and compile them all again."""
    from rftf_jax import bc, evaluate
    from rftf_jax.envs import make_env

    key = (impl, batch, max_steps, mcfg, modes)
    if key not in _BUILT:
        env = make_env("ABCD", impl=impl, batch=batch)
        runs = {
            m: evaluate.make_chain_evaluator(
                env, lambda prm, s=m == "sample": bc.policy(prm, mcfg, sample=s), max_steps
            )
            for m in modes
        }
        _BUILT[key] = env, runs
    return _BUILT[key]


_BUILT: dict = {}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bc", required=True, help="base policy checkpoint")
    p.add_argument("--value", required=True, help="value-model checkpoint")
    p.add_argument("--env", default="D", help="scenes to fine-tune in")
    p.add_argument("--runs", nargs="+", type=parse_run, default=[("dense", 3e-4, "none")],
                   help="REWARD:LR[:NORM] ... (NORM: FinetuneConfig.advantage_norm, none)")  # fmt: skip
    p.add_argument("--episodes", type=int, default=3000)
    p.add_argument("--eval-every", type=int, default=1000, help="episodes between evaluations")
    p.add_argument("--eval-episodes", type=int, default=20, help="episodes per task")
    p.add_argument("--greedy", action="store_true", help="also score with greedy actions")
    p.add_argument("--kl-estimator", default="k3", choices=("k3", "k2"),
                   help="ppo.kl_to_reference's estimator for every run (k2: runs named ...-k2)")  # fmt: skip
    p.add_argument("--kl-coef", type=float, default=None,
                   help="initial KL coefficient of every run (0: no penalty; runs named -klc0)")  # fmt: skip
    p.add_argument("--kl-target", type=float, default=None,
                   help="the adaptive KL target for every run (runs named ...-klt0.1)")  # fmt: skip
    p.add_argument("--smoke", action="store_true", help="2 envs x 3 steps, 3-step evaluations (tests)")
    p.add_argument("--impl", default=None, choices=("jax", "warp"))
    p.add_argument(
        "--seed", type=int, default=0, help="the evaluation setups' seed, and the runs' by default"
    )
    p.add_argument("--train-seeds", type=int, nargs="+", default=None,
                   help="fine-tune every run with each of these seeds (default: --seed), scored on --seed's "
                        "setups; a run of another seed than --seed is named ...-seedS")  # fmt: skip
    p.add_argument("--deadline", type=float, default=None, help="seconds from start; later steps skipped")
    p.add_argument("--out-dir", required=True)
    args = p.parse_args(argv)

    import jax

    from rftf_jax import bc, checkpoint, evaluate, finetune, jaxcache, pipeline, value_train
    from rftf_jax.envs import PlaytableEnv, layouts

    jaxcache.enable()
    try:
        scenes = layouts.parse_scenes(args.env)
        policy, mcfg = bc.load_policy(args.bc)
        value, _ = value_train.load_value(args.value)
    except (ValueError, FileNotFoundError) as err:
        p.error(str(err))
    preset = pipeline.get_preset("paper")
    base_cfg, max_steps = preset.ppo, preset.eval_max_steps
    if args.smoke:
        base_cfg, max_steps = dataclasses.replace(base_cfg, num_envs=2, horizon=3, minibatches=2), 3
    iters_per_eval = max(1, args.eval_every // base_cfg.num_envs)
    iterations = max(1, -(-args.episodes // base_cfg.num_envs))
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log = out / "sweep.jsonl"

    # as the pipeline: one env of all four scenes, evaluations padded to its n_eval rows
    ids = [PlaytableEnv.scene_id(s) for s in scenes]
    setups = evaluate.task_setups(jax.random.PRNGKey(args.seed + 17), args.eval_episodes, [3], split="eval")
    n = int(setups[2].shape[0])
    pad_to = n if args.smoke else max(preset.eval_sequences * len(preset.eval_seeds), n)
    # a sweep continued in the same directory must score the same setups as the rows already there
    settings_file = out / "settings.json"
    if log.exists() and settings_file.exists():
        before = json.loads(settings_file.read_text())["settings"]
        for k in ("env", "seed", "eval_every", "eval_episodes", "greedy", "smoke"):
            if before.get(k) != vars(args)[k]:
                p.error(f"{log} was written with --{k.replace('_', '-')} {before.get(k)!r}; "
                        f"continue it with the same or use another --out-dir")  # fmt: skip
    modes = ("sample", "greedy") if args.greedy else ("sample",)
    env, evaluators = built(args.impl, max(base_cfg.num_envs, pad_to), max_steps, mcfg, modes)
    meta = {
        "meta": benchlib.meta(),
        "settings": vars(args) | {"impl": env.impl, "ppo": dataclasses.asdict(base_cfg)},
    }
    settings_file.write_text(json.dumps(meta, indent=1, default=str))
    logged = set()
    if log.exists():
        logged = {(r["run"], r["episodes"]) for r in checkpoint.read_log(log)}

    longest = 0.0  # the longest step of this call so far, in seconds

    def late() -> bool:
        return not step_fits(time.perf_counter() - T_START, longest, args.deadline)

    def score(params) -> dict:
        res = {}
        for m, run in evaluators.items():
            t0 = time.perf_counter()
            r = evaluate.single_task_success(
                run, params, jax.random.PRNGKey(args.seed + 18), setups, pad_to=pad_to
            )
            res[m] = r | {"wall_s": round(time.perf_counter() - t0, 1)}
        return res

    def write(row: dict) -> None:
        with open(log, "a", encoding="utf-8") as f:
            f.write(json.dumps(row) + "\n")
        ev = "  ".join(f"{m} {row['eval'][m]['mean_task_success']:.3f}" for m in row["eval"])
        print(
            f"{row['run']} @ {row['episodes']} episodes: {ev}  (t = {time.perf_counter() - T_START:.0f} s)",
            flush=True,
        )

    if ("base", 0) not in logged:
        write({"run": "base", "reward": None, "lr": 0.0, "episodes": 0, "eval": score(policy)})
    # the KL settings are every run's: one name suffix and one set of overrides
    suffix = "" if args.kl_estimator == "k3" else f"-{args.kl_estimator}"
    suffix += "" if args.kl_coef is None else f"-klc{args.kl_coef:g}"
    suffix += "" if args.kl_target is None else f"-klt{args.kl_target:g}"
    kl = {k: getattr(args, k) for k in ("kl_coef", "kl_target") if getattr(args, k) is not None}
    train_seeds = list(dict.fromkeys(args.train_seeds or [args.seed]))  # a seed given twice runs once
    # seed-major: a sweep cut by its deadline leaves every run of the seeds it reached, so the
    # runs (dense against sparse, say) compare within each training seed
    for (reward, lr, norm), train_seed in ((r, t) for t in train_seeds for r in args.runs):
        name = f"{reward}-lr{lr:g}" + ("" if norm == "none" else f"-norm{norm}") + suffix
        name += "" if train_seed == args.seed else f"-seed{train_seed}"
        cfg = dataclasses.replace(base_cfg, dense=reward == "dense", lr=lr, kl_estimator=args.kl_estimator,
                                  advantage_norm=norm, **kl)  # fmt: skip
        ckpt = out / name
        done = 0
        while done < iterations and not late():
            done = min(iterations, done + iters_per_eval)
            if (name, done * cfg.num_envs) in logged:
                continue
            t0 = time.perf_counter()
            finetune.train_ppo(env, cfg, mcfg, ids, policy, value, ckpt, done, seed=train_seed, progress=True)
            train_s = time.perf_counter() - t0
            params, _ = bc.load_policy(ckpt)
            # iteration `done`'s metrics from the run's log, also when this call trained nothing (an
            # earlier call reached `done` and was cut before its evaluation)
            last = checkpoint.read_log(checkpoint.run_log(ckpt))[-1]
            write({"run": name, "reward": reward, "lr": lr, "adv_norm": norm, "train_seed": train_seed,
                   "episodes": done * cfg.num_envs, "train_s": round(train_s, 1), "last": last,
                   "eval": score(params)})  # fmt: skip
            longest = max(longest, time.perf_counter() - t0)
    print(f"done in {time.perf_counter() - T_START:.0f} s -> {log}")
    try:
        from rftf_jax import plots

        plots.sweep_curves(checkpoint.read_log(log), out / "sweep.png")
    except ImportError:  # matplotlib is the optional `plot` extra
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
