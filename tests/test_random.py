"""The normal draws: an arithmetic log and cos(2 pi u) (cegt.random) that are accurate, give the
same bits compiled and in numpy, and make N(0, 1) draws."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from cegt import kernels
from cegt.random import Purpose, cos_2pi, log_positive, normal, uniform

numba_only = pytest.mark.skipif(kernels.numba is None, reason="numba is not installed")


def _arguments_of_log() -> np.ndarray:
    """1 - u for 53-bit uniforms u (every argument Box-Muller takes), and the awkward points:
    powers of two, the neighbours of sqrt(2) where the mantissa is folded, extremes."""
    rng = np.random.default_rng(0)
    u = np.floor(rng.random(500_000) * 2.0 ** 53) * 2.0 ** -53
    sqrt2 = np.sqrt(2.0)
    special = [2.0 ** -53, 2.0 ** -1022, 0.5, 1.0, 2.0, 2.0 ** 53, 1e300, 3.0, sqrt2,
               np.nextafter(sqrt2, 0.0), np.nextafter(sqrt2, 2.0), sqrt2 / 2, 1.0 - 2.0 ** -53]
    scaled = rng.random(100_000) * 10.0 ** rng.uniform(-300, 300, 100_000)
    return np.concatenate([1.0 - u, special, scaled])


def _compiled(function):
    @kernels.numba.njit
    def each(values):
        out = np.empty(values.size)
        for k in range(values.size):
            out[k] = function(values[k])
        return out
    return each


def test_log_is_within_one_ulp_of_libm():
    x = _arguments_of_log()
    ulps = np.abs(log_positive(x) - np.log(x)) / np.spacing(np.abs(np.log(x)))
    assert np.max(ulps[x != 1.0]) <= 1.0
    assert log_positive(np.array([1.0]))[0] == 0.0


def test_cos_of_a_turn_is_accurate_and_exact_at_the_quarters():
    rng = np.random.default_rng(1)
    u = np.concatenate([np.floor(rng.random(500_000) * 2.0 ** 53) * 2.0 ** -53,
                        np.arange(0, 64) / 64.0, [1.0 - 2.0 ** -53]])
    assert np.max(np.abs(cos_2pi(u) - np.cos(2.0 * np.pi * u))) < 1e-15
    assert list(cos_2pi(np.array([0.0, 0.25, 0.5, 0.75]))) == [1.0, 0.0, -1.0, 0.0]


@numba_only
def test_compiled_log_and_cos_give_numpys_bits():
    """Each is one Python function, run by numpy on arrays and compiled for floats: the same IEEE
    operations, so the same bits (this fails if the compiler fuses multiply-adds)."""
    x = _arguments_of_log()
    assert np.array_equal(_compiled(kernels._log)(x), log_positive(x))
    u = np.floor(np.random.default_rng(2).random(200_000) * 2.0 ** 53) * 2.0 ** -53
    assert np.array_equal(_compiled(kernels._cos_2pi)(u), cos_2pi(u))


@numba_only
def test_compiled_normal_grid_is_the_hash_and_box_muller():
    runs, steps, n = np.array([0, 3, 99, 2 ** 20 + 5]), np.arange(1, 41), 37
    grid = kernels.normal_grid(7, int(Purpose.CAUSAL_NOISE), runs, steps, n)
    assert np.array_equal(grid, normal(7, runs[None, :, None], steps[:, None, None],
                                       np.arange(n)[None, None, :], Purpose.CAUSAL_NOISE))
    one = kernels.normal_grid(7, int(Purpose.CAUSAL_NOISE), runs, 5, n)
    assert np.array_equal(one, grid[4])


def test_normal_draws_are_standard_normal():
    """A million draws over runs, steps and vehicles: Kolmogorov-Smirnov against N(0, 1), and the
    tails as often as they should be (|N| > 4: 6.3e-5)."""
    runs, steps, vehicles = np.arange(100)[:, None, None], np.arange(100)[None, :, None], \
        np.arange(100)[None, None, :]
    draws = normal(3, runs, steps, vehicles, Purpose.IMITATION_NOISE).ravel()
    assert stats.kstest(draws, "norm").pvalue > 1e-3
    assert abs(draws.mean()) < 5e-3 and abs(draws.std() - 1.0) < 5e-3
    assert 20 < np.sum(np.abs(draws) > 4.0) < 110
    u2 = uniform(3, runs, steps, vehicles, Purpose.IMITATION_NOISE, 1).ravel()
    assert abs(stats.pearsonr(draws, u2 - 0.5).statistic) < 5e-3  # cos(2 pi u) is even in u - 1/2
