"""Stackelberg: leader-follower speed games along each lane, with a mispredicted follower style.

The benchmark of docs/baselines.md, after the Stackelberg driving games of Hang et al. (2020, IEEE TVT
69(12)), where a driver's cost weights safety against efficiency according to its driving style and
the leader optimises against the follower's optimal reaction predicted with an *assumed* style.

Every vehicle i that has a follower f (`obs.follower`) leads the pair (i, f). Both play the trial
grid of CEGT's mutation (eq. 23-24). The leader's payoff is the selfish step reward
(`nash._payoff`, true style (1, 1)): R_safety at the gap predicted from its own leader's
*current* speed (all pairs are solved at once, so the vehicle ahead is taken as given), R_efficiency
against the run's mean speed with the pair's two choices in place and everyone else at the current
speed, and the collision penalty. The follower's reaction to each leader trial is predicted with the
assumed style (w_s, w_e) = (max(0, 1 + e), 1), e = `obs.style` the run's relative error of the
predicted safety weight (stackelberg.style_error * N(0, 1)). The leader then plays

    a* = argmax_a U_leader(a, c*(a)),   c*(a) = argmax_c U_follower^assumed(a, c),

on the (runs, pairs, leader trial, follower trial) payoff tensor. A vehicle without a follower
(the rear-most of its lane) plays follower: its true-style best response to its leader's
Stackelberg choice.

Everything runs compiled: `decide_run` decides one run from the arrays the compiled step holds at
decision time, allocation-free (scratch from `scratch`, constants by name in
`StackelbergConstants`), for the vehicles of a mask (solving only the pairs they need);
`Stackelberg.decide` and `solve_pairs` loop over a batch's runs through it (`_decide_batch`). A
trial is scored with `nash._payoff`, and the follower's table on the lattice (`_reactions`) with
the same one-value reward terms (`rewards.safety_at`, `efficiency_at`, `contact_at`). It performs
numpy's operations in numpy's order, so results are those of the former vectorised solver (a
(runs, pairs, K, K) tensor in chunks of runs) bit for bit; there is no numpy twin and no tensor:
a pair's follower table is evaluated one follower trial at a time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .. import kernels
from ..config import Config
from ..random import Draws
from ..rewards import contact_at, efficiency_at, predicted_gap_at, safety_at
from .base import Decision, DecisionKind, Observation, register, trial_offsets
from .nash import (
    PayoffConstants,
    _argmax,
    _fill_grid,
    _payoff,
    batch_arrays,
    payoff_constants,
    trial_grid,
)

__all__ = ["PairGame", "Stackelberg", "assumed_style", "lattice", "solve_pairs", "trial_grid"]


def assumed_style(style_error: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(w_safety, w_efficiency) the leader assumes for followers: (max(0, 1 + e), 1) per run.

    The true style is (1, 1). Only the ratio of the two weights matters to an argmax with a
    collision penalty that is not a matter of style, so the error is put on the safety weight, as
    a relative error; the clip keeps a large negative draw from predicting a follower that seeks
    small gaps (P(1 + e < 0) = 4e-4 at the default sd 0.3).
    """
    e = np.asarray(style_error, dtype=float)
    w_s = np.array([_assumed_weight(x) for x in e.ravel().tolist()]).reshape(e.shape)
    return w_s, np.ones_like(e)


@dataclass(frozen=True)
class PairGame:
    """The solved pair games: leader choices, predicted follower reactions, and the targets."""

    leader_speed: np.ndarray  # (B, N) m/s, Stackelberg choice of each pair leader (else v)
    predicted_follower: np.ndarray  # (B, N) m/s, its follower's predicted reaction to it (else NaN)
    has_pair: np.ndarray  # (B, N) bool: the vehicle has a follower
    u_leader: np.ndarray  # (B, N, K) leader payoff of each trial a against the reaction c*(a)
    reaction: np.ndarray  # (B, N, K) index of the follower trial c*(a) predicted for each a
    target: np.ndarray  # (B, N) m/s: pair leaders' choices, the rear-most vehicles' responses


def lattice(config: Config) -> tuple[np.ndarray, np.ndarray, int]:
    """(shifts (L,), k (K,), k_max) of the trial grid: trial j is v + k[j] * step.

    The follower's predicted gap depends on the two trials of a pair only through k_a - k_c, and
    the mean speed only through k_a + k_c, so both are computed once on the L = 4 k_max + 1
    shifts (k_a -+ k_c) * step and looked up at index k_a -+ k_c + 2 k_max.
    """
    ev = config.evolution
    k_max = int(round(ev.trial_range / ev.trial_step))
    k = np.rint(trial_offsets(ev.trial_range, ev.trial_step) / ev.trial_step).astype(np.int64)
    shifts = np.arange(-2 * k_max, 2 * k_max + 1) * ev.trial_step
    return shifts, k, k_max


def _fold_column_py(gap_row, eff_row, ft, j, top, best):
    """Fold follower trial j (speed ft) into every leader trial's running maximum: the cell of
    leader trial p is gap_row[p] + ft * eff_row[p], kept (with j) where strictly greater.

    Written so that the loop over p compiles to plain vector loads and stores (AVX2): contiguous
    views, as indexing the tables at p + offset (a signed index numba must wrap) compiled to
    scalar gathers; and no branch, as numba's `a if c else b` before a store compiled to masked
    stores (vmaskmovpd, slow on AMD Zen). best moves by integer arithmetic, exact; top is only
    ever compared (x > top), and fmax(x, t) compares as "x if x > t else t" does: t is never
    NaN (it starts at -inf and takes only values greater than itself), fmax drops a NaN x as
    the strict test does, and where x == t the two differ at most in the sign of a zero, which
    no comparison sees.
    """
    for p in range(top.size):
        x = gap_row[p] + ft * eff_row[p]
        t = top[p]
        b = best[p]
        top[p] = np.fmax(x, t)
        best[p] = b + (j - b) * (x > t)


_fold_column = kernels._jit(_fold_column_py, _nrt=False, inline="always")


def _fold_four_py(g0, e0, f0, j0, g1, e1, f1, j1, g2, e2, f2, j2, g3, e3, f3, j3, top, best):
    """`_fold_column` of four follower trials j0 < j1 < j2 < j3 (speeds f0..f3, their tables
    g0..g3, e0..e3) in one pass: each leader trial's running maximum stays in registers through
    the four, folded in that order, so the pass loads and stores `top` and `best` once (the
    column-at-a-time fold was bound by those loads and stores). max(t, x) is the select "x if
    x > t else t" (numba's max), the strict rule of `_fold_column`, branch-free.
    """
    for p in range(top.size):
        t = top[p]
        b = best[p]
        x = g0[p] + f0 * e0[p]
        b = b + (j0 - b) * (x > t)
        t = max(t, x)
        x = g1[p] + f1 * e1[p]
        b = b + (j1 - b) * (x > t)
        t = max(t, x)
        x = g2[p] + f2 * e2[p]
        b = b + (j2 - b) * (x > t)
        t = max(t, x)
        x = g3[p] + f3 * e3[p]
        b = b + (j3 - b) * (x > t)
        t = max(t, x)
        top[p] = t
        best[p] = b


_fold_four = kernels._jit(_fold_four_py, _nrt=False, inline="always")


def _fold_first_py(t_gap, t_eff, mid, f0, f1, f2, f3, f4, f5, f6, f7, f8, width, top, best):
    """The first pass of the fold (`_reactions`): the follower trials j = 0..8, k = 0, -1, +1,
    ..., -4, +4 (speeds f0..f8), from the running maximum's start (-inf, trial 0), into top and
    best, which it does not read. Their tables are t_gap[mid - k + p] and t_eff[mid + k + p] (mid
    = k_max): two ranges for the compiler to check the stores against."""
    one, two, three, four = np.uint64(1), np.uint64(2), np.uint64(3), np.uint64(4)
    lo = mid - four  # offsets from the lowest, so that none can wrap
    for p in range(width):
        t = -np.inf
        b = 0
        x = t_gap[lo + four + p] + f0 * t_eff[lo + four + p]
        b = b + (0 - b) * (x > t)
        t = max(t, x)
        x = t_gap[lo + four + one + p] + f1 * t_eff[lo + four - one + p]
        b = b + (1 - b) * (x > t)
        t = max(t, x)
        x = t_gap[lo + four - one + p] + f2 * t_eff[lo + four + one + p]
        b = b + (2 - b) * (x > t)
        t = max(t, x)
        x = t_gap[lo + four + two + p] + f3 * t_eff[lo + two + p]
        b = b + (3 - b) * (x > t)
        t = max(t, x)
        x = t_gap[lo + two + p] + f4 * t_eff[lo + four + two + p]
        b = b + (4 - b) * (x > t)
        t = max(t, x)
        x = t_gap[lo + four + three + p] + f5 * t_eff[lo + one + p]
        b = b + (5 - b) * (x > t)
        t = max(t, x)
        x = t_gap[lo + one + p] + f6 * t_eff[lo + four + three + p]
        b = b + (6 - b) * (x > t)
        t = max(t, x)
        x = t_gap[lo + four + four + p] + f7 * t_eff[lo + p]
        b = b + (7 - b) * (x > t)
        t = max(t, x)
        x = t_gap[lo + p] + f8 * t_eff[lo + four + four + p]
        b = b + (8 - b) * (x > t)
        t = max(t, x)
        top[p] = t
        best[p] = b


_fold_first = kernels._jit(_fold_first_py, _nrt=False, inline="always")


def _fold_pairs_py(t_gap, t_eff, gap_neg, gap_pos, eff_neg, eff_pos, f0, f1, f2, f3, f4, f5,
                   f6, f7, j, width, top, best):
    """`_fold_four` of the eight follower trials j, ..., j + 7 of k = -m, +m, -(m + 1), +(m + 1),
    ..., +(m + 3) (the grid's order, `trial_offsets`; speeds f0..f7) in one pass. Their tables
    are read at offsets from four bases, t_gap[gap_neg + i + p] and t_eff[eff_neg - i + p] for
    k = -(m + i), t_gap[gap_pos - i + p] and t_eff[eff_pos + i + p] for k = m + i, so that the
    compiler checks the pass's stores against four table ranges (not sixteen slices), and the
    offsets are unsigned so that no index is tested for wrapping (bounds: `_reactions`).
    """
    one, two, three = np.uint64(1), np.uint64(2), np.uint64(3)
    for p in range(width):
        t = top[p]
        b = best[p]
        x = t_gap[gap_neg + p] + f0 * t_eff[eff_neg + p]
        b = b + (j - b) * (x > t)
        t = max(t, x)
        x = t_gap[gap_pos + p] + f1 * t_eff[eff_pos + p]
        b = b + (j + 1 - b) * (x > t)
        t = max(t, x)
        x = t_gap[gap_neg + one + p] + f2 * t_eff[eff_neg - one + p]
        b = b + (j + 2 - b) * (x > t)
        t = max(t, x)
        x = t_gap[gap_pos - one + p] + f3 * t_eff[eff_pos + one + p]
        b = b + (j + 3 - b) * (x > t)
        t = max(t, x)
        x = t_gap[gap_neg + two + p] + f4 * t_eff[eff_neg - two + p]
        b = b + (j + 4 - b) * (x > t)
        t = max(t, x)
        x = t_gap[gap_pos - two + p] + f5 * t_eff[eff_pos + two + p]
        b = b + (j + 5 - b) * (x > t)
        t = max(t, x)
        x = t_gap[gap_neg + three + p] + f6 * t_eff[eff_neg - three + p]
        b = b + (j + 6 - b) * (x > t)
        t = max(t, x)
        x = t_gap[gap_pos - three + p] + f7 * t_eff[eff_pos + three + p]
        b = b + (j + 7 - b) * (x > t)
        t = max(t, x)
        top[p] = t
        best[p] = b


_fold_pairs = kernels._jit(_fold_pairs_py, _nrt=False, inline="always")


def _fold_side_py(t_gap, t_eff, up, down, gap_up, f0, f1, f2, f3, f4, f5, f6, f7, j, width,
                  top, best):
    """`_fold_pairs` of eight follower trials of one side of the grid, k = -(m + i) (gap_up: the
    tables at t_gap[up + i + p], t_eff[down - i + p]) or k = m + i (at t_gap[down - i + p],
    t_eff[up + i + p]), i = 0..7, j, j + 2, ..., j + 14 in the grid (speeds f0..f7): where the
    other side is infeasible. gap_up is a constant where called (one loop each)."""
    one, two, three, four = np.uint64(1), np.uint64(2), np.uint64(3), np.uint64(4)
    five, six, seven = np.uint64(5), np.uint64(6), np.uint64(7)
    at_up, at_down = (t_gap, t_eff) if gap_up else (t_eff, t_gap)
    for p in range(width):
        t = top[p]
        b = best[p]
        x = _cell(at_up[up + p], at_down[down + p], f0, gap_up)
        b = b + (j - b) * (x > t)
        t = max(t, x)
        x = _cell(at_up[up + one + p], at_down[down - one + p], f1, gap_up)
        b = b + (j + 2 - b) * (x > t)
        t = max(t, x)
        x = _cell(at_up[up + two + p], at_down[down - two + p], f2, gap_up)
        b = b + (j + 4 - b) * (x > t)
        t = max(t, x)
        x = _cell(at_up[up + three + p], at_down[down - three + p], f3, gap_up)
        b = b + (j + 6 - b) * (x > t)
        t = max(t, x)
        x = _cell(at_up[up + four + p], at_down[down - four + p], f4, gap_up)
        b = b + (j + 8 - b) * (x > t)
        t = max(t, x)
        x = _cell(at_up[up + five + p], at_down[down - five + p], f5, gap_up)
        b = b + (j + 10 - b) * (x > t)
        t = max(t, x)
        x = _cell(at_up[up + six + p], at_down[down - six + p], f6, gap_up)
        b = b + (j + 12 - b) * (x > t)
        t = max(t, x)
        x = _cell(at_up[up + seven + p], at_down[down - seven + p], f7, gap_up)
        b = b + (j + 14 - b) * (x > t)
        t = max(t, x)
        top[p] = t
        best[p] = b


_fold_side = kernels._jit(_fold_side_py, _nrt=False, inline="always")


def _cell_py(at_up, at_down, ft, gap_up):
    """A cell T_gap + ft * T_eff from the two reads of `_fold_side` (T_gap the one at up + i
    when gap_up, else the one at down - i)."""
    return at_up + ft * at_down if gap_up else at_down + ft * at_up


_cell = kernels._jit(_cell_py, _nrt=False, inline="always")


def _clear_py(feasible, f, m, k_max):
    """(whether every k <= -m, whether every k >= m) of the follower f's trials is infeasible
    (the grid's order `paired`: k = -m is trial 2m - 1, +m is 2m)."""
    neg, pos = True, True
    for mm in range(m, k_max + 1):
        neg = neg & (not feasible[f, 2 * mm - 1])
        pos = pos & (not feasible[f, 2 * mm])
    return neg, pos


_clear = kernels._jit(_clear_py, _nrt=False, inline="always")


def _safety_table_py(f_gap, v_i, v_f, w_s, shifts, c, t_gap):
    """The follower's lattice table of gaps (`_reactions`): t_gap[m] = w_s R_safety + P_c at
    the gap after shift m, in a branch-free loop, which the compiler vectorises."""
    for m in range(shifts.size):
        d = predicted_gap_at(f_gap, v_i + shifts[m], v_f, c.horizon)
        t_gap[m] = w_s * safety_at(d, c.safety_base) + (
            c.penalty if contact_at(d, c.d_safe, c.length) else 0.0)


_safety_table = kernels._jit(_safety_table_py, _nrt=False, inline="always")


def _efficiency_table_py(total, n, w_e, shifts, c, t_eff):
    """The follower's lattice table of mean speeds (`_reactions`): t_eff[m] = w_e R_eff per m/s
    of own speed at the mean speed (total + shifts[m]) / n, branch-free (vectorised). Returns
    whether some mean speed is <= 0 (then the lattice form does not apply). Inlined where
    called, so that called with n the constant 4 (the paper's cases) the division by n is the
    exact multiplication by 0.25 the compiler makes only of a constant (as kernels._best_trial)."""
    stalled = False  # `|`, not `or`: no branch a shift
    for m in range(shifts.size):
        v_avg = (total + shifts[m]) / n
        stalled = stalled | (v_avg <= 0)
        t_eff[m] = w_e * efficiency_at(1.0, v_avg, c.efficiency_base)
    return stalled


_efficiency_table = kernels._jit(_efficiency_table_py, _nrt=False, inline="always")


def _lattice_py(total, f_gap, v_i, v_f, n, w_s, w_e, shifts, c, t_gap, t_eff, memo):
    """The follower's lattice tables (`_safety_table`, `_efficiency_table`); returns whether
    the lattice form does not apply (some mean speed <= 0). t_eff depends only on the pair's
    total speed (and w_e): it is kept from the run's previous pair when those are the same
    (memo = [total, w_e, stalled] of the table in t_eff; NaN: none)."""
    _safety_table(f_gap, v_i, v_f, w_s, shifts, c, t_gap)
    if total == memo[0] and w_e == memo[1]:
        return memo[2] != 0.0
    stalled = _efficiency_table(total, n, w_e, shifts, c, t_eff)
    memo[0], memo[1], memo[2] = total, w_e, 1.0 if stalled else 0.0
    return stalled


_lattice = kernels._jit(_lattice_py, _nrt=False, inline="always")


def _leader_payoffs_py(trials, feasible, i, gap_i, ahead, rest, follow, n, c, out):
    """out[a] = the leader i's true payoff of trial a against its follower's reaction speed
    follow[a] (`nash._payoff`, mean speed ((rest + a) + follow[a]) / n; -inf if infeasible),
    branch-free so that it vectorises; inlined, n = 4 a constant where the caller makes it one
    (`_lattice`)."""
    for a in range(out.size):
        t = trials[i, a]
        x = _payoff(gap_i, ahead, t, ((rest + t) + follow[a]) / n, 1.0, 1.0, c)
        out[a] = x if feasible[i, a] else -np.inf


_leader_payoffs = kernels._jit(_leader_payoffs_py, _nrt=False, inline="always")


def _response_payoffs_py(trials, feasible, i, gap_i, ahead, others, n, c, out):
    """out[j] = vehicle i's true payoff of trial j with everyone else at `others` (the sum of
    their speeds; mean speed (others + j) / n; -inf if infeasible), as `_leader_payoffs`."""
    for j in range(out.size):
        t = trials[i, j]
        x = _payoff(gap_i, ahead, t, (others + t) / n, 1.0, 1.0, c)
        out[j] = x if feasible[i, j] else -np.inf


_response_payoffs = kernels._jit(_response_payoffs_py, _nrt=False, inline="always")


def _pairs_from_py(t_gap, t_eff, ft, m, k_max, width, top, best):
    """`_fold_pairs` of k = -m, +m, ..., -(m + 3), +(m + 3) (trials j = 2m - 1 .., speeds ft);
    returns the next m."""
    j = 2 * m - 1
    gap_neg, gap_pos = np.uint64(k_max + m), np.uint64(k_max - m)  # 2 k_max - q of -m, +m
    _fold_pairs(t_gap, t_eff, gap_neg, gap_pos, gap_pos, gap_neg, ft[j], ft[j + 1], ft[j + 2],
                ft[j + 3], ft[j + 4], ft[j + 5], ft[j + 6], ft[j + 7], j, width, top, best)
    return m + 4


_pairs_from = kernels._jit(_pairs_from_py, _nrt=False, inline="always")


def _reactions_py(trials, feasible, i, f, rest, n, w_s, w_e, gap, leader, v, shifts,
                  k, k_max, rank, paired, direct, c, t_gap, t_eff, memo, u, scratch, cols, ft,
                  reaction):
    """The follower f's predicted reaction c*(a) (into reaction[a]) to each trial a of leader i.

    U_f(a, c) = w_s R_safety(d) + P_c(d) + w_e R_eff(c / v_avg), d = gap_f + (a - c) h, v_avg =
    (rest + a + c) / n. Where f follows i and no mean speed on the lattice is <= 0, it is the
    lattice form U_f = T_gap[k_a - k_c] + c * T_eff[k_a + k_c] (`lattice`), scanned by increasing
    k (rank[q] is the grid index of the trial of k = q - k_max) so that the tables are read in
    order and every leader trial's running maximum is independent of the others'. Otherwise (f
    follows another vehicle, whose current speed it then reacts to, or some mean speed is 0)
    `_payoff` cell by cell (`direct`, also forced by the caller). -inf for the follower's
    infeasible trials; v is the run's current speeds; u, scratch, cols and ft hold K (+3), memo
    the lattice's (`_lattice`).
    """
    size = trials.shape[1]
    v_i, v_f = trials[i, 0], trials[f, 0]  # index 0 is offset 0: the current speeds
    f_gap = gap[f]
    follows_me = leader[f] == i
    total = (rest + v_i) + v_f
    # The lattice tables (the direct form does not read them); n = 4 a constant (`_lattice`).
    if n == 4.0:
        stalled = _lattice(total, f_gap, v_i, v_f, 4.0, w_s, w_e, shifts, c, t_gap, t_eff, memo)
    else:
        stalled = _lattice(total, f_gap, v_i, v_f, n, w_s, w_e, shifts, c, t_gap, t_eff, memo)
    direct = direct or stalled or not follows_me
    if direct:
        for a in range(size):
            lead = trials[i, a]
            seen = lead if follows_me else (v[leader[f]] if leader[f] >= 0 else 0.0)
            for j in range(size):
                ft = trials[f, j]
                score = _payoff(f_gap, seen, ft, ((rest + lead) + ft) / n, w_s, w_e, c)
                u[j] = score if feasible[f, j] else -np.inf
            reaction[a] = _argmax(u, size)
        return
    # Leader trials a by increasing k (position p = k_a + k_max), follower trials c in grid order
    # (j, at q = k[j] + k_max): T_gap[k_a - k_c + 2 k_max] = t_gap[p - q + 2 k_max] and
    # T_eff[k_a + k_c + 2 k_max] = t_eff[p + q], so for one c the cells of every a are read in
    # order, and each a keeps its running maximum (`top`) in its own lane. The c come in grid
    # order, so only a strictly greater value replaces the maximum: the first maximum in grid
    # order, numpy's argmax (a branch-free select, which the compiler vectorises over p). The
    # feasible c (-inf never wins; all -inf: argmax 0, which `best` holds) are folded in grid
    # order, several a pass (`_fold_first`, `_fold_pairs`, `_fold_side` on the grid's own
    # order, `paired`; else the feasible ones listed in cols, four at a time, `_fold_four`).
    # The folds run over `width` = size rounded up to a multiple of 4 leader trials (vector
    # lanes): no scalar remainder a pass; the lanes past size read the tables' zero padding
    # (`scratch`) and are never read back.
    width = 4 * ((size + 3) // 4)
    top, best = u[:width], scratch[:width]
    if paired:
        # The grid's order is k = 0, -1, +1, ..., -k_max, +k_max (`StackelbergConstants.paired`).
        # An infeasible trial is folded at speed NaN (into ft): its cells are NaN, which the
        # strict test never takes and `max` passes over, as if not folded; and folding a trial
        # a second time changes nothing (no cell exceeds the maximum it is in), so the last
        # pass of a kind may overlap the one before. j = 0..8 by `_fold_first`, then the pairs
        # -m, +m by `_fold_pairs` while both are feasible, then the one side left by
        # `_fold_side` where the other side is infeasible from there on, else pairs to the end.
        for j in range(size):
            ft[j] = trials[f, j] if feasible[f, j] else np.nan
        wide = np.uint64(width)  # unsigned: no index tested for wrapping
        _fold_first(t_gap, t_eff, np.uint64(k_max), ft[0], ft[1], ft[2], ft[3], ft[4], ft[5],
                    ft[6], ft[7], ft[8], wide, top, best)
        m = 5
        while m <= k_max and feasible[f, 2 * m - 1] and feasible[f, 2 * m]:
            m = _pairs_from(t_gap, t_eff, ft, min(m, k_max - 3), k_max, wide, top, best)
        if m <= k_max:
            neg, pos = _clear(feasible, f, m, k_max)
            if neg and pos:
                pass
            elif pos and k_max >= 8:
                while m <= k_max:
                    m0 = min(m, k_max - 7)
                    j0 = 2 * m0 - 1
                    _fold_side(t_gap, t_eff, np.uint64(k_max + m0), np.uint64(k_max - m0), True,
                               ft[j0], ft[j0 + 2], ft[j0 + 4], ft[j0 + 6], ft[j0 + 8],
                               ft[j0 + 10], ft[j0 + 12], ft[j0 + 14], j0, wide, top, best)
                    m = m0 + 8
            elif neg and k_max >= 8:
                while m <= k_max:
                    m0 = min(m, k_max - 7)
                    j0 = 2 * m0
                    _fold_side(t_gap, t_eff, np.uint64(k_max + m0), np.uint64(k_max - m0), False,
                               ft[j0], ft[j0 + 2], ft[j0 + 4], ft[j0 + 6], ft[j0 + 8],
                               ft[j0 + 10], ft[j0 + 12], ft[j0 + 14], j0, wide, top, best)
                    m = m0 + 8
            else:
                while m <= k_max:
                    m = _pairs_from(t_gap, t_eff, ft, min(m, k_max - 3), k_max, wide, top,
                                    best)
        for p in range(size):
            reaction[rank[p]] = best[p]
        return
    top[:] = -np.inf
    best[:] = 0
    count = 0
    for j in range(size):
        cols[count] = j
        count += feasible[f, j]
    g = 0
    while g + 3 < count:
        j0, j1, j2, j3 = cols[g], cols[g + 1], cols[g + 2], cols[g + 3]
        q0, q1, q2, q3 = k[j0] + k_max, k[j1] + k_max, k[j2] + k_max, k[j3] + k_max
        a0, a1, a2, a3 = k_max - k[j0], k_max - k[j1], k_max - k[j2], k_max - k[j3]  # 2k_max - q
        _fold_four(t_gap[a0:a0 + width], t_eff[q0:q0 + width], trials[f, j0], j0,
                   t_gap[a1:a1 + width], t_eff[q1:q1 + width], trials[f, j1], j1,
                   t_gap[a2:a2 + width], t_eff[q2:q2 + width], trials[f, j2], j2,
                   t_gap[a3:a3 + width], t_eff[q3:q3 + width], trials[f, j3], j3, top, best)
        g += 4
    while g < count:
        j = cols[g]
        q = k[j] + k_max
        at_gap = 2 * k_max - q  # t_gap[p + at_gap] = T_gap of (trial at p, trial j)
        _fold_column(t_gap[at_gap:at_gap + width], t_eff[q:q + width], trials[f, j], j, top,
                     best)
        g += 1
    for p in range(size):
        reaction[rank[p]] = best[p]


_reactions = kernels._jit(_reactions_py, _nrt=False, inline="always")  # a call of 24 arguments


LEADER, FOLLOWER = int(DecisionKind.LEADER), int(DecisionKind.FOLLOWER)
DIAGNOSTICS = ("stackelberg_assumed_safety_weight",)  # the rows of `diag`


class StackelbergConstants(NamedTuple):
    """What `decide_run` needs of the configuration, by name (`constants`)."""

    payoff: PayoffConstants  # the payoff's (nash._payoff)
    offsets: np.ndarray  # (K,) the trial offsets (policies.base.trial_offsets), offsets[0] = 0
    v_min: float  # m/s, dynamics.v_min: trials below are infeasible (eq. 24)
    v_max: float  # m/s, dynamics.v_max
    shifts: np.ndarray  # (L,) m/s, the lattice shifts (`lattice`)
    grid_k: np.ndarray  # (K,) trial j is v + grid_k[j] * evolution.trial_step
    k_max: int  # round(trial_range / trial_step)
    rank: np.ndarray  # (K,) grid index of the trial of k = q - k_max
    paired: bool  # grid_k is 0, -1, +1, ..., -k_max, +k_max (j = 2m - 1 is k = -m), k_max >= 4
    direct: bool  # evaluate every follower table cell by cell (tests; the same results)


def constants(config: Config, direct: bool = False) -> StackelbergConstants:
    """The constants of `decide_run` under `config`."""
    ev, dyn = config.evolution, config.dynamics
    shifts, k, k_max = lattice(config)
    rank = np.empty(k.size, dtype=np.uint64)  # unsigned: no index tested for wrapping
    rank[k + k_max] = np.arange(k.size)
    m = (np.arange(k.size) + 1) // 2
    paired = k_max >= 4 and k.size == 2 * k_max + 1 and bool(
        (k == np.where(np.arange(k.size) % 2, -m, m)).all())
    return StackelbergConstants(
        payoff_constants(config),
        np.ascontiguousarray(trial_offsets(ev.trial_range, ev.trial_step)), float(dyn.v_min),
        float(dyn.v_max), shifts, k, int(k_max), rank, paired, bool(direct))


def _scratch_py(n, size, n_shifts):
    """The working arrays of `decide_run` for runs of n vehicles, `size` trials and `n_shifts`
    lattice shifts: make them once (per batch, or per block of steps) and hand them to every
    call. After a call, work[9:13] hold the run's pair games (see `decide_run`); work[13] is
    the follower trials `_reactions` folds, work[14] its `_lattice` memo, work[15] their
    speeds. The lattice tables and the folds' running maxima are padded by 3 (zeros) for folds
    over whole vectors (`_reactions`)."""
    stack, values = kernels.pairwise_scratch()
    return (np.empty((n, size)), np.empty((n, size), dtype=np.bool_), np.zeros(n_shifts + 3),
            np.zeros(n_shifts + 3), np.empty(size + 3), np.empty(size + 3, dtype=np.int64),
            np.empty(n, dtype=np.bool_), stack, values,
            np.empty(n), np.empty(n), np.empty((n, size)), np.empty((n, size), dtype=np.int64),
            np.empty(size, dtype=np.int64), np.empty(3), np.empty(size))


scratch = kernels._jit(_scratch_py)


def _assumed_weight_py(style_error):
    """w_safety = max(0, 1 + e) the leader assumes for followers (`assumed_style`)."""
    return max(0.0, 1.0 + style_error)


_assumed_weight = kernels._jit(_assumed_weight_py, _nrt=False, inline="always")


def _decide_run_py(v, s, lane, target_lane, leader, follower, gap, gap_behind, cooperation, style,
                   drives, k, work, target_speed, kind, diag):
    """The Stackelberg decision of ONE run, compiled and allocation-free (the per-run decider).

    Inputs, (n,) arrays of the run at decision time (x(t+1), v(t), as `Observation`): v speeds
    (m/s), s road positions (m), lane, target_lane, leader, follower (-1 for none), gap,
    gap_behind (m, inf for none), cooperation (the step's R_cooperation draws), style (the run's
    relative style error e, a float: `state.run_style`); drives: bool (n,), the vehicles this
    driver decides; k: `StackelbergConstants`; work: `scratch(n, K, L)`. Only v, leader,
    follower, gap, style and drives are read (the others are there so that every built-in game
    driver has one signature); a leader's speed is v[leader] (0 for none), as `obs.v_leader`.

    Every vehicle with a follower f leads the pair (i, f) (module docstring): its choice depends
    on that pair alone. A vehicle without one best-responds to its leader's planned speed with
    the run's mean over everyone's planned speeds, so it needs every pair of the run. The pairs
    solved are those of driven leaders, and all of them when a driven vehicle has no follower;
    the results of the driven vehicles are therefore those of the whole run decided, then picked.
    Writes, for the driven vehicles only, target_speed[i] (m/s) and kind[i] (LEADER with a
    follower, FOLLOWER without), and diag[0] = the assumed safety weight max(0, 1 + e). work[9:13]
    = (leader_speed (n,): a solved pair leader's choice, else v; predicted (n,): its follower's
    predicted reaction, else NaN; u_leader (n, K): the leader's payoff of each trial against the
    reaction, else NaN; reaction (n, K): the follower trial c*(a) predicted, else -1) for the
    pairs solved.
    """
    (trials, feasible, t_gap, t_eff, u, best, solve, stack, values, leader_speed, predicted,
     u_leader, reaction, cols, memo, ft) = work
    n = v.size
    size = k.offsets.size
    nf = float(n)
    c = k.payoff
    w_s = _assumed_weight(style)
    diag[0] = w_s
    memo[0] = np.nan  # no lattice table kept from another run
    rear = False  # a driven vehicle without a follower: every pair is needed
    for i in range(n):
        rear = rear or (drives[i] and follower[i] < 0)
    wanted = False
    for i in range(n):
        solve[i] = follower[i] >= 0 and (rear or drives[i])
        wanted = wanted or solve[i]
    if wanted or rear:
        _fill_grid(v, k.offsets, k.v_min, k.v_max, trials, feasible)
    total = kernels._pairwise_sum(v, 0, n, stack, values) if wanted else 0.0
    for i in range(n):
        f = follower[i]
        if not solve[i]:
            leader_speed[i] = v[i]
            predicted[i] = np.nan
            for a in range(size):
                u_leader[i, a] = np.nan
                reaction[i, a] = -1
            continue
        rest = (total - v[i]) - v[f]  # everyone but the pair, at current speeds
        _reactions(trials, feasible, i, f, rest, nf, w_s, 1.0, gap, leader, v, k.shifts,
                   k.grid_k, k.k_max, k.rank, k.paired, k.direct, c, t_gap, t_eff, memo, u, best,
                   cols, ft, reaction[i])
        # The leader's true payoff at (a, c*(a)); its own leader keeps the current speed. The
        # reactions' speeds are gathered first (into u), so that the payoffs vectorise.
        ahead = v[leader[i]] if leader[i] >= 0 else 0.0
        for a in range(size):  # reactions are grid indices, >= 0: unsigned, no test of wrapping
            u[a] = trials[f, np.uint64(reaction[i, a])]
        if n == 4:
            _leader_payoffs(trials, feasible, i, gap[i], ahead, rest, u, 4.0, c, u_leader[i])
        else:
            _leader_payoffs(trials, feasible, i, gap[i], ahead, rest, u, nf, c, u_leader[i])
        top = _argmax(u_leader[i], size)  # ties to the trial closest to its own speed
        leader_speed[i] = trials[i, top]
        predicted[i] = trials[f, reaction[i, top]]
        if drives[i]:
            target_speed[i] = leader_speed[i]
            kind[i] = LEADER
    if not rear:
        return
    # The rear-most vehicles: true-style best responses to their leaders' planned speeds.
    planned = leader_speed  # a pair leader's choice, else the current speed
    total = kernels._pairwise_sum(planned, 0, n, stack, values)
    for i in range(n):
        if follower[i] >= 0 or not drives[i]:
            continue
        ahead = planned[leader[i]] if leader[i] >= 0 else 0.0
        others = total - planned[i]
        if n == 4:
            _response_payoffs(trials, feasible, i, gap[i], ahead, others, 4.0, c, u[:size])
        else:
            _response_payoffs(trials, feasible, i, gap[i], ahead, others, nf, c, u[:size])
        target_speed[i] = trials[i, _argmax(u, size)]
        kind[i] = FOLLOWER


decide_run = kernels._jit(_decide_run_py, _nrt=False)


def _decide_batch_py(v, s, lane, target_lane, leader, follower, gap, gap_behind, cooperation,
                     style, drives, k, target_speed, kind, diag, leader_speed, predicted,
                     u_leader, reaction):
    """`decide_run` for every run of a batch ((B, n) arrays, style (B,)), into the outputs:
    diag (B, 1); the pair games (B, n), (B, n, K) when `leader_speed` has B rows (else not kept)."""
    b_runs, n = v.shape
    work = scratch(n, k.offsets.size, k.shifts.size)
    keep = leader_speed.shape[0] == b_runs
    for b in range(b_runs):
        decide_run(v[b], s[b], lane[b], target_lane[b], leader[b], follower[b], gap[b],
                   gap_behind[b], cooperation[b], style[b], drives[b], k, work, target_speed[b],
                   kind[b], diag[b])
        if keep:
            leader_speed[b] = work[9]
            predicted[b] = work[10]
            u_leader[b] = work[11]
            reaction[b] = work[12]


_decide_batch = kernels._jit(_decide_batch_py)


def solve_pairs(obs: Observation, config: Config, direct: bool = False,
                drives: np.ndarray | None = None) -> PairGame:
    """Every (vehicle, its follower) pair's Stackelberg solution, and the rear-most responses.

    For each leader trial a the follower's predicted reaction is c*(a) = argmax_c U_f^assumed(a,
    c) (`_reactions`); the leader plays a* = argmax_a U_leader(a, c*(a)), its payoff the selfish
    one against the mean speed with a and c*(a) in place. A vehicle without a follower plays its
    true-style best response to its leader's planned speed. `direct`: evaluate every follower
    table cell by cell instead of on the lattice (for the tests; the same results). `drives`
    (bool (B, N), default all): the vehicles whose targets are wanted (`decide_run`); the
    others' targets are NaN.
    """
    b, n = obs.shape
    k = constants(config, direct)
    size = k.offsets.size
    drives = np.ones((b, n), dtype=bool) if drives is None else np.ascontiguousarray(drives, bool)
    target, kind, diag = np.full((b, n), np.nan), np.zeros((b, n), dtype=np.int8), np.empty((b, 1))
    leader_speed, predicted = np.empty((b, n)), np.empty((b, n))
    u_leader = np.empty((b, n, size))
    reaction = np.empty((b, n, size), dtype=np.int64)
    _decide_batch(*batch_arrays(obs), drives, k, target, kind, diag, leader_speed, predicted,
                  u_leader, reaction)
    return PairGame(leader_speed=leader_speed, predicted_follower=predicted,
                    has_pair=obs.follower >= 0, u_leader=u_leader, reaction=reaction,
                    target=target)


@register("stackelberg")
@dataclass(frozen=True)
class Stackelberg:
    config: Config
    name: str = "stackelberg"

    def decide(self, obs: Observation, draws: Draws) -> Decision:
        b, n = obs.shape
        target, kind, diag = np.empty((b, n)), np.empty((b, n), dtype=np.int8), np.empty((b, 1))
        none, k = np.empty((0, n)), constants(self.config)
        _decide_batch(*batch_arrays(obs), np.ones((b, n), dtype=bool), k, target, kind, diag,
                      none, none, np.empty((0, n, k.offsets.size)),
                      np.empty((0, n, k.offsets.size), dtype=np.int64))
        return Decision(target_speed=target, kind=kind, a_causal=np.zeros(obs.shape),
                        p_imitation=np.full(obs.shape, np.nan),
                        diagnostics={DIAGNOSTICS[0]: diag[:, 0].copy()})
