"""Behaviour cloning on a tiny synthetic dataset: the loss falls, resuming continues exactly."""

import dataclasses
import json
import os
import shutil
import sys
from pathlib import Path

import jax
import numpy as np
import optax
import pytest

from rftf_jax import bc, checkpoint, data, models
from rftf_jax.envs import layouts
from rftf_jax.tasks import instructions, symbolic


def synthetic(path, episodes=12, seed=0, scenes="B"):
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
                scene=scenes[i % len(scenes)],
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


def test_layout_mix_moves_only_the_handles_a_task_does_not_use():
    """A lightbulb step keeps its switch where it was recorded; its drawer, slider and button move by
    their mounts' offset to a source scene's; p = 0 changes nothing; the draw follows the generator."""
    rng = np.random.default_rng(0)
    b = 64
    lay = rng.normal(0, 0.1, (b, 2, 12)).astype(np.float32)
    scene = rng.integers(0, 3, b)
    task = np.full(b, symbolic.TASK_IDS["turn_on_lightbulb"])
    mounts = np.stack([layouts.handle_mounts(s) for s in layouts.SCENES])  # [4, 4, 3]
    out = bc.mix_layout(lay, scene, task, 1.0, [0, 1, 2], np.random.default_rng(1))
    assert out.shape == lay.shape and out.dtype == lay.dtype
    delta = (out - lay).reshape(b, 2, 4, 3)
    np.testing.assert_allclose(delta[:, 0], delta[:, 1], atol=1e-6)  # the whole window moves
    np.testing.assert_allclose(delta[:, :, 3], 0.0, atol=1e-6)  # the switch: the task's handle
    for i in range(b):
        for h in range(3):
            options = mounts[:3, h] - mounts[scene[i], h]  # to A, B or C, never D
            assert np.min(np.abs(options - delta[i, 0, h]).max(-1)) < 1e-6, (i, h)
    assert np.abs(delta[:, 0, 2]).max() > 0.1  # the button's x differs between A, B and C
    np.testing.assert_array_equal(bc.mix_layout(lay, scene, task, 0.0, [0, 1, 2], rng), lay)
    again = bc.mix_layout(lay, scene, task, 1.0, [0, 1, 2], np.random.default_rng(1))
    np.testing.assert_array_equal(again, out)
    table = symbolic.TASK_IDS["rotate_red_block_left"]  # uses no handle: all four may move
    assert not bc.handles_used()[table].any()
    assert bc.handles_used()[symbolic.TASK_IDS["lift_red_block_drawer"]].tolist() == [1, 0, 0, 0]
    with pytest.raises(ValueError, match="layout_mix"):
        bc.BCConfig(layout_mix=1.5)


def test_resume_continues_step_count_and_optimizer(dataset, tmp_path):
    # a constant learning rate (the default), so that a run of 30 steps asked for 30 more is the
    # run of 60
    cfg = dataclasses.replace(CFG, schedule="constant")
    straight = bc.train_bc(cfg, dataset, tmp_path / "a", progress=False)
    half = bc.train_bc(dataclasses.replace(cfg, steps=30), dataset, tmp_path / "b", progress=False)
    assert half["resumed_from"] == 0 and checkpoint.latest_step(tmp_path / "b") == 30
    resumed = bc.train_bc(cfg, dataset, tmp_path / "b", progress=False)
    assert resumed["resumed_from"] == 30 and checkpoint.latest_step(tmp_path / "b") == 60
    assert straight["metrics"]["nll"] == pytest.approx(resumed["metrics"]["nll"], rel=1e-5)
    with pytest.raises(ValueError, match="lr"):
        bc.train_bc(dataclasses.replace(cfg, lr=1e-4), dataset, tmp_path / "b", progress=False)
    # the layout augmentation (its source scenes: the dataset's two) changes the batches, so the
    # run, and resumes the same way
    two = synthetic(tmp_path / "two", scenes="AC")
    plain = bc.train_bc(cfg, two, tmp_path / "c", progress=False)
    mixed = dataclasses.replace(cfg, layout_mix=1.0)
    m_straight = bc.train_bc(mixed, two, tmp_path / "d", progress=False)
    bc.train_bc(dataclasses.replace(mixed, steps=30), two, tmp_path / "e", progress=False)
    m_resumed = bc.train_bc(mixed, two, tmp_path / "e", progress=False)
    assert m_straight["metrics"]["nll"] == pytest.approx(m_resumed["metrics"]["nll"], rel=1e-5)
    assert m_straight["metrics"]["nll"] != pytest.approx(plain["metrics"]["nll"], rel=1e-4)


def test_steps_chunked_into_one_call_train_the_same_run(dataset, tmp_path):
    """`chunk` changes how many steps one device call runs, not the run: 7 a call (chunks and single
    steps mixed, as 7 divides neither the checkpoints' 20 nor the end's 40) ends where one a call
    does."""
    cfg = dataclasses.replace(CFG, steps=40, save_every=20)
    one = bc.train_bc(cfg, dataset, tmp_path / "one", progress=False, chunk=1)
    seven = bc.train_bc(cfg, dataset, tmp_path / "seven", progress=False, chunk=7)
    assert checkpoint.latest_step(tmp_path / "seven") == 40
    assert one["metrics"]["nll"] == pytest.approx(seven["metrics"]["nll"], rel=1e-4)
    a, _ = bc.load_policy(tmp_path / "one")
    b, _ = bc.load_policy(tmp_path / "seven")
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)
    untrained = models.init_policy(jax.random.PRNGKey(CFG.seed), CFG.model)
    moved = [
        float(np.abs(x - y).max())
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(untrained), strict=True)
    ]
    assert max(moved) > 1e-3
    with pytest.raises(ValueError, match="chunk"):
        bc.train_bc(cfg, dataset, tmp_path / "zero", progress=False, chunk=0)


def test_an_interrupted_cosine_run_resumes_exactly(dataset, tmp_path):
    """The schedule's position travels in the optimiser state: a run cut after its step-30
    checkpoint and started again ends where the uninterrupted one does."""
    cfg = dataclasses.replace(CFG, schedule="cosine", warmup=10, clip_norm=1.0)
    straight = bc.train_bc(cfg, dataset, tmp_path / "a", progress=False)
    bc.train_bc(cfg, dataset, tmp_path / "b", progress=False)
    shutil.rmtree(tmp_path / "b" / "60")  # as if killed before its last checkpoint
    resumed = bc.train_bc(cfg, dataset, tmp_path / "b", progress=False)
    assert resumed["resumed_from"] == 30
    assert straight["metrics"]["nll"] == pytest.approx(resumed["metrics"]["nll"], rel=1e-5)


def test_the_optimizer_warms_up_decays_and_clips():
    cfg = bc.BCConfig(
        lr=1e-3, steps=1000, warmup=50, schedule="cosine", clip_norm=1.0, model=models.ModelConfig.tiny()
    )
    params = {"w": jax.numpy.zeros(3)}
    tx = bc.make_optimizer(cfg)
    state = tx.init(params)
    lrs = []
    for _ in range(1000):
        updates, state = tx.update({"w": jax.numpy.asarray([1e6, 0.0, 0.0])}, state, params)
        lrs.append(-float(updates["w"][0]))  # Adam's step on a constant gradient is ~ lr
    assert lrs[0] < 1e-4 and lrs[49] == pytest.approx(1e-3, rel=0.05)  # warm-up
    assert lrs[500] < lrs[49] and lrs[-1] < 2e-5  # cosine decay to 1%
    # clipping runs first in the chain: its (empty) state comes before Adam's
    assert isinstance(state, tuple) and len(state) == 2 and state[0] == optax.EmptyState()
    unclipped = bc.make_optimizer(dataclasses.replace(cfg, clip_norm=None)).init(params)
    assert len(jax.tree.leaves(unclipped)) == len(jax.tree.leaves(state))
    with pytest.raises(ValueError, match="schedule"):
        bc.BCConfig(schedule="linear")


def test_a_checkpoint_from_before_the_schedule_still_loads(dataset, tmp_path):
    old = dataclasses.replace(CFG, steps=30, schedule="constant", clip_norm=None)
    bc.train_bc(old, dataset, tmp_path / "p", progress=False)
    path = tmp_path / "p" / "config.json"
    saved = json.loads(path.read_text())
    new_keys = ("schedule", "warmup", "clip_norm")
    path.write_text(json.dumps({k: v for k, v in saved.items() if k not in new_keys}))
    params, mcfg = bc.load_policy(tmp_path / "p")
    assert mcfg == CFG.model and "action" in params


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


def test_the_sampling_policy_draws_bins_and_the_greedy_one_does_not():
    """bc.policy(sample=True) draws arm actions from the 1000 bins (a new key, a new action);
    greedy_policy ignores the key."""
    from types import SimpleNamespace

    from rftf_jax import distributions

    params = models.init_policy(jax.random.PRNGKey(3), CFG.model)
    rng = np.random.default_rng(0)
    obs = SimpleNamespace(
        robot_obs=jax.numpy.asarray(rng.normal(size=models.ROBOT_OBS_DIM), jax.numpy.float32),
        scene_obs=jax.numpy.asarray(rng.normal(size=models.SCENE_OBS_DIM), jax.numpy.float32),
        layout=jax.numpy.asarray(rng.normal(size=models.LAYOUT_DIM), jax.numpy.float32),
    )
    state = SimpleNamespace(obs=obs)
    _, sample = bc.policy(params, CFG.model, sample=True)
    _, greedy = bc.greedy_policy(params, CFG.model)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    drawn = np.stack([np.asarray(sample(k, 2, 5, state, ())[0]) for k in keys])
    fixed = np.stack([np.asarray(greedy(k, 2, 5, state, ())[0]) for k in keys])
    assert drawn.shape == fixed.shape == (4, 7)
    assert (fixed == fixed[0]).all() and len({tuple(a) for a in drawn[:, :6]}) == 4
    centres = np.asarray(distributions.bin_centers())
    assert np.isin(drawn[:, :6], centres).all() and np.isin(drawn[:, 6], [-1.0, 1.0]).all()


def test_loading_a_checkpoint_compiles_nothing(dataset, tmp_path):
    """The restore target is shapes only (jax.eval_shape), so loading compiles and runs no model init
    (on this CPU 5-6 s and 22 programs a load before; each a GPU compile there). Counted in a fresh
    process as programs lowered, which neither this process's compiled functions nor the persistent
    compilation cache can hide."""
    import subprocess

    bc.train_bc(bc.BCConfig(**{**CFG.__dict__, "steps": 2}), dataset, tmp_path / "p", progress=False)
    child = (
        "import jax, sys; from rftf_jax import bc; lowered = [];"
        "jax.monitoring.register_event_duration_secs_listener(lambda name, d, **kw: lowered.append(name)"
        " if name == '/jax/core/compile/jaxpr_to_mlir_module_duration' else None);"
        "params, _ = bc.load_policy(sys.argv[1]); jax.block_until_ready(params);"
        "assert all(isinstance(x, jax.Array) for x in jax.tree.leaves(params));"
        "print('lowered', len(lowered))"
    )
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    done = subprocess.run([sys.executable, "-c", child, str(tmp_path / "p")], capture_output=True, text=True,
                          timeout=300, env=env)  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split()[-2:] == ["lowered", "0"], done.stdout


def test_the_moving_average_follows_the_steps_resumes_and_loads(dataset, tmp_path):
    """`ema_decay`: the average kept in the optimiser state is decay-weighted over the parameters each
    step ends at (recomputed here from one step at a time), survives a resume, and is what the run's
    checkpoint loads as; `ema=False` gives the last step's parameters, those of a run without it."""
    cfg = dataclasses.replace(CFG, steps=6, save_every=3, ema_decay=0.6)
    tx = bc.make_optimizer(cfg)
    table = jax.numpy.asarray(instructions.embedding_table())
    step = bc.make_train_step(cfg, tx, table)
    sampler = data.ChunkSampler(  # as train_bc draws its batches
        data.Dataset.open(dataset), "train", 1, batch_size=cfg.batch, gripper_lookahead=cfg.gripper_lookahead
    )
    params = models.init_policy(jax.random.PRNGKey(cfg.seed), cfg.model)
    opt = tx.init(params)
    want = params
    for i in range(cfg.steps):
        sampler.reseed(cfg.seed, i)
        params, opt, _ = step(params, opt, sampler.sample())
        want = jax.tree.map(lambda e, p: 0.6 * e + 0.4 * p, want, params)
    for x, y in zip(jax.tree.leaves(opt[-1].ema), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)

    bc.train_bc(dataclasses.replace(cfg, steps=3), dataset, tmp_path / "a", progress=False, chunk=1)
    bc.train_bc(cfg, dataset, tmp_path / "a", progress=False, chunk=1)  # resumed from step 3
    bc.train_bc(dataclasses.replace(cfg, ema_decay=None), dataset, tmp_path / "b", progress=False)
    average, _ = bc.load_policy(tmp_path / "a")
    last, _ = bc.load_policy(tmp_path / "a", ema=False)
    plain, _ = bc.load_policy(tmp_path / "b")
    assert bc.load_policy(tmp_path / "b", ema=False)[0]["action"].keys() == plain["action"].keys()
    for a, w, p, q in zip(*map(jax.tree.leaves, (average, want, plain, last)), strict=True):
        np.testing.assert_allclose(a, w, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(q, p, rtol=1e-4, atol=1e-5)  # the average leaves the steps alone
    pairs = zip(jax.tree.leaves(average), jax.tree.leaves(last), strict=True)
    moved = max(float(np.abs(a - q).max()) for a, q in pairs)
    assert moved > 1e-4
    with pytest.raises(ValueError, match="ema_decay"):
        bc.train_bc(dataclasses.replace(cfg, steps=9, ema_decay=0.5), dataset, tmp_path / "a", progress=False)
    with pytest.raises(ValueError, match="ema_decay"):
        bc.BCConfig(ema_decay=1.0)
