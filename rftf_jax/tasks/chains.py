"""CALVIN's long-horizon evaluation chains: 1000 (initial state, 5 tasks) pairs.

Reproduces ``get_sequences`` of CALVIN (``calvin_agent/evaluation/multistep_sequences.py``) so the
same chains come out in the same order:

1. the 192 initial states of :func:`rftf_jax.tasks.symbolic.initial_states`, in product order;
2. chain counts per state: the lengths of ``np.array_split(range(num), 192)``;
3. for state ``i``, a legacy NumPy generator seeded ``i`` draws
   ``choice(TASK_NAMES, size=5, replace=False)`` until ``count`` draws are *valid*: stepping
   through the draw from the state, every task has exactly one applicable alternative, and no two
   tasks share a category;
4. the chains are concatenated in state order, paired with their states, and shuffled in place by a
   legacy generator seeded 0.

CALVIN runs step 3 in a ``ProcessPoolExecutor`` (each worker reseeds the global generator with
``i``) inside ``temp_seed(0)``, so the shuffle in the parent process sees a freshly seeded-0
generator. Here each step uses its own ``np.random.RandomState(seed)``, whose stream is the one the
global generator gives after ``np.random.seed(seed)``; NumPy's global generator is never touched.

The rejection loop draws ~7e6 candidate chains (about 9 s of host Python, paid by every evaluation
process before its first step), so CALVIN's 1000 chains also ship as ``data/eval_sequences_1000.npz``,
written by ``python scripts/write_eval_sequences.py`` from :func:`generate_eval_sequences`. The file is used
only while its state keys and task names match :mod:`rftf_jax.tasks.symbolic`'s; tests/test_chains.py
regenerates the chains and checks the file against them and CALVIN's golden hash.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from rftf_jax.tasks import symbolic

CHAIN_LENGTH = 5
NUM_EVAL_SEQUENCES = 1000
SHIPPED_PATH = Path(__file__).resolve().parent / "data" / f"eval_sequences_{NUM_EVAL_SEQUENCES}.npz"


def check_chain(state: dict, tasks: tuple[str, ...] | list[str]) -> bool:
    """CALVIN's validity test for a chain from ``state`` (see the module docstring, step 3)."""
    for task in tasks:
        matches = symbolic.applicable_alternatives(state, task)
        if len(matches) != 1:
            return False
        state = symbolic.alternatives(task)[matches[0]].apply(state)
    categories = [symbolic.TASK_CATEGORY[symbolic.task_id(t)] for t in tasks]
    return len(categories) == len(set(categories))


def _chains_for_state(
    start: int, count: int, seed: int, next_state: list[list[int]]
) -> list[tuple[str, ...]]:
    """CALVIN's per-state loop: draws 5 distinct tasks until ``count`` valid chains are found.

    CALVIN draws ``np.random.choice(TASKS, size=5, replace=False)``. In the legacy generator (whose
    streams NumPy keeps frozen) that is ``TASKS[permutation(34)[:5]]``, and ``permutation`` is a
    ``shuffle`` of ``arange(34)``; shuffling a list consumes the same draws. The direct shuffle is
    about 5x cheaper, which matters at ~7e6 draws (tests/test_chains.py checks the equivalence).

    ``start`` is the state's row in symbolic.transition_table(), given as nested lists
    (``next_state``) since it is looked up once per drawn task.
    """
    rng = np.random.RandomState(seed)
    category = symbolic.TASK_CATEGORY
    identity = list(range(symbolic.NUM_TASKS))
    chains = []
    while len(chains) < count:
        order = identity.copy()
        rng.shuffle(order)
        draw = order[:CHAIN_LENGTH]
        s = start
        for task in draw:
            s = next_state[s][task]
            if s < 0:
                break
        else:
            if len({category[t] for t in draw}) == CHAIN_LENGTH:
                chains.append(tuple(symbolic.TASK_NAMES[t] for t in draw))
    return chains


def generate_eval_sequences(num: int) -> tuple[tuple[tuple, tuple[str, ...]], ...]:
    """CALVIN's generator itself (module docstring, steps 1-4), never the shipped file: ``num``
    (state values in STATE_KEYS order, task names) pairs."""
    if num < 0:
        raise ValueError(f"num must be >= 0, got {num}")
    states = symbolic.initial_states()
    counts = [len(part) for part in np.array_split(np.arange(num), len(states))]
    # The 192 initial states are the first rows of the transition table, in the same order.
    next_state = symbolic.transition_table().tolist()
    pairs: list[tuple[tuple, tuple[str, ...]]] = []
    for i, (state, count) in enumerate(zip(states, counts, strict=True)):
        frozen_state = tuple(state[k] for k in symbolic.STATE_KEYS)
        chains = _chains_for_state(i, count, i, next_state)
        if not all(check_chain(state, chain) for chain in chains):  # cross-check the fast path
            raise RuntimeError(f"fast chain check disagrees with check_chain for state {i}")
        pairs.extend((frozen_state, chain) for chain in chains)
    np.random.RandomState(0).shuffle(pairs)
    return tuple(pairs)


def _load_shipped(path: Path = SHIPPED_PATH) -> tuple[tuple[tuple, tuple[str, ...]], ...] | None:
    """The shipped chains as :func:`generate_eval_sequences` gives them, or None where the file is
    missing or was written for other state keys or task names."""
    if not path.exists():
        return None
    with np.load(path) as f:
        if list(f["state_keys"]) != list(symbolic.STATE_KEYS) or list(f["task_names"]) != list(
            symbolic.TASK_NAMES
        ):
            return None
        codes, task_ids = f["codes"], f["task_ids"]
    return tuple(
        (
            tuple(symbolic.decode_state(c)[k] for k in symbolic.STATE_KEYS),
            tuple(symbolic.TASK_NAMES[t] for t in tasks),
        )
        for c, tasks in zip(codes, task_ids.tolist(), strict=True)
    )


def write_shipped(path: Path = SHIPPED_PATH) -> Path:
    """Regenerates CALVIN's 1000 chains and writes them to ``path`` (the shipped file by default)."""
    pairs = generate_eval_sequences(NUM_EVAL_SEQUENCES)
    codes = np.stack(
        [symbolic.encode_state(dict(zip(symbolic.STATE_KEYS, v, strict=True))) for v, _ in pairs]
    )
    task_ids = np.array([[symbolic.task_id(t) for t in chain] for _, chain in pairs], np.int32)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(
        tmp,
        codes=codes,
        task_ids=task_ids,
        state_keys=np.array(symbolic.STATE_KEYS),
        task_names=np.array(symbolic.TASK_NAMES),
    )
    tmp.replace(path)
    return path


@functools.lru_cache(maxsize=8)
def _eval_sequences_frozen(num: int, generate: bool = False) -> tuple[tuple[tuple, tuple[str, ...]], ...]:
    shipped = _load_shipped() if num == NUM_EVAL_SEQUENCES and not generate else None
    return shipped if shipped is not None else generate_eval_sequences(num)


def eval_sequences(
    num: int = NUM_EVAL_SEQUENCES, generate: bool = False
) -> tuple[tuple[dict, tuple[str, ...]], ...]:
    """CALVIN's ``num`` evaluation (initial state, task chain) pairs, in CALVIN's order.

    The result is computed once per ``num`` and cached (for 1000, read from the shipped file unless
    ``generate``, which runs CALVIN's generator regardless); each call returns a fresh tuple whose
    state dicts are new copies, so callers may modify them without touching the cache. CALVIN's
    chains for ``num != 1000`` are not a prefix of the 1000 (the per-state counts and the shuffle
    differ), and for ``num < 192`` only the first ``num`` initial states get a chain.
    """
    return tuple(
        (dict(zip(symbolic.STATE_KEYS, values, strict=True)), chain)
        for values, chain in _eval_sequences_frozen(num, generate)
    )


@functools.lru_cache(maxsize=8)
def eval_sequences_arrays(num: int = NUM_EVAL_SEQUENCES) -> tuple[np.ndarray, np.ndarray]:
    """The chains as arrays: state codes int32 [num, 8] and task ids int32 [num, 5] (read-only)."""
    pairs = eval_sequences(num)
    codes = np.zeros((len(pairs), symbolic.NUM_STATE_KEYS), dtype=np.int32)
    task_ids = np.zeros((len(pairs), CHAIN_LENGTH), dtype=np.int32)
    for row, (state, chain) in enumerate(pairs):
        codes[row] = symbolic.encode_state(state)
        task_ids[row] = [symbolic.task_id(t) for t in chain]
    codes.setflags(write=False)
    task_ids.setflags(write=False)
    return codes, task_ids
