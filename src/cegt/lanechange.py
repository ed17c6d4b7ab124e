"""Quintic lateral path of a lane change (eq. 27-28) and the steering angle along it.

The path is solved from the six boundary conditions of eq. 27 (start and end position, zero lateral
speed and acceleration at both ends) over `lane_change.duration`; the steering angle comes from a
kinematic bicycle model driving the planar path (x(t), y(t)). Eq. 28 of one vehicle is one
function (`_path_py`, compiled as `path_at` for the compiled step, and over arrays by
`lateral_offset` for the numpy step).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from .jit import jit


def quintic_coefficients(y0: float, yf: float, duration: float, dy0: float = 0.0,
                         ddy0: float = 0.0, dyf: float = 0.0, ddyf: float = 0.0) -> np.ndarray:
    """a_0..a_5 of y(t) = sum a_k t^k by solving the boundary-condition system (eq. 27)."""
    t = duration
    matrix = np.array([
        [1, 0, 0, 0, 0, 0],
        [0, 1, 0, 0, 0, 0],
        [0, 0, 2, 0, 0, 0],
        [1, t, t ** 2, t ** 3, t ** 4, t ** 5],
        [0, 1, 2 * t, 3 * t ** 2, 4 * t ** 3, 5 * t ** 4],
        [0, 0, 2, 6 * t, 12 * t ** 2, 20 * t ** 3],
    ], dtype=float)
    return np.linalg.solve(matrix, np.array([y0, dy0, ddy0, yf, dyf, ddyf], dtype=float))


@lru_cache(maxsize=64)
def _unit_path(duration: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Polynomials of y, dy/dt, d2y/dt2 for a unit lateral move (0 -> 1) in `duration` seconds."""
    c = quintic_coefficients(0.0, 1.0, duration)
    y = np.polynomial.Polynomial(c)
    return y.coef, y.deriv(1).coef, y.deriv(2).coef


def _horner_py(coef, t):
    """sum_k coef[k] t^k of one value by Horner's rule, as numpy's polyval does it."""
    c0 = coef[coef.size - 1] + t * 0.0
    for k in range(coef.size - 2, -1, -1):
        c0 = coef[k] + c0 * t
    return c0


_horner = jit(_horner_py, _nrt=False, inline="always")


def _path_py(coef, elapsed, duration, width):
    """One vehicle's lateral offset (or, given the derivative's coefficients, its lateral speed or
    acceleration) `elapsed` s into a change of `width` m (eq. 28): y(tau) * width, tau = elapsed
    clipped into [0, duration]; 0 when `elapsed` is NaN (not changing lanes)."""
    if np.isnan(elapsed):
        return 0.0
    tau = elapsed if elapsed > 0.0 else 0.0
    tau = tau if tau < duration else duration
    return _horner(coef, tau) * width


path_at = jit(_path_py, _nrt=False, inline="always")


def _paths_py(coef, elapsed, duration, width, out):
    """path_at of every element of the flat arrays elapsed and width, into out."""
    for k in range(elapsed.size):
        out[k] = path_at(coef, elapsed[k], duration, width[k])
    return out


_paths = jit(_paths_py, _nrt=False)


def lateral_offset(elapsed: np.ndarray, duration: float, width: np.ndarray | float):
    """(offset, lateral speed, lateral acceleration) after `elapsed` s of a move of `width` m (eq. 28,
    `_path_py` element by element); shapes broadcast.

    `elapsed` may be NaN (not changing lanes): all three are then 0.
    """
    e, w = np.broadcast_arrays(np.asarray(elapsed, dtype=np.float64),
                               np.asarray(width, dtype=np.float64))
    shape = e.shape
    e, w = np.ascontiguousarray(e).reshape(-1), np.ascontiguousarray(w).reshape(-1)
    return tuple(_paths(coef, e, float(duration), w, np.empty(e.size)).reshape(shape)
                 for coef in _unit_path(float(duration)))


def steering_angle(vx, ax, vy, ay, wheelbase: float):
    """Front-wheel angle (rad) of a kinematic bicycle following the path: delta = atan(L * kappa).

    kappa = (x' y'' - y' x'') / (x'^2 + y'^2)^(3/2) is the curvature of the planar path. Driving
    straight (y' = y'' = 0) kappa and the angle are exactly 0, so only lane changers are computed.
    """
    vx, ax, vy, ay = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (vx, ax, vy, ay)))
    out = np.zeros(vx.shape)
    if not (vy.any() or ay.any()):  # nobody changes lanes (one pass each, no mask)
        return out
    turning = (vy != 0) | (ay != 0)
    vx, ax, vy, ay = vx[turning], ax[turning], vy[turning], ay[turning]
    speed2 = vx * vx + vy * vy
    with np.errstate(invalid="ignore", divide="ignore"):
        kappa = np.where(speed2 > 1e-12, (vx * ay - vy * ax) / np.power(speed2, 1.5), 0.0)
    out[turning] = np.arctan(wheelbase * kappa)
    return out
