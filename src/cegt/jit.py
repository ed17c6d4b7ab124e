"""Which execution path the engine takes, and how a function is compiled for it.

The bottom of the package: it imports nothing of cegt, so every module may ask it. numba is a
dependency, but the numpy path keeps working without it (and with CEGT_KERNELS=numpy).
"""

from __future__ import annotations

import os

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
