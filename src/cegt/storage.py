"""Storage that one batch hands to the next, under explicit ownership (no reference counting).

Fresh memory costs page faults and the kernel's zeroing of every page: for Case 1 CEGT at 1,000
runs (87 MB recorded and drawn) 2-6 ms of CPU time, 2-5 % of a batch, measured against no pool on
the 2-core VM; a study runs batch after batch of one shape.
The rule: an array is in the pool only while nobody uses it. `take` removes it from the pool and
the taker owns it; the owner, and only once it knows that nothing refers to the memory any more
(no view, result or table), hands it back with `give`. So memory in use is never handed out,
whatever the interpreter's reference counting does. An owner that never gives an array back only
loses the reuse: the array is freed as usual.
"""

from __future__ import annotations

import threading

import numpy as np

POOL_BYTES = 1 << 28  # at most this much released storage is kept for the next batches


class Pool:
    """Released arrays by (shape, dtype), the newest kept up to `limit` bytes; thread-safe."""

    def __init__(self, limit: int = POOL_BYTES):
        self.limit = limit
        self._free: list[np.ndarray] = []
        self._lock = threading.Lock()

    def take(self, shape: tuple[int, ...], dtype=np.float64) -> np.ndarray:
        """An array of `shape` and `dtype`, contents undefined: a released one, else a new one.
        The caller owns it (see `give`)."""
        shape, dtype = tuple(int(s) for s in shape), np.dtype(dtype)
        with self._lock:
            for k in range(len(self._free) - 1, -1, -1):  # the newest first: warmest in cache
                array = self._free[k]
                if array.shape == shape and array.dtype == dtype:
                    return self._free.pop(k)
        return np.empty(shape, dtype)

    def give(self, *arrays: np.ndarray | None) -> None:
        """Hand back arrays the caller owns and nothing refers to any more; None is skipped.

        Only whole arrays that own their memory are kept (a view's memory belongs to another
        array), an array already in the pool is not added twice, and the oldest are dropped
        beyond `limit`."""
        with self._lock:
            for array in arrays:
                if (array is None or array.base is not None or not array.flags.c_contiguous
                        or array.nbytes > self.limit or any(a is array for a in self._free)):
                    continue
                self._free.append(array)
            while sum(a.nbytes for a in self._free) > self.limit:
                self._free.pop(0)

    def clear(self) -> None:
        with self._lock:
            self._free.clear()


POOL = Pool()  # the engine's: recorder storage and the compiled step's draw buffers
