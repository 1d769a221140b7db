"""Figures of a protocol run as PNG (matplotlib, the `plot` extra): the value model's training (the
paper's Figure 3), value curves over an episode's time (Figure 4), the fine-tuning curves, a
fine-tuning sweep's held-out success (`sweep_curves`), fine-tuning curves pooled over seeds
(`seed_curves`) and the base policy's single-task success against
its demonstration budget (`budget_curve`).

    from rftf_jax import plots
    plots.plot_run("results/tiny")      # -> the paths written under results/tiny/figures/

Each figure is read from the files a run leaves (`rftf_jax.pipeline`): `value.train.jsonl` and
`value.metrics.jsonl` (value training), `stages/value-check.json` (expert episodes' values),
`ppo/<run>.value_examples.json` (the base policy's first rollouts of a fine-tuning run, scored by the
value model) and `ppo/<run>.metrics.jsonl` (fine-tuning). A figure whose inputs are missing is skipped.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

# the name suffix of a run fine-tuned with another seed than its sweep's --seed (bench/ppo_sweep.py)
RUN_SEED = re.compile(r"-seed(\d+)$")


def _plt():
    import matplotlib

    matplotlib.use("Agg")  # files only: no display on servers and CI
    import matplotlib.pyplot as plt

    return plt


def normalized(values, valid=None) -> np.ndarray:
    """`rewards.normalize_values` (the reward shaping's per-episode min-max to [0, 1]), with invalid
    entries as NaN so plots leave them out."""
    from rftf_jax import rewards

    v = np.asarray(values, np.float32)
    m = np.ones(v.shape, bool) if valid is None else np.asarray(valid, bool)
    return np.where(m, np.asarray(rewards.normalize_values(v, m)), np.nan)


def value_training(train_rows: list[dict], epoch_rows: list[dict], path) -> Path:
    """Loss and pairwise ordering accuracy over training steps (training windows), with the
    validation split's ordering accuracy at each epoch's end."""
    plt = _plt()
    fig, (ax_l, ax_a) = plt.subplots(1, 2, figsize=(9, 3.2))
    steps = [r["step"] for r in train_rows]
    ax_l.plot(steps, [r["loss"] for r in train_rows], color="C0")
    ax_l.set(xlabel="step", ylabel="temporal ranking loss", title="value model: loss")
    ax_a.plot(steps, [r["accuracy"] for r in train_rows], color="C0", label="training windows")
    if epoch_rows:
        ax_a.plot(
            [r["step"] for r in epoch_rows],
            [r["ordering_accuracy"] for r in epoch_rows],
            "o-",
            color="C3",
            label="validation episodes",
        )
    ax_a.set(xlabel="step", ylabel="ordering accuracy", title="value model: accuracy", ylim=(0.4, 1.0))
    ax_a.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def value_curves(expert: dict[str, list[dict]], rollouts: dict[str, dict], path) -> Path:
    """Normalised value against normalised time: expert episodes per dataset (`expert[label]` rows
    with "task" and normalised "values"), and policy rollouts (`rollouts[label]` with raw "values",
    "valid", "success", "task" per episode) drawn solid when they succeeded, dashed when they failed."""
    from rftf_jax.tasks import symbolic

    plt = _plt()
    panels = [(f"expert, {k}", "expert", v) for k, v in expert.items() if v]
    panels += [(f"base policy, {k}", "rollout", v) for k, v in rollouts.items()]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.2), squeeze=False)
    for ax, (title, kind, rows) in zip(axes[0], panels, strict=True):
        if kind == "expert":
            for i, r in enumerate(rows):
                v = np.asarray(r["values"])
                ax.plot(np.linspace(0, 1, v.size), v, color=f"C{i}", label=r["task"])
        else:
            for i, (v, m, ok, t) in enumerate(
                zip(rows["values"], rows["valid"], rows["success"], rows["task"], strict=True)
            ):
                y = normalized(v, m)
                n = int(np.sum(m))
                style = "-" if ok else "--"
                label = f"{symbolic.TASK_NAMES[int(t)]} ({'success' if ok else 'failure'})"
                ax.plot(np.linspace(0, 1, n), y[:n], style, color=f"C{i}", label=label)
        ax.set(
            title=title, xlabel="time (share of the episode)", ylabel="normalised value", ylim=(-0.05, 1.05)
        )
        ax.legend(fontsize=6, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def finetune_curves(curves: dict[str, list[dict]], path) -> Path:
    """Training success rate and KL to the base policy against fine-tuning episodes, per run."""
    plt = _plt()
    fig, (ax_s, ax_k) = plt.subplots(1, 2, figsize=(9, 3.2))
    for name, rows in curves.items():
        eps = [r["episodes"] for r in rows]
        style = "--" if name.endswith("sparse") else "-"
        ax_s.plot(eps, [r["success_rate"] for r in rows], style, marker=".", label=name)
        ax_k.plot(eps, [r["kl"] for r in rows], style, marker=".", label=name)
    ax_s.set(xlabel="episodes", ylabel="success rate (training rollouts)", title="fine-tuning")
    ax_k.set(xlabel="episodes", ylabel="KL to the base policy", title="fine-tuning: KL")
    ax_s.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def seed_curves(pooled: dict[str, dict], path) -> Path:
    """Fine-tuning curves pooled over fine-tuning seeds (`bench/protocol_seeds.py`'s `pool_curves`):
    left, each run's training success, mean +- se over the seeds against episodes; right, the paired
    dense - sparse differences likewise, with zero marked."""
    plt = _plt()
    fig, (ax_s, ax_d) = plt.subplots(1, 2, figsize=(9, 3.2))
    for name, c in pooled.items():
        ax = ax_d if " - " in name else ax_s
        eps, mean = np.asarray(c["episodes"]), np.asarray(c["mean"])
        style = "--" if name.endswith("sparse") and ax is ax_s else "-"
        (line,) = ax.plot(eps, mean, style, marker=".", label=f"{name} ({c['seeds']} seeds)")
        if c["se"] is not None:
            se = np.asarray(c["se"])
            ax.fill_between(eps, mean - se, mean + se, color=line.get_color(), alpha=0.2, lw=0)
    ax_d.axhline(0.0, color="0.5", lw=0.8)
    ax_s.set(xlabel="episodes", ylabel="success rate (training rollouts)", title="fine-tuning, over seeds")
    ax_d.set(xlabel="episodes", ylabel="difference in success rate", title="dense - sparse, paired by seed")
    for ax in (ax_s, ax_d):
        if ax.has_data():
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def _paired_se(row: dict, base: dict | None, mode: str) -> float:
    """Standard error of the per-episode difference between a sweep row and the base row (0 when
    their episodes are not both there, as in rows whose per-episode results were not kept)."""
    a = (row["eval"].get(mode) or {}).get("success")
    b = ((base or {}).get("eval", {}).get(mode) or {}).get("success")
    if not a or not b or len(a) != len(b) or len(a) < 2:
        return 0.0
    d = np.asarray(a, float) - np.asarray(b, float)
    return float(d.std(ddof=1) / np.sqrt(d.size))


def sweep_curves(rows: list[dict], path) -> Path:
    """Held-out single-task success against fine-tuning episodes, a line per run of a fine-tuning
    sweep (`bench/ppo_sweep.py`'s sweep.jsonl rows: run, reward, lr, episodes and per evaluation mode
    the mean over tasks), a panel per mode; each line starts at the base policy's row (episodes 0),
    dense solid, sparse dashed, a colour per learning rate and advantage norm (marked too), runs of
    another fine-tuning seed (`...-seedS`) lighter; error bars are the paired standard error against
    the base row, episode by episode."""
    plt = _plt()
    base = next((r for r in rows if r["run"] == "base"), None)
    modes = list((base or rows[0])["eval"])
    runs: dict[str, list[dict]] = {}
    for r in rows:
        if r["run"] != "base":
            runs.setdefault(r["run"], []).append(r)
    norm = lambda r: r.get("adv_norm") or "none"  # noqa: E731  (rows before session 31: none)
    colours = sorted({(rs[0]["lr"], norm(rs[0])) for rs in runs.values()})
    fig, axes = plt.subplots(1, len(modes), figsize=(4.6 * len(modes), 3.4), squeeze=False)
    for ax, mode in zip(axes[0], modes, strict=True):
        for name, rs in runs.items():
            rs = sorted(rs, key=lambda r: r["episodes"])
            pts = ([(0, base["eval"][mode]["mean_task_success"], 0.0)] if base else []) + [
                (r["episodes"], r["eval"][mode]["mean_task_success"], _paired_se(r, base, mode))
                for r in rs
                if mode in r["eval"]
            ]
            style = "--" if rs[0]["reward"] == "sparse" else "-"
            colour = f"C{colours.index((rs[0]['lr'], norm(rs[0])))}"
            marker = {"batch": "^", "task": "s"}.get(norm(rs[0]), ".")
            x, y, se = zip(*pts, strict=True)
            # another fine-tuning seed of a run (`--train-seeds`): its colour and style, drawn lighter
            extra = dict(alpha=0.45, lw=0.9) if RUN_SEED.search(name) else {}
            ax.errorbar(
                x, y, yerr=se, fmt=style, marker=marker, ms=4, capsize=2, color=colour, label=name, **extra
            )
        if base:
            ax.axhline(base["eval"][mode]["mean_task_success"], color="0.6", lw=0.8, zorder=0)
        ax.set(xlabel="fine-tuning episodes", ylabel="single-task success (held-out setups)",
               title=f"fine-tuning sweep, {mode} actions")  # fmt: skip
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def budget_means(points: list[dict]) -> dict[str, list[dict]]:
    """Per scenes, per demonstration budget (ascending, None = every demonstration last): the mean and
    sample standard deviation (0 for one) of `success` over the points (BC seeds) of that budget.
    points: [{"scenes": str, "budget": int | None, "success": float, ...}]."""
    groups: dict[str, dict] = {}
    for pt in points:
        groups.setdefault(pt["scenes"], {}).setdefault(pt["budget"], []).append(float(pt["success"]))
    order = lambda k: float("inf") if k is None else k  # noqa: E731
    return {
        scenes: [
            {
                "budget": k,
                "mean": float(np.mean(v)),
                "std": float(np.std(v, ddof=1)) if len(v) > 1 else 0.0,
                "n": len(v),
            }
            for k, v in sorted(by.items(), key=lambda kv: order(kv[0]))
        ]
        for scenes, by in groups.items()
    }


def budget_curve(
    points: list[dict], path, band: tuple[float, float] | None = (0.40, 0.85), title: str = ""
) -> Path:
    """Single-task success against BC's demonstrations per task (the base-policy issue's curve): a dot per
    point (a BC seed), a line through each budget's mean, a colour per scenes entry (`budget_means`'s
    points); the budgets on a log-2 axis with every demonstration ("all") one doubling past the
    largest, and `band` (the issue's 40-85% for D) shaded."""
    plt = _plt()
    means = budget_means(points)
    ks = sorted({pt["budget"] for pt in points if pt["budget"] is not None})
    has_all = any(pt["budget"] is None for pt in points)
    x_all = 2 * ks[-1] if ks else 1

    def xpos(k):
        return x_all if k is None else k

    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    if band:
        ax.axhspan(*band, color="0.9", zorder=0, label=f"{band[0]:.0%}-{band[1]:.0%}")
    for i, (scenes, rows) in enumerate(means.items()):
        colour = f"C{i}"
        pts = [pt for pt in points if pt["scenes"] == scenes]
        ax.plot([xpos(pt["budget"]) for pt in pts], [pt["success"] for pt in pts], "o", ms=4, alpha=0.5,
                color=colour)  # fmt: skip
        ax.plot([xpos(r["budget"]) for r in rows], [r["mean"] for r in rows], "-", marker="s", ms=5,
                color=colour, label=f"{scenes} (mean over seeds)")  # fmt: skip
    ax.set_xscale("log", base=2)
    ax.set_xticks(ks + [x_all] * has_all, [str(k) for k in ks] + ["all"] * has_all)
    ax.minorticks_off()
    ax.set(xlabel="demonstrations per task", ylabel="single-task success", title=title or "base policy (BC)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_run(root) -> list[str]:
    """Every figure whose inputs exist under a run's directory, into `<root>/figures/`; returns the
    paths written (relative to root)."""
    from rftf_jax.checkpoint import read_log

    root = Path(root)
    figs = root / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    written = []
    train = read_log(root / "value.train.jsonl")
    if train:
        written.append(
            value_training(train, read_log(root / "value.metrics.jsonl"), figs / "value_training.png")
        )
    check = root / "stages" / "value-check.json"
    expert = {}
    if check.exists():
        expert = {k: v.get("examples", []) for k, v in json.loads(check.read_text())["result"].items()}
    rollouts = {}
    for run in ("ABC-dense", "D-dense"):
        f = root / "ppo" / f"{run}.value_examples.json"
        if f.exists():
            rollouts[run.split("-")[0]] = json.loads(f.read_text())
    if any(expert.values()) or rollouts:
        written.append(value_curves(expert, rollouts, figs / "value_curves.png"))
    curves = {
        f"ppo-{f.name.removesuffix('.metrics.jsonl')}": read_log(f)
        for f in sorted((root / "ppo").glob("*.metrics.jsonl"))
    }
    if any(curves.values()):
        written.append(finetune_curves(curves, figs / "finetune_curves.png"))
    return [str(p.relative_to(root)) for p in written]
