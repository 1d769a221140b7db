"""Instruction phrasings (train vs held-out eval), index arrays, and the shipped embedding table."""

import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from rftf_jax.tasks import instructions as I
from rftf_jax.tasks import symbolic as S


def test_every_task_has_enough_phrasings_and_splits_are_disjoint():
    all_texts = []
    for name in S.TASK_NAMES:
        train, ev = I.train_phrasings(name), I.eval_phrasings(name)
        assert len(train) >= 4 and len(ev) >= 2
        assert not set(train) & set(ev)
        all_texts += [*train, *ev]
    assert len(all_texts) == len(set(all_texts)) == I.NUM_PHRASINGS
    train_all = {t for _, s, t in I.INSTRUCTIONS if s == "train"}
    eval_all = {t for _, s, t in I.INSTRUCTIONS if s == "eval"}
    assert not train_all & eval_all
    assert I.train_phrasings(S.task_id("open_drawer"))[:2] == (
        "open the drawer",
        "pull the handle to open the drawer",
    )


def test_flat_table_order():
    expected = [
        (tid, split, text)
        for tid, name in enumerate(S.TASK_NAMES)
        for split in I.SPLITS
        for text in I.phrasings(name, split)
    ]
    assert list(I.INSTRUCTIONS) == expected


@pytest.mark.parametrize("split", I.SPLITS)
def test_phrasing_index(split):
    ids, counts = I.phrasing_index(split)
    assert ids.shape[0] == counts.shape[0] == 34 and ids.dtype == counts.dtype == np.int32
    for tid in range(34):
        row = ids[tid, : counts[tid]]
        assert [I.INSTRUCTIONS[p][2] for p in row] == list(I.phrasings(tid, split))
        assert all(I.INSTRUCTIONS[p][:2] == (tid, split) for p in row)
        assert (ids[tid, counts[tid] :] == -1).all()


@pytest.mark.parametrize("split", I.SPLITS)
def test_sample_phrasing_ids(split):
    ids, counts = I.phrasing_index(split)
    task_ids = np.tile(np.arange(34, dtype=np.int32), 300)
    picked = np.asarray(jax.jit(I.sample_phrasing_ids)(jax.random.key(1), task_ids, ids, counts))
    assert picked.shape == task_ids.shape and picked.dtype == np.int32
    for tid, pid in zip(task_ids.tolist(), picked.tolist(), strict=True):
        assert I.INSTRUCTIONS[pid][:2] == (tid, split)
    # Every phrasing of the split gets picked.
    assert set(picked.tolist()) == {p for p, (_, s, _) in enumerate(I.INSTRUCTIONS) if s == split}


def test_embedding_table_in_step_and_unit_norm():
    table = I.embedding_table()
    assert table.shape == (I.NUM_PHRASINGS, 384) and table.dtype == np.float32
    assert np.allclose(np.linalg.norm(table, axis=1), 1.0, atol=1e-5)
    with np.load(I.EMBEDDINGS_PATH, allow_pickle=False) as data:
        assert str(data["phrasings_sha256"]) == I.phrasings_sha256()
        assert data["texts"].tolist() == [t for _, _, t in I.INSTRUCTIONS]
        assert str(data["model"]) == I.EMBEDDING_MODEL
    assert I.EMBEDDINGS_PATH.stat().st_size < 1_000_000


def test_same_task_phrasings_are_closer():
    table = I.embedding_table()
    tid = np.array([t for t, _, _ in I.INSTRUCTIONS])
    sim = table @ table.T
    same = (tid[:, None] == tid[None, :]) & ~np.eye(len(tid), dtype=bool)
    assert sim[same].mean() > sim[tid[:, None] != tid[None, :]].mean() + 0.1
    for t in range(34):
        inside, outside = tid == t, tid != t
        block = sim[np.ix_(inside, inside)]
        within = block[~np.eye(inside.sum(), dtype=bool)].mean()
        assert within > sim[np.ix_(inside, outside)].mean(), S.TASK_NAMES[t]


def test_out_of_step_embeddings_raise(tmp_path, monkeypatch):
    stale = tmp_path / "instruction_embeddings.npz"
    shutil.copy(I.EMBEDDINGS_PATH, stale)
    with np.load(stale) as data:
        fields = dict(data)
    fields["phrasings_sha256"] = np.array("0" * 64)
    np.savez(stale, **fields)
    monkeypatch.setattr(I, "EMBEDDINGS_PATH", stale)
    I.embedding_table.cache_clear()
    try:
        with pytest.raises(I.EmbeddingsOutOfDateError, match="build_instruction_embeddings"):
            I.embedding_table()
        monkeypatch.setattr(I, "EMBEDDINGS_PATH", tmp_path / "missing.npz")
        with pytest.raises(I.EmbeddingsOutOfDateError, match="missing"):
            I.embedding_table()
    finally:
        I.embedding_table.cache_clear()


def test_hash_depends_on_task_and_split(monkeypatch):
    base = I.phrasings_sha256()
    rows = list(I.INSTRUCTIONS)
    tid, split, text = rows[0]
    rows[0] = (tid, "eval", text)
    monkeypatch.setattr(I, "INSTRUCTIONS", tuple(rows))
    assert I.phrasings_sha256() != base


def test_no_torch_at_runtime():
    code = (
        "import sys; from rftf_jax.tasks import instructions, chains, symbolic;"
        "instructions.embedding_table();"
        "assert 'torch' not in sys.modules and 'sentence_transformers' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_docs_list_every_phrasing():
    doc = (Path(__file__).resolve().parents[1] / "docs" / "tasks.md").read_text()
    for name in S.TASK_NAMES:
        assert f"**{name}**" in doc
        for text in (*I.train_phrasings(name), *I.eval_phrasings(name)):
            assert f'"{text}"' in doc, text
