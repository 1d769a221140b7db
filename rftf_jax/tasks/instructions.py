"""Language instructions for the 34 tasks: train and held-out eval phrasings, and their embeddings.

The phrasings live in ``data/instructions.json``. The flat table :data:`INSTRUCTIONS` numbers them:
tasks in ``TASK_NAMES`` order, and within a task its train phrasings, then its eval phrasings. A
phrasing id is a row of that table and of :func:`embedding_table`.

Eval phrasings are never used in training or fine-tuning (CALVIN's protocol); the two splits are
disjoint, and no text appears twice anywhere in the table.

Embeddings are precomputed with the pretrained sentence encoder all-MiniLM-L6-v2 (mean pooling over
tokens, then L2 normalisation) by ``scripts/build_instruction_embeddings.py`` and shipped in
``data/instruction_embeddings.npz`` together with the SHA-256 of the phrasings they were built from,
so this module needs neither torch nor the model at run time.
"""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from rftf_jax.tasks import symbolic

FORMAT_VERSION = 1
SPLITS: tuple[str, ...] = ("train", "eval")
MIN_PHRASINGS = {"train": 4, "eval": 2}

EMBEDDING_MODEL = "sentence-transformers/all-MiniLM-L6-v2"
EMBEDDING_DIM = 384

DATA_DIR = Path(__file__).resolve().parent / "data"
INSTRUCTIONS_PATH = DATA_DIR / "instructions.json"
EMBEDDINGS_PATH = DATA_DIR / "instruction_embeddings.npz"

REBUILD_HINT = (
    "Rebuild it with:  pip install -e '.[embed]'  &&  python scripts/build_instruction_embeddings.py"
)


class EmbeddingsOutOfDateError(RuntimeError):
    """The shipped embedding table does not match the phrasings in instructions.json."""


def _load_json(path: Path) -> dict[str, dict[str, tuple[str, ...]]]:
    with open(path, encoding="utf-8") as f:
        raw = json.load(f)
    if raw.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: format_version {raw.get('format_version')!r}, expected {FORMAT_VERSION}")
    tasks = raw["tasks"]
    if tuple(tasks) != symbolic.TASK_NAMES:
        raise ValueError(f"{path}: tasks must be exactly TASK_NAMES, in order")
    out: dict[str, dict[str, tuple[str, ...]]] = {}
    seen: dict[str, str] = {}
    for name, entry in tasks.items():
        if set(entry) != set(SPLITS):
            raise ValueError(f"{path}: {name} must have exactly the splits {SPLITS}")
        out[name] = {}
        for split in SPLITS:
            texts = tuple(entry[split])
            if len(texts) < MIN_PHRASINGS[split]:
                raise ValueError(f"{path}: {name} has {len(texts)} {split} phrasings")
            for text in texts:
                if not isinstance(text, str) or not text.strip() or text != text.strip():
                    raise ValueError(f"{path}: {name}/{split}: bad phrasing {text!r}")
                if text in seen:
                    raise ValueError(f"{path}: {text!r} appears twice ({seen[text]}, {name})")
                seen[text] = name
            out[name][split] = texts
    return out


_PHRASINGS = _load_json(INSTRUCTIONS_PATH)

# (task_id, split, text) for every phrasing; the position is the phrasing id.
INSTRUCTIONS: tuple[tuple[int, str, str], ...] = tuple(
    (tid, split, text)
    for tid, name in enumerate(symbolic.TASK_NAMES)
    for split in SPLITS
    for text in _PHRASINGS[name][split]
)
NUM_PHRASINGS = len(INSTRUCTIONS)


def train_phrasings(task: str | int) -> tuple[str, ...]:
    return _PHRASINGS[symbolic.TASK_NAMES[symbolic.task_id(task)]]["train"]


def eval_phrasings(task: str | int) -> tuple[str, ...]:
    return _PHRASINGS[symbolic.TASK_NAMES[symbolic.task_id(task)]]["eval"]


def phrasings(task: str | int, split: str) -> tuple[str, ...]:
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    return _PHRASINGS[symbolic.TASK_NAMES[symbolic.task_id(task)]][split]


@functools.lru_cache(maxsize=len(SPLITS))
def phrasing_index(split: str) -> tuple[np.ndarray, np.ndarray]:
    """Phrasing ids of one split per task, for jitted look-ups.

    Returns:
      ids: int32 [34, max_k], row t holds task t's phrasing ids of ``split`` first, then -1 padding.
      counts: int32 [34], how many entries of each row are real.
    """
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    per_task: list[list[int]] = [[] for _ in range(symbolic.NUM_TASKS)]
    for pid, (tid, s, _) in enumerate(INSTRUCTIONS):
        if s == split:
            per_task[tid].append(pid)
    max_k = max(len(row) for row in per_task)
    ids = np.full((symbolic.NUM_TASKS, max_k), -1, dtype=np.int32)
    for tid, row in enumerate(per_task):
        ids[tid, : len(row)] = row
    counts = np.array([len(row) for row in per_task], dtype=np.int32)
    ids.setflags(write=False)
    counts.setflags(write=False)
    return ids, counts


def sample_phrasing_ids(key: jax.Array, task_ids: jax.Array, ids: jax.Array, counts: jax.Array) -> jax.Array:
    """Uniformly random phrasing id for each task id (pure, jit- and vmap-able).

    Args:
      key: PRNG key.
      task_ids: int [...] task ids.
      ids, counts: one split's :func:`phrasing_index`.

    Returns:
      int32 [...] phrasing ids, rows of INSTRUCTIONS / embedding_table().
    """
    task_ids = jnp.asarray(task_ids)
    counts = jnp.asarray(counts)[task_ids]
    slot = jax.random.randint(key, task_ids.shape, 0, counts)
    return jnp.asarray(ids)[task_ids, slot].astype(jnp.int32)


def phrasings_sha256() -> str:
    """SHA-256 (hex) of the flat phrasing table, the key that ties embeddings to phrasings."""
    rows = [[symbolic.TASK_NAMES[tid], split, text] for tid, split, text in INSTRUCTIONS]
    blob = json.dumps(rows, ensure_ascii=False, separators=(",", ":")).encode("utf-8")
    return hashlib.sha256(blob).hexdigest()


@functools.lru_cache(maxsize=1)
def embedding_table() -> np.ndarray:
    """float32 [NUM_PHRASINGS, 384] unit-norm sentence embeddings, row i = INSTRUCTIONS[i].

    Raises EmbeddingsOutOfDateError when the shipped file was built from other phrasings.
    """
    if not EMBEDDINGS_PATH.exists():
        raise EmbeddingsOutOfDateError(f"{EMBEDDINGS_PATH} is missing. {REBUILD_HINT}")
    with np.load(EMBEDDINGS_PATH, allow_pickle=False) as data:
        stored_hash = str(data["phrasings_sha256"])
        table = data["embeddings"].astype(np.float32)
    expected = phrasings_sha256()
    if stored_hash != expected:
        raise EmbeddingsOutOfDateError(
            f"{EMBEDDINGS_PATH} was built from other phrasings (sha256 {stored_hash[:12]}..., "
            f"instructions.json now gives {expected[:12]}...). {REBUILD_HINT}"
        )
    if table.shape != (NUM_PHRASINGS, EMBEDDING_DIM):
        raise EmbeddingsOutOfDateError(
            f"{EMBEDDINGS_PATH} holds shape {table.shape}, expected "
            f"({NUM_PHRASINGS}, {EMBEDDING_DIM}). {REBUILD_HINT}"
        )
    table.setflags(write=False)
    return table
