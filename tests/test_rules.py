"""Every success rule true and false on states built for it, and the symbolic reading of a state."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rftf_jax.envs import SURFACES, SceneInfo
from rftf_jax.tasks import TASK_NAMES, achieved, decode_state, symbolic_state

R, T, S, D = (SURFACES.index(s) for s in ("robot", "table", "slider", "drawer"))
BLOCK = {"red": 4, "blue": 5, "pink": 6}
_achieved = jax.jit(achieved)
_symbolic = jax.jit(symbolic_state)


def base_info(**kw) -> dict:
    """Three blocks resting on the table, everything closed and off."""
    contacts = np.zeros((3, 7), bool)
    contacts[:, T] = True
    info = dict(
        slider=0.0,
        drawer=0.0,
        button=0.0,
        switch=0.0,
        led=0,
        lightbulb=0,
        block_pos=np.array([[0.0, -0.1, 0.48], [0.15, -0.1, 0.48], [-0.15, -0.1, 0.48]]),
        block_quat=np.tile([1.0, 0, 0, 0], (3, 1)),
        block_euler=np.zeros((3, 3)),
        block_linvel=np.zeros((3, 3)),
        block_angvel=np.zeros((3, 3)),
        contacts=contacts,
        tcp_pos=np.array([0.0, -0.2, 0.6]),
        gripper_width=0.08,
        shelf_center_x=-0.095,
    )
    info.update(kw)
    return info


def to_info(d: dict) -> SceneInfo:
    return SceneInfo(**{k: jnp.asarray(v) for k, v in d.items()})


def done(start: dict, end: dict) -> set[str]:
    got = np.asarray(_achieved(to_info(start), to_info(end)))
    return {TASK_NAMES[i] for i in np.flatnonzero(got)}


def test_nothing_happens():
    assert done(base_info(), base_info()) == set()


def test_drawer_and_slider():
    assert done(base_info(), base_info(drawer=0.13)) == {"open_drawer"}
    assert done(base_info(drawer=0.2), base_info(drawer=0.07)) == {"close_drawer"}
    assert done(base_info(), base_info(drawer=0.11)) == set()
    assert done(base_info(), base_info(slider=0.16)) == {"move_slider_left"}
    assert done(base_info(slider=0.3), base_info(slider=0.1)) == {"move_slider_right"}
    assert done(base_info(), base_info(slider=0.14)) == set()


def test_lights():
    assert done(base_info(), base_info(led=1)) == {"turn_on_led"}
    assert done(base_info(led=1), base_info(led=0)) == {"turn_off_led"}
    assert done(base_info(), base_info(lightbulb=1)) == {"turn_on_lightbulb"}
    assert done(base_info(lightbulb=1), base_info(lightbulb=0)) == {"turn_off_lightbulb"}


def lifted(color: str, dz: float, also: tuple[int, ...] = ()) -> dict:
    b = list(BLOCK).index(color)
    info = base_info()
    info["block_pos"] = info["block_pos"].copy()
    info["block_pos"][b, 2] += dz
    info["contacts"] = info["contacts"].copy()
    info["contacts"][b] = False
    info["contacts"][b, R] = True
    for col in also:
        info["contacts"][b, col] = True
    return info


@pytest.mark.parametrize("color", list(BLOCK))
def test_lift_from_table(color):
    assert done(base_info(), lifted(color, 0.06)) == {f"lift_{color}_block_table"}
    assert done(base_info(), lifted(color, 0.06, also=(T,))) == set()  # still touching the table
    assert done(base_info(), lifted(color, 0.04)) == set()  # not high enough


@pytest.mark.parametrize("color", list(BLOCK))
def test_lift_from_slider_and_drawer(color):
    b = list(BLOCK).index(color)
    start = base_info()
    start["contacts"] = start["contacts"].copy()
    start["contacts"][b] = False
    start["contacts"][b, S] = True
    assert done(start, lifted(color, 0.035)) == {f"lift_{color}_block_slider"}
    assert done(start, lifted(color, 0.025)) == set()
    start["contacts"][b] = False
    start["contacts"][b, D] = True
    assert done(start, lifted(color, 0.035)) == set()  # the drawer needs 5 cm
    assert done(start, lifted(color, 0.06)) == {f"lift_{color}_block_drawer"}


@pytest.mark.parametrize("color", list(BLOCK))
@pytest.mark.parametrize("sign,side", [(-1, "right"), (1, "left")])
def test_rotate(color, sign, side):
    b = list(BLOCK).index(color)
    euler = np.zeros((3, 3))
    euler[b, 2] = sign * 1.1
    end = base_info(block_euler=euler)
    assert done(base_info(), end) == {f"rotate_{color}_block_{side}"}
    tilted = euler.copy()
    tilted[b, 0] = 0.6
    assert done(base_info(), base_info(block_euler=tilted)) == set()
    assert done(base_info(), base_info(block_euler=0.9 * euler)) == set()  # 57 deg is not enough
    held = lifted(color, 0.0)
    held["block_euler"] = euler
    assert done(base_info(), held) == set()  # must rest on something other than the robot at the end


@pytest.mark.parametrize("color", list(BLOCK))
@pytest.mark.parametrize("dx,side", [(0.12, "right"), (-0.12, "left")])
def test_push(color, dx, side):
    b = list(BLOCK).index(color)
    end = base_info()
    end["block_pos"] = end["block_pos"].copy()
    end["block_pos"][b, 0] += dx
    assert done(base_info(), end) == {f"push_{color}_block_{side}"}
    end["block_pos"][b, 0] -= 0.5 * dx
    assert done(base_info(), end) == set()


def test_place_and_push_into_drawer():
    start = lifted("pink", 0.1)
    end = base_info()
    end["contacts"] = end["contacts"].copy()
    end["contacts"][2] = False
    end["contacts"][2, D] = True
    assert done(start, end) == {"place_in_drawer"}
    end["contacts"][2, R] = True
    assert done(start, end) == set()  # still touched by the robot
    end["contacts"][2] = False
    end["contacts"][2, S] = True
    assert done(start, end) == {"place_in_slider"}
    end["contacts"][2] = False
    end["contacts"][2, D] = True
    assert "push_into_drawer" in done(base_info(), end)  # from resting on the table only
    assert "push_into_drawer" not in done(start, end)


def test_stack_and_unstack():
    start = lifted("red", 0.05)
    end = base_info()
    end["contacts"] = end["contacts"].copy()
    end["contacts"][0] = False
    end["contacts"][0, BLOCK["blue"]] = True
    end["contacts"][1, BLOCK["red"]] = True
    assert done(start, end) == {"stack_block"}
    end["block_linvel"] = np.array([[1.5, 0, 0], [0, 0, 0], [0, 0, 0]])
    assert done(start, end) == set()  # still moving
    end["block_linvel"] = np.zeros((3, 3))
    end["contacts"][0, T] = True
    assert done(start, end) == set()  # touches the table too
    stacked = base_info()
    stacked["contacts"] = stacked["contacts"].copy()
    stacked["contacts"][0] = False
    stacked["contacts"][0, BLOCK["blue"]] = True
    stacked["contacts"][1, BLOCK["red"]] = True
    assert done(stacked, base_info()) == {"unstack_block"}


def test_symbolic_state_reading():
    info = base_info(drawer=0.2, slider=0.3, led=1)
    info["contacts"] = info["contacts"].copy()
    info["block_pos"] = info["block_pos"].copy()
    info["contacts"][1] = False
    info["contacts"][1, S] = True
    info["block_pos"][1, 0] = 0.05  # right of the cabinet's middle
    info["contacts"][2] = False
    info["contacts"][2, R] = True
    state = decode_state(np.asarray(_symbolic(to_info(info))))
    assert state == dict(
        led=1,
        lightbulb=0,
        slider="left",
        drawer="open",
        red_block="table",
        blue_block="slider_right",
        pink_block="grasped",
        grasped=1,
    )
