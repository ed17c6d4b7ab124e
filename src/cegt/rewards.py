"""Named reward terms (eq. 10-15, 24, 32): each equation one function of scalars, written once.

Each term is a Python function of single values (`_safety_py`, ...). Compiled with
`jit(..., inline="always")` it is the one-value form the compiled callers inline (`safety_at`,
...: the realised step reward of cegt.fused, the trial choice of cegt.kernels and
policies.predict, Nash's and Stackelberg's payoffs); made a ufunc (`jit.elementwise`) it is the
array form of the numpy step (`safety`, ...), whose shapes broadcast: (runs, vehicles) for the
realised step reward, (runs, vehicles, trials) when a policy scores trial speeds. A branch-free
formula (`predicted_gap`) is itself both forms. So every path performs the same IEEE operations
in the same order. The gap d is the bumper-to-bumper gap to the leader predicted at the
look-ahead (`look_ahead`) from the speeds given.
"""

from __future__ import annotations

import numpy as np

from .config import Config
from .jit import elementwise, jit

_F2, _F3 = "float64(float64, float64)", "float64(float64, float64, float64)"


def look_ahead(config: Config) -> float:
    """The look-ahead h (s) of the predicted gap d in eq. 11.

    The paper gives none; `rewards.safety_horizon` seconds by default, or
    `rewards.safety_horizon_steps` time steps of `dynamics.dt` when that is > 0, so that a
    "one-step" look-ahead stays one step whatever dt is set to.
    """
    r = config.rewards
    return r.safety_horizon_steps * config.dynamics.dt if r.safety_horizon_steps else \
        r.safety_horizon


def predicted_gap(gap, v_leader, v_self, horizon):
    """Gap after `horizon` seconds if both keep the speeds given: d + (v_leader - v_self) * h (the d
    of eq. 11). Arrays or single values (branch-free: the one form of both)."""
    return gap + (v_leader - v_self) * horizon


def _safety_py(d, finite, base):
    """R_safety = R_safety_base / max(d, 1) of a predicted gap d (eq. 11); 0 where d is not
    finite (no leader: gap = inf). `finite` is whether d is: the trial loop, whose gaps are all
    finite or all not (as today's gap is), decides it once, which keeps the loop vectorised (a
    test per trial halves the vector code of kernels._best_trial)."""
    return base / max(d, 1.0) if finite else 0.0


def _safety_of_py(d, base):
    """`_safety_py` of a gap d whose finiteness is tested here."""
    return safety_known_at(d, np.isfinite(d), base)


def _efficiency_py(v_self, v_avg, base):
    """R_efficiency = R_efficiency_base * v_i / v_avg (eq. 12), the ratio 1 when v_avg <= 0.
    `efficiency_at(1.0, v_avg, base)` is R_efficiency per m/s of own speed (Stackelberg's lattice,
    policies.stackelberg._reactions)."""
    return base * (v_self / v_avg if v_avg > 0 else 1.0)


def _contact_py(d, reach, length):
    """Whether a predicted gap d puts the pair in contact (eq. 32): the centre distance d + length
    < `reach`, the contact distance (dynamics.contact_distance)."""
    return d + length < reach


def _cooperation_py(scale, neg_lam, c_low, c_high, u):
    """R_cooperation = (N - 1) gamma (-lambda rand[C_low, C_high]) (eq. 13-15), scale = (N - 1)
    gamma and neg_lam = -lambda; u ~ U[0, 1) maps onto [C_low, C_high], the least and most
    colliding pairs at any earlier step."""
    return scale * (neg_lam * (c_low + (c_high - c_low) * u))


def collision_term(penalty, pairs):
    """P_collision for each colliding pair a vehicle is in (eq. 26). Arrays or single values
    (`collision_at` compiled)."""
    return penalty * pairs


def _step_reward_py(safety, efficiency, cooperation, causal, collision):
    """The realised step reward R = R_safety + R_efficiency + R_cooperation + A_causal (eq. 10),
    plus P_collision per colliding pair (eq. 26), added in this order."""
    return 0.0 + safety + efficiency + cooperation + causal + collision


def _trial_score_py(t, d, finite, rest, ex, n, safety_base, efficiency_base, penalty, reach,
                    length, v_min, v_max):
    """The score r_temp of trial speed t at the predicted gap d (Algorithm 1; `finite`: whether d
    is, see `_safety_py`): R_safety (eq. 11) + R_efficiency (eq. 12, v_avg = (rest + t) / n, the
    run's mean with t in place) + the penalty if d means contact (eq. 32, D5) + the terms constant
    over the trials, `ex` (R_cooperation + A_causal); -inf for an infeasible trial (eq. 24). The
    one trial score of policies.cegt.score_trials (arrays), kernels._best_trial and
    policies.predict._best_trial_ahead (one trial at a time)."""
    s = safety_known_at(d, finite, safety_base)
    e = efficiency_at(t, (rest + t) / n, efficiency_base)
    c = penalty if contact_at(d, reach, length) else 0.0
    return (s + e + c + ex) if (t >= v_min and t <= v_max) else -np.inf


# One value, compiled (inlined where called); numba compiles a Python function once per flavour.
predicted_gap_at = jit(predicted_gap, _nrt=False, inline="always")
safety_known_at = jit(_safety_py, _nrt=False, inline="always")
safety_at = jit(_safety_of_py, _nrt=False, inline="always")
efficiency_at = jit(_efficiency_py, _nrt=False, inline="always")
contact_at = jit(_contact_py, _nrt=False, inline="always")
collision_at = jit(collision_term, _nrt=False, inline="always")
cooperation_at = jit(_cooperation_py, _nrt=False, inline="always")
step_reward_at = jit(_step_reward_py, _nrt=False, inline="always")
trial_score_at = jit(_trial_score_py, _nrt=False, inline="always")

# Arrays, element by element (shapes broadcast): the same functions as ufuncs.
safety = elementwise(_safety_of_py, [_F2])
efficiency = elementwise(_efficiency_py, [_F3])
contact_predicted = elementwise(_contact_py, ["boolean(float64, float64, float64)"])
step_reward = elementwise(_step_reward_py, ["float64(" + ", ".join(["float64"] * 5) + ")"])
trial_score = elementwise(_trial_score_py, ["float64(float64, float64, boolean" + ", float64" * 10
                                            + ")"])
_cooperation = elementwise(_cooperation_py, ["float64(" + ", ".join(["float64"] * 5) + ")"])


def speed_ratio(v_self, v_avg):
    """v_i / v_avg, the ratio of eq. 12 (1 when v_avg <= 0): `efficiency` with a base of 1."""
    return efficiency(v_self, v_avg, 1.0)


def cooperation(n_vehicles: int, gamma: float, lam: float, c_low, c_high, u) -> np.ndarray:
    """R_cooperation of eq. 13-15 (`_cooperation_py`) of arrays that broadcast."""
    return _cooperation(float((n_vehicles - 1) * gamma), float(-lam), c_low, c_high, u)
