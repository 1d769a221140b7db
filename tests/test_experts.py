"""Scripted experts: one vmapped batch of 4 envs in scene D holds a different task per env (the task id
is traced), and each expert must make its task's success rule true from a state where it applies.

Compiled functions are shared through module-scoped fixtures; each control step of the batch costs
about 0.1-0.2 s on a 2-core CPU (Warp), so every batch runs at most 250 steps.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rftf_jax import experts
from rftf_jax.envs import make_env
from rftf_jax.tasks import achieved, symbolic

SCENE_D = 3
BASE = dict(
    led=0,
    lightbulb=0,
    slider="right",
    drawer="closed",
    red_block="table",
    blue_block="table",
    pink_block="slider_left",
    grasped=0,
)


def init_codes(task: str) -> np.ndarray:
    """A symbolic initial state (BASE with the few changes the task needs) in which `task` applies."""
    state = dict(BASE)
    if task == "turn_off_led":
        state["led"] = 1
    if task == "turn_off_lightbulb":
        state["lightbulb"] = 1
    if task == "move_slider_right":
        state["slider"] = "left"
    if task in ("close_drawer", "place_in_drawer", "push_into_drawer"):
        state["drawer"] = "open"
    if task == "push_into_drawer":
        state["blue_block"] = "slider_right"
    for c in ("red", "blue", "pink"):
        if f"_{c}_" in task and not task.endswith("slider"):
            state[f"{c}_block"] = "table"
            if c == "pink":
                state["blue_block"] = "slider_left"
    # place_in_*, stack_block start from a held block: their episodes are lift-then-place
    assert task in ("place_in_slider", "place_in_drawer", "stack_block") or symbolic.applicable(state, task)
    return symbolic.encode_state(state)


@pytest.fixture(scope="module")
def env():
    return make_env("D")


@pytest.fixture(scope="module")
def fns(env):
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    init = jax.jit(jax.vmap(experts.expert_init))
    act = jax.jit(jax.vmap(experts.expert_act))
    rules = jax.jit(jax.vmap(achieved))
    placing = jax.jit(jax.vmap(experts.placing))
    return reset, step, init, act, rules, placing


def _take_where(mask, old, new):
    return jnp.where(mask.reshape((-1,) + (1,) * (old.ndim - 1)), new, old)


def run_batch(fns, tasks, seed, n_steps):
    """Runs the experts of `tasks` (one per env) for n_steps; returns (success at the end [B],
    success at any step [B]). For lift-then-place tasks the rule's start is the state when the expert
    first holds the lifted block (`experts.placing`)."""
    reset, step, init, act, rules, placing = fns
    b = len(tasks)
    tid = jnp.asarray([symbolic.TASK_NAMES.index(t) for t in tasks], jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(seed), b)
    state = reset(
        keys, jnp.full(b, SCENE_D, jnp.int32), jnp.asarray(np.stack([init_codes(t) for t in tasks]))
    )
    rest = jnp.zeros((b, 7)).at[:, 6].set(1.0)
    for _ in range(3):  # let the blocks settle
        state = step(state, rest)
    es = init(keys, tid, state)
    start = state.info
    started = np.zeros(b, bool)
    ever = np.zeros(b, bool)
    for _ in range(n_steps):
        action, es = act(keys, tid, state, es)
        state = step(state, action)
        new = np.asarray(placing(tid, es)) & ~started
        if new.any():
            start = jax.tree.map(functools.partial(_take_where, jnp.asarray(new)), start, state.info)
            started |= new
        ok = np.asarray(rules(start, state.info))[np.arange(b), np.asarray(tid)]
        ever |= ok
    return ok, ever


def test_tables_cover_every_task():
    assert experts.TASK_PROGRAM.shape == (len(symbolic.TASK_NAMES),)
    assert set(experts.TASK_PROGRAM.tolist()) <= set(range(len(experts.PROGRAM_NAMES)))


def test_actions_are_valid_and_noise_is_optional(env, fns):
    """Traced task ids across the batch, actions in [-1, 1]; with action noise the same call still
    jits and differs from the noise-free action only in the 6 motion dims."""
    reset, _, init, act, _, _ = fns
    tid = jnp.asarray([0, 14, 25, 32], jnp.int32)  # rotate, open_drawer, place_in_slider, turn_on_led
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    codes = jnp.asarray(np.stack([init_codes(symbolic.TASK_NAMES[int(t)]) for t in tid]))
    state = reset(keys, jnp.full(4, SCENE_D, jnp.int32), codes)
    es = init(keys, tid, state)
    a, es2 = act(keys, tid, state, es)
    assert a.shape == (4, 7)
    assert bool(jnp.all(jnp.abs(a) <= 1.0))
    cfg = experts.ExpertConfig(action_noise=0.3, timing_jitter=3, goal_jitter=0.005)
    noisy = jax.jit(
        jax.vmap(lambda k, t, s: experts.expert_act(k, t, s, experts.expert_init(k, t, s, cfg), cfg))
    )
    an, _ = noisy(keys, tid, state)
    assert bool(jnp.all(jnp.abs(an) <= 1.0))
    np.testing.assert_array_equal(np.asarray(an[:, 6]), np.asarray(a[:, 6]))
    assert float(jnp.abs(an[:, :6] - a[:, :6]).max()) > 0


def test_fixture_tasks_and_lift(fns):
    """Button, drawer, slider and a table lift, one per env of one batch."""
    tasks = ["turn_on_led", "open_drawer", "move_slider_left", "lift_red_block_table"]
    ok, _ = run_batch(fns, tasks, seed=0, n_steps=160)
    assert ok.all(), dict(zip(tasks, ok.tolist(), strict=True))


def test_block_tasks(fns):
    """Rotate right and left, a lift from the shelf, closing the drawer and dragging a block into it,
    one per env."""
    tasks = [
        "rotate_red_block_right",
        "rotate_pink_block_left",
        "lift_pink_block_slider",
        "close_drawer",
        "push_into_drawer",
    ]
    ok, _ = run_batch(fns, tasks, seed=0, n_steps=220)
    assert ok.all(), dict(zip(tasks, ok.tolist(), strict=True))


def test_place_goals_lie_on_their_surfaces(fns):
    """Where place_in_slider (door left or right) and place_in_drawer put the block: on the free half
    of the shelf board (x within 0.25 of the cabinet's middle, the block's end at least 1 cm inside),
    and inside the open drawer. No stepping: expert_init only."""
    reset, _, init, _, _, _ = fns
    tasks = ["place_in_slider", "place_in_slider", "place_in_drawer", "place_in_slider"]
    states = [
        dict(BASE),
        dict(BASE, slider="left"),
        dict(BASE, drawer="open"),
        dict(BASE, pink_block="table"),
    ]
    tid = jnp.asarray([symbolic.TASK_NAMES.index(t) for t in tasks], jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(5), 4)
    codes = jnp.asarray(np.stack([symbolic.encode_state(s) for s in states]))
    state = reset(keys, jnp.full(4, SCENE_D, jnp.int32), codes)
    es = init(keys, tid, state)
    goal = np.asarray(es.refs[:, experts.GOAL_A])
    centre = np.asarray(state.info.shelf_center_x)
    half = experts._BLOCK_HALF[SCENE_D][np.asarray(es.block)]
    for i in (0, 1, 3):
        dx = goal[i, 0] - centre[i]
        assert abs(dx) + half[i, 0] < 0.25 - 0.01, (i, dx)
        assert 0.03 < goal[i, 1] < 0.15
        # the free half: left of the middle while the door is right (slider < middle), else right
        assert (dx > 0) == bool(state.info.slider[i] > experts.SLIDER_MIDDLE), (i, dx)
    handle = np.asarray(state.obs.layout[2, :3])  # drawer handle
    assert abs(goal[2, 0] - handle[0]) < 0.05 and goal[2, 1] > handle[1] and goal[2, 2] < 0.46


def test_place_in_slider_keeps_off_the_far_end_of_the_shelf(fns):
    """place_in_slider takes the clearest of three spots on the free half of the shelf, but one
    farther than SHELF_PLACE_REACH from the arm's base (the outer right spot in B and C) only when
    it is clearer by SHELF_FAR_PENALTY: blocks set down there slipped out of the pads or past the
    board's end (docs/experts.md, session 17). Scene D's shelf is moved to B's place (x + 0.108) by
    hand; at D's own place the same blocks give the outer spot. No stepping: expert_init only."""
    reset, _, init, _, _, _ = fns
    tid = jnp.full(2, symbolic.TASK_NAMES.index("place_in_slider"), jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    codes = jnp.asarray(np.stack([symbolic.encode_state(dict(BASE, slider="left"))] * 2))
    state = reset(keys, jnp.full(2, SCENE_D, jnp.int32), codes)
    centre = np.asarray(state.info.shelf_center_x).copy()  # [2]
    centre[0] = 0.093  # scene B's cabinet
    pos = np.asarray(state.info.block_pos).copy()  # [2, 3 blocks, 3]
    pos[:, 1, :2] = np.stack([centre + 0.08, np.full(2, 0.085)], -1)  # blue on the inner spot
    pos[:, 2, :2] = np.stack([centre - 0.1, np.full(2, 0.085)], -1)  # pink on the other half
    state = state.replace(
        info=state.info.replace(shelf_center_x=jnp.asarray(centre), block_pos=jnp.asarray(pos))
    )
    es = init(keys, tid, state)
    assert np.asarray(es.block).tolist() == [0, 0]  # red, from the table
    reach = np.linalg.norm(np.asarray(es.refs[:, experts.GOAL_A, :2]) - experts.ROBOT_BASE_XY, axis=-1)
    dx = np.asarray(es.refs[:, experts.GOAL_A, 0]) - centre
    np.testing.assert_allclose(dx, [0.13, 0.18], atol=1e-5)  # B: the middle spot; D: the outer one
    assert reach[0] < experts.SHELF_PLACE_REACH < reach[0] + 0.05
    anywhere = jax.vmap(
        functools.partial(experts.expert_init, config=experts.ExpertConfig(shelf_near_place=False))
    )
    dx_off = np.asarray(anywhere(keys, tid, state).refs[:, experts.GOAL_A, 0]) - centre
    np.testing.assert_allclose(dx_off, [0.18, 0.18], atol=1e-5)


def test_chained_start_lets_go_of_the_switch(fns):
    """In a chain the next subtask begins the moment the last one's rule fires, here with the pads
    closed on the lightbulb switch's handle. The next expert first lets go and backs off (without it
    these ended with the arm stuck on the handle, or folded under the table); then its task succeeds."""
    reset, step, init, act, rules, _ = fns
    chains = [
        ("turn_on_lightbulb", "move_slider_left"),
        ("turn_on_lightbulb", "push_red_block_right"),
        ("turn_off_lightbulb", "rotate_blue_block_left"),
        ("turn_off_lightbulb", "open_drawer"),
    ]
    b = len(chains)
    first, second = (
        jnp.asarray([symbolic.TASK_NAMES.index(c[i]) for c in chains], jnp.int32) for i in (0, 1)
    )
    keys = jax.random.split(jax.random.PRNGKey(3), b)
    codes = jnp.asarray(np.stack([init_codes(c[0]) for c in chains]))
    state = reset(keys, jnp.full(b, SCENE_D, jnp.int32), codes)
    rest = jnp.zeros((b, 7)).at[:, 6].set(1.0)
    for _ in range(3):
        state = step(state, rest)
    es, start = init(keys, first, state), state.info
    second_started = np.zeros(b, bool)
    left = np.zeros(b, bool)
    ok = np.zeros(b, bool)
    for _ in range(330):
        tid = jnp.where(jnp.asarray(second_started), second, first)
        action, es = act(keys, tid, state, es)
        state = step(state, action)
        fired = np.asarray(rules(start, state.info))[np.arange(b), np.asarray(tid)]
        ok |= fired & second_started
        new = fired & ~second_started
        if new.any():  # as the chain evaluator does: the next expert starts from this very state
            m = jnp.asarray(new)
            es = jax.tree.map(functools.partial(_take_where, m), es, init(keys, second, state))
            start = jax.tree.map(functools.partial(_take_where, m), start, state.info)
            left |= new & (np.asarray(es.leave_steps) > 0)
            second_started |= new
        if ok.all():
            break
    assert second_started.all(), chains
    assert left.all(), left  # the pads were on the handle when the next subtask began
    assert ok.all(), dict(zip([c[1] for c in chains], ok.tolist(), strict=True))


def test_pushes_right_at_the_edge_of_the_reach(fns):
    """Blocks at x 0.23-0.35 pushed right end beyond the reach of a vertical hand (~0.36): the expert
    leans the hand about its finger axis (pitch), and the push to the left does not. Without the lean
    (with the drag raised and slowed or not) the first and third of these fail."""
    reset, _, init, _, _, _ = fns
    tasks = ["push_red_block_right", "push_blue_block_right", "push_pink_block_right", "push_red_block_left"]
    seed = 6  # the three blocks at x 0.35, 0.23 and 0.33; the left push's at 0.0
    keys = jax.random.split(jax.random.PRNGKey(seed), 4)
    tid = jnp.asarray([symbolic.TASK_NAMES.index(t) for t in tasks], jnp.int32)
    state = reset(
        keys, jnp.full(4, SCENE_D, jnp.int32), jnp.asarray(np.stack([init_codes(t) for t in tasks]))
    )
    pitch = np.abs(np.asarray(init(keys, tid, state).pitch))
    np.testing.assert_allclose(pitch, [experts.TILT] * 3 + [0.0])
    side = experts.ExpertConfig(push_style="side")  # closed fingers beside the block: no lean
    side_init = jax.jit(jax.vmap(functools.partial(experts.expert_init, config=side)))
    np.testing.assert_allclose(np.asarray(side_init(keys, tid, state).pitch), 0.0)
    ok, ever = run_batch(fns, tasks, seed=seed, n_steps=200)
    assert ever.all(), dict(zip(tasks, ok.tolist(), ever.tolist(), strict=True))


def test_turn_off_lightbulb_with_the_switch_high(fns):
    """In scene D the switch sits at x 0.3; near the top of its travel (0.096-0.099 of 0.1 here, three
    of four) its handle is beyond a vertical hand's reach, and the expert leans the hand away from the
    robot. Upright, the pads stop short of the handle and the two at 0.099 fail."""
    reset, _, init, _, _, _ = fns
    tasks = ["turn_off_lightbulb"] * 4
    seed = 4
    keys = jax.random.split(jax.random.PRNGKey(seed), 4)
    tid = jnp.asarray([symbolic.TASK_NAMES.index(t) for t in tasks], jnp.int32)
    codes = jnp.asarray(np.stack([init_codes(t) for t in tasks]))
    state = reset(keys, jnp.full(4, SCENE_D, jnp.int32), codes)
    assert (np.asarray(state.info.switch) > 0.095).sum() == 3
    np.testing.assert_allclose(np.abs(np.asarray(init(keys, tid, state).pitch)), experts.TILT)
    _, ever = run_batch(fns, tasks, seed=seed, n_steps=150)
    assert ever.all(), ever.tolist()


def test_rotations_at_the_edge_of_the_reach(fns):
    """A rotation grasps with the hand turned 45 degrees; with the block at x ~0.35 the arm lags its
    target by ~4 cm there, so the grasp waits above the block for it (`settle`) and goes down slowly.
    Without that, seed 6's red block (x 0.349) and seed 20's blue block (x 0.347) were knocked aside
    before the fingers closed: here each block must still lie where it was when they close. Whether
    the turn then completes at this edge of the reach is marginal: seed 6's red block turned 46 of
    the 60 degrees and slipped from the pads on one 2-core machine (2026-12-21) and not on the
    machines before, so 7 of the 8 rotations must succeed."""
    reset, step, init, act, rules, _ = fns
    tasks = ["rotate_red_block_right", "rotate_blue_block_left"]
    tasks += ["rotate_pink_block_right", "rotate_pink_block_left"]
    block = np.asarray([0, 1, 2, 2])  # red, blue, pink
    successes = 0
    for seed in (6, 20):
        tid = jnp.asarray([symbolic.TASK_NAMES.index(t) for t in tasks], jnp.int32)
        keys = jax.random.split(jax.random.PRNGKey(seed), len(tasks))
        codes = jnp.asarray(np.stack([init_codes(t) for t in tasks]))
        state = reset(keys, jnp.full(len(tasks), SCENE_D, jnp.int32), codes)
        rest = jnp.zeros((len(tasks), 7)).at[:, 6].set(1.0)
        for _ in range(3):
            state = step(state, rest)
        es, start = init(keys, tid, state), state.info
        xy0 = np.asarray(start.block_pos)[np.arange(len(tasks)), block, :2]
        moved_at_close = np.full(len(tasks), np.nan)
        ever = np.zeros(len(tasks), bool)
        for _ in range(200):
            action, es = act(keys, tid, state, es)
            state = step(state, action)
            closing = (np.asarray(state.info.gripper_width) < 0.075) & np.isnan(moved_at_close)
            xy = np.asarray(state.info.block_pos)[np.arange(len(tasks)), block, :2]
            moved_at_close[closing] = np.linalg.norm(xy - xy0, axis=-1)[closing]
            ever |= np.asarray(rules(start, state.info))[np.arange(len(tasks)), np.asarray(tid)]
        assert (moved_at_close < 0.005).all(), (seed, moved_at_close.tolist())
        successes += int(ever.sum())
    assert successes >= 7, successes


def _settled_starts(fns, tasks):
    """(task ids [B], keys [B], states [B]) in scene D after 3 resting steps (the blocks' contacts set)."""
    reset, step = fns[:2]
    tid = jnp.asarray([symbolic.TASK_NAMES.index(t) for t in tasks], jnp.int32)
    keys = jax.random.split(jax.random.PRNGKey(2), len(tasks))
    codes = jnp.asarray(np.stack([init_codes(t) for t in tasks]))
    state = reset(keys, jnp.full(len(tasks), SCENE_D, jnp.int32), codes)
    rest = jnp.zeros((len(tasks), 7)).at[:, 6].set(1.0)
    for _ in range(3):
        state = step(state, rest)
    return tid, keys, state


def test_a_grasp_from_the_shelf_waits_for_the_arm(fns):
    """A block on the cabinet's shelf is approached with the target ~5 cm ahead of the arm; its hover
    is left only once the arm has caught up with the target (lag < SETTLE_TOL), as for rotations; a
    table block's lift keeps the plain hover. (In scene C the unsettled hover overshot by 3 cm and the
    descent swept the block along the shelf: 5 of 18 traced lifts; docs/experts.md, session 11.)"""
    reset, step, init, act, rules, placing = fns
    tasks = ["lift_pink_block_slider", "lift_red_block_table"]
    tid, keys, state = _settled_starts(fns, tasks)
    es = init(keys, tid, state)
    assert np.asarray(es.settle_hover).tolist() == [True, False]
    # Put the tcp on the hover goal with the grasp yaw reached, the target either on it or 3 cm ahead.
    block = np.asarray(state.info.block_pos)[np.arange(len(tasks)), np.asarray(es.block)]
    hover = jnp.asarray(block + np.array([0.0, 0.0, experts.BLOCK_HOVER]), jnp.float32)
    euler = state.target_euler.at[:, 1].set(0.0).at[:, 2].set(es.yaws[:, experts.GRASP])
    phases = {}
    for lead in (0.0, 0.03):
        s = state.replace(
            info=state.info.replace(tcp_pos=hover), target_pos=hover.at[:, 0].add(lead), target_euler=euler
        )
        phases[lead] = np.asarray(act(keys, tid, s, es)[1].phase).tolist()
    assert phases[0.0] == [1, 1], phases  # caught up: both leave the hover
    assert phases[0.03] == [0, 1], phases  # the shelf grasp waits, the table one does not


def test_a_far_block_on_the_shelf_leans_the_hand_towards_it(fns):
    """Beyond SHELF_LEAN_FROM from the arm's base a vertical hand does not reach a block on the shelf
    (scenes B, C: the tcp stopped 4 cm short, docs/experts.md): the grasp leans the hand about its
    finger axis so that the fingertips point away from the base. The same block moved along the shelf
    (its contacts unchanged) leans only when far, and a table block never."""
    reset, step, init, act, rules, placing = fns
    tasks = ["lift_pink_block_slider"] * 3 + ["lift_red_block_table"]
    tid, keys, state = _settled_starts(fns, tasks)
    pos = np.asarray(state.info.block_pos).copy()  # [4, 3 blocks, 3]
    base = np.asarray(experts.ROBOT_BASE_XY)
    # env 0 as reset; env 1 at (0.26, 0.10), B's and C's failing spot; env 2 as far to the left
    for i, x in ((1, 0.26), (2, -0.95)):
        pos[i, 2, :2] = (x, 0.10)
    state = state.replace(info=state.info.replace(block_pos=jnp.asarray(pos)))
    es = init(keys, tid, state)
    reach = np.linalg.norm(pos[np.arange(4), np.asarray(es.block), :2] - base, axis=-1)
    pitch = np.asarray(es.pitch)
    assert reach[0] < experts.SHELF_LEAN_FROM < min(reach[1], reach[2]), reach
    assert pitch[0] == 0.0 and pitch[3] == 0.0, pitch
    np.testing.assert_allclose(np.abs(pitch[1:3]), experts.SHELF_TILT)
    # the tool's z axis (wrist to fingertips) gets the horizontal part -sin(pitch) (cos yaw, sin yaw)
    yaw = np.asarray(es.yaws[:, experts.GRASP])
    lean = -np.sin(pitch)[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    away = pos[np.arange(4), np.asarray(es.block), :2] - base
    assert (np.sum(lean[1:3] * away[1:3], -1) > 0).all(), (lean, away)


def test_a_block_lifted_with_the_hand_leaned_is_carried_leaned(fns):
    """A place task that starts with the block in the hand (after a lift in a chain) keeps the hand's
    lean: a far shelf block is lifted leaned, turns with the hand, and straightening the hand for the
    carry tipped it in the pads (0.5-0.6 rad), so that it fell off its stack (docs/experts.md,
    session 16). Without a block in the hand the lean is the task's own (none for a table lift).
    No stepping: expert_init on states whose contacts and target lean are set by hand."""
    _, _, init, _, _, _ = fns
    tasks = ["stack_block", "place_in_drawer", "stack_block", "lift_red_block_table"]
    tid, keys, state = _settled_starts(fns, tasks)
    contacts = np.asarray(state.info.contacts).copy()  # [4, 3 blocks, 7 surfaces]
    contacts[:3, 0] = False
    contacts[:3, 0, 0] = True  # red touches the robot only: held
    lean = np.asarray([experts.SHELF_TILT, -experts.SHELF_TILT, 0.0, experts.SHELF_TILT], np.float32)
    target = np.asarray(state.target_euler).copy()
    target[:, 1] = lean
    state = state.replace(
        info=state.info.replace(contacts=jnp.asarray(contacts)), target_euler=jnp.asarray(target)
    )
    es = init(keys, tid, state)
    np.testing.assert_array_equal(np.asarray(es.block)[:3], 0)
    np.testing.assert_array_equal(np.asarray(es.phase), [experts.CARRY_PHASE] * 3 + [0])
    np.testing.assert_allclose(np.asarray(es.pitch), [lean[0], lean[1], 0.0, 0.0], atol=1e-6)


def test_a_stack_base_beyond_the_reach_pulls_the_goal_towards_the_arm(fns):
    """A base block farther than STACK_REACH from the arm's base: the stack goal (and the carry above
    it) moves towards the arm, to STACK_REACH or until the top block's centre is STACK_EDGE_MARGIN
    inside the base's top face. Unpulled, the carry stalled at the reach's edge and the block crept
    out of the pads (C, D; docs/experts.md, session 22). No stepping: expert_init on states whose
    held block and base position are set by hand."""
    _, _, init, _, _, _ = fns
    tid, keys, state = _settled_starts(fns, ["stack_block"] * 4)
    contacts = np.asarray(state.info.contacts).copy()  # [4, 3 blocks, 7 surfaces]
    contacts[:, 0] = False
    contacts[:, 0, 0] = True  # red held; blue, the only block on the table, is the base
    pos = np.asarray(state.info.block_pos).copy()
    # env 0 well within the reach; 1 a traced failure's base; 2 just beyond (pulled all the way to
    # STACK_REACH); 1 and 3 farther than the base's top face allows (pulled as far as it does)
    for i, xy in enumerate([(0.1, -0.05), (0.336, -0.061), (0.32, -0.07), (0.45, -0.05)]):
        pos[i, 1, :2] = xy
    state = state.replace(info=state.info.replace(contacts=jnp.asarray(contacts), block_pos=jnp.asarray(pos)))
    es = init(keys, tid, state)
    np.testing.assert_array_equal(np.asarray(es.block), 0)
    goal = np.asarray(es.refs[:, experts.GOAL_A, :2])
    np.testing.assert_allclose(np.asarray(es.refs[:, experts.GOAL_B, :2]), goal, atol=1e-6)
    base_xy, arm = pos[:, 1, :2], np.asarray(experts.ROBOT_BASE_XY)
    r_base = np.linalg.norm(base_xy - arm, axis=-1)
    r_goal = np.linalg.norm(goal - arm, axis=-1)
    shift = np.linalg.norm(goal - base_xy, axis=-1)
    assert r_base[0] < experts.STACK_REACH and shift[0] < 1e-6, (r_base, shift)
    assert (r_base[1:] > experts.STACK_REACH).all(), r_base
    np.testing.assert_allclose(r_base[1:] - r_goal[1:], shift[1:], atol=1e-5)  # straight towards the arm
    # the ray from the base's centre towards the arm leaves its top face after `inside` m
    yaw = np.asarray(state.info.block_euler[:, 1, 2])
    u = (arm - base_xy) / r_base[:, None]
    u_local = np.abs(np.stack([np.cos(yaw) * u[:, 0] + np.sin(yaw) * u[:, 1],
                               -np.sin(yaw) * u[:, 0] + np.cos(yaw) * u[:, 1]], -1))  # fmt: skip
    inside = np.min(experts._BLOCK_HALF[SCENE_D][1, :2] / u_local, axis=-1)
    want = np.minimum(r_base - experts.STACK_REACH, inside - experts.STACK_EDGE_MARGIN)
    np.testing.assert_allclose(shift[1:], want[1:], atol=1e-5)
    assert abs(r_goal[2] - experts.STACK_REACH) < 1e-5 and (r_goal[[1, 3]] > experts.STACK_REACH).all()


def test_push_into_drawer_from_far_along_x_slides_in_two_legs(fns):
    """A block far from the drawer's x is slid along x to the drawer's x first and then over the
    table's front edge (one diagonal slide lost 6 of 16 such blocks from the pads in C and D;
    docs/experts.md, session 13); a block already in the drawer's width goes straight (its first leg
    is where it starts). Before the leg over the edge the hand turns the block so that the finger axis
    runs along y and a pad pushes it (`into_turn`; with the axis across the motion the block slid out
    of the pads, docs/experts.md, session 14). `into_legs=False` keeps the single slide."""
    reset, step, init, act, rules, placing = fns
    tasks = ["push_into_drawer"] * 2
    tid, keys, state = _settled_starts(fns, tasks)
    es = init(keys, tid, state)
    block = np.asarray(es.block)
    assert block[0] == block[1]
    drawer_x = float(np.asarray(state.obs.layout).reshape(-1, 4, 3)[0, 0, 0])
    pos = np.asarray(state.info.block_pos).copy()  # [2, 3 blocks, 3]
    pos[0, block[0], :2] = (drawer_x + 0.2, -0.08)  # far to the right of the drawer
    pos[1, block[1], :2] = (drawer_x + 0.02, -0.12)  # within the drawer's width
    state = state.replace(info=state.info.replace(block_pos=jnp.asarray(pos)))
    es = init(keys, tid, state)
    assert np.asarray(es.program).tolist() == [experts.PROGRAM_NAMES.index("into_drag_turn")] * 2
    # the finger axis (sin yaw, -cos yaw) along y, within a quarter turn of the task's starting yaw
    yaw_leg2 = np.asarray(es.yaws[:, experts.PLACE])
    np.testing.assert_allclose(np.sin(yaw_leg2), 0.0, atol=1e-5)
    assert np.all(np.abs(yaw_leg2 - np.asarray(es.yaws[:, experts.YAW0])) <= np.pi / 2 + 1e-5)
    prog = experts.PROGRAMS["into_drag_turn"]
    legs = [w for w in prog if w[0] in (experts.GOAL_B, experts.GOAL_A) and w[3] == experts.CLOSE]
    assert [(w[0], w[2]) for w in legs[:3]] == [
        (experts.GOAL_B, experts.GRASP),  # leg 1, the grasp's yaw
        (experts.GOAL_B, experts.PLACE),  # the turn, where leg 1 ended
        (experts.GOAL_A, experts.PLACE),  # leg 2
    ]
    no_turn = jax.vmap(functools.partial(experts.expert_init, config=experts.ExpertConfig(into_turn=False)))
    no_turn_prog = np.asarray(no_turn(keys, tid, state).program).tolist()
    assert no_turn_prog == [experts.PROGRAM_NAMES.index("into_drag")] * 2
    goal_a = np.asarray(es.refs[:, experts.GOAL_A])
    goal_b = np.asarray(es.refs[:, experts.GOAL_B])
    b = pos[np.arange(2), block]
    np.testing.assert_allclose(goal_a[:, 1], experts.INTO_Y, atol=1e-6)
    np.testing.assert_allclose(goal_a[:, 0], [drawer_x + 0.05, drawer_x + 0.02], atol=1e-5)
    # leg 1 keeps the block's y and ends at the drawer's x (clipped to its width)
    np.testing.assert_allclose(goal_b[:, 1:], b[:, 1:], atol=1e-6)
    np.testing.assert_allclose(goal_b[:, 0], goal_a[:, 0], atol=1e-6)
    single = jax.vmap(functools.partial(experts.expert_init, config=experts.ExpertConfig(into_legs=False)))
    es1 = single(keys, tid, state)
    assert np.asarray(es1.program).tolist() == [experts.PROGRAM_NAMES.index("push_drag")] * 2
