"""rftf_jax.determinism (train.py / eval.py --deterministic) and bench/determinism.py's comparison."""

import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from rftf_jax import determinism

ROOT = Path(__file__).resolve().parents[1]


def test_request_adds_the_flag_once_keeps_other_flags_and_refuses_a_started_backend():
    code = (
        "import os; from rftf_jax import determinism as d; d.request(); d.request(); "
        "print(os.environ['XLA_FLAGS']); import jax; jax.numpy.ones(2).block_until_ready(); "
        "os.environ['XLA_FLAGS'] = '--xla_cpu_use_thunk_runtime=true'\n"
        "try:\n d.request()\nexcept RuntimeError as e:\n print('refused:', e)"
    )
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=1", "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    first, refused = out.stdout.strip().splitlines()
    assert first.split() == ["--xla_force_host_platform_device_count=1", determinism.FLAG]
    assert refused.startswith("refused: deterministic ops must be requested before")


def test_requested_reads_the_environment(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", f"--foo=1 {determinism.FLAG}")
    assert determinism.requested()
    determinism.request()  # already there: no backend check, nothing added
    assert os.environ["XLA_FLAGS"] == f"--foo=1 {determinism.FLAG}"
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_deterministic_ops=false")
    assert not determinism.requested()


def _episodes(robot, scene, length, success):
    """What bench/determinism.py reads of an rftf_jax.rollout.Episodes batch."""
    return SimpleNamespace(robot_obs=robot, scene_obs=scene, length=length, success=success)


@pytest.fixture(scope="module")
def bench_determinism():
    sys.path.insert(0, str(ROOT / "bench"))
    import determinism as bench

    return bench


def test_compare_and_digest_find_the_env_that_differs(bench_determinism):
    rng = np.random.default_rng(0)
    robot = rng.normal(size=(3, 4, 2)).astype(np.float32)
    scene = rng.normal(size=(3, 4, 5)).astype(np.float32)
    a = _episodes(robot, scene, np.array([4, 4, 2]), np.array([False, False, True]))
    same = bench_determinism.compare(a, _episodes(robot.copy(), scene.copy(), a.length, a.success))
    assert same == {"identical": True, "envs_differing": 0, "envs": 3,
                    "max_abs_diff_robot_obs": 0.0, "max_abs_diff_scene_obs": 0.0}  # fmt: skip
    scene2 = scene.copy()
    scene2[1, 3, 0] = np.nextafter(scene2[1, 3, 0], np.float32(np.inf))  # one ulp in env 1's last state
    diff = bench_determinism.compare(a, _episodes(robot, scene2, a.length, a.success))
    assert not diff["identical"] and diff["envs_differing"] == 1
    assert 0 < diff["max_abs_diff_scene_obs"] < 1e-6 and diff["max_abs_diff_robot_obs"] == 0.0
    digest = bench_determinism.digest
    assert digest(a) == digest(_episodes(robot.copy(), scene.copy(), a.length, a.success))
    assert digest(a) != digest(_episodes(robot, scene2, a.length, a.success))
