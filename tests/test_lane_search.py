"""MOBIL's neighbour search in the target lane: the binary search in the step's sorted (lane, x)
entries (policies.idm._lane_neighbours) against the brute-force scan it replaced, kept here
literally, on random situations with ties in x, ring roads, vehicles mid lane change and vehicles
parked in lanes beyond the road (realtraffic.replay)."""

import dataclasses

import numpy as np
import pytest

from cegt import kernels
from cegt.config import Config
from cegt.policies import idm
from cegt.policies.base import Observation
from cegt.road import gather, neighbours


def brute_lane_neighbours(i, to, x, lane, target, period):
    """The former policies.idm._lane_neighbours: one scan of the run for each candidate, O(N)."""
    n = x.size
    ahead, behind, first, last = -1, -1, -1, -1
    xa = xb = xf = xl = 0.0
    pa = pb = pf = pl = 0
    for j in range(n):
        if lane[j] == to:
            pos = j
        elif target[j] == to:
            pos = n + j
        else:
            continue
        xj = x[j]
        if xj >= x[i] and (ahead < 0 or xj < xa or (xj == xa and pos < pa)):
            ahead, xa, pa = j, xj, pos
        if xj < x[i] and (behind < 0 or xj > xb or (xj == xb and pos > pb)):
            behind, xb, pb = j, xj, pos
        if first < 0 or xj < xf or (xj == xf and pos < pf):
            first, xf, pf = j, xj, pos
        if last < 0 or xj > xl or (xj == xl and pos > pl):
            last, xl, pl = j, xj, pos
    if period < np.inf:
        ahead = first if ahead < 0 else ahead
        behind = last if behind < 0 else behind
    return ahead, behind


def situation(rng, n, n_lanes, ring, grid):
    """Road positions (on a grid of `grid` m, so that many coincide), lanes, targets (about a
    third changing lanes), with some vehicles parked far behind in lanes of their own beyond the
    road, as realtraffic.replay parks absent ones."""
    period = 400.0 if ring else np.inf
    x = np.round(rng.uniform(0.0, 400.0 if ring else 1000.0, n) / grid) * grid
    if ring:
        x = np.where(x >= period, 0.0, x)
    lane = rng.integers(0, n_lanes, n)
    step = rng.choice([-1, 1], n)
    changing = (rng.random(n) < 0.35) & (lane + step >= 0) & (lane + step < n_lanes)
    target = np.where(changing, lane + step, lane)
    parked = rng.random(n) < (0.0 if ring else 0.1)
    k = np.cumsum(parked) - 1
    x = np.where(parked, -1.0e6 - 1.0e3 * k, x)
    lane = np.where(parked, n_lanes + k, lane)
    target = np.where(parked, lane, target)
    return x, lane.astype(np.int64), target.astype(np.int64), period


def sorted_entries(rng, x, lane, target):
    """The (lane, x)-sorted entries of kernels._entries, from an x order whose ties are broken at
    random (the search must not depend on the order within a tie)."""
    n = x.size
    by_x = np.lexsort((rng.random(n), x)).astype(np.int64)
    e = [np.empty(2 * n, dtype=np.int64), np.empty(2 * n, dtype=np.int64), np.empty(2 * n),
         np.empty(2 * n, dtype=np.int64)]
    starts = np.empty(max(lane.max(), target.max()) + 2, dtype=np.int64)
    count = kernels._entries(by_x, x, lane, target, starts, *e)
    return (*e, count)


@pytest.mark.parametrize("ring", [False, True])
@pytest.mark.parametrize("search", ["compiled", "python"])
def test_sorted_search_equals_brute_force(ring, search):
    find = idm._lane_neighbours if search == "compiled" else idm._lane_neighbours_py
    rng = np.random.default_rng(18 + ring)
    checked = ties = wrapped = 0
    for trial in range(150):
        n = int(rng.integers(1, 40))
        grid = [0.5, 5.0, 50.0][trial % 3]  # coarse grids: many vehicles at the same x
        x, lane, target, period = situation(rng, n, int(rng.integers(1, 4)), ring, grid)
        e_veh, e_lane, e_x, order, count = sorted_entries(rng, x, lane, target)
        ties += n - np.unique(x).size
        for i in range(n):
            if target[i] != lane[i]:
                continue  # MOBIL's candidates are not changing lanes
            for to in range(int(lane.max()) + 3):
                got = find(i, to, x, lane, period, e_veh, e_lane, e_x, order, count)
                want = brute_lane_neighbours(i, to, x, lane, target, period)
                assert tuple(got) == want, (trial, i, to)
                checked += 1
                if ring and want[0] >= 0 and x[want[0]] < x[i]:
                    wrapped += 1
    assert checked > 5000 and ties > 200
    assert wrapped > 50 or not ring


def test_ties_keep_lane_members_before_changers():
    # Vehicles 0 and 2 at x = 10 in lane 1, 0 changing into it from lane 0, 2 in it: position
    # order puts 2 (position 2) before 0 (position N + 0), whatever the x order says.
    x = np.array([10.0, 5.0, 10.0, 10.0, 20.0])
    lane = np.array([0, 0, 1, 0, 1])
    target = np.array([1, 0, 1, 1, 1])
    rng = np.random.default_rng(0)
    entries = sorted_entries(rng, x, lane, target)
    assert brute_lane_neighbours(1, 1, x, lane, target, np.inf) == (2, -1)
    assert tuple(idm._lane_neighbours(1, 1, x, lane, np.inf, *entries)) == (2, -1)
    # Behind x = 15: the last of the tie at 10 in position order is vehicle 3 (N + 3).
    x2 = x.copy()
    x2[1] = 15.0
    entries = sorted_entries(rng, x2, lane, target)
    assert brute_lane_neighbours(1, 1, x2, lane, target, np.inf) == (4, 3)
    assert tuple(idm._lane_neighbours(1, 1, x2, lane, np.inf, *entries)) == (4, 3)


def test_mobil_neighbours_equal_brute_force():
    """idm.mobil (the numpy path's whole call: its own sort, then the search) names the brute
    force's new leader and follower for every candidate, on open and ring roads."""
    rng = np.random.default_rng(7)
    for ring in (False, True):
        config = Config()
        if ring:
            config = dataclasses.replace(config, road=dataclasses.replace(
                config.road, periodic=True, length=400.0))
        b, n = 6, 25
        parts = [situation(rng, n, 3, ring, 5.0) for _ in range(b)]
        x = np.stack([p[0] for p in parts])
        lane, target = np.stack([p[1] for p in parts]), np.stack([p[2] for p in parts])
        period = parts[0][3]
        desired = np.where(lane > 2, lane, np.clip(lane + rng.choice([-1, 0, 1], (b, n)), 0, 2))
        nb = neighbours(x, lane, target, config.vehicles.length, period if ring else None)
        v = rng.uniform(5.0, 25.0, (b, n))
        zeros = np.zeros((b, n))
        obs = Observation(x=x, v=v, y=zeros, lane=lane, target_lane=target,
                          desired_lane=desired, leader=nb.leader, follower=nb.follower,
                          gap=nb.gap, gap_behind=nb.gap_behind,
                          v_leader=gather(v, nb.leader, 0.0), previous_reward=zeros,
                          c_bar=np.zeros(b), cooperation=zeros, style=np.zeros(b))
        terms = idm.mobil(obs, config, rng.normal(0.0, 1.0, (b, n)))
        assert terms.candidate.sum() > 20
        for r in range(b):
            for i in np.flatnonzero(terms.candidate[r]):
                to = lane[r, i] + (1 if desired[r, i] > lane[r, i] else -1)
                want = brute_lane_neighbours(i, to, x[r], lane[r], target[r], period)
                assert (terms.new_leader[r, i], terms.new_follower[r, i]) == want
