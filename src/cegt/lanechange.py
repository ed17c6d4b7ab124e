"""Quintic lateral path of a lane change (eq. 27-28) and the steering angle along it.

The path is solved from the six boundary conditions of eq. 27 (start and end position, zero lateral
speed and acceleration at both ends) over `lane_change.duration`; the steering angle comes from a
kinematic bicycle model driving the planar path (x(t), y(t)).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np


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


def lateral_offset(elapsed: np.ndarray, duration: float, width: np.ndarray | float):
    """(offset, lateral speed, lateral acceleration) after `elapsed` s of a move of `width` m (eq. 28).

    `elapsed` may be NaN (not changing lanes): all three are then 0.
    """
    pos, vel, acc = _unit_path(float(duration))
    tau = np.clip(np.nan_to_num(elapsed, nan=0.0), 0.0, duration)
    active = ~np.isnan(elapsed)
    out = []
    for coef in (pos, vel, acc):
        value = np.polynomial.polynomial.polyval(tau, coef)
        out.append(np.where(active, value * width, 0.0))
    return tuple(out)


def steering_angle(vx, ax, vy, ay, wheelbase: float):
    """Front-wheel angle (rad) of a kinematic bicycle following the path: delta = atan(L * kappa).

    kappa = (x' y'' - y' x'') / (x'^2 + y'^2)^(3/2) is the curvature of the planar path. Driving
    straight (y' = y'' = 0) kappa and the angle are exactly 0, so only lane changers are computed.
    """
    vx, ax, vy, ay = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (vx, ax, vy, ay)))
    out = np.zeros(vx.shape)
    turning = (vy != 0) | (ay != 0)
    vx, ax, vy, ay = vx[turning], ax[turning], vy[turning], ay[turning]
    speed2 = vx * vx + vy * vy
    with np.errstate(invalid="ignore", divide="ignore"):
        kappa = np.where(speed2 > 1e-12, (vx * ay - vy * ax) / np.power(speed2, 1.5), 0.0)
    out[turning] = np.arctan(wheelbase * kappa)
    return out
