"""Where independent tasks run: in this process, in local processes, or on a Dask cluster.

Tasks are pure functions of their arguments (a run's result depends only on configuration, seed and
run index), so every executor returns the same values, bit for bit; only the wall time differs.
`scheduler="local"` starts a `dask.distributed.LocalCluster`; any other string is the address of a
running Dask scheduler (the optional extra `cegt[distributed]`).

Local worker processes never see Ctrl-C (SIGINT, blocked): the parent alone decides, and on an interrupt or an
error it cancels what has not started and ends the workers at once. Their arguments and results
cross the process boundary by pickle, the one place the package pickles anything; only this
process's own tasks travel that way, never stored data.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import os
import signal
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Sequence


class ExecutorError(RuntimeError):
    """The requested executor cannot be used here (e.g. Dask is not installed)."""


def _dask_client(scheduler: str, workers: int):
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise ExecutorError("--scheduler needs Dask: pip install 'cegt[distributed]'") from None
    if scheduler == "local":
        cluster = LocalCluster(n_workers=max(workers, 1), threads_per_worker=1,
                               processes=True, dashboard_address=None)
        return Client(cluster), cluster
    try:
        return Client(scheduler, timeout="10s"), None
    except (OSError, TimeoutError) as err:
        raise ExecutorError(f"--scheduler {scheduler}: cannot reach the Dask scheduler "
                            f"({err.__class__.__name__}: {err})") from None


def map_tasks(fn: Callable[..., Any], tasks: Sequence[tuple], workers: int = 1,
              scheduler: str | None = None,
              on_done: Callable[[int, Any], None] | None = None) -> list[Any]:
    """[fn(*task) for task in tasks], computed where asked; `on_done(index, value)` as each ends."""
    results: list[Any] = [None] * len(tasks)
    if scheduler:
        client, cluster = _dask_client(scheduler, workers)
        try:
            from dask.distributed import as_completed

            futures = {client.submit(fn, *task, pure=False): i for i, task in enumerate(tasks)}
            for future in as_completed(futures):
                i = futures[future]
                results[i] = future.result()
                if on_done is not None:
                    on_done(i, results[i])
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
        return results
    if workers <= 1 or len(tasks) <= 1:
        for i, task in enumerate(tasks):
            results[i] = fn(*task)
            if on_done is not None:
                on_done(i, results[i])
        return results
    # Spawned workers import the package afresh: nothing of this process's state leaks in. They
    # are started with SIGINT blocked (the signal mask is inherited through fork and exec, and
    # Python keeps it), so a Ctrl-C to the process group reaches only this process; here it stays
    # pending while the workers start and is raised as soon as it is unblocked, so none is lost
    # (ignoring it instead, SIG_IGN, dropped one that came while the workers started).
    context = multiprocessing.get_context("spawn")
    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=context)
    try:
        with _sigint_held():
            futures = {pool.submit(fn, *task): i for i, task in enumerate(tasks)}
        for future in cf.as_completed(futures):
            i = futures[future]
            results[i] = future.result()
            if on_done is not None:
                on_done(i, results[i])
    except BrokenProcessPool:
        _stop(pool)
        raise ExecutorError("a worker process died (out of memory, or killed); finished tasks "
                            "are saved, rerun to resume") from None
    except BaseException:
        _stop(pool)
        raise
    pool.shutdown(wait=True)
    return results


def cores() -> int:
    """The processors this process may run on (its affinity where the platform says)."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # no affinity on this platform
        return max(os.cpu_count() or 1, 1)


class LocalPool:
    """Local processes that take tasks as they become ready (`submit`), while this process goes
    on with its own work: the figures drawn while SUMO's section runs here. As in `map_tasks`,
    the workers are spawned (they import the package afresh) with SIGINT blocked, and leaving the
    `with` block on an interrupt or an error ends them at once; they start on the first `submit`,
    so a pool that is never given a task costs nothing."""

    def __init__(self, workers: int):
        self.workers = max(int(workers), 1)
        self._pool: cf.ProcessPoolExecutor | None = None

    def submit(self, fn: Callable[..., Any], *args) -> cf.Future:
        if self._pool is None:
            self._pool = cf.ProcessPoolExecutor(max_workers=self.workers,
                                                mp_context=multiprocessing.get_context("spawn"))
        with _sigint_held():  # a worker started here inherits the blocked SIGINT
            return self._pool.submit(fn, *args)

    @staticmethod
    def result(future: cf.Future) -> Any:
        """The task's value (its exception, raised here); a worker that died is one error."""
        try:
            return future.result()
        except BrokenProcessPool:
            raise ExecutorError("a worker process died (out of memory, or killed); finished "
                                "work is saved, rerun to resume") from None

    def __enter__(self) -> LocalPool:
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if self._pool is not None:
            if kind is None:
                self._pool.shutdown(wait=True)
            else:
                _stop(self._pool)
            self._pool = None


@contextlib.contextmanager
def _sigint_held():
    """SIGINT blocked (held pending) inside, for this thread and the processes it starts; on a
    platform without signal masks, ignored inside (an interrupt then is lost)."""
    if hasattr(signal, "pthread_sigmask"):
        previous = signal.pthread_sigmask(signal.SIG_BLOCK, [signal.SIGINT])
        try:
            yield
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, previous)  # a pending Ctrl-C raises here
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def _stop(pool: cf.ProcessPoolExecutor) -> None:
    """Cancel the tasks that have not started and end the workers now, without waiting for the
    running ones (whose half-written results have no manifest, so they are redone on resume)."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.terminate()
    for process in processes:
        process.join(timeout=10)
