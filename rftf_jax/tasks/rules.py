"""CALVIN's 34 success rules, read off the simulator: `achieved(start_info, info) -> bool[34]`.

Each rule compares the state when the instruction was given (`start_info`) with the state now
(`info`), both `rftf_jax.envs.SceneInfo` of one env (callers vmap). Contacts come from the MJX
contact sensors (`SceneInfo.contacts`, columns in `SURFACES` order); the differences from CALVIN's
PyBullet reading are written down in docs/tasks.md.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rftf_jax.envs.playtable import DRAWER_MIDDLE, SLIDER_MIDDLE, SURFACES, SceneInfo
from rftf_jax.tasks import symbolic

ROBOT, TABLE, SLIDER, DRAWER = (SURFACES.index(s) for s in ("robot", "table", "slider", "drawer"))
BLOCK_COLS = np.array([SURFACES.index(c) for c in ("red", "blue", "pink")])
SURFACE_COLS = np.array([TABLE, SLIDER, DRAWER])
COLORS = ("red", "blue", "pink")

ROTATE_MIN = np.deg2rad(60.0)
TILT_MAX = np.deg2rad(30.0)
ROTATE_MAX_MOVE = 0.1
PUSH_MIN = 0.1
SLIDER_MIN = 0.15
DRAWER_MIN = 0.12
LIFT_MIN = 0.05
LIFT_MIN_SLIDER = 0.03
STACK_MAX_SPEED = 1.0


def _wrap(x):
    return (x + jnp.pi) % (2 * jnp.pi) - jnp.pi


def _touch_other_than_robot(contacts):
    """[3, 7] -> [3]: the block touches something other than the robot."""
    return jnp.any(jnp.delete(contacts, ROBOT, axis=1), axis=1)


def _only_robot(contacts):
    """[3, 7] -> [3]: the robot is the block's only contact."""
    return contacts[:, ROBOT] & ~_touch_other_than_robot(contacts)


def _touches_block(contacts):
    return jnp.any(contacts[:, BLOCK_COLS], axis=1)


def _touches_non_block(contacts):
    return contacts[:, ROBOT] | jnp.any(contacts[:, SURFACE_COLS], axis=1)


def achieved(start_info: SceneInfo, info: SceneInfo) -> jax.Array:
    """bool [34] in `symbolic.TASK_NAMES` order: which task rules hold between the two states."""
    s, e = start_info, info
    sc, ec = s.contacts, e.contacts
    dyaw = _wrap(e.block_euler[:, 2] - s.block_euler[:, 2])
    tilt_ok = (jnp.abs(_wrap(e.block_euler[:, 0] - s.block_euler[:, 0])) < TILT_MAX) & (
        jnp.abs(_wrap(e.block_euler[:, 1] - s.block_euler[:, 1])) < TILT_MAX
    )
    moved = jnp.linalg.norm(e.block_pos - s.block_pos, axis=-1)
    rest_end = _touch_other_than_robot(ec)
    rotate_ok = tilt_ok & (moved < ROTATE_MAX_MOVE) & rest_end
    rotate_right = rotate_ok & (dyaw < -ROTATE_MIN)
    rotate_left = rotate_ok & (dyaw > ROTATE_MIN)

    dx = e.block_pos[:, 0] - s.block_pos[:, 0]
    push_ok = _touch_other_than_robot(sc) & rest_end
    push_right = push_ok & (dx > PUSH_MIN)
    push_left = push_ok & (dx < -PUSH_MIN)

    rise = e.block_pos[:, 2] - s.block_pos[:, 2]
    held_end = _only_robot(ec)
    lift_table = (rise > LIFT_MIN) & sc[:, TABLE] & held_end
    lift_slider = (rise > LIFT_MIN_SLIDER) & sc[:, SLIDER] & held_end
    lift_drawer = (rise > LIFT_MIN) & sc[:, DRAWER] & held_end

    held_start = _only_robot(sc)
    place_slider = jnp.any(held_start & ec[:, SLIDER] & ~ec[:, ROBOT])
    place_drawer = jnp.any(held_start & ec[:, DRAWER] & ~ec[:, ROBOT])

    speed_ok = (jnp.linalg.norm(e.block_linvel, axis=-1) < STACK_MAX_SPEED) & (
        jnp.linalg.norm(e.block_angvel, axis=-1) < STACK_MAX_SPEED
    )
    stack = jnp.any(~_touches_block(sc) & _touches_block(ec) & ~_touches_non_block(ec) & speed_ok)
    unstack = jnp.any(_touches_block(sc) & ~_touches_non_block(sc) & ~_touches_block(ec))

    only_table_start = sc[:, TABLE] & ~jnp.any(jnp.delete(sc, TABLE, axis=1), axis=1)
    push_into_drawer = jnp.any(only_table_start & ec[:, DRAWER] & ~ec[:, ROBOT])

    d_slider = e.slider - s.slider
    d_drawer = e.drawer - s.drawer
    per_block = {}
    for b, c in enumerate(COLORS):
        per_block[f"rotate_{c}_block_right"] = rotate_right[b]
        per_block[f"rotate_{c}_block_left"] = rotate_left[b]
        per_block[f"push_{c}_block_right"] = push_right[b]
        per_block[f"push_{c}_block_left"] = push_left[b]
        per_block[f"lift_{c}_block_table"] = lift_table[b]
        per_block[f"lift_{c}_block_slider"] = lift_slider[b]
        per_block[f"lift_{c}_block_drawer"] = lift_drawer[b]
    rules = {
        **per_block,
        "move_slider_left": d_slider > SLIDER_MIN,
        "move_slider_right": d_slider < -SLIDER_MIN,
        "open_drawer": d_drawer > DRAWER_MIN,
        "close_drawer": d_drawer < -DRAWER_MIN,
        "place_in_slider": place_slider,
        "place_in_drawer": place_drawer,
        "stack_block": stack,
        "unstack_block": unstack,
        "turn_on_lightbulb": (s.lightbulb == 0) & (e.lightbulb == 1),
        "turn_off_lightbulb": (s.lightbulb == 1) & (e.lightbulb == 0),
        "turn_on_led": (s.led == 0) & (e.led == 1),
        "turn_off_led": (s.led == 1) & (e.led == 0),
        "push_into_drawer": push_into_drawer,
    }
    missing = set(symbolic.TASK_NAMES) ^ set(rules)
    if missing:
        raise AssertionError(f"rules and TASK_NAMES differ: {sorted(missing)}")
    return jnp.stack([jnp.asarray(rules[name], bool) for name in symbolic.TASK_NAMES])


def success(task_id: jax.Array, start_info: SceneInfo, info: SceneInfo) -> jax.Array:
    """[] bool: task `task_id` (int, may be traced) succeeded between `start_info` and `info`."""
    return achieved(start_info, info)[task_id]


def symbolic_state(info: SceneInfo) -> jax.Array:
    """int32 [8] symbolic state codes (`symbolic.encode_state` layout) read off a physical state.

    A block is "grasped" when the robot is its only contact, else in the drawer or on the shelf (left
    or right of the cabinet's middle) when it touches those, else stacked (top or bottom by height)
    when it touches another block, else on the table.
    """
    sv = symbolic.STATE_VALUES
    c = info.contacts
    grasped = _only_robot(c)
    others = info.block_pos[:, 2][None, :]  # [1, 3]
    touching = c[:, BLOCK_COLS]  # [3, 3]
    above_any = jnp.any(touching & (info.block_pos[:, 2][:, None] > others), axis=1)
    code = {name: sv["red_block"].index(name) for name in sv["red_block"]}
    loc = jnp.full(3, code["table"], jnp.int32)
    loc = jnp.where(
        touching.any(axis=1), jnp.where(above_any, code["stacked_top"], code["stacked_bottom"]), loc
    )
    on_shelf = c[:, SLIDER]
    left = info.block_pos[:, 0] < info.shelf_center_x
    loc = jnp.where(on_shelf, jnp.where(left, code["slider_left"], code["slider_right"]), loc)
    loc = jnp.where(c[:, DRAWER], code["drawer"], loc)
    loc = jnp.where(grasped, code["grasped"], loc)
    values = {
        "led": info.led.astype(jnp.int32),
        "lightbulb": info.lightbulb.astype(jnp.int32),
        "slider": jnp.where(
            info.slider > SLIDER_MIDDLE, sv["slider"].index("left"), sv["slider"].index("right")
        ),
        "drawer": jnp.where(
            info.drawer > DRAWER_MIDDLE, sv["drawer"].index("open"), sv["drawer"].index("closed")
        ),
        "red_block": loc[0],
        "blue_block": loc[1],
        "pink_block": loc[2],
        "grasped": jnp.any(grasped).astype(jnp.int32),
    }
    return jnp.stack([jnp.asarray(values[k], jnp.int32) for k in symbolic.STATE_KEYS])
