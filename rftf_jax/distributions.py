"""The policy's action distribution: a 1000-bin discretised Gaussian per arm dimension plus a
Bernoulli gripper.

The policy head outputs, per step, ``mean`` [6] and ``log_std`` [6] for the arm dimensions
(dx, dy, dz, droll, dpitch, dyaw; each action in [-1, 1]) and one ``gripper_logit`` [] for the
gripper (action +1 open with probability sigmoid(logit), -1 close). Environment actions are
7-d: ``action = [arm (6), gripper (1)]``.

Discretisation (``N = num_bins``, default 1000):

* bin edges ``e_k = linspace(-1, 1, N + 1)[k]``, bin width ``w = 2 / N``;
* bin k covers [e_k, e_{k+1}), except that bin 0 covers (-inf, e_1) and bin N-1 covers
  [e_{N-1}, +inf): the two outer bins absorb the Gaussian tails, so the N probabilities sum to
  one exactly (up to rounding);
* P(bin k) = Phi(z_{k+1}) - Phi(z_k), z_k = (e_k - mean) / std, Phi the standard normal CDF;
* the executed action is the bin centre, ``bin_centers(N)[k]``; ``bin_index`` maps any action
  back to its bin (clipping to [-1, 1]), and ``bin_index(bin_centers(N)) == arange(N)``.

Sampling a bin is exactly ``bin_index(mean + std * eps)``, eps ~ N(0, 1): clipping to [-1, 1]
and flooring a continuous Gaussian sample gives the same distribution.

Log-probabilities are computed in log space with ``jax.scipy.special.log_ndtr`` and a stable
``log(1 - exp(x))``, mirrored to the lower tail (Phi(b) - Phi(a) = Phi(-a) - Phi(-b)), so bins
many standard deviations away give large negative but finite values, with finite gradients.
In float32 a narrow bin's log-probability near the mode is accurate to about 1e-5..1e-4
(absolute) for std <= 1 and a few 1e-4 at std ~ 7, because the mass is a difference of two CDF
values; tail bins keep ~1e-5 relative accuracy. Gradients are finite everywhere (tested down to
log_std = -20). Keep ``log_std`` in a sane range (the model should clip it, e.g. to [-5, 2]); for
a ``std`` many orders of magnitude wider than a bin the CDF difference rounds to zero and the
log-probability is clamped (finite, but not accurate).

All functions are elementwise over leading dimensions unless stated; ``num_bins`` is static.
"""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
from jax.scipy.special import log_ndtr

Array = jax.Array

NUM_BINS = 1000
ARM_DIMS = 6
ACTION_DIM = ARM_DIMS + 1

_LOG2 = math.log(2.0)
_HALF_LOG_2PI_E = 0.5 * math.log(2.0 * math.pi * math.e)
# log(1 - exp(x)) is evaluated at x <= -_TINY, so two equal CDF values give log(_TINY) ~ -69
# instead of -inf.
_TINY = 1e-30


def bin_edges(num_bins: int = NUM_BINS) -> Array:
    """[num_bins + 1] float32: linspace(-1, 1, num_bins + 1)."""
    return jnp.linspace(-1.0, 1.0, num_bins + 1, dtype=jnp.float32)


def bin_centers(num_bins: int = NUM_BINS) -> Array:
    """[num_bins] float32: the midpoints (e_k + e_{k+1}) / 2, the actions that are executed."""
    edges = bin_edges(num_bins)
    return 0.5 * (edges[:-1] + edges[1:])


def bin_index(action: Array, num_bins: int = NUM_BINS) -> Array:
    """Bin of each action: k = clip(floor((a + 1) / 2 * N), 0, N - 1).

    Actions below -1 fall in bin 0, actions at or above +1 in bin N-1 (the tail bins).

    Args:
      action: [...] float, continuous arm actions.
      num_bins: N.

    Returns:
      [...] int32 bin indices in [0, N-1].
    """
    k = jnp.floor((action + 1.0) * (0.5 * num_bins))
    return jnp.clip(k, 0, num_bins - 1).astype(jnp.int32)


def _log1mexp(x: Array) -> Array:
    """log(1 - exp(x)) for x <= 0, stable at both ends (Maechler 2012), NaN-free gradients."""
    x = jnp.minimum(x, -_TINY)
    near_zero = x > -_LOG2
    return jnp.where(
        near_zero,
        jnp.log(-jnp.expm1(x)),
        jnp.log1p(-jnp.exp(jnp.minimum(x, -_LOG2))),
    )


def _log_prob(mean: Array, log_std: Array, bins: Array, num_bins: int) -> Array:
    """Broadcasting core of `discretized_gaussian_log_prob` (no shape asserts)."""
    dtype = jnp.result_type(mean, log_std, jnp.float32)
    edges = bin_edges(num_bins).astype(dtype)
    inv_std = jnp.exp(-log_std)
    z_lo = (edges[bins] - mean) * inv_std  # lower edge, standardised
    z_hi = (edges[bins + 1] - mean) * inv_std  # upper edge, standardised
    # Phi(z_hi) - Phi(z_lo) = Phi(-z_lo) - Phi(-z_hi): evaluate on the side where the CDF values
    # are small (the lower tail), where log_ndtr keeps full relative precision.
    flip = (z_lo + z_hi) > 0
    a = jnp.where(flip, -z_hi, z_lo)
    b = jnp.where(flip, -z_lo, z_hi)
    # The outer bins absorb the tails: P(bin 0) = Phi(z_1), P(bin N-1) = Phi(-z_{N-1}); there the
    # log1mexp correction (lower edge at -inf) is dropped. Two log_ndtr calls in all.
    first, last = bins == 0, bins == num_bins - 1
    b = jnp.where(first, z_hi, jnp.where(last, -z_lo, b))
    log_b = log_ndtr(b)
    correction = _log1mexp(log_ndtr(a) - log_b)  # finite everywhere, discarded at the tails
    return log_b + jnp.where(first | last, 0.0, correction)


def discretized_gaussian_log_prob(
    mean: Array, log_std: Array, bins: Array, num_bins: int = NUM_BINS
) -> Array:
    """Log-probability of bins under the discretised Gaussian (per dimension, not summed).

        log P(k) = log(Phi(z_{k+1}) - Phi(z_k)),  z_k = (e_k - mean) / exp(log_std),
        with z_0 = -inf and z_N = +inf (tail bins).

    Args:
      mean: [...] float, Gaussian means (any shape, e.g. [6]).
      log_std: [...] float, same shape.
      bins: [...] int, same shape, bin indices in [0, N-1].
      num_bins: N (static).

    Returns:
      [...] float log-probabilities, finite for finite inputs.
    """
    chex.assert_equal_shape([mean, log_std, bins])
    chex.assert_type(bins, int)
    return _log_prob(mean, log_std, bins, num_bins)


def discretized_gaussian_all_log_probs(mean: Array, log_std: Array, num_bins: int = NUM_BINS) -> Array:
    """Log-probabilities of every bin: [...] -> [..., N]; logsumexp over the last axis is 0."""
    chex.assert_equal_shape([mean, log_std])
    bins = jnp.arange(num_bins, dtype=jnp.int32)
    return _log_prob(mean[..., None], log_std[..., None], bins, num_bins)


def sample_discretized_gaussian(
    key: Array, mean: Array, log_std: Array, num_bins: int = NUM_BINS
) -> tuple[Array, Array]:
    """Sample bins: k = bin_index(mean + exp(log_std) * eps), eps ~ N(0, 1).

    Args:
      key: PRNG key.
      mean, log_std: [...] float.
      num_bins: N (static).

    Returns:
      (bins [...] int32, action [...] float32 at the bin centres).
    """
    chex.assert_equal_shape([mean, log_std])
    eps = jax.random.normal(key, mean.shape, jnp.result_type(mean, jnp.float32))
    bins = bin_index(mean + jnp.exp(log_std) * eps, num_bins)
    return bins, bin_centers(num_bins)[bins]


def discretized_gaussian_entropy(
    mean: Array, log_std: Array, num_bins: int = NUM_BINS, exact: bool = False
) -> Array:
    """Entropy of the discretised Gaussian, per dimension (for logging).

    ``exact=False`` (default, cheap, APPROXIMATE): the differential entropy minus log(bin width),

        H ~= 0.5 * log(2 pi e) + log_std - log(2 / N),

    clipped to [0, log N]. It is accurate when std >> 2/N and little mass falls outside [-1, 1];
    it ignores the tail bins (overestimates when the mean is near or beyond +-1).
    ``exact=True``: -sum_k P(k) log P(k) over all N bins (costs N log-probs per dimension).

    Args:
      mean, log_std: [...] float.
      num_bins: N (static).
      exact: Python bool (static).

    Returns:
      [...] float entropies in nats.
    """
    chex.assert_equal_shape([mean, log_std])
    if exact:
        logp = discretized_gaussian_all_log_probs(mean, log_std, num_bins)
        return -jnp.sum(jnp.exp(logp) * logp, axis=-1)
    approx = _HALF_LOG_2PI_E + log_std - math.log(2.0 / num_bins)
    return jnp.clip(approx, 0.0, math.log(num_bins))


def gripper_log_prob(logit: Array, gripper_action: Array) -> Array:
    """Bernoulli log-probability of the gripper action.

        log P(open) = log sigmoid(logit),  log P(close) = log sigmoid(-logit),
        open iff gripper_action > 0 (the env uses +1 open, -1 close).

    Args:
      logit: [...] float, the head's open logit.
      gripper_action: [...] float (+-1), same shape.

    Returns:
      [...] float.
    """
    chex.assert_equal_shape([logit, gripper_action])
    return jnp.where(gripper_action > 0, jax.nn.log_sigmoid(logit), jax.nn.log_sigmoid(-logit))


def sample_gripper(key: Array, logit: Array) -> Array:
    """Sample the gripper: +1 (open) with probability sigmoid(logit), else -1 (close).

    Args:
      key: PRNG key.
      logit: [...] float.

    Returns:
      [...] float32 in {-1, +1}.
    """
    is_open = jax.random.bernoulli(key, jax.nn.sigmoid(logit))
    return jnp.where(is_open, 1.0, -1.0).astype(jnp.result_type(logit, jnp.float32))


def gripper_entropy(logit: Array) -> Array:
    """Exact Bernoulli entropy: H = softplus(-|l|) + |l| * sigmoid(-|l|) (symmetric in l)."""
    a = jnp.abs(logit)
    return jax.nn.softplus(-a) + a * jax.nn.sigmoid(-a)


def action_log_prob(
    mean: Array,
    log_std: Array,
    gripper_logit: Array,
    action: Array,
    num_bins: int = NUM_BINS,
) -> Array:
    """Log-probability of a 7-d action: six arm bins plus the gripper.

        log pi(a) = sum_{d=0}^{5} log P_d(bin_index(a_d)) + log P_grip(a_6).

    The arm actions are binned with `bin_index`, so this takes executed actions (bin centres,
    as from `sample_action`) and continuous demonstration actions (for behaviour cloning) alike.

    Args:
      mean: [..., 6] float.
      log_std: [..., 6] float.
      gripper_logit: [...] float.
      action: [..., 7] float, arm deltas in [-1, 1] then gripper +-1.
      num_bins: N (static).

    Returns:
      [...] float.
    """
    chex.assert_equal_shape([mean, log_std])
    chex.assert_axis_dimension(mean, -1, ARM_DIMS)
    chex.assert_axis_dimension(action, -1, ACTION_DIM)
    chex.assert_equal_shape([gripper_logit, action[..., 0]])
    bins = bin_index(action[..., :ARM_DIMS], num_bins)
    arm = jnp.sum(_log_prob(mean, log_std, bins, num_bins), axis=-1)
    return arm + gripper_log_prob(gripper_logit, action[..., ARM_DIMS])


def sample_action(
    key: Array,
    mean: Array,
    log_std: Array,
    gripper_logit: Array,
    num_bins: int = NUM_BINS,
) -> Array:
    """Sample a 7-d action: arm at the sampled bin centres, then the gripper (+-1).

    ``bin_index(action[..., :6])`` recovers the sampled bins exactly, so a rollout needs to
    store only the action.

    Args:
      key: PRNG key.
      mean, log_std: [..., 6] float.
      gripper_logit: [...] float.
      num_bins: N (static).

    Returns:
      [..., 7] float32.
    """
    chex.assert_equal_shape([mean, log_std])
    chex.assert_axis_dimension(mean, -1, ARM_DIMS)
    chex.assert_equal_shape([gripper_logit, mean[..., 0]])
    arm_key, grip_key = jax.random.split(key)
    _, arm = sample_discretized_gaussian(arm_key, mean, log_std, num_bins)
    grip = sample_gripper(grip_key, gripper_logit)
    return jnp.concatenate([arm, grip[..., None].astype(arm.dtype)], axis=-1)


def deterministic_action(mean: Array, gripper_logit: Array, num_bins: int = NUM_BINS) -> Array:
    """Greedy 7-d action: the centre of the bin that contains the mean, gripper sign(logit).

    This is the most likely bin except when a tail bin collects more mass (wide std, mean near
    the boundary).

    Args:
      mean: [..., 6] float.
      gripper_logit: [...] float.
      num_bins: N (static).

    Returns:
      [..., 7] float32.
    """
    chex.assert_axis_dimension(mean, -1, ARM_DIMS)
    chex.assert_equal_shape([gripper_logit, mean[..., 0]])
    arm = bin_centers(num_bins)[bin_index(mean, num_bins)]
    grip = jnp.where(gripper_logit > 0, 1.0, -1.0).astype(arm.dtype)
    return jnp.concatenate([arm, grip[..., None]], axis=-1)


def action_entropy(
    mean: Array,
    log_std: Array,
    gripper_logit: Array,
    num_bins: int = NUM_BINS,
    exact: bool = False,
) -> Array:
    """Entropy of the 7-d action distribution (independent parts, so the entropies add).

        H = sum_{d=0}^{5} H_d (approximate unless exact=True, see
        `discretized_gaussian_entropy`) + H_grip (exact).

    Args:
      mean, log_std: [..., 6] float.
      gripper_logit: [...] float.
      num_bins: N (static).
      exact: Python bool (static).

    Returns:
      [...] float, nats.
    """
    chex.assert_axis_dimension(mean, -1, ARM_DIMS)
    arm = discretized_gaussian_entropy(mean, log_std, num_bins, exact)
    return jnp.sum(arm, axis=-1) + gripper_entropy(gripper_logit)
