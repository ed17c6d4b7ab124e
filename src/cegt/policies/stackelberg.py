"""Stackelberg: leader-follower speed games along each lane, with a mispredicted follower style.

The benchmark of docs/baselines.md, after the Stackelberg driving games of Hang et al. (2020, IEEE TVT
69(12)), where a driver's cost weights safety against efficiency according to its driving style and
the leader optimises against the follower's optimal reaction predicted with an *assumed* style.

Every vehicle i that has a follower f (`obs.follower`) leads the pair (i, f). Both play the trial
grid of CEGT's mutation (eq. 23-24). The leader's payoff is the selfish step reward
(`nash.selfish_payoff`, true style (1, 1)): R_safety at the gap predicted from its own leader's
*current* speed (all pairs are solved at once, so the vehicle ahead is taken as given), R_efficiency
against the run's mean speed with the pair's two choices in place and everyone else at the current
speed, and the collision penalty. The follower's reaction to each leader trial is predicted with the
assumed style (w_s, w_e) = (max(0, 1 + e), 1), e = `obs.style` the run's relative error of the
predicted safety weight (stackelberg.style_error * N(0, 1)). The leader then plays

    a* = argmax_a U_leader(a, c*(a)),   c*(a) = argmax_c U_follower^assumed(a, c),

on the (runs, pairs, leader trial, follower trial) payoff tensor. A vehicle without a follower
(the rear-most of its lane) plays follower: its true-style best response to its leader's
Stackelberg choice.

Everything runs compiled (`_solve`, through `kernels._jit`), looping over runs, pairs and trials,
with the payoff `nash._payoff`. It performs numpy's operations in numpy's order, so results are
those of the former vectorised solver (a (runs, pairs, K, K) tensor in chunks of runs) bit for bit;
there is no numpy twin and no tensor: a pair's follower table is evaluated one leader trial at a
time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import kernels
from ..config import Config
from ..random import Draws
from .base import Decision, DecisionKind, Observation, register, trial_offsets
from .nash import _argmax, _fill_grid, _payoff, payoff_constants, trial_grid

__all__ = ["PairGame", "Stackelberg", "assumed_style", "lattice", "solve_pairs", "trial_grid"]


def assumed_style(style_error: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(w_safety, w_efficiency) the leader assumes for followers: (max(0, 1 + e), 1) per run.

    The true style is (1, 1). Only the ratio of the two weights matters to an argmax with a
    collision penalty that is not a matter of style, so the error is put on the safety weight, as
    a relative error; the clip keeps a large negative draw from predicting a follower that seeks
    small gaps (P(1 + e < 0) = 4e-4 at the default sd 0.3).
    """
    return np.maximum(0.0, 1.0 + style_error), np.ones_like(style_error)


@dataclass(frozen=True)
class PairGame:
    """The solved pair games: leader choices, predicted follower reactions, and the targets."""

    leader_speed: np.ndarray  # (B, N) m/s, Stackelberg choice of each pair leader (else v)
    predicted_follower: np.ndarray  # (B, N) m/s, its follower's predicted reaction to it (else NaN)
    has_pair: np.ndarray  # (B, N) bool: the vehicle has a follower
    u_leader: np.ndarray  # (B, N, K) leader payoff of each trial a against the reaction c*(a)
    reaction: np.ndarray  # (B, N, K) index of the follower trial c*(a) predicted for each a
    target: np.ndarray  # (B, N) m/s: pair leaders' choices, the rear-most vehicles' responses


def lattice(config: Config) -> tuple[np.ndarray, np.ndarray, int]:
    """(shifts (L,), k (K,), k_max) of the trial grid: trial j is v + k[j] * step.

    The follower's predicted gap depends on the two trials of a pair only through k_a - k_c, and
    the mean speed only through k_a + k_c, so both are computed once on the L = 4 k_max + 1
    shifts (k_a -+ k_c) * step and looked up at index k_a -+ k_c + 2 k_max.
    """
    ev = config.evolution
    k_max = int(round(ev.trial_range / ev.trial_step))
    k = np.rint(trial_offsets(ev.trial_range, ev.trial_step) / ev.trial_step).astype(np.int64)
    shifts = np.arange(-2 * k_max, 2 * k_max + 1) * ev.trial_step
    return shifts, k, k_max


def _reactions_py(trials, feasible, i, f, rest, n, w_s, w_e, gap, leader, v_leader, shifts,
                  k, k_max, rank, direct, c, t_gap, t_eff, u, scratch, reaction):
    """The follower f's predicted reaction c*(a) (into reaction[a]) to each trial a of leader i.

    U_f(a, c) = w_s R_safety(d) + P_c(d) + w_e R_eff(c / v_avg), d = gap_f + (a - c) h, v_avg =
    (rest + a + c) / n. Where f follows i and no mean speed on the lattice is <= 0, it is the
    lattice form U_f = T_gap[k_a - k_c] + c * T_eff[k_a + k_c] (`lattice`), scanned by increasing
    k (rank[q] is the grid index of the trial of k = q - k_max) so that the tables are read in
    order and every leader trial's running maximum is independent of the others'. Otherwise (f
    follows another vehicle, whose current speed it then reacts to, or some mean speed is 0)
    `_payoff` cell by cell (`direct`, also forced by the caller). -inf for the follower's
    infeasible trials; u and scratch hold K.
    """
    size = trials.shape[1]
    v_i, v_f = trials[i, 0], trials[f, 0]  # index 0 is offset 0: the current speeds
    f_gap = gap[f]
    follows_me = leader[f] == i
    total = (rest + v_i) + v_f
    for m in range(shifts.size):
        v_avg = (total + shifts[m]) / n
        t_eff[m] = v_avg
        direct = direct or v_avg <= 0
    direct = direct or not follows_me
    if direct:
        for a in range(size):
            lead = trials[i, a]
            seen = lead if follows_me else v_leader[f]
            for j in range(size):
                ft = trials[f, j]
                score = _payoff(f_gap, seen, ft, ((rest + lead) + ft) / n, w_s, w_e, c)
                u[j] = score if feasible[f, j] else -np.inf
            reaction[a] = _argmax(u, size)
        return
    for m in range(shifts.size):
        d = f_gap + ((v_i + shifts[m]) - v_f) * c.horizon
        safety = c.safety_base / max(d, 1.0) if np.isfinite(d) else 0.0
        t_gap[m] = w_s * safety + (c.penalty if d + c.length < c.d_safe else 0.0)
        t_eff[m] = w_e * (c.efficiency_base * (1.0 / t_eff[m] if t_eff[m] > 0 else 1.0))
    # Leader trials a and follower trials c both by increasing k (position p, q = k + k_max):
    # T_gap[k_a - k_c + 2 k_max] = t_gap[p - q + 2 k_max], T_eff[k_a + k_c + 2 k_max] =
    # t_eff[p + q], so for one c the cells of every a are read in order, and each a keeps its
    # running maximum (`top`, the first in grid order: trial rank[q]) in its own lane.
    top, best = u[:size], scratch[:size]
    top[:] = -np.inf
    best[:] = 0
    for q in range(size):
        j = rank[q]
        if not feasible[f, j]:
            continue  # -inf never wins (all -inf: argmax 0, which `best` holds)
        ft = trials[f, j]
        for p in range(size):
            x = t_gap[p - q + 2 * k_max] + ft * t_eff[p + q]
            take = x > top[p] or (x == top[p] and j < best[p])
            top[p] = x if take else top[p]
            best[p] = j if take else best[p]
    for p in range(size):
        reaction[rank[p]] = best[p]


_reactions = kernels._jit(_reactions_py, _nrt=False)


def _solve_py(v, leader, follower, gap, v_leader, w_s, offsets, v_min, v_max, shifts, k, k_max,
              direct, c, leader_speed, predicted, u_leader, reaction, target):
    """Every run's pair games and rear-most responses (see `solve_pairs`), into the outputs."""
    b_runs, n = v.shape
    size = offsets.size
    nf = float(n)
    trials = np.empty((n, size))
    feasible = np.empty((n, size), dtype=np.bool_)
    t_gap = np.empty(shifts.size)
    t_eff = np.empty(shifts.size)
    u = np.empty(size)
    scratch = np.empty(size, dtype=np.int64)
    rank = np.empty(size, dtype=np.int64)  # grid index of the trial of k = q - k_max
    for j in range(size):
        rank[k[j] + k_max] = j
    stack, values = kernels.pairwise_scratch()
    for b in range(b_runs):
        _fill_grid(v[b], offsets, v_min, v_max, trials, feasible)
        total = kernels._pairwise_sum(v[b], 0, n, stack, values)
        for i in range(n):
            f = follower[b, i]
            if f < 0:
                leader_speed[b, i] = v[b, i]
                predicted[b, i] = np.nan
                u_leader[b, i, :] = np.nan
                reaction[b, i, :] = -1
                continue
            rest = (total - v[b, i]) - v[b, f]  # everyone but the pair, at current speeds
            _reactions(trials, feasible, i, f, rest, nf, w_s[b], 1.0, gap[b], leader[b],
                       v_leader[b], shifts, k, k_max, rank, direct, c, t_gap, t_eff, u,
                       scratch, reaction[b, i])
            # The leader's true payoff at (a, c*(a)); its own leader keeps the current speed.
            ahead = v_leader[b, i] if leader[b, i] >= 0 else 0.0
            for a in range(size):
                t = trials[i, a]
                u_leader[b, i, a] = _payoff(gap[b, i], ahead, t, ((rest + t) + trials[
                    f, reaction[b, i, a]]) / nf, 1.0, 1.0, c) if feasible[i, a] else -np.inf
            best = _argmax(u_leader[b, i], size)  # ties to the trial closest to its own speed
            leader_speed[b, i] = trials[i, best]
            predicted[b, i] = trials[f, reaction[b, i, best]]
        # The rear-most vehicles: true-style best responses to their leaders' planned speeds.
        planned = leader_speed[b]  # a pair leader's choice, else the current speed
        total = kernels._pairwise_sum(planned, 0, n, stack, values)
        for i in range(n):
            if follower[b, i] >= 0:
                target[b, i] = planned[i]
                continue
            ahead = planned[leader[b, i]] if leader[b, i] >= 0 else 0.0
            others = total - planned[i]
            for j in range(size):
                t = trials[i, j]
                u[j] = _payoff(gap[b, i], ahead, t, (others + t) / nf, 1.0, 1.0, c) \
                    if feasible[i, j] else -np.inf
            target[b, i] = trials[i, _argmax(u, size)]


_solve = kernels._jit(_solve_py)


def solve_pairs(obs: Observation, config: Config, direct: bool = False) -> PairGame:
    """Every (vehicle, its follower) pair's Stackelberg solution, and the rear-most responses.

    For each leader trial a the follower's predicted reaction is c*(a) = argmax_c U_f^assumed(a,
    c) (`_reactions`); the leader plays a* = argmax_a U_leader(a, c*(a)), its payoff the selfish
    one against the mean speed with a and c*(a) in place. A vehicle without a follower plays its
    true-style best response to its leader's planned speed. `direct`: evaluate every follower
    table cell by cell instead of on the lattice (for the tests; the same results).
    """
    ev, dyn = config.evolution, config.dynamics
    b, n = obs.shape
    offsets = trial_offsets(ev.trial_range, ev.trial_step)
    shifts, k, k_max = lattice(config)
    w_s, _ = assumed_style(np.asarray(obs.style, dtype=float))
    leader_speed, predicted, target = np.empty((b, n)), np.empty((b, n)), np.empty((b, n))
    u_leader = np.empty((b, n, offsets.size))
    reaction = np.empty((b, n, offsets.size), dtype=np.int64)
    _solve(np.ascontiguousarray(obs.v, dtype=np.float64),
           np.ascontiguousarray(obs.leader, dtype=np.int64),
           np.ascontiguousarray(obs.follower, dtype=np.int64),
           np.ascontiguousarray(obs.gap, dtype=np.float64),
           np.ascontiguousarray(obs.v_leader, dtype=np.float64),
           np.ascontiguousarray(w_s, dtype=np.float64), offsets, float(dyn.v_min),
           float(dyn.v_max), shifts, k, k_max, bool(direct), payoff_constants(config),
           leader_speed, predicted, u_leader, reaction, target)
    return PairGame(leader_speed=leader_speed, predicted_follower=predicted,
                    has_pair=obs.follower >= 0, u_leader=u_leader, reaction=reaction,
                    target=target)


@register("stackelberg")
@dataclass(frozen=True)
class Stackelberg:
    config: Config
    name: str = "stackelberg"

    def decide(self, obs: Observation, draws: Draws) -> Decision:
        game = solve_pairs(obs, self.config)
        kind = np.where(game.has_pair, DecisionKind.LEADER, DecisionKind.FOLLOWER).astype(np.int8)
        w_s, _ = assumed_style(np.asarray(obs.style, dtype=float))
        return Decision(target_speed=game.target, kind=kind, a_causal=np.zeros(obs.shape),
                        p_imitation=np.full(obs.shape, np.nan),
                        diagnostics={"stackelberg_assumed_safety_weight": w_s})
