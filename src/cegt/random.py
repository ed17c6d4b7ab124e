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


def box_muller(u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """N(0, 1) from two independent U[0, 1) (Box and Muller 1958); always numpy's log1p and cos."""
    return np.sqrt(-2.0 * np.log1p(-u1)) * np.cos(2.0 * np.pi * u2)


def normal(seed, run, step, vehicle, purpose) -> np.ndarray:
    """N(0, 1) by Box-Muller from two independent uniforms of the same coordinates."""
    return box_muller(uniform(seed, run, step, vehicle, purpose, 0),
                      uniform(seed, run, step, vehicle, purpose, 1))


def log_grid(seed: int, runs: np.ndarray, steps: np.ndarray, n_vehicles: int,
             purpose: Purpose) -> np.ndarray:
    """log(1 - u1) of `normal`'s first uniform on the (steps, runs, vehicles) grid, by numpy's log1p.

    This is the one part of a normal draw the compiled step cannot make itself: numpy's vectorised
    log1p does not round as libm's does. The rest is correctly rounded (sqrt, products) or libm's
    in both (cos), so the step completes the draw where it needs it:
    normal = sqrt(-2 log_grid) cos(2 pi u2), as box_muller."""
    from . import kernels

    u1 = kernels.uniform_grid(seed, int(purpose), runs, steps, n_vehicles, 0)
    return np.log1p(np.negative(u1, out=u1), out=u1)


class Draws:
    """The draws of one step for a batch of runs: arrays shaped (runs, vehicles) or (runs,)."""

    def __init__(self, seed: int, runs: np.ndarray, n_vehicles: int, step: int):
        self.seed = seed
        self.step = step
        self._run = np.asarray(runs, dtype=np.int64)[:, None]
        self._vehicle = np.arange(n_vehicles, dtype=np.int64)[None, :]

    def uniform(self, purpose: Purpose, draw: int = 0) -> np.ndarray:
        from . import kernels

        if kernels.enabled() and self.step >= 0 and self.seed >= 0:
            return kernels.uniform_grid(self.seed, int(purpose), self._run[:, 0], self.step,
                                        self._vehicle.shape[1], draw)
        return uniform(self.seed, self._run, self.step, self._vehicle, purpose, draw)

    def normal(self, purpose: Purpose) -> np.ndarray:
        """N(0, 1) by Box-Muller, as `normal`."""
        return box_muller(self.uniform(purpose, 0), self.uniform(purpose, 1))

    def normal_per_run(self, purpose: Purpose) -> np.ndarray:
        return normal(self.seed, self._run[:, 0], self.step, 0, purpose)
