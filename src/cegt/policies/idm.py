"""IDM + MOBIL: the Intelligent Driver Model for speeds and MOBIL for lane changes (SPEC.md 5).

A reference driver that is not in the paper. Longitudinal control is the Intelligent Driver Model
(Treiber, Hennecke and Helbing 2000, Phys. Rev. E 62, 1805; the form with s1 = 0 and the max(0, .)
of Treiber and Kesting, "Traffic Flow Dynamics", 2013, ch. 11); lane changes of the vehicles that
intend one (`desired_lane != lane`) follow MOBIL (Kesting, Treiber and Helbing 2007, Transp. Res.
Rec. 1999, 86-94): the safety criterion and the incentive criterion with politeness p, the
lane-changer's intention entering as a bias a_bias toward its desired lane. Parameters are
`config.idm` and `config.mobil` (docs/baselines.md). Every function is a pure array function;
shapes broadcast.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import IDM as IDMParams
from ..config import Config, Mobil
from ..random import Draws
from ..road import gather, lane_neighbours, period_of, spacing
from .base import Decision, DecisionKind, Observation, register

CONTACT_GAP = 1e-3  # m: gaps s <= 0 (contact) are evaluated at this gap, a finite maximal braking


def power(x: np.ndarray, exponent: float) -> np.ndarray:
    """x ** exponent; an integral exponent (IDM's delta = 4) by repeated squaring, IEEE products
    that are the same on every machine (numpy's power is SVML's or libm's by instruction set)."""
    k = float(exponent)
    if not (k.is_integer() and 0 <= k <= 64):
        return np.asarray(x) ** exponent
    result, base, k = np.ones_like(np.asarray(x, dtype=float)), np.asarray(x, dtype=float), int(k)
    while k:
        if k & 1:
            result = result * base
        base = base * base
        k >>= 1
    return result


def desired_gap(v: np.ndarray, dv: np.ndarray, p: IDMParams) -> np.ndarray:
    """s*(v, dv) = s0 + max(0, v T + v dv / (2 sqrt(a b))) in m (Treiber 2000 with s1 = 0).

    dv = v - v_leader is the approach rate (m/s); the max keeps s* >= s0 when the leader pulls away
    fast (Treiber and Kesting 2013, ch. 11).
    """
    return p.min_gap + np.maximum(0.0, v * p.time_headway + v * dv / (
        2.0 * np.sqrt(p.max_acceleration * p.comfortable_braking)))


def acceleration(v: np.ndarray, gap: np.ndarray, v_leader: np.ndarray, p: IDMParams) -> np.ndarray:
    """a = a_max [1 - (v / v0)^delta - (s*(v, v - v_l) / s)^2] in m/s^2 (Treiber 2000).

    `gap` is the bumper-to-bumper gap s (inf for a free road: the interaction term vanishes);
    s <= 0 (contact) is evaluated at CONTACT_GAP, a large finite braking that the simulator clips
    to a_min, instead of the NaN or sign flip the formula gives there.
    """
    free = 1.0 - power(np.maximum(v, 0.0) / p.desired_speed, p.delta)
    led = np.isfinite(gap)
    s = np.where(led, np.maximum(gap, CONTACT_GAP), 1.0)
    s_star = desired_gap(v, v - np.where(led, v_leader, v), p)
    interaction = np.where(led, (s_star / s) ** 2, 0.0)
    return p.max_acceleration * (free - interaction)


def equilibrium_gap(v: np.ndarray, p: IDMParams) -> np.ndarray:
    """Steady-state gap s_e(v) = s*(v, 0) / sqrt(1 - (v / v0)^delta) in m, for 0 <= v < v0.

    Setting a = 0 with dv = 0 in the IDM equation; s_e -> s0 + v T far below v0.
    """
    return desired_gap(v, np.zeros_like(v), p) / np.sqrt(1.0 - power(v / p.desired_speed, p.delta))


def mobil_incentive(a_c: np.ndarray, a_c_new: np.ndarray, a_n: np.ndarray, a_n_new: np.ndarray,
                    a_o: np.ndarray, a_o_new: np.ndarray, p: Mobil) -> np.ndarray:
    """Incentive (m/s^2) a~_c - a_c + p (a~_n - a_n + a~_o - a_o) + a_bias (Kesting 2007).

    c is the changer, n the new follower (in the target lane) and o the old follower; a tilde marks
    an acceleration after the change. The bias a_bias is added because the change is toward the
    changer's desired lane (the bias of Kesting 2007's asymmetric rules, used as Treiber and Kesting
    2013, ch. 14, use it for strategic lane changes). A missing neighbour contributes 0 (pass
    a = a~ = 0 for it).
    """
    return a_c_new - a_c + p.politeness * (a_n_new - a_n + a_o_new - a_o) + p.bias


def mobil_decision(incentive: np.ndarray, a_n_new: np.ndarray, p: Mobil) -> np.ndarray:
    """Change if incentive > a_th (incentive criterion) and a~_n >= -b_safe (safety criterion)."""
    return (incentive > p.threshold) & (a_n_new >= -p.safe_braking)


@dataclass(frozen=True)
class MobilTerms:
    """The accelerations MOBIL weighs for every vehicle (0 where the neighbour does not exist)."""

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
    the target lane come from `road.lane_neighbours`; the old ones are `obs.leader`/`obs.follower`
    (a non-changing vehicle occupies one lane).
    """
    p, idm, length = config.mobil, config.idm, config.vehicles.length
    b, n = obs.shape
    me = np.broadcast_to(np.arange(n), (b, n))
    candidate = (obs.desired_lane != obs.lane) & ~obs.changing
    target = np.where(candidate, obs.lane + np.sign(obs.desired_lane - obs.lane), obs.lane)
    period = period_of(config.road)  # on a ring, gaps are measured along it (road.spacing)
    ahead, behind = lane_neighbours(obs.x, obs.lane, obs.target_lane, target, obs.x, me, period)

    def gap(x_behind, x_ahead):
        return spacing(x_behind, x_ahead, period) - length

    # The changer behind its new leader.
    gap_c = np.where(ahead >= 0, gap(obs.x, gather(obs.x, ahead, 0.0)), np.inf)
    a_c_new = acceleration(obs.v, gap_c, gather(obs.v, ahead, 0.0), idm)

    # The new follower behind the changer, if the changer would be nearer than its present leader.
    has_n = behind >= 0
    a_n = np.where(has_n, gather(a_now, behind, 0.0), 0.0)
    gap_n = np.where(has_n, gap(gather(obs.x, behind, 0.0), obs.x), np.inf)
    nearer = has_n & (gap_n < gather(obs.gap, behind, np.inf))
    a_n_new = np.where(nearer, acceleration(gather(obs.v, behind, 0.0), gap_n, obs.v, idm), a_n)

    # The old follower, who then follows the changer's old leader (or a free road).
    o = obs.follower
    has_o = (o >= 0) & (gather(obs.leader, o, -1) == me)
    a_o = np.where(has_o, gather(a_now, o, 0.0), 0.0)
    lead = obs.leader
    # (On a ring the old leader can be the old follower itself; it then has the lane to itself.)
    gap_o = np.where((lead >= 0) & (lead != o),
                     gap(gather(obs.x, o, 0.0), gather(obs.x, lead, 0.0)), np.inf)
    a_o_new = np.where(has_o, acceleration(gather(obs.v, o, 0.0), gap_o, obs.v_leader, idm), 0.0)

    incentive = mobil_incentive(a_now, a_c_new, a_n, a_n_new, a_o, a_o_new, p)
    change = candidate & mobil_decision(incentive, a_n_new, p)
    return MobilTerms(candidate=candidate, a_c=a_now, a_c_new=a_c_new, a_n=a_n, a_n_new=a_n_new,
                      a_o=a_o, a_o_new=a_o_new, new_leader=ahead, new_follower=behind,
                      incentive=incentive, change=change)


@register("idm")
@dataclass(frozen=True)
class IDMMobil:
    config: Config
    name: str = "idm"

    def decide(self, obs: Observation, draws: Draws) -> Decision:
        a = acceleration(obs.v, obs.gap, obs.v_leader, self.config.idm)
        change = mobil(obs, self.config, a).change
        return Decision(target_speed=obs.v + a * self.config.dynamics.dt,
                        kind=np.full(obs.shape, DecisionKind.IDM, dtype=np.int8),
                        a_causal=np.zeros(obs.shape), p_imitation=np.full(obs.shape, np.nan),
                        lane_change=change)
