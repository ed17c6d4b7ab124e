"""Slow, literal, per-vehicle references of the benchmark drivers: Nash, Stackelberg, IDM + MOBIL.

Written from docs/baselines.md (and the documented rules of docs/model.md) with plain Python loops
over runs, vehicles and trials and scalar `math`, as an independent check of the compiled policies.
Nothing is taken from the package but the configuration and the observation the simulator hands a
policy (positions, speeds, lanes, leaders and gaps, the run's style error); `ReferencePolicy` wraps
these functions into a policy, so that the engine's own world can be run with them and the whole run
compared with the engine's.

Each function works on one run: lists (or 1-d arrays) of that run's vehicles. A trial grid is a list
of (k, speed), speed = v + k * trial_step, in the order of the tie rule: by |k|, the slower first at
equal distance (docs/baselines.md, "Tie rule"), so the first strictly better trial wins.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cegt.config import Config
from cegt.policies.base import Decision, DecisionKind, Observation

GAIN_TOL = 1e-9  # docs/baselines.md: a Nash player switches only for a gain above this
CONTACT_GAP = 1e-3  # docs/baselines.md: IDM evaluates a gap s <= 0 at 1 mm


@dataclass(frozen=True)
class Run:
    """One run of an Observation as Python lists (index i is vehicle i)."""

    x: list[float]
    v: list[float]
    lane: list[int]
    target_lane: list[int]
    desired_lane: list[int]
    leader: list[int]
    follower: list[int]
    gap: list[float]
    v_leader: list[float]
    style: float


def run_of(obs: Observation, b: int) -> Run:
    return Run(*(getattr(obs, name)[b].tolist() for name in (
        "x", "v", "lane", "target_lane", "desired_lane", "leader", "follower", "gap",
        "v_leader")), style=float(obs.style[b]))


# ---------------------------------------------------------------- the payoff of the game drivers


def grid(v: float, config: Config) -> list[tuple[int, float, bool]]:
    """(k, trial speed, feasible) of CEGT's mutation grid around v (eq. 23-24), tie-rule order."""
    ev, dyn = config.evolution, config.dynamics
    k_max = int(round(ev.trial_range / ev.trial_step))
    ks = sorted(range(-k_max, k_max + 1), key=lambda k: (abs(k), k))
    return [(k, v + k * ev.trial_step, dyn.v_min <= v + k * ev.trial_step <= dyn.v_max)
            for k in ks]


def selfish_payoff(config: Config, gap: float, v_ahead: float, s: float, v_avg: float,
                   w_s: float = 1.0, w_e: float = 1.0) -> float:
    """w_s R_safety + w_e R_efficiency + P_collision of a player choosing speed s.

    R_safety (eq. 11) at the predicted gap d = gap + (v_ahead - s) h, 0 without a leader (gap
    inf); R_efficiency (eq. 12) = base * s / v_avg, ratio 1 when v_avg <= 0; the collision
    penalty, unweighted, when d + length < d_safe (eq. 32).
    """
    r = config.rewards
    d = gap + (v_ahead - s) * r.safety_horizon
    safety = r.safety_base / max(d, 1.0) if math.isfinite(d) else 0.0
    efficiency = r.efficiency_base * (s / v_avg if v_avg > 0 else 1.0)
    collision = r.collision_penalty if d + config.vehicles.length < config.collision.d_safe \
        else 0.0
    return w_s * safety + w_e * efficiency + collision


def best_trial(trials, payoffs: list[float]) -> int:
    """Index of the first strictly best feasible trial (0 if none is feasible); `payoffs[k]` is
    the payoff of trials[k]."""
    best, best_u = 0, -math.inf
    for k, (_, _, ok) in enumerate(trials):
        if ok and payoffs[k] > best_u:
            best, best_u = k, payoffs[k]
    return best


# ---------------------------------------------------------------- Nash


@dataclass(frozen=True)
class NashRun:
    speed: list[float]
    converged: bool
    iterations: int
    max_gain: float


def nash_run(run: Run, config: Config) -> NashRun:
    """Iterated simultaneous best response from "everyone keeps the current speed".

    u_i(s) = payoff at the gap predicted from the leader's chosen speed, against the mean of all
    chosen speeds with the own trial in place. A player switches to its best trial only if that
    gains more than GAIN_TOL over its current choice; a round in which no one switches ends the
    search (converged); after nash.max_iterations rounds the last iterate is returned and
    max_gain is the largest gain a single player could still get there.
    """
    n = len(run.v)
    grids = [grid(run.v[i], config) for i in range(n)]
    choice = [0] * n

    def respond(choice):
        profile = [grids[i][choice[i]][1] for i in range(n)]
        new, gains = [], []
        for i in range(n):
            others = 0.0
            for j in range(n):
                if j != i:
                    others += profile[j]
            ahead = profile[run.leader[i]] if run.leader[i] >= 0 else 0.0

            u = [selfish_payoff(config, run.gap[i], ahead, s, (others + s) / n)
                 for _, s, _ in grids[i]]
            best = best_trial(grids[i], u)
            now = u[choice[i]] if grids[i][choice[i]][2] else -math.inf
            top = u[best] if grids[i][best][2] else -math.inf
            gain = top - now
            gains.append(gain)
            new.append(best if gain > GAIN_TOL else choice[i])
        return new, max(gains)

    converged, iterations, max_gain = False, 0, math.inf
    for _ in range(config.nash.max_iterations):
        new, max_gain = respond(choice)
        iterations += 1
        if new == choice:
            converged = True
            break
        choice = new
    if not converged:
        max_gain = respond(choice)[1]
    return NashRun([grids[i][choice[i]][1] for i in range(n)], converged, iterations,
                   max(max_gain, 0.0))


# ---------------------------------------------------------------- Stackelberg


def assumed_safety_weight(style_error: float) -> float:
    """The follower's safety weight the leader assumes: max(0, 1 + e) (efficiency weight 1)."""
    return max(0.0, 1.0 + style_error)


@dataclass(frozen=True)
class StackelbergRun:
    speed: list[float]
    leads: list[bool]  # the vehicle leads a pair (decision kind `leader`), else `follower`
    predicted: list[float | None]  # its follower's predicted reaction to the leader's choice


def stackelberg_run(run: Run, config: Config) -> StackelbergRun:
    """Every pair (i, follower f) solved as a leader facing an optimal follower; the rest respond.

    For each leader trial a the follower's reaction c*(a) maximises its assumed-style payoff: its
    gap predicted from a (or, if it follows another vehicle, from that one's current speed),
    against the mean speed with a and c in place and everyone else at the current speed. The
    leader plays the first a maximising its own payoff at (a, c*(a)), its own leader at the current
    speed. A vehicle leading no pair best-responds (true style) to its leader's planned speed
    (the Stackelberg choice if that leads a pair, else its current speed), against the mean of the
    planned speeds with its own trial in place.
    """
    n = len(run.v)
    w_s = assumed_safety_weight(run.style)
    grids = [grid(run.v[i], config) for i in range(n)]
    planned, predicted = list(run.v), [None] * n
    leads = [run.follower[i] >= 0 for i in range(n)]
    for i in range(n):
        f = run.follower[i]
        if f < 0:
            continue
        rest = 0.0
        for j in range(n):
            if j not in (i, f):
                rest += run.v[j]
        reaction = []
        for _, a, _ in grids[i]:
            seen = a if run.leader[f] == i else run.v_leader[f]
            c = best_trial(grids[f], [selfish_payoff(config, run.gap[f], seen, c, (rest + a + c) / n,
                                                     w_s, 1.0) for _, c, _ in grids[f]])
            reaction.append(grids[f][c][1])
        ahead = run.v_leader[i] if run.leader[i] >= 0 else 0.0
        best = best_trial(grids[i], [
            selfish_payoff(config, run.gap[i], ahead, a, (rest + a + reaction[k]) / n)
            for k, (_, a, _) in enumerate(grids[i])])
        planned[i], predicted[i] = grids[i][best][1], reaction[best]
    speed = list(planned)
    for i in range(n):
        if leads[i]:
            continue
        others = 0.0
        for j in range(n):
            if j != i:
                others += planned[j]
        ahead = planned[run.leader[i]] if run.leader[i] >= 0 else 0.0
        best = best_trial(grids[i], [selfish_payoff(config, run.gap[i], ahead, s, (others + s) / n)
                                     for _, s, _ in grids[i]])
        speed[i] = grids[i][best][1]
    return StackelbergRun(speed, leads, predicted)


# ---------------------------------------------------------------- IDM + MOBIL


def idm_acceleration(v: float, gap: float, v_leader: float, config: Config) -> float:
    """a = a_max [1 - (v/v0)^delta - (s*/s)^2], s* = s0 + max(0, v T + v dv / (2 sqrt(a b))).

    Treiber, Hennecke and Helbing (2000) with s1 = 0; dv = v - v_leader; no interaction term on a
    free road (gap inf); a gap s <= 0 is evaluated at CONTACT_GAP.
    """
    p = config.idm
    free = 1.0 - (max(v, 0.0) / p.desired_speed) ** p.delta
    if not math.isfinite(gap):
        return p.max_acceleration * free
    s = max(gap, CONTACT_GAP)
    dv = v - v_leader
    s_star = p.min_gap + max(0.0, v * p.time_headway
                             + v * dv / (2.0 * math.sqrt(p.max_acceleration
                                                         * p.comfortable_braking)))
    return p.max_acceleration * (free - (s_star / s) ** 2)


def road_position(x: float, config: Config) -> float:
    """x on the road: x mod L on a ring (x is an odometer there), x itself on an open road."""
    if not config.road.periodic:
        return x
    s = x % config.road.length
    return 0.0 if s >= config.road.length else s


def centre_distance(x_behind: float, x_ahead: float, config: Config) -> float:
    """Distance forward from x_behind to x_ahead; on a ring along the direction of travel."""
    d = road_position(x_ahead, config) - road_position(x_behind, config)
    return d + config.road.length if (config.road.periodic and d < 0) else d


def lane_neighbours(run: Run, i: int, lane: int, config: Config) -> tuple[int, int]:
    """(ahead, behind) of vehicle i's position among the vehicles occupying `lane`, -1 for none.

    A vehicle occupies its lane and, while changing, its target lane. One at exactly i's position
    counts as ahead. Interpretation: among equal positions, vehicles in their own lane come before
    those changing into it, then by index (the nearest ahead is the first, the nearest behind the
    last). On a ring the lane is a cycle: with nothing ahead, the rear-most vehicle is ahead.
    """
    n = len(run.x)
    me = road_position(run.x[i], config)
    keys = []
    for j in range(n):
        if j != i and lane in (run.lane[j], run.target_lane[j]):
            keys.append((road_position(run.x[j], config), run.lane[j] != lane, j))
    ahead = [k for k in keys if k[0] >= me]
    behind = [k for k in keys if k[0] < me]
    if config.road.periodic:
        ahead = ahead or keys
        behind = behind or keys
    return (min(ahead)[2] if ahead else -1), (max(behind)[2] if behind else -1)


def mobil_run(run: Run, config: Config, a_now: list[float]) -> list[bool]:
    """MOBIL (Kesting, Treiber and Helbing 2007) for every vehicle that intends a lane change.

    A vehicle whose desired lane differs from its lane and that is not changing yet considers the
    adjacent lane toward the desired one. It changes if the safety criterion a~_n >= -b_safe and
    the incentive a~_c - a_c + p (a~_n - a_n + a~_o - a_o) + a_bias > a_th hold; c is itself
    behind its new leader, n the new follower behind it (only if it would be nearer than n's
    present leader; else unchanged), o its old follower (if it follows it) behind its old leader.
    """
    mb, length = config.mobil, config.vehicles.length
    n = len(run.x)
    change = [False] * n
    for i in range(n):
        if run.desired_lane[i] == run.lane[i] or run.target_lane[i] != run.lane[i]:
            continue
        to = run.lane[i] + (1 if run.desired_lane[i] > run.lane[i] else -1)
        ahead, behind = lane_neighbours(run, i, to, config)
        gap_c = (centre_distance(run.x[i], run.x[ahead], config) - length if ahead >= 0
                 else math.inf)
        a_c_new = idm_acceleration(run.v[i], gap_c, run.v[ahead] if ahead >= 0 else 0.0, config)
        a_n = a_n_new = 0.0
        if behind >= 0:
            a_n = a_n_new = a_now[behind]
            gap_n = centre_distance(run.x[behind], run.x[i], config) - length
            if gap_n < run.gap[behind]:
                a_n_new = idm_acceleration(run.v[behind], gap_n, run.v[i], config)
        a_o = a_o_new = 0.0
        o, lead = run.follower[i], run.leader[i]
        if o >= 0 and run.leader[o] == i:
            a_o = a_now[o]
            gap_o = (centre_distance(run.x[o], run.x[lead], config) - length
                     if lead >= 0 and lead != o else math.inf)
            a_o_new = idm_acceleration(run.v[o], gap_o, run.v_leader[i], config)
        incentive = a_c_new - a_now[i] + mb.politeness * (a_n_new - a_n + a_o_new - a_o) + mb.bias
        change[i] = incentive > mb.threshold and a_n_new >= -mb.safe_braking
    return change


def idm_run(run: Run, config: Config) -> tuple[list[float], list[bool]]:
    """(target speeds v + a dt, MOBIL's lane-change starts) of one run."""
    a = [idm_acceleration(run.v[i], run.gap[i], run.v_leader[i], config)
         for i in range(len(run.v))]
    return [run.v[i] + a[i] * config.dynamics.dt for i in range(len(run.v))], \
        mobil_run(run, config, a)


# ---------------------------------------------------------------- as a policy


@dataclass(frozen=True)
class ReferencePolicy:
    """Nash, Stackelberg or IDM from the functions above, one run and one vehicle at a time."""

    config: Config
    name: str

    def decide(self, obs: Observation, draws=None) -> Decision:
        b, n = obs.shape
        runs = [run_of(obs, r) for r in range(b)]
        zeros, nan = np.zeros((b, n)), np.full((b, n), np.nan)
        if self.name == "nash":
            solved = [nash_run(run, self.config) for run in runs]
            return Decision(
                target_speed=np.array([s.speed for s in solved]).reshape(b, n),
                kind=np.full((b, n), DecisionKind.BEST_RESPONSE, np.int8), a_causal=zeros,
                p_imitation=nan, diagnostics={
                    "nash_converged": np.array([float(s.converged) for s in solved]),
                    "nash_iterations": np.array([float(s.iterations) for s in solved]),
                    "nash_max_gain": np.array([s.max_gain for s in solved])})
        if self.name == "stackelberg":
            solved = [stackelberg_run(run, self.config) for run in runs]
            leads = np.array([s.leads for s in solved]).reshape(b, n)
            return Decision(
                target_speed=np.array([s.speed for s in solved]).reshape(b, n),
                kind=np.where(leads, DecisionKind.LEADER, DecisionKind.FOLLOWER).astype(np.int8),
                a_causal=zeros, p_imitation=nan, diagnostics={
                    "stackelberg_assumed_safety_weight": np.array(
                        [assumed_safety_weight(run.style) for run in runs])})
        if self.name == "idm":
            solved = [idm_run(run, self.config) for run in runs]
            return Decision(
                target_speed=np.array([s for s, _ in solved]).reshape(b, n),
                kind=np.full((b, n), DecisionKind.IDM, np.int8), a_causal=zeros, p_imitation=nan,
                lane_change=np.array([c for _, c in solved], dtype=bool).reshape(b, n))
        raise ValueError(f"reference covers nash, stackelberg and idm, not {self.name!r}")
