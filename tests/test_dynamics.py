"""Kinematics, TTC, collisions and neighbours: hand-built situations and brute-force checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cegt import dynamics, metrics, road
from cegt.dynamics import Pairs

from . import reference as ref
from .conftest import as_set

INF = math.inf
D_SAFE, LAT = 5.0, 3.5


def pairs_of(rows) -> Pairs:
    run, follower, leader = (np.array(c, dtype=np.int64) for c in zip(*rows, strict=True)) \
        if rows else (np.zeros(0, np.int64),) * 3
    return Pairs(run, follower, leader)


# ---------------------------------------------------------------- kinematics (eq. 1-2)


def test_position_moves_with_the_old_speed():
    x = dynamics.integrate_position(np.array([[0.0, 10.0]]), np.array([[20.0, 5.0]]), 0.1)
    np.testing.assert_allclose(x, [[2.0, 10.5]])


def test_speed_follows_target_within_bounds():
    v = np.array([[10.0, 10.0, 10.0, 1.0, 29.0]])
    target = np.array([[10.2, 20.0, 0.0, -5.0, 40.0]])
    v_next, a = dynamics.integrate_speed(v, target, 0.1, -6.0, 3.0, 0.0, 30.0)
    np.testing.assert_allclose(v_next, [[10.2, 10.3, 9.4, 0.4, 29.3]])
    np.testing.assert_allclose(a, [[2.0, 3.0, -6.0, -6.0, 3.0]])
    v_next, a = dynamics.integrate_speed(v, target, 0.1, -math.inf, math.inf, 0.0, 30.0)
    np.testing.assert_allclose(v_next, [[10.2, 20.0, 0.0, 0.0, 30.0]])  # only the speed bounds
    np.testing.assert_allclose(a, (v_next - v) / 0.1)


def test_prevent_pass_through_resolves_chains_front_to_back():
    # Vehicle 0 leads 1, which leads 2; after the move both followers overran their leaders.
    x = np.array([[10.0, 12.0, 15.0, 3.0]])
    leader = np.array([[-1, 0, 1, -1]])
    out = dynamics.prevent_pass_through(x, leader, 0.1)
    np.testing.assert_allclose(out, [[10.0, 9.9, 9.8, 3.0]])
    untouched = np.array([[10.0, 2.0, 1.0, 3.0]])
    assert (dynamics.prevent_pass_through(untouched, leader, 0.1) == untouched).all()


# ---------------------------------------------------------------- TTC (eq. 30)


def test_ttc_hand_built():
    gap = np.array([10.0, 10.0, 10.0, 0.0, -1.0, np.nan, 4.0])
    vf = np.array([20.0, 15.0, 10.0, 20.0, 20.0, 20.0, 12.0])
    vl = np.array([15.0, 20.0, 10.0, 10.0, 10.0, 0.0, 10.0])
    out = metrics.ttc(gap, vf, vl)
    assert out.tolist() == [2.0, INF, INF, 0.0, 0.0, INF, 2.0]


def test_ttc_signed_hand_built():
    gap = np.array([10.0, 10.0, 10.0, 0.0, INF, 8.0])
    vf = np.array([20.0, 15.0, 10.0, 20.0, 20.0, 10.0])
    vl = np.array([15.0, 20.0, 10.0, 10.0, 0.0, 12.0])
    out = metrics.ttc_signed(gap, vf, vl)
    assert out[:4].tolist() == [2.0, -2.0, INF, 0.0]
    assert math.isnan(out[4])  # no leader
    assert out[5] == -4.0  # negative while the gap opens


def test_ttc_matches_reference_on_random_values():
    rng = np.random.default_rng(0)
    gap = rng.uniform(-2, 30, 500)
    gap[::7] = np.nan
    vf, vl = rng.uniform(0, 30, 500), rng.uniform(0, 30, 500)
    vl[::11] = vf[::11]
    out, signed = metrics.ttc(gap, vf, vl), metrics.ttc_signed(np.nan_to_num(gap, nan=INF), vf, vl)
    for k in range(500):
        g = None if np.isnan(gap[k]) else gap[k]
        assert out[k] == ref.ttc(g, vf[k], vl[k])
        expect = ref.ttc_signed(g, vf[k], vl[k])
        assert (math.isnan(expect) and math.isnan(signed[k])) or signed[k] == expect


# ---------------------------------------------------------------- collisions (eq. 32)


def test_same_lane_contact_is_strict_and_ordered():
    x = np.array([[0.0, 4.999, 20.0, 25.0]])  # 0-1 in contact, 2-3 exactly d_safe apart
    y = np.zeros((1, 4))
    pairs = dynamics.detect_collisions(x, y, D_SAFE, LAT)
    assert as_set(pairs) == {(0, 0, 1)}  # follower is the one behind


def test_adjacent_lanes_never_collide():
    x = np.array([[0.0, 0.0, 1.0, 2.0]])
    y = np.array([[0.0, 3.5, 7.0, 10.5]])  # side by side in four lanes
    assert as_set(dynamics.detect_collisions(x, y, D_SAFE, LAT)) == set()


def test_lane_changer_half_way_collides_with_both_lanes():
    x = np.array([[10.0, 12.0, 8.0, 30.0]])
    y = np.array([[1.75, 0.0, 3.5, 1.75]])  # vehicle 0 between lanes 0 and 1
    pairs = as_set(dynamics.detect_collisions(x, y, D_SAFE, LAT))
    assert pairs == {(0, 0, 1), (0, 2, 0)}  # with the vehicle ahead in lane 0, behind in lane 1
    assert dynamics.detect_collisions(x, y, D_SAFE, LAT).per_vehicle((1, 4)).tolist() == \
        [[2, 1, 1, 0]]


def brute_force_pairs(x, y, d_safe, lat):
    out = set()
    b, n = x.shape
    for r in range(b):
        for i in range(n):
            for j in range(i + 1, n):
                if abs(x[r, i] - x[r, j]) < d_safe and abs(y[r, i] - y[r, j]) < lat:
                    back, front = (i, j) if (x[r, i], i) < (x[r, j], j) else (j, i)
                    out.add((r, back, front))
    return out


@pytest.mark.parametrize("seed", range(6))
def test_collisions_match_brute_force_on_many_vehicles(seed):
    rng = np.random.default_rng(seed)
    b, n, lanes = 4, 60, 4
    x = rng.uniform(0, 400, (b, n))
    lane = rng.integers(0, lanes, (b, n))
    y = lane * 3.5 + np.where(rng.random((b, n)) < 0.2, rng.uniform(-3.5, 3.5, (b, n)), 0.0)
    x[:, :5] = x[:, 5:10] + rng.uniform(-1, 1, (b, 5))  # some certain contacts
    d_safe = rng.uniform(3, 8)
    pairs = dynamics.detect_collisions(x, y, d_safe, 3.5)
    expect = brute_force_pairs(x, y, d_safe, 3.5)
    assert as_set(pairs) == expect and len(pairs.run) == len(expect)
    assert len(expect) > 5
    count = np.zeros((b, n), int)
    for r, i, j in expect:
        count[r, i] += 1
        count[r, j] += 1
    assert (pairs.per_vehicle((b, n)) == count).all()
    assert pairs.per_run(b).tolist() == [sum(1 for p in expect if p[0] == r) for r in range(b)]


def test_events_counted_once_per_entry_into_contact():
    """A pair in contact for three steps, apart, then in contact again: two events."""
    y = np.zeros((2, 3))
    track = [  # x of three vehicles in two runs, step by step
        [[0, 20, 40], [0, 20, 40]],
        [[0, 3, 40], [0, 20, 40]],     # run 0: 0-1 enter contact
        [[0, 2, 40], [0, 20, 22]],     # run 0: 0-1 stay; run 1: 1-2 enter
        [[0, 1, 4], [0, 20, 22]],      # run 0: 0-1 stay, 1-2 enter, 0-2 enter
        [[0, 10, 30], [0, 20, 40]],    # all apart
        [[0, 4, 30], [0, 20, 40]],     # run 0: 0-1 again
    ]
    previous = np.zeros(0, dtype=np.int64)
    events, contact = np.zeros(2, int), np.zeros(2, int)
    per_step = []
    for xs in track:
        pairs = dynamics.detect_collisions(np.array(xs, float), y, D_SAFE, LAT)
        fresh, previous = dynamics.new_events(pairs, previous, 3)
        events += fresh.per_run(2)
        contact += pairs.per_run(2)
        per_step.append(sorted(as_set(fresh)))
    assert per_step == [[], [(0, 0, 1)], [(1, 1, 2)], [(0, 0, 2), (0, 1, 2)], [], [(0, 0, 1)]]
    assert events.tolist() == [4, 1] and contact.tolist() == [6, 2]


def test_collision_slowdown_follower_leader_and_several_pairs():
    v = np.array([[20.0, 10.0, 30.0, 15.0]])
    pairs = pairs_of([(0, 0, 1), (0, 2, 1)])  # 0 behind 1, and 2 behind 1 (a changer)
    out = dynamics.collision_slowdown(v, pairs, 0.8)
    # follower 0: min(20, 10) * 0.8; leader 1: 10 * 0.8 (both pairs); follower 2: min(30, 10) * 0.8
    np.testing.assert_allclose(out, [[8.0, 8.0, 8.0, 15.0]])
    pairs = pairs_of([(0, 0, 1)])
    np.testing.assert_allclose(dynamics.collision_slowdown(np.array([[5.0, 10.0, 1, 1]]), pairs,
                                                           0.5), [[2.5, 5.0, 1, 1]])
    assert dynamics.collision_slowdown(v, pairs_of([]), 0.8) is v
    assert (v == [[20.0, 10.0, 30.0, 15.0]]).all()  # input not modified


# ---------------------------------------------------------------- neighbours (docs/model.md, step 2)


def random_layout(rng, b, n, lanes):
    x = rng.uniform(0, 300, (b, n))
    lane = rng.integers(0, lanes, (b, n))
    step = rng.choice([-1, 1], (b, n))
    can = (lane + step >= 0) & (lane + step < lanes)
    target = np.where(can & (rng.random((b, n)) < 0.3), lane + step, lane)
    return x, lane, target


@pytest.mark.parametrize("seed", range(5))
def test_neighbours_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    b, n, lanes, length = 3, 25, 3, 5.0
    x, lane, target = random_layout(rng, b, n, lanes)
    nb = road.neighbours(x, lane, target, length)
    changers = 0
    for r in range(b):
        leader, follower, gap, gap_behind = ref.neighbours(x[r].tolist(), lane[r].tolist(),
                                                           target[r].tolist(), length)
        assert nb.leader[r].tolist() == leader
        assert nb.follower[r].tolist() == follower
        np.testing.assert_allclose(nb.gap[r], gap, atol=1e-12)
        np.testing.assert_allclose(nb.gap_behind[r], gap_behind, atol=1e-12)
        changers += int((target[r] != lane[r]).sum())
    assert changers > 0 and (nb.leader == -1).any() and (nb.leader >= 0).any()


def test_neighbours_of_a_changer_take_the_nearer_lane():
    x = np.array([[0.0, 30.0, 12.0, -20.0, -8.0]])
    lane = np.array([[0, 0, 1, 0, 1]])
    target = np.array([[1, 0, 1, 0, 1]])  # vehicle 0 changes from lane 0 to 1
    nb = road.neighbours(x, lane, target, 5.0)
    assert nb.leader[0, 0] == 2 and nb.gap[0, 0] == 7.0  # lane 1's leader is nearer
    assert nb.follower[0, 0] == 4 and nb.gap_behind[0, 0] == 3.0
    assert nb.leader[0, 4] == 0 and nb.leader[0, 3] == 0  # it leads in both lanes
    assert nb.leader[0, 1] == -1 and nb.gap[0, 1] == INF


def brute_lane_neighbours(x, lane, target, qlane, qx, qself):
    """Nearest vehicle at or ahead of qx / strictly behind qx among those occupying qlane."""
    occupants = [j for j in range(len(x)) if j != qself and qlane in ref.occupies(j, lane, target)]
    ahead = [j for j in occupants if x[j] >= qx]
    behind = [j for j in occupants if x[j] < qx]
    leader = min(ahead, key=lambda j: x[j]) if ahead else -1
    follower = max(behind, key=lambda j: x[j]) if behind else -1
    return leader, follower


@pytest.mark.parametrize("seed", range(5))
def test_lane_neighbours_match_brute_force(seed):
    rng = np.random.default_rng(100 + seed)
    b, n, lanes, q = 3, 20, 3, 30
    x, lane, target = random_layout(rng, b, n, lanes)
    qlane = rng.integers(0, lanes, (b, q))
    qself = rng.integers(0, n, (b, q))
    qx = np.where(rng.random((b, q)) < 0.5, np.take_along_axis(x, qself, 1),
                  rng.uniform(-10, 310, (b, q)))
    leader, follower = road.lane_neighbours(x, lane, target, qlane, qx, qself)
    found = 0
    for r in range(b):
        for k in range(q):
            expect = brute_lane_neighbours(x[r].tolist(), lane[r].tolist(), target[r].tolist(),
                                           int(qlane[r, k]), float(qx[r, k]), int(qself[r, k]))
            assert (leader[r, k], follower[r, k]) == expect, (r, k)
            found += (expect[0] >= 0) + (expect[1] >= 0)
    assert found > q


def test_lane_neighbours_ties_and_self():
    x = np.array([[10.0, 10.0, 4.0, 20.0]])
    lane = np.array([[0, 1, 1, 1]])
    target = np.array([[1, 1, 1, 1]])  # vehicle 0 changing into lane 1
    # Vehicle 2 asks for lane 1 at x = 10: vehicles 0 and 1 sit exactly there and count as ahead;
    # behind x = 10 there is only the asker itself, so no follower.
    leader, follower = road.lane_neighbours(x, lane, target, np.array([[1]]), np.array([[10.0]]),
                                            np.array([[2]]))
    assert leader[0, 0] in (0, 1) and follower[0, 0] == -1
    # Vehicle 0 asks at its own position: it never finds itself.
    leader, follower = road.lane_neighbours(x, lane, target, np.array([[1]]), np.array([[10.0]]),
                                            np.array([[0]]))
    assert leader[0, 0] == 1 and follower[0, 0] == 2
    # Lane 0 holds only vehicle 0: asked by vehicle 3 from anywhere.
    leader, follower = road.lane_neighbours(x, lane, target, np.array([[0, 0]]),
                                            np.array([[0.0, 50.0]]), np.array([[3, 3]]))
    assert leader.tolist() == [[0, -1]] and follower.tolist() == [[-1, 0]]
