"""The playtable: layouts, the batched step, agreement with native MuJoCo, IK, button, grasp.

All envs of one batch hold scenes A, B, C, D (ids 0..3), so every test also exercises the per-env
layout. Compiled functions are shared through module-scoped fixtures.
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from rftf_jax.envs import SCENES, layout, layouts, make_env, scripted
from rftf_jax.envs.playtable import BUTTON_MIDDLE
from rftf_jax.tasks import symbolic, symbolic_state

B = 4
SCENE_IDS = jnp.arange(B) % 4

INIT = symbolic.encode_state(
    dict(
        led=0,
        lightbulb=0,
        slider="right",
        drawer="closed",
        red_block="table",
        blue_block="slider_left",
        pink_block="slider_right",
        grasped=0,
    )
)


@pytest.fixture(scope="module")
def env():
    return make_env("ABCD")


@pytest.fixture(scope="module")
def fns(env):
    reset = jax.jit(jax.vmap(env.reset, in_axes=(0, 0, None)))
    step = jax.jit(jax.vmap(env.step))
    return reset, step


@pytest.fixture(scope="module")
def start(fns):
    reset, _ = fns
    return reset(jax.random.split(jax.random.PRNGKey(0), B), SCENE_IDS, jnp.asarray(INIT))


def grasp_schedule(block0, t):
    """The test grasp of blocks at block0 [..., 3] at control step t: hover 10 cm above them until
    step 40, go down, close the gripper from step 70, lift 12 cm from step 85. Returns (goal, grip)."""
    goal = jnp.where(t < 40, block0 + jnp.array([0.0, 0.0, 0.1]), block0)
    goal = jnp.where(t >= 85, block0 + jnp.array([0.0, 0.0, 0.12]), goal)
    return goal, jnp.where(t >= 70, -1.0, 1.0)


def run(step, state, policy, n):
    """Steps `policy(state, t) -> [B, A]` for n control steps; returns the states after each step."""
    policy = jax.jit(policy)
    out = []
    for t in range(n):
        state = step(state, policy(state, jnp.int32(t)))
        out.append(state)
    return out


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match="unknown scene"):
        layout("E")
    with pytest.raises(ValueError, match="subset"):
        make_env("ABX")
    with pytest.raises(ValueError, match="impl"):
        make_env("A", impl="cuda")


@pytest.mark.parametrize("scene", list(SCENES))
def test_fixtures_sit_where_calvin_puts_them(env, scene):
    """Joint origins of the native model of each layout, against calvin_facts.md (desk frame x 0.8)."""
    desk = {
        "A": {"base__button": (-0.35, -0.15, 0.575), "base__switch": (0.375, 0.076, 0.619),
              "base__slide": (-0.125, 0.094, 0.669), "base__drawer": (0.125, 0, 0.4),
              "led": (-0.35, 0.2, 0.81), "lightbulb": (0.375, 0.165, 0.81)},
        "B": {"base__button": (0.35, -0.15, 0.575), "base__switch": (-0.4, 0.076, 0.619),
              "base__slide": (0.11, 0.094, 0.669), "base__drawer": (0.225, 0, 0.4),
              "led": (0.35, 0.2, 0.81), "lightbulb": (-0.4, 0.17, 0.81)},
        "C": {"base__button": (-0.15, -0.15, 0.575), "base__switch": (-0.4, 0.076, 0.619),
              "base__slide": (0.075, 0.094, 0.669), "base__drawer": (0.125, 0, 0.4),
              "led": (-0.15, 0.2, 0.81), "lightbulb": (-0.4, 0.165, 0.81)},
        "D": {"base__button": (-0.15, -0.15, 0.575), "base__switch": (0.375, 0.076, 0.619),
              "base__slide": (-0.125, 0.094, 0.669), "base__drawer": (0.225, 0, 0.4),
              "led": (-0.15, 0.2, 0.81), "lightbulb": (0.375, 0.165, 0.81)},
    }[scene]  # fmt: skip
    m = env.mj_model_for(scene)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    for name, origin in desk.items():
        want = 0.8 * np.asarray(origin)
        if name.startswith("base__"):
            got = d.xanchor[m.joint(name).id]
        else:
            got = d.geom_xpos[m.geom(name).id]
        assert np.linalg.norm(got - want) < 0.01, (scene, name, got, want)


def test_batched_layout_matches_native(env, start):
    """The per-env mocap layout in the MJX batch places fixtures exactly as each scene's MjModel."""
    for sid, scene in enumerate(SCENES):
        m = env.mj_model_for(scene)
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        for name in ("base__button", "base__switch", "base__slide", "base__drawer"):
            jid = m.joint(name).id
            np.testing.assert_allclose(start.data.xanchor[sid, jid], d.xanchor[jid], atol=1e-5)


def test_a_handle_in_another_scene_is_offset_by_its_mount(env):
    """`layouts.handle_mounts`, which BC's layout augmentation moves handles by: at the same (non-zero)
    joint positions, the four layout handles of two scenes differ by their mounts' difference."""
    from rftf_jax.envs.playtable import FIXTURE_JOINTS, HANDLE_GEOMS

    handles, mounts = [], []
    for scene in SCENES:
        m = env.mj_model_for(scene)
        d = mujoco.MjData(m)
        for name, q in zip(FIXTURE_JOINTS, (0.12, 0.1, 0.01, 0.07), strict=True):
            d.qpos[m.jnt_qposadr[m.joint(name).id]] = q
        mujoco.mj_forward(m, d)
        handles.append(np.stack([d.geom_xpos[m.geom(g).id] for g in HANDLE_GEOMS]))
        mounts.append(layouts.handle_mounts(scene))
    for s in range(1, len(SCENES)):
        np.testing.assert_allclose(handles[s] - handles[0], mounts[s] - mounts[0], atol=1e-6)


def test_block_geometry_and_inertia_follow_each_scene_s_sizes(env):
    """Each scene's blocks carry their own size everywhere the physics reads it. Warp's broadphase
    culls pairs by `geom_aabb`: left at scene A's sizes, a pad on the end of another scene's larger
    block lost its contacts and the block was flung from the closed gripper (docs/scenes.md). The
    inertia (a solid box of 0.08 kg) and the solver weights derived from it follow the size too; for
    scene A they equal what MuJoCo's compiler gives the XML."""
    names = [f"{c}_block" for c in ("red", "blue", "pink")]
    blocks = [mujoco.mj_name2id(env.mj_model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names]
    bodies = env.mj_model.geom_bodyid[blocks]
    xml = env.mj_model
    for sid, scene in enumerate(SCENES):
        half = np.asarray(layout(scene).block_half_sizes)
        mm = env.model_for_scene(jnp.int32(sid))
        np.testing.assert_allclose(np.asarray(mm.geom_size)[blocks], half, atol=1e-7)
        np.testing.assert_allclose(np.asarray(mm.geom_aabb)[blocks, 1], half, atol=1e-7)
        np.testing.assert_allclose(np.asarray(mm.geom_aabb)[blocks, 0], 0.0, atol=1e-7)
        m = env.mj_model_for(scene)
        np.testing.assert_allclose(m.geom_aabb[blocks], np.concatenate([0 * half, half], -1), atol=1e-7)
        h2 = half**2
        inertia = 0.08 / 3 * np.stack([h2[:, 1] + h2[:, 2], h2[:, 0] + h2[:, 2], h2[:, 0] + h2[:, 1]], -1)
        np.testing.assert_allclose(np.asarray(mm.body_inertia)[bodies], inertia, rtol=1e-5)
        np.testing.assert_allclose(m.body_inertia[bodies], inertia, rtol=1e-6)
        rot_weight = np.mean(1.0 / inertia, axis=1)
        np.testing.assert_allclose(np.asarray(mm.body_invweight0)[bodies, 1], rot_weight, rtol=1e-5)
        if scene == "A":
            for f in ("body_inertia", "body_invweight0", "dof_invweight0"):
                np.testing.assert_allclose(np.asarray(getattr(mm, f)), getattr(xml, f), rtol=1e-5, err_msg=f)


def test_observation_shapes(start):
    assert start.obs.robot_obs.shape == (B, 15)
    assert start.obs.scene_obs.shape == (B, 24)
    assert start.obs.layout.shape == (B, 12)
    assert start.info.contacts.shape == (B, 3, 7)
    assert bool(jnp.all(jnp.isfinite(start.obs.robot_obs)))


def test_settled_reset_reads_back_as_its_symbolic_state(fns, start):
    """After the blocks settle, the physical state reads back as the symbolic state it was made from."""
    _, step = fns
    state = start
    hold = jnp.zeros((B, 7)).at[:, 6].set(1.0)
    for _ in range(5):
        state = step(state, hold)
    codes = np.asarray(jax.vmap(symbolic_state)(state.info))
    np.testing.assert_array_equal(codes, np.tile(INIT, (B, 1)))


def test_random_actions_keep_the_scene_sane(fns, start):
    """100 control steps of uniform random actions in a batch mixing A, B, C and D."""
    _, step = fns
    keys = jax.random.split(jax.random.PRNGKey(1), 100)
    state = start
    for t in range(100):
        state = step(state, jax.random.uniform(keys[t], (B, 7), minval=-1.0, maxval=1.0))
    leaves = [x for x in jax.tree.leaves(state) if jnp.issubdtype(x.dtype, jnp.floating)]
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)
    pos = np.asarray(state.info.block_pos)
    assert (pos[..., 2] > 0.25).all(), pos  # on the table, the shelf or in the drawer; not the floor
    assert (np.abs(pos[..., 0]) < 0.45).all() and (pos[..., 1] > -0.55).all() and (pos[..., 1] < 0.16).all()
    assert int(state.step[0]) == 100


def test_mjx_agrees_with_native_mujoco(env, fns, start):
    """Replays the MJX controls of a 50-step trajectory (small random motions, blocks at rest) in
    native MuJoCo for each scene. Tolerance: tcp within 5 mm, arm joints within 0.01 rad and blocks
    within 2 mm at every step."""
    _, step = fns
    keys = jax.random.split(jax.random.PRNGKey(2), 50)
    states = []
    state = start
    for t in range(50):
        a = 0.5 * jax.random.uniform(keys[t], (B, 7), minval=-1.0, maxval=1.0)
        state = step(state, a.at[:, 6].set(1.0))
        states.append(jax.tree.map(np.asarray, state))
    for sid, scene in enumerate(SCENES):
        m = env.mj_model_for(scene)
        d = mujoco.MjData(m)
        d.qpos[:] = np.asarray(start.data.qpos[sid])
        d.mocap_pos[:] = np.asarray(start.data.mocap_pos[sid])
        mujoco.mj_forward(m, d)
        for st in states:
            d.ctrl[:] = st.data.ctrl[sid]
            for _ in range(env.n_substeps):
                mujoco.mj_step(m, d)
            mujoco.mj_kinematics(m, d)
            tcp = d.site_xpos[m.site("tcp").id]
            assert np.linalg.norm(tcp - st.info.tcp_pos[sid]) < 5e-3, scene
            np.testing.assert_allclose(d.qpos[:7], st.data.qpos[sid, :7], atol=1e-2)
            blocks = np.stack([d.xpos[m.body(b).id] for b in ("block_red", "block_blue", "block_pink")])
            np.testing.assert_allclose(blocks, st.info.block_pos[sid], atol=2e-3)


def test_ik_moves_the_tcp_by_the_commanded_delta(fns, start):
    """Free space: 8 steps of a full-scale command along one axis per env (+x, -y, +z, -x), then 4
    steps at rest. Once the servo is up to speed (from the fourth step; the first two lag by 3.7 mm
    and the next two catch up by up to 2.6 mm) every step moves the tcp by 0.02 m within 2 mm, and the final
    displacement is 8 x 0.02 m within 2 mm."""
    _, step = fns
    axis = jnp.array([0, 1, 2, 0])
    sign = jnp.array([1.0, -1.0, 1.0, -1.0])
    tcps = [np.asarray(start.info.tcp_pos)]
    state = start
    for t in range(12):
        a = jnp.zeros((B, 7)).at[:, 6].set(1.0)
        a = a.at[jnp.arange(B), axis].set(sign * (1.0 if t < 8 else 0.0))
        state = step(state, a)
        tcps.append(np.asarray(state.info.tcp_pos))
    tcps = np.stack(tcps)  # [13, B, 3]
    for b in range(B):
        along = sign[b] * tcps[:, b, int(axis[b])]
        per_step = np.diff(along)[3:8]
        np.testing.assert_allclose(per_step, 0.02, atol=2e-3)
        assert abs((along[-1] - along[0]) - 0.16) < 2e-3
        off_axis = np.delete(tcps[-1, b] - tcps[0, b], int(axis[b]))
        assert np.abs(off_axis).max() < 2e-3


def test_two_presses_toggle_the_led(fns, start):
    _, step = fns
    cap = start.obs.layout[:, 6:9]  # button cap centre
    above = cap + jnp.array([0.0, 0.0, 0.08])
    pressed = cap + jnp.array([0.0, 0.0, 0.012 + 0.0115 - 0.018])  # pads 1.8 cm below the cap's top
    yaw = start.target_euler[:, 2]

    def policy(state, t):
        down = ((t >= 30) & (t < 50)) | ((t >= 70) & (t < 90))
        goal = jnp.where(down, pressed, above)
        return jax.vmap(scripted.servo_action, in_axes=(0, 0, 0, None))(state, goal, yaw, -1.0)

    states = run(step, start, policy, 110)
    led = np.array([np.asarray(s.info.led) for s in states])  # [T, B]
    button = np.array([np.asarray(s.info.button) for s in states])
    assert (led[:29] == 0).all()
    assert (button.max(axis=0) > BUTTON_MIDDLE).all()
    np.testing.assert_array_equal(led[65], 1)
    np.testing.assert_array_equal(led[-1], 0)


def test_squeezed_block_is_lifted_and_held(fns, start):
    """In every scene: grasp the red block across its short side, lift it by more than 10 cm (the tcp
    goes up 12 cm; the block settles 5-9 mm in the pads as it leaves the table), hold it 2 s."""
    _, step = fns
    block0 = start.info.block_pos[:, 0]
    yaw = jax.vmap(scripted.grasp_yaw)(start.info.block_euler[:, 0, 2], start.target_euler[:, 2])

    def policy(state, t):
        goal, grip = grasp_schedule(block0, t)
        return jax.vmap(scripted.servo_action, in_axes=(0, 0, 0, None))(state, goal, yaw, grip)

    states = run(step, start, policy, 115 + 60)
    lifted = states[114]
    end = states[-1]
    rise = np.asarray(end.info.block_pos[:, 0, 2] - block0[:, 2])
    assert (rise > 0.1).all(), rise
    assert (np.asarray(lifted.info.block_pos[:, 0, 2] - block0[:, 2]) > 0.1).all()
    contacts = np.asarray(end.info.contacts[:, 0])  # red block
    assert contacts[:, 0].all()  # the robot holds it
    assert not contacts[:, 1:].any()  # nothing else touches it
    # it did not slip during the hold: the block stays put relative to the tcp
    rel = np.stack([np.asarray(s.info.block_pos[:, 0] - s.info.tcp_pos) for s in states[115:]])
    assert np.abs(rel - rel[0]).max() < 5e-3


def test_lightbulb_follows_the_switch(fns, start, env):
    """Level-triggered: on while base__switch is past the middle of its travel, off below."""
    _, step = fns
    adr = env.mj_model.jnt_qposadr[env.mj_model.joint("base__switch").id]
    hold = jnp.zeros((B, 7)).at[:, 6].set(1.0)
    up = start.replace(data=start.data.replace(qpos=start.data.qpos.at[:, adr].set(0.09)))
    on = step(up, hold)
    np.testing.assert_array_equal(np.asarray(on.info.lightbulb), 1)
    down = on.replace(data=on.data.replace(qpos=on.data.qpos.at[:, adr].set(0.01)))
    off = step(down, hold)
    np.testing.assert_array_equal(np.asarray(off.info.lightbulb), 0)


def test_joint_space_actions():
    """action_mode="joint": 8-D actions; +1 on joint 1 moves it by 0.05 rad a step (after the servo
    catches up) while the other joints hold."""
    from rftf_jax.envs import EnvConfig

    jenv = make_env("D", config=EnvConfig(action_mode="joint"))
    assert jenv.action_size == 8
    state = jax.jit(jenv.reset)(jax.random.PRNGKey(0), 3)
    step = jax.jit(jenv.step)
    q0 = np.asarray(state.data.qpos[:7])
    a = jnp.zeros(8).at[0].set(1.0).at[7].set(1.0)
    for _ in range(4):
        state = step(state, a)
    for _ in range(6):
        state = step(state, jnp.zeros(8).at[7].set(1.0))
    dq = np.asarray(state.data.qpos[:7]) - q0
    assert abs(dq[0] - 0.2) < 0.01, dq
    assert np.abs(dq[1:]).max() < 0.01, dq


def test_a_diverged_simulation_freezes_and_stays_flagged(fns, start):
    """A non-finite physics step keeps the last finite state, flags it, and never unflags it."""
    _, step = fns
    rest = jnp.zeros((B, 7)).at[:, -1].set(1.0)
    # a block velocity no integrator survives, in env 0 only
    bad = start.replace(data=start.data.replace(qvel=start.data.qvel.at[0].set(1e38)))
    s1 = step(bad, rest)
    s2 = step(s1, rest)
    for s in (s1, s2):
        assert np.asarray(s.diverged).tolist() == [True, False, False, False]
        np.testing.assert_array_equal(np.asarray(s.data.qpos[0]), np.asarray(bad.data.qpos[0]))
        for x in jax.tree.leaves(s.obs):
            assert np.isfinite(np.asarray(x)).all()
    assert np.asarray(s2.step).tolist() == [2] * B
    assert not np.asarray(step(start, rest).diverged).any()


def test_ik_posture_term_moves_only_in_the_null_space():
    """dls_step's posture motion leaves the tcp's pose (to first order, up to the damping) where the
    task alone puts it, and no posture gives the plain damped least-squares step."""
    from rftf_jax.envs import controller

    jac = jax.random.normal(jax.random.PRNGKey(0), (6, 7))
    err = 0.01 * jax.random.normal(jax.random.PRNGKey(1), (6,))
    posture = 0.05 * jax.random.normal(jax.random.PRNGKey(2), (7,))
    plain = controller.dls_step(jac, err, 1e-3)
    with_posture = controller.dls_step(jac, err, 1e-3, posture)
    np.testing.assert_allclose(jac @ with_posture, jac @ plain, atol=1e-5)
    null = jnp.linalg.svd(jac)[2][-1]  # [7] the arm's one redundant direction
    np.testing.assert_allclose(with_posture - plain, null * (null @ posture), atol=1e-5)
    assert float(jnp.abs(null @ posture)) > 1e-3  # so the comparison above is not of zeros
    jjt = jac @ jac.T + 1e-6 * jnp.eye(6)
    np.testing.assert_allclose(plain, jac.T @ jnp.linalg.solve(jjt, err), rtol=1e-5)


def test_warp_batches_beyond_the_contact_buffer_are_refused():
    """MJX Warp's contact buffer holds warp_max_envs envs' contacts; a larger batch is an error (it
    would silently lose contacts), the JAX implementation has no such limit."""
    from rftf_jax import rollout
    from rftf_jax.envs import EnvConfig, warp_available

    jax_env = make_env("D", impl="jax", config=EnvConfig(warp_max_envs=2))
    jax_env.check_batch(3)
    assert EnvConfig(warp_max_envs=2).for_batch(3).warp_max_envs == 3
    assert EnvConfig(warp_max_envs=2).for_batch(1).warp_max_envs == 2  # never shrinks
    if not warp_available():
        pytest.skip("MJX Warp not installed")
    env = make_env("D", impl="warp", config=EnvConfig(warp_max_envs=2))
    env.check_batch(2)
    with pytest.raises(ValueError, match="warp_max_envs"):
        env.check_batch(3)
    ids = jnp.full(3, 3, jnp.int32)
    with pytest.raises(ValueError, match="warp_max_envs = 2"):
        rollout.rollout(
            env, None, None, jax.random.PRNGKey(0), ids, jnp.zeros((3, 8), jnp.int32), ids, ids, 1
        )
    # make_env(batch=n) is how the CLIs size the buffer for the batch they will step
    make_env("D", impl="warp", config=EnvConfig(warp_max_envs=2), batch=3).check_batch(3)


def test_solver_options_override_the_xml_and_leave_stamps_alone():
    """EnvConfig's solver fields reach the MJX model and the native ones; unset, they keep the XML's
    and stay out of saved configs (runs stamped before the fields existed still match)."""
    from rftf_jax import checkpoint
    from rftf_jax.envs import EnvConfig
    from rftf_jax.envs.playtable import load_mj_model

    xml = load_mj_model().opt
    assert (xml.iterations, xml.ls_iterations, xml.tolerance) == (6, 8, 1e-8)
    env = make_env("D", impl="jax", config=EnvConfig(ls_iterations=4, solver_tolerance=1e-6))
    for opt in (env.mj_model.opt, env.mj_model_for("D").opt):
        assert (opt.iterations, opt.ls_iterations, opt.tolerance) == (6, 4, 1e-6)
    assert int(env._mjx_model.opt.ls_iterations) == 4
    assert set(checkpoint.config_fields(EnvConfig())).isdisjoint(
        {"solver_iterations", "ls_iterations", "solver_tolerance"}
    )
    assert checkpoint.config_fields(EnvConfig(solver_iterations=3))["solver_iterations"] == 3
    with pytest.raises(ValueError, match="ls_iterations must be at least 1"):
        EnvConfig(ls_iterations=0).solver_options(load_mj_model())
    assert EnvConfig(solver_tolerance=0.0).solver_options(load_mj_model()).opt.tolerance == 0.0
    with pytest.raises(ValueError, match="tolerance must be at least 0"):
        EnvConfig(solver_tolerance=-1e-6).solver_options(load_mj_model())


def test_replay_puts_the_recorded_frame_back(env, start):
    """`replay.frame_qpos` turns a frame's observations into a native MuJoCo state of its scene that
    reproduces them: the tcp, the blocks' positions and orientations, the fixtures (the kinematic
    replay of a recorded episode); and, where an OpenGL context is available, it renders."""
    from rftf_jax import replay
    from rftf_jax.envs import controller

    robot_obs, scene_obs = np.asarray(start.obs.robot_obs), np.asarray(start.obs.scene_obs)
    qpos = replay.frame_qpos(env, robot_obs, scene_obs)
    for i, scene in enumerate(SCENES):
        m = env.mj_model_for(scene)
        d = mujoco.MjData(m)
        d.qpos[:] = qpos[i]
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(d.site_xpos[env._tcp_site], robot_obs[i, :3], atol=1e-4)
        np.testing.assert_allclose(d.xpos[env._block_body], scene_obs[i, 6:].reshape(3, 6)[:, :3], atol=1e-5)
        euler = np.stack([np.asarray(controller.quat_to_euler(q)) for q in d.xquat[env._block_body]])
        np.testing.assert_allclose(euler, scene_obs[i, 6:].reshape(3, 6)[:, 3:], atol=1e-4)
        np.testing.assert_allclose(d.qpos[env._fixture_qadr], scene_obs[i, :4], atol=1e-6)
    with pytest.raises(ValueError, match="expected robot_obs"):
        replay.frame_qpos(env, robot_obs[:, :7], scene_obs)
    try:
        frames = replay.render(env.mj_model_for("A"), qpos[:1], width=32, height=24)
    except Exception as err:  # no OpenGL context on this machine (MUJOCO_GL unset or unusable)
        pytest.skip(f"rendering unavailable: {err}")
    assert frames.shape == (1, 24, 32, 3) and frames.dtype == np.uint8 and frames.std() > 0
