"""The command lines fail with clear messages on bad input (no simulation is run)."""

import dataclasses
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run(*args):
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=300)


def test_train_rejects_unknown_stage_and_scene():
    out = run("train.py", "--stage", "fly")
    assert out.returncode == 2 and "unknown stage" in out.stderr
    out = run("train.py", "--stage", "all", "--preset", "tiny", "--until", "nope", "--out", "/tmp/rftf_cli")
    assert out.returncode == 2 and "unknown step 'nope'" in out.stderr and "value-check" in out.stderr
    out = run("train.py", "--stage", "ppo", "--env", "D")
    assert out.returncode == 2 and "--init" in out.stderr
    out = run("train.py", "--stage", "ppo", "--init", "/no/bc", "--value", "/no/value")
    assert out.returncode == 2 and "/no/bc" in out.stderr
    out = run("train.py", "--stage", "ppo", "--init", "/no/bc", "--value", "/no/value", "--lr=-1e-5")
    assert out.returncode == 2 and "--lr must be >= 0" in out.stderr
    out = run("train.py", "--stage", "ppo", "--init", "/no/bc", "--value", "/no/value", "--kl-target=-1")
    assert out.returncode == 2 and "--kl-target must be >= 0" in out.stderr
    out = run("train.py", "--stage", "bc", "--data", "/no/such/dataset", "--demos-per-task", "0")
    assert out.returncode == 2 and "--demos-per-task must be at least 1" in out.stderr
    out = run("train.py", "--stage", "value", "--data", "/no/such/dataset")
    assert out.returncode == 2 and "/no/such/dataset" in out.stderr
    out = run("train.py", "--stage", "report", "--out", "/no/such/run")
    assert out.returncode == 2 and "no run under /no/such/run" in out.stderr
    out = run("train.py", "--env", "ABX", "--num-envs", "1", "--steps", "1")
    assert out.returncode == 2 and "subset" in out.stderr


def test_eval_rejects_bad_input():
    out = run("eval.py", "--env", "E")
    assert out.returncode == 2 and "one scene" in out.stderr
    out = run("eval.py", "--checkpoint", "/no/such/dir")
    assert out.returncode == 2 and "not found" in out.stderr


def test_two_workers_turn_off_jaxs_preallocation_for_themselves(monkeypatch, tmp_path):
    spec = importlib.util.spec_from_file_location("train_cli", ROOT / "train.py")
    train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(train)
    monkeypatch.delenv("XLA_PYTHON_CLIENT_PREALLOCATE", raising=False)
    argv = ["--stage", "all", "--preset", "tiny", "--until", "nope", "--out", str(tmp_path)]
    with pytest.raises(SystemExit):  # the bad --until stops it before any work
        train.main(argv)
    assert "XLA_PYTHON_CLIENT_PREALLOCATE" not in os.environ
    with pytest.raises(SystemExit):
        train.main([*argv, "--workers", "2"])
    assert os.environ["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"


def test_finetune_seed_and_ppo_scenes_change_only_those_preset_fields(monkeypatch, tmp_path):
    from rftf_jax import pipeline

    spec = importlib.util.spec_from_file_location("train_cli", ROOT / "train.py")
    train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(train)
    seen = []
    monkeypatch.setattr(pipeline, "run", lambda *a, **kw: seen.append(kw["preset"]))
    argv = ["--stage", "all", "--preset", "tiny", "--seed", "2", "--out", str(tmp_path), "--workers", "1"]
    assert train.main(argv) == 0 and train.main([*argv, "--finetune-seed", "3"]) == 0
    assert seen[0] is None  # the named preset, which pipeline.run builds with --seed
    assert seen[1] == dataclasses.replace(pipeline.get_preset("tiny", 2), finetune_seed=3)
    assert train.main([*argv, "--finetune-seed", "1", "--ppo-scenes", "D"]) == 0
    assert seen[2] == dataclasses.replace(pipeline.get_preset("tiny", 2), finetune_seed=1, ppo_scenes=("D",))
    with pytest.raises(SystemExit):
        train.main([*argv, "--ppo-scenes", "E"])


def test_deterministic_flag_reaches_xla_flags_before_jax_starts(tmp_path):
    """train.py / eval.py --deterministic put XLA's deterministic ops into the environment (which the
    pipeline's workers inherit), before the bad input stops them and before any JAX backend starts."""
    for script, argv in (
        ("train.py", ["--stage", "all", "--preset", "tiny", "--until", "nope", "--out", str(tmp_path)]),
        ("eval.py", ["--env", "E"]),
    ):
        code = (
            "import os, runpy, sys\n"
            f"sys.argv = [{script!r}, '--deterministic', *{argv!r}]\n"
            "try:\n"
            f"    runpy.run_path({script!r}, run_name='__main__')\n"
            "except SystemExit as e:\n"
            "    print('exit', e.code)\n"
            "print(os.environ.get('XLA_FLAGS'))\n"
        )
        env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
        out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        assert out.stdout.split() == ["exit", "2", "--xla_gpu_deterministic_ops=true"], (script, out.stdout)


def test_bc_stage_trains_on_a_demonstration_budget(tmp_path, capsys):
    """`train.py --stage bc --demos-per-task K` is the pipeline's bc-kK run: the checkpoint's config
    says so, and a resume with another budget is refused as another config."""
    sys.path.insert(0, str(ROOT / "tests"))
    from test_bc import synthetic

    from rftf_jax import checkpoint

    spec = importlib.util.spec_from_file_location("train_cli", ROOT / "train.py")
    train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(train)
    ds = synthetic(tmp_path / "demos")
    argv = ["--stage", "bc", "--preset", "tiny", "--data", str(ds), "--out", str(tmp_path / "bc")]
    argv += ["--steps-bc", "2"]
    assert train.main([*argv, "--demos-per-task", "1"]) == 0
    assert checkpoint.load_config(tmp_path / "bc")["demos_per_task"] == 1
    with pytest.raises(SystemExit):
        train.main([*argv, "--demos-per-task", "2"])
    assert "demos_per_task" in capsys.readouterr().err
    argv[argv.index("--out") + 1] = str(tmp_path / "ema")
    assert train.main([*argv, "--ema-decay", "0.9"]) == 0
    assert checkpoint.load_config(tmp_path / "ema")["ema_decay"] == 0.9
    with pytest.raises(SystemExit):
        train.main([*argv, "--ema-decay", "1.5"])
    assert "ema_decay must be in (0, 1)" in capsys.readouterr().err
