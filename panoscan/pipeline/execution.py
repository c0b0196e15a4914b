"""Run independent tasks in this process, a local process pool, or on a Dask cluster.

The generator's scenes are pure functions of (config, index), so how they are scheduled never changes
what they contain. Results are yielded as tasks finish; a task that raises inside a worker is returned as a
failure record by the task function itself, so a pool only breaks when a worker process dies.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from panoscan.errors import MissingDependencyError, PanoScanError

__all__ = ["Executor", "WorkerDied", "run_tasks", "worker_threads", "limit_threads", "threads_limited",
           "current_threads"]


@dataclass(frozen=True)
class Executor:
    """Where tasks run.

    Attributes:
        workers: local worker processes (1 = in this process, no pool).
        scheduler: a Dask scheduler address (``tcp://host:8786``) or ``local:K`` to start a LocalCluster of K
            single-threaded worker processes; None = no Dask.
    """

    workers: int = 1
    scheduler: str | None = None

    def __post_init__(self) -> None:
        if int(self.workers) < 1:
            raise PanoScanError(f"--workers must be >= 1, got {self.workers}")
        if self.scheduler is not None and not self.scheduler.strip():
            raise PanoScanError("--scheduler must be an address or local:K")

    @property
    def parallelism(self) -> int:
        """How many tasks run at once (for Dask addresses, unknown until connected: 1)."""
        if self.scheduler and self.scheduler.startswith("local:"):
            return _local_k(self.scheduler)
        return int(self.workers) if not self.scheduler else 1


class WorkerDied(PanoScanError):
    """A worker process ended without returning (killed, out of memory, crashed)."""


def _local_k(spec: str) -> int:
    try:
        k = int(spec.split(":", 1)[1])
    except ValueError:
        raise PanoScanError(f"--scheduler local:K needs an integer K, got {spec!r}") from None
    if k < 1:
        raise PanoScanError(f"--scheduler local:K needs K >= 1, got {spec!r}")
    return k


def worker_threads(parallel_tasks: int) -> int:
    """Threads each task may use so that ``parallel_tasks`` of them share this machine's cores."""
    return max(1, (os.cpu_count() or 1) // max(1, parallel_tasks))


def limit_threads(n: int) -> None:
    """Set the thread count of the numeric libraries in this (worker) process; call at run time only."""
    try:
        import numba

        numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
    except ImportError:  # pragma: no cover - numba is a core dependency
        pass
    try:
        import cv2

        cv2.setNumThreads(n)
    except ImportError:  # pragma: no cover
        pass


def current_threads() -> int:
    """The numba thread count of this thread (what the simulator and the remap renderer use)."""
    import numba

    return int(numba.get_num_threads())


@contextlib.contextmanager
def threads_limited(n: int) -> Iterator[None]:
    """Run the block with the numeric libraries limited to ``n`` threads (:func:`limit_threads`), then restore."""
    import cv2
    import numba

    before = (current_threads(), cv2.getNumThreads())
    limit_threads(n)
    try:
        yield
    finally:
        numba.set_num_threads(before[0])
        cv2.setNumThreads(before[1])


_interrupted = [False]


def _on_sigint(signum: int, frame: Any) -> None:  # noqa: ARG001 - the signal module's handler signature
    _interrupted[0] = True
    raise KeyboardInterrupt


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """Make Ctrl-C stop the work inside even when its first KeyboardInterrupt is lost.

    Python raises KeyboardInterrupt wherever the main thread is at that moment; inside a weakref callback or
    a ``__del__`` (the garbage collector runs them between scenes) it is printed as "Exception ignored" and
    the run went on to finish every scene (seen in the test suite). Here the handler also records the
    signal, and :func:`check_interrupt` at each chunk and each scene raises it again. A process that
    ignores SIGINT (``nohup``) keeps ignoring it; off the main thread this does nothing.
    """
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGINT) in (
            signal.SIG_IGN, None):
        yield
        return
    previous = signal.signal(signal.SIGINT, _on_sigint)
    _interrupted[0] = False
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        _interrupted[0] = False


def check_interrupt() -> None:
    """Raise KeyboardInterrupt if Ctrl-C came inside :func:`interruptible` (its first raise may be lost)."""
    if _interrupted[0]:
        raise KeyboardInterrupt


def _init_worker(n_threads: int) -> None:
    limit_threads(n_threads)


def run_tasks(fn: Callable[[Any], Any], items: Iterable[Any], executor: Executor) -> Iterator[tuple[Any, Any]]:
    """Run ``fn(item)`` for every item; yield ``(item, result)`` as each finishes.

    A worker that dies yields ``(item, WorkerDied(...))`` for every task that had not finished; the caller
    decides what to record. ``fn`` and the items must be picklable for pools and Dask.
    """
    items = list(items)
    if executor.scheduler:
        yield from _run_dask(fn, items, executor.scheduler)
    elif executor.workers <= 1:
        for item in items:
            check_interrupt()
            yield item, fn(item)
    else:
        yield from _run_pool(fn, items, int(executor.workers))


def _run_pool(fn: Callable[[Any], Any], items: list[Any], workers: int) -> Iterator[tuple[Any, Any]]:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    ctx = mp.get_context("spawn")  # no inherited threads or JIT state: safe with numba, drjit, OpenMP
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                               initargs=(worker_threads(workers),))
    pending = {}
    queue = list(items)
    try:
        while queue or pending:
            while queue and len(pending) < 2 * workers:
                item = queue.pop(0)
                pending[pool.submit(fn, item)] = item
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            check_interrupt()
            for fut in done:
                item = pending.pop(fut)
                try:
                    yield item, fut.result()
                except BrokenProcessPool:
                    died = WorkerDied("a worker process died before finishing this task (killed or out of memory)")
                    yield item, died
                    for other in list(pending.values()) + queue:
                        yield other, died
                    pending.clear()
                    queue.clear()
                    return
    finally:
        for fut in pending:
            fut.cancel()
        pool.shutdown(wait=True, cancel_futures=True)


def _run_dask(fn: Callable[[Any], Any], items: list[Any], scheduler: str) -> Iterator[tuple[Any, Any]]:
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise MissingDependencyError("Dask scheduling needs the dask extra: pip install 'panoscan[dask]'") from exc
    cluster = None
    if scheduler.startswith("local:"):
        k = _local_k(scheduler)
        cluster = LocalCluster(n_workers=k, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
        n_threads = worker_threads(k)
    else:
        try:
            client = Client(scheduler, timeout=30)
        except (OSError, ValueError, TypeError) as exc:
            raise PanoScanError(f"cannot reach the Dask scheduler at {scheduler!r} (expected an address such as "
                                f"tcp://host:8786, or local:K): {exc}") from exc
        n_threads = 1
    try:
        client.run(_init_worker, n_threads)
        futures = {client.submit(fn, item, pure=False): item for item in items}
        for fut in as_completed(futures):
            check_interrupt()
            item = futures[fut]
            try:
                yield item, fut.result()
            except Exception as exc:  # a lost worker surfaces here; the task body catches its own errors
                yield item, WorkerDied(f"Dask task failed outside the scene code: {type(exc).__name__}: {exc}")
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
