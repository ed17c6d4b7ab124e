"""CEGT: the evolutionary game with causal adjustment (Algorithm 1, eq. 16-25).

Each vehicle draws R ~ U[0, 1]; if R < P_imitation it imitates the best-rewarded vehicle within
`evolution.vicinity` (target v_j + N(0, sigma^2), eq. 21), else it mutates: it scores every trial speed
v - 2 .. v + 2 in steps of 0.1 inside [v_min, v_max] (eq. 23-24) with the full step reward and keeps
the best (eq. 19, 25). P_imitation comes from the causal adjustment A_causal (eq. 16-17).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import causal, kernels
from ..config import Config
from ..dynamics import contact_distance
from ..random import Draws, Purpose
from ..rewards import look_ahead, trial_score
from ..road import gather, period_of, wrap
from . import predict
from .base import Decision, DecisionKind, Observation, register, trial_offsets

_DENSE_LIMIT = 64  # up to this many vehicles, the vicinity search compares all pairs of a run


def best_in_vicinity(x: np.ndarray, reward: np.ndarray, radius: float,
                     period: float | None = None) -> np.ndarray:
    """Index of the vehicle with the highest reward within `radius` m (itself included).

    Ties go to the vehicle itself, then to the lowest index. Small fleets compare all pairs; larger
    ones walk outward in x-sorted order, so the cost is O(N k) with k the vehicles within reach.
    On a ring (`period`, m) the distance is the shorter way round between road positions.
    """
    if period is not None:
        s = wrap(x, period)
        if kernels.enabled():
            return kernels.best_in_vicinity(s, reward, radius, period)
        return _best_on_ring(s, reward, radius, period)
    # An open road is a ring of infinite circumference: the same search, nothing wraps.
    if kernels.enabled():
        return kernels.best_in_vicinity(x, reward, radius, np.inf)
    return _best_on_ring(x, reward, radius, np.inf)


def _best_on_ring(s: np.ndarray, reward: np.ndarray, radius: float, period: float) -> np.ndarray:
    """best_in_vicinity on a ring, s the road positions in [0, period) (period = inf: open road).

    From i, j lies fwd = s_j - s_i (+ period if negative) ahead and bwd = s_i - s_j (+ period if
    negative) behind; j is in the vicinity if either is <= radius. Both paths (and the kernel)
    compute fwd and bwd with the same operations, so they agree at the boundary.
    """
    b, n = s.shape
    own = np.arange(n)[None, :]
    if n <= _DENSE_LIMIT:
        diff = s[:, None, :] - s[:, :, None]  # [b, i, j] = s_j - s_i
        back = s[:, :, None] - s[:, None, :]  # s_i - s_j
        fwd = np.where(diff < 0, diff + period, diff)
        bwd = np.where(back < 0, back + period, back)
        near = (fwd <= radius) | (bwd <= radius)
        masked = np.where(near, reward[:, None, :], -np.inf)
        best = np.argmax(masked, axis=2)
        keep = np.take_along_axis(masked, best[..., None], 2)[..., 0] <= reward
        return np.where(keep, own, best)
    order = np.argsort(s, axis=1, kind="stable")
    xs = np.take_along_axis(s, order, 1)
    rs = np.take_along_axis(reward, order, 1)
    best_r, best_i = rs.copy(), order.copy()
    is_self = np.ones_like(order, dtype=bool)
    cols = np.arange(n)
    for k in range(1, n):
        active = False
        for sign in (1, -1):
            at = (cols + sign * k) % n
            cand_r, cand_i = rs[:, at], order[:, at]
            diff = xs[:, at] - xs if sign > 0 else xs - xs[:, at]
            dist = np.where(diff < 0, diff + period, diff)
            ok = dist <= radius
            active = active or bool(ok.any())
            better = ok & ((cand_r > best_r) | ((cand_r == best_r) & ~is_self & (cand_i < best_i)))
            best_r = np.where(better, cand_r, best_r)
            best_i = np.where(better, cand_i, best_i)
            is_self = is_self & ~better
        if not active:
            break
    out = np.empty_like(order)
    np.put_along_axis(out, order, best_i, axis=1)
    return out


def imitation_target(v_j, sigma, noise):
    """v_trial = v_j + epsilon, epsilon = sigma N(0, 1) (eq. 21). Arrays or single values
    (`imitation_target_at` compiled)."""
    return v_j + sigma * noise


imitation_target_at = kernels._jit(imitation_target, _nrt=False, inline="always")


def imitate(obs: Observation, config: Config, noise: np.ndarray) -> np.ndarray:
    """Eq. 21 of every vehicle, j the best-rewarded vehicle in the vicinity."""
    j = best_in_vicinity(obs.x, obs.previous_reward, config.evolution.vicinity,
                         period_of(config.road))
    return imitation_target(gather(obs.v, j), config.evolution.sigma, noise)


def trial_penalty(config: Config) -> float:
    """P_collision as trial scoring sees it: Algorithm 1 scores a trial by r_temp = R_safety +
    R_efficiency + R_cooperation + A_causal, the penalty being applied after the step (Algorithm
    2); by default (D5) a trial predicted to collide is scored with it, and with
    `rewards.penalty_in_trials = false` as Algorithm 1 writes it (the term is 0)."""
    return config.rewards.collision_penalty if config.rewards.penalty_in_trials else 0.0


def score_trials(obs: Observation, config: Config, trials: np.ndarray,
                 a_causal: np.ndarray) -> np.ndarray:
    """Full step reward of each trial speed (B, N, K), r_temp of Algorithm 1 with the collision
    penalty of `trial_penalty`; -inf outside [v_min, v_max] (eq. 24): rewards.trial_score.

    The gap is the one predicted at the look-ahead: the leader holding its speed (the paper:
    d = g + (v_l - t) h, eq. 11), or as `config.prediction` predicts it (policies.predict)."""
    r, veh, dyn = config.rewards, config.vehicles, config.dynamics
    d = predict.scored_gap(obs.gap[..., None], predict.leader_means(obs, config), trials,
                           look_ahead(config), config.prediction.steps)
    rest = (obs.v.sum(axis=1)[:, None] - obs.v)[..., None]
    reach = contact_distance(config.collision.d_safe, veh.length, config.collision.distance)
    return trial_score(trials, d, np.isfinite(obs.gap)[..., None], rest,
                       (obs.cooperation + a_causal)[..., None], obs.shape[1],
                       r.safety_base, r.efficiency_base, trial_penalty(config), reach,
                       veh.length, dyn.v_min, dyn.v_max)


def mutate(obs: Observation, config: Config, a_causal: np.ndarray) -> np.ndarray:
    """The best trial speed v - range .. v + range (eq. 23-25); ties to the trial closest to v."""
    ev = config.evolution
    offsets = trial_offsets(ev.trial_range, ev.trial_step)
    if kernels.enabled():
        r, dyn, veh = config.rewards, config.dynamics, config.vehicles
        reach = contact_distance(config.collision.d_safe, veh.length, config.collision.distance)
        if not predict.is_default(config):
            return predict.mutate_best_ahead(obs, config, obs.cooperation + a_causal, offsets,
                                             trial_penalty(config), reach)
        return kernels.mutate_best(
            obs.v, obs.gap, obs.v_leader, obs.v.sum(axis=1), obs.cooperation + a_causal, offsets,
            obs.shape[1], look_ahead(config), r.safety_base, r.efficiency_base,
            trial_penalty(config), reach, veh.length, dyn.v_min, dyn.v_max)
    trials = obs.v[..., None] + offsets
    best = np.argmax(score_trials(obs, config, trials, a_causal), axis=-1)
    return np.take_along_axis(trials, best[..., None], axis=-1)[..., 0]


def evolve(obs: Observation, draws: Draws, config: Config, a_causal: np.ndarray,
           p_imitation: np.ndarray, imitating: np.ndarray) -> Decision:
    """Algorithm 1 given A_causal, P_imitation and the strategy (R < P_imitation): imitation or
    mutation."""
    target = np.where(imitating, imitate(obs, config, draws.normal(Purpose.IMITATION_NOISE)),
                      mutate(obs, config, a_causal))
    kind = np.where(imitating, DecisionKind.IMITATION, DecisionKind.MUTATION).astype(np.int8)
    return Decision(target_speed=target, kind=kind, a_causal=a_causal, p_imitation=p_imitation)


@register("cegt")
@dataclass(frozen=True)
class CEGT:
    config: Config
    name: str = "cegt"

    def decide(self, obs: Observation, draws: Draws) -> Decision:
        c = self.config.causal
        a_causal = causal.adjustment(c.cm, draws.normal(Purpose.CAUSAL_NOISE), obs.c_bar,
                                     obs.influence if c.adjustment == "own" else None)
        p_imitation = causal.imitation_probability(a_causal, c.alpha, c.beta)
        # R < P_imitation, decided as A_causal > threshold(R) (the same event; see causal).
        threshold = causal.imitation_threshold(draws.uniform(Purpose.STRATEGY), c.alpha, c.beta)
        return evolve(obs, draws, self.config, a_causal, p_imitation, a_causal > threshold)
