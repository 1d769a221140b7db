"""Hand-worked values for rftf_jax.ppo and the action distribution in rftf_jax.distributions."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jit_helpers import jit_numpy

from rftf_jax import distributions as dist
from rftf_jax import ppo

clipped_surrogate = jit_numpy(ppo.clipped_surrogate)
kl_to_reference = jit_numpy(ppo.kl_to_reference)
adapt_kl_coef = jit_numpy(ppo.adapt_kl_coef)

N = 1000


bin_index = jit_numpy(dist.bin_index, static_argnames="num_bins")
bin_centers = jit_numpy(dist.bin_centers, static_argnames="num_bins")
bin_edges = jit_numpy(dist.bin_edges, static_argnames="num_bins")
discretized_gaussian_log_prob = jit_numpy(dist.discretized_gaussian_log_prob, static_argnames="num_bins")
discretized_gaussian_all_log_probs = jit_numpy(
    dist.discretized_gaussian_all_log_probs, static_argnames="num_bins"
)
sample_discretized_gaussian = jit_numpy(dist.sample_discretized_gaussian, static_argnames="num_bins")
discretized_gaussian_entropy = jit_numpy(
    dist.discretized_gaussian_entropy, static_argnames=("num_bins", "exact")
)
gripper_log_prob = jit_numpy(dist.gripper_log_prob)
sample_gripper = jit_numpy(dist.sample_gripper)
gripper_entropy = jit_numpy(dist.gripper_entropy)
action_log_prob = jit_numpy(dist.action_log_prob, static_argnames="num_bins")
sample_action = jit_numpy(dist.sample_action, static_argnames="num_bins")
deterministic_action = jit_numpy(dist.deterministic_action, static_argnames="num_bins")
action_entropy = jit_numpy(dist.action_entropy, static_argnames=("num_bins", "exact"))

# ---------------------------------------------------------------------------------------------
# Clipped surrogate
# ---------------------------------------------------------------------------------------------

# Ratios r = [1.5, 0.5, 1.1, 0.7, (2.0 invalid)], advantages [1, 1, -1, -1, (5 invalid)], eps 0.2:
#   r=1.5, A=+1: min(1.5, 1.2)   = 1.2   clipped branch (no gradient)
#   r=0.5, A=+1: min(0.5, 0.8)   = 0.5   unclipped, although |r - 1| > eps
#   r=1.1, A=-1: min(-1.1, -1.1) = -1.1  inside the band
#   r=0.7, A=-1: min(-0.7, -0.8) = -0.8  clipped branch (no gradient)
# loss = -(1.2 + 0.5 - 1.1 - 0.8) / 4 = 0.05.
RATIOS = np.array([1.5, 0.5, 1.1, 0.7, 2.0], np.float32)
ADV = np.array([1.0, 1.0, -1.0, -1.0, 5.0], np.float32)
VALID = np.array([1, 1, 1, 1, 0], bool)
LOGP_OLD = np.array([-1.0, -2.0, -0.5, -3.0, -1.0], np.float32)
LOGP = LOGP_OLD + np.log(RATIOS)


def test_clipped_surrogate_hand_worked():
    loss, m = clipped_surrogate(LOGP, LOGP_OLD, ADV, VALID, 0.2)
    np.testing.assert_allclose(loss, 0.05, atol=1e-6)
    np.testing.assert_allclose(m.clip_fraction, 0.75)  # 1.5, 0.5, 0.7 outside [0.8, 1.2]
    np.testing.assert_allclose(m.clip_active_fraction, 0.5)  # 1.5 (A>0) and 0.7 (A<0)
    np.testing.assert_allclose(m.ratio_mean, (1.5 + 0.5 + 1.1 + 0.7) / 4, rtol=1e-6)
    np.testing.assert_allclose(m.ratio_min, 0.5, rtol=1e-6)
    np.testing.assert_allclose(m.ratio_max, 1.5, rtol=1e-6)
    r = RATIOS[:4].astype(np.float64)
    np.testing.assert_allclose(m.approx_kl, np.mean(r - 1 - np.log(r)), rtol=1e-5)
    assert set(m._asdict()) >= {"clip_fraction", "approx_kl"}


def test_clipped_surrogate_gradient():
    def f(logp):
        return clipped_surrogate(logp, LOGP_OLD, ADV, VALID, 0.2)[0]

    g = jit_numpy(jax.grad(f))(LOGP)
    # d/dlogp of -(1/4) r A is -(1/4) r A on unclipped steps, 0 on clipped and invalid steps.
    np.testing.assert_allclose(g, [0.0, -0.125, 0.275, 0.0, 0.0], atol=1e-6)


def test_clipped_surrogate_targets_are_stopped():
    def f(logp_old, adv):
        return clipped_surrogate(LOGP, logp_old, adv, VALID, 0.2)[0]

    g_old, g_adv = jit_numpy(jax.grad(f, argnums=(0, 1)))(LOGP_OLD, ADV)
    np.testing.assert_array_equal(g_old, 0.0)
    np.testing.assert_array_equal(g_adv, 0.0)


def test_clipped_surrogate_invalid_garbage_and_empty():
    logp, adv = LOGP.copy(), ADV.copy()
    logp[4], adv[4] = np.inf, np.nan
    loss, m = clipped_surrogate(logp, LOGP_OLD, adv, VALID, 0.2)
    np.testing.assert_allclose(loss, 0.05, atol=1e-6)
    g = jit_numpy(jax.grad(lambda x: clipped_surrogate(x, LOGP_OLD, adv, VALID, 0.2)[0]))(logp)
    assert bool(np.all(np.isfinite(g)))
    assert all(bool(np.isfinite(v)) for v in m)

    none = np.zeros(5, bool)
    loss0, m0 = clipped_surrogate(logp, LOGP_OLD, adv, none, 0.2)
    assert float(loss0) == 0.0 and float(m0.ratio_min) == 1.0 and float(m0.clip_fraction) == 0.0


def test_clipped_surrogate_on_policy_is_minus_mean_advantage():
    adv = np.array([[0.3, -1.0], [2.0, 0.5]])
    logp = np.array([[-1.0, -2.0], [-0.1, -4.0]])
    valid = np.array([[1, 1], [1, 0]], bool)
    loss, m = clipped_surrogate(logp, logp, adv, valid, 0.2)
    np.testing.assert_allclose(loss, -(0.3 - 1.0 + 2.0) / 3, rtol=1e-6)
    assert float(m.clip_fraction) == 0.0 and float(m.approx_kl) == 0.0


# ---------------------------------------------------------------------------------------------
# KL to the reference policy and its adaptive coefficient
# ---------------------------------------------------------------------------------------------


def test_kl_zero_when_equal():
    logp = np.array([-1.0, -3.0, -0.2])
    assert float(kl_to_reference(logp, logp, np.ones(3, bool))) == 0.0


def test_kl_hand_worked_and_positive():
    # d = logp_ref - logp = [ln 2, -ln 2, (invalid)]:
    # (2 - ln 2 - 1) + (1/2 + ln 2 - 1) = 0.5, mean 0.25.
    logp = np.array([-1.0, -1.0, -1.0])
    logp_ref = logp + np.array([math.log(2.0), -math.log(2.0), 50.0])
    valid = np.array([1, 1, 0], bool)
    np.testing.assert_allclose(kl_to_reference(logp, logp_ref, valid), 0.25, rtol=1e-6)
    rng = np.random.default_rng(0)
    for _ in range(5):
        a, b = rng.normal(size=(2, 7)).astype(np.float32)
        assert float(kl_to_reference(a, b, np.ones(7, bool))) > 0


def test_kl_k2_hand_worked_and_quadratic_where_k3_explodes():
    k2 = jit_numpy(ppo.kl_to_reference, static_argnames="estimator")
    # d = [ln 2, -ln 2, (invalid)]: (ln 2)^2 / 2 twice, mean (ln 2)^2 / 2
    logp = np.array([-1.0, -1.0, -1.0])
    logp_ref = logp + np.array([math.log(2.0), -math.log(2.0), 50.0])
    valid = np.array([1, 1, 0], bool)
    np.testing.assert_allclose(k2(logp, logp_ref, valid, estimator="k2"), math.log(2.0) ** 2 / 2, rtol=1e-6)
    # to second order in d the two agree; at d = 30 nats (a policy far from its samples) k3 is ~1e13
    small = np.array([1e-2, -1e-2])
    a = k2(np.zeros(2), small, np.ones(2, bool), estimator="k2")
    b = k2(np.zeros(2), small, np.ones(2, bool), estimator="k3")
    np.testing.assert_allclose(a, b, rtol=1e-2)
    far = np.array([30.0])
    assert float(k2(np.zeros(1), far, np.ones(1, bool), estimator="k2")) == 450.0
    assert float(k2(np.zeros(1), far, np.ones(1, bool), estimator="k3")) > 1e12
    g = jit_numpy(jax.grad(ppo.kl_to_reference), static_argnames="estimator")(
        np.zeros(1), far, np.ones(1, bool), estimator="k2"
    )
    np.testing.assert_allclose(g, [-30.0])  # d/dlogp d^2 / 2 = -d
    with pytest.raises(ValueError, match="estimator"):
        ppo.kl_to_reference(logp, logp_ref, valid, estimator="k1")
    from rftf_jax import finetune

    with pytest.raises(ValueError, match="kl_estimator"):
        finetune.FinetuneConfig(kl_estimator="k1")


def test_kl_gradient_only_through_logp():
    logp, logp_ref = np.array([-1.0, -2.0]), np.array([-1.5, -1.0])
    g, g_ref = jit_numpy(jax.grad(ppo.kl_to_reference, argnums=(0, 1)))(logp, logp_ref, np.ones(2, bool))
    d = np.array([-0.5, 1.0])
    np.testing.assert_allclose(g, -(np.exp(d) - 1) / 2, rtol=1e-6)  # d/dlogp (e^d - d - 1) / 2
    np.testing.assert_array_equal(g_ref, 0.0)


def test_standardize_advantages_hand_worked():
    """One group: the batch's mean and spread; per task: a task whose episodes all failed keeps
    nothing, the others are compared with their task's mean; padding (even NaN) gives zeros."""
    f = jit_numpy(ppo.standardize_advantages, static_argnames="num_groups")
    both = np.ones((2, 2), bool)
    batch = np.array([[3.0, 1.0], [-1.0, -3.0]])  # mean 0, spread sqrt(20 / 4)
    np.testing.assert_allclose(f(batch, both), batch / 5**0.5, rtol=1e-6)
    adv = np.array([[1.0, 1.0, np.nan], [-1.0, -1.0, -1.0], [0.25, 7.0, 7.0]])
    valid = np.array([[1, 1, 0], [1, 1, 1], [1, 0, 0]], bool)
    # task 0 (episodes 0 and 2): mean of 1, 1, 0.25 = 0.75; task 1: -1 everywhere, centred to 0;
    # centred 0.25, 0.25, -0.5 and three zeros: std = sqrt(0.375 / 6) = 0.25
    out = f(adv, valid, np.array([0, 1, 0]), num_groups=3)
    np.testing.assert_allclose(out, [[1, 1, 0], [0, 0, 0], [-2, 0, 0]], atol=1e-6)
    np.testing.assert_array_equal(f(np.full((2, 3), -1.0), np.ones((2, 3), bool)), 0.0)  # constant: zeros
    from rftf_jax import finetune

    with pytest.raises(ValueError, match="advantage_norm"):
        finetune.FinetuneConfig(advantage_norm="median")


@pytest.mark.parametrize(
    "kl, expected",
    [(0.02, 0.2), (0.005, 0.05), (0.01, 0.1), (0.015, 0.1), (0.01 / 1.5, 0.1), (0.0151, 0.2)],
)
def test_adapt_kl_coef(kl, expected):
    np.testing.assert_allclose(adapt_kl_coef(0.1, kl, 0.01), expected, rtol=1e-6)


def test_adapt_kl_coef_jit_vmap():
    f = jit_numpy(jax.vmap(ppo.adapt_kl_coef, in_axes=(None, 0, None)))
    np.testing.assert_allclose(f(0.1, np.array([0.02, 0.005, 0.01]), 0.01), [0.2, 0.05, 0.1])


def test_ppo_jit_vmap_smoke():
    B, T = 3, 8
    rng = np.random.default_rng(0)
    logp = rng.normal(size=(B, T)).astype(np.float32)
    logp_old = logp + 0.3 * rng.normal(size=(B, T)).astype(np.float32)
    adv = rng.normal(size=(B, T)).astype(np.float32)
    valid = np.arange(T)[None, :] < np.array([[8], [2], [5]])
    surr = jit_numpy(jax.vmap(ppo.clipped_surrogate, in_axes=(0, 0, 0, 0, None)))
    losses, metrics = surr(logp, logp_old, adv, valid, 0.2)
    kls = jit_numpy(jax.vmap(ppo.kl_to_reference))(logp, logp_old, valid)
    assert losses.shape == kls.shape == metrics.clip_fraction.shape == (B,)
    assert bool(np.all(np.isfinite(losses))) and bool(np.all(kls >= 0))
    # The flat [B, T] call is the pooled mean over all valid steps.
    loss_flat, _ = jit_numpy(ppo.clipped_surrogate)(logp, logp_old, adv, valid, 0.2)
    counts = valid.sum(1)
    np.testing.assert_allclose(loss_flat, np.sum(losses * counts) / counts.sum(), rtol=1e-5)


# ---------------------------------------------------------------------------------------------
# Discretised Gaussian
# ---------------------------------------------------------------------------------------------


def _ref_log_prob(mean, log_std, k, num_bins=N):
    """float64 reference from math.erfc, mirrored to the small tail (no scipy)."""
    std = math.exp(log_std)
    edges = np.linspace(-1.0, 1.0, num_bins + 1)
    lo = -math.inf if k == 0 else (edges[k] - mean) / std
    hi = math.inf if k == num_bins - 1 else (edges[k + 1] - mean) / std
    s = math.sqrt(2.0)
    if lo + hi > 0:  # upper tail: Q(lo) - Q(hi), Q(z) = erfc(z / sqrt 2) / 2
        mass = 0.5 * (math.erfc(lo / s) - math.erfc(hi / s))
    else:  # lower tail: Phi(hi) - Phi(lo), Phi(z) = erfc(-z / sqrt 2) / 2
        mass = 0.5 * (math.erfc(-hi / s) - math.erfc(-lo / s))
    return math.log(mass)


def _log_prob(mean, log_std, k):
    return float(discretized_gaussian_log_prob(np.float32(mean), np.float32(log_std), np.int32(k), N))


def test_bins_centres_and_index():
    edges, centres = bin_edges(N), bin_centers(N)
    assert edges.shape == (N + 1,) and centres.shape == (N,)
    np.testing.assert_allclose(edges[[0, 500, -1]], [-1.0, 0.0, 1.0], atol=1e-7)
    np.testing.assert_allclose(centres[[0, -1]], [-0.999, 0.999], atol=1e-6)
    np.testing.assert_array_equal(bin_index(centres, N), np.arange(N))
    np.testing.assert_array_equal(
        bin_index(np.array([-5.0, -1.0, -0.9995, 0.0, 0.0005, 0.9999, 1.0, 3.0]), N),
        [0, 0, 0, 500, 500, 999, 999, 999],
    )


@pytest.mark.parametrize(
    "mean, log_std",
    [(0.0, 0.0), (0.3, -3.0), (-0.9, -3.0), (0.2, -6.0), (1.5, -1.0), (-2.0, -4.0), (0.0, 2.0)],
)
def test_probabilities_sum_to_one(mean, log_std):
    logp = discretized_gaussian_all_log_probs(np.float32(mean), np.float32(log_std), N)
    assert logp.shape == (N,)
    assert bool(np.all(np.isfinite(logp)))
    np.testing.assert_allclose(np.sum(np.exp(logp)), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.logaddexp.reduce(logp), 0.0, atol=1e-5)


@pytest.mark.parametrize(
    "mean, log_std, k, atol",
    [
        (0.0, 0.0, 650, 1e-4),  # wide Gaussian, narrow bin: a CDF difference, ~1e-4 in float32
        (0.3, -3.0, 640, 1e-4),  # near the mode of a narrow Gaussian
        (0.3, -3.0, 700, 1e-4),
        (1.5, -1.0, 999, 1e-6),  # the upper tail bin takes most of the mass
        (1.5, -1.0, 998, 1e-4),
        (-0.9, -3.0, 0, 1e-5),  # lower tail bin
        (0.2, -5.0, 650, 1e-3),  # far tail, z ~ 15, log p ~ -114 (float32 mass would underflow)
        (0.0, -3.0, 999, 1e-3),  # far tail bin, z ~ 20, log p ~ -204
        (0.0, -3.0, 0, 1e-3),
    ],
)
def test_log_prob_matches_erf(mean, log_std, k, atol):
    np.testing.assert_allclose(
        _log_prob(mean, log_std, k), _ref_log_prob(mean, log_std, k), atol=atol, rtol=1e-5
    )


def test_log_prob_very_far_tail_is_finite_and_asymptotic():
    # Tail bin N-1 at z = 0.998 / exp(-5) ~ 148: erfc underflows even in float64, so compare
    # with the asymptotic series log Q(z) = -z^2/2 - log(z sqrt(2 pi)) + log(1 - 1/z^2 + 3/z^4).
    z = 0.998 / np.float32(math.exp(-5.0))
    expected = -z * z / 2 - math.log(z * math.sqrt(2 * math.pi)) + math.log(1 - z**-2 + 3 * z**-4)
    np.testing.assert_allclose(_log_prob(0.0, -5.0, 999), expected, rtol=1e-5)
    bins = np.array([0, 1, 2, 500, 997, 998, 999])

    def f(m, s):
        return jnp.sum(discretized_gaussian_log_prob(m, s, bins, N))

    grad_f = jit_numpy(jax.grad(f, argnums=(0, 1)))
    for mean, log_std in [(0.0, -5.0), (-1.0, -7.0), (3.0, -5.0), (0.0, 3.0)]:
        m = np.full(7, mean, np.float32)
        s = np.full(7, log_std, np.float32)
        lp = discretized_gaussian_log_prob(m, s, bins, N)
        assert bool(np.all(np.isfinite(lp))) and bool(np.all(lp <= 0))
        gm, gs = grad_f(m, s)
        assert bool(np.all(np.isfinite(gm))) and bool(np.all(np.isfinite(gs)))


def _log_prob_jax(mean, log_std, k):
    return discretized_gaussian_log_prob(mean, log_std, np.int32(k), N)


def test_log_prob_gradient_is_gaussian_score_for_narrow_bins():
    # For a bin much narrower than std, d log P / d mean ~ (c - mean) / std^2.
    mean, log_std, k = 0.1, math.log(0.2), 620
    c = float(bin_centers(N)[k])
    g = jit_numpy(jax.grad(_log_prob_jax), static_argnums=2)(np.float32(mean), np.float32(log_std), k)
    np.testing.assert_allclose(g, (c - mean) / 0.2**2, rtol=1e-3)


@pytest.mark.parametrize("mean, std", [(0.3, 0.004), (0.995, 0.01)])
def test_sampling_frequencies(mean, std):
    n = 200_000
    m = np.full((n,), mean, np.float32)
    s = np.full((n,), math.log(std), np.float32)
    bins, action = sample_discretized_gaussian(np.array([0, 1], np.uint32), m, s, N)
    assert bins.dtype == np.int32 and action.shape == (n,)
    np.testing.assert_array_equal(bin_index(action, N), bins)
    freq = np.bincount(bins, minlength=N) / n
    p = np.exp(discretized_gaussian_all_log_probs(m[0], s[0], N).astype(np.float64))
    big = p > 0.01
    assert big.sum() >= 3
    np.testing.assert_array_less(np.abs(freq - p)[big], 5 * np.sqrt(p * (1 - p) / n)[big])
    assert freq[~big].sum() == pytest.approx(p[~big].sum(), abs=0.01)


def test_entropy_approximation_and_exact():
    mean, log_std = np.array([0.0, 0.2]), np.log(np.array([0.1, 0.05]))
    approx = discretized_gaussian_entropy(mean, log_std, N)
    exact = discretized_gaussian_entropy(mean, log_std, N, exact=True)
    # 0.5 log(2 pi e) + log(0.1) - log(0.002) = 5.3309
    np.testing.assert_allclose(approx[0], 0.5 * math.log(2 * math.pi * math.e) + math.log(50.0))
    np.testing.assert_allclose(exact, approx, atol=1e-3)
    # A spike in one bin: exact ~ 0, the approximation clipped at 0.
    tiny = discretized_gaussian_entropy(np.array([0.0005]), np.array([-12.0]), N)
    tiny_exact = discretized_gaussian_entropy(np.array([0.0005]), np.array([-12.0]), N, exact=True)
    assert float(tiny[0]) == 0.0 and float(tiny_exact[0]) == pytest.approx(0.0, abs=1e-5)


# ---------------------------------------------------------------------------------------------
# Gripper and the full 7-d action
# ---------------------------------------------------------------------------------------------


def test_gripper_log_prob_and_entropy():
    logit = np.array([0.0, 2.0, -3.0, 40.0, -40.0])
    opened = gripper_log_prob(logit, np.ones(5))
    closed = gripper_log_prob(logit, -np.ones(5))
    p = 1 / (1 + np.exp(-logit))
    np.testing.assert_allclose(opened[:3], np.log(p[:3]), rtol=1e-6)
    np.testing.assert_allclose(closed[:3], np.log(1 - p[:3]), rtol=1e-6)
    np.testing.assert_allclose(np.exp(opened) + np.exp(closed), 1.0, rtol=1e-6)
    h = gripper_entropy(logit)
    np.testing.assert_allclose(h[0], math.log(2.0), rtol=1e-6)
    q = p[1:3]
    np.testing.assert_allclose(h[1:3], -(q * np.log(q) + (1 - q) * np.log(1 - q)), rtol=1e-5)
    assert bool(np.all(np.isfinite(h))) and bool(np.all(h >= 0))


def test_gripper_sampling_frequency():
    logit = np.full((100_000,), 0.8)
    g = sample_gripper(np.array([0, 2], np.uint32), logit)
    assert set(np.unique(g)) == {-1.0, 1.0}
    p = 1 / (1 + math.exp(-0.8))
    assert float(np.mean(g > 0)) == pytest.approx(p, abs=5 * math.sqrt(p * (1 - p) / 1e5))


def test_action_log_prob_sums_parts():
    key = np.array([0, 3], np.uint32)
    mean = np.array([0.1, -0.2, 0.0, 0.5, -0.9, 0.3])
    log_std = np.array([-2.0, -1.0, -3.0, -2.5, -1.5, -4.0])
    logit = np.float32(0.7)
    action = sample_action(key, mean, log_std, logit, N)
    assert action.shape == (7,) and float(np.abs(action[6])) == 1.0
    bins = bin_index(action[:6], N)
    np.testing.assert_array_equal(bin_centers(N)[bins], action[:6])
    expected = np.sum(discretized_gaussian_log_prob(mean, log_std, bins, N))
    expected += gripper_log_prob(logit, action[6])
    np.testing.assert_allclose(action_log_prob(mean, log_std, logit, action, N), expected)
    # A continuous (demonstration) action is scored by the bin it falls in.
    demo = np.array([0.1003, -0.2, 0.0, 0.5, -0.9, 0.3, -1.0])
    on_centre = demo.copy()
    on_centre[:6] = bin_centers(N)[bin_index(demo[:6], N)]
    np.testing.assert_allclose(
        action_log_prob(mean, log_std, logit, demo, N),
        action_log_prob(mean, log_std, logit, on_centre, N),
    )
    det = deterministic_action(mean, logit, N)
    np.testing.assert_array_equal(bin_index(det[:6], N), bin_index(mean, N))
    assert float(det[6]) == 1.0
    h = action_entropy(mean, log_std, logit, N)
    assert h.shape == () and bool(np.isfinite(h))


def test_distribution_jit_vmap_smoke():
    B = 5
    rng = np.random.default_rng(4)
    mean = np.tanh(rng.normal(size=(B, 6))).astype(np.float32)
    log_std = rng.uniform(-5.0, 0.0, size=(B, 6)).astype(np.float32)
    logit = rng.normal(size=B).astype(np.float32)
    keys = rng.integers(0, 2**32, size=(B, 2), dtype=np.uint32)  # raw threefry keys

    sample = jit_numpy(jax.vmap(functools.partial(dist.sample_action, num_bins=N)))
    logprob = jit_numpy(jax.vmap(functools.partial(dist.action_log_prob, num_bins=N)))
    ent = jit_numpy(jax.vmap(functools.partial(dist.action_entropy, num_bins=N)))
    ent_exact = jit_numpy(jax.vmap(functools.partial(dist.action_entropy, num_bins=N, exact=True)))
    bins_lp = jit_numpy(jax.vmap(functools.partial(dist.discretized_gaussian_log_prob, num_bins=N)))
    sample_bins = jit_numpy(jax.vmap(functools.partial(dist.sample_discretized_gaussian, num_bins=N)))

    actions = sample(keys, mean, log_std, logit)
    lp = logprob(mean, log_std, logit, actions)
    bins, arm = sample_bins(keys, mean, log_std)
    assert actions.shape == (B, 7) and lp.shape == (B,) and bins.shape == arm.shape == (B, 6)
    assert bins_lp(mean, log_std, bins).shape == (B, 6)
    assert ent(mean, log_std, logit).shape == ent_exact(mean, log_std, logit).shape == (B,)
    assert bool(np.all(np.isfinite(lp))) and bool(np.all(lp <= 0))
    g = jit_numpy(jax.grad(lambda m: jnp.sum(logprob(m, log_std, logit, actions))))(mean)
    assert bool(np.all(np.isfinite(g)))
