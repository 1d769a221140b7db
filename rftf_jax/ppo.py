"""PPO pieces for RFTF fine-tuning: clipped surrogate, KL to the base policy, its coefficient.

Pure functions of per-step log-probabilities; the action distribution that produces them (the
1000-bin discretised Gaussian and the gripper Bernoulli) lives in `rftf_jax.distributions`.
Functions work on any shape (typically [T] for one episode or [B, T] for a minibatch); ``valid``
marks the real steps and every mean is taken over valid entries only. Invalid entries may hold
anything (even inf/NaN log-probs from padded steps): they are masked before any arithmetic, so
they affect neither the loss nor its gradient. This module imports jax and nothing of the env.

Typical use inside the loss (``kl_coef`` from `adapt_kl_coef`, updated once per iteration)::

    pg_loss, pg_metrics = clipped_surrogate(logp, batch.logp_old, batch.adv, batch.valid, 0.2)
    kl = kl_to_reference(logp, batch.logp_ref, batch.valid)
    loss = pg_loss + kl_coef * kl
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

Array = jax.Array


class SurrogateMetrics(NamedTuple):
    """Diagnostics of `clipped_surrogate`, all scalars over valid steps (``._asdict()`` to log).

    Attributes:
      clip_fraction: share of steps with |r - 1| > clip_eps (the usual PPO statistic).
      clip_active_fraction: share of steps where the clipped branch is the minimum and the
        gradient is zero (r > 1 + eps with A > 0, or r < 1 - eps with A < 0).
      ratio_mean, ratio_min, ratio_max: statistics of r = pi / pi_old (1 when no valid step).
      approx_kl: mean of (r - 1) - log r, the k3 estimate of KL(pi_old || pi) from rollout
        samples; non-negative.
    """

    clip_fraction: Array
    clip_active_fraction: Array
    ratio_mean: Array
    ratio_min: Array
    ratio_max: Array
    approx_kl: Array


def _masked_mean(x: Array, valid: Array) -> Array:
    """sum(valid * x) / max(sum(valid), 1); 0 when nothing is valid."""
    count = jnp.sum(valid)
    return jnp.sum(jnp.where(valid, x, 0.0)) / jnp.maximum(count, 1).astype(x.dtype)


def clipped_surrogate(
    logp: Array,
    logp_old: Array,
    advantages: Array,
    valid: Array,
    clip_eps: float | Array,
) -> tuple[Array, SurrogateMetrics]:
    """PPO clipped surrogate loss.

        r_t  = exp(logp_t - sg(logp_old_t)),
        loss = -(1 / |V|) sum_{t in V} min(r_t * sg(A_t), clip(r_t, 1 - eps, 1 + eps) * sg(A_t)),

    V the valid steps and sg the stop-gradient (targets: old log-probs and advantages). The loss
    is 0 (with zero gradient) when no step is valid.

    Args:
      logp: [...] float, log pi_theta(a_t | s_t), differentiated.
      logp_old: [...] float, log-probs under the rollout policy.
      advantages: [...] float, e.g. from `rftf_jax.rewards.rftf_advantages`.
      valid: [...] bool, marks the real steps.
      clip_eps: scalar epsilon.

    Returns:
      (loss scalar, SurrogateMetrics).
    """
    chex.assert_equal_shape([logp, logp_old, advantages, valid])
    valid = valid.astype(bool)
    logp_old = jax.lax.stop_gradient(logp_old)
    advantages = jax.lax.stop_gradient(jnp.where(valid, advantages, 0.0))
    log_ratio = jnp.where(valid, logp - logp_old, 0.0)
    ratio = jnp.exp(log_ratio)
    clipped_ratio = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps)
    surrogate = jnp.minimum(ratio * advantages, clipped_ratio * advantages)
    loss = -_masked_mean(surrogate, valid)

    ratio_sg = jax.lax.stop_gradient(ratio)
    log_ratio_sg = jax.lax.stop_gradient(log_ratio)
    outside = jnp.abs(ratio_sg - 1.0) > clip_eps
    active = ((ratio_sg > 1.0 + clip_eps) & (advantages > 0)) | (
        (ratio_sg < 1.0 - clip_eps) & (advantages < 0)
    )
    any_valid = jnp.any(valid)
    metrics = SurrogateMetrics(
        clip_fraction=_masked_mean(outside.astype(ratio.dtype), valid),
        clip_active_fraction=_masked_mean(active.astype(ratio.dtype), valid),
        ratio_mean=jnp.where(any_valid, _masked_mean(ratio_sg, valid), 1.0),
        ratio_min=jnp.where(any_valid, jnp.min(jnp.where(valid, ratio_sg, jnp.inf)), 1.0),
        ratio_max=jnp.where(any_valid, jnp.max(jnp.where(valid, ratio_sg, -jnp.inf)), 1.0),
        approx_kl=_masked_mean(jnp.expm1(log_ratio_sg) - log_ratio_sg, valid),
    )
    return loss, metrics


KL_ESTIMATORS = ("k3", "k2")


def kl_to_reference(logp: Array, logp_ref: Array, valid: Array, estimator: str = "k3") -> Array:
    """Estimate of KL(pi_theta || pi_ref) from actions sampled by (about) pi_theta.

        d_t = sg(logp_ref_t) - logp_t,
        k3 (default, the issue's):  KL ~= (1 / |V|) sum_{t in V} exp(d_t) - d_t - 1,
        k2:                         KL ~= (1 / |V|) sum_{t in V} d_t^2 / 2,

    both >= 0 termwise, 0 iff logp == logp_ref, and equal to second order in d. k3 is evaluated as
    expm1(d) - d for precision at small d. The actions come from the rollout policy, so once the
    updated policy gives them far less probability than the base does (d of tens of nats, seen at
    lr >= 1e-3 in session 30), k3 and its gradient grow as exp(d) (to 3.8e10); k2 grows as d^2 and
    its gradient as d. 0 when no step is valid.

    Args:
      logp: [...] float, log pi_theta(a_t | s_t), differentiated.
      logp_ref: [...] float, log-probs under the frozen reference (base) policy.
      valid: [...] bool.
      estimator: "k3" or "k2" (static).

    Returns:
      scalar.
    """
    if estimator not in KL_ESTIMATORS:
        raise ValueError(f"estimator must be one of {KL_ESTIMATORS}, got {estimator!r}")
    chex.assert_equal_shape([logp, logp_ref, valid])
    valid = valid.astype(bool)
    d = jnp.where(valid, jax.lax.stop_gradient(logp_ref) - logp, 0.0)
    terms = jnp.expm1(d) - d if estimator == "k3" else 0.5 * jnp.square(d)
    return _masked_mean(terms, valid)


ADVANTAGE_NORMS = ("none", "batch", "task")


def standardize_advantages(
    advantages: Array,
    valid: Array,
    group: Array | None = None,
    num_groups: int = 1,
    eps: float = 1e-8,
) -> Array:
    """Advantages centred per group and scaled to unit spread over a batch of episodes.

        c_{e,t} = A_{e,t} - mean_g,   mean_g = mean of A over the valid steps of group g's episodes,
        A'_{e,t} = c_{e,t} / (std + eps),   std = sqrt(mean over all valid steps of c^2),

    with g = group[e] (one group when ``group`` is None: the usual PPO batch normalisation). RFTF's
    advantage is mostly the outcome term eta * I, the same for every step of an episode: centred
    per task, a task whose episodes all fail (or all succeed) in the batch keeps only its shaped
    part, and the others compare an episode with its task's mean instead of with zero. Zero at
    invalid steps; all zeros when the valid advantages are constant within every group.

    Args:
      advantages: [N, T] float, e.g. `rewards.rftf_advantages` per episode.
      valid: [N, T] bool.
      group: [N] int in [0, num_groups), e.g. each episode's task id; None for one group.
      num_groups: static number of groups.
      eps: added to the spread.

    Returns:
      [N, T] float.
    """
    chex.assert_rank(advantages, 2)
    chex.assert_equal_shape([advantages, valid])
    valid = valid.astype(bool)
    adv = jnp.where(valid, advantages, 0.0)
    g = jnp.zeros(adv.shape[0], jnp.int32) if group is None else jnp.asarray(group, jnp.int32)
    sums = jax.ops.segment_sum(adv.sum(1), g, num_groups)
    counts = jax.ops.segment_sum(valid.sum(1).astype(adv.dtype), g, num_groups)
    mean = sums / jnp.maximum(counts, 1.0)
    centred = jnp.where(valid, adv - mean[g][:, None], 0.0)
    std = jnp.sqrt(_masked_mean(jnp.square(centred), valid))
    return (centred / (std + eps)).astype(advantages.dtype)


def adapt_kl_coef(
    coef: float | Array,
    kl: float | Array,
    target: float | Array,
    factor: float = 2.0,
    tolerance: float = 1.5,
) -> Array:
    """Adaptive KL coefficient (PPO-penalty rule).

        coef * factor   if kl > tolerance * target,
        coef / factor   if kl < target / tolerance,
        coef            otherwise (boundaries included),

    with factor = 2 and tolerance = 1.5 by default. Scalars or matching arrays; jit-able.

    Args:
      coef: current coefficient beta.
      kl: measured KL (e.g. the mean `kl_to_reference` over the last iteration).
      target: target KL.
      factor: multiplicative step.
      tolerance: width of the dead band around the target.

    Returns:
      the new coefficient, same dtype as ``coef`` (float32 for Python floats).
    """
    coef = jnp.asarray(coef, jnp.result_type(coef, jnp.float32))
    up = kl > tolerance * target
    down = kl < target / tolerance
    return jnp.where(up, coef * factor, jnp.where(down, coef / factor, coef)).astype(coef.dtype)
