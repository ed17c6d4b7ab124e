"""Predicting the leader over the look-ahead when CEGT and EGT score trial speeds (docs/model.md E1).

An extension, not the paper's model (`config.prediction`). The paper scores a trial speed t with
the gap d = g + (v_l - t) h that the leader would leave after the look-ahead h if both held their
speeds (eq. 11, `rewards.predicted_gap`). Here the look-ahead h (`rewards.look_ahead`) is cut into
H = `prediction.steps` sub-steps of tau = h / H; the AV holds t, and the leader's speeds
u_1 .. u_H follow a model, from u_0 = v_l:

- constant_velocity: u_j = v_l (the paper's; with H = 1 the scoring is the paper's, bit for bit);
- constant_acceleration: u_j = clip(u_{j-1} + clip(a_l, a_min, a_max) tau, v_min, v_max), a_l the
  acceleration the leader applied in the last step;
- idm: u_j = clip(u_{j-1} + clip(a_IDM(u_{j-1}, s_{j-1}, w), a_min, a_max) tau, v_min, v_max) and
  s_j = s_{j-1} + (w - u_j) tau: the leader follows IDM (`policies.idm._acceleration`,
  `config.idm`) behind its own leader, which holds its speed w; s_0 is the leader's own gap.

After k sub-steps the gap is d_k = g + (V_k - t) (h k / H), V_k = (u_1 + ... + u_k) / k the leader's
mean speed (a position moves with the speed just updated, as the engine's next step moves it with
v(t+1)); the scored gap is the least of d_1 .. d_H (`scored_gap`), so that a closest approach
inside the horizon is not missed (the gap shrinks, then opens again, behind an accelerating leader
that is still slower than t).

`_leader_means` (one vehicle, a compiled scalar loop) is the one implementation of the prediction;
the numpy scoring (`policies.cegt.score_trials` through `leader_means` and `scored_gap`) and the
compiled mutation (`mutate_best_ahead`, whose `_best_trial_ahead` is the per-vehicle kernel for the
compiled step) both take its means, and give the same bits (tests/test_prediction.py).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .. import kernels
from ..config import PREDICTION_MODELS, Config, Prediction
from ..dynamics import clip_at as _clip
from ..rewards import look_ahead, predicted_gap, predicted_gap_at, trial_score_at
from .base import Observation
from .idm import _acceleration, idm_constants

CONSTANT_VELOCITY, CONSTANT_ACCELERATION, IDM_MODEL = range(3)  # codes of PREDICTION_MODELS


class PredictionConstants(NamedTuple):
    """The constants of `_leader_means`, by name."""

    model: int  # index in config.PREDICTION_MODELS
    steps: int  # H, sub-steps of the look-ahead
    horizon: float  # s, the look-ahead h (rewards.look_ahead)
    v_min: float  # m/s, speed bounds (dynamics)
    v_max: float
    a_min: float  # m/s^2, acceleration bounds (dynamics; may be infinite)
    a_max: float


def is_default(config: Config) -> bool:
    """Whether the scoring is the paper's (constant velocity, H = 1)."""
    return config.prediction == Prediction()


def prediction_constants(config: Config) -> PredictionConstants:
    p, dyn = config.prediction, config.dynamics
    return PredictionConstants(PREDICTION_MODELS.index(p.model), int(p.steps),
                               float(look_ahead(config)), float(dyn.v_min), float(dyn.v_max),
                               float(dyn.a_min), float(dyn.a_max))


def _leader_means_py(v_l, a_l, s, w, p, c, out):
    """out[k - 1] = V_k, the leader's mean predicted speed (m/s) over the first k sub-steps.

    v_l, a_l: the leader's speed and last acceleration; s, w: its gap to its own leader (inf for
    none) and that leader's speed; p: PredictionConstants; c: idm.IDMConstants (model idm).
    """
    steps = p.steps
    if p.model == 0:
        for k in range(steps):
            out[k] = v_l
        return
    tau = p.horizon / steps
    hold = _clip(a_l, p.a_min, p.a_max)
    u, total = v_l, 0.0
    for k in range(steps):
        a = hold if p.model == 1 else _clip(_acceleration(u, s, w, c), p.a_min, p.a_max)
        u = _clip(u + a * tau, p.v_min, p.v_max)
        s = s + (w - u) * tau
        total += u
        out[k] = total / (k + 1)


_leader_means = kernels._jit(_leader_means_py, _nrt=False)


def _all_leader_means_py(v_l, a_l, s, w, p, c, out):
    """_leader_means of every vehicle: out (runs, vehicles, H)."""
    b_runs, n = v_l.shape
    for b in range(b_runs):
        for i in range(n):
            _leader_means(v_l[b, i], a_l[b, i], s[b, i], w[b, i], p, c, out[b, i])
    return out


_all_leader_means = kernels._jit(_all_leader_means_py)


def _needed(obs: Observation, model: str) -> tuple[np.ndarray, ...]:
    """The observation's leader fields the model needs, or ValueError naming what is missing."""
    names = ("a_leader",) if model == "constant_acceleration" else \
        ("gap_of_leader", "v_leader_of_leader")
    missing = [name for name in names if getattr(obs, name) is None]
    if missing:
        raise ValueError(f"prediction.model = {model!r} needs Observation.{', '.join(missing)}, "
                         "which this observation does not carry (simulate.observe fills them)")
    return tuple(np.ascontiguousarray(getattr(obs, name), dtype=np.float64) for name in names)


def leader_means(obs: Observation, config: Config) -> np.ndarray:
    """V_1 .. V_H of every vehicle's leader, (runs, vehicles, H) (see `_leader_means`)."""
    p = prediction_constants(config)
    if p.model == CONSTANT_VELOCITY:  # the leader holds its speed: no loop needed
        return np.broadcast_to(obs.v_leader[..., None], (*obs.shape, p.steps))
    zeros = np.zeros(obs.shape)
    fields = _needed(obs, config.prediction.model)
    a_l, s, w = (fields[0], zeros, zeros) if p.model == CONSTANT_ACCELERATION else \
        (zeros, *fields)
    return _all_leader_means(np.ascontiguousarray(obs.v_leader, dtype=np.float64), a_l, s, w, p,
                             idm_constants(config.idm), np.empty((*obs.shape, p.steps)))


def scored_gap(gap: np.ndarray, means: np.ndarray, trials: np.ndarray, horizon: float,
               steps: int) -> np.ndarray:
    """min over k = 1..H of d_k = gap + (V_k - t) (h k / H), the gap a trial t is scored at (m).

    `gap` (runs, vehicles, 1), `means` (runs, vehicles, H) from `leader_means`, `trials` (runs,
    vehicles, K). With H = 1 and V_1 = v_l this is rewards.predicted_gap, the same operations.
    """
    d = predicted_gap(gap, means[..., 0:1], trials, horizon * 1 / steps)
    for k in range(2, steps + 1):
        d = np.minimum(d, predicted_gap(gap, means[..., k - 1:k], trials, horizon * k / steps))
    return d


def _scored_gap_py(g, means, t, horizon, steps):
    """scored_gap of one trial (np.minimum's NaN rule)."""
    d = predicted_gap_at(g, means[0], t, horizon * 1 / steps)
    for k in range(2, steps + 1):
        dk = predicted_gap_at(g, means[k - 1], t, horizon * k / steps)
        d = dk if (dk < d or dk != dk) else d
    return d


_scored_gap = kernels._jit(_scored_gap_py, inline="always")


def _best_trial_ahead_py(vi, g, means, rest, ex, offsets, n, horizon, steps, safety_base,
                         efficiency_base, penalty, reach, length, v_min, v_max, score):
    """kernels._best_trial with the gap of `scored_gap`: one vehicle's best trial speed (eq. 23-25)
    under a prediction of its leader (`means`, V_1 .. V_H). The same operations as
    policies.cegt.score_trials in the same order; the first maximum wins."""
    finite = np.isfinite(g)  # and so every scored gap (rewards._safety_py)
    for k in range(offsets.size):
        t = vi + offsets[k]
        score[k] = trial_score_at(t, _scored_gap(g, means, t, horizon, steps), finite, rest, ex, n,
                                  safety_base, efficiency_base, penalty, reach, length, v_min,
                                  v_max)
    return kernels._first_best(vi, offsets, score)


_best_trial_ahead = kernels._jit(_best_trial_ahead_py, _nrt=False)


def _mutate_best_ahead_py(v, gap, means, v_sum, extra, offsets, n, horizon, steps, safety_base,
                          efficiency_base, penalty, reach, length, v_min, v_max):
    b_runs, n_veh = v.shape
    out = np.empty((b_runs, n_veh))
    score = np.empty(offsets.size)
    for b in range(b_runs):
        for i in range(n_veh):
            out[b, i] = _best_trial_ahead(v[b, i], gap[b, i], means[b, i], v_sum[b] - v[b, i],
                                          extra[b, i], offsets, n, horizon, steps, safety_base,
                                          efficiency_base, penalty, reach, length, v_min, v_max,
                                          score)
    return out


_mutate_best_ahead = kernels._jit(_mutate_best_ahead_py)


def mutate_best_ahead(obs: Observation, config: Config, extra: np.ndarray, offsets: np.ndarray,
                      penalty: float, reach: float) -> np.ndarray:
    """Best trial speed of every vehicle under the prediction (compiled; policies.cegt.mutate)."""
    p = prediction_constants(config)
    r, dyn = config.rewards, config.dynamics
    means = np.ascontiguousarray(leader_means(obs, config), dtype=np.float64)
    return _mutate_best_ahead(
        np.ascontiguousarray(obs.v, dtype=np.float64),
        np.ascontiguousarray(obs.gap, dtype=np.float64), means,
        np.ascontiguousarray(obs.v.sum(axis=1), dtype=np.float64),
        np.ascontiguousarray(extra, dtype=np.float64),
        np.ascontiguousarray(offsets, dtype=np.float64), float(obs.shape[1]), p.horizon,
        p.steps, float(r.safety_base), float(r.efficiency_base), float(penalty), float(reach),
        float(config.vehicles.length), float(dyn.v_min), float(dyn.v_max))
