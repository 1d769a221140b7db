"""Scripted experts for the 34 CALVIN tasks: closed-loop waypoint programs on privileged state.

`expert_init(key, task_id, env_state) -> ExpertState` and
`expert_act(key, task_id, env_state, expert_state) -> (action [7], ExpertState)` are pure functions of
one env (callers vmap); `task_id` may be traced, so one batch can hold different tasks in different
scenes. Actions are CALVIN's 7-D cartesian_rel, made by `rftf_jax.envs.scripted.servo_action`.

How it works. Every task maps to one of a few *programs* (`PROGRAMS`): a list of waypoints, each a goal
position (a reference point + an offset), a goal yaw (one of a few reference yaws), a gripper command,
a speed cap and an exit condition (the tcp within `tol` of the goal and the target yaw within
`YAW_TOL`, after at least `min_steps`; or `max_steps` in the phase). A phase counter walks through
the waypoints; the last one holds. The reference points and yaws are worked out once at
`expert_init` from privileged state (block poses and contacts in `EnvState.info`, fixture handles in
`EnvState.obs.layout`) and remembered in `ExpertState`:

  refs: TCP0 (tcp at the start), BLOCK (the target block, live), BLOCK0 (its start position),
        GOAL_A, GOAL_B (task-specific goals, e.g. the place target), HANDLE0 (the fixture handle's
        start position).
  yaws: YAW0 (the start yaw), GRASP (across the target block's short side), PLACE (the yaw to set the
        block down with), FIXTURE (finger axis along world y for the drawer bar, along x otherwise).

Which block. Tasks that name a block use it. The others choose at `expert_init`: place_in_slider,
place_in_drawer and stack_block take the block the robot alone holds if there is one, else a table
block (stack_block: the one nearest another table block, which becomes the base); unstack_block takes
the top block of a stack; push_into_drawer the block that touches only the table.

Lift-then-place. `PlaytableEnv.reset` cannot start with a block in the hand (nor stacked, nor in the
drawer), so place_in_slider, place_in_drawer and stack_block run as *lift-then-place* programs: when no
block is held at `expert_init` the expert first grasps and lifts the chosen block, then carries and
releases it; when one is held (after a lift_* task in a chain) it starts at the carry. Their success
rules compare against the state when the robot held the block: a caller that runs the whole program
takes `start_info` when `placing(expert_state)` first turns true. The demonstrations
(`rftf_jax.demos`) instead run lift_X_block_table as an unrecorded prefix task and start the place task
(re-initialised, so at the carry) at the step that lift succeeds, as in an evaluation chain;
unstack_block and lift_*_block_drawer likewise follow stack_block / place_in_drawer there.

Steering the held block. A carried block slides along the pad faces (up to ~1 mm a step, more the
further it already sits off-centre; docs/experts.md). The place program records the block's offset in
the hand during the carry and shifts the lowering, release and retreat goals by it, so the block, not
the tcp, is put on the target.

Choices and differences from CALVIN's demonstrations:
- push_{color}_block_{left,right} default to a *drag* (`ExpertConfig.push_style="drag"`): grasp the
  block, slide it 15 cm along x held 1.5 cm above the table, set it down, let go; a drag right that
  ends beyond a vertical hand's reach leans the hand about its finger axis (`TILT`). switch_down
  leans likewise when the switch is on the desk's right. The closed-finger side push ("side") needs the
  tcp beside the block, beyond the arm's reach for blocks at x > 0.3 in scenes C/D.
- push_into_drawer drags too: the block is grasped, slid along x to the drawer's x, then over the
  table's front edge to y = -0.31 above the open drawer (x kept in the drawer's width) and let go;
  before that second leg the hand turns the block so that a pad pushes it (`into_drag_turn`; one
  diagonal slide, and legs with the pads across the motion, lost blocks from the pads). With "side",
  closed pads push it from behind with the finger axis across the push (`push_into`); the block
  tends to slide off their narrow face sideways (docs/experts.md).
- place_in_slider puts the block on the shelf side the door leaves free (`ExpertConfig.slider_side
  = "free"`: right when the slider is left, left when it is right). CALVIN's symbolic effect names the
  other side (slider=right -> block slider_right); "symbolic" follows that instead. Our door does not
  collide, so both are reachable.
- rotate grasps the block, lifts it 1.5 cm, turns it by 90 deg about z, sets it down and lets go; its
  grasp waits above the block until the arm has caught up with the controller's target (`settle`), as
  does every grasp of a block on the cabinet's shelf (`ExpertState.settle_hover`).
- Fixtures are grasped (drawer bar, slider handle, switch handle) and moved; the button is pressed
  with closed fingers, pads 1.8 cm below the cap's top.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from rftf_jax.envs import layouts
from rftf_jax.envs.playtable import SLIDER_MIDDLE, SURFACES, EnvConfig, EnvState
from rftf_jax.envs.scripted import grasp_yaw, servo_action, wrap_angle
from rftf_jax.tasks import symbolic

__all__ = [
    "ExpertConfig",
    "ExpertState",
    "PROGRAM_NAMES",
    "TASK_PROGRAM",
    "as_policy",
    "expert_act",
    "expert_init",
    "placing",
    "done",
]

ROBOT, TABLE, SLIDER, DRAWER = (SURFACES.index(s) for s in ("robot", "table", "slider", "drawer"))
BLOCK_COLS = np.array([SURFACES.index(c) for c in ("red", "blue", "pink")])

# Reference points and yaws a waypoint can name.
TCP0, BLOCK, BLOCK0, GOAL_A, GOAL_B, HANDLE0 = range(6)
YAW0, GRASP, PLACE, FIXTURE = range(4)
OPEN, CLOSE = 1.0, -1.0

CARRY_Z = 0.6  # tcp height while carrying a block (its bottom clears every block top)
# x 0.02 m a step. At 0.3 a block lifted near the reach edge (x ~0.3) slid out of the pads along its
# long axis in the first 10 steps of the carry (docs/experts.md); a carry may then take 200 steps.
CARRY_SPEED = 0.15
CARRY_MAX = 200
LIFT_UP = 0.12  # lift height above the block's start
HOVER = 0.08  # approach height above a press point or handle
BLOCK_HOVER = 0.08  # approach height above a block
SPEED_RAMP = 0.1  # per step: the speed cap grows by this from 0 at each phase start (smooth accelerations)
PUSH_GAP = 0.025  # gap between the pads and the block face before a push
PUSH_TRAVEL = 0.15
INTO_Y = -0.31  # push_into_drawer pushes the block to this y, past the table's front edge (-0.21)
DRAWER_TRAVEL = 0.2
DRAWER_CLOSE_TRAVEL = 0.18
SLIDER_TRAVEL = 0.2
SWITCH_TRAVEL = 0.07
DRAWER_APPROACH_DY = -0.012  # keeps the +y pad clear of the table's front edge on the way down
YAW_TOL = 0.03
HOLD_OFF_MAX = 0.06  # a larger tcp-block offset means the block is not really in the hand
BIG = 10_000
LEAVE_STEPS = 25  # at most this many steps to let go of a fixture a chain's last subtask left in the hand
LEAVE_MIN = 6  # ... and at least these (the pads open)
SWITCH_LEAVE_DY = -0.06  # off the switch handle towards the robot (up or down, the pads stay on it)
# Drags (pushes, push_into_drawer) hold the block 1.5 cm up and slide it at 0.005 m a step: lower and
# faster, the table's friction pulled it back along the pads and out of them (docs/experts.md).
DRAG_DZ = 0.015
DRAG_SPEED = 0.25
# A vertical hand reaches x ~0.36 at the table; a drag right that ends beyond TILT_FROM_X leans the
# hand by TILT rad about its finger axis, wrist back, so the fingers reach ~10 cm further.
TILT = 0.8
TILT_FROM_X = 0.36
SWITCH_TILT_FROM_X = 0.15  # the switch_down handle's x beyond which the hand leans
# A block on the shelf farther than SHELF_LEAN_FROM (m, in the plane) from the arm's base (scenes/panda.xml)
# lies beyond a vertical hand's reach at the shelf's height (B, C: the tcp stopped 4 cm short): the grasp
# leans the hand by SHELF_TILT rad about its finger axis, fingertips towards the block.
ROBOT_BASE_XY = (-0.34, -0.46)
SHELF_LEAN_FROM = 0.74
SHELF_TILT = 0.6
# place_in_slider's shelf spots farther than this from the arm's base (the outer right spot in B, 0.82 m,
# and C, 0.80 m) lost blocks from the pads on the way down or past the board's end (docs/experts.md,
# session 16): they are chosen only when clearer of the other blocks by SHELF_FAR_PENALTY (m).
SHELF_PLACE_REACH = 0.79
SHELF_FAR_PENALTY = 0.05
# A vertical hand carrying a block stops ~0.77 m from the arm's base in the plane (tcp at z 0.53-0.6).
# A stack base beyond that stalled the carry at the edge of the reach, where the block crept along the
# pads and out of them (C, D: bases at 0.78-0.79 m; docs/experts.md, session 22). The goal is pulled
# back towards the arm to STACK_REACH, by no more than keeps the top block's centre STACK_EDGE_MARGIN
# inside the base's top face.
STACK_REACH = 0.755
STACK_EDGE_MARGIN = 0.01


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Expert options. The defaults are noise-free (for measuring).

    Attributes:
      action_noise: std of Gaussian noise added to the 6 motion dims of every action (then clipped).
      timing_jitter: each waypoint's minimum steps grow by a per-episode random 0..timing_jitter.
      goal_jitter: std (m) of a per-episode random xy offset added to the approach goals.
      push_style: "drag" (grasp the block and slide it 15 cm along the table, then let go) or "side"
        (closed fingers beside the block push it; the arm's reach limits this near x = 0.33).
      slider_side: "free" (the side the door leaves open) or "symbolic" (CALVIN's effect) for
        place_in_slider.
      servo_gain: proportional gain of the position servo (`servo_action`'s `gain`): full speed until
        0.02 / gain m from the goal, then a geometric approach. Gain 1 (reach the goal in one step)
        makes the arm chatter by 2 cm near the edge of its reach (x > 0.25 on the table); 0.4 settles.
      shelf_lean: lean the hand for a block on the shelf beyond SHELF_LEAN_FROM (off: vertical).
      shelf_near_place: place_in_slider avoids shelf spots beyond SHELF_PLACE_REACH unless they are
        clearer of the other blocks by SHELF_FAR_PENALTY (off: the clearest spot wherever it is).
      into_legs: push_into_drawer's drag goes along x to the drawer's x, then over the table's edge
        (off: one straight slide).
      into_turn: with `into_legs`, the hand turns the held block before the leg over the edge so that
        a pad pushes it (finger axis along y); off: the grasp's yaw throughout.
      env_config: the env's EnvConfig (action scales).
    """

    action_noise: float = 0.0
    timing_jitter: int = 0
    goal_jitter: float = 0.0
    slider_side: str = "free"
    push_style: str = "drag"
    servo_gain: float = 0.4
    shelf_lean: bool = True
    shelf_near_place: bool = True
    into_legs: bool = True
    into_turn: bool = True
    env_config: EnvConfig = EnvConfig()


# --------------------------------------------------------------------------------------------------
# Programs: (ref, offset, yaw, gripper, speed, tol, min_steps, max_steps, steer, settle)
# steer: MEASURE: the block's offset in the hand (tcp - block) is recorded while it is held; SHIFTED: the
# goal is where the *held block* should go, so the tcp goal is shifted by the last recorded offset and a
# block that slid in the pads still lands on target. (Shifting by the live offset instead feeds back: a
# block that slips against the motion moves the goal further on, and the tcp runs away from it.)
NO_STEER, MEASURE, SHIFTED = 0, 1, 2
# settle: the waypoint is reached only once the controller's target is also within SETTLE_TOL of the tcp.
# The env's target runs up to `max_lead` ahead of a lagging arm; near the edge of the reach the arm
# lags ~4 cm, so a hover "reached" in passing overshoots by that much and the descent that follows
# lands a finger on the block's top (docs/experts.md, session 10).
SETTLE_TOL = 0.01
# A block on the cabinet's shelf (y 0.05-0.12, the back of the reach) is approached with the target
# ~5 cm ahead of the arm: a hover reached in passing overshot by 3 cm and the descent swept the block
# along the shelf. Programs that begin with a block grasp settle their hover there (docs/experts.md,
# session 11).
SHELF_SETTLE_PROGRAMS = ("lift", "place", "push_drag", "into_drag", "into_drag_turn")


def _wp(
    ref,
    off=(0.0, 0.0, 0.0),
    yaw=GRASP,
    grip=OPEN,
    speed=1.0,
    tol=0.01,
    min_steps=0,
    max_steps=60,
    steer=NO_STEER,
    settle=False,
):
    return (ref, tuple(off), yaw, grip, speed, tol, min_steps, max_steps, steer, settle)


def _hold(ref, off=(0.0, 0.0, 0.0), yaw=GRASP, grip=OPEN, steer=NO_STEER):
    return _wp(ref, off, yaw, grip, max_steps=BIG, steer=steer)


def _grasp_block(settle=False, descent_speed=0.5, descent_max=30):
    """Hover above the block, go down onto it, close the pads."""
    return [
        _wp(BLOCK, (0, 0, BLOCK_HOVER), tol=0.01, max_steps=60, settle=settle),
        _wp(BLOCK, (0, 0, 0), speed=descent_speed, tol=0.006, min_steps=4, max_steps=descent_max),
        _wp(BLOCK0, (0, 0, 0), grip=CLOSE, min_steps=15, max_steps=15, tol=1.0),
    ]


_GRASP_BLOCK = _grasp_block()
# A rotation grasps with the hand turned 45 deg from its rest yaw, where near the reach edge the arm
# lags most: it settles above the block and goes down at half the speed. (The same for every block
# grasp made the single-task table better, 417 -> 423 of 432, but CALVIN's chains worse, 4.115 ->
# 3.927 on the 96 in D: docs/experts.md, session 10.)
_GRASP_BLOCK_TURNED = _grasp_block(settle=True, descent_speed=0.25, descent_max=40)
_LIFT = [
    *_GRASP_BLOCK,
    _wp(BLOCK0, (0, 0, 0.03), grip=CLOSE, speed=0.25, max_steps=20),
    _wp(BLOCK0, (0, 0, LIFT_UP), grip=CLOSE, speed=0.5, max_steps=40),
]
CARRY_PHASE = len(_LIFT)  # first waypoint after the lift: where a held-block start begins


def _place(dz):
    """Lift, carry above GOAL_A, lower the block to `dz` above GOAL_A, let go, back off."""
    return [
        *_LIFT,
        _wp(GOAL_B, yaw=PLACE, grip=CLOSE, speed=CARRY_SPEED, tol=0.015, max_steps=CARRY_MAX, steer=MEASURE),
        _wp(GOAL_A, (0, 0, dz), yaw=PLACE, grip=CLOSE, speed=0.5, tol=0.006, max_steps=40, steer=SHIFTED),
        _wp(GOAL_A, (0, 0, dz), yaw=PLACE, grip=OPEN, tol=1.0, min_steps=10, max_steps=10, steer=SHIFTED),
        _wp(GOAL_A, (0, 0, 0.1), yaw=PLACE, grip=OPEN, max_steps=30, steer=SHIFTED),
        _hold(GOAL_A, (0, 0, 0.1), yaw=PLACE, steer=SHIFTED),
    ]


def _push(grip=CLOSE, yaw=YAW0):
    return [
        _wp(GOAL_A, (0, 0, HOVER), yaw=yaw, grip=grip, max_steps=60),
        _wp(GOAL_A, yaw=yaw, grip=grip, speed=0.6, tol=0.006, max_steps=30),
        _wp(GOAL_B, yaw=yaw, grip=grip, speed=0.4, tol=0.008, max_steps=60),
        _wp(GOAL_B, (0, 0, HOVER), yaw=yaw, grip=grip, max_steps=30),
        _hold(GOAL_B, (0, 0, HOVER), yaw=yaw, grip=grip),
    ]


def _drag(*legs, yaws=None):
    """Grasp the block, lift it DRAG_DZ, slide it through the `legs` (refs, in order), set it down at
    the last, let go, back off. `yaws` (one per leg; default GRASP): the hand turns the held block to a
    leg's yaw where that leg starts."""
    yaws = yaws or (GRASP,) * len(legs)
    slide, at, yaw = [], BLOCK0, GRASP
    for r, y in zip(legs, yaws, strict=True):
        if y != yaw:
            slide.append(_wp(at, (0, 0, DRAG_DZ), yaw=y, grip=CLOSE, speed=0.5, tol=0.008, max_steps=50))
        slide.append(_wp(r, (0, 0, DRAG_DZ), yaw=y, grip=CLOSE, speed=DRAG_SPEED, tol=0.008, max_steps=80))
        at, yaw = r, y
    return [
        *_GRASP_BLOCK,
        _wp(BLOCK0, (0, 0, DRAG_DZ), grip=CLOSE, speed=0.5, tol=0.005, max_steps=10),
        *slide,
        _wp(at, (0, 0, 0.0), yaw=yaw, grip=CLOSE, speed=0.5, tol=0.005, max_steps=8),
        _wp(at, yaw=yaw, grip=OPEN, tol=1.0, min_steps=10, max_steps=10),
        _wp(at, (0, 0, HOVER), yaw=yaw, max_steps=30),
        _hold(at, (0, 0, HOVER), yaw=yaw),
    ]


def _fixture(move, approach=(0.0, 0.0, 0.0), retreat=(0.0, 0.0, HOVER), speed=0.5, close_steps=10):
    """Grasp a handle at HANDLE0 (+ approach offset), move it by `move`, let go, back off by `retreat`.
    `close_steps` of closing before the move and its `speed` cap: see switch_up."""
    ax, ay, az = approach
    mx, my, mz = move
    rx, ry, rz = retreat
    return [
        _wp(HANDLE0, (ax, ay, az + HOVER), yaw=FIXTURE, max_steps=70),
        _wp(HANDLE0, (ax, ay, az), yaw=FIXTURE, speed=0.6, tol=0.006, max_steps=30),
        _wp(
            HANDLE0, (0, 0, 0), yaw=FIXTURE, grip=CLOSE, tol=1.0, min_steps=close_steps, max_steps=close_steps
        ),
        _wp(HANDLE0, (mx, my, mz), yaw=FIXTURE, grip=CLOSE, speed=speed, tol=0.01, max_steps=60),
        _wp(HANDLE0, (mx, my, mz), yaw=FIXTURE, grip=OPEN, tol=1.0, min_steps=12, max_steps=12),
        _wp(HANDLE0, (mx + rx, my + ry, mz + rz), yaw=FIXTURE, max_steps=30),
        _hold(HANDLE0, (mx + rx, my + ry, mz + rz), yaw=FIXTURE),
    ]


_BUTTON_PRESS_DZ = 0.012 + 0.0115 - 0.018  # pads 1.8 cm below the cap's top (cap centre + this)

PROGRAMS: dict[str, list] = {
    "lift": [*_LIFT, _hold(BLOCK0, (0, 0, LIFT_UP), grip=CLOSE)],
    "place": _place(0.012),
    "rotate": [
        *_GRASP_BLOCK_TURNED,
        _wp(BLOCK0, (0, 0, 0.015), grip=CLOSE, speed=0.5, max_steps=12),
        _wp(BLOCK0, (0, 0, 0.015), yaw=PLACE, grip=CLOSE, tol=0.006, min_steps=20, max_steps=50),
        _wp(BLOCK0, (0, 0, 0.003), yaw=PLACE, grip=CLOSE, speed=0.5, tol=0.005, max_steps=12),
        _wp(BLOCK0, (0, 0, 0.003), yaw=PLACE, grip=OPEN, tol=1.0, min_steps=10, max_steps=10),
        _wp(BLOCK0, (0, 0, 0.1), yaw=PLACE, max_steps=30),
        _hold(BLOCK0, (0, 0, 0.1), yaw=PLACE),
    ],
    "push_side": _push(),
    # closed pads, finger axis across the push (open, they let a centred block pass between them:
    # 1 of 8 on the CPU, 2-8% on an H100; closed, 17 of 24 over A-D on the CPU; docs/experts.md)
    "push_into": _push(CLOSE, PLACE),
    "push_drag": _drag(GOAL_A),
    # push_into_drawer from far along x: along x to the drawer's x (GOAL_B) first, then over the edge
    "into_drag": _drag(GOAL_B, GOAL_A),
    "into_drag_turn": _drag(GOAL_B, GOAL_A, yaws=(GRASP, PLACE)),
    "drawer_open": _fixture((0, -DRAWER_TRAVEL, 0), (0, DRAWER_APPROACH_DY, 0)),
    "drawer_close": _fixture((0, DRAWER_CLOSE_TRAVEL, 0), (0, DRAWER_APPROACH_DY, 0)),
    "slider_left": _fixture((-SLIDER_TRAVEL, 0, 0)),
    "slider_right": _fixture((SLIDER_TRAVEL, 0, 0)),
    # the open pads straddle the switch handle in x; backing off towards the robot keeps them off it
    # Lifting the switch handle at 0.5 after 10 steps of closing slipped it out of the pads after
    # 1 cm in scenes B and C (0 of 4); closing 16 steps and lifting at half speed: 16 of 16 in A-D.
    "switch_up": _fixture((0, 0, SWITCH_TRAVEL), retreat=(0, -0.06, 0), speed=0.25, close_steps=16),
    "switch_down": _fixture((0, 0, -SWITCH_TRAVEL), retreat=(0, -0.06, 0)),
    "button": [
        _wp(HANDLE0, (0, 0, HOVER), yaw=YAW0, grip=CLOSE, max_steps=60),
        _wp(HANDLE0, (0, 0, _BUTTON_PRESS_DZ), yaw=YAW0, grip=CLOSE, tol=0.004, min_steps=8, max_steps=20),
        _wp(HANDLE0, (0, 0, HOVER), yaw=YAW0, grip=CLOSE, max_steps=25),
        _hold(HANDLE0, (0, 0, HOVER), yaw=YAW0, grip=CLOSE),
    ],
}
PROGRAM_NAMES = tuple(PROGRAMS)
# `ExpertState.settle_hover` settles waypoint 0 of these programs: it must be their block hover.
assert all(PROGRAMS[p][0] == _GRASP_BLOCK[0] for p in SHELF_SETTLE_PROGRAMS)
_SHELF_SETTLE_IDS = np.array([PROGRAM_NAMES.index(p) for p in SHELF_SETTLE_PROGRAMS], np.int32)
N_WAYPOINTS = max(len(p) for p in PROGRAMS.values())


def _program_tables():
    n_p = len(PROGRAMS)
    ref = np.zeros((n_p, N_WAYPOINTS), np.int32)
    off = np.zeros((n_p, N_WAYPOINTS, 3), np.float32)
    yaw = np.zeros((n_p, N_WAYPOINTS), np.int32)
    grip = np.zeros((n_p, N_WAYPOINTS), np.float32)
    speed = np.zeros((n_p, N_WAYPOINTS), np.float32)
    tol = np.zeros((n_p, N_WAYPOINTS), np.float32)
    mins = np.zeros((n_p, N_WAYPOINTS), np.int32)
    maxs = np.zeros((n_p, N_WAYPOINTS), np.int32)
    steer = np.zeros((n_p, N_WAYPOINTS), np.int32)
    settle = np.zeros((n_p, N_WAYPOINTS), bool)
    for p, prog in enumerate(PROGRAMS.values()):
        prog = prog + [prog[-1]] * (N_WAYPOINTS - len(prog))  # pad with the final hold
        for w, (r, o, y, g, s, t, mn, mx, st, se) in enumerate(prog):
            ref[p, w], off[p, w], yaw[p, w], grip[p, w] = r, o, y, g
            speed[p, w], tol[p, w], mins[p, w], maxs[p, w], steer[p, w], settle[p, w] = s, t, mn, mx, st, se
    return ref, off, yaw, grip, speed, tol, mins, maxs, steer, settle


_TABLES = _program_tables()
_N_STEPS = np.array([len(p) for p in PROGRAMS.values()], np.int32)

# Per task: program, named block (-1: chosen at init), direction (+1 / -1: push x, rotate sign),
# kind (how the goals are made).
K_LIFT, K_ROTATE, K_PUSH, K_FIXTURE, K_SLIDER_PLACE, K_DRAWER_PLACE, K_STACK, K_UNSTACK, K_INTO = range(9)


def _task_table():
    prog, block, sign, kind, handle = [], [], [], [], []
    names = symbolic.TASK_NAMES
    for name in names:
        p, b, s, k, h = "lift", -1, 0.0, K_LIFT, 0
        for c, color in enumerate(("red", "blue", "pink")):
            if f"_{color}_" in name:
                b = c
        if name.startswith("rotate_"):
            p, k, s = "rotate", K_ROTATE, (-1.0 if name.endswith("right") else 1.0)
        elif name.startswith("push_") and name != "push_into_drawer":
            p, k, s = "push_drag", K_PUSH, (1.0 if name.endswith("right") else -1.0)
        elif name.startswith("lift_"):
            p, k = "lift", K_LIFT
        elif name == "move_slider_left":
            p, k, h = "slider_left", K_FIXTURE, 1
        elif name == "move_slider_right":
            p, k, h = "slider_right", K_FIXTURE, 1
        elif name == "open_drawer":
            p, k, h = "drawer_open", K_FIXTURE, 0
        elif name == "close_drawer":
            p, k, h = "drawer_close", K_FIXTURE, 0
        elif name == "turn_on_lightbulb":
            p, k, h = "switch_up", K_FIXTURE, 3
        elif name == "turn_off_lightbulb":
            p, k, h = "switch_down", K_FIXTURE, 3
        elif name in ("turn_on_led", "turn_off_led"):
            p, k, h = "button", K_FIXTURE, 2
        elif name == "place_in_slider":
            p, k = "place", K_SLIDER_PLACE
        elif name == "place_in_drawer":
            p, k = "place", K_DRAWER_PLACE
        elif name == "stack_block":
            p, k = "place", K_STACK
        elif name == "unstack_block":
            p, k = "place", K_UNSTACK
        elif name == "push_into_drawer":
            p, k = "push_into", K_INTO
        else:  # pragma: no cover
            raise AssertionError(name)
        prog.append(PROGRAM_NAMES.index(p))
        block.append(b)
        sign.append(s)
        kind.append(k)
        handle.append(h)
    return (np.array(prog, np.int32), np.array(block, np.int32), np.array(sign, np.float32),
            np.array(kind, np.int32), np.array(handle, np.int32))  # fmt: skip


TASK_PROGRAM, TASK_BLOCK, TASK_SIGN, TASK_KIND, TASK_HANDLE = _task_table()
# Block half extents per scene [4, 3, 3] (global scene ids A..D).
_BLOCK_HALF = np.stack([layouts.layout(s).block_half_sizes for s in layouts.SCENES]).astype(np.float32)
BLOCK_HEIGHT = 2 * float(_BLOCK_HALF[0, 0, 2])


@struct.dataclass
class ExpertState:
    """Per-episode expert memory.

    Attributes:
      program: [] int32 index into PROGRAM_NAMES.
      phase: [] int32 waypoint index in the task's program.
      t_phase: [] int32 steps spent in the current phase.
      block: [] int32 the block the task works on (0 red, 1 blue, 2 pink).
      refs: [6, 3] reference points TCP0, BLOCK (overwritten live), BLOCK0, GOAL_A, GOAL_B, HANDLE0.
      yaws: [4] reference yaws YAW0, GRASP, PLACE, FIXTURE.
      extra_wait: [N_WAYPOINTS] int32 per-episode timing jitter added to each waypoint's min steps.
      goal_noise: [3] per-episode offset added to the approach goals.
      hold_off: [3] tcp minus block position when the block was last measured in the hand (its
        start offset if held at init, else 0): SHIFTED waypoints add it to their tcp goal.
      leave: [3] where the tcp backs off to, open, before the program starts, when the episode began
        with the pads closed on no block: in a chain the next subtask begins the moment the last
        one's rule fires, with the pads still on a handle or button.
      leave_steps: [] int32 steps of that left (0: none, or done).
      pitch: [] the hand's lean (rad) about its finger axis for the whole program (0: vertical).
      settle_hover: [] bool, the first waypoint (the hover above the block) settles whatever the
        program's table says: set for a block grasped from the cabinet's shelf.
    """

    program: jax.Array
    phase: jax.Array
    t_phase: jax.Array
    block: jax.Array
    refs: jax.Array
    yaws: jax.Array
    extra_wait: jax.Array
    goal_noise: jax.Array
    hold_off: jax.Array
    leave: jax.Array
    leave_steps: jax.Array
    pitch: jax.Array
    settle_hover: jax.Array


def _only_robot(c):
    return c[:, ROBOT] & ~jnp.any(c[:, 1:], axis=1)


def _first(mask, score=None):
    """Index of the best True entry of a [3] mask (highest score, else the first), 0 if none."""
    score = jnp.zeros(mask.shape) if score is None else score
    return jnp.argmax(jnp.where(mask, score, -1e9))


def _stack_pull_back(base_pos, base_half, base_yaw):
    """[2] xy shift of a stack goal above a base block at `base_pos` ([3]; half extents [3], yaw [])
    that brings it within STACK_REACH of the arm's base: towards the arm, at most as far as the ray
    from the base's centre runs inside its top face, less STACK_EDGE_MARGIN."""
    radial = base_pos[:2] - jnp.asarray(ROBOT_BASE_XY)
    dist = jnp.linalg.norm(radial)
    u = radial / jnp.maximum(dist, 1e-6)
    c, s = jnp.cos(base_yaw), jnp.sin(base_yaw)
    u_local = jnp.abs(jnp.stack([c * u[0] + s * u[1], -s * u[0] + c * u[1]]))
    inside = jnp.min(base_half[:2] / jnp.maximum(u_local, 1e-6))
    pull = jnp.clip(dist - STACK_REACH, 0.0, jnp.maximum(inside - STACK_EDGE_MARGIN, 0.0))
    return -u * pull


def expert_init(
    key: jax.Array, task_id: jax.Array, env_state: EnvState, config: ExpertConfig = ExpertConfig()
):
    """The expert's memory at the start of an episode of task `task_id` (may be traced)."""
    info = env_state.info
    task_id = jnp.asarray(task_id, jnp.int32)
    kind = jnp.asarray(TASK_KIND)[task_id]
    sign = jnp.asarray(TASK_SIGN)[task_id]
    named = jnp.asarray(TASK_BLOCK)[task_id]
    c = info.contacts
    pos = info.block_pos
    half = jnp.asarray(_BLOCK_HALF)[env_state.scene_id]  # [3, 3]
    yaw_b = info.block_euler[:, 2]
    tcp0 = info.tcp_pos
    yaw0 = env_state.target_euler[2]

    held = _only_robot(c)
    any_held = jnp.any(held)
    on_table = c[:, TABLE] & ~c[:, ROBOT]
    only_table = c[:, TABLE] & ~jnp.any(jnp.delete(c, TABLE, axis=1), axis=1)
    on_blocks = jnp.any(c[:, BLOCK_COLS], axis=1) & ~c[:, TABLE] & ~c[:, SLIDER] & ~c[:, DRAWER]

    # Pairwise xy distances, for choosing a stack base.
    dxy = jnp.linalg.norm(pos[:, None, :2] - pos[None, :, :2], axis=-1) + jnp.eye(3) * 1e3
    base_dist = jnp.where(on_table[None, :], dxy, 1e3)  # [top, base]
    nearest_base = jnp.argmin(base_dist, axis=1)
    nearest_dist = jnp.min(base_dist, axis=1)

    # Which block.
    chosen_place = jnp.where(any_held, jnp.argmax(held), _first(on_table | c[:, SLIDER] | c[:, DRAWER]))
    stack_top = jnp.where(any_held, jnp.argmax(held), _first(on_table, -nearest_dist))
    unstack_top = _first(on_blocks | jnp.any(c[:, BLOCK_COLS], axis=1), pos[:, 2])
    into_block = _first(only_table | on_table)
    block = jnp.select(
        [named >= 0, kind == K_STACK, kind == K_UNSTACK, kind == K_INTO],
        [named, stack_top, unstack_top, into_block],
        chosen_place,
    ).astype(jnp.int32)
    b_pos = pos[block]
    b_half = half[block]
    b_yaw = yaw_b[block]

    # Yaws.
    lay = env_state.obs.layout.reshape(4, 3)
    rot = sign * jnp.pi / 2
    yaw_grasp = jnp.where(kind == K_ROTATE, grasp_yaw(b_yaw, yaw0 - rot / 2), grasp_yaw(b_yaw, yaw0))
    yaw_grasp = jnp.where(held[block], yaw0, yaw_grasp)
    base = nearest_base[block]
    # push_into_drawer's end: past the table's front edge, x kept within 5 cm of the drawer's middle
    into_target = jnp.stack([jnp.clip(b_pos[0], lay[0, 0] - 0.05, lay[0, 0] + 0.05), INTO_Y])
    into_dir = into_target - b_pos[:2]
    yaw_across = grasp_yaw(jnp.arctan2(into_dir[1], into_dir[0]), yaw0)  # finger axis across the push
    yaw_place = jnp.select(
        [kind == K_ROTATE, kind == K_STACK, kind == K_INTO],
        [yaw_grasp + rot, grasp_yaw(yaw_b[base], yaw_grasp), yaw_across],
        yaw_grasp,
    )
    handle_id = jnp.asarray(TASK_HANDLE)[task_id]
    handle0 = lay[handle_id]
    yaw_fixture = jnp.where(handle_id == 0, grasp_yaw(0.0, yaw0), grasp_yaw(jnp.pi / 2, yaw0))

    # Goals. GOAL_A: where the block (or the pads) should end up; GOAL_B: the carry / push end point.
    ext_x = jnp.abs(b_half[0] * jnp.cos(b_yaw)) + jnp.abs(b_half[1] * jnp.sin(b_yaw))
    push_start = b_pos + jnp.array([-1.0, 0.0, 0.0]) * sign * (ext_x + PUSH_GAP) + jnp.array([0, 0, -0.005])
    push_end = push_start + jnp.array([1.0, 0.0, 0.0]) * sign * PUSH_TRAVEL

    slider_left = info.slider > SLIDER_MIDDLE
    right_side = slider_left if config.slider_side == "free" else ~slider_left
    # Candidate spots on the chosen half of the shelf board (x within 0.25 of shelf_center_x), the one
    # farthest from the other blocks; the outer ones keep the longest block (8 cm) 3 cm inside the board.
    spots = jnp.array([0.13, 0.08, 0.18])
    cand_x = info.shelf_center_x + jnp.where(right_side, spots, -spots)
    cand = jnp.stack([cand_x, jnp.full(3, 0.085), jnp.full(3, layouts.SHELF_TOP_Z + half[block, 2])], -1)
    others = jnp.arange(3) != block
    d_c = jnp.linalg.norm(cand[:, None, :2] - pos[None, :, :2], axis=-1)
    d_c = jnp.min(jnp.where(others[None, :], d_c, 1e3), axis=1)
    far_spot = jnp.linalg.norm(cand[:, :2] - jnp.asarray(ROBOT_BASE_XY), axis=-1) > SHELF_PLACE_REACH
    far_spot = far_spot & config.shelf_near_place
    score = d_c - jnp.array([0.0, 0.01, 0.01]) - jnp.where(far_spot, SHELF_FAR_PENALTY, 0.0)
    shelf_goal = cand[jnp.argmax(score)]

    drawer_handle = lay[0]
    drawer_bottom_top = drawer_handle[2] - 0.06  # handle at mount + 0.02, bottom's top at mount - 0.04
    drawer_goal = jnp.stack(
        [drawer_handle[0], 0.5 * (drawer_handle[1] + 0.06 - 0.245), drawer_bottom_top + half[block, 2]]
    )
    stack_goal = pos[base] + jnp.array([0.0, 0.0, BLOCK_HEIGHT])
    stack_goal = stack_goal.at[:2].add(_stack_pull_back(pos[base], half[base], yaw_b[base]))
    table_dx = jnp.where(b_pos[0] > 0.12, -0.11, 0.11)
    unstack_goal = jnp.stack([b_pos[0] + table_dx, b_pos[1], layouts.TABLE_TOP_Z + half[block, 2]])
    place_goal = jnp.select(
        [kind == K_SLIDER_PLACE, kind == K_STACK, kind == K_UNSTACK],
        [shelf_goal, stack_goal, unstack_goal],
        drawer_goal,
    )
    carry = place_goal.at[2].set(CARRY_Z)
    # push_into_drawer: closed fingers push the block from behind over the table's front edge, towards
    # a point above the drawer (x kept inside the drawer's width).
    into_len = jnp.linalg.norm(into_dir)
    d_xy = into_dir / (into_len + 1e-9)
    u = jnp.stack([jnp.cos(b_yaw), jnp.sin(b_yaw)])
    ext_d = jnp.abs(b_half[0] * (d_xy @ u)) + jnp.abs(b_half[1] * (d_xy[0] * -u[1] + d_xy[1] * u[0]))
    into_start = jnp.concatenate([b_pos[:2] - d_xy * (ext_d + PUSH_GAP), b_pos[2:] - 0.005])
    into_end = into_start + jnp.concatenate([d_xy * into_len, jnp.zeros(1)])

    is_push = kind == K_PUSH
    is_into = kind == K_INTO
    program = jnp.asarray(TASK_PROGRAM)[task_id]
    if config.push_style == "side":
        goal_a = jnp.where(is_push, push_start, place_goal)
        goal_b = jnp.where(is_push, push_end, carry)
        program = jnp.where(is_push, PROGRAM_NAMES.index("push_side"), program)
        goal_a = jnp.where(is_into, into_start, goal_a)
        goal_b = jnp.where(is_into, into_end, goal_b)
    elif config.push_style == "drag":
        drag_end = b_pos + jnp.stack([sign * PUSH_TRAVEL, 0.0, 0.0])
        goal_a = jnp.where(is_push, drag_end, place_goal)
        goal_b = carry
        # into the drawer the same way: slid over the table's front edge, let go above the drawer; a
        # block far from the drawer's x goes along x first (one diagonal slide lost 6 of 16 such
        # blocks from the pads in C and D; docs/experts.md, session 13)
        goal_a = jnp.where(is_into, jnp.concatenate([into_target, b_pos[2:]]), goal_a)
        goal_b = jnp.where(is_into, b_pos.at[0].set(into_target[0]), goal_b)
        turn = config.into_legs and config.into_turn
        into_prog = "into_drag_turn" if turn else "into_drag" if config.into_legs else "push_drag"
        # leg 2 runs along -y: the hand turns the block so that its finger axis runs along y and the
        # back pad pushes it (across the motion, friction alone held it and it slid out of the pads;
        # docs/experts.md, session 14); of the two such yaws, the one nearer the task's starting yaw
        yaw_place = jnp.where(is_into & turn, grasp_yaw(0.0, yaw0), yaw_place)
        program = jnp.where(is_into, PROGRAM_NAMES.index(into_prog), program)
    else:
        raise ValueError(f"push_style must be 'drag' or 'side', got {config.push_style!r}")

    # Pushing right beyond the reach of a vertical hand: lean it about its finger axis so the wrist
    # stays back (pitch p gives the tool's z axis the horizontal part -sin(p) * (cos yaw, sin yaw), so
    # the sign follows the grasp yaw). A block lying across (finger axis along x) would lean sideways.
    # (Only a drag: the side push's closed fingers are not aligned with the grasp yaw.)
    far = is_push & (sign > 0) & (b_pos[0] + PUSH_TRAVEL > TILT_FROM_X) & (jnp.abs(jnp.cos(yaw_grasp)) > 0.5)
    far = far & (config.push_style == "drag")
    pitch = jnp.where(far, -TILT * jnp.sign(jnp.cos(yaw_grasp)), 0.0)
    # The switch handle on the desk's right (scenes A, D: x 0.3), high while the bulb is on, lies beyond
    # a vertical hand's reach: lean away from the robot (+y; the finger axis is along x there). On the
    # left (B, C) leaning made it worse.
    far_switch = (program == PROGRAM_NAMES.index("switch_down")) & (handle0[0] > SWITCH_TILT_FROM_X)
    pitch = jnp.where(far_switch, -TILT * jnp.sign(jnp.sin(yaw_fixture)), pitch).astype(jnp.float32)
    settle_hover = jnp.isin(program, _SHELF_SETTLE_IDS) & c[block, SLIDER] & ~held[block]
    # A far block on the shelf: lean the fingertips along the base-to-block direction d, as far as the
    # grasp yaw allows (the lean moves them along (cos yaw, sin yaw); its sign picks the way along d).
    reach = b_pos[:2] - jnp.asarray(ROBOT_BASE_XY)
    lean_dir = jnp.stack([jnp.cos(yaw_grasp), jnp.sin(yaw_grasp)]) @ reach
    far_shelf = settle_hover & (jnp.linalg.norm(reach) > SHELF_LEAN_FROM) & config.shelf_lean
    pitch = jnp.where(far_shelf, -SHELF_TILT * jnp.sign(lean_dir), pitch).astype(jnp.float32)
    refs = jnp.stack([tcp0, b_pos, b_pos, goal_a, goal_b, handle0])
    yaws = jnp.stack([yaw0, yaw_grasp, yaw_place, yaw_fixture])
    k_wait, k_goal = jax.random.split(key)
    extra_wait = jax.random.randint(k_wait, (N_WAYPOINTS,), 0, config.timing_jitter + 1)
    goal_noise = config.goal_jitter * jax.random.normal(k_goal, (3,)) * jnp.array([1.0, 1.0, 0.0])
    # Pads closed on nothing held: a handle, the button or a pushed block (a chain's previous subtask).
    # Off the switch towards the robot (up or down, the open pads would still hook it), else up.
    on_fixture = (env_state.last_gripper < 0) & ~any_held
    near_switch = jnp.linalg.norm(tcp0[:2] - lay[3, :2]) < 0.08
    back = jnp.where(near_switch, jnp.array([0.0, SWITCH_LEAVE_DY, 0.0]), jnp.array([0.0, 0.0, HOVER]))
    leave = tcp0 + back
    uses_lift = program == PROGRAM_NAMES.index("place")
    at_carry = uses_lift & held[block] & (kind != K_UNSTACK)
    phase0 = jnp.where(at_carry, CARRY_PHASE, 0)
    # A block lifted with the hand leaned (a far shelf block) turns with the hand: straightening it
    # for the carry tipped the block by the lean in the pads, and a tipped block fell off its stack
    # (docs/experts.md, session 16). Carry and set it down with the hand as it is.
    pitch = jnp.where(at_carry, env_state.target_euler[1], pitch).astype(jnp.float32)
    return ExpertState(
        program=program.astype(jnp.int32),
        phase=jnp.asarray(phase0, jnp.int32),
        t_phase=jnp.int32(0),
        block=block,
        refs=refs,
        yaws=yaws,
        extra_wait=extra_wait,
        goal_noise=goal_noise,
        hold_off=jnp.where(held[block], tcp0 - b_pos, 0.0),
        leave=leave,
        leave_steps=jnp.where(on_fixture, LEAVE_STEPS, 0).astype(jnp.int32),
        pitch=pitch,
        settle_hover=settle_hover,
    )


def expert_act(
    key: jax.Array,
    task_id: jax.Array,
    env_state: EnvState,
    expert_state: ExpertState,
    config: ExpertConfig = ExpertConfig(),
) -> tuple[jax.Array, ExpertState]:
    """One expert action [7] (cartesian_rel) and the updated expert memory."""
    es = expert_state
    prog = es.program
    ref_t, off_t, yaw_t, grip_t, speed_t, tol_t, min_t, max_t, steer_t, settle_t = (
        jnp.asarray(t) for t in _TABLES
    )
    w = es.phase
    info = env_state.info
    b_pos = info.block_pos[es.block]
    refs = es.refs.at[BLOCK].set(b_pos)
    # Approach waypoints (those that end above something, or the first of a program) get the jitter.
    noise = jnp.where(w <= 1, es.goal_noise, 0.0)
    # Steering (see the programs): record the held block's offset in the hand, or shift the goal by it.
    off_live = info.tcp_pos - b_pos
    held = _only_robot(info.contacts)[es.block] & (jnp.linalg.norm(off_live) < HOLD_OFF_MAX)
    hold_off = jnp.where((steer_t[prog, w] == MEASURE) & held, off_live, es.hold_off)
    shift = jnp.where(steer_t[prog, w] == SHIFTED, hold_off, 0.0)
    leaving = es.leave_steps > 0
    goal = jnp.where(leaving, es.leave, refs[ref_t[prog, w]] + off_t[prog, w] + noise + shift)
    yaw = jnp.where(leaving, es.yaws[YAW0], es.yaws[yaw_t[prog, w]])
    grip = jnp.where(leaving, OPEN, grip_t[prog, w])
    pitch = jnp.where(leaving, 0.0, es.pitch)
    action = servo_action(
        env_state, goal, yaw, grip, config.env_config, gain=config.servo_gain, goal_pitch=pitch
    )
    t_leave = LEAVE_STEPS - es.leave_steps + 1  # steps of letting go, this one included
    t_ramp = jnp.where(leaving, t_leave, es.t_phase + 1)
    speed = jnp.minimum(jnp.where(leaving, 0.5, speed_t[prog, w]), SPEED_RAMP * t_ramp.astype(jnp.float32))
    action = action.at[:3].set(jnp.clip(action[:3], -speed, speed))
    if config.action_noise > 0:
        eps = config.action_noise * jax.random.normal(key, (6,))
        action = action.at[:6].set(jnp.clip(action[:6] + eps, -1.0, 1.0))

    dist = jnp.linalg.norm(env_state.info.tcp_pos - goal)
    turn_err = jnp.maximum(  # yaw and the lean both within YAW_TOL
        jnp.abs(wrap_angle(yaw - env_state.target_euler[2])), jnp.abs(pitch - env_state.target_euler[1])
    )
    t = es.t_phase + 1
    lag = jnp.linalg.norm(env_state.target_pos - info.tcp_pos)
    settled = ~(settle_t[prog, w] | (es.settle_hover & (w == 0))) | (lag < SETTLE_TOL)
    reached = (
        (dist < tol_t[prog, w]) & settled & (turn_err < YAW_TOL) & (t >= min_t[prog, w] + es.extra_wait[w])
    )
    advance = (reached | (t >= max_t[prog, w])) & ~leaving
    last = jnp.asarray(_N_STEPS)[prog] - 1
    phase = jnp.minimum(w + advance.astype(jnp.int32), last)
    left = (dist < 0.01) & (t_leave >= LEAVE_MIN)
    new = es.replace(
        phase=phase,
        t_phase=jnp.where(advance | leaving, 0, t),
        hold_off=hold_off,
        leave_steps=jnp.where(leaving & ~left, es.leave_steps - 1, 0),
    )
    return action, new


def as_policy(config: ExpertConfig | None = None):
    """The expert (default options when `config` is None) in the policy interface of rollouts,
    demonstrations and evaluators:

        init(key, task_id, env_state) -> ExpertState
        act(key, task_id, phrasing_id, env_state, expert_state) -> (action [7], ExpertState)

    (one env; callers vmap). The expert reads privileged state, so it ignores the phrasing. Equal
    configs give the same two functions, so compilations keyed on them (the demonstration rollouts of
    `demos.generate`) are shared.
    """
    return _policy(ExpertConfig() if config is None else config)


@functools.cache
def _policy(config: ExpertConfig):
    def init(key, task_id, env_state):
        return expert_init(key, task_id, env_state, config)

    def act(key, task_id, phrasing_id, env_state, expert_state):
        del phrasing_id
        return expert_act(key, task_id, env_state, expert_state, config)

    return init, act


def placing(task_id: jax.Array, expert_state: ExpertState) -> jax.Array:
    """[] bool: the expert is past the grasp and lift of a lift-then-place program (place_in_slider,
    place_in_drawer, stack_block, push_into_drawer, unstack_block): take the success rule's
    `start_info` at the first step this is true for the tasks whose rule starts from a held block."""
    del task_id
    return (expert_state.program == PROGRAM_NAMES.index("place")) & (expert_state.phase >= CARRY_PHASE)


def done(task_id: jax.Array, expert_state: ExpertState) -> jax.Array:
    """[] bool: the expert reached its program's final (holding) waypoint."""
    del task_id
    return expert_state.phase >= jnp.asarray(_N_STEPS)[expert_state.program] - 1
