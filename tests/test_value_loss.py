"""Hand-worked values for the temporal ranking loss and the value diagnostics (rftf_jax.value)."""

import math

import jax
import numpy as np
import pytest
from jit_helpers import jit_numpy

from rftf_jax import value as vl

temporal_ranking_loss = jit_numpy(vl.temporal_ranking_loss)
num_valid_pairs = jit_numpy(vl.num_valid_pairs)
batched_temporal_ranking_loss = jit_numpy(vl.batched_temporal_ranking_loss)
ordering_accuracy = jit_numpy(vl.ordering_accuracy)
spearman_time_correlation = jit_numpy(vl.spearman_time_correlation)
ranking_grad = jit_numpy(jax.grad(vl.temporal_ranking_loss))
ranking_value_and_grad = jit_numpy(jax.value_and_grad(vl.temporal_ranking_loss))

# A window of 5 frames; frame 3 is padding (its value 9 must be ignored).
WINDOW = np.array([0.0, 1.0, 0.5, 9.0, 2.0])
WINDOW_VALID = np.array([1, 1, 1, 0, 1], bool)
# Valid pairs (i < j) over frames {0, 1, 2, 4} and their v_j - v_i:
# (0,1) 1.0, (0,2) 0.5, (0,4) 2.0, (1,2) -0.5, (1,4) 1.0, (2,4) 1.5.
PAIR_DIFFS = [1.0, 0.5, 2.0, -0.5, 1.0, 1.5]


def _softplus(x):
    return math.log1p(math.exp(x))


def test_ranking_loss_hand_worked():
    # -log sigmoid(d) = log(1 + exp(-d)), averaged over the P = 6 valid pairs.
    expected = sum(_softplus(-d) for d in PAIR_DIFFS) / 6
    np.testing.assert_allclose(temporal_ranking_loss(WINDOW, WINDOW_VALID), expected, rtol=1e-6)


def test_ranking_loss_all_equal_is_log2():
    np.testing.assert_allclose(temporal_ranking_loss(np.zeros(4), np.ones(4, bool)), math.log(2.0), rtol=1e-6)


def test_ranking_loss_gradient_pushes_later_up_earlier_down():
    # At v = 0: dL/dv_i = (1/P) * 0.5 * (#later - #earlier) = [3, 1, -1, -3] / 12 for n = 4.
    g = ranking_grad(np.zeros(4), np.ones(4, bool))
    np.testing.assert_allclose(g, np.array([3.0, 1.0, -1.0, -3.0]) / 12, rtol=1e-6)
    # Gradient descent (v -= lr * g) lowers the first frame and raises the last one.
    g = ranking_grad(WINDOW, WINDOW_VALID)
    assert float(g[0]) > 0 and float(g[4]) < 0
    assert float(g[3]) == 0.0  # padding gets no gradient
    np.testing.assert_allclose(np.sum(g), 0.0, atol=1e-7)  # shift invariance


def test_ranking_loss_decreases_under_gradient_descent():
    v, valid = np.array([0.3, -0.1, 0.2, 0.0]), np.ones(4, bool)
    loss0 = temporal_ranking_loss(v, valid)
    for _ in range(20):
        v = v - 0.5 * ranking_grad(v, valid)
    assert float(temporal_ranking_loss(v, valid)) < float(loss0)
    assert bool(np.all(np.diff(v) > 0))


@pytest.mark.parametrize("valid", [[0, 0, 0, 0], [0, 1, 0, 0]])
def test_ranking_loss_zero_pairs_is_zero_without_nan(valid):
    values = np.array([np.nan, 1.0, np.inf, -2.0])
    valid = np.array(valid, bool)
    loss, g = ranking_value_and_grad(values, valid)
    assert float(loss) == 0.0
    np.testing.assert_array_equal(g, 0.0)
    assert int(num_valid_pairs(valid)) == 0


def test_ranking_loss_nan_padding_does_not_leak():
    values = WINDOW.copy()
    values[3] = np.nan
    loss, g = ranking_value_and_grad(values, WINDOW_VALID)
    np.testing.assert_allclose(loss, temporal_ranking_loss(WINDOW, WINDOW_VALID), rtol=1e-6)
    assert bool(np.all(np.isfinite(g)))


def test_ranking_loss_extreme_values_are_finite():
    values = np.array([1e4, -1e4, 0.0])
    loss = temporal_ranking_loss(values, np.ones(3, bool))
    # Pairs: (0,1) d=-2e4 -> 2e4; (0,2) d=-1e4 -> 1e4; (1,2) d=1e4 -> ~0. Mean 1e4.
    np.testing.assert_allclose(loss, 1e4, rtol=1e-5)


def test_batched_ranking_loss_averages_usable_windows():
    values = np.stack([WINDOW, np.zeros(5), np.array([3.0, np.nan, 0.0, 0.0, 0.0])])
    valid = np.stack([WINDOW_VALID, np.ones(5, bool), np.array([1, 0, 0, 0, 0], bool)])
    per_window = [temporal_ranking_loss(values[i], valid[i]) for i in range(2)]
    expected = (per_window[0] + per_window[1]) / 2  # third window has no pair
    loss = jit_numpy(vl.batched_temporal_ranking_loss)(values, valid)
    np.testing.assert_allclose(loss, expected, rtol=1e-6)
    np.testing.assert_allclose(per_window[1], math.log(2.0), rtol=1e-6)
    g = jit_numpy(jax.grad(vl.batched_temporal_ranking_loss))(values, valid)
    assert bool(np.all(np.isfinite(g)))
    empty = batched_temporal_ranking_loss(values[2:], valid[2:])
    assert float(empty) == 0.0


def test_ordering_accuracy():
    correct, count = ordering_accuracy(WINDOW, WINDOW_VALID)
    assert (int(correct), int(count)) == (5, 6)  # only (1,2) is out of order
    correct, count = ordering_accuracy(np.array([1.0, 1.0, 2.0]), np.ones(3, bool))
    assert (int(correct), int(count)) == (2, 3)  # the tie (0,1) counts as wrong
    correct, count = ordering_accuracy(np.array([3.0, 2.0, 1.0]), np.ones(3, bool))
    assert (int(correct), int(count)) == (0, 3)
    correct, count = ordering_accuracy(np.array([3.0, 2.0]), np.array([0, 1], bool))
    assert (int(correct), int(count)) == (0, 0)


def test_spearman_simple_sequences():
    ones = np.ones(5, bool)
    np.testing.assert_allclose(spearman_time_correlation(np.arange(5.0) ** 3, ones), 1.0)
    np.testing.assert_allclose(spearman_time_correlation(-np.arange(5.0), ones), -1.0)
    # Valid frames {0,1,2,4}: value ranks [0, 2, 1, 3] vs time ranks [0, 1, 2, 3];
    # sum d^2 = 2, rho = 1 - 6 * 2 / (4 * 15) = 0.8.
    np.testing.assert_allclose(spearman_time_correlation(WINDOW, WINDOW_VALID), 0.8, rtol=1e-6)
    # Ties: [0, 1, 1, 2] -> ranks [0, 1.5, 1.5, 3]; cov 4.5, var 4.5 and 5: rho = sqrt(0.9).
    np.testing.assert_allclose(
        spearman_time_correlation(np.array([0.0, 1.0, 1.0, 2.0]), np.ones(4, bool)),
        math.sqrt(0.9),
        rtol=1e-6,
    )


@pytest.mark.parametrize(
    "values, valid",
    [([2.0, 2.0, 2.0], [1, 1, 1]), ([1.0, 5.0, 3.0], [0, 1, 0]), ([1.0, 5.0, 3.0], [0, 0, 0])],
)
def test_spearman_undefined_is_zero(values, valid):
    rho = spearman_time_correlation(np.array(values), np.array(valid, bool))
    assert float(rho) == 0.0


def test_spearman_matches_formula_without_ties():
    rng = np.random.default_rng(0)
    values = rng.permutation(12).astype(np.float32)
    valid = np.ones(12, bool)
    valid[[3, 7]] = False
    v = values[valid]
    m = v.size
    d = np.argsort(np.argsort(v)) - np.arange(m)
    expected = 1 - 6 * np.sum(d**2) / (m * (m * m - 1))
    rho = spearman_time_correlation(np.asarray(values), np.asarray(valid))
    np.testing.assert_allclose(rho, expected, rtol=1e-5)


def test_value_jit_vmap_smoke():
    B, n = 4, 6
    values = np.random.default_rng(0).normal(size=(B, n)).astype(np.float32)
    valid = np.arange(n)[None, :] < np.array([[6], [3], [1], [0]])
    losses = jit_numpy(jax.vmap(vl.temporal_ranking_loss))(values, valid)
    correct, count = jit_numpy(jax.vmap(vl.ordering_accuracy))(values, valid)
    rho = jit_numpy(jax.vmap(vl.spearman_time_correlation))(values, valid)
    pairs = jit_numpy(jax.vmap(vl.num_valid_pairs))(valid)
    assert losses.shape == correct.shape == count.shape == rho.shape == (B,)
    np.testing.assert_array_equal(count, [15, 3, 0, 0])
    np.testing.assert_array_equal(pairs, count)
    np.testing.assert_array_equal(losses[2:], 0.0)
    assert bool(np.all(np.isfinite(losses))) and bool(np.all(np.abs(rho) <= 1.0 + 1e-6))
    batched = jit_numpy(vl.batched_temporal_ranking_loss)(values, valid)
    np.testing.assert_allclose(batched, np.mean(losses[:2]), rtol=1e-6)
