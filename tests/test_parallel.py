"""Data parallelism (rftf_jax/parallel.py): the helpers on this process's single device, and, in a fresh
process with 4 CPU devices (tests/parallel_check.py), the fine-tuning iteration on 4 devices against 1."""

import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import AbstractMesh

from rftf_jax import finetune, models, parallel

ROOT = Path(__file__).resolve().parents[1]
CACHE = os.environ.get("RFTF_JAX_CACHE", str(ROOT / ".jax_cache"))


# --------------------------------------------------------------------------------------------------
# Helpers, on one device


def test_mesh_of_one_device():
    mesh = parallel.make_mesh()
    assert mesh.axis_names == (parallel.DATA,)
    assert mesh.shape[parallel.DATA] == jax.device_count() == parallel.num_shards(mesh)
    assert parallel.make_mesh(1).shape[parallel.DATA] == 1
    assert parallel.make_mesh(jax.devices()[:1]).devices.tolist() == jax.devices()[:1]
    assert parallel.num_shards(None) == 1
    with pytest.raises(ValueError, match="available"):
        parallel.make_mesh(jax.device_count() + 1)
    with pytest.raises(ValueError, match="at least one"):
        parallel.make_mesh([])


def test_batch_must_split_evenly_over_the_devices():
    four = AbstractMesh((4,), (parallel.DATA,))
    assert parallel.check_batch(8, four) == 2
    assert parallel.check_batch(3, None) == 3
    for bad in (6, 0):
        with pytest.raises(ValueError, match="multiple of the 4 devices"):
            parallel.check_batch(bad, four)


def test_train_iteration_rejects_a_batch_the_mesh_does_not_divide():
    four = AbstractMesh((4,), (parallel.DATA,))
    cfg = finetune.FinetuneConfig(num_envs=6, horizon=4, minibatches=2)
    with pytest.raises(ValueError, match="num_envs = 6 must be a positive multiple of the 4 devices"):
        finetune.make_train_iteration(None, cfg, models.ModelConfig.tiny(), [3], mesh=four)


def test_no_mesh_is_the_single_device_code():
    tree = {"a": jnp.arange(4.0), "b": jnp.ones((4, 2))}
    assert parallel.shard_batch(tree, None) is tree
    assert parallel.constrain(tree, None) is tree


def test_a_replicated_state_and_a_step_s_output_share_one_compilation():
    # a fresh state's leaves are uncommitted, a jitted step's outputs committed: without replicate's
    # commit the second call compiles again
    step = jax.jit(lambda t: jax.tree.map(lambda x: x + 1, t))
    state = parallel.replicate({"a": jnp.zeros(3), "n": jnp.int32(0)}, None)
    state = step(step(state))
    assert step._cache_size() == 1
    np.testing.assert_array_equal(np.asarray(state["a"]), np.full(3, 2.0))
    fresh = {"a": jnp.zeros(3), "n": jnp.int32(0)}
    step(step(fresh))
    assert step._cache_size() == 2  # the check can fail: uncommitted leaves do compile again


def test_placement_on_a_mesh():
    mesh = parallel.make_mesh()
    tree = {"a": jnp.arange(4.0), "b": jnp.ones((4, 2))}
    rep = parallel.replicate(tree, mesh)
    assert all(x.sharding.is_equivalent_to(parallel.replicated(mesh), x.ndim) for x in jax.tree.leaves(rep))
    sharded = parallel.shard_batch(tree, mesh)
    assert all(
        x.sharding.is_equivalent_to(parallel.data_sharding(mesh), x.ndim) for x in jax.tree.leaves(sharded)
    )
    np.testing.assert_array_equal(np.asarray(sharded["b"]), np.ones((4, 2)))


def test_map_envs_is_vmap_with_shared_arguments():
    def one(shared, x, y):
        return {"z": shared["w"] * x + y.sum(), "x": x}

    shared = {"w": jnp.float32(2.0)}
    x, y = jnp.arange(4.0), jnp.arange(8.0).reshape(4, 2)
    want = jax.vmap(one, in_axes=(None, 0, 0))(shared, x, y)
    for mesh in (None, parallel.make_mesh()):
        got = jax.jit(parallel.map_envs(one, mesh))(shared, x, y)
        jax.tree.map(np.testing.assert_array_equal, got, want)


# --------------------------------------------------------------------------------------------------
# Multi-host settings (nothing connects)


def test_distributed_settings_from_arguments_or_environment():
    env = {"RFTF_COORDINATOR": "10.0.0.1:1234", "RFTF_NUM_PROCESSES": "4", "RFTF_PROCESS_ID": "2"}
    assert parallel.distributed_config(environ={}) is None
    assert parallel.distributed_config(num_processes=1, process_id=0, environ={}) is None
    assert parallel.distributed_config(environ=env) == parallel.DistributedConfig("10.0.0.1:1234", 4, 2)
    # arguments (CLI flags) win over the environment, one by one
    got = parallel.distributed_config("h:1", process_id=3, environ=env)
    assert got == parallel.DistributedConfig("h:1", 4, 3)
    assert parallel.distributed_config("h:1", 2, 1, environ={}) == parallel.DistributedConfig("h:1", 2, 1)


@pytest.mark.parametrize(
    "args, env, match",
    [
        (("h:1", None, 0), {}, "num_processes"),
        (("h:1", 2, None), {}, "process_id"),
        (
            (None, None, None),
            {"RFTF_COORDINATOR": "h:1", "RFTF_NUM_PROCESSES": "two", "RFTF_PROCESS_ID": "0"},
            "integer",
        ),  # fmt: skip
        (("h:1", 2, 2), {}, r"process_id must be in \[0, 2\)"),
        (("h:1", 0, 0), {}, "num_processes must be >= 1"),
        (("nohost", 2, 0), {}, "host:port"),
        ((None, 2, 1), {}, "coordinator"),
    ],
)
def test_bad_distributed_settings(args, env, match):
    with pytest.raises(ValueError, match=match):
        parallel.distributed_config(*args, environ=env)


def test_initialize_distributed_calls_jax_only_when_asked(monkeypatch):
    calls = []
    monkeypatch.setattr(jax.distributed, "initialize", lambda **kw: calls.append(kw))
    assert parallel.initialize_distributed(environ={}) is None
    assert calls == []
    cfg = parallel.initialize_distributed("h:9", 2, 1, environ={})
    assert cfg == parallel.DistributedConfig("h:9", 2, 1)
    assert calls == [{"coordinator_address": "h:9", "num_processes": 2, "process_id": 1}]


# --------------------------------------------------------------------------------------------------
# The fine-tuning iteration: 4 devices give the result of 1


def _child_env(**extra):
    env = dict(os.environ, RFTF_JAX_CACHE=CACHE, **extra)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


def _check(mode, out, env):
    cmd = [sys.executable, str(ROOT / "tests" / "parallel_check.py"), mode, str(out)]
    return subprocess.Popen(
        cmd, env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def _wait(proc, timeout=1200):
    try:
        log, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        log, _ = proc.communicate()
    assert proc.returncode == 0, log[-6000:]
    return log


def _runs(result):
    runs = {}
    for key in result.files:
        if "/" in key:
            run, name = key.split("/", 1)
            runs.setdefault(run, {})[name] = result[key]
    return runs


def _assert_same_iteration(a, b, exact=False):
    """Params after the iterations and every metric, equal up to float reduction order."""
    params = sorted(k for k in a if k.startswith("param"))
    assert params and params == sorted(k for k in b if k.startswith("param"))
    moved = max(float(np.abs(a[k] - a[k.replace("param", "init")]).max()) for k in params)
    assert moved > 1e-3, moved  # the comparison means something: the policy did learn
    p_tol = dict(rtol=0, atol=0) if exact else dict(rtol=1e-4, atol=1e-5)
    m_tol = dict(rtol=0, atol=0) if exact else dict(rtol=1e-3, atol=1e-4)
    for k in params:
        np.testing.assert_allclose(b[k], a[k], **p_tol, err_msg=k)
    metrics = sorted(k for k in a if k.startswith("metric"))
    assert metrics == sorted(k for k in b if k.startswith("metric"))
    names = {k.split("/", 1)[1] for k in metrics}
    assert {"success_rate", "loss", "kl", "diverged"} <= names and len(metrics) == 2 * len(names)
    for k in metrics:
        np.testing.assert_allclose(b[k], a[k], **m_tol, err_msg=k)


@pytest.fixture(scope="module")
def four_devices(tmp_path_factory):
    out = tmp_path_factory.mktemp("parallel") / "devices.npz"
    env = _child_env(XLA_FLAGS="--xla_force_host_platform_device_count=4")
    log = _wait(_check("devices", out, env))
    print(log[-2000:])
    return _runs(np.load(out)), np.load(out)


def test_four_devices_give_the_iteration_of_one(four_devices):
    runs, result = four_devices
    none, mesh1, mesh4 = runs["none"], runs["mesh1"], runs["mesh4"]
    assert int(mesh1["devices"]) == 1 and int(mesh4["devices"]) == 4 and bool(mesh4["replicated"])
    assert int(mesh4["cache_size"]) == 1
    _assert_same_iteration(none, mesh1, exact=True)  # a 1-device mesh runs the single-device code
    _assert_same_iteration(none, mesh4)
    assert "num_envs = 6 must be a positive multiple of the 4 devices" in str(result["divisibility_error"])


def _free_port():
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(
    os.environ.get("RFTF_TEST_MULTIHOST") != "1",
    reason="opt-in (RFTF_TEST_MULTIHOST=1): 2 processes x 2 CPU devices over gloo, 2-5 min",
)
def test_two_processes_give_the_iteration_of_one(tmp_path):
    out = tmp_path / "hosts.npz"
    port = _free_port()
    procs = [
        _check(
            "hosts",
            out,
            _child_env(
                XLA_FLAGS="--xla_force_host_platform_device_count=2",
                RFTF_COORDINATOR=f"localhost:{port}",
                RFTF_NUM_PROCESSES="2",
                RFTF_PROCESS_ID=str(i),
            ),
        )  # fmt: skip
        for i in range(2)
    ]
    for p in procs:
        _wait(p)
    result = np.load(out)
    assert int(result["process_count"]) == 2
    runs = _runs(result)
    assert int(runs["hosts"]["devices"]) == 4
    _assert_same_iteration(runs["none"], runs["hosts"])
