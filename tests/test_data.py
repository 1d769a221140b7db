"""Demonstration dataset format, splits and samplers (numpy only, on tmp_path)."""

import json

import numpy as np
import pytest

from rftf_jax import data as D
from rftf_jax.tasks import instructions as I
from rftf_jax.tasks import symbolic as S

TRAIN_IDS, TRAIN_COUNTS = I.phrasing_index("train")


def _episode(ep: int, length: int, task: int, success: bool, scene: str = "A") -> dict:
    """An episode whose data encode where they came from: robot_obs[:, 0] = ep, robot_obs[:, 1] = t,
    actions[:, 0] = t / 360, actions[:, 1] = ep / 1000."""
    rng = np.random.default_rng(ep)
    t = np.arange(length + 1, dtype=np.float32)
    robot = rng.normal(size=(length + 1, 15)).astype(np.float32)
    robot[:, 0], robot[:, 1] = ep, t
    act = rng.uniform(-1, 1, size=(length, 7)).astype(np.float32)
    act[:, 0], act[:, 1] = t[:-1] / 360, ep / 1000
    return dict(
        robot_obs=robot,
        scene_obs=rng.normal(size=(length + 1, 24)).astype(np.float32),
        layout=np.tile(rng.normal(size=12).astype(np.float32), (length + 1, 1)),
        actions=act,
        scene=scene,
        task=task,
        phrasing=int(TRAIN_IDS[task, ep % TRAIN_COUNTS[task]]),
        success=success,
        seed=1000 + ep,
    )


def _episodes(n: int = 24, num_tasks: int = 4, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    lengths = rng.integers(1, 40, size=n)
    return [
        _episode(i, int(lengths[i]), task=i % num_tasks, success=i % 5 != 4, scene="ABCD"[i % 4])
        for i in range(n)
    ]


def _pad(eps: list[dict]) -> dict:
    """Stack episodes into a batched rollout's padded arrays with a frame mask."""
    b, t = len(eps), max(len(e["actions"]) for e in eps)
    out = {k: np.full((b, t + 1, d), np.nan, np.float32) for k, d in (("robot_obs", 15), ("scene_obs", 24))}
    out["layout"] = np.full((b, t + 1, 12), np.nan, np.float32)
    out["actions"] = np.full((b, t, 7), np.nan, np.float32)
    out["valid"] = np.zeros((b, t + 1), bool)
    for i, e in enumerate(eps):
        n = len(e["actions"])
        for k in D.OBS_FIELDS:
            out[k][i, : n + 1] = e[k]
        out["actions"][i, :n] = e["actions"]
        out["valid"][i, : n + 1] = True
    for k in ("scene", "task", "phrasing", "success", "seed"):
        out[k] = [e[k] for e in eps]
    return out


@pytest.fixture
def eps():
    return _episodes()


@pytest.fixture
def ds(tmp_path, eps):
    return D.write_dataset(
        tmp_path / "demos", eps, val_fraction=0.25, split_seed=3, config={"expert": "scripted"}
    )


def _assert_same_episode(got: dict, want: dict) -> None:
    for k in (*D.OBS_FIELDS, "actions"):
        np.testing.assert_array_equal(got[k], want[k])
        assert got[k].dtype == np.float32
    for k in ("scene", "task", "phrasing", "success", "seed"):
        assert got[k] == want[k], k
    assert got["length"] == len(want["actions"])


# ----------------------------------------------------------------------------------------------
# Format and round trip
# ----------------------------------------------------------------------------------------------


def test_round_trip_from_padded_batches(tmp_path, eps):
    path = tmp_path / "demos"
    with D.DatasetWriter(path, config={"note": "x"}) as w:
        assert w.add_batch(**_pad(eps[:10])) == list(range(10))
        w.add_batch(**_pad(eps[10:17]))
        for e in eps[17:]:
            w.add_episode(**e)
    ds = D.Dataset.open(path)
    assert ds.num_episodes == len(ds) == len(eps)
    assert ds.num_steps == sum(len(e["actions"]) for e in eps)
    assert ds.num_frames == ds.num_steps + ds.num_episodes
    for i, e in enumerate(eps):
        _assert_same_episode(ds.episode(i), e)
    assert isinstance(ds.field("robot_obs"), np.memmap)
    row_bytes = 4 * (15 + 24 + 12)
    assert ds.nbytes > ds.num_frames * row_bytes + ds.num_steps * 4 * 7


def test_meta_json_describes_the_dataset(ds, eps):
    meta = json.loads((ds.path / "meta.json").read_text())
    assert meta["format"] == D.FORMAT_NAME and meta["format_version"] == D.FORMAT_VERSION == 1
    assert meta["scenes"] == ["A", "B", "C", "D"] and meta["scene_names"] == list(D.SCENE_NAMES)
    assert meta["task_names"] == list(S.TASK_NAMES)
    assert meta["instructions_sha256"] == I.phrasings_sha256()
    assert meta["counts"]["episodes"] == len(eps)
    assert meta["counts"]["successful_episodes"] == sum(e["success"] for e in eps)
    assert meta["fields"]["robot_obs"] == {"per": "frame", "shape": [ds.num_frames, 15], "dtype": "float32"}
    assert meta["fields"]["actions"] == {"per": "step", "shape": [ds.num_steps, 7], "dtype": "float32"}
    assert meta["splits"]["episodes"]["val"] == len(ds.split_indices("val"))
    assert meta["config"] == {"expert": "scripted"}
    assert {"utc", "python", "numpy"} <= set(meta["created"])
    assert sorted(p.name for p in ds.path.iterdir()) == sorted(
        ["meta.json", *(f"{k}.npy" for k in (*D.OBS_FIELDS, *D.ACTION_FIELDS, *D.EPISODE_FIELDS))]
    )


def test_scene_names_match_the_env():
    from rftf_jax.envs.layouts import SCENES

    assert tuple(SCENES) == D.SCENE_NAMES


def test_writer_rejects_bad_episodes(tmp_path):
    w = D.DatasetWriter(tmp_path / "d")
    good = _episode(0, 5, task=2, success=True)
    with pytest.raises(ValueError, match="belongs to task"):
        w.add_episode(**{**good, "task": 3})
    eval_id = next(p for p, (t, s, _) in enumerate(I.INSTRUCTIONS) if t == 2 and s == "eval")
    with pytest.raises(ValueError, match="eval phrasing"):
        w.add_episode(**{**good, "phrasing": eval_id})
    with pytest.raises(ValueError, match="L \\+ 1"):
        w.add_episode(**{**good, "layout": good["layout"][:-1]})
    with pytest.raises(ValueError, match="\\[-1, 1\\]"):
        w.add_episode(**{**good, "actions": good["actions"] * 3})
    with pytest.raises(ValueError, match="unknown scene"):
        w.add_episode(**{**good, "scene": "E"})
    batch = _pad([good, _episode(1, 3, task=2, success=True)])
    batch["valid"][1, 0] = False
    with pytest.raises(ValueError, match="prefix"):
        w.add_batch(**batch)
    assert w.num_episodes == 0
    with pytest.raises(ValueError, match="empty"):
        w.close()
    w.abort()


# ----------------------------------------------------------------------------------------------
# Atomic writes
# ----------------------------------------------------------------------------------------------


def test_unclosed_writer_leaves_no_dataset(tmp_path, eps):
    path = tmp_path / "demos"
    w = D.DatasetWriter(path)
    for e in eps[:5]:
        w.add_episode(**e)
    # Simulated crash: the writer is dropped without close().
    assert not path.exists()
    (tmp,) = [p for p in tmp_path.iterdir()]
    assert tmp == w.tmp_path and tmp.name.startswith(".demos.tmp-")
    with pytest.raises(D.DatasetFormatError, match="meta.json is missing"):
        D.Dataset.open(tmp)
    with pytest.raises(FileNotFoundError):
        D.Dataset.open(path)
    assert D.remove_stale_temp_dirs(path) == [tmp]
    assert list(tmp_path.iterdir()) == []


def test_exception_inside_writer_block_removes_temp_dir(tmp_path, eps):
    path = tmp_path / "demos"
    with pytest.raises(RuntimeError, match="boom"), D.DatasetWriter(path) as w:
        w.add_episode(**eps[0])
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_overwrite_replaces_only_at_close(tmp_path, eps):
    path = tmp_path / "demos"
    D.write_dataset(path, eps[:3])
    with pytest.raises(FileExistsError, match="demos"):
        D.DatasetWriter(path)
    w = D.DatasetWriter(path, overwrite=True)
    for e in eps[3:8]:
        w.add_episode(**e)
    assert D.Dataset.open(path).num_episodes == 3
    w.close()
    assert D.Dataset.open(path).num_episodes == 5
    assert [p.name for p in tmp_path.iterdir()] == ["demos"]


# ----------------------------------------------------------------------------------------------
# Errors on open
# ----------------------------------------------------------------------------------------------


def test_missing_path_names_it(tmp_path):
    path = tmp_path / "nowhere"
    with pytest.raises(FileNotFoundError, match="nowhere"):
        D.Dataset.open(path)


def test_version_mismatch_names_both_versions(ds):
    meta_path = ds.path / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["format_version"] = 7
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(D.DatasetVersionError) as e:
        D.Dataset.open(ds.path)
    assert isinstance(e.value, ValueError)
    assert "version 7" in str(e.value) and f"version {D.FORMAT_VERSION}" in str(e.value)
    meta["format"] = "something-else"
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(D.DatasetFormatError, match="something-else"):
        D.Dataset.open(ds.path)


def test_missing_and_corrupt_field_files(ds):
    (ds.path / "scene_obs.npy").unlink()
    with pytest.raises(D.DatasetCorruptError, match="scene_obs.npy is missing"):
        D.Dataset.open(ds.path)
    np.save(ds.path / "scene_obs.npy", np.zeros((ds.num_frames, 23), np.float32))
    reopened = D.Dataset.open(ds.path)  # step files are checked on first use
    with pytest.raises(D.DatasetCorruptError, match=r"scene_obs.npy holds float32 \(\d+, 23\)"):
        reopened.episode(0)
    raw = (ds.path / "robot_obs.npy").read_bytes()
    (ds.path / "robot_obs.npy").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(D.DatasetCorruptError, match="robot_obs.npy is corrupt or truncated"):
        D.Dataset.open(ds.path).field("robot_obs")
    lengths = np.load(ds.path / "ep_length.npy")
    lengths[0] += 1
    np.save(ds.path / "ep_length.npy", lengths)
    with pytest.raises(D.DatasetCorruptError, match="running sum"):
        D.Dataset.open(ds.path)


# ----------------------------------------------------------------------------------------------
# Splits
# ----------------------------------------------------------------------------------------------


def test_assign_splits_deterministic_and_stratified():
    tasks = np.repeat(np.arange(10), np.arange(1, 11))  # task k has k + 1 episodes
    a = D.assign_splits(len(tasks), 0.2, seed=5, task_ids=tasks)
    np.testing.assert_array_equal(a, D.assign_splits(len(tasks), 0.2, seed=5, task_ids=tasks))
    assert not np.array_equal(a, D.assign_splits(len(tasks), 0.2, seed=6, task_ids=tasks))
    assert a.dtype == np.int8 and set(np.unique(a)) <= {0, 1}
    for k in range(10):
        got = set(a[tasks == k].tolist())
        assert got == ({0} if k == 0 else {0, 1}), k  # one episode: train; two or more: both splits
    # A task's assignment ignores the other tasks' episodes.
    only_9 = D.assign_splits(10, 0.2, seed=5, task_ids=np.full(10, 9))
    np.testing.assert_array_equal(only_9, a[tasks == 9])
    assert D.assign_splits(7, 0.0, seed=0).sum() == 0
    assert D.assign_splits(10, 0.3, seed=0).sum() == 3
    with pytest.raises(ValueError):
        D.assign_splits(4, 1.0, seed=0)


def test_dataset_splits_partition_whole_episodes(ds, eps):
    train, val = ds.split_indices("train"), ds.split_indices("val")
    assert len(np.intersect1d(train, val)) == 0
    np.testing.assert_array_equal(np.union1d(train, val), np.arange(len(eps)))
    for k in np.unique(ds.task_ids):
        assert k in ds.task_ids[train] and k in ds.task_ids[val]
    np.testing.assert_array_equal(
        ds.splits, D.assign_splits(len(eps), 0.25, seed=3, task_ids=[e["task"] for e in eps])
    )
    # Every frame a sampler returns for a split comes from an episode of that split, whole.
    for split, members in (("train", train), ("val", val)):
        batch = D.WindowSampler(ds, split, 8, batch_size=64, successful_only=False, seed=1).sample()
        assert set(batch["robot_obs"][..., 0].astype(int).ravel()) <= set(members.tolist())
        chunk = D.ChunkSampler(ds, split, 4, batch_size=64, successful_only=False, seed=1).sample()
        assert set(chunk["robot_obs"][..., 0].astype(int).ravel()) <= set(members.tolist())
    with pytest.raises(ValueError, match="split"):
        ds.split_indices("test")


# ----------------------------------------------------------------------------------------------
# Samplers
# ----------------------------------------------------------------------------------------------


def test_window_sampler_without_actions_never_opens_them(ds):
    # Garbage in actions.npy: any attempt to read it would raise.
    (ds.path / "actions.npy").write_bytes(b"not an npy file")
    fresh = D.Dataset.open(ds.path)
    sampler = D.WindowSampler(fresh, "train", 6, batch_size=16, with_actions=False, seed=0)
    for _ in range(5):
        batch = sampler.sample()
        assert "actions" not in batch and "action_valid" not in batch
    assert D.ACTION_FIELD not in fresh.opened_fields
    assert set(fresh.opened_fields) == set(D.OBS_FIELDS)
    with pytest.raises(D.DatasetCorruptError, match="actions.npy"):
        D.WindowSampler(fresh, "train", 6, batch_size=16, with_actions=True).sample()
    guarded = D.Dataset.open(ds.path, allow_actions=False)
    with pytest.raises(PermissionError):
        guarded.episode(0)["actions"]


def test_windows_are_time_ordered_within_one_episode(ds):
    window = 12
    sampler = D.WindowSampler(ds, "train", window, batch_size=128, successful_only=False, seed=2)
    saw_padding = saw_full = False
    for batch in (sampler.sample() for _ in range(4)):
        assert batch["robot_obs"].shape == (128, window, 15) and batch["robot_obs"].dtype == np.float32
        assert batch["actions"].shape == (128, window, 7)
        for r in range(128):
            ep, length = batch["episode"][r], batch["length"][r]
            v, f = batch["valid"][r], batch["frame"][r]
            assert length == ds.lengths[ep] and batch["task"][r] == ds.task_ids[ep]
            assert v.sum() == min(window, length + 1)
            assert np.all(v[: v.sum()]) and not np.any(v[v.sum() :])  # padding only at the end
            fv = f[v]
            assert np.all(np.diff(fv) > 0) and fv[0] >= 0 and fv[-1] <= length  # sorted, no repeats
            np.testing.assert_array_equal(batch["robot_obs"][r, :, 0], ep)  # one episode
            np.testing.assert_array_equal(batch["robot_obs"][r, :, 1], f)  # obs is frame f
            np.testing.assert_array_equal(batch["robot_obs"][r, ~v, 1], length)  # pad = last frame
            av = batch["action_valid"][r]
            np.testing.assert_array_equal(av, v & (f < length))
            np.testing.assert_allclose(batch["actions"][r, av, 0], f[av] / 360, rtol=1e-6)
            assert np.all(batch["actions"][r, ~av] == 0)
            saw_padding |= not v.all()
            saw_full |= v.all()
    assert saw_padding and saw_full


def test_window_sampler_is_seeded_and_covers_frames(ds):
    a = D.WindowSampler(ds, "train", 5, batch_size=32, seed=9).sample()
    b = D.WindowSampler(ds, "train", 5, batch_size=32, seed=9).sample()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    # Frames of a long episode are drawn roughly uniformly (first and last frames both show up).
    long_ep = int(np.argmax(ds.lengths))
    one = D.Dataset.open(ds.path)
    sampler = D.WindowSampler(one, D.SPLITS[ds.splits[long_ep]], 3, batch_size=256, seed=0)
    sampler.episodes = np.array([long_ep])
    frames = np.concatenate([sampler.sample()["frame"].ravel() for _ in range(4)])
    assert frames.min() == 0 and frames.max() == ds.lengths[long_ep]


def test_successful_only_filters_failures(ds, eps):
    failed = {i for i, e in enumerate(eps) if not e["success"]}
    assert failed
    for cls, arg in ((D.WindowSampler, 4), (D.ChunkSampler, 3)):
        for split in D.SPLITS:
            got = set(cls(ds, split, arg, batch_size=512, seed=0).sample()["episode"].tolist())
            assert got and not got & failed
        all_eps = set()
        for split in D.SPLITS:
            all_eps |= set(
                cls(ds, split, arg, batch_size=512, successful_only=False, seed=0).sample()["episode"]
            )
        assert failed <= all_eps
    np.testing.assert_array_equal(
        ds.split_indices("train", successful_only=True),
        [i for i in ds.split_indices("train") if i not in failed],
    )


def test_chunk_sampler_windows_end_at_the_action_step(ds):
    history = 6
    batch = D.ChunkSampler(ds, "train", history, batch_size=256, seed=4).sample()
    assert batch["robot_obs"].shape == (256, history, 15) and batch["action"].shape == (256, 7)
    for r in range(256):
        ep, v, f = batch["episode"][r], batch["valid"][r], batch["frame"][r]
        t = f[-1]
        assert v[-1] and 0 <= t < ds.lengths[ep]
        np.testing.assert_array_equal(f[v], np.arange(t - v.sum() + 1, t + 1))  # contiguous, ends at t
        assert v.sum() == min(history, t + 1) and np.all(f[~v] == 0)
        np.testing.assert_array_equal(batch["robot_obs"][r, :, 0], ep)
        np.testing.assert_array_equal(batch["robot_obs"][r, :, 1], f)
        want = ds.episode(int(ep))["actions"][t]
        np.testing.assert_array_equal(batch["action"][r], want)
    assert not batch["valid"].all()


def test_gripper_lookahead_anticipates_closing_only(ds):
    k = 3
    batch = D.ChunkSampler(ds, "train", 1, batch_size=256, seed=5, gripper_lookahead=k).sample()
    for r in range(256):
        ep, t = int(batch["episode"][r]), int(batch["frame"][r, -1])
        acts = ds.episode(ep)["actions"]
        np.testing.assert_array_equal(batch["action"][r, :6], acts[t, :6])  # the arm is a_t's
        assert batch["action"][r, 6] == acts[t : t + k + 1, 6].min()  # clipped at the episode's end
    assert (batch["action"][:, 6] < np.array([ds.episode(int(e))["actions"][int(f[-1]), 6]
            for e, f in zip(batch["episode"], batch["frame"], strict=True)])).any()  # fmt: skip
    with pytest.raises(ValueError, match="gripper_lookahead"):
        D.ChunkSampler(ds, "train", 1, batch_size=4, gripper_lookahead=-1)


def test_device_batches_streams_to_jax(ds):
    import jax

    sampler = D.WindowSampler(ds, "train", 4, batch_size=8, with_actions=False, seed=0)
    batches = list(D.device_batches(sampler, 3, prefetch=2))
    assert len(batches) == 3
    assert isinstance(batches[0]["robot_obs"], jax.Array) and batches[0]["robot_obs"].shape == (8, 4, 15)


def test_first_per_task_is_the_demo_budget(ds):
    train_ok = ds.split_indices("train", successful_only=True)
    sub = ds.first_per_task("train", 2)
    assert set(sub) <= set(train_ok)
    tasks = ds.task_ids[sub]
    for t in np.unique(ds.task_ids[train_ok]):
        want = train_ok[ds.task_ids[train_ok] == t][:2]  # the first two, in episode order
        np.testing.assert_array_equal(sub[tasks == t], want)
    only_b = ds.first_per_task("train", 100, scenes=[1])
    assert (ds.scene_ids[only_b] == 1).all() and len(only_b) == (ds.scene_ids[train_ok] == 1).sum()
    with pytest.raises(ValueError):
        ds.first_per_task("train", 0)
    sampler = D.ChunkSampler(ds, "train", 1, batch_size=64, episodes=sub)
    assert set(sampler.sample()["episode"]) <= set(sub)
    with pytest.raises(ValueError, match="empty"):
        D.ChunkSampler(ds, "train", 1, batch_size=4, episodes=np.array([], np.int64))
