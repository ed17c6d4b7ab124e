"""Counter-based random numbers: every value is a pure function of (seed, run, step, vehicle, purpose).

No generator state is carried between calls, so a run's draws do not depend on how runs are batched,
on the number of workers, or on which other runs are simulated beside it. The hash is SplitMix64's
finaliser applied to each coordinate in turn (Steele, Lea and Flood 2014), which passes BigCrush as a
counter-based generator. The module holds both forms of every draw: over numpy arrays, and compiled
one value at a time (for the compiled step and the grids of a block of steps), with the same bits.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np

from .jit import enabled, jit, numba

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
    HUMAN_V0 = 11  # the human driver's own parameters, one draw per (run, vehicle) at step 0
    HUMAN_T = 12
    HUMAN_S0 = 13
    HUMAN_A = 14
    HUMAN_B = 15
    HUMAN_DAWDLE = 16  # the human driver's dawdling, one draw per step


def _mix(z: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser of z + golden ratio: of an array (numpy) or one uint64 (compiled)."""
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


# The natural log and cos(2 pi u) of the normal draws, and the exp of eq. 17's P_imitation
# (cegt.causal), from IEEE arithmetic and bit operations alone: no libm or SVML call, whose
# rounding differs between libraries and instruction sets, so a value is the same number in numpy
# and in the compiled step on every machine (numba emits no fused multiply-add without fast-math).
# The log and cos take an array (numpy) or a float (compiled), the exp a float. The minimax
# coefficients are fdlibm's (Sun Microsystems 1993: e_log.c, e_exp.c, k_cos.c, k_sin.c).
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
_EXP = (1.66666666666666019037e-01, -2.77777777770155933842e-03, 6.61375632143793436117e-05,
        -1.65339022054652515390e-06, 4.13813679705723846039e-08)
_INV_LN2 = 1.44269504088896338700e+00
_ROUNDER = 6755399441055744.0  # 1.5 * 2^52: x + it rounds x to an integer, held in the low bits
_ROUNDER_BITS = np.int64(0x4338000000000000)
_EXP_LIMIT = 1100.0  # exp of beyond +-1100 is inf or 0 already; 2^k stays two normal factors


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


def exp_arithmetic(x):
    """e^x of a float (fdlibm's method, e_exp.c): x = k ln2 + r with |r| <= ln2 / 2 (ln2 split
    in a high part whose product with k is exact, and a low part), e^r = 1 + 2r / (2 - c) with c
    by a minimax polynomial in r^2, then 2^k e^r. Branch-free, so a loop of it vectorises: k is
    rounded by adding 1.5 * 2^52, which leaves k in the low bits (AVX2 has no vector conversion
    of floats to 64-bit integers), and 2^k is two factors built as exponent bits, 2^(k >> 1) and
    2^(k - (k >> 1)), so that a result out of range rounds once, to inf, a subnormal or 0. x is
    first clamped to [-1100, 1100] by two selects that keep a NaN (so +-inf give inf and 0, NaN
    gives NaN; np.maximum and np.minimum, which would take arrays too, compile to several
    operations a value). Within 1 ulp of the true value (tests/test_imitation_probability.py)."""
    x = _EXP_LIMIT if x > _EXP_LIMIT else x
    x = -_EXP_LIMIT if x < -_EXP_LIMIT else x
    rounded = x * _INV_LN2 + _ROUNDER
    k = np.float64(rounded).view(np.int64) - _ROUNDER_BITS
    kf = rounded - _ROUNDER
    hi = x - kf * _LN2_HI
    lo = kf * _LN2_LO
    r = hi - lo
    t = r * r
    c = r - t * (_EXP[0] + t * (_EXP[1] + t * (_EXP[2] + t * (_EXP[3] + t * _EXP[4]))))
    y = 1.0 - ((lo - (r * c) / (2.0 - c)) - hi)
    half = k >> 1
    first = np.int64((half + 1023) << 52).view(np.float64)
    second = np.int64((k - half + 1023) << 52).view(np.float64)
    return (y * first) * second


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


# ---------------------------------------------------------------- the same draws, compiled
# The hash chain above, one value at a time, for the compiled step (cegt.fused) and the grids of a
# block of steps; each gives the numpy functions' bits (tests/test_kernels.py, test_random.py).

_mix_compiled = numba.njit(cache=True, inline="always")(_mix) if numba is not None else _mix


def _link_py(chain, coordinate):
    """One link of the hash chain of `bits`: the chain so far with the next coordinate mixed in."""
    return _mix_compiled(chain ^ np.uint64(coordinate))


_link = jit(_link_py, inline="always")


def _run_stream_py(head, run, step):
    """The hash chain of `bits` up to (run, step), `head` = stream_head(seed, purpose)."""
    return _link(_link(head, run), step)


_run_stream = jit(_run_stream_py, inline="always")


_ONE_BITS = np.uint64(0x3FF0000000000000)  # 1.0
_HALF_ULP_BITS = np.uint64(0x3CA0000000000000)  # 2^-53


def _unit_py(z):
    """`uniform` of 64 hashed bits: their top 53 as a fraction of 2^53, the same number as
    float(z >> 11) * 2^-53, made with bit operations and exact additions alone (AVX2 has no
    vector conversion of 64-bit integers, so the conversion would stop the grids' loops from
    vectorising): the top 52 bits as the mantissa of a float in [1, 2), minus 1, plus 2^-53
    for the 53rd bit. Both sums are exact: every value is a multiple of 2^-53 below 1."""
    top = np.uint64(z >> np.uint64(12)) | _ONE_BITS
    last = (np.uint64(0) - ((z >> np.uint64(11)) & np.uint64(1))) & _HALF_ULP_BITS
    return (np.uint64(top).view(np.float64) - 1.0) + np.uint64(last).view(np.float64)


_unit = jit(_unit_py, inline="always")


def _draw_of_py(key, draw):
    """Draw `draw` of a vehicle whose hash chain so far is `key` = _mix(stream ^ vehicle)."""
    return _unit(_link(key, draw))


_draw_of = jit(_draw_of_py, inline="always")


def _uniform_of_py(stream, vehicle, draw):
    """`uniform` of one vehicle from its run's stream (see _run_stream)."""
    return _draw_of(_link(stream, vehicle), draw)


_uniform_of = jit(_uniform_of_py, inline="always")


def stream_head(seed: int, purpose: int) -> np.uint64:
    """The seed-and-purpose part of the hash chain of `bits` (see _run_stream)."""
    with np.errstate(over="ignore"):
        return _mix(np.uint64(seed) ^ (np.uint64(purpose) << np.uint64(48)))


def _grid_keys(head, runs, steps, n, keys):
    """The hash key of every vehicle of the (steps, runs, vehicles) grid, its run's stream
    (_run_stream) linked to the vehicle, into `keys` (flat), for _draw_of. The part of a run's
    chain that does not change with the step, _link(head, run), is made once, and the streams of a
    step in a loop of their own, which the compiler vectorises (two chained scalar hashes per
    stream cost 3% of the normal grid). The vehicle's link is made here, in the loop that
    spreads the streams over the vehicles (its vehicles' loop vectorised), rather than in the
    loop that reads the keys: it costs this loop less than it saves that one (11% of the
    normal grid, 10% of the uniform one)."""
    inner = np.empty(runs.size, dtype=np.uint64)
    for b in range(runs.size):
        inner[b] = _link(head, runs[b])
    streams = np.empty(runs.size, dtype=np.uint64)
    m = 0
    for t in range(steps.size):
        step = np.uint64(steps[t])
        for b in range(runs.size):
            streams[b] = _link(inner[b], step)
        for b in range(runs.size):
            stream = streams[b]
            for i in range(n):
                keys[m + i] = _link(stream, i)
            m += n


_grid_keys_compiled = jit(_grid_keys, inline="always")


def _uniform_grid(head, runs, steps, n, draw, out):
    """`uniform` on the (steps, runs, vehicles) grid `out`: the same hash chain from `head`
    (stream_head). Two passes over one array, as _normal_grid: each vehicle's hash key
    (_grid_keys), then the draw of every key, in place, in a loop that the compiler vectorises."""
    keys = out.reshape(-1).view(np.uint64)
    _grid_keys_compiled(head, runs, steps, n, keys)
    for k in range(keys.size):
        keys[k] = np.float64(_draw_of(keys[k], draw)).view(np.uint64)
    return out


_uniform_grid_compiled = jit(_uniform_grid)


def _grid_args(runs, steps, n, out):
    """The arguments common to the grid kernels, and whether `steps` was a single step."""
    steps_ = np.atleast_1d(np.asarray(steps, dtype=np.int64))
    runs_ = np.ascontiguousarray(runs, dtype=np.int64)
    if out is None:
        out = np.empty((steps_.size, runs_.size, n))
    return runs_, steps_, np.int64(n), out, np.ndim(steps) == 0


def uniform_grid(seed: int, purpose: int, runs: np.ndarray, steps, n: int, draw: int = 0,
                 out: np.ndarray | None = None) -> np.ndarray:
    """Uniforms of every (step, run, vehicle): shape (steps, runs, n), or (runs, n) for one step.
    `out`: a C-contiguous float array of shape (steps, runs, n) to fill."""
    runs, steps_, n, out, one = _grid_args(runs, steps, n, out)
    _uniform_grid_compiled(stream_head(seed, purpose), runs, steps_, n, np.int64(draw), out)
    return out[0] if one else out


_log = jit(log_positive, inline="always")
_exp = jit(exp_arithmetic, inline="always")
_cos_2pi = jit(cos_2pi, inline="always")


def _normal_of_py(key):
    """`normal` of a vehicle whose hash chain so far is `key` (see _draw_of): `box_muller` of its
    draws 0 and 1, with the compiled log and cos."""
    u1, u2 = _draw_of(key, 0), _draw_of(key, 1)
    return np.sqrt(-2.0 * _log(1.0 - u1)) * _cos_2pi(u2)


_normal_of = jit(_normal_of_py, inline="always")


def _normal_grid(head, runs, steps, n, out):
    """`normal` on the (steps, runs, vehicles) grid `out`, from `head` (stream_head).
    Two passes over one array: each vehicle's hash key (_grid_keys), then its two uniforms and
    Box-Muller in one branch-free loop that the compiler vectorises."""
    keys = out.reshape(-1).view(np.uint64)
    _grid_keys_compiled(head, runs, steps, n, keys)
    for k in range(keys.size):  # in place, so the loop reads and writes one array
        keys[k] = np.float64(_normal_of(keys[k])).view(np.uint64)
    return out


_normal_grid_compiled = jit(_normal_grid)


def normal_grid(seed: int, purpose: int, runs: np.ndarray, steps, n: int,
                out: np.ndarray | None = None) -> np.ndarray:
    """Normals of every (step, run, vehicle): shape (steps, runs, n), or (runs, n) for one step.
    `out`: a C-contiguous float array of shape (steps, runs, n) to fill."""
    runs, steps_, n, out, one = _grid_args(runs, steps, n, out)
    _normal_grid_compiled(stream_head(seed, purpose), runs, steps_, n, out)
    return out[0] if one else out


def _uniform_rows(head, runs, steps, n, draw, out):
    """`uniform` on the (runs, vehicles) grid `out`, run b at its own step steps[b]."""
    for b in range(runs.size):
        stream = _run_stream(head, runs[b], steps[b])
        for i in range(n):
            out[b, i] = _uniform_of(stream, i, draw)
    return out


_uniform_rows_compiled = jit(_uniform_rows)


def _normal_rows(head, runs, steps, n, out):
    """`normal` on the (runs, vehicles) grid `out`, run b at its own step steps[b]."""
    for b in range(runs.size):
        stream = _run_stream(head, runs[b], steps[b])
        for i in range(n):
            out[b, i] = _normal_of(_link(stream, i))
    return out


_normal_rows_compiled = jit(_normal_rows)


def uniform_rows(seed: int, purpose: int, runs: np.ndarray, steps: np.ndarray, n: int,
                 draw: int = 0) -> np.ndarray:
    """Uniforms (runs, n) of run b at step steps[b] (a clock per run: the RL environments)."""
    out = np.empty((len(runs), n))
    return _uniform_rows_compiled(stream_head(seed, purpose),
                                  np.ascontiguousarray(runs, dtype=np.int64),
                                  np.ascontiguousarray(steps, dtype=np.int64), np.int64(n),
                                  np.int64(draw), out)


def normal_rows(seed: int, purpose: int, runs: np.ndarray, steps: np.ndarray,
                n: int) -> np.ndarray:
    """Normals (runs, n) of run b at step steps[b], as `uniform_rows`."""
    out = np.empty((len(runs), n))
    return _normal_rows_compiled(stream_head(seed, purpose),
                                 np.ascontiguousarray(runs, dtype=np.int64),
                                 np.ascontiguousarray(steps, dtype=np.int64), np.int64(n), out)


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

    @property
    def runs(self) -> np.ndarray:
        """(runs,) global run indices of the batch."""
        return self._run[:, 0]

    def _compiled(self) -> bool:
        """Whether the compiled grids make this step's draws (they take unsigned coordinates)."""
        return enabled() and self._unsigned and self.seed >= 0

    def uniform(self, purpose: Purpose, draw: int = 0) -> np.ndarray:
        if self._compiled() and self._per_run:
            return uniform_rows(self.seed, int(purpose), self._run[:, 0], self.step,
                                self._vehicle.shape[1], draw)
        if self._compiled():
            return uniform_grid(self.seed, int(purpose), self._run[:, 0], self.step,
                                self._vehicle.shape[1], draw)
        return uniform(self.seed, self._run, self._step, self._vehicle, purpose, draw)

    def normal(self, purpose: Purpose) -> np.ndarray:
        """N(0, 1) by Box-Muller, as `normal`."""
        if self._compiled() and self._per_run:
            return normal_rows(self.seed, int(purpose), self._run[:, 0], self.step,
                               self._vehicle.shape[1])
        if self._compiled():
            return normal_grid(self.seed, int(purpose), self._run[:, 0], self.step,
                               self._vehicle.shape[1])
        return box_muller(self.uniform(purpose, 0), self.uniform(purpose, 1))

    def normal_per_run(self, purpose: Purpose) -> np.ndarray:
        return normal(self.seed, self._run[:, 0], self.step, 0, purpose)
