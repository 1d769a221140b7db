"""The batched episode rollout: episodes end at success or at the horizon, padding is frozen."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_env import INIT

from rftf_jax import rollout
from rftf_jax.envs import make_env, scripted
from rftf_jax.tasks import TASK_NAMES

HORIZON = 45


def press_init(key, task_id, state):
    return state.obs.layout[6:9], state.target_euler[2]


def press_act(key, task_id, phrasing_id, state, carry):
    """Presses the button once, between steps 15 and 35."""
    cap, yaw = carry
    t = state.step
    depth = jnp.where((t >= 15) & (t < 35), 0.012 + 0.0115 - 0.018, 0.08)
    goal = cap + jnp.stack([0.0, 0.0, depth])
    return scripted.servo_action(state, goal, yaw, -1.0), carry


@pytest.fixture(scope="module")
def episodes():
    env = make_env("ABCD")
    run = rollout.make_rollout(env, press_init, press_act, HORIZON)
    tasks = jnp.asarray([TASK_NAMES.index("turn_on_led"), TASK_NAMES.index("open_drawer")], jnp.int32)
    eps, final = run(
        jax.random.PRNGKey(0),
        jnp.asarray([3, 1], jnp.int32),
        jnp.tile(jnp.asarray(INIT), (2, 1)),
        tasks,
        jnp.asarray([0, 1], jnp.int32),
    )
    return jax.tree.map(np.asarray, eps), final


def test_shapes(episodes):
    eps, _ = episodes
    assert eps.robot_obs.shape == (2, HORIZON + 1, 15)
    assert eps.scene_obs.shape == (2, HORIZON + 1, 24)
    assert eps.layout.shape == (2, HORIZON + 1, 12)
    assert eps.actions.shape == (2, HORIZON, 7)
    assert eps.valid.shape == (2, HORIZON + 1)


def test_success_ends_the_episode(episodes):
    eps, final = episodes
    # env 0 turns the LED on (its task) and stops there; env 1 never opens the drawer
    assert eps.success.tolist() == [True, False]
    n = int(eps.length[0])
    assert 15 < n < 35
    assert eps.valid[0, : n + 1].all() and not eps.valid[0, n + 1 :].any()
    assert eps.valid[1].all() and int(eps.length[1]) == HORIZON
    # the LED is the scene_obs entry 5; the last valid frame shows it on, and the padding is frozen
    assert eps.scene_obs[0, n, 5] == 1.0 and eps.scene_obs[0, n - 1, 5] == 0.0
    np.testing.assert_array_equal(
        eps.robot_obs[0, n:], np.broadcast_to(eps.robot_obs[0, n], (HORIZON + 1 - n, 15))
    )
    assert int(final.step[0]) == n and int(final.step[1]) == HORIZON
    assert eps.task_id.tolist() == [TASK_NAMES.index("turn_on_led"), TASK_NAMES.index("open_drawer")]


def test_s0_is_the_settled_reset_state(episodes):
    """The episode's settling steps (inside its scan) give the state `rollout.settle` gives, and a
    reset without `mjx.forward` (the episode's own) settles to the full reset's state bit for bit."""
    eps, _ = episodes
    env = make_env("ABCD")
    keys = jax.random.split(jax.random.PRNGKey(0), 2)  # as `rollout.rollout` and `episode` split them
    k_reset = jax.vmap(lambda k: jax.random.split(k, 3)[0])(keys)

    def both(k, s, c):
        full, light = env.reset(k, s, c), env.reset(k, s, c, forward=False)
        return tuple(rollout.settle(env, r, rollout.SETTLE_STEPS) for r in (full, light)) + (light,)

    args = (k_reset, jnp.asarray([3, 1], jnp.int32), jnp.tile(jnp.asarray(INIT), (2, 1)))
    settled, from_light, light = jax.jit(jax.vmap(both))(*args)
    for got, want in [(eps.robot_obs, settled.obs.robot_obs), (eps.scene_obs, settled.obs.scene_obs)]:
        np.testing.assert_allclose(got[:, 0], np.asarray(want), atol=1e-5)
    assert np.asarray(settled.step).tolist() == [0, 0]
    # the light reset has no contacts of its own; settled, it holds every leaf of the full one
    assert not np.asarray(light.info.contacts).any() and np.asarray(settled.info.contacts).any()
    jax.tree_util.tree_map_with_path(
        lambda path, got, want: np.testing.assert_array_equal(
            np.asarray(got), np.asarray(want), err_msg=jax.tree_util.keystr(path)
        ),
        from_light,
        settled,
    )


class _Wrapped:
    """The env with its `step` replaced by a subclass."""

    def __init__(self, env):
        self.env, self.config = env, env.config

    def reset(self, *args, **kwargs):
        return self.env.reset(*args, **kwargs)

    def check_batch(self, n):
        return self.env.check_batch(n)


class _Kicked(_Wrapped):
    """The env with a block velocity no integrator survives injected at step 5 in scene D only."""

    def step(self, state, action):
        kick = (state.step == 5) & (state.scene_id == 3)
        qvel = jnp.where(kick, 1e38, state.data.qvel)
        return self.env.step(state.replace(data=state.data.replace(qvel=qvel)), action)


def test_a_diverged_episode_is_flagged_and_fails(episodes):
    clean, _ = episodes
    run = rollout.make_rollout(_Kicked(make_env("ABCD")), press_init, press_act, HORIZON)
    tasks = jnp.asarray([TASK_NAMES.index("turn_on_led")] * 2, jnp.int32)
    eps, _ = run(
        jax.random.PRNGKey(0), jnp.asarray([3, 1], jnp.int32), jnp.tile(jnp.asarray(INIT), (2, 1)),
        tasks, jnp.asarray([0, 1], jnp.int32),
    )  # fmt: skip
    assert clean.diverged.tolist() == [False, False]
    # the press in D would turn the LED on (see test_success_ends_the_episode); diverged, it cannot
    assert np.asarray(eps.diverged).tolist() == [True, False]
    assert np.asarray(eps.success).tolist() == [False, True]
    assert int(eps.length[0]) == HORIZON
    frames = np.asarray(eps.robot_obs[0])
    assert np.isfinite(frames).all()
    np.testing.assert_array_equal(frames[6:], np.broadcast_to(frames[5], frames[6:].shape))


class _Recording(_Wrapped):
    """The env, writing the action it executes into the first 7 robot_obs entries of the next frame."""

    def step(self, state, action):
        nxt = self.env.step(state, action)
        return nxt.replace(obs=nxt.obs.replace(robot_obs=nxt.obs.robot_obs.at[:7].set(action)))


def test_exec_noise_perturbs_what_runs_not_what_is_recorded():
    std = 0.2
    run = rollout.make_rollout(_Recording(make_env("ABCD")), press_init, press_act, 12, exec_noise=std)
    tasks = jnp.asarray([TASK_NAMES.index("open_drawer")] * 2, jnp.int32)
    eps, _ = run(
        jax.random.PRNGKey(0), jnp.asarray([3, 1], jnp.int32), jnp.tile(jnp.asarray(INIT), (2, 1)),
        tasks, jnp.asarray([0, 1], jnp.int32),
    )  # fmt: skip
    recorded, executed = np.asarray(eps.actions), np.asarray(eps.robot_obs[:, 1:, :7])
    # s_0 follows the settling steps, which executed the resting action, noise-free
    rest = np.asarray([0.0] * 6 + [1.0], np.float32)
    np.testing.assert_array_equal(np.asarray(eps.robot_obs[:, 0, :7]), np.broadcast_to(rest, (2, 7)))
    # the record is the policy's own action: the servo's, inside [-1, 1] and its gripper command
    assert np.all(recorded[..., 6] == -1.0) and np.all(executed[..., 6] == -1.0)
    noise = (executed - recorded)[..., :6]
    unclipped = np.abs(executed[..., :6]) < 1.0
    assert np.all(np.abs(executed[..., :6]) <= 1.0)
    assert np.all(np.abs(noise[unclipped]) > 0)
    assert 0.5 * std < noise[unclipped].std() < 1.5 * std


def test_perturb_leaves_the_gripper_and_is_off_at_zero():
    a = jnp.asarray([0.1, -0.2, 0.95, 0.0, 0.3, -1.0, 1.0])
    np.testing.assert_array_equal(rollout.perturb(jax.random.PRNGKey(1), a, 0.0), a)
    b = np.asarray(rollout.perturb(jax.random.PRNGKey(1), a, 0.5))
    assert b[6] == 1.0 and np.all(np.abs(b) <= 1.0) and not np.allclose(b[:6], a[:6])
