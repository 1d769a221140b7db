"""bench/ppo_sweep.py end to end at its smoke sizes (tiny checkpoints, 2 envs x 3 steps): the slowest
test of the suite (eight sweeps in one process, sharing one env, evaluator and compiled iteration
through `ppo_sweep.built`), in a file of its own so that pytest-xdist's `--dist loadfile` can run it
beside test_bench.py's other tests."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))


def test_ppo_sweep_scores_base_and_each_run_on_the_same_setups(tmp_path):
    """bench/ppo_sweep.py in its smoke sizes from tiny checkpoints: one row for the base policy, then one
    per evaluation point of each run, every row scoring the same episodes (so they pair), a bad run
    spec refused before any work, and a second call in the same directory adding only what is new."""
    import ppo_sweep
    from test_bc import synthetic
    from test_value_train import synthetic_dataset

    from rftf_jax import bc, finetune, models, value_train

    tiny = models.ModelConfig.tiny()
    bc.train_bc(bc.BCConfig(batch=8, steps=2, save_every=2, model=tiny), synthetic(tmp_path / "d"),
                tmp_path / "bc", progress=False)  # fmt: skip
    vcfg = value_train.ValueTrainConfig(windows=4, epochs=1, steps_per_epoch=1, model=tiny)
    value_train.train_value(vcfg, synthetic_dataset(tmp_path / "v"), tmp_path / "value", progress=False)
    argv = ["--bc", str(tmp_path / "bc"), "--value", str(tmp_path / "value"), "--smoke", "--episodes", "4",
            "--eval-every", "2", "--eval-episodes", "1", "--out-dir", str(tmp_path / "s")]  # fmt: skip
    built_before = set(ppo_sweep._BUILT)
    assert ppo_sweep.main([*argv, "--runs", "dense:1e-3", "sparse:1e-3"]) == 0
    rows = [json.loads(x) for x in (tmp_path / "s" / "sweep.jsonl").read_text().splitlines()]
    assert [(r["run"], r["episodes"]) for r in rows] == [
        ("base", 0),
        ("dense-lr0.001", 2),
        ("dense-lr0.001", 4),
        ("sparse-lr0.001", 2),
        ("sparse-lr0.001", 4),
    ]
    n = len(rows[0]["eval"]["sample"]["success"])
    assert n >= 20 and all(len(r["eval"]["sample"]["success"]) == n for r in rows)
    assert all(0.0 <= r["eval"]["sample"]["mean_task_success"] <= 1.0 for r in rows)
    assert rows[-1]["last"]["iteration"] == 2
    with pytest.raises(SystemExit):
        ppo_sweep.main([*argv, "--runs", "dense"])
    # run again in the same directory: what is logged is skipped, a new run is added
    assert ppo_sweep.main([*argv, "--runs", "dense:1e-3", "dense:3e-3"]) == 0
    again = [json.loads(x) for x in (tmp_path / "s" / "sweep.jsonl").read_text().splitlines()]
    assert again[:5] == rows
    assert [(r["run"], r["episodes"]) for r in again[5:]] == [("dense-lr0.003", 2), ("dense-lr0.003", 4)]
    with pytest.raises(SystemExit):  # other setups than the rows there
        ppo_sweep.main([*argv[:-4], "--eval-episodes", "2", *argv[-2:], "--runs", "dense:1e-3"])
    with pytest.raises(SystemExit):
        ppo_sweep.main([*argv, "--runs", "dense:1e-3:median"])
    # the k2 KL estimator and a per-task advantage norm (one compiled program for both): runs of their
    # own; a default-valued new field stays out of the saved config (so runs saved before it existed
    # still resume), a non-default one is in it
    assert ppo_sweep.main([*argv, "--kl-estimator", "k2", "--runs", "dense:1e-3:task"]) == 0
    k2 = [json.loads(x) for x in (tmp_path / "s" / "sweep.jsonl").read_text().splitlines()][7:]
    name = "dense-lr0.001-normtask-k2"
    assert [(r["run"], r["episodes"], r["adv_norm"]) for r in k2] == [(name, 2, "task"), (name, 4, "task")]
    saved = json.loads((tmp_path / "s" / "dense-lr0.001" / "config.json").read_text())
    assert "kl_estimator" not in saved and "advantage_norm" not in saved
    saved = json.loads((tmp_path / "s" / name / "config.json").read_text())
    assert (saved["kl_estimator"], saved["advantage_norm"]) == ("k2", "task")
    # no KL penalty: a coefficient of 0 stays 0 whatever the KL
    assert ppo_sweep.main([*argv, "--kl-coef", "0", "--runs", "dense:1e-3"]) == 0
    nokl = [json.loads(x) for x in (tmp_path / "s" / "sweep.jsonl").read_text().splitlines()][9:]
    assert [(r["run"], r["last"]["kl_coef"]) for r in nokl] == [("dense-lr0.001-klc0", 0.0)] * 2
    # trained to a point whose evaluation was cut (a GPU call's end): scored from the checkpoint alone
    log = tmp_path / "s" / "sweep.jsonl"
    log.write_text("".join(x + "\n" for x in log.read_text().splitlines()[:-1]))
    assert ppo_sweep.main([*argv, "--kl-coef", "0", "--runs", "dense:1e-3"]) == 0
    redone = json.loads(log.read_text().splitlines()[-1])
    assert (redone["episodes"], redone["last"]["iteration"]) == (4, 2)
    assert redone["eval"]["sample"]["success"] == nokl[-1]["eval"]["sample"]["success"]
    # past the deadline no step starts (`step_fits` by hand below)
    assert ppo_sweep.main([*argv, "--deadline", "0", "--runs", "dense:1e-2"]) == 0
    assert log.read_text().splitlines()[-1] == json.dumps(redone)
    # a second fine-tuning seed: a run of its own, scored on the same setups as the rows before
    assert ppo_sweep.main([*argv, "--kl-coef", "0", "--train-seeds", "0", "1", "--runs", "dense:1e-3"]) == 0
    rows = [json.loads(x) for x in log.read_text().splitlines()]
    seed1 = [r for r in rows if r["run"] == "dense-lr0.001-klc0-seed1"]
    assert [(r["episodes"], r["train_seed"]) for r in seed1] == [(2, 1), (4, 1)]
    assert len(rows) == 13 and all(len(r["eval"]["sample"]["success"]) == n for r in seed1)
    seed0 = json.loads((tmp_path / "s" / "dense-lr0.001-klc0.metrics.jsonl").read_text().splitlines()[0])
    seed1_log = json.loads(
        (tmp_path / "s" / "dense-lr0.001-klc0-seed1.metrics.jsonl").read_text().splitlines()[0]
    )
    assert seed1_log["mean_value"] != seed0["mean_value"]  # other rollouts: another key
    # the eight calls built one env and its evaluator, so the runs shared two compiled iterations: the
    # default one and the k2 run's with its per-task norm
    (new_key,) = set(ppo_sweep._BUILT) - built_before
    env = ppo_sweep._BUILT[new_key][0]
    assert sum(k[0] == id(env) for k in finetune._JITTED) == 2
