"""IDM + MOBIL: the Intelligent Driver Model for speeds and MOBIL for lane changes (docs/baselines.md).

A reference driver that is not in the paper. Longitudinal control is the Intelligent Driver Model
(Treiber, Hennecke and Helbing 2000, Phys. Rev. E 62, 1805; the form with s1 = 0 and the max(0, .)
of Treiber and Kesting, "Traffic Flow Dynamics", 2013, ch. 11); lane changes of the vehicles that
intend one (`desired_lane != lane`) follow MOBIL (Kesting, Treiber and Helbing 2007, Transp. Res.
Rec. 1999, 86-94): the safety criterion and the incentive criterion with politeness p, the
lane-changer's intention entering as a bias a_bias toward its desired lane. Parameters are
`config.idm` and `config.mobil` (docs/baselines.md).

Each equation is one compiled scalar function (`_power`, `_desired_gap`, `_acceleration`,
`_mobil_incentive`, `_mobil_decision`, through `kernels._jit`); `_decide` and `_mobil` loop over
runs and vehicles inside compiled code. They perform numpy's operations in numpy's order, so the
results are those of the former vectorised policy bit for bit. The public array functions
(`acceleration`, `desired_gap`, `power`, `mobil_incentive`, ...) apply the same compiled
functions element by element, for analysis and tests; there is no numpy twin.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .. import kernels
from ..config import IDM as IDMParams
from ..config import Config, Mobil
from ..random import Draws
from ..road import wrap
from .base import Decision, DecisionKind, Observation, register

CONTACT_GAP = 1e-3  # m: gaps s <= 0 (contact) are evaluated at this gap, a finite maximal braking


class IDMConstants(NamedTuple):
    """The constants of `_acceleration` (config.idm), by name."""

    desired_speed: float  # m/s, v0
    delta: float  # acceleration exponent
    delta_int: int  # delta as an integer in [0, 64] (repeated squaring), else -1 (pow)
    time_headway: float  # s, T
    min_gap: float  # m, s0
    max_acceleration: float  # m/s^2, a
    root: float  # m/s^2, 2 sqrt(a b), b the comfortable braking


class MobilConstants(NamedTuple):
    """The constants of `_mobil_incentive` and `_mobil_decision` (config.mobil), by name."""

    politeness: float  # p
    threshold: float  # m/s^2, a_th
    safe_braking: float  # m/s^2, b_safe
    bias: float  # m/s^2, a_bias


def _integral(exponent: float) -> int:
    k = float(exponent)
    return int(k) if k.is_integer() and 0 <= k <= 64 else -1


def idm_constants(p: IDMParams) -> IDMConstants:
    return IDMConstants(float(p.desired_speed), float(p.delta), _integral(p.delta),
                        float(p.time_headway), float(p.min_gap), float(p.max_acceleration),
                        float(2.0 * np.sqrt(p.max_acceleration * p.comfortable_braking)))


def mobil_constants(p: Mobil) -> MobilConstants:
    return MobilConstants(float(p.politeness), float(p.threshold), float(p.safe_braking),
                          float(p.bias))


def _maximum_py(a, b):
    """numpy's maximum of two floats: a NaN in either gives NaN."""
    return a if (a >= b or a != a) else b


_maximum = kernels._jit(_maximum_py, _nrt=False)


def _power_py(x, k, exponent):
    """x ** exponent; an integral exponent k >= 0 (IDM's delta = 4) by repeated squaring, IEEE
    products that are the same on every machine; k = -1: the C library's pow."""
    if k < 0:
        return x ** exponent
    result, base = 1.0, x
    while k:
        if k & 1:
            result = result * base
        base = base * base
        k >>= 1
    return result


_power = kernels._jit(_power_py, _nrt=False)


def _desired_gap_py(v, dv, c):
    """s*(v, dv) = s0 + max(0, v T + v dv / (2 sqrt(a b))) in m (Treiber 2000 with s1 = 0).

    dv = v - v_leader is the approach rate (m/s); the max keeps s* >= s0 when the leader pulls away
    fast (Treiber and Kesting 2013, ch. 11).
    """
    return c.min_gap + _maximum(0.0, v * c.time_headway + v * dv / c.root)


_desired_gap = kernels._jit(_desired_gap_py, _nrt=False)


def _acceleration_py(v, gap, v_leader, c):
    """a = a_max [1 - (v / v0)^delta - (s*(v, v - v_l) / s)^2] in m/s^2 (Treiber 2000).

    `gap` is the bumper-to-bumper gap s (inf for a free road: the interaction term vanishes);
    s <= 0 (contact) is evaluated at CONTACT_GAP, a large finite braking that the simulator clips
    to a_min, instead of the NaN or sign flip the formula gives there.
    """
    free = 1.0 - _power(_maximum(v, 0.0) / c.desired_speed, c.delta_int, c.delta)
    if not np.isfinite(gap):
        return c.max_acceleration * (free - 0.0)
    q = _desired_gap(v, v - v_leader, c) / _maximum(gap, CONTACT_GAP)
    return c.max_acceleration * (free - q * q)


_acceleration = kernels._jit(_acceleration_py, _nrt=False)


def _mobil_incentive_py(a_c, a_c_new, a_n, a_n_new, a_o, a_o_new, c):
    """Incentive (m/s^2) a~_c - a_c + p (a~_n - a_n + a~_o - a_o) + a_bias (Kesting 2007).

    c is the changer, n the new follower (in the target lane) and o the old follower; a tilde marks
    an acceleration after the change. The bias a_bias is added because the change is toward the
    changer's desired lane (the bias of Kesting 2007's asymmetric rules, used as Treiber and Kesting
    2013, ch. 14, use it for strategic lane changes). A missing neighbour contributes 0 (pass
    a = a~ = 0 for it).
    """
    return a_c_new - a_c + c.politeness * (a_n_new - a_n + a_o_new - a_o) + c.bias


_mobil_incentive = kernels._jit(_mobil_incentive_py, _nrt=False)


def _mobil_decision_py(incentive, a_n_new, c):
    """Change if incentive > a_th (incentive criterion) and a~_n >= -b_safe (safety criterion)."""
    return incentive > c.threshold and a_n_new >= -c.safe_braking


_mobil_decision = kernels._jit(_mobil_decision_py, _nrt=False)


# ---------------------------------------------------------------- array forms, for analysis


def _elementwise(function, otype, *args):
    """`function` of scalars applied to broadcast arrays. The compiled code may evaluate a branch
    it then discards (a free road's interaction term at s = inf), which raises the floating-point
    invalid flag that numpy would report; the results are unaffected."""
    with np.errstate(invalid="ignore"):
        return np.vectorize(function, otypes=[otype])(*args)


def power(x: np.ndarray, exponent: float) -> np.ndarray:
    """x ** exponent element by element (`_power`)."""
    return _elementwise(lambda y: _power(float(y), _integral(exponent), float(exponent)), float, x)


def desired_gap(v: np.ndarray, dv: np.ndarray, p: IDMParams) -> np.ndarray:
    """s*(v, dv) in m element by element (`_desired_gap`); shapes broadcast."""
    c = idm_constants(p)
    return _elementwise(lambda a, b: _desired_gap(float(a), float(b), c), float, v, dv)


def acceleration(v: np.ndarray, gap: np.ndarray, v_leader: np.ndarray, p: IDMParams) -> np.ndarray:
    """IDM acceleration in m/s^2 element by element (`_acceleration`); shapes broadcast."""
    c = idm_constants(p)
    return _elementwise(lambda a, g, b: _acceleration(float(a), float(g), float(b), c), float,
                        v, gap, v_leader)


def equilibrium_gap(v: np.ndarray, p: IDMParams) -> np.ndarray:
    """Steady-state gap s_e(v) = s*(v, 0) / sqrt(1 - (v / v0)^delta) in m, for 0 <= v < v0.

    Setting a = 0 with dv = 0 in the IDM equation; s_e -> s0 + v T far below v0.
    """
    return desired_gap(v, np.zeros_like(v), p) / np.sqrt(1.0 - power(v / p.desired_speed, p.delta))


def mobil_incentive(a_c, a_c_new, a_n, a_n_new, a_o, a_o_new, p: Mobil) -> np.ndarray:
    """`_mobil_incentive` element by element; shapes broadcast."""
    c = mobil_constants(p)
    return _elementwise(lambda *a: _mobil_incentive(*map(float, a), c), float, a_c, a_c_new, a_n,
                        a_n_new, a_o, a_o_new)


def mobil_decision(incentive, a_n_new, p: Mobil) -> np.ndarray:
    """`_mobil_decision` element by element; shapes broadcast."""
    c = mobil_constants(p)
    return _elementwise(lambda i, a: _mobil_decision(float(i), float(a), c), bool, incentive,
                        a_n_new)


# ---------------------------------------------------------------- MOBIL over a run


def _spacing_py(x_behind, x_ahead, period):
    """road.spacing of road positions (wrapped on a ring; period inf on an open road)."""
    d = x_ahead - x_behind
    return d + period if (d < 0 and period < np.inf) else d


_spacing = kernels._jit(_spacing_py, _nrt=False)


def _lower_bound_py(e_lane, e_x, order, lo, hi, lane, x):
    """The first sorted position p in [lo, hi) whose entry's (lane, x) is >= (lane, x); hi if none.

    `order` lists the entries sorted by (lane, x) (kernels._entries)."""
    while lo < hi:
        mid = (lo + hi) // 2
        e = order[mid]
        if e_lane[e] < lane or (e_lane[e] == lane and e_x[e] < x):
            lo = mid + 1
        else:
            hi = mid
    return lo


_lower_bound = kernels._jit(_lower_bound_py, _nrt=False)


def _segment_py(e_lane, e_x, order, count, lane):
    """[start, stop) of `lane`'s entries among the first `count` entries sorted by (lane, x)."""
    start = _lower_bound(e_lane, e_x, order, 0, count, lane, -np.inf)
    return start, _lower_bound(e_lane, e_x, order, start, count, lane + 1, -np.inf)


_segment = kernels._jit(_segment_py, _nrt=False)


def _tied_py(p, step, start, stop, to, lane, e_veh, e_x, order):
    """Among the sorted entries tied in x with the one at p (from p on in direction `step`, within
    [start, stop)), the vehicle first (step 1) or last (step -1) in position order: position j for
    a vehicle of lane `to`, N + j for one changing into it (road.lane_neighbours' order)."""
    n = lane.size
    x_tie = e_x[order[p]]
    best, best_pos = -1, 0
    while p >= start and p < stop and e_x[order[p]] == x_tie:
        j = e_veh[order[p]]
        pos = j if lane[j] == to else n + j
        if best < 0 or (pos < best_pos if step > 0 else pos > best_pos):
            best, best_pos = j, pos
        p += step
    return best


_tied = kernels._jit(_tied_py, _nrt=False)


def _lane_neighbours_py(i, to, x, lane, period, e_veh, e_lane, e_x, order, count):
    """(ahead, behind) of vehicle i's position x[i] in lane `to` (road.lane_neighbours).

    The entries of lane `to` are its vehicles (position j) and those changing into it (position
    N + j). Ahead is the entry at or ahead of x[i] first in (x, position) order; behind the one
    strictly behind it last in that order. On a ring (period < inf) the lane's first entry is
    ahead if none is, its last behind. Vehicle i itself, which is not changing, is not in `to`.
    The entries come sorted by (lane, x) (`order` of the first `count`, kernels._entries: the
    step's one sort), so this is three binary searches, O(log N), plus a scan of exact ties in x.
    """
    start, stop = _segment(e_lane, e_x, order, count, to)
    at = _lower_bound(e_lane, e_x, order, start, stop, to, x[i])
    ahead = _tied(at, 1, start, stop, to, lane, e_veh, e_x, order) if at < stop else -1
    behind = _tied(at - 1, -1, start, stop, to, lane, e_veh, e_x, order) if at > start else -1
    if period < np.inf and start < stop:
        ahead = _tied(start, 1, start, stop, to, lane, e_veh, e_x, order) if ahead < 0 else ahead
        behind = _tied(stop - 1, -1, start, stop, to, lane, e_veh, e_x, order) if behind < 0 \
            else behind
    return ahead, behind


_lane_neighbours = kernels._jit(_lane_neighbours_py, _nrt=False)


def _mobil_terms_py(i, x, v, lane, desired, leader, follower, gap, a_now, period, length, c, m,
                    e_veh, e_lane, e_x, order, count):
    """MOBIL for candidate i of one run: (new leader, new follower, a~_c, a_n, a~_n, a_o, a~_o,
    incentive, change).

    `x` holds road positions (wrapped on a ring; period inf on an open road), `a_now` every
    vehicle's IDM acceleration now; the leader's speed seen by i is v[leader[i]] (obs.v_leader).
    The target lane is the adjacent lane toward the desired one. `e_veh`, `e_lane`, `e_x`,
    `order`, `count`: the run's occupied entries sorted by (lane, x) (kernels._entries).
    """
    to = lane[i] + (1 if desired[i] > lane[i] else -1)
    ahead, behind = _lane_neighbours(i, to, x, lane, period, e_veh, e_lane, e_x, order, count)
    # The changer behind its new leader.
    if ahead >= 0:
        a_c_new = _acceleration(v[i], _spacing(x[i], x[ahead], period) - length, v[ahead], c)
    else:
        a_c_new = _acceleration(v[i], np.inf, 0.0, c)
    # The new follower behind the changer, if the changer would be nearer than its leader.
    a_n = a_n_new = 0.0
    if behind >= 0:
        a_n = a_n_new = a_now[behind]
        gap_n = _spacing(x[behind], x[i], period) - length
        if gap_n < gap[behind]:
            a_n_new = _acceleration(v[behind], gap_n, v[i], c)
    # The old follower, who then follows the changer's old leader (or a free road). (On a ring
    # the old leader can be the old follower itself; it then has the lane to itself.)
    a_o = a_o_new = 0.0
    o, up = follower[i], leader[i]
    if o >= 0 and leader[o] == i:
        a_o = a_now[o]
        gap_o = _spacing(x[o], x[up], period) - length if (up >= 0 and up != o) else np.inf
        a_o_new = _acceleration(v[o], gap_o, v[up] if up >= 0 else 0.0, c)
    incentive = _mobil_incentive(a_now[i], a_c_new, a_n, a_n_new, a_o, a_o_new, m)
    return (ahead, behind, a_c_new, a_n, a_n_new, a_o, a_o_new, incentive,
            _mobil_decision(incentive, a_n_new, m))


_mobil_terms = kernels._jit(_mobil_terms_py, _nrt=False)


def _mobil_py(x, v, lane, target, desired, leader, follower, gap, a_now, period, length, c, m,
              by_x, starts, e_veh, e_lane, e_x, order, candidate, new_leader, new_follower,
              a_c_new, a_n, a_n_new, a_o, a_o_new, incentive, change):
    """MOBIL's terms and decision for every vehicle of every run (see `mobil`), into the outputs.

    Vehicles that are not candidates get 0 and -1. `by_x` (B, N): each run's vehicles in stable
    x order; a run with a candidate sorts its entries by (lane, x) once into the scratch `starts`
    (highest lane + 2), `e_veh`, `e_lane`, `e_x`, `order` (2N), as the step's neighbours do.
    """
    b_runs, n = x.shape
    for b in range(b_runs):
        count = -1  # the run's entries are sorted at its first candidate
        for i in range(n):
            wants = desired[b, i] != lane[b, i] and target[b, i] == lane[b, i]
            candidate[b, i] = wants
            if wants:
                if count < 0:
                    count = kernels._entries(by_x[b], x[b], lane[b], target[b], starts, e_veh,
                                             e_lane, e_x, order)
                (new_leader[b, i], new_follower[b, i], a_c_new[b, i], a_n[b, i], a_n_new[b, i],
                 a_o[b, i], a_o_new[b, i], incentive[b, i], change[b, i]) = _mobil_terms(
                    i, x[b], v[b], lane[b], desired[b], leader[b], follower[b], gap[b], a_now[b],
                    period, length, c, m, e_veh, e_lane, e_x, order, count)
            else:
                new_leader[b, i], new_follower[b, i] = -1, -1
                a_c_new[b, i] = a_n[b, i] = a_n_new[b, i] = a_o[b, i] = a_o_new[b, i] = 0.0
                incentive[b, i] = 0.0
                change[b, i] = False


_mobil = kernels._jit(_mobil_py, _nrt=False)


@dataclass(frozen=True)
class MobilTerms:
    """The accelerations MOBIL weighs for every vehicle (0 where the neighbour does not exist,
    and for vehicles that are not candidates)."""

    candidate: np.ndarray  # bool: intends a change toward desired_lane and is not changing yet
    a_c: np.ndarray
    a_c_new: np.ndarray
    a_n: np.ndarray
    a_n_new: np.ndarray
    a_o: np.ndarray
    a_o_new: np.ndarray
    new_leader: np.ndarray  # vehicle index, -1 for none
    new_follower: np.ndarray
    incentive: np.ndarray
    change: np.ndarray  # bool: start the change now


def mobil(obs: Observation, config: Config, a_now: np.ndarray) -> MobilTerms:
    """MOBIL's criteria for every vehicle that wants a lane toward its desired lane.

    `a_now` (B, N) is every vehicle's IDM acceleration in the current situation. The neighbours in
    the target lane are those of `road.lane_neighbours` (`_lane_neighbours`, a binary search in
    each run's entries sorted by (lane, x), sorted once per call); the old ones are
    `obs.leader`/`obs.follower` (a non-changing vehicle occupies one lane), and the old leader's
    speed is obs.v_leader = obs.v[obs.leader] (0 for none), as the simulator observes it.
    """
    b, n = obs.shape
    period = float(config.road.length) if config.road.periodic else np.inf
    x = wrap(obs.x, period) if config.road.periodic else obs.x
    floats = [np.empty((b, n)) for _ in range(6)]
    ints = [np.empty((b, n), dtype=np.int64) for _ in range(2)]
    flags = [np.empty((b, n), dtype=bool) for _ in range(2)]
    a_now = np.ascontiguousarray(a_now, dtype=np.float64)
    x = np.ascontiguousarray(x, dtype=np.float64)
    lanes = [np.ascontiguousarray(a, dtype=np.int64) for a in (obs.lane, obs.target_lane)]
    top = max(int(lanes[0].max()), int(lanes[1].max())) if x.size else 0
    by_x = np.argsort(x, axis=1, kind="stable")
    scratch = (np.empty(top + 2, dtype=np.int64), np.empty(2 * n, dtype=np.int64),
               np.empty(2 * n, dtype=np.int64), np.empty(2 * n), np.empty(2 * n, dtype=np.int64))
    _mobil(x, np.ascontiguousarray(obs.v, dtype=np.float64), *lanes,
           *(np.ascontiguousarray(a, dtype=np.int64) for a in (
               obs.desired_lane, obs.leader, obs.follower)),
           np.ascontiguousarray(obs.gap, dtype=np.float64), a_now,
           period, float(config.vehicles.length), idm_constants(config.idm),
           mobil_constants(config.mobil), by_x, *scratch, flags[0], *ints, *floats, flags[1])
    a_c_new, a_n, a_n_new, a_o, a_o_new, incentive = floats
    return MobilTerms(candidate=flags[0], a_c=a_now, a_c_new=a_c_new, a_n=a_n, a_n_new=a_n_new,
                      a_o=a_o, a_o_new=a_o_new, new_leader=ints[0], new_follower=ints[1],
                      incentive=incentive, change=flags[1])


def _target_py(v, a, dt):
    """The target speed v + a dt (m/s) that asks eq. 2 for the IDM acceleration a."""
    return v + a * dt


target_at = kernels._jit(_target_py, _nrt=False, inline="always")


def _accelerations_py(v, gap, v_leader, dt, c, a, target):
    """Every vehicle's IDM acceleration a and its target speed (`target_at`), all runs."""
    b_runs, n = v.shape
    for b in range(b_runs):
        for i in range(n):
            a[b, i] = _acceleration(v[b, i], gap[b, i], v_leader[b, i], c)
            target[b, i] = target_at(v[b, i], a[b, i], dt)


_accelerations = kernels._jit(_accelerations_py, _nrt=False)


@register("idm")
@dataclass(frozen=True)
class IDMMobil:
    config: Config
    name: str = "idm"

    def decide(self, obs: Observation, draws: Draws) -> Decision:
        v = np.ascontiguousarray(obs.v, dtype=np.float64)
        a, target = np.empty(obs.shape), np.empty(obs.shape)
        _accelerations(v, np.ascontiguousarray(obs.gap, dtype=np.float64),
                       np.ascontiguousarray(obs.v_leader, dtype=np.float64),
                       float(self.config.dynamics.dt), idm_constants(self.config.idm), a, target)
        change = mobil(obs, self.config, a).change
        return Decision(target_speed=target,
                        kind=np.full(obs.shape, DecisionKind.IDM, dtype=np.int8),
                        a_causal=np.zeros(obs.shape), p_imitation=np.full(obs.shape, np.nan),
                        lane_change=change)
