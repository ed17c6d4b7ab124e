"""Named reward terms (eq. 10-15), each a pure function of arrays.

Shapes broadcast: (runs, vehicles) for the realised step reward, (runs, vehicles, trials) when a
policy scores trial speeds. The gap d is the bumper-to-bumper gap to the leader predicted at the
look-ahead (`look_ahead`) from the speeds given.

The compiled drivers score one trial at a time with the one-value forms `safety_at`,
`efficiency_at` and `contact_at` (compiled, inlined where they are called), each the same IEEE
operations as its array form here.
"""

from __future__ import annotations

import numpy as np

from .config import Config
from .dynamics import contact_distance
from .jit import jit


def look_ahead(config: Config) -> float:
    """The look-ahead h (s) of the predicted gap d in eq. 11.

    The paper gives none; `rewards.safety_horizon` seconds by default, or
    `rewards.safety_horizon_steps` time steps of `dynamics.dt` when that is > 0, so that a
    "one-step" look-ahead stays one step whatever dt is set to.
    """
    r = config.rewards
    return r.safety_horizon_steps * config.dynamics.dt if r.safety_horizon_steps else \
        r.safety_horizon


def predicted_gap(gap: np.ndarray, v_leader: np.ndarray, v_self: np.ndarray,
                  horizon: float) -> np.ndarray:
    """Gap after `horizon` seconds if both keep the speeds given: d + (v_leader - v_self) * h."""
    return gap + (v_leader - v_self) * horizon


def safety(gap: np.ndarray, base: float) -> np.ndarray:
    """R_safety = R_safety_base / max(d, 1) (eq. 11); 0 without a leader (gap = inf)."""
    return np.where(np.isfinite(gap), base / np.maximum(gap, 1.0), 0.0)


def speed_ratio(v_self: np.ndarray, v_avg: np.ndarray) -> np.ndarray:
    """v_i / v_avg, the ratio of eq. 12; 1 when v_avg = 0."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(v_avg > 0, v_self / np.where(v_avg > 0, v_avg, 1.0), 1.0)


def efficiency(v_self: np.ndarray, v_avg: np.ndarray, base: float) -> np.ndarray:
    """R_efficiency = R_efficiency_base * v_i / v_avg (eq. 12); the ratio is 1 when v_avg = 0."""
    return base * speed_ratio(v_self, v_avg)


def cooperation(n_vehicles: int, gamma: float, lam: float, c_low: np.ndarray, c_high: np.ndarray,
                u: np.ndarray) -> np.ndarray:
    """R_cooperation = (N - 1) gamma (-lambda rand[C_low, C_high]) (eq. 13-15).

    `u` ~ U[0, 1) maps onto [C_low, C_high], the least and most colliding pairs at any earlier step.
    """
    return (n_vehicles - 1) * gamma * (-lam * (c_low + (c_high - c_low) * u))


def contact_predicted(gap: np.ndarray, reach: float, length: float) -> np.ndarray:
    """Whether a predicted gap puts the pair in contact: centre distance gap + length < `reach`,
    the contact distance (dynamics.contact_distance, eq. 32)."""
    return gap + length < reach


def trial_terms(config: Config, gap: np.ndarray, v_leader: np.ndarray, v_trial: np.ndarray,
                ratio: np.ndarray) -> dict[str, np.ndarray]:
    """The speed-dependent terms of the step reward of a vehicle choosing `v_trial`, the leader
    holding its speed over the look-ahead (the paper): `terms_at` the gap `predicted_gap`."""
    return terms_at(config, predicted_gap(gap, v_leader, v_trial, look_ahead(config)), ratio)


def terms_at(config: Config, d: np.ndarray, ratio: np.ndarray) -> dict[str, np.ndarray]:
    """The speed-dependent terms of a trial whose predicted gap to the leader is `d` (m).

    R_safety at d, R_efficiency from `ratio` = v_trial / v_avg (speed_ratio), plus the collision
    penalty if d means contact (the step reward includes P_collision for a colliding pair, so a
    trial that collides is scored with it; CEGT and EGT drop it with `rewards.penalty_in_trials =
    false`, see policies.cegt.score_trials). d comes from `predicted_gap` (the paper) or from a
    prediction of the leader (policies.predict.scored_gap, docs/model.md E1).
    """
    r, veh = config.rewards, config.vehicles
    reach = contact_distance(config.collision.d_safe, veh.length, config.collision.distance)
    return {
        "safety": safety(d, r.safety_base),
        "efficiency": r.efficiency_base * ratio,
        "collision": np.where(contact_predicted(d, reach, veh.length), r.collision_penalty, 0.0),
    }


# ---------------------------------------------------------------- one value at a time, compiled


def _safety_at_py(d, base):
    """R_safety = base / max(d, 1) of one predicted gap d (eq. 11); 0 where d is not finite (no
    leader: gap = inf). The one-value form of `safety`."""
    return base / max(d, 1.0) if np.isfinite(d) else 0.0


def _efficiency_at_py(v_self, v_avg, base):
    """R_efficiency = base * v_i / v_avg of one speed (eq. 12), the ratio 1 when v_avg <= 0. The
    one-value form of `efficiency`; `efficiency_at(1.0, v_avg, base)` is R_efficiency per m/s of
    own speed (Stackelberg's lattice, policies.stackelberg._reactions)."""
    return base * (v_self / v_avg if v_avg > 0 else 1.0)


def _contact_at_py(d, reach, length):
    """Whether one predicted gap d puts the pair in contact (eq. 32): d + length < reach, the
    contact distance (dynamics.contact_distance). The one-value form of `contact_predicted`."""
    return d + length < reach


safety_at = jit(_safety_at_py, _nrt=False, inline="always")
efficiency_at = jit(_efficiency_at_py, _nrt=False, inline="always")
contact_at = jit(_contact_at_py, _nrt=False, inline="always")
