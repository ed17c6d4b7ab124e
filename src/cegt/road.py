"""Lanes, occupancy and neighbours: leader and follower lookup by one sort per step (docs/model.md).

A vehicle occupies its lane, and while it changes lanes also its target lane. Each occupied
(vehicle, lane) is an *entry*; entries are sorted by (lane, x) once, and a vehicle's leader in a lane
is the next entry of that lane. Queries ("who is ahead of position x in lane l?") are merged into the
same sort, so nothing here is O(N^2).

On a ring road (`road.periodic`, circumference `period` = road.length) the state keeps x unwrapped
(the distance travelled, an odometer); here positions are compared at the road position x mod L.
Each lane is then a cycle: its front-most entry follows its rear-most one, with the gap measured
across the seam (x_first + L - x_last - length); a lane holding a single vehicle has no leader.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kernels

NONE = -1


@dataclass(frozen=True)
class Neighbours:
    """Leader and follower of every vehicle (indices, -1 for none) and the bumper gaps to them (m)."""

    leader: np.ndarray
    follower: np.ndarray
    gap: np.ndarray  # to the leader; inf where there is none
    gap_behind: np.ndarray  # to the follower; inf where there is none


def gather(values: np.ndarray, index: np.ndarray, fill=np.nan) -> np.ndarray:
    """values[b, index[b, k]] with `fill` where index is -1."""
    out = np.take_along_axis(values, np.maximum(index, 0), axis=1)
    return np.where(index >= 0, out, fill)


def period_of(road_config) -> float | None:
    """The ring circumference (m) of a `config.Road`, or None for an open road."""
    return float(road_config.length) if road_config.periodic else None


def wrap(x: np.ndarray, period: float) -> np.ndarray:
    """Road position x mod period in [0, period) (np.mod can round a tiny negative up to period)."""
    s = np.mod(x, period)
    return np.where(s >= period, 0.0, s)


def spacing(x_behind: np.ndarray, x_ahead: np.ndarray, period: float | None = None) -> np.ndarray:
    """Centre distance (m) from `x_behind` forward to `x_ahead`; on a ring, along the direction of
    travel from the road positions, so in [0, period)."""
    if period is None:
        return x_ahead - x_behind
    d = wrap(x_ahead, period) - wrap(x_behind, period)
    return np.where(d < 0, d + period, d)


def _entries(lane: np.ndarray, target_lane: np.ndarray):
    """(entry lane, entry vehicle) of shape (B, 2N); unused second entries get lane -1."""
    b, n = lane.shape
    changing = target_lane != lane
    entry_lane = np.concatenate([lane, np.where(changing, target_lane, NONE)], axis=1)
    entry_vehicle = np.broadcast_to(np.tile(np.arange(n), 2), (b, 2 * n))
    return entry_lane, entry_vehicle


def neighbours(x: np.ndarray, lane: np.ndarray, target_lane: np.ndarray,
               length: float, period: float | None = None) -> Neighbours:
    """Nearest vehicle ahead and behind among those sharing any lane the vehicle occupies.

    `period` (m): a ring road of that circumference (positions wrap); None: an open road.
    """
    if period is not None:
        x = wrap(x, period)
    if kernels.enabled():
        return Neighbours(*kernels.neighbours(x, lane, target_lane, length, period))
    b, n = x.shape
    entry_lane, entry_vehicle = _entries(lane, target_lane)
    entry_x = np.concatenate([x, x], axis=1)
    order = np.lexsort((entry_vehicle, entry_x, entry_lane), axis=-1)
    s_lane = np.take_along_axis(entry_lane, order, axis=1)
    s_vehicle = np.take_along_axis(entry_vehicle, order, axis=1)
    s_x = np.take_along_axis(entry_x, order, axis=1)
    same = (s_lane[:, 1:] == s_lane[:, :-1]) & (s_lane[:, 1:] >= 0)
    pad = np.full((b, 1), NONE)
    ahead = np.concatenate([np.where(same, s_vehicle[:, 1:], NONE), pad], axis=1)
    behind = np.concatenate([pad, np.where(same, s_vehicle[:, :-1], NONE)], axis=1)
    inf = np.full((b, 1), np.inf)
    gap_ahead = np.concatenate([np.where(same, s_x[:, 1:] - s_x[:, :-1] - length, np.inf), inf], 1)
    gap_behind = np.concatenate([inf, np.where(same, s_x[:, 1:] - s_x[:, :-1] - length, np.inf)], 1)
    valid = s_lane >= 0
    if period is not None:
        # Close each lane's cycle: its last entry's leader is its first entry, across the seam.
        m = 2 * n
        pos = np.broadcast_to(np.arange(m), (b, m))
        new_lane = np.concatenate([np.ones((b, 1), bool), ~same], axis=1)
        last = np.concatenate([~same, np.ones((b, 1), bool)], axis=1) & valid
        first = np.maximum.accumulate(np.where(new_lane, pos, 0), axis=1)
        seam = last & (first != pos)  # a lane of one entry has no leader
        f_vehicle = np.take_along_axis(s_vehicle, first, 1)
        d = np.take_along_axis(s_x, first, 1) + period - s_x - length
        ahead = np.where(seam, f_vehicle, ahead)
        gap_ahead = np.where(seam, d, gap_ahead)
        rows, cols = np.nonzero(seam)
        to = first[rows, cols]
        behind[rows, to] = s_vehicle[rows, cols]
        gap_behind[rows, to] = d[rows, cols]
    # Back to (vehicle, which entry): a changing vehicle keeps the nearer of its two neighbours.
    slot = np.where(valid, order, 2 * n)  # entry k < N is vehicle k's lane, k >= N its target
    def scatter(values, fill):
        out = np.full((b, 2 * n + 1), fill, dtype=values.dtype)
        np.put_along_axis(out, slot, values, axis=1)
        return out[:, :2 * n].reshape(b, 2, n)
    ga, gb = scatter(gap_ahead, np.inf), scatter(gap_behind, np.inf)
    la, lb = scatter(ahead, NONE), scatter(behind, NONE)
    pick_a = np.argmin(ga, axis=1)[:, None, :]
    pick_b = np.argmin(gb, axis=1)[:, None, :]
    return Neighbours(
        leader=np.take_along_axis(la, pick_a, 1)[:, 0], follower=np.take_along_axis(lb, pick_b, 1)[:, 0],
        gap=np.take_along_axis(ga, pick_a, 1)[:, 0], gap_behind=np.take_along_axis(gb, pick_b, 1)[:, 0])


def lane_neighbours(x: np.ndarray, lane: np.ndarray, target_lane: np.ndarray,
                    query_lane: np.ndarray, query_x: np.ndarray, query_self: np.ndarray,
                    period: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Leader and follower (vehicle indices, -1 for none) of positions `query_x` in `query_lane`.

    Query arrays are (B, Q); `query_self` (B, Q) names the querying vehicle, which is never its
    own neighbour. A vehicle at exactly the query position counts as ahead. Queries are merged into
    the sort of the entries, so the cost is one sort of (B, 2N + Q). On a ring (`period`, m) a
    query with nothing ahead in its lane finds the lane's first entry, across the seam, and one
    with nothing behind the lane's last entry.
    """
    if period is not None:
        x, query_x = wrap(x, period), wrap(query_x, period)
    b, n = x.shape
    q = query_lane.shape[1]
    entry_lane, entry_vehicle = _entries(lane, target_lane)
    all_lane = np.concatenate([entry_lane, query_lane], axis=1)
    all_x = np.concatenate([x, x, query_x], axis=1)
    is_query = np.concatenate([np.zeros((b, 2 * n), bool), np.ones((b, q), bool)], axis=1)
    all_vehicle = np.concatenate([entry_vehicle, query_self], axis=1)
    order = np.lexsort((~is_query, all_x, all_lane), axis=-1)
    s_lane = np.take_along_axis(all_lane, order, axis=1)
    s_vehicle = np.take_along_axis(all_vehicle, order, axis=1)
    s_entry = ~np.take_along_axis(is_query, order, axis=1) & (s_lane >= 0)
    m = 2 * n + q
    pos = np.broadcast_to(np.arange(m), (b, m))
    # next_after[p]: the nearest entry strictly after sorted position p (m: none); prev likewise.
    nearest_from = np.minimum.accumulate(np.where(s_entry, pos, m)[:, ::-1], axis=1)[:, ::-1]
    next_after = np.concatenate([nearest_from[:, 1:], np.full((b, 1), m)], axis=1)
    nearest_to = np.maximum.accumulate(np.where(s_entry, pos, -1), axis=1)
    prev_before = np.concatenate([np.full((b, 1), -1), nearest_to[:, :-1]], axis=1)
    query_pos = np.argsort(order, axis=1)[:, 2 * n:]
    qlane = np.take_along_axis(s_lane, query_pos, axis=1)

    def hop(table, start, pad):
        table = np.concatenate([table, np.full((b, 1), pad)], axis=1)
        return np.take_along_axis(table, np.where((start >= 0) & (start < m), start, m), axis=1)

    def resolve(idx, table, pad):
        """The vehicle of the entry at sorted position idx, hopping once over the asker's own."""
        veh = np.take_along_axis(np.concatenate([s_vehicle, np.full((b, 1), NONE)], 1),
                                 np.where((idx >= 0) & (idx < m), idx, m), 1)
        skip = veh == query_self  # the querying vehicle's own entry in this lane: hop over it
        idx = np.where(skip, hop(table, idx, pad), idx)
        ok = (idx >= 0) & (idx < m)
        idx = np.where(ok, idx, m)
        veh = np.take_along_axis(np.concatenate([s_vehicle, np.full((b, 1), NONE)], 1), idx, 1)
        lane_of = np.take_along_axis(np.concatenate([s_lane, np.full((b, 1), NONE)], 1), idx, 1)
        return np.where(ok & (lane_of == qlane), veh, NONE)

    ahead = resolve(hop(next_after, query_pos, m), next_after, m)
    behind = resolve(hop(prev_before, query_pos, -1), prev_before, -1)
    if period is not None:
        # Across the seam: the first entry of the query's lane is ahead, its last entry behind.
        change = s_lane[:, 1:] != s_lane[:, :-1]
        start = np.concatenate([np.ones((b, 1), bool), change], axis=1)
        end = np.concatenate([change, np.ones((b, 1), bool)], axis=1)
        lane_start = np.maximum.accumulate(np.where(start, pos, 0), axis=1)
        lane_end = np.minimum.accumulate(np.where(end, pos, m)[:, ::-1], axis=1)[:, ::-1]
        first = hop(nearest_from, np.take_along_axis(lane_start, query_pos, 1), m)
        last = hop(nearest_to, np.take_along_axis(lane_end, query_pos, 1), -1)
        ahead = np.where(ahead >= 0, ahead, resolve(first, next_after, m))
        behind = np.where(behind >= 0, behind, resolve(last, prev_before, -1))
    return ahead, behind
