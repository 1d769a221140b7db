"""The symbolic state, the 34 tasks' alternatives, the initial states and the task-pair sampler."""

from pathlib import Path

import jax
import numpy as np
import pytest

from rftf_jax.tasks import symbolic as S

FACTS = Path(__file__).resolve().parents[2] / "shared" / "design" / "calvin_facts.md"


def _state(**overrides):
    base = {
        "led": 0,
        "lightbulb": 0,
        "slider": "right",
        "drawer": "closed",
        "red_block": "table",
        "blue_block": "slider_right",
        "pink_block": "slider_left",
        "grasped": 0,
    }
    base.update(overrides)
    return base


def test_task_names_and_categories():
    assert len(S.TASK_NAMES) == 34 == len(set(S.TASK_NAMES)) == len(S.TASK_CATEGORY)
    assert S.TASK_NAMES[:3] == (
        "rotate_red_block_right",
        "rotate_red_block_left",
        "rotate_blue_block_right",
    )
    assert S.TASK_NAMES[-8:] == (
        "place_in_drawer",
        "stack_block",
        "unstack_block",
        "turn_on_lightbulb",
        "turn_off_lightbulb",
        "turn_on_led",
        "turn_off_led",
        "push_into_drawer",
    )
    cat = dict(zip(S.TASK_NAMES, S.TASK_CATEGORY, strict=True))
    assert cat["push_pink_block_left"] == 1 and cat["close_drawer"] == 3
    assert cat["lift_blue_block_table"] == 4 and cat["lift_blue_block_slider"] == 5
    assert cat["lift_blue_block_drawer"] == 6 and cat["place_in_drawer"] == 7
    assert cat["turn_off_led"] == 8 and cat["push_into_drawer"] == 9
    assert cat["stack_block"] == 10 and cat["unstack_block"] == 11


@pytest.mark.skipif(not FACTS.exists(), reason="shared/design/calvin_facts.md not beside the repo")
def test_alternatives_match_calvin_facts_table():
    rows = [
        line
        for line in FACTS.read_text().splitlines()
        if line.startswith("| ") and " -> " in line and line.count(" | ") == 2
    ]
    assert len(rows) == 34
    for i, line in enumerate(rows):
        name, category, alts = (cell.strip() for cell in line.strip("| ").split(" | "))
        assert S.TASK_NAMES[i] == name
        assert S.TASK_CATEGORY[i] == int(category)
        parsed = []
        for alt in alts.split(" ; "):
            cond, eff = (part.strip()[1:-1] for part in alt.split(" -> "))
            parsed.append(S._alt(cond, eff))
        assert tuple(parsed) == S.TASK_ALTERNATIVES[i], name


def test_encode_decode_roundtrip():
    state = _state(slider="left", drawer="open", pink_block="stacked_bottom", led=1)
    codes = S.encode_state(state)
    assert codes.dtype == np.int32 and codes.shape == (8,)
    assert codes.tolist() == [1, 0, 1, 1, 0, 1, 6, 0]
    assert S.decode_state(codes) == state
    for codes in S.reachable_state_codes():
        assert (S.encode_state(S.decode_state(codes)) == codes).all()


@pytest.mark.parametrize(
    "bad",
    [_state(slider="middle"), _state(led=2), _state(grasped=True), {"led": 0}],
)
def test_invalid_states_raise(bad):
    with pytest.raises((KeyError, ValueError)):
        S.encode_state(bad)


def test_hand_checked_alternatives():
    # rotate / push / lift from the table need the block on the table and an empty gripper.
    s = _state()
    assert S.applicable_alternatives(s, "rotate_red_block_left") == [0]
    assert S.apply_task(s, "push_red_block_right") == s
    assert not S.applicable(s, "rotate_blue_block_right")  # blue is on the slider shelf
    lifted = S.apply_task(s, "lift_red_block_table")
    assert lifted["red_block"] == "grasped" and lifted["grasped"] == 1
    assert not S.applicable(lifted, "open_drawer")  # nothing else with a block in hand

    # lift from the slider: the block must be on the side the door has uncovered.
    assert not S.applicable(s, "lift_blue_block_slider")  # blue slider_right, door right
    assert S.applicable_alternatives(s, "lift_pink_block_slider") == [0]  # pink left, door right
    assert S.applicable_alternatives(_state(slider="left"), "lift_blue_block_slider") == [1]

    # place in the slider: the side follows the door.
    held = S.apply_task(_state(slider="left"), "lift_blue_block_slider")
    assert held["blue_block"] == "grasped"
    placed = S.apply_task(held, "place_in_slider")
    assert placed["blue_block"] == "slider_left" and placed["grasped"] == 0
    assert S.applicable_alternatives(lifted, "place_in_slider") == [0]  # red, door right
    assert not S.applicable(lifted, "place_in_drawer")  # drawer closed

    # stack / unstack.
    two_on_table = _state(blue_block="table")
    red_held = S.apply_task(two_on_table, "lift_red_block_table")
    assert S.applicable_alternatives(red_held, "stack_block") == [0]
    stacked = S.apply_task(red_held, "stack_block")
    assert (stacked["red_block"], stacked["blue_block"]) == ("stacked_top", "stacked_bottom")
    assert not S.applicable(stacked, "rotate_red_block_right")
    assert S.applicable_alternatives(stacked, "unstack_block") == [0]
    assert S.apply_task(stacked, "unstack_block") == two_on_table

    # push into the drawer: one block on the table, the other two on the slider shelf, drawer open.
    open_s = _state(drawer="open")
    assert S.applicable_alternatives(open_s, "push_into_drawer") == [0]
    pushed = S.apply_task(open_s, "push_into_drawer")
    assert pushed["red_block"] == "drawer"
    assert not S.applicable(_state(), "push_into_drawer")  # drawer closed
    assert not S.applicable(_state(drawer="open", blue_block="table"), "push_into_drawer")
    assert S.applicable_alternatives(pushed, "lift_red_block_drawer") == [0]
    assert not S.applicable(S.apply_task(pushed, "close_drawer"), "lift_red_block_drawer")

    # lights.
    assert S.apply_task(s, "turn_on_led")["led"] == 1
    assert not S.applicable(s, "turn_off_lightbulb")
    assert S.apply_task(_state(lightbulb=1), "turn_off_lightbulb")["lightbulb"] == 0


def test_apply_task_raises_unless_exactly_one_alternative():
    with pytest.raises(ValueError, match="exactly one"):
        S.apply_task(_state(), "close_drawer")
    # Not physically consistent, but two alternatives hold: CALVIN's test rejects it.
    ambiguous = _state(drawer="open", red_block="grasped", blue_block="grasped", grasped=1)
    assert S.applicable_alternatives(ambiguous, "place_in_drawer") == [0, 1]
    assert not S.applicable(ambiguous, "place_in_drawer")
    with pytest.raises(ValueError):
        S.apply_task(ambiguous, "place_in_drawer")


def test_apply_task_does_not_mutate_its_input():
    s = _state()
    before = dict(s)
    S.apply_task(s, "lift_red_block_table")
    assert s == before


def test_initial_states():
    states = S.initial_states()
    assert len(states) == 192
    assert states[0] == _state(blue_block="table", pink_block="slider_right")
    assert all(s["grasped"] == 0 for s in states)
    for s in states:
        blocks = [s[b] for b in S.BLOCK_KEYS]
        assert blocks.count("table") in (1, 2)
        assert blocks.count("slider_left") < 2 and blocks.count("slider_right") < 2
    codes = S.initial_state_codes()
    assert codes.shape == (192, 8) and codes.dtype == np.int32
    # Codes follow CALVIN's value order, so product order is ascending lexicographic code order.
    assert [tuple(c) for c in codes.tolist()] == sorted(tuple(c) for c in codes.tolist())
    assert len({tuple(c) for c in codes.tolist()}) == 192
    states[0]["led"] = 1  # fresh dicts: the cache is untouched
    assert S.initial_states()[0]["led"] == 0


def test_applicability_tables():
    table = S.initial_applicability_table()
    assert table.shape == (192, 34) and table.dtype == bool
    for s, state in enumerate(S.initial_states()):
        for t in range(34):
            assert table[s, t] == S.applicable(state, t)
    never = {S.TASK_NAMES[t] for t in np.flatnonzero(~table.any(axis=0))}
    # No initial state has a block held, stacked or in the drawer.
    assert never == {
        "lift_red_block_drawer",
        "lift_blue_block_drawer",
        "lift_pink_block_drawer",
        "place_in_slider",
        "place_in_drawer",
        "stack_block",
        "unstack_block",
    }
    reach = S.applicability_table(S.reachable_state_codes())
    assert reach.any(axis=0).all()


def test_transition_table_matches_apply_task():
    codes = S.reachable_state_codes()
    nxt = S.transition_table()
    assert nxt.shape == (len(codes), 34)
    assert (codes[:192] == S.initial_state_codes()).all()
    rng = np.random.default_rng(0)
    for s in rng.choice(len(codes), size=200, replace=False):
        state = S.decode_state(codes[s])
        for t in range(34):
            if S.applicable(state, t):
                assert S.decode_state(codes[nxt[s, t]]) == S.apply_task(state, t)
            else:
                assert nxt[s, t] == -1


@pytest.mark.parametrize("which", ["initial", "reachable"])
def test_sampler_returns_applicable_pairs_uniformly(which):
    if which == "initial":
        codes, table = S.initial_state_codes(), S.initial_applicability_table()
    else:
        codes = S.reachable_state_codes()
        table = S.applicability_table(codes)
    n = 200_000
    state_idx, task = S.sample_task_pairs(jax.random.key(0), n, codes, table)
    state_idx, task = np.asarray(state_idx), np.asarray(task)
    assert state_idx.shape == task.shape == (n,) and state_idx.dtype == np.int32
    assert table[state_idx, task].all()
    covered = set(np.unique(task).tolist())
    assert covered == set(np.flatnonzero(table.any(axis=0)).tolist())
    if which == "reachable":
        assert covered == set(range(34))
    # Uniform over pairs: a task's share is its column count over the table's total.
    expected = table.sum(axis=0) / table.sum()
    observed = np.bincount(task, minlength=34) / n
    assert np.abs(observed - expected).max() < 0.005
    # Pure: the same key gives the same draws.
    again, _ = S.sample_task_pairs(jax.random.key(0), n, codes, table)
    assert (np.asarray(again) == state_idx).all()


def test_sampler_rejects_mismatched_shapes():
    with pytest.raises(ValueError):
        S.sample_task_pairs(
            jax.random.key(0), 4, S.initial_state_codes()[:10], S.initial_applicability_table()
        )


def test_task_mask_keeps_the_sampled_pairs_to_its_tasks():
    """The mask that `DemoConfig.tasks` and `FinetuneConfig.tasks` apply to the applicability table:
    sampled (state, task) pairs then name only those tasks, each from a state that admits it."""
    chosen = ("open_drawer", "lift_red_block_table")
    mask = S.task_mask(chosen)
    assert mask.shape == (S.NUM_TASKS,) and mask.sum() == 2
    table = S.initial_applicability_table()
    masked = np.asarray(table & mask[None, :])
    idx, task = S.sample_task_pairs(jax.random.PRNGKey(3), 256, np.asarray(S.initial_state_codes()), masked)
    assert {S.TASK_NAMES[t] for t in np.asarray(task)} == set(chosen)
    assert table[np.asarray(idx), np.asarray(task)].all()
    assert S.task_mask(None) is None
    with pytest.raises(ValueError, match="unknown tasks"):
        S.task_mask(("open_the_fridge",))
    with pytest.raises(ValueError, match="must not be empty"):
        S.task_mask(())
