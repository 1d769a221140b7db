"""The value-model stage on a tiny synthetic dataset: it learns to order frames, never reads actions,
checkpoints and resumes."""

import json

import numpy as np
import pytest

from rftf_jax import checkpoint, data, models, value_train
from rftf_jax.tasks import instructions


def synthetic_dataset(path, episodes=24, seed=0):
    """Episodes in which the tcp drifts along +x over time from a random start (what a value model
    can learn to read as progress); actions are garbage on purpose (they must not be read)."""
    rng = np.random.default_rng(seed)
    train_ids, counts = instructions.phrasing_index("train")
    with data.DatasetWriter(path, val_fraction=0.25, split_seed=0) as w:
        for i in range(episodes):
            length = int(rng.integers(20, 40))
            task = i % 4
            robot = np.tile(rng.normal(0, 0.1, 15).astype(np.float32), (length + 1, 1))
            robot[:, 0] = rng.uniform(-0.2, 0.0) + 0.01 * np.arange(length + 1)
            scene = np.tile(rng.normal(0, 0.1, 24).astype(np.float32), (length + 1, 1))
            layout = np.tile(rng.normal(0, 0.1, 12).astype(np.float32), (length + 1, 1))
            w.add_episode(
                robot_obs=robot,
                scene_obs=scene,
                layout=layout,
                actions=rng.uniform(-1, 1, (length, 7)).astype(np.float32),
                scene="A",
                task=task,
                phrasing=int(train_ids[task, i % counts[task]]),
                success=True,
                seed=i,
            )
    return path


CFG = value_train.ValueTrainConfig(
    windows=8, window=8, lr=3e-3, epochs=2, steps_per_epoch=150, model=models.ModelConfig.tiny()
)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("value")
    ds_path = synthetic_dataset(root / "demos")
    out = value_train.train_value(CFG, ds_path, root / "ckpt", progress=False)
    return out, root, ds_path


def test_learns_to_order_frames(trained):
    out, _, _ = trained
    first, last = out["epochs"][0], out["epochs"][-1]
    assert last["ordering_accuracy"] > 0.9, out["epochs"]
    assert last["spearman"] > 0.8
    assert last["episodes"] >= 4 and first["step"] == 150


def test_never_reads_actions(trained):
    out, _, _ = trained
    assert "actions" not in out["opened_fields"]


def test_checkpoints_and_resumes(trained):
    out, root, ds_path = trained
    assert checkpoint.latest_step(root / "ckpt") == 300
    # a row logged by an attempt killed before its checkpoint (step 310 > 300) is dropped on resume
    checkpoint.append_log(root / "ckpt.metrics.jsonl", {"epoch": 3, "step": 310, "ordering_accuracy": 0.0})
    # asking for 3 epochs resumes from step 300 and runs one more epoch only
    more = value_train.train_value(
        value_train.ValueTrainConfig(**{**CFG.__dict__, "epochs": 3}), ds_path, root / "ckpt", progress=False
    )
    assert [e["epoch"] for e in more["epochs"]] == [3]
    assert checkpoint.latest_step(root / "ckpt") == 450
    logged = [json.loads(line) for line in (root / "ckpt.metrics.jsonl").read_text().splitlines()]
    assert [(r["epoch"], r["step"]) for r in logged] == [(1, 150), (2, 300), (3, 450)]
    with pytest.raises(ValueError, match="lr"):
        value_train.train_value(
            value_train.ValueTrainConfig(**{**CFG.__dict__, "lr": 1e-5}),
            ds_path,
            root / "ckpt",
            progress=False,
        )


def test_batched_scorer_matches_per_episode_metrics(trained):
    """The scorer pads episodes of different lengths into batches and computes the metrics on the
    device; each episode's values and metrics equal those of the model and `value` applied to that
    episode alone (here 7 episodes in batches of 3, so the last batch is padded)."""
    import jax.numpy as jnp

    from rftf_jax import value

    _, root, ds_path = trained
    params, mcfg = value_train.load_value(root / "ckpt")
    cfg = value_train.ValueTrainConfig(model=mcfg)
    ds = data.Dataset.open(ds_path, allow_actions=False)
    table = jnp.asarray(instructions.embedding_table())
    idx = ds.split_indices("train", successful_only=True)[:7]
    eps = [ds.episode(int(i), with_actions=False) for i in idx]
    assert len({ep["robot_obs"].shape[0] for ep in eps}) > 1
    scorer = value_train.EpisodeScorer(cfg, table, int(ds.lengths.max()) + 1, batch=3)
    vals, correct, count, rho = scorer.score(params, eps, [int(ds.phrasing_ids[i]) for i in idx])
    assert len(vals) == correct.shape[0] == count.shape[0] == rho.shape[0] == 7
    for ep, i, v, c, k, r in zip(eps, idx, vals, correct, count, rho, strict=True):
        n = ep["robot_obs"].shape[0]
        x = models.PolicyInput(
            jnp.broadcast_to(table[int(ds.phrasing_ids[i])], (n, table.shape[1])),
            *(jnp.asarray(ep[f])[:, None] for f in ("robot_obs", "scene_obs", "layout")),
        )
        ref = np.asarray(models.value_apply(params, x, mcfg))
        np.testing.assert_allclose(v, ref, rtol=1e-5, atol=1e-4)
        ones = jnp.ones(n, bool)
        c_ref, k_ref = value.ordering_accuracy(jnp.asarray(ref), ones)
        assert (int(c), int(k)) == (int(c_ref), int(k_ref)) and k == n * (n - 1) // 2
        rho_ref = float(value.spearman_time_correlation(jnp.asarray(ref), ones))
        np.testing.assert_allclose(r, rho_ref, atol=1e-5)
    np.testing.assert_allclose(scorer(params, eps[1], int(ds.phrasing_ids[idx[1]])), vals[1])
    # another scorer of the same model and sizes (the pipeline's value check) reuses the program
    programs = value_train._score_batch._cache_size()
    again = value_train.EpisodeScorer(cfg, table, int(ds.lengths.max()) + 1, batch=3)
    np.testing.assert_allclose(again(params, eps[1], int(ds.phrasing_ids[idx[1]])), vals[1])
    assert value_train._score_batch._cache_size() == programs
