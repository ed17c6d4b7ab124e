"""Causal evaluation module (eq. 3-9, 16-18) in O(1) per step.

C_i(t) = w_c * corr(p_i(1..t-1), r_s,i(1..t-1)): the correlation between a vehicle's position history
and its step-reward history. The paper's eq. 8 defines the reward deviation as r(t) - r(t), which is
identically zero, and replicates the current reward into a constant vector (eq. 9), which makes the
correlation 0/0; we correlate with the reward *history* instead (docs/model.md D1). The division by t in
eq. 7 and 9 cancels in a correlation. The co-moments are updated with Welford's stable recurrences
(Welford 1962; Chan, Golub and LeVeque 1983 for the co-moment), so no history is re-read; with a
finite `causal.window` a ring buffer holds the window, whose moments are merged from
blocks (never by removing a sample).

Each equation is one function of single values: Welford's update (`welford`, branch-free, so the
same function over arrays), the correlation (`_influence_py`), A_causal (`adjustment_of`), the
imitation threshold (`_threshold_py`), P_imitation (`_probability_py`), E_causal
(`_effectiveness_py`) and the mean total reward before a step (`_mean_total_py`); their compiled
one-value forms (`*_at`) are what cegt.fused inlines, and their array forms (jit.elementwise)
what the numpy step calls. P_imitation, recorded only, is made by cegt.fused after each block of
steps, by one compiled loop (`imitation_probability_block`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .jit import elementwise, jit
from .random import _exp, _log

REL_TOL = 1e-12  # a variance below this fraction of n * mean^2 is rounding noise (D1)


@dataclass(frozen=True)
class Moments:
    """Running count, means and centred (co-)moments of (position, reward) per vehicle.

    The means are those of the samples minus `shift_p`, `shift_r` (the first sample of the block,
    per vehicle): a position of 1e5 m that moves by millimetres would otherwise lose most of its
    digits of variance to rounding (the error of Welford's update grows with |mean| / sd).
    """

    n: int | np.ndarray  # samples so far; or (runs, 1), one count per run (RL episodes)
    mean_p: np.ndarray
    mean_r: np.ndarray
    m2_p: np.ndarray
    m2_r: np.ndarray
    c_pr: np.ndarray
    ring_p: np.ndarray | None = None  # (window, runs, vehicles) when a window is set
    ring_r: np.ndarray | None = None
    back: Moments | None = None  # window: moments of the samples added since the ring wrapped
    suffix: tuple[Moments, ...] | None = None  # window: moments of ring slots j.. at the wrap
    shift_p: np.ndarray | None = None  # set by the first sample
    shift_r: np.ndarray | None = None

    @staticmethod
    def zeros(shape: tuple[int, int], window: int = 0) -> Moments:
        z = np.zeros(shape)
        if window == 0:
            return Moments(0, z, z, z, z, z)
        ring = np.zeros((window, *shape))
        return Moments(0, z, z, z, z, z, ring, ring.copy(), Moments(0, z, z, z, z, z))


def _add(m: Moments, p: np.ndarray, r: np.ndarray) -> Moments:
    if m.shift_p is None:
        m = replace(m, shift_p=np.array(p, dtype=float), shift_r=np.array(r, dtype=float))
    elif np.ndim(m.n):  # a count per run (runs, 1): a run restarted (n = 0) shifts anew
        m = replace(m, shift_p=np.where(m.n == 0, p, m.shift_p),
                    shift_r=np.where(m.n == 0, r, m.shift_r))
    n = m.n + 1
    mean_p, mean_r, m2_p, m2_r, c_pr = welford(n, p, r, m.shift_p, m.shift_r, m.mean_p, m.mean_r,
                                               m.m2_p, m.m2_r, m.c_pr)
    return replace(m, n=n, mean_p=mean_p, mean_r=mean_r, m2_p=m2_p, m2_r=m2_r, c_pr=c_pr)


def welford(n, p, r, shift_p, shift_r, mean_p, mean_r, m2_p, m2_r, c_pr):
    """Welford's update (eq. 6-9, D2) by the sample (p, r), taken relative to the shifts, to n
    samples: the new means, centred second moments and co-moment. Arrays or single values
    (branch-free: the one form of both; `welford_at` compiled)."""
    p, r = p - shift_p, r - shift_r
    dp = p - mean_p
    dr = r - mean_r
    mean_p = mean_p + dp / n
    mean_r = mean_r + dr / n
    return mean_p, mean_r, m2_p + dp * (p - mean_p), m2_r + dr * (r - mean_r), c_pr + dp * (r - mean_r)


def _merge(a: Moments, b: Moments) -> Moments:
    """Moments of the union of two disjoint sets of samples (Chan, Golub and LeVeque 1983)."""
    if a.n == 0:
        return b
    if b.n == 0:
        return a
    n = a.n + b.n  # the result keeps a's shift
    dp = (b.mean_p - a.mean_p) + (b.shift_p - a.shift_p)
    dr = (b.mean_r - a.mean_r) + (b.shift_r - a.shift_r)
    f = a.n * b.n / n
    return Moments(n, a.mean_p + dp * (b.n / n), a.mean_r + dr * (b.n / n),
                   a.m2_p + b.m2_p + dp * dp * f, a.m2_r + b.m2_r + dr * dr * f,
                   a.c_pr + b.c_pr + dp * dr * f, shift_p=a.shift_p, shift_r=a.shift_r)


def update(m: Moments, p: np.ndarray, r: np.ndarray, seen: int) -> Moments:
    """Add one step's (position, reward) sample; with a window, only the last `window` count.

    `seen` is the number of samples added before this one. A window never subtracts a sample: an
    inverse update lets rounding errors pile up over a long run, and a window of equal values would
    not come out with an exactly zero variance. Instead the ring buffer (written in place, slot
    `seen % window`) is split into the samples added since it last wrapped (`back`, by Welford)
    and the older ones, whose suffix moments are rebuilt by merging once per wrap; a step costs
    O(1) amortised.
    """
    if m.ring_p is None:
        return _add(m, p, r)
    window = m.ring_p.shape[0]
    slot = seen % window
    m.ring_p[slot], m.ring_r[slot] = p, r
    back = _add(m.back, p, r)
    suffix = m.suffix
    if slot == window - 1:  # the ring holds the window oldest-first: rebuild the suffixes
        empty = Moments.zeros(p.shape)
        parts = [empty] * (window + 1)
        for j in range(window - 1, -1, -1):
            parts[j] = _merge(_add(empty, m.ring_p[j], m.ring_r[j]), parts[j + 1])
        suffix, back, current = tuple(parts), empty, parts[0]
    elif suffix is None:  # not wrapped yet: every sample is in `back`
        current = back
    else:
        current = _merge(suffix[slot + 1], back)
    return replace(current, ring_p=m.ring_p, ring_r=m.ring_r, back=back, suffix=suffix)


def _influence_py(n, mean_p, mean_r, shift_p, shift_r, m2_p, m2_r, c_pr, w_c, rel_tol):
    """C_i = w_c * Pearson(p, r) of one vehicle's moments (eq. 5-6); 0 with fewer than 3
    samples or a variance below `rel_tol` of n times the squared mean (rounding noise)."""
    if n < 3:
        return w_c * 0.0
    mp, mr = mean_p + shift_p, mean_r + shift_r
    floor_p = rel_tol * n * (mp * mp if mp * mp > 1e-300 else 1e-300)
    floor_r = rel_tol * n * (mr * mr if mr * mr > 1e-300 else 1e-300)
    corr = 0.0
    if m2_p > floor_p and m2_r > floor_r:
        corr = c_pr / np.sqrt(m2_p * m2_r)
        corr = corr if corr > -1.0 else -1.0
        corr = corr if corr < 1.0 else 1.0
    return w_c * corr


_influence = elementwise(_influence_py, ["float64(int64" + ", float64" * 9 + ")"])


def influence(m: Moments, w_c: float, rel_tol: float = REL_TOL) -> np.ndarray:
    """C_i of every vehicle (`_influence_py`); n may be one count per run, (runs, 1)."""
    if np.ndim(m.n) == 0 and m.n < 3:
        return np.zeros_like(m.mean_p)
    return _influence(m.n, m.mean_p, m.mean_r, m.shift_p, m.shift_r, m.m2_p, m.m2_r, m.c_pr, w_c,
                      rel_tol)


def adjustment_of(cm, noise, c):
    """A_causal = cm * N(0, 1) + C (eq. 16): C = C_bar(t - 1), or a vehicle's own C_i(t - 1)
    (reading R2). Arrays or single values (`adjustment_at` compiled)."""
    return cm * noise + c


def adjustment(cm: float, noise: np.ndarray, c_bar_previous: np.ndarray,
               own: np.ndarray | None = None) -> np.ndarray:
    """A_causal (eq. 16, `adjustment_of`), one normal draw per vehicle and step.

    `noise` is (..., vehicles) and `c_bar_previous` (...,). With `own` (`causal.adjustment =
    "own"`, reading R2), each vehicle adds its own C_i(t - 1) instead of the mean: Algorithm 1
    computes A_causal "for each vehicle", and the text under Algorithm 1 says "the A_causal is
    calculated for each vehicle"; eq. 16 writes the mean.
    """
    return adjustment_of(cm, noise, own if own is not None else c_bar_previous[..., None])


def sample(x: np.ndarray, step_reward: np.ndarray, cum_reward: np.ndarray, k: int,
           positions: str, reward_history: str) -> tuple[np.ndarray, np.ndarray]:
    """The (position, reward) sample k (1, 2, ...) that the correlation of eq. 6 adds.

    Positions (eq. 7, 9): p(k) by default (`causal.positions = "raw"`; eq. 9's p(k)/t shares one
    t, which cancels in a correlation), or p(k)/k (`"per_step"`, reading R5: the text under
    eq. 9, "normalized by the current time step"). Rewards (eq. 8-9, corrected, D1): the step
    reward r_s(k) by default, or the cumulative reward up to k (`causal.reward_history =
    "cumulative"`, reading R3).
    """
    p = x / k if positions == "per_step" else x
    r = cum_reward if reward_history == "cumulative" else step_reward
    return p, r


def _probability_py(a, alpha, beta):
    """P_imitation = 1 / (1 + exp(-beta (A_causal - alpha))) (eq. 17) of one vehicle; P_mutation
    = 1 - P (eq. 18). The exp is cegt.random's arithmetic one: the same bits on every machine
    (numpy's tanh, used before, is its own SIMD code per instruction set) and a loop of it
    vectorises. P is within 2.5 ulp of the sigmoid of z = -beta (A - alpha) as rounded
    (tests/test_imitation_probability.py). A = +inf gives 1 and -inf 0 (beta > 0), NaN gives NaN;
    beta = 0 gives 1/2 for every A, +-inf and NaN too (a flat sigmoid; the decision's threshold
    reads it so: R < 1/2)."""
    z = -beta * (a - alpha) if beta != 0.0 else 0.0
    return 1.0 / (1.0 + _exp(z))


imitation_probability_at = jit(_probability_py, _nrt=False, inline="always")
_probability = elementwise(_probability_py, ["float64(float64, float64, float64)"])


def imitation_probability(a_causal: np.ndarray, alpha: float, beta: float,
                          out: np.ndarray | None = None) -> np.ndarray:
    """`_probability_py` of every A_causal (into `out` if given: it may be a_causal itself)."""
    return _probability(a_causal, float(alpha), float(beta), out=out)


def _probability_block(floats, a_field, p_field, cegt, alpha, beta):
    """`_probability_py` of a block of recorded steps, floats (steps, fields, vehicles): field
    `p_field` from field `a_field`, of the vehicles where `cegt` (vehicles,) holds, or of every
    vehicle if `cegt` is empty. One flat loop a step over contiguous rows, which vectorises."""
    for s in range(floats.shape[0]):
        a, p = floats[s, a_field], floats[s, p_field]
        if cegt.size == 0:
            for j in range(a.size):
                p[j] = imitation_probability_at(a[j], alpha, beta)
        else:
            for j in range(a.size):
                new = imitation_probability_at(a[j], alpha, beta)
                p[j] = new if cegt[j] else p[j]


_probability_block_compiled = jit(_probability_block, _nrt=False)
_EVERY = np.zeros(0, dtype=np.bool_)


def imitation_probability_block(floats: np.ndarray, a_field: int, p_field: int,
                                cegt: np.ndarray | None, alpha: float, beta: float) -> None:
    """P_imitation (eq. 17) of a block of recorded steps from their A_causal, in place: `floats`
    is a C-contiguous (steps, fields, runs, vehicles) block of the recorder, `a_field` and
    `p_field` the indices of A_causal and P_imitation. Written where `cegt` (runs, vehicles)
    holds (None: every vehicle); the others keep theirs."""
    flat = floats.reshape(*floats.shape[:2], -1)  # a view: the block is contiguous
    _probability_block_compiled(flat, np.int64(a_field), np.int64(p_field),
                                _EVERY if cegt is None else cegt.reshape(-1), float(alpha),
                                float(beta))


def _threshold_py(u, alpha, beta):
    """The A_causal above which a vehicle imitates, given its strategy draw R = u (Algorithm 1).

    R < P_imitation(A) (eq. 17) holds exactly when A > alpha + logit(R) / beta, so the decision
    needs no function of A: the threshold is a function of the draw alone, made for a block of
    steps at once, and the decision is one comparison (with beta = 0, P = 1/2 for every A). The
    log is cegt.random's arithmetic one, the same on every machine; R = 0 gives -inf: always
    imitate; a tiny beta +-inf: always or never.
    """
    if beta == 0:
        return -np.inf if u < 0.5 else np.inf
    logit = _log(u / (1.0 - u)) if u > 0.0 else -np.inf
    return logit / beta + alpha


threshold_at = jit(_threshold_py, _nrt=False, inline="always")
_threshold = elementwise(_threshold_py, ["float64(float64, float64, float64)"])


def imitation_threshold(u: np.ndarray, alpha: float, beta: float,
                        out: np.ndarray | None = None) -> np.ndarray:
    """`_threshold_py` of every draw u (into `out` if given: it may be u itself)."""
    return _threshold(u, float(alpha), float(beta), out=out)


def _effectiveness_py(mean_reward, cm, c_bar, mean_before):
    """E_causal(t) = mean_i r_s,i(t) (cm + C_bar(t)) / mean_{tau<t} R_total(tau) (eq. 3) of one
    run; a diagnostic only, 0 where the denominator is 0 or undefined (first step)."""
    numerator = mean_reward * (cm + c_bar)
    return numerator / mean_before if mean_before != 0 else 0.0


def _mean_total_py(total_sum, step):
    """R_total_bar = the mean over the steps before this one of R_total (eq. 4), 0 before any."""
    return total_sum / max(step, 1) if step > 0 else 0.0


effectiveness_at = jit(_effectiveness_py, _nrt=False, inline="always")
mean_total_at = jit(_mean_total_py, _nrt=False, inline="always")
adjustment_at = jit(adjustment_of, _nrt=False, inline="always")
influence_at = jit(_influence_py, _nrt=False, inline="always")
welford_at = jit(welford, _nrt=False, inline="always")
_effectiveness = elementwise(_effectiveness_py, ["float64(float64, float64, float64, float64)"])
mean_total_before = elementwise(_mean_total_py, ["float64(float64, int64)"])


def effectiveness(step_reward: np.ndarray, cm: float, c_bar: np.ndarray,
                  mean_before: np.ndarray) -> np.ndarray:
    """E_causal of every run (`_effectiveness_py`) from its step rewards (runs, vehicles) and
    R_total_bar (`mean_total_before`)."""
    return _effectiveness(step_reward.mean(axis=1), cm, c_bar, mean_before)
