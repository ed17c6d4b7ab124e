"""The causal module (eq. 3-9, 16-18): running co-moments against two-pass Pearson; edge cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

import cegt
from cegt import causal
from cegt.policies import make_policy
from cegt.simulate import simulate_batch

from . import reference as ref
from .conftest import with_


def feed(samples_p, samples_r, window=0):
    """Moments after feeding (T, ...) samples one step at a time, and C after every step."""
    m = causal.Moments.zeros(samples_p.shape[1:], window)
    out = []
    for k in range(len(samples_p)):
        m = causal.update(m, samples_p[k], samples_r[k], k)
        out.append(causal.influence(m, 1.0))
    return m, np.array(out)


def two_pass(p, r):
    """Pearson by two passes with numpy (deviations from the exact mean, then their sums)."""
    dp, dr = p - p.mean(axis=0), r - r.mean(axis=0)
    return (dp * dr).sum(axis=0) / np.sqrt((dp * dp).sum(axis=0) * (dr * dr).sum(axis=0))


# ---------------------------------------------------------------- against recorded trajectories


@pytest.mark.parametrize("window", [0, 7])
@pytest.mark.parametrize("name", ["case1", "case2"])
def test_recorded_influence_is_pearson_of_recorded_history(name, window):
    """causal_influence at step t = w_c * Pearson(x(1..t), r_s(1..t)) of the recorded rows.

    The history holds the step's own sample (the module is updated after the reward is scored),
    and with a window W only the last W steps; A_causal at t + 1 uses this C_bar(t).
    """
    config = with_(cegt.preset(name), causal=dict(window=window, w_c=0.3),
                   dynamics=dict(duration=6.0))
    batch = simulate_batch(config, make_policy("cegt", config), 12, np.arange(3))
    tr = batch.trajectories
    x, r, c = tr["x"], tr["reward"], tr["causal_influence"]
    steps, runs, n = x.shape
    nonzero = 0
    for t in range(1, steps):
        lo = 1 if window == 0 else max(1, t - window + 1)
        for b in range(runs):
            for i in range(n):
                expect = 0.3 * ref.pearson(x[lo:t + 1, b, i].tolist(), r[lo:t + 1, b, i].tolist())
                assert c[t, b, i] == pytest.approx(expect, abs=1e-9), (t, b, i)
                nonzero += expect != 0
    assert nonzero > 0.8 * (steps - 3) * runs * n  # most steps do have an influence
    c_bar = c.mean(axis=2)
    assert np.allclose(batch.steps["c_bar"], c_bar, atol=1e-12)
    # A_causal(t + 1) = cm * N(0, 1) + C_bar(t): the noise-free part is the last step's C_bar.
    a_causal = tr["a_causal"]
    noise = (a_causal[2:] - c_bar[1:-1, :, None]) / config.causal.cm
    assert np.abs(noise).max() < 6 and 0.5 < noise.std() < 1.5


def test_window_only_sees_the_last_samples():
    """With a window the influence forgets: a changed past beyond the window does not matter."""
    rng = np.random.default_rng(3)
    p = rng.normal(size=(40, 2, 3)).cumsum(axis=0)
    r = rng.normal(size=(40, 2, 3))
    q = p.copy()
    q[:20] = rng.normal(size=(20, 2, 3)) * 100  # a different past, more than W = 10 steps ago
    _, c1 = feed(p, r, window=10)
    _, c2 = feed(q, r, window=10)
    np.testing.assert_allclose(c1[29:], c2[29:], atol=1e-12)
    assert np.abs(c1[20:29] - c2[20:29]).max() > 1e-3
    np.testing.assert_allclose(c1[-1], two_pass(p[-10:], r[-10:]), atol=1e-12)


# ---------------------------------------------------------------- degenerate histories


def test_fewer_than_three_samples_give_zero():
    p = np.array([[[1.0, 5.0]], [[2.0, -3.0]], [[4.0, 0.5]]])
    r = np.array([[[3.0, 1.0]], [[1.0, 2.0]], [[2.0, 7.0]]])
    _, c = feed(p, r)
    assert (c[:2] == 0).all()
    assert (c[2] != 0).all()
    _, c_w = feed(np.concatenate([p, p]), np.concatenate([r, r]), window=2)
    assert (c_w == 0).all()  # a window of 2 never holds 3 samples


@pytest.mark.parametrize("window", [0, 5])
def test_zero_variance_gives_zero(window):
    t = np.arange(30.0)[:, None, None]
    moving = 1e5 + 30.0 * t + np.zeros((30, 1, 2))
    constant = np.full((30, 1, 2), 1234.5678)
    varying = np.sin(t) + np.zeros((30, 1, 2))
    for p, r in ((constant, varying), (moving, np.full_like(moving, -0.3)), (constant, constant)):
        _, c = feed(p, r, window)
        assert (c == 0).all()
        assert not np.isnan(c).any()


def test_window_of_equal_values_after_varying_ones_gives_zero():
    """A reward that becomes constant (a leader that left): once the window holds only equal
    values, the variance is exactly zero, whatever was removed from the window before."""
    t = np.arange(40.0)
    p = (50.0 + 3.0 * t)[:, None, None]
    r = np.where(t < 17, -1.0 / (1.0 + t), 0.0)[:, None, None]
    _, c = feed(p, r, window=5)
    assert (c[17 + 5 - 1:] == 0).all()
    assert (c[5:17] != 0).all()


def test_influence_bounded_and_scaled_by_w_c():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(50, 3, 4)).cumsum(axis=0)
    r = p * 2.0 + rng.normal(size=(50, 3, 4)) * 1e-3  # almost perfectly correlated
    m, _ = feed(p, r)
    c = causal.influence(m, 0.25)
    assert (np.abs(c) <= 0.25).all()
    np.testing.assert_allclose(c, 0.25, atol=1e-6)
    np.testing.assert_allclose(causal.influence(m, 0.25), 0.25 * causal.influence(m, 1.0))


def test_influence_invariant_to_offset_and_scale():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(60, 2, 2)).cumsum(axis=0)
    r = rng.normal(size=(60, 2, 2)) + 0.2 * p
    _, c = feed(p, r)
    _, c_shift = feed(1e6 + 1e3 * p, -50.0 + 7.0 * r)
    np.testing.assert_allclose(c_shift, c, atol=1e-9)


# ---------------------------------------------------------------- a long numerical check


@pytest.mark.parametrize("window", [0, 50])
def test_hundred_thousand_steps_against_two_pass(window):
    """x ~ 1e5 + 30 t (offsets far larger than the spread of a window) over 100,000 steps."""
    steps, shape = 100_000, (1, 3)
    rng = np.random.default_rng(7)
    t = np.arange(1, steps + 1, dtype=float)[:, None, None]
    x = 1e5 + 30.0 * t + rng.normal(0, 2.0, (steps, *shape)) + np.array([0.0, 1e4, 5e5])
    r = 10 * np.sin(t / 300.0) + rng.normal(0, 1, (steps, *shape)) + 1e-4 * t - 40.0
    checkpoints = {2, 3, 10, 49, 50, 51, 999, 12_345, 50_000, 77_777, steps - 1}
    m = causal.Moments.zeros(shape, window)
    worst = 0.0
    for k in range(steps):
        m = causal.update(m, x[k], r[k], k)
        if k in checkpoints:
            lo = 0 if window == 0 else max(0, k + 1 - window)
            expect = two_pass(x[lo:k + 1], r[lo:k + 1]) if k >= 2 else np.zeros(shape)
            worst = max(worst, float(np.abs(causal.influence(m, 1.0) - expect).max()))
    assert worst < 1e-9
    assert m.n == (steps if window == 0 else window)


# ---------------------------------------------------------------- adjustment and probabilities


def test_imitation_probability_is_the_sigmoid():
    a = np.linspace(-3, 3, 61)
    for alpha, beta in ((0.0, 5.0), (0.3, 1.0), (-0.2, 20.0)):
        expect = [1 / (1 + math.exp(-beta * (v - alpha))) for v in a]
        np.testing.assert_allclose(causal.imitation_probability(a, alpha, beta), expect,
                                   rtol=1e-12, atol=1e-15)
        assert causal.imitation_probability(np.array([alpha]), alpha, beta)[0] == 0.5
    assert (causal.imitation_probability(a, 0.0, 0.0) == 0.5).all()
    extreme = causal.imitation_probability(np.array([-1e6, 1e6]), 0.0, 5.0)
    assert extreme.tolist() == [0.0, 1.0]


def test_adjustment_adds_previous_mean_influence_per_run():
    noise = np.array([[1.0, -2.0, 0.0], [0.5, 0.5, 0.5]])
    out = causal.adjustment(0.1, noise, np.array([0.02, -0.04]))
    np.testing.assert_allclose(out, [[0.12, -0.18, 0.02], [0.01, 0.01, 0.01]])


def test_effectiveness_zero_where_undefined():
    reward = np.array([[1.0, 3.0], [2.0, 2.0]])
    out = causal.effectiveness(reward, 0.1, np.array([0.1, -0.1]), np.array([0.0, 4.0]))
    np.testing.assert_allclose(out, [0.0, 2.0 * 0.0 / 4.0])
    out = causal.effectiveness(reward, 0.1, np.array([0.1, 0.0]), np.array([2.0, -4.0]))
    np.testing.assert_allclose(out, [2.0 * 0.2 / 2.0, 2.0 * 0.1 / -4.0])
