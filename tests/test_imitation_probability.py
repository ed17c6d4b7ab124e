"""Eq. 17's P_imitation and the arithmetic exp it is made with (cegt.random.exp_arithmetic).

The exp is checked against references of more precision than a double (the x87 long double where
numpy has it, and Python's decimal), not against libm, whose last bit is the one thing that
differs between machines; P_imitation's array form (the numpy step), its one-value form and the
compiled loop over a recorded block (cegt.fused) give the same bits.
"""

from __future__ import annotations

import math
from decimal import Decimal, localcontext

import numpy as np
import pytest

from cegt import causal
from cegt.jit import elementwise
from cegt.random import exp_arithmetic

EXTENDED = np.finfo(np.longdouble).nmant >= 63
exp_array = elementwise(exp_arithmetic, ["float64(float64)"])


def _ulps(got: np.ndarray, exact) -> np.ndarray:
    """|got - exact| in units of the last place of got (exact: long doubles or Decimals)."""
    if isinstance(exact, np.ndarray):
        return np.abs((got.astype(np.longdouble) - exact) / np.spacing(np.abs(got)))
    return np.array([float(abs((Decimal(g) - e) / Decimal(float(np.spacing(abs(g))))))
                     for g, e in zip(got.tolist(), exact, strict=True)])


def _decimal_exp(x: float) -> Decimal:
    with localcontext() as ctx:
        ctx.prec = 40
        return Decimal(x).exp()


def _decimal_sigmoid(z: float) -> Decimal:
    with localcontext() as ctx:
        ctx.prec = 40
        return 1 / (1 + Decimal(z).exp())


def _sample(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.uniform(-745.0, 709.7, n // 2), rng.normal(0.0, 3.0, n // 2)])


def test_exp_edge_cases():
    largest = 709.782712893384  # the largest x whose e^x is finite
    cases = {0.0: 1.0, -0.0: 1.0, 5e-324: 1.0, -5e-324: 1.0, math.log(2.0): 2.0,
             largest: math.exp(largest), 709.79: math.inf, 1e5: math.inf, math.inf: math.inf,
             -745.13: 5e-324, -745.14: 0.0, -1e5: 0.0, -math.inf: 0.0}
    got = exp_array(np.array(list(cases)))
    assert got.tolist() == list(cases.values())
    assert math.isnan(exp_array(np.array([math.nan]))[0])
    assert exp_arithmetic(math.nan) != exp_arithmetic(math.nan)
    # Subnormal results round once: within half an ulp of the smallest subnormal.
    x = np.linspace(-745.0, -708.5, 2001)
    exact = [_decimal_exp(v) for v in x.tolist()]
    err = [abs(Decimal(g) - e) for g, e in zip(exp_array(x).tolist(), exact, strict=True)]
    assert max(err) <= Decimal(5e-324)


def test_exp_within_one_ulp_against_decimal():
    x = _sample(4000, 1)
    x = x[x > -708.0]  # normal results (the subnormal ones: above)
    assert _ulps(exp_array(x), [_decimal_exp(v) for v in x.tolist()]).max() < 1.0


@pytest.mark.skipif(not EXTENDED, reason="needs numpy's x87 long double")
def test_exp_within_one_ulp_of_a_million_values():
    x = _sample(10**6, 2)
    x = x[x > -708.0]
    got = exp_array(x)
    assert _ulps(got, np.exp(x.astype(np.longdouble))).max() < 1.0
    one = np.array([exp_arithmetic(v) for v in x[:2000].tolist()])  # the Python function
    np.testing.assert_array_equal(one.view(np.int64), got[:2000].view(np.int64))


ALPHA_BETA = ((0.0, 5.0), (-0.05145, 5.437), (0.01617, 11.09), (0.3, 1.0))


@pytest.mark.parametrize(("alpha", "beta"), ALPHA_BETA)
def test_probability_within_two_and_a_half_ulp(alpha, beta):
    """Of the sigmoid of z = -beta (A - alpha) as a double is: z's own rounding is the same for
    every way of writing eq. 17 (at |z| = 100 it moves P by 100 ulp)."""
    rng = np.random.default_rng(3)
    a = np.concatenate([rng.normal(0.0, 0.3, 10**6 if EXTENDED else 10**4),
                        rng.uniform(-100.0, 100.0, 10**4)])
    p = causal.imitation_probability(a, alpha, beta)
    z = -beta * (a - alpha)
    normal = p > 1e-300  # a subnormal P has fewer digits to count in
    some = np.flatnonzero(normal)[-3000:]  # the wide ones among them
    assert _ulps(p[some], [_decimal_sigmoid(v) for v in z[some].tolist()]).max() < 2.5
    if EXTENDED:
        exact = 1 / (1 + np.exp(z.astype(np.longdouble)))
        assert _ulps(p[normal], exact[normal]).max() < 2.5


def test_probability_edge_cases():
    a = np.array([math.inf, -math.inf, math.nan, 0.3, -1e6, 1e6, 0.0])
    p = causal.imitation_probability(a, 0.3, 5.0)
    assert p[:2].tolist() == [1.0, 0.0] and math.isnan(p[2])
    assert p[3:6].tolist() == [0.5, 0.0, 1.0]
    assert causal.imitation_probability(a, 0.3, 0.0).tolist() == [0.5] * len(a)  # beta = 0: flat
    assert causal.imitation_probability(a, 0.3, -5.0)[:2].tolist() == [0.0, 1.0]
    out = a.copy()
    assert causal.imitation_probability(out, 0.3, 5.0, out=out) is out
    np.testing.assert_array_equal(out.view(np.int64), p.view(np.int64))


@pytest.mark.parametrize("masked", [False, True])
def test_block_loop_gives_the_array_forms_bits(masked):
    """The compiled loop over a recorded block (fused.Loop._p_imitation) and the array form (the
    numpy step) of eq. 17 agree bit for bit; vehicles outside the mask keep their value."""
    rng = np.random.default_rng(4)
    steps, fields, b, n, a_field, p_field = 7, 5, 30, 4, 1, 3
    floats = rng.normal(0.0, 0.4, (steps, fields, b, n))
    floats[0, a_field, 0, :] = [math.inf, -math.inf, math.nan, -0.05]
    floats[:, p_field] = -7.0
    mask = rng.random((b, n)) < 0.5 if masked else None
    before = floats.copy()
    causal.imitation_probability_block(floats, a_field, p_field, mask, -0.05, 5.4)
    want = causal.imitation_probability(before[:, a_field], -0.05, 5.4)
    if masked:
        want = np.where(mask, want, -7.0)
    np.testing.assert_array_equal(floats[:, p_field].view(np.int64), want.view(np.int64))
    one = [causal.imitation_probability_at(v, -0.05, 5.4) for v in before[:, a_field].ravel()]
    np.testing.assert_array_equal(causal.imitation_probability(before[:, a_field], -0.05, 5.4)
                                  .ravel().view(np.int64), np.array(one).view(np.int64))
    untouched = np.delete(np.arange(fields), p_field)
    np.testing.assert_array_equal(floats[:, untouched], before[:, untouched])
