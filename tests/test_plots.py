"""The run's figures are drawn from the files a protocol run leaves (synthetic ones here)."""

import json

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from rftf_jax import plots  # noqa: E402


def _write_run(root):
    (root / "stages").mkdir(parents=True)
    (root / "ppo").mkdir()
    rows = [{"step": s, "loss": 0.7 - s / 1000, "accuracy": 0.5 + s / 500} for s in range(1, 200, 10)]
    (root / "value.train.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    epochs = [{"epoch": 1, "step": 100, "ordering_accuracy": 0.8, "spearman": 0.7}]
    (root / "value.metrics.jsonl").write_text(json.dumps(epochs[0]) + "\n")
    examples = [{"episode": 0, "task": "open_drawer", "values": [0.0, 0.4, 1.0]}]
    check = {"result": {"ABC-val": {"examples": examples}, "D": {"examples": examples}}}
    (root / "stages" / "value-check.json").write_text(json.dumps(check))
    ex = {
        "values": [[0.1, 0.3, 0.2, 0.0], [0.5, 0.1, 0.0, 0.0]],
        "valid": [[True, True, True, False], [True, True, True, True]],
        "success": [True, False],
        "task": [0, 3],
    }
    (root / "ppo" / "D-dense.value_examples.json").write_text(json.dumps(ex))
    for run in ("D-dense", "D-sparse"):
        m = [{"episodes": 8 * i, "success_rate": 0.1 * i, "kl": 0.01 * i} for i in (1, 2)]
        (root / "ppo" / f"{run}.metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in m))


def test_every_figure_is_written_from_a_runs_files(tmp_path):
    _write_run(tmp_path)
    written = plots.plot_run(tmp_path)
    names = ["value_training", "value_curves", "finetune_curves"]
    assert written == [f"figures/{n}.png" for n in names]
    for f in written:
        assert (tmp_path / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_missing_inputs_skip_their_figure(tmp_path):
    assert plots.plot_run(tmp_path) == []


def test_normalized_ignores_invalid_entries():
    y = plots.normalized([2.0, 4.0, 3.0, 100.0], [True, True, True, False])
    np.testing.assert_allclose(y[:3], [0.0, 1.0, 0.5])
    assert np.isnan(y[3])
    assert (plots.normalized([1.0, 1.0]) == 0).all()


def test_a_sweeps_curves_start_at_the_base_row(tmp_path):
    ev = lambda x: {"sample": {"mean_task_success": x}, "greedy": {"mean_task_success": x / 2}}  # noqa: E731
    rows = [{"run": "base", "reward": None, "lr": 0.0, "episodes": 0, "eval": ev(0.4)}]
    for reward, lr, seed in (
        ("dense", 1e-3, ""),
        ("sparse", 1e-3, ""),
        ("dense", 3e-4, ""),
        ("dense", 1e-3, "-seed1"),
    ):
        name = f"{reward}-lr{lr:g}{seed}"
        rows += [{"run": name, "reward": reward, "lr": lr, "episodes": e, "eval": ev(0.4 + e / 1e4)}
                 for e in (1000, 2000)]  # fmt: skip
    out = plots.sweep_curves(rows, tmp_path / "sweep.png")
    assert out.exists() and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_sweep_points_error_is_the_paired_standard_error():
    base = {"eval": {"sample": {"success": [1, 0, 1, 0]}}}
    row = {"eval": {"sample": {"success": [1, 1, 1, 0]}}}  # differences 0, 1, 0, 0: mean 0.25
    assert plots._paired_se(row, base, "sample") == pytest.approx(0.5 / 2)  # std 0.5, sqrt(4)
    assert plots._paired_se(row, base, "greedy") == 0.0  # a mode not scored
    assert plots._paired_se({"eval": {"sample": {"mean_task_success": 0.5}}}, base, "sample") == 0.0


def test_budget_means_and_curve(tmp_path):
    pts = [
        {"scenes": "D", "budget": None, "success": 0.2},
        {"scenes": "D", "budget": 20, "success": 0.4},
        {"scenes": "D", "budget": 5, "success": 0.3},
        {"scenes": "D", "budget": 20, "success": 0.5},
        {"scenes": "ABC", "budget": 20, "success": 0.6},
    ]
    means = plots.budget_means(pts)
    assert [(r["budget"], r["n"]) for r in means["D"]] == [(5, 1), (20, 2), (None, 1)]  # "all" last
    assert means["D"][1]["mean"] == pytest.approx(0.45)
    assert means["D"][1]["std"] == pytest.approx(np.std([0.4, 0.5], ddof=1)) and means["D"][0]["std"] == 0.0
    assert means["ABC"] == [{"budget": 20, "mean": 0.6, "std": 0.0, "n": 1}]
    out = plots.budget_curve(pts, tmp_path / "curve.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_budget_curve_reads_task_eval_files_of_the_same_setups(tmp_path):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    import budget_curve

    def task_eval(name, success, **settings):
        s = {"env": "D", "episodes": 2, "split": "eval", "seed": 0, "max_steps": 360, "sample": False,
             "tasks": None, "checkpoint": name} | settings  # fmt: skip
        f = tmp_path / f"{name}.json"
        f.write_text(json.dumps({"benchmark": "task_eval", "settings": s, "mean_task_success": success,
                                 "episodes": 54}))  # fmt: skip
        return f

    a, b, c = task_eval("k5", 0.3), task_eval("k20", 0.4), task_eval("all", 0.2)
    argv = ["--points", f"D:5:{a}", f"D:20:{b}", f"D:all:{c}", "--out", str(tmp_path / "c.png"),
            "--json", str(tmp_path / "c.json")]  # fmt: skip
    assert budget_curve.main(argv) == 0
    saved = json.loads((tmp_path / "c.json").read_text())
    assert [(r["budget"], r["mean"]) for r in saved["means"]["D"]] == [(5, 0.3), (20, 0.4), (None, 0.2)]
    assert (tmp_path / "c.png").exists()
    # other setups in one curve, scenes other than the label, a bad point: refused before any figure
    for bad in (
        [f"D:5:{a}", f"D:20:{task_eval('s1', 0.5, seed=1)}"],
        [f"ABC:5:{a}"],
        [f"D:0:{a}"],
        [f"D:{a}"],
    ):
        with pytest.raises(SystemExit):
            budget_curve.main(["--points", *bad, "--out", str(tmp_path / "bad.png")])
    assert not (tmp_path / "bad.png").exists()
