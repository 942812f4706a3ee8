"""Where a sweep's chunks are computed: serially, on local processes, or on a dask cluster.

Every executor runs :func:`run_chunk` (a chunk's runs by the problem's kernel)
and yields ``(start, stop, result)`` as chunks complete; only the driver
(:func:`stackopt.sweep.run_sweep`) writes them.  A killed worker does not stop
a sweep: dask reschedules its tasks, :class:`ProcessExecutor` resubmits the
unfinished chunks to a fresh pool.
"""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from .backends.base import spawn_pool
from .exceptions import GameError, StackoptError
from .montecarlo import (
    ChunkResult,
    StudyConfig,
    StudyProblem,
)
from .study import GeneralStudyProblem

EXECUTORS = ("serial", "processes", "dask")


#: Seconds to wait for a dask scheduler before giving up.
SCHEDULER_TIMEOUT = 5.0


#: A study problem: the LQ one (closed-form kernel) or a general game (simulations).
AnyProblem = StudyProblem | GeneralStudyProblem


Kernel = Callable[[StudyConfig, Sequence[int], Any], ChunkResult]


def run_chunk(kernel: Kernel | None, config: StudyConfig, problem: AnyProblem, start: int,
              stop: int) -> ChunkResult:
    """Compute runs ``start .. stop-1`` (the task every executor runs).

    Parameters
    ----------
    kernel : callable or None
        ``kernel(config, runs, problem)``; None: the problem's own (``problem.kernel()``,
        looked up at call time: :func:`stackopt.montecarlo.compute_chunk` for the LQ
        study, :func:`stackopt.study.compute_chunk` for a general game).
    config : StudyConfig
    problem : StudyProblem or GeneralStudyProblem
    start, stop : int

    Returns
    -------
    ChunkResult
    """
    compute = problem.kernel() if kernel is None else kernel
    return compute(config, list(range(start, stop)), problem)


ChunkIter = Iterator[tuple[int, int, ChunkResult]]


class SerialExecutor:
    """In-process: one chunk after the other, the vectorized kernel."""

    name = "serial"

    def __enter__(self) -> SerialExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def map(self, kernel: Kernel | None, config: StudyConfig, problem: AnyProblem,
            tasks: Sequence[tuple[int, int]]) -> ChunkIter:
        """Yield ``(start, stop, result)`` per chunk, as each completes.

        Parameters
        ----------
        kernel, config, problem
            As for :func:`run_chunk`.
        tasks : sequence of (int, int)
            The chunks ``(start, stop)`` to compute.

        Yields
        ------
        (int, int, ChunkResult)
        """
        for start, stop in tasks:
            yield start, stop, run_chunk(kernel, config, problem, start, stop)


class ProcessExecutor:
    """Local worker processes (``concurrent.futures.ProcessPoolExecutor``, spawn).

    A worker that dies (killed, out of memory) breaks a ProcessPoolExecutor; the
    chunks it had not finished are then resubmitted to a fresh pool, at most
    ``restarts`` times, as dask reschedules the tasks of a lost worker.
    """

    name = "processes"
    restarts = 3

    def __init__(self, workers: int | None) -> None:
        self.workers = workers or os.cpu_count() or 1
        self.pool = self._new_pool()

    def _new_pool(self) -> Any:
        return spawn_pool(self.workers)

    def __enter__(self) -> ProcessExecutor:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        # On an error or Ctrl-C drop the queued chunks instead of finishing them.
        self.pool.shutdown(wait=exc_type is None, cancel_futures=True)

    def map(self, kernel: Kernel | None, config: StudyConfig, problem: AnyProblem,
            tasks: Sequence[tuple[int, int]]) -> ChunkIter:
        """Yield ``(start, stop, result)`` per chunk, in completion order.

        Parameters
        ----------
        kernel, config, problem, tasks
            As for :meth:`SerialExecutor.map`; they must pickle (spawned workers).

        Yields
        ------
        (int, int, ChunkResult)

        Raises
        ------
        StackoptError
            If the workers died more than ``restarts`` times.
        """
        from concurrent.futures import as_completed
        from concurrent.futures.process import BrokenProcessPool

        pending = list(tasks)
        for attempt in range(self.restarts + 1):
            futures = {self.pool.submit(run_chunk, kernel, config, problem, a, b): (a, b)
                       for a, b in pending}
            try:
                for fut in as_completed(futures):
                    yield (*futures[fut], fut.result())
                    pending.remove(futures[fut])
                return
            except BrokenProcessPool:
                # Collect what finished before the break, then retry the rest.
                for fut, ab in futures.items():
                    if ab in pending and fut.done() and fut.exception() is None:
                        yield (*ab, fut.result())
                        pending.remove(ab)
                self.pool.shutdown(wait=True, cancel_futures=True)
                if attempt == self.restarts:
                    break
                warnings.warn(f"a worker process died; resubmitting {len(pending)} chunks to "
                              f"a new pool", stacklevel=2)
                self.pool = self._new_pool()
        raise StackoptError(f"worker processes died {self.restarts + 1} times; the chunks "
                            f"already written are kept, re-run the same command to resume")


class DaskExecutor:
    """Chunks as tasks on a dask.distributed cluster; a LocalCluster without an address.

    The LocalCluster uses worker processes (``processes=True``, one thread each), so a
    worker can die and the scheduler re-runs its tasks elsewhere.
    """

    name = "dask"

    def __init__(self, scheduler: str | None, workers: int | None,
                 timeout: float = SCHEDULER_TIMEOUT) -> None:
        import logging

        from distributed import Client, LocalCluster

        self.cluster: Any = None
        if scheduler is None:
            self.cluster = LocalCluster(n_workers=workers or min(os.cpu_count() or 1, 4),
                                        threads_per_worker=1, processes=True,
                                        dashboard_address=None, silence_logs=logging.ERROR)
            self.client = Client(self.cluster)
            return
        try:
            self.client = Client(scheduler, timeout=timeout)
        except Exception as exc:  # OSError, TimeoutError, ValueError: all mean "not reached"
            raise StackoptError(f"cannot reach the dask scheduler at {scheduler!r} within "
                                f"{timeout:g} s ({exc.__class__.__name__})") from None

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()

    def map(self, kernel: Kernel | None, config: StudyConfig, problem: AnyProblem,
            tasks: Sequence[tuple[int, int]]) -> ChunkIter:
        """Yield ``(start, stop, result)`` per chunk as the cluster completes them.

        Parameters
        ----------
        kernel, config, problem, tasks
            As for :meth:`SerialExecutor.map`; sent to the workers, so they must pickle.

        Yields
        ------
        (int, int, ChunkResult)
            A lost worker's chunks come from wherever the scheduler re-ran them.
        """
        from distributed import as_completed

        tag = f"{config.seed}-{config.runs}-{os.getpid()}-{time.monotonic_ns()}"
        futures = {self.client.submit(run_chunk, kernel, config, problem, a, b, pure=False,
                                      key=f"stackopt-chunk-{a}-{b}-{tag}"): (a, b)
                   for a, b in tasks}
        try:
            for fut in as_completed(list(futures)):
                a, b = futures[fut]
                yield a, b, fut.result()
        finally:
            self.client.cancel(list(futures))


Executor = SerialExecutor | ProcessExecutor | DaskExecutor


def check_executor(executor: str, scheduler: str | None, workers: int | None) -> None:
    """Validate the executor options (before anything is started or written).

    An option the chosen executor would not use is an error, never silently dropped:
    ``scheduler`` needs ``dask``; ``workers`` needs ``processes`` or a dask LocalCluster
    (a scheduler's cluster has its own workers).

    Parameters
    ----------
    executor : str
        One of ``EXECUTORS``.
    scheduler : str or None
        A dask scheduler address.
    workers : int or None
        Worker processes.

    Raises
    ------
    GameError
        One line naming the option and the fault.
    StackoptError
        If ``dask`` is asked and dask.distributed is not installed.
    """
    if executor not in EXECUTORS:
        raise GameError(f"executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if workers is not None and workers < 1:
        raise GameError(f"workers must be >= 1, got {workers}")
    if scheduler is not None and executor != "dask":
        raise GameError(f"scheduler is only used by the dask executor, got executor "
                        f"{executor!r}")
    if workers is not None and executor == "serial":
        raise GameError("workers is only used by the processes and dask executors, got "
                        "executor 'serial'")
    if workers is not None and scheduler is not None:
        raise GameError("workers sizes a dask LocalCluster and is not used with a scheduler "
                        "(its cluster has its own workers)")
    if executor == "dask":
        import importlib.util

        missing = [m for m in ("dask", "distributed") if importlib.util.find_spec(m) is None]
        if missing:
            raise StackoptError(f"executor 'dask' needs {', '.join(missing)} "
                                f"(pip install 'stackopt[dask]')")


def make_executor(executor: str, scheduler: str | None, workers: int | None) -> Executor:
    """Start the executor (connects to / starts the dask cluster).

    Parameters
    ----------
    executor, scheduler, workers
        As for :func:`check_executor`.

    Returns
    -------
    SerialExecutor, ProcessExecutor or DaskExecutor
        A context manager with ``map(kernel, config, problem, tasks)``.
    """
    check_executor(executor, scheduler, workers)
    if executor == "processes":
        return ProcessExecutor(workers)
    if executor == "dask":
        return DaskExecutor(scheduler, workers)
    return SerialExecutor()
