"""Counter-based random numbers: every value is a pure function of (seed, run, step, vehicle, purpose).

No generator state is carried between calls, so a run's draws do not depend on how runs are batched,
on the number of workers, or on which other runs are simulated beside it. The hash is SplitMix64's
finaliser applied to each coordinate in turn (Steele, Lea and Flood 2014), which passes BigCrush as a
counter-based generator.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = (np.uint64(s) for s in (30, 27, 31, 11))
_TO_UNIT = 2.0 ** -53


class Purpose(IntEnum):
    """Independent streams: one per kind of draw, so adding a draw never shifts another."""

    INIT_SPEED = 1
    INIT_GAP = 2
    CAUSAL_NOISE = 3
    STRATEGY = 4
    IMITATION_NOISE = 5
    COOPERATION = 6
    LANE_CHANGE = 7
    STYLE_ERROR = 8
    INIT_LANE = 9
    DRIVER = 10  # which vehicles the policy under test drives in a mix (drivers.share)


def _mix(z: np.ndarray) -> np.ndarray:
    z = (z + _GOLDEN)
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


def bits(seed, run, step, vehicle, purpose, draw=0) -> np.ndarray:
    """64 random bits for each broadcast combination of the integer coordinates."""
    with np.errstate(over="ignore"):
        z = _mix(np.asarray(seed, dtype=np.uint64) ^ (np.uint64(int(purpose)) << np.uint64(48)))
        for coordinate in (run, step, vehicle, draw):
            z = _mix(z ^ np.asarray(coordinate, dtype=np.int64).astype(np.uint64))
    return z


def uniform(seed, run, step, vehicle, purpose, draw=0) -> np.ndarray:
    """U[0, 1) with 53 random bits."""
    return (bits(seed, run, step, vehicle, purpose, draw) >> _S11).astype(np.float64) * _TO_UNIT


# The natural log and cos(2 pi u) of the normal draws, from IEEE arithmetic and bit operations
# alone: no libm or SVML call, whose rounding differs between libraries and instruction sets, so a
# draw is the same number in numpy and in the compiled step on every machine (numba emits no fused
# multiply-add without fast-math). Each function takes an array (numpy) or a float (compiled).
# The minimax coefficients are fdlibm's (Sun Microsystems 1993: e_log.c, k_cos.c, k_sin.c).
_LN2_HI, _LN2_LO = 6.93147180369123816490e-01, 1.90821492927058770002e-10
_LG = (6.666666666666735130e-01, 3.999999999940941908e-01, 2.857142874366239149e-01,
       2.222219843214978396e-01, 1.818357216161805012e-01, 1.531383769920937332e-01,
       1.479819860511658591e-01)
_COS = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
        -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)
_SIN = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
        2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_MANTISSA = np.int64((1 << 52) - 1)
_EXPONENT_ONE = np.int64(1023 << 52)  # the exponent bits of 1.0
_SQRT2_MANTISSA = np.int64(0x6A09E667F3BCD)  # sqrt(2) = 1.6A09E667F3BCD (hex) * 2^0
_TWO_PI = 6.283185307179586


def log_positive(x):
    """ln x of a positive normal float (fdlibm's method): x = 2^k y with y in [sqrt(2)/2, sqrt(2)),
    ln y = 2 atanh(f / (2 + f)) with f = y - 1 by a minimax polynomial. Within 1 ulp of libm."""
    bits = np.float64(x).view(np.int64)
    mantissa = bits & _MANTISSA
    above = (_SQRT2_MANTISSA - mantissa) >> 63  # -1 where y would exceed sqrt(2): halve it
    k = (bits >> 52) - 1023 - above
    f = np.int64(mantissa | (_EXPONENT_ONE + (above << 52))).view(np.float64) - 1.0
    s = f / (2.0 + f)
    z = s * s
    w = z * z
    r = (z * (_LG[0] + w * (_LG[2] + w * (_LG[4] + w * _LG[6])))
         + w * (_LG[1] + w * (_LG[3] + w * _LG[5])))
    half_f2 = 0.5 * f * f
    return k * _LN2_HI - ((half_f2 - (s * (half_f2 + r) + k * _LN2_LO)) - f)


def cos_2pi(u):
    """cos(2 pi u) for u in [0, 1): u = q/4 + r with |r| <= 1/8, then cos or sin of 2 pi r by
    fdlibm's polynomials, chosen and signed by the quarter q with arithmetic (no branch)."""
    q = np.floor(4.0 * u + 0.5)
    x = _TWO_PI * (u - 0.25 * q)
    z = x * x
    c = 1.0 + z * (-0.5 + z * (_COS[0] + z * (_COS[1] + z * (_COS[2] + z * (
        _COS[3] + z * (_COS[4] + z * _COS[5]))))))
    s = x + x * z * (_SIN[0] + z * (_SIN[1] + z * (_SIN[2] + z * (_SIN[3] + z * (
        _SIN[4] + z * _SIN[5])))))
    odd = q - 2.0 * np.floor(0.5 * q)  # quarters 1 and 3 take the sine
    half = np.floor(0.5 * (q + 1.0))
    negative = half - 2.0 * np.floor(0.5 * half)  # quarters 1 and 2 are negative
    return (1.0 - 2.0 * negative) * (c * (1.0 - odd) + s * odd)


def box_muller(u1, u2):
    """N(0, 1) from two independent U[0, 1) (Box and Muller 1958): sqrt(-2 ln(1 - u1)) cos(2 pi u2),
    with the arithmetic log and cos above (1 - u1 is exact: u1 is a multiple of 2^-53)."""
    return np.sqrt(-2.0 * log_positive(1.0 - u1)) * cos_2pi(u2)


def normal(seed, run, step, vehicle, purpose) -> np.ndarray:
    """N(0, 1) by Box-Muller from two independent uniforms of the same coordinates."""
    return box_muller(uniform(seed, run, step, vehicle, purpose, 0),
                      uniform(seed, run, step, vehicle, purpose, 1))


class Draws:
    """The draws of one step for a batch of runs: arrays shaped (runs, vehicles) or (runs,).

    `step` is the step of every run, or a (runs,) array when each run keeps its own clock (the
    RL environments, whose episodes restart one run at a time); the draws are then those of each
    run at its own step, as if it were alone in the batch.
    """

    def __init__(self, seed: int, runs: np.ndarray, n_vehicles: int, step: int | np.ndarray):
        self.seed = seed
        self.step = step
        self._run = np.asarray(runs, dtype=np.int64)[:, None]
        self._vehicle = np.arange(n_vehicles, dtype=np.int64)[None, :]
        self._per_run = np.ndim(step) > 0
        self._step = np.asarray(step, dtype=np.int64)[:, None] if self._per_run else step
        self._unsigned = bool(np.all(np.asarray(step) >= 0)) if self._per_run else step >= 0

    def _compiled(self) -> bool:
        """Whether the compiled grids make this step's draws (they take unsigned coordinates)."""
        from . import kernels

        return kernels.enabled() and self._unsigned and self.seed >= 0

    def uniform(self, purpose: Purpose, draw: int = 0) -> np.ndarray:
        from . import kernels

        if self._compiled() and self._per_run:
            return kernels.uniform_rows(self.seed, int(purpose), self._run[:, 0], self.step,
                                        self._vehicle.shape[1], draw)
        if self._compiled():
            return kernels.uniform_grid(self.seed, int(purpose), self._run[:, 0], self.step,
                                        self._vehicle.shape[1], draw)
        return uniform(self.seed, self._run, self._step, self._vehicle, purpose, draw)

    def normal(self, purpose: Purpose) -> np.ndarray:
        """N(0, 1) by Box-Muller, as `normal`."""
        from . import kernels

        if self._compiled() and self._per_run:
            return kernels.normal_rows(self.seed, int(purpose), self._run[:, 0], self.step,
                                       self._vehicle.shape[1])
        if self._compiled():
            return kernels.normal_grid(self.seed, int(purpose), self._run[:, 0], self.step,
                                       self._vehicle.shape[1])
        return box_muller(self.uniform(purpose, 0), self.uniform(purpose, 1))

    def normal_per_run(self, purpose: Purpose) -> np.ndarray:
        return normal(self.seed, self._run[:, 0], self.step, 0, purpose)
