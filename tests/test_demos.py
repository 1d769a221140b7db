"""The demonstrations stage writes a loadable dataset from a batched rollout (a button-pressing
script stands in for the experts, so this tests the plumbing, not expert quality)."""

import jax
import numpy as np
import pytest
from test_rollout import press_act, press_init

from rftf_jax import data, demos


@pytest.fixture(scope="module")
def summary(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "abc"
    cfg = demos.DemoConfig(scenes="ABC", episodes=3, batch=2, horizon=12, seed=0)
    return demos.generate(cfg, str(out), press_init, press_act), out


def test_dataset_is_written_and_loadable(summary):
    info, out = summary
    ds = data.Dataset.open(out)
    assert ds.num_episodes == 3 == info["episodes"]
    assert ds.num_steps == info["steps"]
    for i in range(ds.num_episodes):
        ep = ds.episode(i)
        assert ep["actions"].shape[0] + 1 == ep["robot_obs"].shape[0]
        assert np.isfinite(ep["robot_obs"]).all()


def test_setups_are_applicable_and_use_training_phrasings():
    from rftf_jax.tasks import instructions, symbolic

    sc, init, task, phr = jax.jit(demos.sample_setups, static_argnums=1)(
        jax.random.PRNGKey(3), 64, jax.numpy.asarray([0, 1, 2])
    )
    table = symbolic.initial_applicability_table()
    codes = symbolic.initial_state_codes()
    for c, t, p in zip(np.asarray(init), np.asarray(task), np.asarray(phr), strict=True):
        row = int(np.flatnonzero((codes == c).all(axis=1))[0])
        assert table[row, t]
        assert instructions.INSTRUCTIONS[p][0] == t and instructions.INSTRUCTIONS[p][1] == "train"
    assert set(np.asarray(sc).tolist()) <= {0, 1, 2}
