"""Where a study's batches run: a local process pool (the default) or a Dask distributed cluster.

Both take batches of points and yield each batch's rows as it finishes, in whatever order. The pool
has one worker process per core, each loading the compiled kernel once; on Dask a worker that dies
loses only its running batches, which the scheduler gives to another worker.
"""

from __future__ import annotations

import math
import multiprocessing
import os
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool

from ..errors import BenchError
from . import worker
from .plan import Point

TARGET_TASK_S = 0.5  # a batch this long keeps scheduling costs small next to a 0.05 s simulation
SIM_S_PER_WALL_S = 200.0  # a rough guess at the kernel's speed, for the batch size only


class WorkerLost(BenchError):
    """A pool worker process died; the points that finished are in the table."""


def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def batch_size(n_points: int, workers: int, duration_s: float) -> int:
    """Points per task: about TARGET_TASK_S of work, but at least four tasks per worker to balance the load."""
    per_point_s = max(duration_s / SIM_S_PER_WALL_S, 1e-3)
    return max(1, min(int(TARGET_TASK_S / per_point_s), math.ceil(n_points / (4 * workers))))


def batches(points: list[Point], size: int) -> list[list[Point]]:
    return [points[i:i + size] for i in range(0, len(points), size)]


class PoolExecutor:
    """concurrent.futures' process pool; workers are spawned (not forked) so they start with no threads."""

    def __init__(self, workers: int | None = None):
        self.workers = workers or cores()
        self.description = f"process pool, {self.workers} workers"
        self._pool: ProcessPoolExecutor | None = None
        self._depth = 0  # opened by a caller, the pool (and its loaded kernels) outlives one study

    def __enter__(self) -> "PoolExecutor":
        if self._depth == 0:
            self._pool = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=worker.pool_worker_start, initargs=(os.getpid(),))
        self._depth += 1
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self._depth -= 1
        if self._depth == 0:
            if exc_type is not None:
                self._terminate_workers()
            self._pool.shutdown(wait=True, cancel_futures=True)

    def _terminate_workers(self) -> None:
        """Stop at once on Ctrl-C or an error: the batches running now would not be collected anyway.

        shutdown() alone waits for every batch already queued to the workers. Python 3.14 has
        ``terminate_workers()``; before it, the processes are only reachable through ``_processes``.
        """
        terminate = getattr(self._pool, "terminate_workers", None)
        if terminate is not None:
            terminate()
            return
        for proc in list((getattr(self._pool, "_processes", None) or {}).values()):
            proc.terminate()

    def run(self, job: worker.Job, work: list[list[Point]]) -> Iterator[list[dict]]:
        futures = [self._pool.submit(worker.run_batch, job, b) for b in work]
        try:
            for fut in as_completed(futures):
                yield fut.result()
        except BrokenProcessPool as err:
            raise WorkerLost(f"a worker process died ({err}); the finished points are in the table: "
                             f"rerun with --resume") from err
        finally:
            for fut in futures:
                fut.cancel()


class InlineExecutor:
    """Every batch in this process, one after the other (``--workers 0``): for a debugger or a profiler."""

    workers = 1
    description = "this process"

    def __enter__(self) -> "InlineExecutor":
        return self

    def __exit__(self, *exc) -> None:
        pass

    def run(self, job: worker.Job, work: list[list[Point]]) -> Iterator[list[dict]]:
        for b in work:
            yield worker.run_batch(job, b)


class DaskExecutor:
    """A dask.distributed cluster at ``address`` (tcp://HOST:PORT); every worker needs this project installed."""

    def __init__(self, address: str, retries: int = 2):
        self.address, self.retries = address, retries
        self._client = None
        self.workers = 0
        self.description = f"dask {address}"
        self._depth = 0

    def __enter__(self) -> "DaskExecutor":
        self._depth += 1
        if self._depth > 1:
            return self
        try:
            from distributed import Client
        except ImportError as err:
            raise BenchError(f"--scheduler needs the distributed package ({err}); pip install distributed") from err
        try:
            self._client = Client(self.address, timeout="10s")
        except (OSError, TimeoutError, ValueError) as err:
            self._depth = 0
            raise BenchError(f"cannot reach the Dask scheduler at {self.address}: {err}; start one with "
                             f"`dask scheduler` or check --scheduler tcp://HOST:PORT") from err
        info = self._client.scheduler_info()
        self.workers = sum(w.get("nthreads", 1) for w in info.get("workers", {}).values()) or 1
        self.description = f"dask {self.address}, {self.workers} worker threads"
        return self

    def __exit__(self, *exc) -> None:
        self._depth -= 1
        if self._depth == 0:
            self._client.close()

    def run(self, job: worker.Job, work: list[list[Point]]) -> Iterator[list[dict]]:
        from distributed import as_completed as dask_completed

        job_future = self._client.scatter(job, broadcast=True, hash=False)
        futures = [self._client.submit(worker.run_batch, job_future, b, pure=False, retries=self.retries)
                   for b in work]
        try:
            for fut in dask_completed(futures):
                yield fut.result()
        finally:
            self._client.cancel(futures)


def executor_for(scheduler: str | None, workers: int | None):
    if scheduler:
        if not scheduler.startswith(("tcp://", "tls://", "inproc://", "ws://", "wss://")):
            raise BenchError(f"expected --scheduler tcp://HOST:PORT, but got '{scheduler}'")
        return DaskExecutor(scheduler)
    if workers is not None and workers < 0:
        raise BenchError(f"expected --workers >= 0 (0: in this process), but got {workers}")
    return InlineExecutor() if workers == 0 else PoolExecutor(workers)
