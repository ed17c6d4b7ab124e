"""The `limit` case of `cegt bench`: the bare 41-trial speed choice in one compiled loop.

What it computes, per run and step (Case 1: one lane, vehicle 0 the front-most):
  1. the road's mean speed from v(t) (the sum of eq. 12's v_avg);
  2. positions move with eq. 1, x(t+1) = x(t) + v(t) dt;
  3. each vehicle scores its 41 trial speeds v - 2 .. v + 2 (eq. 23) against its leader's current
     speed with R_safety (eq. 11, at the predicted gap of `rewards.safety_horizon`, 0 for the
     front-most vehicle) + R_efficiency (eq. 12, v_avg with the trial in place of the own speed),
     infeasible trials (eq. 24) excluded, and keeps the best (eq. 19, 25; the first maximum in
     trial order, as the engine);
  4. the speed steers toward it within the acceleration and speed bounds (eq. 2).

What it leaves out, on purpose (it is the ceiling of the rule, not a model): the leader search
(the leader of vehicle i is vehicle i - 1, which on a single lane without passing is the same
vehicle the engine finds), the cooperation draw and A_causal (eq. 13-17: constants per vehicle that
do not change the best trial anyway), imitation and every random number, the collision penalty of
a trial (D5), collision detection and handling, the realised step reward, the causal module,
metrics and recording (nothing is kept but the final state). It is single-threaded like the engine.
"""

from __future__ import annotations

import math

import numpy as np

from .config import Config
from .dynamics import position_at
from .kernels import _first_best
from .policies.base import trial_offsets
from .rewards import efficiency_at, predicted_gap_at, safety_known_at

try:
    import numba
except ImportError:  # numba is a dependency; without it the case reports a note
    numba = None


def _trials_py(vi, gap, vl, led, rest, n, offsets, horizon, safety_base, efficiency_base, v_min,
               v_max, score):
    """score[k] of each trial speed of one vehicle (module docstring, step 3), branch-free so
    that it vectorises."""
    for k in range(offsets.size):
        t = vi + offsets[k]
        s = safety_known_at(predicted_gap_at(gap, vl, t, horizon), led, safety_base)
        e = efficiency_at(t, (rest + t) / n, efficiency_base)
        score[k] = s + e if (t >= v_min and t <= v_max) else -np.inf


def _choose_py(x, v, steps, dt, offsets, horizon, safety_base, efficiency_base, length, v_min,
               v_max, dv_min, dv_max, target, score):
    """`steps` steps of every run of (x, v) in place (module docstring); target, score scratch.

    The engine's own speed-ups of the same rule are the limit's too, so that it stays the
    ceiling: the first maximum by kernels._first_best (four interleaved searches), and with
    four vehicles a run v_avg's division by the constant 4 (a multiplication by 0.25)."""
    runs, n = x.shape
    for b in range(runs):
        for _ in range(steps):
            total = 0.0
            for i in range(n):
                total += v[b, i]
            for i in range(n):
                x[b, i] = position_at(x[b, i], v[b, i], dt)
            for i in range(n):
                vi = v[b, i]
                rest = total - vi
                led = i > 0
                gap = x[b, i - 1] - x[b, i] - length if led else 0.0
                vl = v[b, i - 1] if led else 0.0
                if n == 4:
                    _trials(vi, gap, vl, led, rest, 4.0, offsets, horizon, safety_base,
                            efficiency_base, v_min, v_max, score)
                else:
                    _trials(vi, gap, vl, led, rest, float(n), offsets, horizon, safety_base,
                            efficiency_base, v_min, v_max, score)
                target[i] = _first_best(vi, offsets, score)
            for i in range(n):
                vi = v[b, i]
                v[b, i] = min(max(min(max(target[i], vi + dv_min), vi + dv_max), v_min), v_max)


_trials = None if numba is None else numba.njit(cache=True, inline="always")(_trials_py)
_choose = None if numba is None else numba.njit(cache=True, nogil=True, error_model="numpy")(
    _choose_py)


def available() -> bool:
    return _choose is not None


def run(config: Config, x: np.ndarray, v: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(x, v) after `steps` steps of the bare speed choice from the (runs, vehicles) state given
    (vehicle 0 front-most, one lane); the inputs are not changed."""
    if _choose is None:
        raise RuntimeError("the limit kernel needs numba")
    dyn, r, ev = config.dynamics, config.rewards, config.evolution
    x = np.array(x, dtype=np.float64, order="C")
    v = np.array(v, dtype=np.float64, order="C")
    offsets = trial_offsets(ev.trial_range, ev.trial_step)
    dv_min = dyn.a_min * dyn.dt if math.isfinite(dyn.a_min) else -np.inf
    dv_max = dyn.a_max * dyn.dt if math.isfinite(dyn.a_max) else np.inf
    _choose(x, v, int(steps), dyn.dt, offsets, r.safety_horizon, r.safety_base,
            r.efficiency_base, config.vehicles.length, dyn.v_min, dyn.v_max, dv_min, dv_max,
            np.empty(x.shape[1]), np.empty(offsets.size))
    return x, v
