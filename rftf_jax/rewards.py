"""Per-episode value normalisation, shaped rewards and RFTF advantages.

All functions are unbatched and pure: they take one episode, padded to a fixed length, and the
caller vmaps over episodes (and environments). This module imports jax and nothing of the env.

Conventions (one episode of L actions, padded to T actions):

* States s_0 .. s_L are scored by the value model, giving v_0 .. v_L; they are stored in arrays
  of length ``T + 1``. ``state_valid`` [T+1] is True exactly for the first ``L + 1`` entries
  (a *prefix* mask; 1 <= L + 1 <= T + 1).
* Actions a_0 .. a_{L-1} live in arrays of length ``T``. ``action_valid`` [T] is True exactly
  for the first ``L`` entries. Action t is valid iff both its states s_t and s_{t+1} are valid,
  see `action_valid`. The end state s_L takes no action, so it gets no reward (the paper's
  R = 0 at the end step) and no advantage.
* Entries outside the masks may hold anything (garbage from padded steps, even NaN in
  ``values``); every output is exactly zero there.

Pipeline (what `episode_advantages` composes)::

    v  = normalize_values(values, state_valid)                 # [T+1], in [0, 1]
    R  = shaped_rewards(v, state_valid, gamma)                 # [T]   (or sparse_rewards)
    A  = rftf_advantages(R, action_valid(state_valid), success, gamma, lam)   # [T]
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

Array = jax.Array


def action_valid(state_valid: Array) -> Array:
    """Action mask from the state mask.

    ``action_valid[t] = state_valid[t] & state_valid[t + 1]``, so for a prefix mask with
    ``sum(state_valid) = L + 1`` it is True exactly for t = 0 .. L-1.

    Args:
      state_valid: [T+1] bool, marks the states s_0 .. s_L.

    Returns:
      [T] bool, marks the actions a_0 .. a_{L-1}.
    """
    chex.assert_rank(state_valid, 1)
    state_valid = state_valid.astype(bool)
    return state_valid[:-1] & state_valid[1:]


def normalize_values(values: Array, valid: Array, eps: float = 1e-6) -> Array:
    """Min-max normalisation of one episode's values to [0, 1].

        v'_t = (v_t - min_valid v) / (max_valid v - min_valid v)    for valid t,
        v'_t = 0                                                    for invalid t.

    If the valid values span less than ``eps`` (in particular when they are all equal, or when
    no entry is valid) the result is all zeros: a flat value curve carries no temporal feedback,
    and dividing by a near-zero range would only amplify noise.

    Args:
      values: [T+1] float, value-model outputs v_0 .. v_T (invalid entries ignored).
      valid: [T+1] bool, which entries belong to the episode (need not be a prefix here).
      eps: smallest value range that is normalised (absolute, in value units).

    Returns:
      [T+1] float, normalised values, zero at invalid entries.
    """
    chex.assert_rank(values, 1)
    chex.assert_equal_shape([values, valid])
    valid = valid.astype(bool)
    safe = jnp.where(valid, values, 0.0)
    v_min = jnp.min(jnp.where(valid, values, jnp.inf))
    v_max = jnp.max(jnp.where(valid, values, -jnp.inf))
    value_range = v_max - v_min
    ok = value_range > eps  # False for constant episodes and for no valid entry (-inf).
    v_min = jnp.where(ok, v_min, 0.0)
    scale = jnp.where(ok, value_range, 1.0)
    return jnp.where(valid & ok, (safe - v_min) / scale, 0.0).astype(values.dtype)


def shaped_rewards(values: Array, valid: Array, gamma: float | Array) -> Array:
    """Potential-based temporal-feedback rewards.

        R_t = gamma * v_{t+1} - v_t     for t = 0 .. L-1,
        R_t = 0                         for t >= L.

    ``valid`` [T+1] marks the states s_0 .. s_L (a prefix mask, so L = sum(valid) - 1); reward t
    is non-zero only where `action_valid` is True, i.e. both s_t and s_{t+1} are valid. The end
    state s_L takes no action and gets no reward.

    Args:
      values: [T+1] float, (normalised) values v_0 .. v_T.
      valid: [T+1] bool, marks the states s_0 .. s_L.
      gamma: scalar discount.

    Returns:
      [T] float, rewards R_0 .. R_{T-1}.
    """
    chex.assert_rank(values, 1)
    chex.assert_equal_shape([values, valid])
    mask = action_valid(valid)
    safe = jnp.where(valid.astype(bool), values, 0.0)
    rewards = gamma * safe[1:] - safe[:-1]
    return jnp.where(mask, rewards, 0.0).astype(values.dtype)


def sparse_rewards(values: Array, valid: Array, gamma: float | Array) -> Array:
    """The sparse ablation: all rewards zero; same signature and shape as `shaped_rewards`.

    Fed to `rftf_advantages` it gives A_t = eta * I on every valid action (outcome only).

    Args:
      values: [T+1] float (only its shape and dtype are used).
      valid: [T+1] bool.
      gamma: unused; kept so the two reward functions are interchangeable.

    Returns:
      [T] float zeros.
    """
    del gamma
    chex.assert_rank(values, 1)
    chex.assert_equal_shape([values, valid])
    return jnp.zeros(values.shape[0] - 1, values.dtype)


def rftf_advantages(
    rewards: Array,
    valid: Array,
    success: bool | Array,
    gamma: float | Array,
    lam: float | Array,
    eta_success: float | Array = 0.25,
    eta_failure: float | Array = 1.0,
) -> Array:
    """RFTF advantage: the episode outcome plus a lambda-discounted sum of shaped rewards.

        A_t = eta * (I + sum_{n=t}^{L-1} (gamma * lam)^(n - t) * R_n)     for t = 0 .. L-1,
        A_t = 0                                                           for t >= L,

    with I = +1, eta = eta_success on success and I = -1, eta = eta_failure on failure.
    Computed by a reverse `jax.lax.scan` of G_t = R_t + gamma * lam * G_{t+1} (G_L = 0); the
    scan restarts at zero at every invalid step, so with a prefix mask only n < L contribute.

    Identities (tested): with lam = 0, A_t = eta * (I + R_t); with gamma = lam = 1 and
    R_t = v_{t+1} - v_t the sum telescopes, A_t = eta * (I + v_L - v_t).

    Args:
      rewards: [T] float, R_0 .. R_{T-1} (e.g. from `shaped_rewards` or `sparse_rewards`).
      valid: [T] bool, marks the actions a_0 .. a_{L-1} (prefix mask, see `action_valid`).
      success: scalar bool (or 0/1), whether the episode succeeded.
      gamma: scalar discount.
      lam: scalar trace parameter lambda.
      eta_success: advantage scale on success (paper: 0.25).
      eta_failure: advantage scale on failure (paper: 1.0).

    Returns:
      [T] float, advantages, zero at invalid steps.
    """
    chex.assert_rank(rewards, 1)
    chex.assert_equal_shape([rewards, valid])
    valid = valid.astype(bool)
    success = jnp.asarray(success).astype(bool)
    chex.assert_rank(success, 0)
    dtype = rewards.dtype
    rewards = jnp.where(valid, rewards, 0.0)
    discount = jnp.asarray(gamma * lam, dtype)

    def body(g_next, x):
        r, m = x
        g = jnp.where(m, r + discount * g_next, 0.0)
        return g, g

    _, returns = jax.lax.scan(body, jnp.zeros((), dtype), (rewards, valid), reverse=True)
    indicator = jnp.where(success, 1.0, -1.0)
    eta = jnp.where(success, eta_success, eta_failure)
    return jnp.where(valid, eta * (indicator + returns), 0.0).astype(dtype)


def episode_advantages(
    values: Array,
    state_valid: Array,
    success: bool | Array,
    gamma: float | Array,
    lam: float | Array,
    eta_success: float | Array = 0.25,
    eta_failure: float | Array = 1.0,
    dense: bool | Array = True,
) -> tuple[Array, Array]:
    """One episode from raw values to advantages: normalise -> reward -> advantage.

        v' = normalize_values(v),  R_t = dense * (gamma * v'_{t+1} - v'_t),
        A  = rftf_advantages(R, action_valid(state_valid), success, gamma, lam, ...).

    ``dense`` may be a Python bool or a traced scalar: the sparse ablation (dense = False) runs
    the very same code with the rewards multiplied by zero, giving A_t = eta * I.

    Args:
      values: [T+1] float, raw value-model outputs for s_0 .. s_T.
      state_valid: [T+1] bool, prefix mask of the states s_0 .. s_L.
      success, gamma, lam, eta_success, eta_failure: as in `rftf_advantages`.
      dense: use the temporal-feedback rewards (True) or the sparse ablation (False).

    Returns:
      (advantages [T], rewards [T]), both zero beyond L.
    """
    normalized = normalize_values(values, state_valid)
    rewards = shaped_rewards(normalized, state_valid, gamma)
    rewards = rewards * jnp.asarray(dense, rewards.dtype)
    advantages = rftf_advantages(
        rewards, action_valid(state_valid), success, gamma, lam, eta_success, eta_failure
    )
    return advantages, rewards
