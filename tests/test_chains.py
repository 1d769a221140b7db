# The legacy global NumPy generator is what CALVIN uses and what these tests compare against.
# ruff: noqa: NPY002
"""CALVIN's 1000 evaluation chains: exact reproduction, validity, determinism, RNG hygiene.

Generating the 1000 chains takes ~10 s (CALVIN's rejection loop draws ~7e6 candidate chains), so
the module fixture starts the cross-process run first and generates in this process meanwhile. Both
run the generator itself; `eval_sequences()` reads the shipped file, which the tests compare with it.
"""

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rftf_jax.tasks import chains, symbolic

REPO = Path(__file__).resolve().parents[1]

# SHA-256 of json.dumps(eval_sequences(1000)), states with keys in STATE_KEYS order.
GOLDEN_SHA256 = "840cb992c69ce9b6d59f6020966b6300c15233f8e0b9667b6486c1962424d308"

_CHILD = (
    "import hashlib, json;"
    "from rftf_jax.tasks import chains;"
    "print(hashlib.sha256(json.dumps(chains.eval_sequences(1000, generate=True)).encode()).hexdigest())"
)


def _sha(pairs) -> str:
    return hashlib.sha256(json.dumps(pairs).encode()).hexdigest()


@pytest.fixture(scope="module")
def generated():
    env = {**os.environ, "PYTHONHASHSEED": "4242", "PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu"}
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        pairs = chains.eval_sequences(1000, generate=True)
        out, err = child.communicate(timeout=600)
    finally:
        child.kill()
    assert child.returncode == 0, err
    return pairs, out.strip().splitlines()[-1]


def test_first_chain(generated):
    pairs, _ = generated
    state, tasks = pairs[0]
    assert state == {
        "led": 1,
        "lightbulb": 1,
        "slider": "left",
        "drawer": "open",
        "red_block": "slider_left",
        "blue_block": "table",
        "pink_block": "slider_right",
        "grasped": 0,
    }
    assert tasks == (
        "rotate_blue_block_right",
        "move_slider_right",
        "lift_red_block_slider",
        "place_in_slider",
        "turn_off_lightbulb",
    )


def test_count_and_per_state_counts(generated):
    pairs, _ = generated
    assert len(pairs) == 1000
    initial = [tuple(s.values()) for s in symbolic.initial_states()]
    per_state = np.bincount([initial.index(tuple(s.values())) for s, _ in pairs], minlength=192)
    assert per_state[:40].tolist() == [6] * 40 and per_state[40:].tolist() == [5] * 152


def test_every_chain_is_valid_step_by_step(generated):
    pairs, _ = generated
    for state, tasks in pairs:
        assert len(tasks) == 5 and len(set(tasks)) == 5
        categories = [symbolic.TASK_CATEGORY[symbolic.task_id(t)] for t in tasks]
        assert len(set(categories)) == 5
        for task in tasks:
            assert len(symbolic.applicable_alternatives(state, task)) == 1
            state = symbolic.apply_task(state, task)
        assert chains.check_chain(pairs[0][0], pairs[0][1])


def test_golden_hash_and_identical_across_processes(generated):
    pairs, child_sha = generated
    assert _sha(pairs) == GOLDEN_SHA256
    assert child_sha == GOLDEN_SHA256


def test_identical_across_calls_and_cache_is_safe(generated):
    pairs, _ = generated
    again = chains.eval_sequences()  # the shipped file
    assert again == pairs, "data/eval_sequences_1000.npz is stale: python scripts/write_eval_sequences.py"
    again[0][0]["led"] = 0  # callers get copies
    assert chains.eval_sequences()[0][0]["led"] == 1


def test_arrays_match(generated):
    pairs, _ = generated
    codes, task_ids = chains.eval_sequences_arrays()
    assert codes.shape == (1000, 8) and task_ids.shape == (1000, 5)
    assert codes.dtype == np.int32 and task_ids.dtype == np.int32
    for row, (state, tasks) in enumerate(pairs[:50]):
        assert symbolic.decode_state(codes[row]) == state
        assert tuple(symbolic.TASK_NAMES[t] for t in task_ids[row]) == tasks
    with pytest.raises(ValueError):
        codes[0, 0] = 0  # read-only


def test_shipped_file_ignored_when_it_does_not_match(tmp_path):
    assert chains._load_shipped(tmp_path / "missing.npz") is None
    with np.load(chains.SHIPPED_PATH) as f:
        fields = dict(f)
    assert chains._load_shipped(chains.SHIPPED_PATH) is not None
    renamed = {**fields, "task_names": fields["task_names"][::-1]}
    np.savez(tmp_path / "renamed.npz", **renamed)
    assert chains._load_shipped(tmp_path / "renamed.npz") is None
    np.savez(tmp_path / "keys.npz", **{**fields, "state_keys": fields["state_keys"][:-1]})
    assert chains._load_shipped(tmp_path / "keys.npz") is None


def test_numpy_global_rng_not_disturbed():
    np.random.seed(1234)
    state = np.random.get_state()
    expected = np.random.random_sample(3)
    np.random.set_state(state)
    chains.eval_sequences(37)  # a count not cached yet: runs the generator
    assert (np.random.random_sample(3) == expected).all()


def _calvin_literal_chains(state, count, seed):
    """CALVIN's per-state loop as it is written: global seed, np.random.choice of task names."""
    saved = np.random.get_state()
    try:
        np.random.seed(seed)
        out = []
        while len(out) < count:
            seq = np.random.choice(list(symbolic.TASK_NAMES), size=5, replace=False)
            if chains.check_chain(state, seq.tolist()):
                out.append(tuple(seq.tolist()))
        return out
    finally:
        np.random.set_state(saved)


@pytest.mark.parametrize("i", [0, 1, 101, 191])
def test_fast_loop_equals_calvin_literal_loop(i):
    state = symbolic.initial_states()[i]
    next_state = symbolic.transition_table().tolist()
    assert chains._chains_for_state(i, 3, i, next_state) == _calvin_literal_chains(state, 3, i)


def test_shuffle_equals_global_shuffle():
    items = [(i, str(i)) for i in range(1000)]
    ours = list(items)
    np.random.RandomState(0).shuffle(ours)
    saved = np.random.get_state()
    try:
        np.random.seed(0)
        theirs = list(items)
        np.random.shuffle(theirs)
    finally:
        np.random.set_state(saved)
    assert ours == theirs


def test_small_num():
    pairs = chains.eval_sequences(10)
    assert len(pairs) == 10
    # CALVIN's counts for num < 192 give one chain to each of the first num states only.
    assert {tuple(s.values()) for s, _ in pairs} == {
        tuple(s.values()) for s in symbolic.initial_states()[:10]
    }
    assert chains.eval_sequences(0) == ()
