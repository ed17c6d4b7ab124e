"""Nash: every vehicle of a run is a player of a one-shot speed game, solved for a pure equilibrium.

The benchmark of SPEC.md 5, after the non-cooperative driving games of Hang et al. (2020, IEEE TVT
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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..random import Draws
from ..rewards import speed_ratio, trial_terms
from ..road import gather
from .base import Decision, DecisionKind, Observation, register, trial_offsets

GAIN_TOL = 1e-9  # reward units: a deviation must gain more than this to count as an improvement


def trial_grid(obs: Observation, config: Config) -> tuple[np.ndarray, np.ndarray]:
    """Trial speeds (B, N, K) around each vehicle's own speed and whether each is feasible.

    The grid is CEGT's mutation grid (eq. 23), ordered by distance from the current speed, so
    index 0 is "keep the current speed" and argmax's first maximum is the trial closest to v.
    """
    ev, dyn = config.evolution, config.dynamics
    trials = obs.v[..., None] + trial_offsets(ev.trial_range, ev.trial_step)
    feasible = (trials >= dyn.v_min) & (trials <= dyn.v_max)
    return trials, feasible


def selfish_payoff(config: Config, gap: np.ndarray, v_leader: np.ndarray, v_self: np.ndarray,
                   v_avg: np.ndarray, w_safety=1.0, w_efficiency=1.0) -> np.ndarray:
    """w_s R_safety + w_e R_efficiency + P_collision at the predicted gap (eq. 11-12, Alg. 2).

    `gap` is today's bumper gap to the leader (inf for none), `v_leader` the leader's speed assumed
    over the look-ahead, `v_self` the player's trial speed and `v_avg` the run's mean speed with
    that trial in place. The weights are a driving style (Hang et al. 2020); a player's true style
    is (1, 1), which is the step reward without its cooperation and causal terms. Shapes broadcast.
    """
    terms = trial_terms(config, gap, v_leader, v_self, speed_ratio(v_self, v_avg))
    return w_safety * terms["safety"] + w_efficiency * terms["efficiency"] + terms["collision"]


def payoffs(obs: Observation, config: Config, trials: np.ndarray, feasible: np.ndarray,
            profile: np.ndarray) -> np.ndarray:
    """Payoff (B, N, K) of every player's every trial, the others playing `profile` (B, N) m/s.

    u_i(s_i, s_-i) = R_safety(d_i + (s_leader(i) - s_i) h) + R_eff(s_i / mean(s_-i, s_i)) + P_c;
    -inf for infeasible trials.
    """
    n = obs.shape[1]
    v_lead = gather(profile, obs.leader, fill=0.0)
    v_avg = (profile.sum(axis=1)[:, None, None] - profile[..., None] + trials) / n
    u = selfish_payoff(config, obs.gap[..., None], v_lead[..., None], trials, v_avg)
    return np.where(feasible, u, -np.inf)


def best_response_step(u: np.ndarray, choice: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(new choice (B, N), gain (B, N)): switch to the best trial only if it gains > GAIN_TOL."""
    best = np.argmax(u, axis=-1)
    u_best = np.take_along_axis(u, best[..., None], -1)[..., 0]
    u_now = np.take_along_axis(u, choice[..., None], -1)[..., 0]
    gain = u_best - u_now
    return np.where(gain > GAIN_TOL, best, choice), gain


@dataclass(frozen=True)
class Equilibrium:
    """The profile found (trial index and speed per vehicle) and how the search went, per run."""

    choice: np.ndarray  # (B, N) index into the trial grid
    speed: np.ndarray  # (B, N) m/s
    converged: np.ndarray  # (B,) bool: the profile is an equilibrium on the grid
    iterations: np.ndarray  # (B,) best-response rounds computed (the certifying round included)
    max_gain: np.ndarray  # (B,) largest unilateral gain left at the returned profile


def solve(obs: Observation, config: Config) -> Equilibrium:
    """Iterated simultaneous best response from "keep the current speed" (SPEC.md 5).

    Round k computes every player's best response to profile s_k. If no one changes, s_k is an
    equilibrium and the run has converged after k rounds; otherwise s_{k+1} is the responses. A run
    that has converged is frozen; the loop ends when all have, or after `nash.max_iterations`
    rounds, when the unconverged runs keep the last iterate s_{max+1}.
    """
    trials, feasible = trial_grid(obs, config)
    b, n, _ = trials.shape
    choice = np.zeros((b, n), dtype=np.int64)  # index 0 of the grid is offset 0: keep the speed
    converged = np.zeros(b, dtype=bool)
    iterations = np.zeros(b, dtype=np.int64)
    max_gain = np.full(b, np.inf)
    for _ in range(config.nash.max_iterations):
        profile = np.take_along_axis(trials, choice[..., None], -1)[..., 0]
        new, gain = best_response_step(payoffs(obs, config, trials, feasible, profile), choice)
        active = ~converged
        iterations += active
        settled = active & ~(new != choice).any(axis=1)
        max_gain = np.where(active, gain.max(axis=1), max_gain)
        converged |= settled
        choice = np.where(converged[:, None], choice, new)
        if converged.all():
            break
    if not converged.all():
        # The last iterate was never checked: measure what a deviation would still gain there.
        profile = np.take_along_axis(trials, choice[..., None], -1)[..., 0]
        _, gain = best_response_step(payoffs(obs, config, trials, feasible, profile), choice)
        max_gain = np.where(converged, max_gain, gain.max(axis=1))
    speed = np.take_along_axis(trials, choice[..., None], -1)[..., 0]
    return Equilibrium(choice=choice, speed=speed, converged=converged, iterations=iterations,
                       max_gain=np.maximum(max_gain, 0.0))


@register("nash")
@dataclass(frozen=True)
class Nash:
    config: Config
    name: str = "nash"

    def decide(self, obs: Observation, draws: Draws) -> Decision:
        eq = solve(obs, self.config)
        return Decision(
            target_speed=eq.speed,
            kind=np.full(obs.shape, DecisionKind.BEST_RESPONSE, dtype=np.int8),
            a_causal=np.zeros(obs.shape), p_imitation=np.full(obs.shape, np.nan),
            diagnostics={"nash_converged": eq.converged.astype(float),
                         "nash_iterations": eq.iterations.astype(float),
                         "nash_max_gain": eq.max_gain})
