"""rftf_jax.checkpoint: round trip, resume, error messages, interrupted writes."""

import functools
import json
import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from rftf_jax import checkpoint, models
from rftf_jax import distributions as dist

CFG = models.ModelConfig.tiny()
CONFIG = {"model": {"width": CFG.width, "num_layers": CFG.num_layers}, "lr": 1e-3, "stages": (1, 2)}
B = 3


def _batch(key):
    x = models.dummy_input(CFG, B)
    k1, k2, k3 = jax.random.split(key, 3)
    return x.replace(
        instruction=jax.random.normal(k1, x.instruction.shape),
        robot_obs=jax.random.normal(k2, x.robot_obs.shape),
        scene_obs=jax.random.normal(k3, x.scene_obs.shape),
    )


@pytest.fixture(scope="module")
def setup():
    params = models.init_policy(jax.random.PRNGKey(0), CFG)
    tx = models.freeze_optimizer(optax.adam(1e-2), params)
    state = checkpoint.TrainState(
        params=params, opt_state=tx.init(params), step=jnp.int32(0), key=jax.random.key(42)
    )

    def loss(p, x, actions):
        mean, log_std, logit = models.policy_apply(p, x, CFG)
        return -jnp.mean(dist.action_log_prob(mean, log_std, logit, actions))

    @jax.jit
    def train_step(state, x):
        key, sub = jax.random.split(state.key)
        actions = jnp.concatenate(
            [jax.random.uniform(sub, (B, 6), minval=-0.5, maxval=0.5), jnp.ones((B, 1))], -1
        )
        grads = jax.grad(loss)(state.params, x, actions)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        return state.replace(
            params=optax.apply_updates(state.params, updates),
            opt_state=opt_state,
            step=state.step + 1,
            key=key,
        )

    apply = jax.jit(functools.partial(models.policy_apply, cfg=CFG))
    return state, train_step, apply


def _assert_trees_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_round_trip(tmp_path, setup):
    state, train_step, apply = setup
    x = _batch(jax.random.PRNGKey(1))
    state = train_step(state, x)  # non-trivial optimiser moments
    path = checkpoint.save(tmp_path / "run", 1, state, CONFIG)
    assert path == (tmp_path / "run" / "1").absolute() and path.is_dir()
    assert (tmp_path / "run" / checkpoint.CONFIG_FILE).is_file()
    assert checkpoint.load_config(tmp_path / "run")["stages"] == [1, 2]
    assert checkpoint.latest_step(tmp_path / "run") == 1
    fresh = setup[0]  # a different state of the same structure as the target
    restored = checkpoint.restore(tmp_path / "run", fresh)
    assert isinstance(restored, checkpoint.TrainState)
    _assert_trees_equal(restored, state)
    for a, b in zip(apply(state.params, x), apply(restored.params, x), strict=True):
        np.testing.assert_array_equal(a, b)
    # Restoring into an abstract target works too.
    abstract = jax.eval_shape(lambda: fresh)
    _assert_trees_equal(checkpoint.restore(tmp_path / "run", abstract, config=CONFIG), state)


def test_resume_equals_uninterrupted_run(tmp_path, setup):
    state, train_step, _ = setup
    xs = [_batch(jax.random.PRNGKey(10 + i)) for i in range(3)]
    uninterrupted = state
    for x in xs:
        uninterrupted = train_step(uninterrupted, x)

    s = state
    for x in xs[:2]:
        s = train_step(s, x)
    checkpoint.save(tmp_path, int(s.step), s, CONFIG)
    resumed = checkpoint.restore(tmp_path, state, config=CONFIG)
    assert int(resumed.step) == 2
    resumed = train_step(resumed, xs[2])
    assert int(resumed.step) == 3
    _assert_trees_equal(resumed, uninterrupted)


def test_keeps_last_n(tmp_path, setup):
    state = setup[0]
    small = {"w": jnp.arange(3.0), "step": jnp.int32(0)}
    for step in (1, 2, 3, 4, 5):
        checkpoint.save(tmp_path, step, {**small, "step": jnp.int32(step)}, CONFIG, keep=2)
    assert checkpoint.all_steps(tmp_path) == [4, 5]
    assert int(checkpoint.restore(tmp_path, small)["step"]) == 5
    assert int(checkpoint.restore(tmp_path, small, step=4)["step"]) == 4
    with pytest.raises(FileNotFoundError, match=r"no checkpoint for step 1 .*saved steps: \[4, 5\]"):
        checkpoint.restore(tmp_path, small, step=1)
    with pytest.raises(ValueError, match="<= latest saved step 5"):
        checkpoint.save(tmp_path, 5, small, CONFIG)
    del state


def test_missing_directory(tmp_path):
    missing = tmp_path / "nope"
    with pytest.raises(FileNotFoundError, match=str(missing)):
        checkpoint.restore(missing, {"w": jnp.zeros(3)})
    assert checkpoint.latest_step(missing) is None
    assert not missing.exists()  # looking does not create it
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match=f"no finished checkpoint in {empty}"):
        checkpoint.restore(empty, {"w": jnp.zeros(3)})
    with pytest.raises(FileNotFoundError, match="config.json"):
        checkpoint.check_config(empty, CONFIG)


def test_config_mismatch(tmp_path):
    tree = {"w": jnp.zeros(3)}
    checkpoint.save(tmp_path, 1, tree, CONFIG)
    checkpoint.check_config(tmp_path, CONFIG)  # same config, tuples as lists: fine
    other = {**CONFIG, "lr": 3e-4, "model": {"width": CFG.width}, "seed": 0}
    with pytest.raises(ValueError, match="3 key") as err:
        checkpoint.check_config(tmp_path, other)
    msg = str(err.value)
    for key in ("lr", "model.num_layers", "seed"):
        assert key in msg
    assert "model.width" not in msg
    with pytest.raises(ValueError, match="lr"):
        checkpoint.restore(tmp_path, tree, config=other)
    with pytest.raises(ValueError, match="lr"):
        checkpoint.save(tmp_path, 2, tree, other)
    assert checkpoint.all_steps(tmp_path) == [1]
    # Dataclass configs are accepted.
    checkpoint.save(tmp_path / "dc", 1, tree, CFG)
    checkpoint.check_config(tmp_path / "dc", CFG)
    with pytest.raises(ValueError, match="width"):
        checkpoint.check_config(tmp_path / "dc", models.ModelConfig.tiny(width=64))


def test_interrupted_write_is_not_latest(tmp_path, monkeypatch):
    tree = {"w": jnp.arange(4.0)}
    checkpoint.save(tmp_path, 1, tree, CONFIG)

    # (a) A leftover tmp folder as Orbax leaves it when killed mid-write.
    fake = tmp_path / "7.orbax-checkpoint-tmp-1700000000000000"
    (fake / "default").mkdir(parents=True)
    (fake / "default" / "partial").write_bytes(b"\0" * 16)
    assert checkpoint.latest_step(tmp_path) == 1
    np.testing.assert_array_equal(checkpoint.restore(tmp_path, tree)["w"], tree["w"])

    # (b) A real save whose final rename (the commit) fails: the data was written to a tmp folder
    # first, the step never appears.
    calls = []

    def failing(*args, **kwargs):
        calls.append(args)
        raise OSError("simulated crash before commit")

    monkeypatch.setattr(os, "rename", failing)
    monkeypatch.setattr(os, "replace", failing)
    monkeypatch.setattr(pathlib.Path, "rename", failing)
    monkeypatch.setattr(pathlib.Path, "replace", failing)
    with pytest.raises(Exception):  # noqa: B017  (Orbax may wrap the OSError)
        checkpoint.save(tmp_path, 2, {"w": tree["w"] + 1}, CONFIG)
    monkeypatch.undo()
    assert calls, "the commit did not go through a rename"
    assert any(".orbax-checkpoint-tmp" in p.name for p in tmp_path.iterdir())
    assert not (tmp_path / "2").exists()
    assert checkpoint.latest_step(tmp_path) == 1
    np.testing.assert_array_equal(checkpoint.restore(tmp_path, tree)["w"], tree["w"])

    # The next save cleans the tmp folders up and commits normally.
    checkpoint.save(tmp_path, 2, {"w": tree["w"] + 1}, CONFIG)
    assert checkpoint.latest_step(tmp_path) == 2
    assert not any(".orbax-checkpoint-tmp" in p.name for p in tmp_path.iterdir())


def test_trim_log_keeps_rows_up_to_the_restored_step(tmp_path):
    log = tmp_path / "run.metrics.jsonl"
    checkpoint.trim_log(log, "step", 0)  # no log yet: nothing to do
    assert checkpoint.read_log(log) == []
    assert not log.exists()
    for step in (10, 20, 30):
        checkpoint.append_log(log, {"step": step, "loss": 1.0 / step})
    checkpoint.trim_log(log, "step", 20)
    assert [r["step"] for r in checkpoint.read_log(log)] == [10, 20]
    assert [r["step"] for r in map(json.loads, log.read_text().splitlines())] == [10, 20]
    checkpoint.trim_log(log, "step", 0)
    assert log.read_text() == ""


def test_a_runs_logs_sit_beside_its_checkpoint_directory():
    assert checkpoint.run_log("runs/ppo/D-dense") == pathlib.Path("runs/ppo/D-dense.metrics.jsonl")
    assert checkpoint.run_log(pathlib.Path("out/value"), "train") == pathlib.Path("out/value.train.jsonl")
