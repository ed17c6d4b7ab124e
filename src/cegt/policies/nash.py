"""Nash: every vehicle of a run is a player of a one-shot speed game, solved for a pure equilibrium.

The benchmark of docs/baselines.md, after the non-cooperative driving games of Hang et al. (2020, IEEE TVT
69(12)). A player's strategies are CEGT's mutation grid: its own speed v + (-range .. +range) in
`evolution.trial_step` increments, trials outside [v_min, v_max] excluded (eq. 23-24). Its payoff is
selfish: R_safety at the gap predicted from its leader's *chosen* speed (eq. 11), R_efficiency
against the mean of everyone's chosen speeds (eq. 12) and the collision penalty if the predicted gap
means contact; no cooperation and no causal term (they are constant in the player's own choice
anyway). A pure-strategy equilibrium is sought by iterated best response: all players respond
simultaneously to the others' current choices, starting from "keep the current speed", until no one
changes or `nash.max_iterations` rounds have been computed.

A player keeps its current choice unless another trial is better by more than `GAIN_TOL`, so a
round in which no one changes certifies the profile as an equilibrium on the grid (no unilateral
deviation gains more than `GAIN_TOL`). Runs that do not converge keep the last iterate, and say so
in the diagnostics (`nash_converged` = 0, `nash_max_gain` > 0).

The search runs compiled: `decide_run` decides one run from the arrays the compiled step holds at
decision time, allocation-free (scratch from `scratch`, constants by name in `NashConstants`), for
the vehicles of a mask (a mixed run's Nash vehicles); `Nash.decide` and `solve` loop over a batch's
runs through it (`_decide_batch`), so the game is written once. The payoff of a trial is
`_payoff`, the one place the game drivers' selfish payoff is composed, from the step reward's
one-value terms (`rewards.safety_at`, `efficiency_at`, `contact_at`). It performs numpy's
operations in numpy's order (the run's speed sum as numpy's pairwise summation,
`kernels._pairwise_sum`; argmax's first maximum), so results are those of the former vectorised
solver bit for bit. There is no numpy twin.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .. import kernels
from ..config import Config
from ..dynamics import contact_distance
from ..random import Draws
from ..rewards import contact_at, efficiency_at, look_ahead, predicted_gap_at, safety_at
from .base import Decision, DecisionKind, Observation, register, trial_offsets

GAIN_TOL = 1e-9  # reward units: a deviation must gain more than this to count as an improvement


class PayoffConstants(NamedTuple):
    """The constants of `_payoff` (config.rewards, .collision, .vehicles), by name."""

    horizon: float  # s, the look-ahead (rewards.look_ahead)
    safety_base: float  # rewards.safety_base
    efficiency_base: float  # rewards.efficiency_base
    penalty: float  # rewards.collision_penalty
    d_safe: float  # m, the contact distance (dynamics.contact_distance)
    length: float  # m, vehicles.length


def payoff_constants(config: Config) -> PayoffConstants:
    """The constants of `_payoff`: the look-ahead and the contact distance follow their reading
    switches (rewards.look_ahead, dynamics.contact_distance), as the trial scoring does."""
    r, length = config.rewards, float(config.vehicles.length)
    reach = contact_distance(config.collision.d_safe, length, config.collision.distance)
    return PayoffConstants(float(look_ahead(config)), float(r.safety_base),
                           float(r.efficiency_base), float(r.collision_penalty), float(reach),
                           length)


def _payoff_py(gap, v_ahead, s, v_avg, w_s, w_e, c):
    """w_s R_safety + w_e R_efficiency + P_collision of a player at speed s (eq. 11-12, Alg. 2).

    `gap` is today's bumper gap to the leader (inf for none), `v_ahead` the leader's speed assumed
    over the look-ahead, `v_avg` the run's mean speed with s in place. The terms are those of the
    step reward (`rewards.safety_at`, `efficiency_at`, `contact_at`) at the predicted gap d = gap
    + (v_ahead - s) h; the collision penalty, a fact and not a preference, is not weighted. The
    weights are a driving style (Hang et al. 2020); a player's true style is (1, 1), the step
    reward (rewards.trial_score) without its cooperation and causal terms, which are constant in
    the player's own choice.
    """
    d = predicted_gap_at(gap, v_ahead, s, c.horizon)
    collision = c.penalty if contact_at(d, c.d_safe, c.length) else 0.0
    return (w_s * safety_at(d, c.safety_base) + w_e * efficiency_at(s, v_avg, c.efficiency_base)
            + collision)


_payoff = kernels._jit(_payoff_py, _nrt=False, inline="always")


def _argmax_py(u, size):
    """numpy's argmax of u[:size]: the first maximum, or the first NaN (Nash's and Stackelberg's
    deciders). Branch-free (selects), as the winner's position is unpredictable."""
    best = 0
    top = u[0]
    for k in range(1, size):
        x = u[k]
        take = x > top or (x != x and top == top)
        best = k if take else best
        top = x if take else top
    return best


_argmax = kernels._jit(_argmax_py, _nrt=False, inline="always")


def trial_grid(obs: Observation, config: Config) -> tuple[np.ndarray, np.ndarray]:
    """Trial speeds (B, N, K) around each vehicle's own speed and whether each is feasible.

    The grid is CEGT's mutation grid (eq. 23), ordered by distance from the current speed, so
    index 0 is "keep the current speed" and argmax's first maximum is the trial closest to v.
    """
    ev, dyn = config.evolution, config.dynamics
    trials = obs.v[..., None] + trial_offsets(ev.trial_range, ev.trial_step)
    feasible = (trials >= dyn.v_min) & (trials <= dyn.v_max)
    return trials, feasible


def _fill_grid_py(v, offsets, v_min, v_max, trials, feasible):
    """One run's trial grid (eq. 23-24) in place: trials[i, k] = v[i] + offsets[k] and whether it
    lies in [v_min, v_max] (`trial_grid`)."""
    for i in range(v.size):
        for k in range(offsets.size):
            t = v[i] + offsets[k]
            trials[i, k] = t
            feasible[i, k] = t >= v_min and t <= v_max


_fill_grid = kernels._jit(_fill_grid_py, _nrt=False)


def _responses_py(trials, feasible, choice, profile, leader, gap, n, c, u, new, stack, values):
    """One round of simultaneous best responses in one run: every player's best trial against
    `profile` (others' choices), switching (into `new`) only for a gain > GAIN_TOL; returns the
    largest gain (NaN-propagating, as numpy's max) and whether anyone switched.

    u_i(s) = R_safety(d_i + (s_leader(i) - s) h) + R_eff(s / mean(s_-i, s)) + P_c, the mean as
    ((sum of the profile - s_i) + s) / n with numpy's pairwise sum; -inf for infeasible trials.
    """
    total = kernels._pairwise_sum(profile, 0, profile.size, stack, values)
    size = trials.shape[1]
    most = -np.inf
    moved = False
    for i in range(profile.size):
        ahead = profile[leader[i]] if leader[i] >= 0 else 0.0
        others = total - profile[i]
        g = gap[i]
        for k in range(size):
            t = trials[i, k]
            score = _payoff(g, ahead, t, (others + t) / n, 1.0, 1.0, c)
            u[k] = score if feasible[i, k] else -np.inf
        best = _argmax(u, size)
        gain = u[best] - u[choice[i]]
        new[i] = best if gain > GAIN_TOL else choice[i]
        moved = moved or new[i] != choice[i]
        if gain > most or gain != gain:
            most = gain
    return most, moved


_responses = kernels._jit(_responses_py, _nrt=False)


class NashConstants(NamedTuple):
    """What `decide_run` needs of the configuration, by name (`constants`)."""

    payoff: PayoffConstants  # the payoff's (`_payoff`)
    offsets: np.ndarray  # (K,) the trial offsets (policies.base.trial_offsets), offsets[0] = 0
    v_min: float  # m/s, dynamics.v_min: trials below are infeasible (eq. 24)
    v_max: float  # m/s, dynamics.v_max
    max_iterations: int  # nash.max_iterations, the best-response budget


def constants(config: Config) -> NashConstants:
    """The constants of `decide_run` under `config`."""
    ev, dyn = config.evolution, config.dynamics
    return NashConstants(payoff_constants(config),
                         np.ascontiguousarray(trial_offsets(ev.trial_range, ev.trial_step)),
                         float(dyn.v_min), float(dyn.v_max), int(config.nash.max_iterations))


def _scratch_py(n, size):
    """The working arrays of `decide_run` for runs of n vehicles and `size` trials: make them once
    (per batch, or per block of steps) and hand them to every call."""
    stack, values = kernels.pairwise_scratch()
    return (np.empty((n, size)), np.empty((n, size), dtype=np.bool_), np.empty(n),
            np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64), np.empty(size), stack,
            values)


scratch = kernels._jit(_scratch_py)

BEST_RESPONSE = int(DecisionKind.BEST_RESPONSE)
DIAGNOSTICS = ("nash_converged", "nash_iterations", "nash_max_gain")  # the rows of `diag`


def _decide_run_py(v, s, lane, target_lane, leader, follower, gap, gap_behind, cooperation, style,
                   drives, k, work, target_speed, kind, diag):
    """The Nash decision of ONE run, compiled and allocation-free (the per-run decider).

    Inputs, (n,) arrays of the run at decision time (x(t+1), v(t), as `Observation`): v speeds
    (m/s), s road positions (m), lane, target_lane, leader, follower (-1 for none), gap,
    gap_behind (m, inf for none), cooperation (the step's R_cooperation draws), style (the run's
    Stackelberg style error, a float); drives: bool (n,), the vehicles this driver decides; k:
    `NashConstants`; work: `scratch(n, K)`. Only v, leader, gap and drives are read (the others
    are there so that every built-in game driver has one signature).

    Every vehicle of the run is a player (driven or not: a Nash driver assumes the others play
    the same game, as when the whole run is Nash); the game is solved by iterated simultaneous
    best response from "keep the current speed" (`solve`). Writes, for the driven vehicles
    only, target_speed[i] (m/s) and kind[i] = DecisionKind.BEST_RESPONSE, and, when any vehicle
    is driven, diag[:3] = (converged 0/1, rounds computed, largest unilateral gain left >= 0);
    with no vehicle driven nothing is computed or written. work[3] then holds each player's
    trial index (into `v[i] + k.offsets`).
    """
    trials, feasible, profile, mine, new, u, stack, values = work
    n = v.size
    wanted = False
    for i in range(n):
        wanted = wanted or drives[i]
    if not wanted:
        return
    c = k.payoff
    nf = float(n)
    _fill_grid(v, k.offsets, k.v_min, k.v_max, trials, feasible)
    for i in range(n):
        mine[i] = 0  # index 0 of the grid is offset 0: keep the current speed
    done, rounds, most = False, 0, np.inf
    for _ in range(k.max_iterations):
        for i in range(n):
            profile[i] = trials[i, mine[i]]
        most, moved = _responses(trials, feasible, mine, profile, leader, gap, nf, c, u, new,
                                 stack, values)
        rounds += 1
        if not moved:
            done = True
            break
        for i in range(n):
            mine[i] = new[i]
    if not done:
        # The last iterate was never checked: what a deviation would still gain there.
        for i in range(n):
            profile[i] = trials[i, mine[i]]
        most, _ = _responses(trials, feasible, mine, profile, leader, gap, nf, c, u, new, stack,
                             values)
    for i in range(n):
        if drives[i]:
            target_speed[i] = trials[i, mine[i]]
            kind[i] = BEST_RESPONSE
    diag[0] = 1.0 if done else 0.0
    diag[1] = float(rounds)
    diag[2] = most if (most >= 0.0 or most != most) else 0.0


decide_run = kernels._jit(_decide_run_py, _nrt=False)


def _decide_batch_py(v, s, lane, target_lane, leader, follower, gap, gap_behind, cooperation,
                     style, drives, k, target_speed, kind, diag, choice):
    """`decide_run` for every run of a batch ((B, n) arrays, style (B,)), into the outputs:
    diag (B, 3), choice (B, n) the trial index of each player."""
    b_runs, n = v.shape
    work = scratch(n, k.offsets.size)
    for b in range(b_runs):
        decide_run(v[b], s[b], lane[b], target_lane[b], leader[b], follower[b], gap[b],
                   gap_behind[b], cooperation[b], style[b], drives[b], k, work, target_speed[b],
                   kind[b], diag[b])
        for i in range(n):
            choice[b, i] = work[3][i]


_decide_batch = kernels._jit(_decide_batch_py)


def batch_arrays(obs: Observation) -> tuple:
    """The Observation's arrays in the order and types the compiled deciders take them (v, s,
    lane, target_lane, leader, follower, gap, gap_behind, cooperation, style); s is x (a
    position along the road; the game drivers do not read it)."""
    f64, i64 = np.float64, np.int64
    return tuple(np.ascontiguousarray(a, dtype=t) for a, t in (
        (obs.v, f64), (obs.x, f64), (obs.lane, i64), (obs.target_lane, i64), (obs.leader, i64),
        (obs.follower, i64), (obs.gap, f64), (obs.gap_behind, f64), (obs.cooperation, f64),
        (np.broadcast_to(obs.style, obs.shape[:1]), f64)))


@dataclass(frozen=True)
class Equilibrium:
    """The profile found (trial index and speed per vehicle) and how the search went, per run."""

    choice: np.ndarray  # (B, N) index into the trial grid
    speed: np.ndarray  # (B, N) m/s
    converged: np.ndarray  # (B,) bool: the profile is an equilibrium on the grid
    iterations: np.ndarray  # (B,) best-response rounds computed (the certifying round included)
    max_gain: np.ndarray  # (B,) largest unilateral gain left at the returned profile


def solve(obs: Observation, config: Config,
          drives: np.ndarray | None = None) -> Equilibrium:
    """Iterated simultaneous best response from "keep the current speed" (docs/baselines.md).

    Round k computes every player's best response to profile s_k. If no one changes, s_k is an
    equilibrium and the run has converged after k rounds; otherwise s_{k+1} is the responses.
    Each run stops when it has converged, or after `nash.max_iterations` rounds, when it keeps
    the last iterate s_{max+1}, and `max_gain` is what a deviation would still gain there.
    `drives` (bool (B, N), default all): the vehicles whose speeds are wanted (`decide_run`);
    the others' speeds are NaN, and so is everything of a run with none.
    """
    b, n = obs.shape
    drives = np.ones((b, n), dtype=bool) if drives is None else np.ascontiguousarray(drives, bool)
    choice = np.zeros((b, n), dtype=np.int64)
    speed = np.full((b, n), np.nan)
    kind = np.zeros((b, n), dtype=np.int8)
    diag = np.full((b, 3), np.nan)
    _decide_batch(*batch_arrays(obs), drives, constants(config), speed, kind, diag, choice)
    return Equilibrium(choice=choice, speed=speed, converged=diag[:, 0] == 1.0,
                       iterations=diag[:, 1].astype(np.int64), max_gain=diag[:, 2])


@register("nash")
@dataclass(frozen=True)
class Nash:
    config: Config
    name: str = "nash"

    def decide(self, obs: Observation, draws: Draws) -> Decision:
        b, n = obs.shape
        speed, kind = np.empty((b, n)), np.empty((b, n), dtype=np.int8)
        diag, choice = np.empty((b, 3)), np.empty((b, n), dtype=np.int64)
        _decide_batch(*batch_arrays(obs), np.ones((b, n), dtype=bool), constants(self.config),
                      speed, kind, diag, choice)
        return Decision(target_speed=speed, kind=kind, a_causal=np.zeros(obs.shape),
                        p_imitation=np.full(obs.shape, np.nan),
                        diagnostics=dict(zip(DIAGNOSTICS, diag.T.copy(), strict=True)))
