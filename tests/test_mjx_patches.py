"""MJX's JAX implementation against native MuJoCo, with the fixes of rftf_jax/envs/mjx_patches.py: the
two pieces of physics they change on small models, and the playtable (scene D) in free space and
through a grasp, lift and hold. Without the fixes each of these tests fails."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from test_env import INIT, grasp_schedule

from rftf_jax.envs import make_env, mjx_patches, scripted

BOXES = """
<mujoco>
  <worldbody>
    <geom name="plate" type="box" size="0.2 0.2 0.01" contype="0" conaffinity="0"/>
    <body pos="0.01 -0.02 {z}" euler="0 0 20">
      <freejoint/>
      <geom name="block" type="box" size="0.02 0.03 0.02" mass="0.1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <contact><pair geom1="plate" geom2="block" margin="0.005"/></contact>
</mujoco>
"""

# Two fingers on separate bodies, coupled by one tendon servo (as the Panda's gripper).
FINGERS = """
<mujoco>
  <option timestep="0.005" integrator="implicitfast" gravity="0 0 0"/>
  <worldbody>
    <body><joint name="a" type="slide" axis="1 0 0" armature="0.01" damping="10"/>
      <geom type="sphere" size="0.01" mass="0.015" contype="0" conaffinity="0"/></body>
    <body pos="0 0.1 0"><joint name="b" type="slide" axis="1 0 0" armature="0.01" damping="10"/>
      <geom type="sphere" size="0.01" mass="0.015" contype="0" conaffinity="0"/></body>
  </worldbody>
  <tendon><fixed name="grip"><joint joint="a" coef="0.5"/><joint joint="b" coef="0.5"/></fixed></tendon>
  <actuator><general tendon="grip" biastype="affine" gainprm="1600" biasprm="0 -1600 -640"/></actuator>
</mujoco>
"""


def _contacts_native(m, d):
    """[(dist, pos, normal)] sorted by position."""
    out = [(c.dist, np.array(c.pos), np.array(c.frame[:3])) for c in d.contact[: d.ncon]]
    return sorted(out, key=lambda c: tuple(np.round(c[1], 4)))


def _contacts_mjx(dx):
    c = dx._impl.contact
    dist, inc = np.asarray(c.dist), np.asarray(c.includemargin)
    pos, frame = np.asarray(c.pos), np.asarray(c.frame)
    out = [(dist[i], pos[i], frame[i, 0]) for i in np.flatnonzero(dist < inc)]
    return sorted(out, key=lambda c: tuple(np.round(c[1], 4)))


@pytest.mark.parametrize("gap", [0.002, -0.001])
def test_box_box_contacts_inside_the_margin_match_native(gap):
    """A tilted-free block 2 mm above a plate with a 5 mm pair margin gets the contacts native MuJoCo
    reports (unpatched MJX reports none), and a block 1 mm into the plate gets them at the same
    points (midway between the surfaces, where unpatched MJX puts them on a face)."""
    mjx_patches.install()
    m = mujoco.MjModel.from_xml_string(BOXES.format(z=0.01 + 0.02 + gap))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    dx = jax.jit(mjx.forward)(mjx.put_model(m), mjx.put_data(m, d))
    native, ours = _contacts_native(m, d), _contacts_mjx(dx)
    assert len(native) == 4 and len(ours) == 4, (native, ours)
    for (dn, pn, nn), (dj, pj, nj) in zip(native, ours, strict=True):
        assert abs(dn - gap) < 1e-6 and abs(dj - dn) < 1e-6, (dn, dj)
        np.testing.assert_allclose(pj, pn, atol=1e-6)
        np.testing.assert_allclose(nj, nn, atol=1e-6)


def test_implicit_damping_keeps_the_mass_matrix_pattern():
    """implicitfast with a tendon servo across two branches: one step of MJX matches native MuJoCo,
    which drops the tendon's cross term between the two fingers (unpatched MJX keeps it, and the
    fingers slow down half as fast)."""
    mjx_patches.install()
    m = mujoco.MjModel.from_xml_string(FINGERS)
    d = mujoco.MjData(m)
    d.qpos[:] = 0.03
    d.qvel[:] = -0.09
    dx = mjx.put_data(m, d)
    mujoco.mj_step(m, d)
    dx = jax.jit(mjx.step)(mjx.put_model(m), dx)
    np.testing.assert_allclose(np.asarray(dx.qvel), d.qvel, rtol=1e-4)


@pytest.fixture(scope="module")
def jax_env():
    jenv = make_env("D", impl="jax")
    return jenv, jax.jit(jenv.reset), jax.jit(jenv.step)


def _native_from(jenv, data):
    m = jenv.mj_model_for("D")
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(data.qpos)
    d.qvel[:] = np.asarray(data.qvel)
    d.mocap_pos[:] = np.asarray(data.mocap_pos)
    d.mocap_quat[:] = np.asarray(data.mocap_quat)
    mujoco.mj_forward(m, d)
    return m, d


def _native_step(jenv, m, d, ctrl):
    d.ctrl[:] = np.asarray(ctrl)
    for _ in range(jenv.n_substeps):
        mujoco.mj_step(m, d)


def test_jax_impl_agrees_with_native_mujoco(jax_env):
    """One unbatched env of scene D, random arm motions with the gripper open: replaying its controls
    in native MuJoCo gives the same arm and finger joints within 1e-4 over 50 steps (without fix 1
    joints 5 and 7 drift 0.016 rad; without fix 2 the fingers 6e-4 m)."""
    jenv, reset, step = jax_env
    state = reset(jax.random.PRNGKey(3), 3, jnp.asarray(INIT))
    m, d = _native_from(jenv, state.data)
    keys = jax.random.split(jax.random.PRNGKey(2), 50)
    worst = 0.0
    for t in range(50):
        a = 0.5 * jax.random.uniform(keys[t], (7,), minval=-1.0, maxval=1.0)
        state = step(state, a.at[6].set(1.0))
        _native_step(jenv, m, d, state.data.ctrl)
        worst = max(worst, float(np.abs(d.qpos[:9] - np.asarray(state.data.qpos[:9])).max()))
    assert worst < 1e-4, worst


def test_jax_impl_grasps_lifts_and_holds_as_native_does(jax_env):
    """The grasp of tests/test_env.py in scene D with MJX's JAX implementation: the block goes up more
    than 10 cm and stays in the hand, and native MuJoCo fed the same controls follows the block
    within 5 mm all the way (without fix 3 the JAX implementation knocks it ~25 cm sideways)."""
    jenv, reset, step = jax_env
    state = reset(jax.random.split(jax.random.PRNGKey(0), 4)[3], 3, jnp.asarray(INIT))
    block0 = state.info.block_pos[0]
    yaw = scripted.grasp_yaw(state.info.block_euler[0, 2], state.target_euler[2])

    @jax.jit
    def policy(state, t):
        goal, grip = grasp_schedule(block0, t)
        return scripted.servo_action(state, goal, yaw, grip)

    m, d = _native_from(jenv, state.data)
    red = m.body("block_red").id
    worst, rel = 0.0, []
    for t in range(175):
        state = step(state, policy(state, jnp.int32(t)))
        _native_step(jenv, m, d, state.data.ctrl)
        block = np.asarray(state.info.block_pos[0])
        worst = max(worst, float(np.linalg.norm(block - d.xpos[red])))
        if t >= 115:
            rel.append(block - np.asarray(state.info.tcp_pos))
    assert worst < 5e-3, worst
    assert block[2] - float(block0[2]) > 0.1
    assert np.abs(np.array(rel) - rel[0]).max() < 5e-3
