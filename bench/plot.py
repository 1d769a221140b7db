"""Throughput against the number of envs, from a pipeline JSON (bench/pipeline.py --sweep, or suite.py's
pipeline.json): env steps/s of each benchmark (log-2 envs axis) and, beside it, full iteration over
physics only with the 0.75 goal.

    python bench/plot.py pipeline.json --out docs/bench/scaling.png

PNG needs matplotlib; without it (or with --out *.svg) the same curves go to an SVG written by hand.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

COLORS = {
    "physics": "#1f77b4",
    "env": "#2ca02c",
    "rollout": "#ff7f0e",
    "value": "#9467bd",
    "iteration": "#d62728",
}
GOAL = 0.75


def series(result: dict) -> tuple[dict, dict]:
    """({(what, horizon): [(envs, steps/s)]}, {horizon: [(envs, iteration / physics)]})."""
    lines: dict[tuple[str, int], list] = {}
    for r in result["rows"]:
        lines.setdefault((r["what"], r["horizon"]), []).append((r["num_envs"], r["env_steps_per_s"]))
    ratios: dict[int, list] = {}
    for size, s in result.get("summary", {}).get("by_size", {}).items():
        g = s.get("goal_iteration_vs_physics")
        if g:
            b, t = (int(x) for x in size.split("x"))
            ratios.setdefault(t, []).append((b, g["ratio"]))
    return {k: sorted(v) for k, v in lines.items()}, {k: sorted(v) for k, v in ratios.items()}


def title_of(result: dict) -> str:
    meta = result.get("meta") or {}
    return f"{meta.get('device_kind', '?')} ({meta.get('backend', '?')}), {meta.get('date_utc', '')[:10]}"


def plot_matplotlib(result: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lines, ratios = series(result)
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(12, 4.8), gridspec_kw={"width_ratios": [2, 1]})
    for (what, t), pts in sorted(lines.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        xs, ys = zip(*pts, strict=True)
        style = "-o" if len(pts) > 1 else "s"
        ax.plot(
            xs,
            ys,
            style,
            color=COLORS.get(what),
            label=f"{what}, horizon {t}",
            alpha=1 if len(pts) > 1 else 0.6,
        )
    plain = matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:,.0f}")
    ax.set_xscale("log", base=2)
    ax.xaxis.set_major_formatter(plain)
    ax.set_ylim(bottom=0)
    ax.set_xlabel("envs (batch)")
    ax.set_ylabel("env steps / s")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("throughput: " + title_of(result), fontsize=10)
    ax.yaxis.set_major_formatter(plain)
    for t, pts in sorted(ratios.items()):
        xs, ys = zip(*pts, strict=True)
        ax2.plot(xs, ys, "-o", label=f"horizon {t}")
    ax2.axhline(GOAL, color="k", ls="--", lw=1, label=f"goal {GOAL}")
    ax2.set_xscale("log", base=2)
    ax2.xaxis.set_major_formatter(plain)
    ax2.set_ylim(0, max([1.0] + [y for pts in ratios.values() for _, y in pts]) * 1.05)
    ax2.set_xlabel("envs (batch)")
    ax2.set_ylabel("iteration / physics (env steps/s)")
    ax2.grid(True, alpha=0.3)
    ax2.legend(fontsize=8)
    ax2.set_title("full iteration vs physics only", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)


def plot_svg(result: dict, out: Path) -> None:
    """The throughput panel as a plain SVG (no dependencies)."""
    lines, _ = series(result)
    w, h, ml, mr, mt, mb = 760, 420, 80, 200, 40, 50
    pts = [p for v in lines.values() for p in v]
    if not pts:
        raise SystemExit("no rows to plot")
    xs = [math.log2(x) for x, _ in pts]
    x0, x1 = min(xs) - 0.3, max(xs) + 0.3
    y1 = max(y for _, y in pts) * 1.1
    sx = lambda x: ml + (math.log2(x) - x0) / (x1 - x0) * (w - ml - mr)
    sy = lambda y: h - mb - y / y1 * (h - mt - mb)
    el = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" '
        'font-family="sans-serif" font-size="11">',
        f'<rect width="{w}" height="{h}" fill="white"/>',
        f'<text x="{ml}" y="20" font-size="13">throughput: {title_of(result)}</text>',
        f'<line x1="{ml}" y1="{h - mb}" x2="{w - mr}" y2="{h - mb}" stroke="black"/>',
        f'<line x1="{ml}" y1="{mt}" x2="{ml}" y2="{h - mb}" stroke="black"/>',
        f'<text x="{(ml + w - mr) / 2}" y="{h - 12}" text-anchor="middle">envs (batch)</text>',
        f'<text x="16" y="{(mt + h - mb) / 2}" transform="rotate(-90 16 {(mt + h - mb) / 2})" '
        'text-anchor="middle">env steps / s</text>',
    ]
    for e in range(math.ceil(x0), math.floor(x1) + 1):
        x = sx(2**e)
        el.append(f'<line x1="{x}" y1="{mt}" x2="{x}" y2="{h - mb}" stroke="#ddd"/>')
        el.append(f'<text x="{x}" y="{h - mb + 15}" text-anchor="middle">{2**e}</text>')
    step = 10 ** math.floor(math.log10(y1 / 5))
    step *= next(m for m in (1, 2, 5, 10) if y1 / (step * m) <= 6)
    y = 0.0
    while y <= y1:
        el.append(f'<line x1="{ml}" y1="{sy(y)}" x2="{w - mr}" y2="{sy(y)}" stroke="#ddd"/>')
        el.append(f'<text x="{ml - 5}" y="{sy(y) + 4}" text-anchor="end">{y:,.0f}</text>')
        y += step
    for i, ((what, t), pts) in enumerate(sorted(lines.items(), key=lambda kv: (kv[0][1], kv[0][0]))):
        c = COLORS.get(what, "#555")
        if len(pts) > 1:
            path = " ".join(f"{sx(x):.1f},{sy(y):.1f}" for x, y in pts)
            el.append(f'<polyline points="{path}" fill="none" stroke="{c}" stroke-width="2"/>')
        for x, y in pts:
            el.append(f'<circle cx="{sx(x):.1f}" cy="{sy(y):.1f}" r="3.5" fill="{c}"/>')
        ly = mt + 14 * i
        el.append(f'<rect x="{w - mr + 15}" y="{ly - 8}" width="10" height="10" fill="{c}"/>')
        el.append(f'<text x="{w - mr + 30}" y="{ly + 1}">{what}, horizon {t}</text>')
    el.append("</svg>")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(el) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("json", help="pipeline JSON with rows at several num_envs")
    p.add_argument("--out", default="docs/bench/scaling.png")
    args = p.parse_args(argv)
    with open(args.json) as f:
        result = json.load(f)
    out = Path(args.out)
    if out.suffix == ".svg":
        plot_svg(result, out)
    else:
        try:
            plot_matplotlib(result, out)
        except ImportError:
            out = out.with_suffix(".svg")
            print(f"matplotlib is not installed: writing {out} instead", file=sys.stderr)
            plot_svg(result, out)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
