"""The symbolic CALVIN state and the 34 tasks as condition -> effect alternatives.

This is the logic CALVIN uses to chain tasks (``calvin_agent/evaluation/multistep_sequences.py``),
rewritten from the table in ``shared/design/calvin_facts.md``. It says nothing about physics:
whether a task *succeeded* in the simulator is decided by the success rules in
``rftf_jax.tasks.rules``.

A state is a plain ``dict`` with the eight keys of :data:`STATE_KEYS`. Each task has one or more
alternatives; an alternative's conditions map a key to the tuple of values it accepts (CALVIN's
``a|b``), and its effects overwrite keys. A task *applies* in a state when exactly one of its
alternatives' conditions hold: that is the test CALVIN's chain generator makes at every step
(``len(valid_task(...)) == 1``). Where two alternatives hold at once (only possible in states that
are not physically consistent, e.g. two blocks grasped) the task counts as not applicable.

For jitted code the state is an int32 vector of value codes (:func:`encode_state`); the codes follow
CALVIN's own value order (``slider``: right, left; ``drawer``: closed, open; blocks: table,
slider_right, slider_left, ...), so the 192 initial states come out in ascending code order.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import itertools
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

# ----------------------------------------------------------------------------------------------
# State
# ----------------------------------------------------------------------------------------------

STATE_KEYS: tuple[str, ...] = (
    "led",
    "lightbulb",
    "slider",
    "drawer",
    "red_block",
    "blue_block",
    "pink_block",
    "grasped",
)

BLOCK_KEYS: tuple[str, ...] = ("red_block", "blue_block", "pink_block")

_BLOCK_VALUES: tuple[str, ...] = (
    "table",
    "slider_right",
    "slider_left",
    "drawer",
    "grasped",
    "stacked_top",
    "stacked_bottom",
)

# Per key, the tuple of values; a value's position is its integer code.
STATE_VALUES: dict[str, tuple] = {
    "led": (0, 1),
    "lightbulb": (0, 1),
    "slider": ("right", "left"),
    "drawer": ("closed", "open"),
    "red_block": _BLOCK_VALUES,
    "blue_block": _BLOCK_VALUES,
    "pink_block": _BLOCK_VALUES,
    "grasped": (0, 1),
}

NUM_STATE_KEYS = len(STATE_KEYS)


def _check_value(key: str, value) -> None:
    if key not in STATE_VALUES:
        raise KeyError(f"unknown state key {key!r}; keys are {STATE_KEYS}")
    allowed = STATE_VALUES[key]
    # bool is an int subclass; keep True/False out so 1 and True are not silently mixed.
    if isinstance(value, bool) or value not in allowed:
        raise ValueError(f"state[{key!r}] = {value!r} is not one of {allowed}")


def validate_state(state: Mapping) -> None:
    """Raises if ``state`` does not have exactly the keys of STATE_KEYS with allowed values."""
    missing = [k for k in STATE_KEYS if k not in state]
    extra = [k for k in state if k not in STATE_VALUES]
    if missing or extra:
        raise KeyError(f"state keys wrong: missing {missing}, unexpected {extra}")
    for key in STATE_KEYS:
        _check_value(key, state[key])


def encode_state(state: Mapping) -> np.ndarray:
    """State dict -> int32 [8] vector of value codes, in STATE_KEYS order."""
    validate_state(state)
    return np.array([STATE_VALUES[k].index(state[k]) for k in STATE_KEYS], dtype=np.int32)


def decode_state(codes: Sequence[int] | np.ndarray) -> dict:
    """int [8] vector of value codes -> state dict (plain Python ints and strs)."""
    codes = np.asarray(codes)
    if codes.shape != (NUM_STATE_KEYS,):
        raise ValueError(f"expected codes of shape ({NUM_STATE_KEYS},), got {codes.shape}")
    state = {}
    for key, code in zip(STATE_KEYS, codes.tolist(), strict=True):
        values = STATE_VALUES[key]
        if not 0 <= code < len(values):
            raise ValueError(f"code {code} out of range for {key!r} ({len(values)} values)")
        state[key] = values[code]
    return state


# ----------------------------------------------------------------------------------------------
# Tasks
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Alternative:
    """One way a task can apply: every condition holds -> the effects overwrite those keys.

    conditions: ((key, accepted values), ...); effects: ((key, new value), ...).
    """

    conditions: tuple[tuple[str, tuple], ...]
    effects: tuple[tuple[str, object], ...]

    def holds(self, state: Mapping) -> bool:
        return all(state[k] in accepted for k, accepted in self.conditions)

    def apply(self, state: Mapping) -> dict:
        new_state = dict(state)
        new_state.update(self.effects)
        return new_state


def _parse_value(key: str, text: str):
    value = int(text) if isinstance(STATE_VALUES[key][0], int) else text
    _check_value(key, value)
    return value


def _alt(conditions: str, effects: str) -> Alternative:
    """An Alternative from the calvin_facts.md notation, e.g. ``"slider=left, grasped=0"``."""

    def pairs(text: str) -> list[tuple[str, str]]:
        out = []
        for item in text.split(","):
            key, _, value = item.strip().partition("=")
            out.append((key.strip(), value.strip()))
        return out

    conds = tuple((k, tuple(_parse_value(k, v) for v in value.split("|"))) for k, value in pairs(conditions))
    effs = tuple((k, _parse_value(k, v)) for k, v in pairs(effects))
    return Alternative(conditions=conds, effects=effs)


def _lift_slider(color: str) -> tuple[Alternative, ...]:
    b = f"{color}_block"
    return (
        _alt(f"{b}=slider_left, slider=right, grasped=0", f"{b}=grasped, grasped=1"),
        _alt(f"{b}=slider_right, slider=left, grasped=0", f"{b}=grasped, grasped=1"),
    )


def _stack_pairs() -> tuple[tuple[str, str], ...]:
    """(top, bottom) block pairs in CALVIN's order: red/blue, red/pink, blue/red, ..."""
    return tuple((t, b) for t in BLOCK_KEYS for b in BLOCK_KEYS if t != b)


# (name, category, alternatives) in CALVIN's task order, which the chain generator depends on.
_TASKS: tuple[tuple[str, int, tuple[Alternative, ...]], ...] = (
    *(
        (f"{verb}_{c}_block_{d}", 1, (_alt(f"{c}_block=table, grasped=0", f"{c}_block=table"),))
        for verb in ("rotate", "push")
        for c in ("red", "blue", "pink")
        for d in ("right", "left")
    ),
    ("move_slider_left", 2, (_alt("slider=right, grasped=0", "slider=left"),)),
    ("move_slider_right", 2, (_alt("slider=left, grasped=0", "slider=right"),)),
    ("open_drawer", 3, (_alt("drawer=closed, grasped=0", "drawer=open"),)),
    ("close_drawer", 3, (_alt("drawer=open, grasped=0", "drawer=closed"),)),
    *(
        item
        for c in ("red", "blue", "pink")
        for item in (
            (
                f"lift_{c}_block_table",
                4,
                (_alt(f"{c}_block=table, grasped=0", f"{c}_block=grasped, grasped=1"),),
            ),
            (f"lift_{c}_block_slider", 5, _lift_slider(c)),
            (
                f"lift_{c}_block_drawer",
                6,
                (
                    _alt(
                        f"{c}_block=drawer, drawer=open, grasped=0",
                        f"{c}_block=grasped, grasped=1",
                    ),
                ),
            ),
        )
    ),
    (
        "place_in_slider",
        7,
        tuple(
            _alt(f"{b}=grasped, slider={side}, grasped=1", f"{b}=slider_{side}, grasped=0")
            for b in BLOCK_KEYS
            for side in ("right", "left")
        ),
    ),
    (
        "place_in_drawer",
        7,
        tuple(_alt(f"{b}=grasped, drawer=open, grasped=1", f"{b}=drawer, grasped=0") for b in BLOCK_KEYS),
    ),
    (
        "stack_block",
        10,
        tuple(
            _alt(
                f"{t}=grasped, {b}=table, grasped=1",
                f"{t}=stacked_top, {b}=stacked_bottom, grasped=0",
            )
            for t, b in _stack_pairs()
        ),
    ),
    (
        "unstack_block",
        11,
        tuple(
            _alt(f"{t}=stacked_top, {b}=stacked_bottom, grasped=0", f"{t}=table, {b}=table")
            for t, b in _stack_pairs()
        ),
    ),
    ("turn_on_lightbulb", 8, (_alt("lightbulb=0, grasped=0", "lightbulb=1"),)),
    ("turn_off_lightbulb", 8, (_alt("lightbulb=1, grasped=0", "lightbulb=0"),)),
    ("turn_on_led", 8, (_alt("led=0, grasped=0", "led=1"),)),
    ("turn_off_led", 8, (_alt("led=1, grasped=0", "led=0"),)),
    (
        "push_into_drawer",
        9,
        tuple(
            _alt(
                f"{b}=table, {o1}=slider_right|slider_left, {o2}=slider_right|slider_left, "
                "drawer=open, grasped=0",
                f"{b}=drawer, grasped=0",
            )
            # CALVIN lists the other two blocks as (blue, pink), (red, pink), (blue, red).
            for b, o1, o2 in (
                ("red_block", "blue_block", "pink_block"),
                ("blue_block", "red_block", "pink_block"),
                ("pink_block", "blue_block", "red_block"),
            )
        ),
    ),
)

TASK_NAMES: tuple[str, ...] = tuple(name for name, _, _ in _TASKS)
TASK_CATEGORY: tuple[int, ...] = tuple(cat for _, cat, _ in _TASKS)
TASK_ALTERNATIVES: tuple[tuple[Alternative, ...], ...] = tuple(alts for _, _, alts in _TASKS)
TASK_IDS: dict[str, int] = {name: i for i, name in enumerate(TASK_NAMES)}
NUM_TASKS = len(TASK_NAMES)
assert NUM_TASKS == 34, NUM_TASKS


def task_id(task: str | int) -> int:
    """Task name or id -> id (position in TASK_NAMES)."""
    if isinstance(task, str):
        if task not in TASK_IDS:
            raise KeyError(f"unknown task {task!r}")
        return TASK_IDS[task]
    index = int(task)
    if not 0 <= index < NUM_TASKS:
        raise IndexError(f"task id {index} out of range [0, {NUM_TASKS})")
    return index


def alternatives(task: str | int) -> tuple[Alternative, ...]:
    return TASK_ALTERNATIVES[task_id(task)]


def applicable_alternatives(state: Mapping, task: str | int) -> list[int]:
    """Indices of the task's alternatives whose conditions all hold in ``state``."""
    validate_state(state)
    return [i for i, alt in enumerate(alternatives(task)) if alt.holds(state)]


def applicable(state: Mapping, task: str | int) -> bool:
    """True when exactly one alternative of the task holds (CALVIN's chaining test)."""
    return len(applicable_alternatives(state, task)) == 1


def apply_task(state: Mapping, task: str | int) -> dict:
    """The state after the task; raises ValueError unless exactly one alternative holds."""
    matches = applicable_alternatives(state, task)
    if len(matches) != 1:
        name = TASK_NAMES[task_id(task)]
        raise ValueError(f"{name} needs exactly one applicable alternative in {dict(state)}, found {matches}")
    return alternatives(task)[matches[0]].apply(state)


# ----------------------------------------------------------------------------------------------
# Initial states and the array form
# ----------------------------------------------------------------------------------------------

# CALVIN's possible_conditions, in its key and value order (product varies the last key fastest).
_INITIAL_CONDITIONS: tuple[tuple[str, tuple], ...] = (
    ("led", (0, 1)),
    ("lightbulb", (0, 1)),
    ("slider", ("right", "left")),
    ("drawer", ("closed", "open")),
    ("red_block", ("table", "slider_right", "slider_left")),
    ("blue_block", ("table", "slider_right", "slider_left")),
    ("pink_block", ("table", "slider_right", "slider_left")),
    ("grasped", (0,)),
)


def _valid_initial(values: tuple) -> bool:
    # CALVIN filters the whole value tuple; only block locations can equal these strings.
    return (
        values.count("table") in (1, 2)
        and values.count("slider_right") < 2
        and values.count("slider_left") < 2
    )


@functools.lru_cache(maxsize=1)
def _initial_states_frozen() -> tuple[tuple, ...]:
    keys = tuple(k for k, _ in _INITIAL_CONDITIONS)
    assert keys == STATE_KEYS
    combos = itertools.product(*(v for _, v in _INITIAL_CONDITIONS))
    return tuple(values for values in combos if _valid_initial(values))


def initial_states() -> list[dict]:
    """CALVIN's 192 evaluation initial states, in its product order (fresh dicts each call)."""
    return [dict(zip(STATE_KEYS, values, strict=True)) for values in _initial_states_frozen()]


@functools.lru_cache(maxsize=1)
def initial_state_codes() -> np.ndarray:
    """int32 [192, 8] codes of :func:`initial_states` (read-only)."""
    codes = np.stack([encode_state(s) for s in initial_states()])
    codes.setflags(write=False)
    return codes


def _values(state: Mapping) -> tuple:
    return tuple(state[k] for k in STATE_KEYS)


@functools.lru_cache(maxsize=1)
def _closure() -> tuple[tuple[tuple, ...], tuple[tuple[int, ...], ...]]:
    """Breadth-first closure of the initial states under every applicable task.

    Returns the value tuples of the reachable states (the 192 initial states first, then in BFS
    order with tasks tried in TASK_NAMES order) and, per state, the index of the next state for each
    task (-1 where the task does not apply).
    """
    order = list(_initial_states_frozen())
    index = {values: i for i, values in enumerate(order)}
    rows: list[tuple[int, ...]] = []
    queue = collections.deque(order)
    while queue:
        values = queue.popleft()
        state = dict(zip(STATE_KEYS, values, strict=True))
        row = []
        for task in range(NUM_TASKS):
            if applicable(state, task):
                nxt = _values(apply_task(state, task))
                if nxt not in index:
                    index[nxt] = len(order)
                    order.append(nxt)
                    queue.append(nxt)
                row.append(index[nxt])
            else:
                row.append(-1)
        rows.append(tuple(row))
    return tuple(order), tuple(rows)


def reachable_states() -> list[dict]:
    """Every state reachable from the initial states by applicable tasks (fresh dicts).

    The first 192 are :func:`initial_states`. Unlike those, this set has states in which each of
    the 34 tasks applies (e.g. a block held, or in the drawer), so it is the set to sample from
    when all tasks should be practised.
    """
    return [dict(zip(STATE_KEYS, values, strict=True)) for values in _closure()[0]]


@functools.lru_cache(maxsize=1)
def reachable_state_codes() -> np.ndarray:
    """int32 [R, 8] codes of :func:`reachable_states` (read-only)."""
    codes = np.stack([encode_state(s) for s in reachable_states()])
    codes.setflags(write=False)
    return codes


@functools.lru_cache(maxsize=1)
def transition_table() -> np.ndarray:
    """int32 [R, 34]: row index in :func:`reachable_state_codes` after task t in state s, else -1.

    Lets jitted code step the symbolic state: ``next_s = table[s, t]``.
    """
    table = np.array(_closure()[1], dtype=np.int32)
    table.setflags(write=False)
    return table


def applicability_table(states_codes: np.ndarray) -> np.ndarray:
    """bool [S, 34]: entry (s, t) is True when task t applies in state s (:func:`applicable`)."""
    states_codes = np.asarray(states_codes)
    if states_codes.ndim != 2 or states_codes.shape[1] != NUM_STATE_KEYS:
        raise ValueError(f"expected codes of shape [S, {NUM_STATE_KEYS}], got {states_codes.shape}")
    table = np.zeros((states_codes.shape[0], NUM_TASKS), dtype=bool)
    for s, codes in enumerate(states_codes):
        state = decode_state(codes)
        for t in range(NUM_TASKS):
            table[s, t] = applicable(state, t)
    return table


@functools.lru_cache(maxsize=1)
def initial_applicability_table() -> np.ndarray:
    """bool [192, 34] applicability table of CALVIN's initial states (read-only)."""
    table = applicability_table(initial_state_codes())
    table.setflags(write=False)
    return table


def task_mask(tasks: tuple[str, ...] | None) -> np.ndarray | None:
    """[NUM_TASKS] bool, True for the named tasks (None stays None: every task); unknown names or an
    empty tuple raise ValueError."""
    if tasks is None:
        return None
    unknown = [t for t in tasks if t not in TASK_IDS]
    if unknown or not tasks:
        raise ValueError(f"unknown tasks {unknown}" if unknown else "tasks must not be empty")
    return np.isin(np.arange(NUM_TASKS), [TASK_IDS[t] for t in tasks])


@functools.partial(jax.jit, static_argnames=("n",))
def sample_task_pairs(
    key: jax.Array, n: int, states_codes: jax.Array, table: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Draws n (state, task) pairs uniformly among the True entries of ``table``.

    Every applicable pair has probability 1 / table.sum(); draws are independent (with replacement).

    Args:
      key: PRNG key.
      n: number of draws (static).
      states_codes: int32 [S, 8] state codes the rows of ``table`` refer to (only its shape is used:
        it pins the row count, and the caller gathers ``states_codes[state_idx]``).
      table: bool [S, 34], at least one True entry (an all-False table gives undefined draws).

    Returns:
      state_idx: int32 [n] row indices into states_codes; task_id: int32 [n] task ids.
    """
    num_states, num_tasks = table.shape
    if states_codes.shape[0] != num_states or num_tasks != NUM_TASKS:
        raise ValueError(
            f"table {table.shape} does not match states {states_codes.shape} and {NUM_TASKS} tasks"
        )
    # Inverse CDF over the flattened table: draw r uniform in [0, #True) and take the entry where
    # the running count of True entries first exceeds r. O(S * 34 + n log(S * 34)) memory and time.
    cumulative = jnp.cumsum(table.reshape(-1).astype(jnp.int32))
    r = jax.random.randint(key, (n,), 0, cumulative[-1])
    flat = jnp.searchsorted(cumulative, r, side="right")
    state_idx = (flat // num_tasks).astype(jnp.int32)
    task = (flat % num_tasks).astype(jnp.int32)
    return state_idx, task
