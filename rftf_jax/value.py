"""Value model: the temporal ranking loss and its diagnostics (math part).

The value model is trained on demonstrations without their actions: within a window of frames
taken in time order from one (successful) episode, later frames should score higher. This module
holds the pure math: the loss on one window, its batched mean, and two diagnostics (pairwise
ordering accuracy and the Spearman correlation between value and time). It imports jax and
nothing of the env or the model. The model-dependent training step (value head on the policy
backbone, optimizer update) will be added to this module later by another engineer.

Conventions: one window is ``values`` [n] (the model's scores of frames f_0 .. f_{n-1} in
increasing time order) with ``valid`` [n] bool marking real frames; invalid frames (padding) may
hold anything, even NaN, and never affect results or gradients. ``valid`` need not be a prefix.
A pair (i, j) counts when i < j and both frames are valid.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

Array = jax.Array


def _pair_mask(valid: Array) -> Array:
    """[n] bool -> [n, n] bool, M[i, j] = valid_i & valid_j & (i < j)."""
    n = valid.shape[0]
    upper = jnp.triu(jnp.ones((n, n), bool), k=1)
    return upper & valid[:, None] & valid[None, :]


def temporal_ranking_loss(values: Array, valid: Array) -> Array:
    """Pairwise temporal ranking loss on one window (Bradley-Terry on time order).

        loss = -(1 / P) * sum_{i < j, both valid} log sigmoid(v_j - v_i),

    P the number of valid pairs; loss = 0 when P = 0 (fewer than two valid frames). Computed
    with ``jax.nn.log_sigmoid``, so it is finite for any finite values. A batch of windows is
    `batched_temporal_ranking_loss`, or by hand::

        losses = jax.vmap(temporal_ranking_loss)(values, valid)   # [B, n], [B, n] -> [B]

    Args:
      values: [n] float, scores of the frames in time order.
      valid: [n] bool.

    Returns:
      scalar loss.
    """
    chex.assert_rank(values, 1)
    chex.assert_equal_shape([values, valid])
    valid = valid.astype(bool)
    v = jnp.where(valid, values, 0.0)
    pairs = _pair_mask(valid)
    diff = v[None, :] - v[:, None]  # diff[i, j] = v_j - v_i
    log_lik = jnp.where(pairs, jax.nn.log_sigmoid(diff), 0.0)
    num_pairs = jnp.sum(pairs)
    return -jnp.sum(log_lik) / jnp.maximum(num_pairs, 1).astype(log_lik.dtype)


def num_valid_pairs(valid: Array) -> Array:
    """Number of valid pairs in a window: m (m - 1) / 2 for m valid frames. [n] -> int32 []."""
    chex.assert_rank(valid, 1)
    m = jnp.sum(valid.astype(jnp.int32))
    return m * (m - 1) // 2


def batched_temporal_ranking_loss(values: Array, valid: Array) -> Array:
    """Mean of `temporal_ranking_loss` over the windows that have at least one valid pair.

        loss = (1 / |W|) sum_{b in W} loss_b,   W = {b : P_b > 0};  0 when W is empty.

    Every usable window weighs the same, whatever its number of pairs.

    Args:
      values: [B, n] float.
      valid: [B, n] bool.

    Returns:
      scalar loss.
    """
    chex.assert_rank(values, 2)
    chex.assert_equal_shape([values, valid])
    losses = jax.vmap(temporal_ranking_loss)(values, valid)
    usable = jax.vmap(num_valid_pairs)(valid) > 0
    count = jnp.sum(usable)
    return jnp.sum(jnp.where(usable, losses, 0.0)) / jnp.maximum(count, 1).astype(losses.dtype)


def ordering_accuracy(values: Array, valid: Array) -> tuple[Array, Array]:
    """Pairs the model orders correctly: (correct, count), to be summed before dividing.

        correct = #{i < j, both valid : v_j > v_i}   (ties count as wrong),
        count   = #{i < j, both valid}.

    Accuracy over a batch is ``sum(correct) / max(sum(count), 1)`` (pairs weigh equally).

    Args:
      values: [n] float.
      valid: [n] bool.

    Returns:
      (correct int32 [], count int32 []).
    """
    chex.assert_rank(values, 1)
    chex.assert_equal_shape([values, valid])
    valid = valid.astype(bool)
    v = jnp.where(valid, values, 0.0)
    pairs = _pair_mask(valid)
    correct = jnp.sum(pairs & (v[None, :] > v[:, None]))
    return correct.astype(jnp.int32), jnp.sum(pairs).astype(jnp.int32)


def _average_ranks(x: Array, valid: Array) -> Array:
    """0-based ranks of x among the valid entries, ties given their average rank. O(n^2)."""
    less = jnp.sum(valid[None, :] & (x[None, :] < x[:, None]), axis=1)
    equal = jnp.sum(valid[None, :] & (x[None, :] == x[:, None]), axis=1)  # includes self
    return less + 0.5 * (equal - 1)


def spearman_time_correlation(values: Array, valid: Array) -> Array:
    """Spearman rank correlation between value and time over the valid frames of one episode.

        rho = pearson(rank(v), rank(t)) over valid frames,

    where rank(t) is the position among the valid frames (0 .. m-1, no ties) and tied values get
    their average rank (as scipy.stats.spearmanr). Without ties this equals
    1 - 6 sum_i d_i^2 / (m (m^2 - 1)), d_i the rank difference. Returns 0 when it is undefined:
    fewer than two valid frames, or all valid values equal. O(n^2) memory and time.

    Args:
      values: [n] float, in time order.
      valid: [n] bool.

    Returns:
      scalar in [-1, 1].
    """
    chex.assert_rank(values, 1)
    chex.assert_equal_shape([values, valid])
    valid = valid.astype(bool)
    dtype = jnp.result_type(values, jnp.float32)
    v = jnp.where(valid, values, 0.0)
    m = jnp.sum(valid).astype(dtype)
    rank_v = _average_ranks(v, valid).astype(dtype)
    rank_t = (jnp.cumsum(valid) - 1).astype(dtype)
    mean_rank = (m - 1.0) / 2.0  # both rank vectors have this mean over the valid frames
    dv = jnp.where(valid, rank_v - mean_rank, 0.0)
    dt = jnp.where(valid, rank_t - mean_rank, 0.0)
    cov = jnp.sum(dv * dt)
    var_v = jnp.sum(dv * dv)
    var_t = jnp.sum(dt * dt)
    ok = (var_v > 0) & (var_t > 0)
    denom = jnp.sqrt(jnp.where(ok, var_v * var_t, 1.0))
    return jnp.where(ok, cov / denom, 0.0)
