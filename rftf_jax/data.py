"""On-disk demonstration datasets ("rftf-jax-demos", version 1), splits, and batch samplers.

A dataset is a directory (the format and the reasons for it: ``docs/data.md``)::

    meta.json                       format name/version, creation info, counts, field specs, splits, config
    robot_obs.npy  float32 [F, 15]  every episode's frames s_0..s_L, episodes concatenated; F = sum(L + 1)
    scene_obs.npy  float32 [F, 24]
    layout.npy     float32 [F, 12]
    actions.npy    float32 [S, 7]   every episode's actions a_0..a_{L-1}; S = sum(L)
    ep_obs_offset.npy  int64 [N]    episode i's frames are rows obs_offset[i] .. obs_offset[i] + L_i
    ep_act_offset.npy  int64 [N]    episode i's actions are rows act_offset[i] .. act_offset[i] + L_i - 1
    ep_length.npy      int32 [N]    L_i, the number of actions
    ep_scene.npy       int8  [N]    index into meta["scene_names"] ("ABCD")
    ep_task.npy        int32 [N]    index into rftf_jax.tasks.symbolic.TASK_NAMES
    ep_phrasing.npy    int32 [N]    index into rftf_jax.tasks.instructions.INSTRUCTIONS (a train phrasing)
    ep_success.npy     bool  [N]
    ep_seed.npy        int64 [N]
    ep_split.npy       int8  [N]    index into SPLITS ("train", "val")

Step field files are memory-mapped on first use and never before, and :attr:`Dataset.opened_fields`
records which ones were, so a stage that must not see actions (the value model) can be checked not to
have read them. Per-episode arrays are small and read whole at open.

Writing (:class:`DatasetWriter`) goes into a hidden temporary directory beside the target, and only a
finished dataset is renamed to the final name; ``meta.json`` is written last, so the temporary
directory is never itself a loadable dataset.

Samplers return dicts of numpy arrays (keys listed in :data:`WINDOW_KEYS` and :data:`CHUNK_KEYS`), ready
for ``jax.device_put``; :func:`device_batches` streams them to the device a few batches ahead.
"""

from __future__ import annotations

import collections
import datetime
import json
import os
import platform
import shutil
import sys
import uuid
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

FORMAT_NAME = "rftf-jax-demos"
FORMAT_VERSION = 1

# The scene ids stored per episode index this tuple; it equals rftf_jax.envs.layouts.SCENES (a test checks),
# kept here so that reading a dataset needs only numpy.
SCENE_NAMES: tuple[str, ...] = ("A", "B", "C", "D")
SPLITS: tuple[str, ...] = ("train", "val")
MAX_EPISODE_STEPS = 360

# Per-frame fields (one row per observation s_t) and per-step fields (one row per action a_t).
OBS_FIELDS: dict[str, tuple[int, ...]] = {"robot_obs": (15,), "scene_obs": (24,), "layout": (12,)}
ACTION_FIELDS: dict[str, tuple[int, ...]] = {"actions": (7,)}
STEP_DTYPE = np.dtype(np.float32)
ACTION_FIELD = "actions"

# Per-episode arrays: name -> dtype.
EPISODE_FIELDS: dict[str, np.dtype] = {
    "ep_obs_offset": np.dtype(np.int64),
    "ep_act_offset": np.dtype(np.int64),
    "ep_length": np.dtype(np.int32),
    "ep_scene": np.dtype(np.int8),
    "ep_task": np.dtype(np.int32),
    "ep_phrasing": np.dtype(np.int32),
    "ep_success": np.dtype(np.bool_),
    "ep_seed": np.dtype(np.int64),
    "ep_split": np.dtype(np.int8),
}

# Keys of the dicts returned by Dataset.episode, WindowSampler.sample and ChunkSampler.sample.
EPISODE_KEYS = (*OBS_FIELDS, "actions", "length", "scene", "task", "phrasing", "success", "seed", "split")
WINDOW_KEYS = (
    *OBS_FIELDS,
    "frame",
    "valid",
    "actions",
    "action_valid",
    "episode",
    "length",
    "task",
    "phrasing",
)
CHUNK_KEYS = (*OBS_FIELDS, "frame", "valid", "action", "episode", "length", "task", "phrasing")

_TMP_MARK = ".tmp-"
_CHUNK_ROWS = 1 << 16


class DatasetFormatError(ValueError):
    """The directory is not a readable dataset of this format (wrong name, missing or corrupt files)."""


class DatasetVersionError(DatasetFormatError):
    """The dataset was written with a format version this code does not read."""


class DatasetCorruptError(DatasetFormatError):
    """A file of the dataset is missing, unreadable, or disagrees with meta.json."""


# ----------------------------------------------------------------------------------------------
# Splits
# ----------------------------------------------------------------------------------------------


def assign_splits(
    num_episodes: int, val_fraction: float, seed: int, task_ids: Sequence[int] | np.ndarray | None = None
) -> np.ndarray:
    """Deterministic train/val assignment of whole episodes.

    Within each stratum (each task when ``task_ids`` is given, else all episodes) of n >= 2 episodes,
    ``clip(round(val_fraction * n), 1, n - 1)`` episodes go to val (none when ``val_fraction == 0``), so
    every task with at least two episodes appears in both splits; a stratum of one episode goes to train.
    A task's assignment depends only on ``seed``, the task id and that task's episode count, so adding
    episodes of one task does not reshuffle the others.

    Returns:
      int8 [num_episodes], indices into :data:`SPLITS` (0 train, 1 val).
    """
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    if task_ids is None:
        strata = np.zeros(num_episodes, np.int64)
    else:
        strata = np.asarray(task_ids, np.int64)
        if strata.shape != (num_episodes,):
            raise ValueError(f"task_ids must have shape ({num_episodes},), got {strata.shape}")
    split = np.zeros(num_episodes, np.int8)
    if val_fraction == 0.0:
        return split
    for stratum in np.unique(strata):
        members = np.flatnonzero(strata == stratum)
        n = len(members)
        if n < 2:
            continue
        n_val = int(np.clip(round(val_fraction * n), 1, n - 1))
        rng = np.random.default_rng([seed, int(stratum) + 1])
        split[rng.permutation(members)[:n_val]] = SPLITS.index("val")
    return split


# ----------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------


def _instruction_table() -> tuple[tuple[int, str, str], ...]:
    # Imported here: reading a dataset needs only numpy, validating phrasings needs the task tables.
    from rftf_jax.tasks import instructions

    return instructions.INSTRUCTIONS


def _creation_info() -> dict[str, Any]:
    try:
        from importlib.metadata import version

        pkg = version("rftf-jax")
    except Exception:  # not installed as a distribution (e.g. run from a checkout)
        pkg = None
    return {
        "utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "rftf_jax_version": pkg,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "host": platform.node(),
        "argv": list(sys.argv),
    }


def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class DatasetWriter:
    """Streams episodes into a new dataset at ``path``; :meth:`close` makes it appear there atomically.

    Step data go to raw files in a temporary directory ``.<name>.tmp-<pid>-<hex>`` beside ``path`` as
    episodes arrive (memory stays bounded); :meth:`close` assigns splits, converts the raw files to
    ``.npy``, writes ``meta.json`` last, fsyncs, and renames the directory to ``path``. A writer that is
    never closed (a crash) leaves only the temporary directory, which :meth:`Dataset.open` rejects (no
    ``meta.json``) and :func:`remove_stale_temp_dirs` deletes. Used as a context manager, an exception
    inside the block calls :meth:`abort` (the temporary directory is removed) instead of :meth:`close`.

    Args:
      path: final dataset directory; must not exist unless ``overwrite``.
      val_fraction, split_seed: passed to :func:`assign_splits`, stratified by task.
      config: free JSON-serialisable dict saved as ``meta["config"]`` (e.g. the expert and env config).
      overwrite: replace an existing dataset at ``path`` at close (the old one stays until the new one
        is complete).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        val_fraction: float = 0.1,
        split_seed: int = 0,
        config: Mapping[str, Any] | None = None,
        overwrite: bool = False,
    ):
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise FileExistsError(
                f"dataset path already exists: {self.path} (pass overwrite=True to replace)"
            )
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
        self.val_fraction = float(val_fraction)
        self.split_seed = int(split_seed)
        self.config = json.loads(json.dumps(dict(config or {})))  # a copy, and fails early if not JSON
        self.overwrite = overwrite
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp_path = self.path.parent / f".{self.path.name}{_TMP_MARK}{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.tmp_path.mkdir()
        self._instructions = _instruction_table()
        self._raw = {
            name: open(self.tmp_path / f"{name}.raw", "wb") for name in (*OBS_FIELDS, *ACTION_FIELDS)
        }
        self._episodes: dict[str, list] = {name: [] for name in EPISODE_FIELDS if name != "ep_split"}
        self._num_frames = 0
        self._num_steps = 0
        self._state = "open"

    # -- adding -------------------------------------------------------------------------------

    def add_episode(
        self,
        *,
        robot_obs: np.ndarray,
        scene_obs: np.ndarray,
        layout: np.ndarray,
        actions: np.ndarray,
        scene: str | int,
        task: int,
        phrasing: int,
        success: bool,
        seed: int,
    ) -> int:
        """Appends one unpadded episode: obs fields [L+1, d], actions [L, 7]. Returns its index."""
        self._check_open()
        obs = {"robot_obs": robot_obs, "scene_obs": scene_obs, "layout": layout}
        obs = {k: np.asarray(v, STEP_DTYPE) for k, v in obs.items()}
        act = np.asarray(actions, STEP_DTYPE)
        length = act.shape[0] if act.ndim == 2 else -1
        if length < 1 or act.shape != (length, *ACTION_FIELDS[ACTION_FIELD]):
            raise ValueError(f"actions must have shape [L >= 1, 7], got {act.shape}")
        if length > MAX_EPISODE_STEPS:
            raise ValueError(f"episode has {length} actions, more than MAX_EPISODE_STEPS={MAX_EPISODE_STEPS}")
        for name, arr in obs.items():
            if arr.shape != (length + 1, *OBS_FIELDS[name]):
                raise ValueError(
                    f"{name} must have shape [L + 1, {OBS_FIELDS[name][0]}] for L = {length} actions, "
                    f"got {arr.shape}"
                )
        for name, arr in (*obs.items(), (ACTION_FIELD, act)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} holds non-finite values")
        if np.abs(act).max() > 1.0 + 1e-6:
            raise ValueError(f"actions must lie in [-1, 1], found max |a| = {np.abs(act).max():.4g}")
        scene_id = self._scene_id(scene)
        task, phrasing = int(task), int(phrasing)
        if not 0 <= phrasing < len(self._instructions):
            raise ValueError(f"phrasing id {phrasing} out of range [0, {len(self._instructions)})")
        p_task, p_split, p_text = self._instructions[phrasing]
        if p_task != task:
            raise ValueError(f"phrasing {phrasing} ({p_text!r}) belongs to task {p_task}, not task {task}")
        if p_split != "train":
            raise ValueError(
                f"phrasing {phrasing} ({p_text!r}) is a held-out eval phrasing; demos use train ones"
            )

        for name, arr in obs.items():
            self._raw[name].write(np.ascontiguousarray(arr).tobytes())
        self._raw[ACTION_FIELD].write(np.ascontiguousarray(act).tobytes())
        ep = self._episodes
        ep["ep_obs_offset"].append(self._num_frames)
        ep["ep_act_offset"].append(self._num_steps)
        ep["ep_length"].append(length)
        ep["ep_scene"].append(scene_id)
        ep["ep_task"].append(task)
        ep["ep_phrasing"].append(phrasing)
        ep["ep_success"].append(bool(success))
        ep["ep_seed"].append(int(seed))
        self._num_frames += length + 1
        self._num_steps += length
        return len(ep["ep_length"]) - 1

    def add_batch(
        self,
        *,
        robot_obs: np.ndarray,
        scene_obs: np.ndarray,
        layout: np.ndarray,
        actions: np.ndarray,
        valid: np.ndarray,
        scene: str | int | Sequence[str | int] | np.ndarray,
        task: Sequence[int] | np.ndarray,
        phrasing: Sequence[int] | np.ndarray,
        success: Sequence[bool] | np.ndarray,
        seed: Sequence[int] | np.ndarray,
    ) -> list[int]:
        """Appends B padded episodes from a batched rollout, unpadding them.

        Args:
          robot_obs, scene_obs, layout: [B, T+1, d] frames s_0..s_T (jax arrays are fine).
          actions: [B, T, 7], action t taken in frame t.
          valid: bool [B, T+1], True for each episode's frames s_0..s_L; must be a prefix of length
            L + 1 >= 2 in every row. Episode b keeps frames [: L_b + 1] and actions [: L_b].
          scene: one scene for the whole batch (name or id), or one per episode.
          task, phrasing, success, seed: [B] per episode.
        Returns:
          The new episodes' indices.
        """
        valid = np.asarray(valid, bool)
        if valid.ndim != 2:
            raise ValueError(f"valid must be [B, T+1], got shape {valid.shape}")
        b, t1 = valid.shape
        num_frames = valid.sum(axis=1)
        prefix = np.arange(t1)[None, :] < num_frames[:, None]
        if not np.array_equal(valid, prefix):
            raise ValueError("valid must be True on a prefix of each row (frames s_0..s_L), then False")
        act = np.asarray(actions)
        if act.shape[:2] != (b, t1 - 1):
            raise ValueError(
                f"actions must be [B, T, 7] = [{b}, {t1 - 1}, 7] to match valid, got {act.shape}"
            )
        obs = {
            "robot_obs": np.asarray(robot_obs),
            "scene_obs": np.asarray(scene_obs),
            "layout": np.asarray(layout),
        }
        for name, arr in obs.items():
            if arr.shape[:2] != (b, t1):
                raise ValueError(
                    f"{name} must be [B, T+1, d] = [{b}, {t1}, d] to match valid, got {arr.shape}"
                )
        scenes = [scene] * b if isinstance(scene, str | int | np.integer) else list(scene)
        per_ep = {"task": task, "phrasing": phrasing, "success": success, "seed": seed}
        per_ep = {k: np.asarray(v).reshape(-1) for k, v in per_ep.items()}
        for k, v in (*per_ep.items(), ("scene", scenes)):
            if len(v) != b:
                raise ValueError(f"{k} must have one entry per episode ({b}), got {len(v)}")
        out = []
        for i in range(b):
            n = int(num_frames[i])
            out.append(
                self.add_episode(
                    **{k: v[i, :n] for k, v in obs.items()},
                    actions=act[i, : n - 1],
                    scene=scenes[i],
                    task=int(per_ep["task"][i]),
                    phrasing=int(per_ep["phrasing"][i]),
                    success=bool(per_ep["success"][i]),
                    seed=int(per_ep["seed"][i]),
                )
            )
        return out

    @property
    def num_episodes(self) -> int:
        return len(self._episodes["ep_length"])

    # -- finishing ----------------------------------------------------------------------------

    def close(self) -> Path:
        """Finalises the dataset and renames it into place. Returns the final path."""
        self._check_open()
        if self.num_episodes == 0:
            raise ValueError("refusing to write an empty dataset (no episodes were added)")
        if self.path.exists() and not self.overwrite:
            raise FileExistsError(f"dataset path appeared while writing: {self.path}")
        for f in self._raw.values():
            f.close()
        tmp = self.tmp_path
        for name, shape in (*OBS_FIELDS.items(), *ACTION_FIELDS.items()):
            rows = self._num_steps if name in ACTION_FIELDS else self._num_frames
            _raw_to_npy(tmp / f"{name}.raw", tmp / f"{name}.npy", rows, shape)
        episodes = {name: np.asarray(v, EPISODE_FIELDS[name]) for name, v in self._episodes.items()}
        episodes["ep_split"] = assign_splits(
            self.num_episodes, self.val_fraction, self.split_seed, task_ids=episodes["ep_task"]
        )
        for name, arr in episodes.items():
            np.save(tmp / f"{name}.npy", arr)
            _fsync_path(tmp / f"{name}.npy")
        meta = self._meta(episodes)
        with open(tmp / "meta.json", "w") as f:
            json.dump(meta, f, indent=1)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        _fsync_path(tmp)
        if self.path.exists():  # overwrite: move the old one aside, then swap
            old = self.path.parent / f".{self.path.name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(self.path, old)
            os.replace(tmp, self.path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, self.path)
        _fsync_path(self.path.parent)
        self._state = "closed"
        return self.path

    def abort(self) -> None:
        """Discards everything written; no dataset appears at ``path``."""
        if self._state != "open":
            return
        for f in self._raw.values():
            f.close()
        shutil.rmtree(self.tmp_path, ignore_errors=True)
        self._state = "aborted"

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # -- helpers ------------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._state != "open":
            raise RuntimeError(f"DatasetWriter for {self.path} is {self._state}")

    @staticmethod
    def _scene_id(scene: str | int) -> int:
        if isinstance(scene, str):
            if scene not in SCENE_NAMES:
                raise ValueError(f"unknown scene {scene!r}: choose one of {', '.join(SCENE_NAMES)}")
            return SCENE_NAMES.index(scene)
        if not 0 <= int(scene) < len(SCENE_NAMES):
            raise ValueError(f"scene id {scene} out of range [0, {len(SCENE_NAMES)})")
        return int(scene)

    def _meta(self, episodes: dict[str, np.ndarray]) -> dict[str, Any]:
        from rftf_jax.tasks import instructions, symbolic

        split = episodes["ep_split"]
        fields: dict[str, dict[str, Any]] = {}
        for name, shape in OBS_FIELDS.items():
            fields[name] = {"per": "frame", "shape": [self._num_frames, *shape], "dtype": STEP_DTYPE.name}
        for name, shape in ACTION_FIELDS.items():
            fields[name] = {"per": "step", "shape": [self._num_steps, *shape], "dtype": STEP_DTYPE.name}
        for name, dtype in EPISODE_FIELDS.items():
            fields[name] = {"per": "episode", "shape": [self.num_episodes], "dtype": dtype.name}
        return {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "created": _creation_info(),
            "scene_names": list(SCENE_NAMES),
            "scenes": sorted({SCENE_NAMES[s] for s in episodes["ep_scene"].tolist()}),
            "task_names": list(symbolic.TASK_NAMES),
            "instructions_sha256": instructions.phrasings_sha256(),
            "counts": {
                "episodes": self.num_episodes,
                "frames": self._num_frames,
                "steps": self._num_steps,
                "successful_episodes": int(episodes["ep_success"].sum()),
                "episodes_per_task": np.bincount(episodes["ep_task"], minlength=symbolic.NUM_TASKS).tolist(),
            },
            "fields": fields,
            "splits": {
                "names": list(SPLITS),
                "val_fraction": self.val_fraction,
                "seed": self.split_seed,
                "stratified_by": "task",
                "episodes": {s: int((split == i).sum()) for i, s in enumerate(SPLITS)},
            },
            "config": self.config,
        }


def _raw_to_npy(raw: Path, dst: Path, rows: int, shape: tuple[int, ...]) -> None:
    expected = rows * int(np.prod(shape)) * STEP_DTYPE.itemsize
    if raw.stat().st_size != expected:
        raise RuntimeError(f"{raw} holds {raw.stat().st_size} bytes, expected {expected}")
    out = np.lib.format.open_memmap(dst, mode="w+", dtype=STEP_DTYPE, shape=(rows, *shape))
    with open(raw, "rb") as f:
        for start in range(0, rows, _CHUNK_ROWS):
            n = min(_CHUNK_ROWS, rows - start)
            out[start : start + n] = np.fromfile(f, STEP_DTYPE, count=n * int(np.prod(shape))).reshape(
                n, *shape
            )
    out.flush()
    del out
    _fsync_path(dst)
    raw.unlink()


def write_dataset(
    path: str | os.PathLike,
    episodes: Sequence[Mapping[str, Any]],
    **writer_kwargs: Any,
) -> Dataset:
    """Writes unpadded episodes (dicts of :meth:`DatasetWriter.add_episode`'s arguments); opens the result."""
    with DatasetWriter(path, **writer_kwargs) as w:
        for ep in episodes:
            w.add_episode(**ep)
    return Dataset.open(path)


def remove_stale_temp_dirs(path: str | os.PathLike) -> list[Path]:
    """Deletes temporary directories that unfinished writers left beside ``path``. Returns them.

    Only call this when no writer for ``path`` is running (it cannot tell a crashed one from a live one).
    """
    path = Path(path)
    stale = sorted(path.parent.glob(f".{path.name}{_TMP_MARK}*")) + sorted(
        path.parent.glob(f".{path.name}.old-*")
    )
    for d in stale:
        shutil.rmtree(d, ignore_errors=True)
    return stale


# ----------------------------------------------------------------------------------------------
# Reading
# ----------------------------------------------------------------------------------------------


class Dataset:
    """A read-only dataset; use :meth:`open`. Step fields are memory-mapped lazily (see ``opened_fields``)."""

    def __init__(
        self, path: Path, meta: dict[str, Any], episodes: dict[str, np.ndarray], allow_actions: bool
    ):
        self.path = path
        self.meta = meta
        self._ep = episodes
        self.allow_actions = allow_actions
        self._fields: dict[str, np.ndarray] = {}
        # Names of step-field files that have been opened (memory-mapped), in order; never cleared.
        self.opened_fields: list[str] = []

    @classmethod
    def open(cls, path: str | os.PathLike, *, allow_actions: bool = True) -> Dataset:
        """Opens and validates a dataset directory.

        Reads ``meta.json`` and the per-episode arrays and checks them against each other; step-field
        files are only checked to exist here, and their headers are checked when first used.
        ``allow_actions=False`` makes any access to the actions raise, for stages that must not see them.

        Raises:
          FileNotFoundError: no directory at ``path``.
          DatasetVersionError: the format version is not :data:`FORMAT_VERSION`.
          DatasetFormatError: not a dataset of this format (e.g. no meta.json, as in a writer's temp dir).
          DatasetCorruptError: a file is missing or disagrees with meta.json.
        """
        path = Path(path)
        if not path.is_dir():
            raise FileNotFoundError(f"no dataset directory at {path}")
        meta_path = path / "meta.json"
        if not meta_path.is_file():
            hint = (
                " (an unfinished write leaves only a temporary directory)" if _TMP_MARK in path.name else ""
            )
            raise DatasetFormatError(f"{path} is not an {FORMAT_NAME} dataset: {meta_path} is missing{hint}")
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise DatasetCorruptError(f"cannot read {meta_path}: {e}") from e
        if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
            found = meta.get("format") if isinstance(meta, dict) else None
            raise DatasetFormatError(f"{meta_path}: format is {found!r}, expected {FORMAT_NAME!r}")
        version = meta.get("format_version")
        if version != FORMAT_VERSION:
            raise DatasetVersionError(
                f"{path}: dataset format version {version!r}, but this code reads version {FORMAT_VERSION}"
                + (
                    " (written by newer code; upgrade rftf_jax)"
                    if isinstance(version, int) and version > 1
                    else ""
                )
            )
        try:
            fields = meta["fields"]
            num_episodes = int(meta["counts"]["episodes"])
            num_frames = int(meta["counts"]["frames"])
            num_steps = int(meta["counts"]["steps"])
        except (KeyError, TypeError, ValueError) as e:
            raise DatasetCorruptError(f"{meta_path} lacks an entry: {e!r}") from e
        for name in (*OBS_FIELDS, *ACTION_FIELDS, *EPISODE_FIELDS):
            if name not in fields:
                raise DatasetCorruptError(f"{meta_path} does not describe field {name!r}")
            if not (path / f"{name}.npy").is_file():
                raise DatasetCorruptError(f"{path}: field file {name}.npy is missing")
        episodes = {}
        for name, dtype in EPISODE_FIELDS.items():
            episodes[name] = _load_checked(path / f"{name}.npy", (num_episodes,), dtype, mmap=False)
        _check_episodes(path, episodes, num_frames, num_steps)
        for name, shape in (*OBS_FIELDS.items(), *ACTION_FIELDS.items()):
            rows = num_steps if name in ACTION_FIELDS else num_frames
            if tuple(fields[name]["shape"]) != (rows, *shape) or fields[name]["dtype"] != STEP_DTYPE.name:
                raise DatasetCorruptError(
                    f"{meta_path}: field {name} is {fields[name]}, expected shape {[rows, *shape]} float32"
                )
        return cls(path, meta, episodes, allow_actions)

    # -- sizes --------------------------------------------------------------------------------

    @property
    def num_episodes(self) -> int:
        return len(self._ep["ep_length"])

    @property
    def num_steps(self) -> int:
        """Number of actions (transitions) over all episodes; there are num_steps + num_episodes frames."""
        return int(self.meta["counts"]["steps"])

    @property
    def num_frames(self) -> int:
        return int(self.meta["counts"]["frames"])

    @property
    def nbytes(self) -> int:
        """Bytes of array data in the dataset (all fields, without .npy headers), from meta.json."""
        total = 0
        for spec in self.meta["fields"].values():
            total += int(np.prod(spec["shape"])) * np.dtype(spec["dtype"]).itemsize
        return total

    # -- per-episode arrays (read-only views) -------------------------------------------------

    @property
    def lengths(self) -> np.ndarray:
        return self._ep["ep_length"]

    @property
    def task_ids(self) -> np.ndarray:
        return self._ep["ep_task"]

    @property
    def phrasing_ids(self) -> np.ndarray:
        return self._ep["ep_phrasing"]

    @property
    def scene_ids(self) -> np.ndarray:
        return self._ep["ep_scene"]

    @property
    def success(self) -> np.ndarray:
        return self._ep["ep_success"]

    @property
    def seeds(self) -> np.ndarray:
        return self._ep["ep_seed"]

    @property
    def splits(self) -> np.ndarray:
        return self._ep["ep_split"]

    @property
    def obs_offsets(self) -> np.ndarray:
        return self._ep["ep_obs_offset"]

    @property
    def act_offsets(self) -> np.ndarray:
        return self._ep["ep_act_offset"]

    def split_indices(self, split: str, *, successful_only: bool = False) -> np.ndarray:
        """int64 episode indices (ascending) of ``split`` ("train" or "val"), optionally successes only."""
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        keep = self.splits == SPLITS.index(split)
        if successful_only:
            keep &= self.success
        return np.flatnonzero(keep)

    def first_per_task(self, split: str, per_task: int, *, scenes=None) -> np.ndarray:
        """int64 indices of the first ``per_task`` successful episodes of each task in ``split``
        (optionally only those of scene ids ``scenes``): the demonstration budget of a BC run."""
        if per_task < 1:
            raise ValueError(f"per_task must be >= 1, got {per_task}")
        eps = self.split_indices(split, successful_only=True)
        if scenes is not None:
            eps = eps[np.isin(self.scene_ids[eps], np.asarray(scenes))]
        rank = np.zeros(eps.size, np.int64)
        for t in np.unique(self.task_ids[eps]):
            where = self.task_ids[eps] == t
            rank[where] = np.arange(where.sum())
        return eps[rank < per_task]

    # -- step data ----------------------------------------------------------------------------

    def field(self, name: str) -> np.ndarray:
        """The whole memory-mapped step field (read-only), opening and checking it on first use."""
        if name == ACTION_FIELD and not self.allow_actions:
            raise PermissionError(f"{self.path} was opened with allow_actions=False; actions may not be read")
        if name not in self._fields:
            if name in OBS_FIELDS:
                shape = (self.num_frames, *OBS_FIELDS[name])
            elif name in ACTION_FIELDS:
                shape = (self.num_steps, *ACTION_FIELDS[name])
            else:
                raise KeyError(f"unknown step field {name!r}; fields: {(*OBS_FIELDS, *ACTION_FIELDS)}")
            self.opened_fields.append(name)
            self._fields[name] = _load_checked(self.path / f"{name}.npy", shape, STEP_DTYPE, mmap=True)
        return self._fields[name]

    def episode(self, i: int, *, with_actions: bool = True) -> dict[str, Any]:
        """Episode i unpadded: obs fields [L+1, d] and (if with_actions) actions [L, 7] as memmap views,
        plus length, scene (name), task, phrasing, success, seed and split (name)."""
        if not -self.num_episodes <= i < self.num_episodes:
            raise IndexError(f"episode {i} out of range for {self.num_episodes} episodes")
        i = int(i) % self.num_episodes
        length = int(self.lengths[i])
        o = int(self.obs_offsets[i])
        out: dict[str, Any] = {name: self.field(name)[o : o + length + 1] for name in OBS_FIELDS}
        if with_actions:
            a = int(self.act_offsets[i])
            out[ACTION_FIELD] = self.field(ACTION_FIELD)[a : a + length]
        out.update(
            length=length,
            scene=SCENE_NAMES[int(self.scene_ids[i])],
            task=int(self.task_ids[i]),
            phrasing=int(self.phrasing_ids[i]),
            success=bool(self.success[i]),
            seed=int(self.seeds[i]),
            split=SPLITS[int(self.splits[i])],
        )
        return out

    def __len__(self) -> int:
        return self.num_episodes

    def __repr__(self) -> str:
        c = self.meta["counts"]
        return (
            f"Dataset({str(self.path)!r}, episodes={c['episodes']}, steps={c['steps']}, "
            f"successful={c['successful_episodes']}, scenes={''.join(self.meta['scenes'])})"
        )


def _load_checked(path: Path, shape: tuple[int, ...], dtype: np.dtype, *, mmap: bool) -> np.ndarray:
    try:
        arr = np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except FileNotFoundError as e:
        raise DatasetCorruptError(f"field file {path} is missing") from e
    except (OSError, ValueError, EOFError) as e:
        raise DatasetCorruptError(f"field file {path} is corrupt or truncated: {e}") from e
    if arr.shape != shape or arr.dtype != dtype:
        raise DatasetCorruptError(
            f"field file {path} holds {arr.dtype} {arr.shape}, meta.json says {np.dtype(dtype)} {shape}"
        )
    if not mmap:
        arr.setflags(write=False)
    return arr


def _check_episodes(path: Path, ep: dict[str, np.ndarray], num_frames: int, num_steps: int) -> None:
    lengths = ep["ep_length"].astype(np.int64)
    act_off = np.concatenate([[0], np.cumsum(lengths)[:-1]]) if len(lengths) else lengths
    problems = []
    if np.any(lengths < 1):
        problems.append("an episode has length < 1")
    if not np.array_equal(ep["ep_act_offset"], act_off):
        problems.append("ep_act_offset is not the running sum of ep_length")
    if not np.array_equal(ep["ep_obs_offset"], act_off + np.arange(len(lengths))):
        problems.append("ep_obs_offset is not the running sum of ep_length + 1")
    if lengths.sum() != num_steps or lengths.sum() + len(lengths) != num_frames:
        problems.append("episode lengths do not add up to meta.json's step and frame counts")
    if np.any((ep["ep_split"] < 0) | (ep["ep_split"] >= len(SPLITS))):
        problems.append("ep_split holds an unknown split id")
    if np.any((ep["ep_scene"] < 0) | (ep["ep_scene"] >= len(SCENE_NAMES))):
        problems.append("ep_scene holds an unknown scene id")
    if problems:
        raise DatasetCorruptError(f"{path}: " + "; ".join(problems))


# ----------------------------------------------------------------------------------------------
# Sampling
# ----------------------------------------------------------------------------------------------


def _eligible(dataset: Dataset, split: str, successful_only: bool) -> np.ndarray:
    eps = dataset.split_indices(split, successful_only=successful_only)
    if len(eps) == 0:
        what = "successful " if successful_only else ""
        raise ValueError(f"{dataset.path}: no {what}episodes in split {split!r}")
    return eps


def _gather_obs(dataset: Dataset, rows: np.ndarray) -> dict[str, np.ndarray]:
    # One sorted fancy-index read per field (np.unique keeps memmap reads forward and deduplicated).
    uniq, inv = np.unique(rows.reshape(-1), return_inverse=True)
    return {
        name: np.asarray(dataset.field(name)[uniq])[inv].reshape(*rows.shape, *shape)
        for name, shape in OBS_FIELDS.items()
    }


class _Sampler:
    """What the samplers share: a numpy generator that a training loop may restart per step."""

    _rng: np.random.Generator

    def reseed(self, *entropy: int) -> None:
        """Restarts the sampler's generator from `entropy` (e.g. (seed, step)), so a resumed run draws
        exactly the batches an uninterrupted one would."""
        self._rng = np.random.default_rng([int(e) for e in entropy])


class WindowSampler(_Sampler):
    """Batches of ``window`` frames of one episode each, in time order, for the value model.

    Each batch row picks an episode uniformly from ``split`` (successful episodes only by default), then
    ``window`` distinct frames t in 0..L uniformly without replacement, sorted ascending. An episode with
    fewer than ``window`` frames gives all its L + 1 frames and pads the rest with copies of its last frame
    marked ``valid=False``.

    ``sample()`` returns (B = batch_size, n = window):
      robot_obs, scene_obs, layout: float32 [B, n, d]
      frame: int32 [B, n], t of each frame in its episode (padding repeats the last valid t)
      valid: bool [B, n]
      episode, length, task, phrasing: int32 [B]
      actions: float32 [B, n, 7], a_t taken in frame t (zeros at t = L, which has none), and
      action_valid: bool [B, n] = valid & (t < L); these two only with ``with_actions=True``.
    With ``with_actions=False`` the actions file is never opened (see ``Dataset.opened_fields``).
    """

    def __init__(
        self,
        dataset: Dataset,
        split: str,
        window: int,
        *,
        batch_size: int,
        successful_only: bool = True,
        with_actions: bool = True,
        seed: int = 0,
    ):
        if window < 1 or batch_size < 1:
            raise ValueError(f"window and batch_size must be >= 1, got {window}, {batch_size}")
        self.dataset = dataset
        self.window = int(window)
        self.batch_size = int(batch_size)
        self.with_actions = with_actions
        self.episodes = _eligible(dataset, split, successful_only)
        self._rng = np.random.default_rng(seed)

    def sample(self) -> dict[str, np.ndarray]:
        ds, n, b = self.dataset, self.window, self.batch_size
        eps = self.episodes[self._rng.integers(len(self.episodes), size=b)]
        lengths = ds.lengths[eps].astype(np.int64)
        max_frames = int(lengths.max()) + 1
        # Random keys for t = 0..max_frames-1, +inf beyond each episode's end; the n smallest are a uniform
        # sample without replacement, and the infinite ones (short episodes) become padding.
        keys = self._rng.random((b, max(max_frames, n)))
        keys[np.arange(keys.shape[1])[None, :] > lengths[:, None]] = np.inf
        picked = (
            np.argpartition(keys, n - 1, axis=1)[:, :n] if n < keys.shape[1] else np.argsort(keys, axis=1)
        )
        picked = np.where(np.isfinite(np.take_along_axis(keys, picked, axis=1)), picked, keys.shape[1])
        frame = np.sort(picked, axis=1)  # valid frames ascending, then padding (marked keys.shape[1])
        valid = frame < keys.shape[1]
        frame = np.where(valid, frame, lengths[:, None])
        rows = ds.obs_offsets[eps][:, None] + frame
        out = _gather_obs(ds, rows)
        out.update(
            frame=frame.astype(np.int32),
            valid=valid,
            episode=eps.astype(np.int32),
            length=lengths.astype(np.int32),
            task=ds.task_ids[eps].astype(np.int32),
            phrasing=ds.phrasing_ids[eps].astype(np.int32),
        )
        if self.with_actions:
            action_valid = valid & (frame < lengths[:, None])
            act_rows = ds.act_offsets[eps][:, None] + np.minimum(frame, lengths[:, None] - 1)
            actions = np.asarray(ds.field(ACTION_FIELD)[act_rows.reshape(-1)]).reshape(b, n, -1)
            out.update(actions=np.where(action_valid[..., None], actions, 0.0).astype(STEP_DTYPE))
            out.update(action_valid=action_valid)
        return out

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        while True:
            yield self.sample()


class ChunkSampler(_Sampler):
    """Behaviour-cloning batches: the ``history`` frames up to step t and the action a_t taken at t.

    Steps (episode, t), t in 0..L-1, are drawn uniformly over all steps of ``split`` (so long episodes
    count more, as in standard BC). The observation window is frames t-H+1..t; where that reaches before
    the episode start it repeats frame 0, marked ``valid=False``.

    ``sample()`` returns (B = batch_size, H = history):
      robot_obs, scene_obs, layout: float32 [B, H, d]; frame: int32 [B, H]; valid: bool [B, H]
      action: float32 [B, 7], a_t at the window's last frame
      episode, length, task, phrasing: int32 [B]

    ``gripper_lookahead = k > 0`` labels the gripper with the first close command among a_t..a_{t+k}
    (the minimum, a close being -1): closing is anticipated by k steps, opening is not delayed. Why:
    the expert closes at one exact pose, so the frames just before it, nearly the same state, say
    "open", and a policy a few millimetres off never closes (seen on the CPU: 3 of 5 failed lifts).
    """

    def __init__(
        self,
        dataset: Dataset,
        split: str,
        history: int,
        *,
        batch_size: int,
        successful_only: bool = True,
        seed: int = 0,
        episodes: np.ndarray | None = None,
        gripper_lookahead: int = 0,
    ):
        if history < 1 or batch_size < 1:
            raise ValueError(f"history and batch_size must be >= 1, got {history}, {batch_size}")
        self.dataset = dataset
        self.history = int(history)
        self.batch_size = int(batch_size)
        if episodes is None:
            self.episodes = _eligible(dataset, split, successful_only)
        else:  # a chosen subset (e.g. `Dataset.first_per_task`)
            self.episodes = np.asarray(episodes, np.int64)
            if self.episodes.size == 0:
                raise ValueError(f"{dataset.path}: the chosen episode subset is empty")
        self._cum_steps = np.cumsum(dataset.lengths[self.episodes].astype(np.int64))
        self._rng = np.random.default_rng(seed)
        if gripper_lookahead < 0:
            raise ValueError(f"gripper_lookahead must be >= 0, got {gripper_lookahead}")
        self.gripper_lookahead = int(gripper_lookahead)

    def sample(self) -> dict[str, np.ndarray]:
        ds, h, b = self.dataset, self.history, self.batch_size
        step = self._rng.integers(self._cum_steps[-1], size=b)
        k = np.searchsorted(self._cum_steps, step, side="right")
        eps = self.episodes[k]
        t = step - (self._cum_steps[k] - ds.lengths[eps])
        raw = t[:, None] - np.arange(h - 1, -1, -1)[None, :]
        valid = raw >= 0
        frame = np.maximum(raw, 0)
        out = _gather_obs(ds, ds.obs_offsets[eps][:, None] + frame)
        actions = ds.field(ACTION_FIELD)
        action = np.array(actions[ds.act_offsets[eps] + t])
        if self.gripper_lookahead:
            last = ds.lengths[eps][:, None] - 1
            ahead = np.minimum(t[:, None] + np.arange(self.gripper_lookahead + 1), last)
            action[:, -1] = np.asarray(actions[ds.act_offsets[eps][:, None] + ahead, -1]).min(axis=1)
        out.update(
            frame=frame.astype(np.int32),
            valid=valid,
            action=action.astype(STEP_DTYPE),
            episode=eps.astype(np.int32),
            length=ds.lengths[eps].astype(np.int32),
            task=ds.task_ids[eps].astype(np.int32),
            phrasing=ds.phrasing_ids[eps].astype(np.int32),
        )
        return out

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        while True:
            yield self.sample()


def device_batches(
    sampler: WindowSampler | ChunkSampler, num_batches: int | None = None, *, prefetch: int = 2, device=None
) -> Iterator[Any]:
    """Yields ``sampler``'s batches already on ``device`` (or a sharding), ``prefetch`` batches ahead.

    ``jax.device_put`` is asynchronous, so keeping a few puts in flight overlaps the host-to-device copy
    of the next batches with the consumer's work; the numpy gather itself runs in this thread.
    """
    import jax

    queue: collections.deque = collections.deque()
    produced = 0

    def more() -> bool:
        return num_batches is None or produced < num_batches

    while True:
        while len(queue) < max(prefetch, 1) and more():
            queue.append(jax.device_put(sampler.sample(), device))
            produced += 1
        if not queue:
            return
        yield queue.popleft()
