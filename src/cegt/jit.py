"""Which execution path the engine takes, and how a function is compiled for it.

The bottom of the package: it imports nothing of cegt, so every module may ask it. numba is a
dependency, but the numpy path keeps working without it (and with CEGT_KERNELS=numpy).
"""

from __future__ import annotations

import os

import numpy as np

# With Intel's SVML installed (the icc_rt package) numba may vectorise libm calls with SVML, which
# rounds differently. The kernels call no libm function but sqrt (correctly rounded either way);
# this keeps it so should one be added (read when numba loads).
os.environ.setdefault("NUMBA_DISABLE_INTEL_SVML", "1")
try:
    import numba
except ImportError:  # numba is a dependency, but the numpy path keeps working without it
    numba = None


def enabled() -> bool:
    """Whether the compiled kernels are used (numba importable and not switched off)."""
    return numba is not None and os.environ.get("CEGT_KERNELS", "numba") != "numpy"


def jit(function, **options):
    """`function` compiled (cached on disk) when numba is there, else itself (never called then).

    numpy's error model: a float division by zero gives inf or NaN as in numpy, not an exception
    (and no test on every division). Helpers that allocate nothing are compiled with
    `_nrt=False`, without numba's runtime: it would count references to every array they are
    handed (atomic operations; at four vehicles a run, a third of the compiled step). Each Python
    function has one compiled flavour, as numba's cache does not tell flavours apart."""
    if numba is None:
        return function
    return numba.njit(cache=True, nogil=True, error_model="numpy", **options)(function)


class elementwise:  # noqa: N801  (used as a decorator-like factory, named as the functions it makes)
    """A function of scalars applied element by element to arrays (shapes broadcast): the array
    form of an equation whose one-value form is `jit(function, inline="always")`, so that one
    definition serves the numpy step and the compiled callers alike (docs/architecture.md).

    A numpy ufunc compiled by numba.vectorize for `signatures` (cached on disk), built at its
    first call so that importing cegt compiles nothing; without numba, numpy.vectorize of the
    Python function (slow, but the same results). The compiled loop may evaluate both sides of a
    branch and keep one (a select), which can raise a floating-point flag (a division by zero
    the branch discards) that numpy would report as a warning; the flags are ignored, the values
    are unaffected."""

    def __init__(self, function, signatures: list[str]):
        self.function, self.signatures = function, signatures
        self.__doc__, self.__name__ = function.__doc__, function.__name__
        self._ufunc = None

    def __call__(self, *args, **kwargs):
        if self._ufunc is None:
            self._ufunc = _ufunc(self.function, self.signatures)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            return self._ufunc(*args, **kwargs)


def _ufunc(function, signatures):
    if numba is None:
        return np.vectorize(function)
    return numba.vectorize(signatures, cache=True)(function)
