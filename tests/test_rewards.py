"""Hand-worked values and identities for rftf_jax.rewards."""

import jax
import numpy as np
import pytest
from jit_helpers import jit_numpy

from rftf_jax import rewards as rw

action_valid = jit_numpy(rw.action_valid)
normalize_values = jit_numpy(rw.normalize_values)
shaped_rewards = jit_numpy(rw.shaped_rewards)
sparse_rewards = jit_numpy(rw.sparse_rewards)
rftf_advantages = jit_numpy(rw.rftf_advantages)
episode_advantages = jit_numpy(rw.episode_advantages)

# One episode of L = 3 actions padded to T = 5: states s_0..s_3 valid, s_4, s_5 padding.
VALUES = np.array([0.2, 0.5, 0.4, 1.0, 7.0, -3.0], np.float32)
STATE_VALID = np.array([1, 1, 1, 1, 0, 0], bool)
ACTION_VALID = np.array([1, 1, 1, 0, 0], bool)
GAMMA = 0.9
# R_t = 0.9 v_{t+1} - v_t: 0.45 - 0.2, 0.36 - 0.5, 0.9 - 0.4, then zeros.
REWARDS = np.array([0.25, -0.14, 0.5, 0.0, 0.0], np.float32)


def test_action_valid():
    np.testing.assert_array_equal(action_valid(STATE_VALID), ACTION_VALID)
    np.testing.assert_array_equal(action_valid(np.ones(4, bool)), np.ones(3, bool))


def test_normalize_values_hand_worked():
    values = np.array([3.0, 1.0, 2.0, 5.0, 100.0, -7.0])
    valid = np.array([1, 1, 1, 1, 0, 0], bool)
    # min 1, max 5 over the valid entries; padding (100, -7) ignored and set to 0.
    np.testing.assert_allclose(normalize_values(values, valid), [0.5, 0.0, 0.25, 1.0, 0, 0])


def test_normalize_values_invalid_need_not_be_prefix_and_may_be_nan():
    values = np.array([np.nan, 2.0, 4.0, np.inf, 3.0])
    valid = np.array([0, 1, 1, 0, 1], bool)
    np.testing.assert_allclose(normalize_values(values, valid), [0.0, 0.0, 1.0, 0.0, 0.5])


@pytest.mark.parametrize(
    "values, valid",
    [
        ([0.7, 0.7, 0.7, 0.7], [1, 1, 1, 1]),  # constant
        ([0.7, 0.7, 0.7, 9.0], [1, 1, 1, 0]),  # constant over the valid part
        ([0.3, 5.0, 1.0, 2.0], [0, 1, 0, 0]),  # a single valid entry
        ([0.3, 5.0, 1.0, 2.0], [0, 0, 0, 0]),  # nothing valid
    ],
)
def test_normalize_values_constant_gives_zeros(values, valid):
    out = normalize_values(np.array(values), np.array(valid, bool))
    np.testing.assert_array_equal(out, np.zeros(4))


def test_shaped_rewards_hand_worked():
    r = shaped_rewards(VALUES, STATE_VALID, GAMMA)
    assert r.shape == (5,)
    np.testing.assert_allclose(r, REWARDS, atol=1e-6)


def test_shaped_rewards_full_episode_and_single_state():
    v = np.array([0.0, 0.5, 1.0])
    np.testing.assert_allclose(shaped_rewards(v, np.ones(3, bool), 1.0), [0.5, 0.5])
    # L = 0 (only s_0 valid): no action, no reward.
    np.testing.assert_array_equal(shaped_rewards(v, np.array([1, 0, 0], bool), 0.9), [0.0, 0.0])


def test_sparse_rewards_shape_and_zero():
    r = sparse_rewards(VALUES, STATE_VALID, GAMMA)
    assert r.shape == (5,) and r.dtype == np.float32
    np.testing.assert_array_equal(r, np.zeros(5))


def test_rftf_advantages_success_hand_worked():
    # gamma * lam = 0.45. G_2 = 0.5; G_1 = -0.14 + 0.45 * 0.5 = 0.085;
    # G_0 = 0.25 + 0.45 * 0.085 = 0.28825. Success: A = 0.25 * (1 + G).
    adv = rftf_advantages(REWARDS, ACTION_VALID, True, GAMMA, 0.5)
    np.testing.assert_allclose(adv, [0.3220625, 0.27125, 0.375, 0.0, 0.0], atol=1e-6)


def test_rftf_advantages_failure_hand_worked():
    # Failure: A = 1.0 * (-1 + G).
    adv = rftf_advantages(REWARDS, ACTION_VALID, False, GAMMA, 0.5)
    np.testing.assert_allclose(adv, [-0.71175, -0.915, -0.5, 0.0, 0.0], atol=1e-6)


def test_rftf_advantages_ignores_rewards_beyond_the_episode():
    garbage = REWARDS.copy()
    garbage[3:] = [100.0, np.nan]
    adv = rftf_advantages(garbage, ACTION_VALID, True, GAMMA, 0.5)
    np.testing.assert_allclose(adv, [0.3220625, 0.27125, 0.375, 0.0, 0.0], atol=1e-6)


def test_rftf_advantages_custom_eta_and_float_success():
    adv = rftf_advantages(np.zeros(3), np.ones(3, bool), np.float32(1.0), 0.9, 0.9, eta_success=0.5)
    np.testing.assert_allclose(adv, [0.5, 0.5, 0.5])


def _random_episode(seed, T=12, L=8):
    rng = np.random.default_rng(seed)
    values = rng.normal(size=T + 1).astype(np.float32)
    state_valid = np.arange(T + 1) <= L
    return values, state_valid, L


@pytest.mark.parametrize("success", [True, False])
def test_lambda_one_gamma_one_telescopes(success):
    values, state_valid, L = _random_episode(0)
    v = normalize_values(values, state_valid)
    r = shaped_rewards(v, state_valid, 1.0)
    adv = rftf_advantages(r, action_valid(state_valid), success, 1.0, 1.0)
    eta, ind = (0.25, 1.0) if success else (1.0, -1.0)
    # sum_{n=t}^{L-1} (v_{n+1} - v_n) = v_L - v_t.
    expected = np.zeros(12, np.float32)
    expected[:L] = eta * (ind + v[L] - v[:L])
    np.testing.assert_allclose(adv, expected, atol=1e-5)


@pytest.mark.parametrize("success", [True, False])
def test_lambda_zero_is_one_step(success):
    values, state_valid, L = _random_episode(1)
    r = shaped_rewards(values, state_valid, 0.95)
    adv = rftf_advantages(r, action_valid(state_valid), success, 0.95, 0.0)
    eta, ind = (0.25, 1.0) if success else (1.0, -1.0)
    expected = np.where(np.arange(12) < L, eta * (ind + r), 0.0)
    np.testing.assert_allclose(adv, expected, atol=1e-6)


def test_advantages_match_direct_sum():
    values, state_valid, L = _random_episode(2)
    gamma, lam = 0.97, 0.8
    r = shaped_rewards(values, state_valid, gamma)
    adv = rftf_advantages(r, action_valid(state_valid), False, gamma, lam)
    direct = [sum((gamma * lam) ** (n - t) * r[n] for n in range(t, L)) for t in range(L)]
    np.testing.assert_allclose(adv[:L], -1.0 + np.array(direct), atol=1e-5)
    np.testing.assert_array_equal(adv[L:], 0.0)


def test_episode_advantages_dense_and_sparse_same_path():
    values, state_valid, L = _random_episode(3)
    adv, r = episode_advantages(values, state_valid, True, 0.99, 0.95)
    v = normalize_values(values, state_valid)
    r_ref = shaped_rewards(v, state_valid, 0.99)
    np.testing.assert_allclose(r, r_ref)
    np.testing.assert_allclose(adv, rftf_advantages(r_ref, action_valid(state_valid), True, 0.99, 0.95))
    for dense in (False, np.bool_(False)):
        for success, expected in ((True, 0.25), (False, -1.0)):
            adv_s, r_s = episode_advantages(values, state_valid, success, 0.99, 0.95, dense=dense)
            np.testing.assert_array_equal(r_s, 0.0)
            np.testing.assert_allclose(adv_s, np.where(np.arange(12) < L, expected, 0.0))
    # The sparse reward function plugged in by hand gives the same.
    r0 = sparse_rewards(values, state_valid, 0.99)
    np.testing.assert_allclose(
        rftf_advantages(r0, action_valid(state_valid), True, 0.99, 0.95),
        np.where(np.arange(12) < L, 0.25, 0.0),
    )


def test_jit_vmap_smoke():
    B, T = 4, 10
    values = np.random.default_rng(0).normal(size=(B, T + 1)).astype(np.float32)
    lengths = np.array([10, 3, 0, 7])
    state_valid = np.arange(T + 1)[None, :] <= lengths[:, None]
    success = np.array([True, False, True, False])

    norm = jit_numpy(jax.vmap(rw.normalize_values))(values, state_valid)
    shaped = jit_numpy(jax.vmap(rw.shaped_rewards, in_axes=(0, 0, None)))(norm, state_valid, 0.99)
    sparse = jit_numpy(jax.vmap(rw.sparse_rewards, in_axes=(0, 0, None)))(norm, state_valid, 0.99)
    act_valid = jit_numpy(jax.vmap(rw.action_valid))(state_valid)
    adv = jit_numpy(jax.vmap(rw.rftf_advantages, in_axes=(0, 0, 0, None, None)))(
        shaped, act_valid, success, 0.99, 0.95
    )
    adv2, _ = jit_numpy(jax.vmap(rw.episode_advantages, in_axes=(0, 0, 0, None, None)))(
        values, state_valid, success, 0.99, 0.95
    )
    assert norm.shape == (B, T + 1) and shaped.shape == sparse.shape == adv.shape == (B, T)
    np.testing.assert_allclose(adv, adv2, atol=1e-6)
    assert bool(np.all(np.isfinite(adv)))
    np.testing.assert_array_equal(np.where(act_valid, 0.0, adv), 0.0)
    np.testing.assert_array_equal(adv[2], 0.0)  # L = 0: no actions
