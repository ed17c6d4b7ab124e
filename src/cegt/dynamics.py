"""Kinematics (eq. 1-2), collision detection (eq. 32) and collision handling (Algorithm 2).

All functions take and return arrays shaped (runs, vehicles); collision pairs are flat arrays of
(run, follower, leader) found by sorting positions once, never by testing every pair. Eq. 1 and 2
are each one function of single values, whose compiled one-value form (`position_at`,
`speed_at`) the compiled step inlines and whose array form the numpy step calls
(rewards.py says how).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .jit import elementwise, jit
from .road import spacing, wrap


def integrate_position(x, v, dt):
    """x(t+1) = x(t) + v(t) dt (eq. 1): positions move with the speeds of the previous step.
    Arrays or single values (branch-free: the one form of both)."""
    return x + v * dt


def _clip_py(value, low, high):
    """One value into [low, high]: the larger of it and low, then the smaller of that and high."""
    value = value if value > low else low
    return value if value < high else high


def _speed_py(v, target, dt, a_min, a_max, v_min, v_max):
    """v(t+1) = v(t) + a dt (eq. 2) with a = clip((target - v) / dt, a_min, a_max), v(t+1) in
    [v_min, v_max]."""
    a = clip_at((target - v) / dt, a_min, a_max)
    return clip_at(v + a * dt, v_min, v_max)


clip_at = jit(_clip_py, _nrt=False, inline="always")
position_at = jit(integrate_position, _nrt=False, inline="always")
speed_at = jit(_speed_py, _nrt=False, inline="always")
_speed = elementwise(_speed_py, ["float64(" + ", ".join(["float64"] * 7) + ")"])


def integrate_speed(v: np.ndarray, target: np.ndarray, dt: float, a_min: float, a_max: float,
                    v_min: float, v_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 2 (`_speed_py`) of every vehicle: (v(t+1), the acceleration actually applied)."""
    v_next = _speed(v, target, dt, a_min, a_max, v_min, v_max)
    return v_next, (v_next - v) / dt


def prevent_pass_through(x: np.ndarray, leader: np.ndarray, min_spacing: float,
                         period: float | None = None,
                         x_before: np.ndarray | None = None) -> np.ndarray:
    """Hold each follower's centre at least `min_spacing` behind its leader's of the last step.

    A safety net for coarse time steps: a point-mass model could otherwise jump a follower
    through its leader in one step. Chains are resolved front to back by repeating the pass.
    On a ring (`period`, m; x unwrapped) the leader's position is taken in the follower's lap:
    `x_before`, the positions at which the leaders were found, give each leader's lap offset.
    """
    has = leader >= 0
    if not has.any():
        return x
    lap = 0.0
    if period is not None:
        ahead = np.take_along_axis(x_before, np.maximum(leader, 0), axis=1)
        lap = np.where(has, ahead - x_before - spacing(x_before, ahead, period), 0.0)
    for _ in range(x.shape[1]):
        cap = np.take_along_axis(x, np.maximum(leader, 0), axis=1) - min_spacing
        if period is not None:
            cap = cap - lap
        over = has & (x > cap)
        if not over.any():
            break
        x = np.where(over, cap, x)
    return x


@dataclass(frozen=True)
class Pairs:
    """Vehicle pairs in contact at one step: run row, follower (smaller x) and leader indices."""

    run: np.ndarray
    follower: np.ndarray
    leader: np.ndarray

    def keys(self, n_vehicles: int) -> np.ndarray:
        """One integer per pair (run row and the two vehicles, order-free), in pair order."""
        lo = np.minimum(self.follower, self.leader)
        hi = np.maximum(self.follower, self.leader)
        return (self.run.astype(np.int64) * n_vehicles + lo) * n_vehicles + hi

    def per_vehicle(self, shape: tuple[int, int]) -> np.ndarray:
        """How many pairs each vehicle belongs to, shaped (runs, vehicles)."""
        count = np.zeros(shape, dtype=np.int64)
        np.add.at(count, (self.run, self.follower), 1)
        np.add.at(count, (self.run, self.leader), 1)
        return count

    def per_run(self, n_runs: int) -> np.ndarray:
        return np.bincount(self.run, minlength=n_runs)


def contact_distance(d_safe: float, length: float, reading: str) -> float:
    """The centre distance below which two vehicles are in contact (eq. 31-32).

    The paper writes |x_i - x_j| < d_safe (eq. 32) and calls d_i,i+1 "the distance between
    vehicle i and vehicle i+1" (eq. 29); read as the distance between centres (`collision.distance
    = "centre"`, the default) the threshold is d_safe, read as the bumper gap (`"gap"`) it is
    d_safe + the vehicle length. Every contact test (detection, trial scoring) compares centre
    distances with this value.
    """
    return d_safe + length if reading == "gap" else d_safe


def consecutive_only(pairs: Pairs, leader: np.ndarray, follower: np.ndarray) -> Pairs:
    """The pairs of a vehicle and the one directly ahead of it (its leader, or it is the leader's
    follower): C_i,i+1 of eq. 15, d_i,i+1 of eq. 29 and Algorithm 2 (`collision.pairs =
    "consecutive"`). A pair further apart in the queue (possible when d_safe exceeds a vehicle
    length plus a gap) does not collide under this reading."""
    if pairs.run.size == 0:
        return pairs
    keep = ((leader[pairs.run, pairs.follower] == pairs.leader)
            | (follower[pairs.run, pairs.leader] == pairs.follower)
            | (leader[pairs.run, pairs.leader] == pairs.follower)
            | (follower[pairs.run, pairs.follower] == pairs.leader))
    return Pairs(pairs.run[keep], pairs.follower[keep], pairs.leader[keep])


def detect_collisions(x: np.ndarray, y: np.ndarray, d_safe: float,
                      lateral_threshold: float, period: float | None = None) -> Pairs:
    """Pairs with |x_i - x_j| < d_safe and |y_i - y_j| < lateral_threshold (eq. 31-32).

    Sorting by x once, the pairs within d_safe are those at offset k = 1, 2, ... in sorted order,
    until no pair at some offset is close enough (then none further is). On a ring (`period`, m)
    |x_i - x_j| is the distance along the ring and the sorted order is a cycle.
    """
    if period is not None:
        return _detect_on_ring(x, y, d_safe, lateral_threshold, period)
    b, n = x.shape
    order = np.argsort(x, axis=1, kind="stable")
    xs = np.take_along_axis(x, order, axis=1)
    ys = np.take_along_axis(y, order, axis=1)
    found = []
    for k in range(1, n):
        dx = xs[:, k:] - xs[:, :-k]
        close = dx < d_safe
        if not close.any():
            break
        hit = close & (np.abs(ys[:, k:] - ys[:, :-k]) < lateral_threshold)
        rows, cols = np.nonzero(hit)
        found.append((rows, order[rows, cols], order[rows, cols + k]))
    return _as_pairs(found)


def _as_pairs(found: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> Pairs:
    """The (runs, followers, leaders) found pass by pass, as one Pairs in pass order."""
    if not found:
        empty = np.zeros(0, dtype=np.int64)
        return Pairs(empty, empty, empty)
    run, follower, leader = (np.concatenate(part) for part in zip(*found, strict=True))
    return Pairs(run, follower, leader)


def _detect_on_ring(x, y, d_safe, lateral_threshold, period) -> Pairs:
    """detect_collisions on a ring: offsets k walk forward around the cycle of road positions.

    The follower of a pair is the vehicle from which the other is less than d_safe ahead; with
    period >= 2 d_safe (config.validate) a pair is found from one side only.
    """
    b, n = x.shape
    s = wrap(x, period)
    order = np.argsort(s, axis=1, kind="stable")
    xs = np.take_along_axis(s, order, axis=1)
    ys = np.take_along_axis(y, order, axis=1)
    cols = np.arange(n)
    found = []
    for k in range(1, n):
        ahead = (cols + k) % n
        dx = xs[:, ahead] - xs + np.where(cols + k >= n, period, 0.0)
        close = dx < d_safe
        if not close.any():
            break
        hit = close & (np.abs(ys[:, ahead] - ys) < lateral_threshold)
        rows, at = np.nonzero(hit)
        found.append((rows, order[rows, at], order[rows, ahead[at]]))
    return _as_pairs(found)


def new_events(pairs: Pairs, previous_keys: np.ndarray, n_vehicles: int) -> tuple[Pairs, np.ndarray]:
    """The pairs that were not in contact at the previous step (one event per entry into contact),
    and the sorted keys of this step's pairs (the next step's `previous_keys`)."""
    keys = pairs.keys(n_vehicles)
    fresh = ~np.isin(keys, previous_keys)
    return Pairs(pairs.run[fresh], pairs.follower[fresh], pairs.leader[fresh]), np.sort(keys)


def _slowdown_py(v_f, v_l, factor):
    """Algorithm 2's handling of a colliding pair: the follower's new speed min(v_f, v_l) *
    factor; the leader's is `_slowdown_py(v_l, v_l, factor)` = v_l * factor."""
    return (v_f if v_f < v_l else v_l) * factor


slowdown_at = jit(_slowdown_py, _nrt=False, inline="always")
_slowdown = elementwise(_slowdown_py, ["float64(float64, float64, float64)"])


def collision_slowdown(v: np.ndarray, pairs: Pairs, factor: float) -> np.ndarray:
    """Algorithm 2's handling (`_slowdown_py`) of every pair in contact. A vehicle in several
    pairs takes the lowest of the speeds its pairs give it.
    """
    if pairs.run.size == 0:
        return v
    out = v.copy()
    v_f = v[pairs.run, pairs.follower]
    v_l = v[pairs.run, pairs.leader]
    np.minimum.at(out, (pairs.run, pairs.follower), _slowdown(v_f, v_l, factor))
    np.minimum.at(out, (pairs.run, pairs.leader), _slowdown(v_l, v_l, factor))
    return out
