"""Stackelberg: leader-follower speed games along each lane, with a mispredicted follower style.

The benchmark of SPEC.md 5, after the Stackelberg driving games of Hang et al. (2020, IEEE TVT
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
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from ..config import Config
from ..dynamics import contact_distance
from ..random import Draws
from ..rewards import contact_predicted, efficiency, look_ahead, predicted_gap, safety
from ..road import gather
from .base import Decision, DecisionKind, Observation, register, trial_offsets
from .nash import selfish_payoff, trial_grid

CHUNK_ELEMENTS = 1 << 22  # runs are solved in chunks whose pair tensor has at most this many cells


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
    """The solved pair games: leader choices, predicted follower reactions, and the tensors."""

    leader_speed: np.ndarray  # (B, N) m/s, Stackelberg choice of each vehicle as a pair leader
    predicted_follower: np.ndarray  # (B, N) m/s, its follower's predicted reaction to that choice
    has_pair: np.ndarray  # (B, N) bool: the vehicle has a follower
    u_leader: np.ndarray  # (B, N, K) leader payoff of each trial a against the reaction c*(a)
    u_follower: np.ndarray  # (B, N, K, K) follower payoff (assumed style) over (a, c)
    reaction: np.ndarray  # (B, N, K) index of the follower trial c*(a) predicted for each a


def follower_payoffs_direct(config: Config, f_gap, v_seen, fol_t, v_avg, w_s, w_e,
                            fol_ok) -> np.ndarray:
    """The follower's assumed-style payoff over (leader trial, follower trial), cell by cell.

    Arguments broadcast to (..., K, K): `v_seen` the speed of the vehicle the follower follows
    (the leader's trial, or another vehicle's current speed), `fol_t` its own trials, `v_avg` the
    run's mean speed in each cell. -inf for the follower's infeasible trials.
    """
    u = selfish_payoff(config, f_gap, v_seen, fol_t, v_avg, w_s, w_e)
    return np.where(fol_ok, u, -np.inf)


def lattice(config: Config) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(shifts (L,), index of k_a - k_c (K, K), index of k_a + k_c (K, K)) of the trial grid.

    Trials are v + k * step with integer k; the follower's predicted gap depends on the two
    trials only through k_a - k_c, and the mean speed only through k_a + k_c, so both are computed
    once on the L = 4 k_max + 1 shifts and spread over the (K, K) table by indexing.
    """
    ev = config.evolution
    k_max = int(round(ev.trial_range / ev.trial_step))
    k = np.rint(trial_offsets(ev.trial_range, ev.trial_step) / ev.trial_step).astype(np.int64)
    shifts = np.arange(-2 * k_max, 2 * k_max + 1) * ev.trial_step
    return shifts, k[:, None] - k[None, :] + 2 * k_max, k[:, None] + k[None, :] + 2 * k_max


def solve_pairs(obs: Observation, config: Config) -> PairGame:
    """Every (vehicle, its follower) pair's Stackelberg solution, all pairs at once (eq. above).

    The follower's payoff is a full (B, N, K, K) tensor over (leader trial, follower trial); the
    leader's is needed only at the predicted reactions, so it is evaluated there, (B, N, K).
    The tensor is U_f[a, c] = w_s R_safety(d[k_a - k_c]) + P_c[k_a - k_c] + c * w_e R_eff_base /
    v_avg[k_a + k_c] (`lattice`); pairs where that form does not hold (the follower follows
    another vehicle, or a mean speed of 0) are computed cell by cell.
    """
    r = config.rewards
    trials, feasible = trial_grid(obs, config)
    b, n, _ = trials.shape
    f = obs.follower
    has_pair = f >= 0
    fol_t = np.take_along_axis(trials, np.maximum(f, 0)[..., None], 1)  # (B, N, K)
    fol_ok = np.take_along_axis(feasible, np.maximum(f, 0)[..., None], 1)
    v_f_now = gather(obs.v, f, fill=0.0)
    rest = obs.v.sum(axis=1, keepdims=True) - obs.v - v_f_now  # everyone else, current speeds
    w_s, w_e = assumed_style(np.asarray(obs.style, dtype=float))

    # The follower's predicted reaction c*(a) to each leader trial a, with the assumed style. It
    # reacts to the pair leader's trial if that is the vehicle it follows (a lane changer may
    # follow a nearer vehicle in its other lane; then it reacts to that one's current speed).
    f_gap = gather(obs.gap, f, fill=np.inf)
    follows_me = gather(obs.leader, f, fill=-1) == np.arange(n)[None, :]
    shifts, diff_index, sum_index = lattice(config)
    d = predicted_gap(f_gap[..., None], obs.v[..., None] + shifts, v_f_now[..., None],
                      look_ahead(config))
    reach = contact_distance(config.collision.d_safe, config.vehicles.length,
                             config.collision.distance)
    t_gap = (w_s[:, None, None] * safety(d, r.safety_base)
             + np.where(contact_predicted(d, reach, config.vehicles.length),
                        r.collision_penalty, 0.0))
    v_avg_sum = ((rest + obs.v + v_f_now)[..., None] + shifts) / n
    t_eff = w_e[:, None, None] * efficiency(1.0, v_avg_sum, r.efficiency_base)
    u_fol = (np.take(t_gap, diff_index, axis=-1)
             + fol_t[..., None, :] * np.take(t_eff, sum_index, axis=-1))
    u_fol = np.where(fol_ok[..., None, :], u_fol, -np.inf)
    direct = has_pair & (~follows_me | (v_avg_sum <= 0).any(axis=-1))
    if direct.any():
        rb, ri = np.nonzero(direct)
        lead = trials[rb, ri][:, :, None]
        seen = np.where(follows_me[rb, ri][:, None, None], lead,
                        gather(obs.v_leader, f, fill=0.0)[rb, ri][:, None, None])
        ft = fol_t[rb, ri][:, None, :]
        u_fol[rb, ri] = follower_payoffs_direct(
            config, f_gap[rb, ri][:, None, None], seen, ft, (rest[rb, ri][:, None, None] + lead
                                                             + ft) / n,
            w_s[rb][:, None, None], w_e[rb][:, None, None], fol_ok[rb, ri][:, None, :])
    reaction = np.argmax(u_fol, axis=-1)  # (B, N, K): ties to the trial closest to v_f

    # The leader's true payoff at (a, c*(a)); its own leader keeps the current speed.
    c_star = np.take_along_axis(fol_t, reaction, -1)
    v_avg_at = (rest[..., None] + trials + np.where(has_pair[..., None], c_star, 0.0)) / n
    v_ahead = np.where(obs.leader >= 0, obs.v_leader, 0.0)
    u_lead = selfish_payoff(config, obs.gap[..., None], v_ahead[..., None], trials, v_avg_at)
    u_lead = np.where(feasible, u_lead, -np.inf)
    best = np.argmax(u_lead, axis=-1)  # ties to the trial closest to the leader's own speed
    leader_speed = np.take_along_axis(trials, best[..., None], -1)[..., 0]
    predicted = np.take_along_axis(c_star, best[..., None], -1)[..., 0]
    return PairGame(leader_speed=leader_speed, predicted_follower=predicted, has_pair=has_pair,
                    u_leader=u_lead, u_follower=u_fol, reaction=reaction)


def follower_response(obs: Observation, config: Config, game: PairGame) -> np.ndarray:
    """True-style best response (B, N) of every vehicle to its leader's Stackelberg choice.

    The leader's choice is its pair-leader speed where it leads a pair, else its current speed;
    the mean speed uses every pair leader's choice and every other vehicle's current speed.
    """
    trials, feasible = trial_grid(obs, config)
    n = obs.shape[1]
    planned = np.where(game.has_pair, game.leader_speed, obs.v)
    v_lead = gather(planned, obs.leader, fill=0.0)
    v_avg = (planned.sum(axis=1)[:, None, None] - planned[..., None] + trials) / n
    u = selfish_payoff(config, obs.gap[..., None], v_lead[..., None], trials, v_avg)
    best = np.argmax(np.where(feasible, u, -np.inf), axis=-1)
    return np.take_along_axis(trials, best[..., None], -1)[..., 0]


def runs_slice(obs: Observation, rows: slice) -> Observation:
    """The observation of some runs only (every field has the run axis first)."""
    return replace(obs, **{f.name: getattr(obs, f.name)[rows] for f in fields(obs)
                           if getattr(obs, f.name) is not None})


def plan(obs: Observation, config: Config) -> tuple[np.ndarray, np.ndarray]:
    """(target speed, has a follower) of every vehicle: pair leaders' Stackelberg choices, and the
    rear-most vehicles' best responses to them."""
    game = solve_pairs(obs, config)
    target = np.where(game.has_pair, game.leader_speed, follower_response(obs, config, game))
    return target, game.has_pair


@register("stackelberg")
@dataclass(frozen=True)
class Stackelberg:
    config: Config
    name: str = "stackelberg"

    def decide(self, obs: Observation, draws: Draws) -> Decision:
        b, n = obs.shape
        k = trial_grid(runs_slice(obs, slice(0, 1)), self.config)[0].shape[-1]
        # Runs are independent, so solving them in chunks bounds the (runs, N, K, K) tensor's
        # memory without changing any result.
        step = max(1, CHUNK_ELEMENTS // max(1, n * k * k))
        parts = [plan(runs_slice(obs, slice(r, r + step)), self.config) for r in range(0, b, step)]
        target = np.concatenate([t for t, _ in parts])
        has_pair = np.concatenate([h for _, h in parts])
        kind = np.where(has_pair, DecisionKind.LEADER, DecisionKind.FOLLOWER).astype(np.int8)
        w_s, _ = assumed_style(np.asarray(obs.style, dtype=float))
        return Decision(target_speed=target, kind=kind, a_causal=np.zeros(obs.shape),
                        p_imitation=np.full(obs.shape, np.nan),
                        diagnostics={"stackelberg_assumed_safety_weight": w_s})
