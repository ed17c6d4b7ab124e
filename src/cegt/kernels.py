"""Compiled kernels for the hot path, with the pure-numpy path as the reference.

The mutation step (eq. 23-25) scores 41 trial speeds per vehicle; numpy materialises several
(runs, vehicles, trials) temporaries for it, a compiled loop does not. Each kernel performs the same
IEEE operations in the same order as its numpy twin (no fast-math), so both give identical results;
tests/test_kernels.py checks that bit for bit. Set CEGT_KERNELS=numpy to use the numpy path.
Compilation is cached on disk (numba's `cache=True`).
"""

from __future__ import annotations

import numpy as np

from . import causal
from .jit import enabled, numba  # noqa: F401  (kernels.enabled, kernels.numba: public names)
from .jit import jit as _jit
from .random import (  # noqa: F401  (the compiled draws live with the numpy ones: re-exported)
    _cos_2pi,
    _log,
    _run_stream,
    _unit,
    _uniform_of,
    normal_grid,
    stream_head,
    uniform_grid,
)
from .rewards import predicted_gap_at, trial_score_at


def _first_best_py(vi, offsets, score):
    """vi + the offset of the first maximum of `score` (numpy's argmax tie rule, eq. 25; a NaN
    score never wins, unless it is the first).

    Four interleaved searches (trials k = 1, 5, 9, ... ; 2, 6, ... ; ...), each keeping its own
    first maximum, then the greatest of the four, the lowest trial on ties: the same trial as
    one search in order, with a quarter of its chain of dependent compares (the single chain
    was a third of the time of a vehicle's trial scoring)."""
    size = offsets.size
    b0, m0 = 0, score[0]
    if not m0 == m0:  # a NaN first: nothing is greater
        return vi + offsets[0]
    b1, b2, b3 = size, size, size
    m1, m2, m3 = -np.inf, -np.inf, -np.inf
    k = 1
    while k + 3 < size:
        s0, s1, s2, s3 = score[k], score[k + 1], score[k + 2], score[k + 3]
        c0, c1, c2, c3 = s0 > m0, s1 > m1, s2 > m2, s3 > m3
        m0, b0 = (s0 if c0 else m0), (k if c0 else b0)
        m1, b1 = (s1 if c1 else m1), (k + 1 if c1 else b1)
        m2, b2 = (s2 if c2 else m2), (k + 2 if c2 else b2)
        m3, b3 = (s3 if c3 else m3), (k + 3 if c3 else b3)
        k += 4
    while k < size:
        if score[k] > m0:
            m0, b0 = score[k], k
        k += 1
    if m1 > m0 or (m1 == m0 and b1 < b0):
        m0, b0 = m1, b1
    if m3 > m2 or (m3 == m2 and b3 < b2):
        m2, b2 = m3, b3
    if m2 > m0 or (m2 == m0 and b2 < b0):
        b0 = b2
    return vi + offsets[b0]


_first_best = _jit(_first_best_py, inline="always")


def _scores_py(vi, g, vl, rest, ex, offsets, n, horizon, safety_base, efficiency_base, penalty,
               d_safe, length, v_min, v_max, score):
    """score[k] = the score of trial k of one vehicle (rewards.trial_score_at), branch-free
    (infeasible trials are -inf) so that the compiler vectorises it."""
    finite = np.isfinite(g)  # and so every predicted gap (rewards._safety_py)
    for k in range(offsets.size):
        t = vi + offsets[k]
        score[k] = trial_score_at(t, predicted_gap_at(g, vl, t, horizon), finite, rest, ex, n,
                                  safety_base, efficiency_base, penalty, d_safe, length, v_min,
                                  v_max)


_scores = _jit(_scores_py, inline="always")


def _best_trial_py(vi, g, vl, rest, ex, offsets, n, horizon, safety_base, efficiency_base,
                   penalty, d_safe, length, v_min, v_max, score):
    """One vehicle's best trial speed (eq. 23-25): the loop form of policies.cegt.mutate, each
    trial scored by rewards.trial_score_at (`_scores`); the first maximum wins, as numpy's argmax
    (`_first_best`). `score` is scratch space. Inlined where called.

    With four vehicles a run (the paper's cases) the trials are scored with n the constant 4:
    v_avg's division by 4 is then exactly a multiplication by 0.25, which the compiler makes only
    of a constant (a division is the dearest operation of a trial)."""
    if n == 4.0:
        _scores(vi, g, vl, rest, ex, offsets, 4.0, horizon, safety_base, efficiency_base,
                penalty, d_safe, length, v_min, v_max, score)
    else:
        _scores(vi, g, vl, rest, ex, offsets, n, horizon, safety_base, efficiency_base, penalty,
                d_safe, length, v_min, v_max, score)
    return _first_best(vi, offsets, score)


_best_trial = _jit(_best_trial_py, inline="always")


def _best_trial_apart_py(vi, g, vl, rest, ex, offsets, n, horizon, safety_base, efficiency_base,
                         penalty, d_safe, length, v_min, v_max, score):
    """`_best_trial` compiled apart, a call: for a caller with many other paths (the mixed
    drivers' loop of fused._decide), whose code an inlined copy makes slower."""
    return _best_trial(vi, g, vl, rest, ex, offsets, n, horizon, safety_base, efficiency_base,
                       penalty, d_safe, length, v_min, v_max, score)


_best_trial_apart = _jit(_best_trial_apart_py, _nrt=False)


def _mutate_best(v, gap, v_leader, v_sum, extra, offsets, n, horizon, safety_base,
                 efficiency_base, penalty, d_safe, length, v_min, v_max):
    """Best trial speed of every vehicle (see _best_trial)."""
    b_runs, n_veh = v.shape
    out = np.empty((b_runs, n_veh))
    score = np.empty(offsets.size)
    for b in range(b_runs):
        for i in range(n_veh):
            out[b, i] = _best_trial(v[b, i], gap[b, i], v_leader[b, i], v_sum[b] - v[b, i],
                                    extra[b, i], offsets, n, horizon, safety_base,
                                    efficiency_base, penalty, d_safe, length, v_min, v_max, score)
    return out


_mutate_best_compiled = _jit(_mutate_best)


def mutate_best(v, gap, v_leader, v_sum, extra, offsets, n, horizon, safety_base,
                efficiency_base, penalty, d_safe, length, v_min, v_max) -> np.ndarray:
    return _mutate_best_compiled(
        np.ascontiguousarray(v, dtype=np.float64), np.ascontiguousarray(gap, dtype=np.float64),
        np.ascontiguousarray(v_leader, dtype=np.float64),
        np.ascontiguousarray(v_sum, dtype=np.float64),
        np.ascontiguousarray(extra, dtype=np.float64),
        np.ascontiguousarray(offsets, dtype=np.float64), float(n), float(horizon),
        float(safety_base), float(efficiency_base), float(penalty), float(d_safe), float(length),
        float(v_min), float(v_max))


SMALL_SORT = 32  # up to this many vehicles a run, _order_by_x sorts by insertion


def _order_by_x_py(x, order):
    """order = the indices of x sorted stably (ties in index order), as np.argsort(kind="stable").
    Insertion sort for a small fleet (no allocation), a merge sort otherwise."""
    if x.size > SMALL_SORT:
        order[:] = np.argsort(x, kind="mergesort")
    else:
        _insertion_order(x, order)


def _insertion_order_py(x, order):
    """_order_by_x by insertion: stable, no allocation."""
    for p in range(x.size):
        q = p
        while q > 0 and x[order[q - 1]] > x[p]:
            order[q] = order[q - 1]
            q -= 1
        order[q] = p


_insertion_order = _jit(_insertion_order_py, _nrt=False)


def _in_order_py(x, order):
    """Whether the permutation `order` (last step's) already is _order_by_x of x: each x below
    the next, or equal to it with the lower index first. False at a NaN (whose place only the
    sort itself says)."""
    for p in range(1, x.size):
        lo, hi = order[p - 1], order[p]
        if not (x[lo] < x[hi] or (x[lo] == x[hi] and lo < hi)):
            return False
    return True


_in_order = _jit(_in_order_py, _nrt=False, inline="always")


def _resort_py(x, order, budget):
    """order (a permutation: last step's) sorted by insertion from where it stands, by x then
    index: _order_by_x's result when no x is NaN (that key orders every pair, as a stable sort
    does), in O(N + moves) for an order that is nearly right. False, order still a permutation,
    if an x is NaN or more than `budget` moves are needed: the caller then sorts afresh."""
    for p in range(x.size):
        if np.isnan(x[p]):
            return False
    moves = 0
    for p in range(1, x.size):
        cur = order[p]
        q = p
        while q > 0 and (x[order[q - 1]] > x[cur]
                         or (x[order[q - 1]] == x[cur] and order[q - 1] > cur)):
            order[q] = order[q - 1]
            q -= 1
        order[q] = cur
        moves += p - q
        if moves > budget:
            return False
    return True


_resort = _jit(_resort_py, _nrt=False)
_order_by_x = _jit(_order_by_x_py)


def _entries_py(by_x, x, lane, target, starts, e_veh, e_lane, e_x, order):
    """The occupied (vehicle, lane) entries of a run sorted by (lane, x), ties by vehicle and a
    vehicle's own lane first (numpy's lexsort of the interleaved entries); returns their count.

    A vehicle's entries are its lane's and, while it changes lanes, its target lane's. They are
    made in x order (`by_x`, stable) and then counting-sorted by lane, stably: O(N). `starts`
    is scratch space of at least (highest lane + 2) slots; the entries stay in e_* and the
    sorted order in `order` for the caller.
    """
    count = 0
    starts[:] = 0
    for p in range(x.size):
        i = by_x[p]
        e_veh[count], e_lane[count], e_x[count] = i, lane[i], x[i]
        starts[lane[i] + 1] += 1
        count += 1
        if target[i] != lane[i]:
            e_veh[count], e_lane[count], e_x[count] = i, target[i], x[i]
            starts[target[i] + 1] += 1
            count += 1
    for k in range(1, starts.size):
        starts[k] += starts[k - 1]
    for k in range(count):
        order[starts[e_lane[k]]] = k
        starts[e_lane[k]] += 1
    return count


_entries = _jit(_entries_py, _nrt=False)


def _link_py(order, count, e_veh, e_lane, e_x, lane, length, periodic, period, leader,
             follower, gap, gap_behind):
    """Leader and follower of each vehicle from its entries sorted by (lane, x): road.neighbours.

    A changing vehicle keeps the nearer neighbour of its two lanes, its origin lane winning a
    tie. On a ring (`periodic`; x wrapped into [0, period)) each lane's last entry follows its
    first, across the seam.
    """
    leader[:] = -1
    follower[:] = -1
    gap[:] = np.inf
    gap_behind[:] = np.inf
    first = 0  # sorted position where the current lane's entries start
    for p in range(count - 1 + periodic):
        lo = order[p]
        if p == count - 1 or e_lane[lo] != e_lane[order[p + 1]]:
            # p is its lane's last entry: on a ring it follows the lane's first entry.
            start, first = first, p + 1
            if not periodic or start == p:
                continue
            hi = order[start]
            d = e_x[hi] + period - e_x[lo] - length
        else:
            hi = order[p + 1]
            d = e_x[hi] - e_x[lo] - length
        behind, ahead = e_veh[lo], e_veh[hi]
        if d < gap[behind] or (d == gap[behind] and e_lane[lo] == lane[behind]):
            gap[behind] = d
            leader[behind] = ahead
        if d < gap_behind[ahead] or (d == gap_behind[ahead] and e_lane[hi] == lane[ahead]):
            gap_behind[ahead] = d
            follower[ahead] = behind


_link = _jit(_link_py, _nrt=False)


def _one_lane_py(lane, target):
    """Whether every vehicle of a run is in one lane, none changing: its entries are then its
    vehicles in x order (`_chain`)."""
    for i in range(lane.size):
        if lane[i] != lane[0] or target[i] != lane[i]:
            return False
    return True


_one_lane = _jit(_one_lane_py, _nrt=False, inline="always")


def _chain_py(by_x, x, lane, length, periodic, period, e_veh, e_lane, e_x, order, leader,
              follower, gap, gap_behind):
    """_entries and _link of a run in one lane with nobody changing (`_one_lane`); returns the
    count. One entry a vehicle, in x order: each vehicle's leader is the next (on a ring the
    first follows the last), its gap the same difference _link takes, linked where _link links
    (a NaN gap links nobody: d < inf or d == inf is false for it alone). One pass: the gap to
    the vehicle behind is the last one's gap ahead (across the seam for the first, on a ring)."""
    n = x.size
    seam = periodic == 1 and n > 1
    behind = by_x[n - 1] if seam else -1
    d_seam = x[by_x[0]] + period - x[behind] - length if seam else np.nan
    d_behind = d_seam
    for p in range(n):
        i = by_x[p]
        e_veh[p], e_lane[p], e_x[p], order[p] = i, lane[i], x[i], p
        ahead = by_x[p + 1] if p < n - 1 else (by_x[0] if seam else -1)
        d = x[ahead] - x[i] - length if p < n - 1 else d_seam
        linked = d <= np.inf
        leader[i], gap[i] = (ahead, d) if linked else (-1, np.inf)
        linked = d_behind <= np.inf
        follower[i], gap_behind[i] = (behind, d_behind) if linked else (-1, np.inf)
        behind, d_behind = i, d
    return n


_chain = _jit(_chain_py, _nrt=False, inline="always")


def _neighbours(x, lane, target, length, periodic, period):
    """road.neighbours for every run: one x order, the entries by lane, then the links."""
    b_runs, n = x.shape
    leader = np.empty((b_runs, n), dtype=np.int64)
    follower = np.empty((b_runs, n), dtype=np.int64)
    gap = np.empty((b_runs, n))
    gap_behind = np.empty((b_runs, n))
    by_x = np.empty(n, dtype=np.int64)
    e_veh = np.empty(2 * n, dtype=np.int64)
    e_lane = np.empty(2 * n, dtype=np.int64)
    e_x = np.empty(2 * n)
    order = np.empty(2 * n, dtype=np.int64)
    starts = np.empty(max(lane.max(), target.max()) + 2 if lane.size else 1, dtype=np.int64)
    for b in range(b_runs):
        _order_by_x(x[b], by_x)
        count = _entries(by_x, x[b], lane[b], target[b], starts, e_veh, e_lane, e_x, order)
        _link(order, count, e_veh, e_lane, e_x, lane[b], length, periodic, period, leader[b],
              follower[b], gap[b], gap_behind[b])
    return leader, follower, gap, gap_behind


_neighbours_compiled = _jit(_neighbours)


def neighbours(x, lane, target, length, period=None):
    """`period` (m): a ring of that circumference, x wrapped into [0, period); None: open road."""
    return _neighbours_compiled(np.ascontiguousarray(x, dtype=np.float64),
                                np.ascontiguousarray(lane, dtype=np.int64),
                                np.ascontiguousarray(target, dtype=np.int64), float(length),
                                int(period is not None),
                                float(period) if period is not None else 0.0)


def _thresholds_py(u, alpha, beta):
    """causal.threshold_at of every value of the flat array u, in place: a loop the compiler
    vectorises (causal.imitation_threshold, a numba ufunc, calls the function value by value)."""
    for k in range(u.size):
        u[k] = causal.threshold_at(u[k], alpha, beta)


_thresholds = _jit(_thresholds_py, _nrt=False)


def imitation_threshold(u: np.ndarray, alpha: float, beta: float) -> np.ndarray:
    """causal.imitation_threshold of the draws u (C-contiguous), overwriting them."""
    _thresholds(u.reshape(-1), float(alpha), float(beta))
    return u


def _vicinity_py(s, by_s, reward, radius, period, wanted, out):
    """One run of policies.cegt.best_in_vicinity as a loop: the highest reward within `radius`,
    itself then the lowest index on ties. j is within reach of i if s_j - s_i or s_i - s_j, plus
    `period` where negative (inf on an open road: nothing wraps), is at most `radius`.

    A small fleet compares all pairs without branching; a larger one walks outward in sorted
    order (`by_s`, stable) round the cycle of road positions and stops at the first vehicle out of
    reach: O(N k). Both give the same answer (the walk meets distances in increasing order).
    Only the vehicles `wanted` (the imitators) are searched for; out[i] is left alone for the rest.
    """
    n = s.size
    if n <= 16:
        for i in range(n):
            if not wanted[i]:
                continue
            best_r = reward[i]
            best_j = -1
            for j in range(n):
                fwd = s[j] - s[i]
                bwd = s[i] - s[j]
                fwd = fwd + period if fwd < 0 else fwd
                bwd = bwd + period if bwd < 0 else bwd
                if j != i and (fwd <= radius or bwd <= radius) and reward[j] > best_r:
                    best_r = reward[j]
                    best_j = j
            out[i] = i if best_j < 0 else best_j
        return
    for p in range(n):
        i = by_s[p]
        if not wanted[i]:
            continue
        best_r = reward[i]
        best_j = i
        own = True
        for direction in (1, -1):
            for k in range(1, n):
                q = p + direction * k
                q = q - n if q >= n else (q + n if q < 0 else q)
                j = by_s[q]
                d = s[j] - s[i] if direction > 0 else s[i] - s[j]
                if d < 0:
                    d = d + period
                if d > radius:
                    break
                r = reward[j]
                if r > best_r or (r == best_r and not own and j < best_j):
                    best_r = r
                    best_j = j
                    own = False
        out[i] = best_j


_vicinity = _jit(_vicinity_py, inline="always")


def _vicinity_apart_py(s, by_s, reward, radius, period, wanted, out):
    """`_vicinity` compiled apart, a call (see `_best_trial_apart`)."""
    _vicinity(s, by_s, reward, radius, period, wanted, out)


_vicinity_apart = _jit(_vicinity_apart_py, _nrt=False)


def _best_in_vicinity(s, reward, radius, period):
    b_runs, n = s.shape
    out = np.empty((b_runs, n), dtype=np.int64)
    by_s = np.empty(n, dtype=np.int64)
    wanted = np.ones(n, dtype=np.bool_)
    for b in range(b_runs):
        _order_by_x(s[b], by_s)
        _vicinity(s[b], by_s, reward[b], radius, period, wanted, out[b])
    return out


_best_in_vicinity_compiled = _jit(_best_in_vicinity)


def best_in_vicinity(x, reward, radius, period=np.inf) -> np.ndarray:
    """`period` (m): a ring of that circumference, x wrapped into [0, period); inf: open road
    (nothing wraps: a distance across the end is infinite)."""
    return _best_in_vicinity_compiled(np.ascontiguousarray(x, dtype=np.float64),
                                      np.ascontiguousarray(reward, dtype=np.float64),
                                      float(radius), float(period))


def _leaf_sum_py(a, lo, n):
    """numpy's pairwise summation of at most 128 values: eight partial sums, then the rest."""
    if n < 8:
        res = -0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - n % 8:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


_leaf_sum = _jit(_leaf_sum_py, inline="always")


def _pairwise_sum_py(a, lo, n, stack, values):
    """a[lo:lo + n].sum() exactly as numpy adds a contiguous row: above 128 values numpy adds the
    sums of two halves (the first a multiple of 8 long), recursively. The recursion is unrolled
    onto a stack here (numba cannot cache a recursive function), kept in the caller's scratch
    (`pairwise_scratch`), so that nothing is allocated."""
    if n <= 128:
        return _leaf_sum(a, lo, n)
    starts, sizes, stage = stack[0], stack[1], stack[2]
    top, held = 0, 0
    starts[0], sizes[0], stage[0] = lo, n, 0
    while top >= 0:
        start, size = starts[top], sizes[top]
        if size <= 128:
            values[held] = _leaf_sum(a, start, size)
            held += 1
            top -= 1
            continue
        half = size // 2
        half -= half % 8
        if stage[top] < 2:  # push the first half, then the second
            first = stage[top] == 0
            stage[top] += 1
            top += 1
            starts[top] = start if first else start + half
            sizes[top] = half if first else size - half
            stage[top] = 0
        else:  # both halves are summed: combine them
            values[held - 2] = values[held - 2] + values[held - 1]
            held -= 1
            top -= 1
    return values[0]


_pairwise_sum = _jit(_pairwise_sum_py, _nrt=False)


def _pairwise_scratch_py():
    """The stack and partial sums _pairwise_sum works in (depth 64: any row that fits memory)."""
    return np.empty((3, 64), dtype=np.int64), np.empty(64)


pairwise_scratch = _jit(_pairwise_scratch_py)


def _vehicle_totals_py(v, ttc, gap, events, threshold, v_sum, min_ttc, min_gap, below,
                       events_vehicle):
    """The per-vehicle part of _accumulate, over flat arrays."""
    for m in range(v.size):
        v_sum[m] += v[m]
        t = ttc[m]
        low = min_ttc[m]
        min_ttc[m] = low if (low < t or np.isnan(low)) else t
        g = np.inf if np.isnan(gap[m]) else gap[m]
        low = min_gap[m]
        min_gap[m] = low if (low < g or np.isnan(low)) else g
        below[m] += t < threshold
        events_vehicle[m] += events[m]


_vehicle_totals = _jit(_vehicle_totals_py, _nrt=False, inline="always")


def _accumulate(v, ttc, gap, kind, events, threshold, v_sum, min_ttc, min_gap, below, any_below,
                imitation, evolutionary, events_vehicle):
    """metrics.Totals.add as two loops (the same operations: sums, minima and counts): the
    per-vehicle totals in one flat loop the compiler vectorises, then the per-run counts."""
    b_runs, n = v.shape
    _vehicle_totals(v.reshape(-1), ttc.reshape(-1), gap.reshape(-1), events.reshape(-1),
                    threshold, v_sum.reshape(-1), min_ttc.reshape(-1), min_gap.reshape(-1),
                    below.reshape(-1), events_vehicle.reshape(-1))
    for b in range(b_runs):
        any_b, imitating, evolving = False, 0, 0
        for i in range(n):
            any_b |= ttc[b, i] < threshold
            imitating += kind[b, i] == 1
            evolving += kind[b, i] == 1 or kind[b, i] == 2
        any_below[b] += any_b
        imitation[b] += imitating
        evolutionary[b] += evolving


_accumulate_compiled = _jit(_accumulate)


def accumulate(v, ttc, gap, kind, events, threshold, *totals) -> None:
    _accumulate_compiled(np.ascontiguousarray(v), np.ascontiguousarray(ttc),
                         np.ascontiguousarray(gap), np.ascontiguousarray(kind, dtype=np.int64),
                         np.ascontiguousarray(events, dtype=np.int64), float(threshold), *totals)
