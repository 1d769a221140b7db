"""Behaviour cloning on a tiny synthetic dataset: the loss falls, resuming continues exactly."""

import dataclasses

import jax
import numpy as np
import pytest

from rftf_jax import bc, checkpoint, data, models
from rftf_jax.tasks import instructions


def synthetic(path, episodes=12, seed=0):
    """The demonstrated arm action is a fixed function of the observation (x-velocity = -tcp x)."""
    rng = np.random.default_rng(seed)
    ids, counts = instructions.phrasing_index("train")
    with data.DatasetWriter(path, val_fraction=0.2) as w:
        for i in range(episodes):
            n = int(rng.integers(10, 20))
            robot = rng.normal(0, 0.3, (n + 1, 15)).astype(np.float32)
            actions = np.zeros((n, 7), np.float32)
            actions[:, 0] = np.clip(-2 * robot[:-1, 0], -1, 1)
            actions[:, 6] = np.where(robot[:-1, 1] > 0, 1.0, -1.0)
            w.add_episode(
                robot_obs=robot,
                scene_obs=rng.normal(0, 0.1, (n + 1, 24)).astype(np.float32),
                layout=rng.normal(0, 0.1, (n + 1, 12)).astype(np.float32),
                actions=actions,
                scene="B",
                task=i % 3,
                phrasing=int(ids[i % 3, 0]),
                success=True,
                seed=i,
            )
    return path


CFG = bc.BCConfig(batch=32, lr=3e-3, steps=60, save_every=30, model=models.ModelConfig.tiny())


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return synthetic(tmp_path_factory.mktemp("bc") / "demos")


def test_a_few_steps_lower_the_loss(dataset, tmp_path):
    table = jax.numpy.asarray(instructions.embedding_table())
    ds = data.Dataset.open(dataset)
    sampler = data.ChunkSampler(ds, "train", 1, batch_size=32, seed=1)
    import optax

    tx = optax.adamw(CFG.lr, weight_decay=CFG.weight_decay)
    params = models.init_policy(jax.random.PRNGKey(0), CFG.model)
    opt = tx.init(params)
    step = bc.make_train_step(CFG, tx, table)
    fixed = sampler.sample()
    _, _, first = step(params, opt, fixed)
    for _ in range(40):
        params, opt, _ = step(params, opt, sampler.sample())
    _, _, last = step(params, opt, fixed)
    assert float(last["nll"]) < float(first["nll"]) - 1.0, (first, last)


def test_resume_continues_step_count_and_optimizer(dataset, tmp_path):
    straight = bc.train_bc(CFG, dataset, tmp_path / "a", progress=False)
    half = bc.train_bc(bc.BCConfig(**{**CFG.__dict__, "steps": 30}), dataset, tmp_path / "b", progress=False)
    assert half["resumed_from"] == 0 and checkpoint.latest_step(tmp_path / "b") == 30
    resumed = bc.train_bc(CFG, dataset, tmp_path / "b", progress=False)
    assert resumed["resumed_from"] == 30 and checkpoint.latest_step(tmp_path / "b") == 60
    assert straight["metrics"]["nll"] == pytest.approx(resumed["metrics"]["nll"], rel=1e-5)
    with pytest.raises(ValueError, match="lr"):
        bc.train_bc(bc.BCConfig(**{**CFG.__dict__, "lr": 1e-4}), dataset, tmp_path / "b", progress=False)


def test_a_checkpoint_loads_as_a_greedy_policy(dataset, tmp_path):
    bc.train_bc(bc.BCConfig(**{**CFG.__dict__, "steps": 30}), dataset, tmp_path / "p", progress=False)
    params, mcfg = bc.load_policy(tmp_path / "p")
    assert mcfg == CFG.model
    init, act = bc.greedy_policy(params, mcfg)
    assert callable(init) and callable(act)
    with pytest.raises(FileNotFoundError):
        bc.load_policy(tmp_path / "missing")


def test_the_mean_is_fitted_by_regression_and_the_spread_by_likelihood(dataset):
    """With mean_weight the arm mean gets its gradient from the squared error alone; without it the
    loss is the plain likelihood."""
    table = jax.numpy.asarray(instructions.embedding_table())
    batch = data.ChunkSampler(data.Dataset.open(dataset), "train", 1, batch_size=16, seed=2).sample()
    params = models.init_policy(jax.random.PRNGKey(1), CFG.model)

    def head_grads(cfg):
        g = jax.grad(lambda p: bc.bc_loss(p, batch, cfg, table)[0])(params)
        return np.asarray(g["action"]["head"]["out"]["kernel"])  # [width, 6 mean + 6 + 1]

    no_mean = head_grads(dataclasses.replace(CFG, mean_weight=0.0))
    assert np.all(no_mean[:, :6] == 0) and np.abs(no_mean[:, 6:]).max() > 0
    assert np.abs(head_grads(CFG)[:, :6]).max() > 0
    plain = dataclasses.replace(CFG, mean_weight=None)
    loss, m = bc.bc_loss(params, batch, plain, table)
    assert float(loss) == pytest.approx(float(m["nll"]))
    loss, m = bc.bc_loss(params, batch, CFG, table)
    assert float(loss) == pytest.approx(float(m["nll"]) + CFG.mean_weight * float(m["sq_err"]), rel=1e-5)
