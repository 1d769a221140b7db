"""Checkpoints: Orbax behind one small interface.

    save(directory, step, state, config)         # <directory>/<step>/ and <directory>/config.json
    latest_step(directory) -> int | None
    restore(directory, target_state, step=None, config=None) -> state
    check_config(directory, config)               # ValueError naming the keys that differ
    append_log(path, row); trim_log(path, key, last)   # a run's JSON-lines log, kept in step with it

``state`` is any pytree of arrays, by convention a named `TrainState` (style.md: never a positional
tuple); ``target_state`` gives the structure, dtypes and shardings to restore into (a freshly
initialised state, or ``jax.eval_shape`` of one). Typed PRNG keys (``jax.random.key``) are saved
as their key data and re-wrapped on restore; raw ``uint32[2]`` keys are plain arrays.

Atomicity: Orbax's CheckpointManager writes step ``s`` into ``<directory>/s.orbax-checkpoint-tmp-<t>/``
and renames it to ``<directory>/s/`` only once everything is written, so a crash mid-write leaves
a tmp folder that `latest_step` and `restore` ignore (tests/test_checkpoint.py makes the final rename
fail and checks). Leftover tmp folders are removed at the next `save`. Saving is synchronous
(``enable_async_checkpointing=False``): when `save` returns, the checkpoint is committed.

The run's config is written once, beside the steps, as ``<directory>/config.json`` (atomically:
temp file + ``os.replace``). A later `save` or `restore` given a config checks it against that
file, so a resumed run cannot silently continue under another config. Configs are dicts or
dataclasses of JSON-able values, compared after a JSON round trip (tuples compare as lists).

Single host only (what this project needs now); multi-host would need Orbax's
multiprocessing options.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp
from flax import struct

CONFIG_FILE = "config.json"
DEFAULT_KEEP = 3


@struct.dataclass
class TrainState:
    """What a checkpoint holds (an example; any named pytree of arrays works).

    Attributes:
      params: model parameters (nested dict).
      opt_state: optax state of the optimiser that updates params.
      step: int32 [] optimiser steps taken.
      key: PRNG key (raw uint32 [2] or typed).
    """

    params: Any
    opt_state: Any
    step: jax.Array
    key: jax.Array


def _manager(directory: Path, keep: int | None = DEFAULT_KEEP, create: bool = False) -> ocp.CheckpointManager:
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep,
        create=create,
        enable_async_checkpointing=False,
        cleanup_tmp_directories=True,
    )
    return ocp.CheckpointManager(directory, options=options)


def config_fields(config: Any) -> dict[str, Any]:
    """A config dataclass's fields as a dict (one level, values as they are), leaving out each field
    added after runs were saved (field metadata ``new_field``) while it holds its default: the
    configs and stamps of those runs still match."""
    return {
        f.name: getattr(config, f.name)
        for f in dataclasses.fields(config)
        if not (f.metadata.get("new_field") and getattr(config, f.name) == f.default)
    }


def _normalise(config: Any) -> dict:
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        config = dataclasses.asdict(config)
    if not isinstance(config, dict):
        raise TypeError(f"config must be a dict or a dataclass, got {type(config).__name__}")
    return json.loads(json.dumps(config))


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out if out or not prefix else {prefix[:-1]: {}}
    return {prefix[:-1]: tree}


def _write_text_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _write_json_atomic(path: Path, data: dict) -> None:
    _write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def write_json(path: str | os.PathLike, obj) -> None:
    """Writes `obj` as JSON to `path` atomically (a temp file beside it, fsync, rename), creating
    the parent folders: a reader never sees half a file, and a run cut short keeps the last one.
    Values JSON does not know are written as `str(value)`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _write_text_atomic(path, json.dumps(obj, indent=2, default=str) + "\n")


def run_log(out_dir: str | os.PathLike, kind: str = "metrics") -> Path:
    """A run's JSON-lines log beside its checkpoint directory: `<out_dir>.<kind>.jsonl`."""
    out_dir = Path(out_dir)
    return out_dir.parent / f"{out_dir.name}.{kind}.jsonl"


def read_log(path: str | os.PathLike) -> list[dict]:
    """The rows of a JSON-lines log (`run_log`, a sweep's sweep.jsonl); [] when it does not exist."""
    path = Path(path)
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]


def append_log(path: str | os.PathLike, row: dict) -> None:
    """Appends one JSON row to a run's log (`<run>.metrics.jsonl` and the like)."""
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(row) + "\n")


def trim_log(path: str | os.PathLike, key: str, last: int) -> None:
    """Drops the rows of a JSON-lines log whose `key` is above `last`, atomically.

    A run killed after logging a step but before checkpointing it resumes from the earlier
    checkpoint and logs those steps again; trimming the log to the restored step at start keeps
    one row per step (0 for a fresh run: rows of an earlier, lost attempt go)."""
    path = Path(path)
    if not path.exists():
        return
    lines = path.read_text(encoding="utf-8").splitlines()
    keep = [ln for ln in lines if ln.strip() and json.loads(ln).get(key, 0) <= last]
    if len(keep) < len(lines):
        _write_text_atomic(path, "".join(ln + "\n" for ln in keep))


def _is_typed_key(x: Any) -> bool:
    return isinstance(x, jax.Array | jax.ShapeDtypeStruct) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _savable(tree: Any) -> Any:
    """Typed PRNG keys -> their uint32 key data (Orbax stores plain arrays)."""
    return jax.tree.map(lambda x: jax.random.key_data(x) if _is_typed_key(x) else x, tree)


def _abstract_savable(tree: Any) -> Any:
    return jax.tree.map(
        lambda x: jax.eval_shape(jax.random.key_data, x) if _is_typed_key(x) else x,
        tree,
    )


def load_config(directory: str | os.PathLike) -> dict:
    """The config saved beside the checkpoints (FileNotFoundError when there is none)."""
    path = Path(directory).absolute() / CONFIG_FILE
    if not path.exists():
        raise FileNotFoundError(f"no {CONFIG_FILE} in checkpoint directory {path.parent}")
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def check_config(directory: str | os.PathLike, config: Any) -> None:
    """Raise ValueError, listing the differing (dotted) keys, when config differs from the saved one."""
    saved = _flatten(load_config(directory))
    given = _flatten(_normalise(config))
    diffs = []
    for k in sorted(set(saved) | set(given)):
        if k not in given:
            diffs.append(f"{k}: saved {saved[k]!r}, missing from the given config")
        elif k not in saved:
            diffs.append(f"{k}: not in the saved config, given {given[k]!r}")
        elif saved[k] != given[k]:
            diffs.append(f"{k}: saved {saved[k]!r}, given {given[k]!r}")
    if diffs:
        raise ValueError(
            f"config differs from the one saved in {Path(directory).absolute()}: "
            f"{len(diffs)} key(s) differ:\n  " + "\n  ".join(diffs)
        )


def save(
    directory: str | os.PathLike, step: int, state: Any, config: Any, keep: int | None = DEFAULT_KEEP
) -> Path:
    """Write `state` as checkpoint `step` (committed when this returns) and keep the last `keep`.

    Args:
      directory: the run's checkpoint folder (created if missing).
      step: checkpoint number; must exceed every step already saved there.
      state: pytree of arrays (a `TrainState`).
      config: the run's config (dict or dataclass); written to config.json on the first save,
        checked against it (ValueError) on later ones.
      keep: how many most recent checkpoints to keep (None keeps all).

    Returns:
      the step's folder.
    """
    directory = Path(directory).absolute()
    directory.mkdir(parents=True, exist_ok=True)
    if (directory / CONFIG_FILE).exists():
        check_config(directory, config)
    else:
        _write_json_atomic(directory / CONFIG_FILE, _normalise(config))
    step = int(step)
    with _manager(directory, keep, create=True) as mngr:
        latest = mngr.latest_step()
        if latest is not None and step <= latest:
            raise ValueError(f"step {step} <= latest saved step {latest} in {directory}")
        saved = mngr.save(step, args=ocp.args.StandardSave(_savable(state)), force=True)
        mngr.wait_until_finished()
    if not saved:
        raise RuntimeError(f"Orbax declined to save step {step} in {directory}")
    return directory / str(step)


def all_steps(directory: str | os.PathLike) -> list[int]:
    """Committed checkpoint steps in increasing order ([] when the folder is missing)."""
    directory = Path(directory).absolute()
    if not directory.is_dir():
        return []
    with _manager(directory, keep=None) as mngr:
        return sorted(mngr.all_steps())


def latest_step(directory: str | os.PathLike) -> int | None:
    """The newest committed step, or None (no folder, or no finished checkpoint in it)."""
    steps = all_steps(directory)
    return steps[-1] if steps else None


def restore(
    directory: str | os.PathLike, target_state: Any, step: int | None = None, config: Any = None
) -> Any:
    """Read checkpoint `step` (default: the latest) into the structure of `target_state`.

    Args:
      directory: the run's checkpoint folder.
      target_state: a pytree like the saved one (concrete arrays or ShapeDtypeStructs); gives
        the tree structure, dtypes and shardings of the result.
      step: which checkpoint; None for the latest.
      config: if given, checked against the saved config.json first (ValueError on mismatch).

    Returns:
      the restored state, same tree structure as target_state.

    Raises:
      FileNotFoundError: no such folder, no committed checkpoint in it, or no such step.
      ValueError: config differs from the saved one.
    """
    directory = Path(directory).absolute()
    if not directory.is_dir():
        raise FileNotFoundError(f"checkpoint directory {directory} does not exist")
    if config is not None:
        check_config(directory, config)
    steps = all_steps(directory)
    if not steps:
        raise FileNotFoundError(f"no finished checkpoint in {directory}")
    if step is None:
        step = steps[-1]
    elif int(step) not in steps:
        raise FileNotFoundError(f"no checkpoint for step {step} in {directory}; saved steps: {steps}")
    target = _abstract_savable(target_state)
    with _manager(directory, keep=None) as mngr:
        restored = mngr.restore(int(step), args=ocp.args.StandardRestore(target))
    return jax.tree.map(lambda t, r: _rewrap(t, r) if _is_typed_key(t) else r, target_state, restored)


def _rewrap(target: Any, data: jax.Array) -> jax.Array:
    impl = jax.random.key_impl(target) if isinstance(target, jax.Array) else target.dtype._impl
    return jax.random.wrap_key_data(data, impl=impl)
