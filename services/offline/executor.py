"""Where the Monte Carlo blocks run: one interface, two implementations.

An :class:`Executor` takes a function and a list of independent tasks and yields ``(index, result)``
pairs in the order the tasks finish. Callers key every result by its task, so the finishing order
never changes the numbers.

- :class:`ProcessPoolExecutor`: ``jobs`` spawned worker processes on this machine (in this process
  when ``jobs`` is 1 or there is one task): ``swarm experiment``'s default.
- :class:`DaskExecutor`: Dask distributed, on a ``LocalCluster`` of N worker processes (loopback,
  one thread each, no dashboard) or on an existing scheduler (``tcp://HOST:8786``). A worker that
  dies has its tasks rerun elsewhere by the scheduler. Dask is imported only here, and only when a
  ``DaskExecutor`` opens, so ``swarm --help`` does not pay for it.

Both are context managers; :meth:`Executor.close` releases the workers on every exit path.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol, TypeVar, runtime_checkable

T = TypeVar("T")
R = TypeVar("R")

CONNECT_TIMEOUT = 10.0  # [s] to reach an existing scheduler
WAIT_WORKERS = 60.0  # [s] for an existing scheduler to have at least one worker


class ExecutorError(RuntimeError):
    """The executor cannot run tasks (an unreachable scheduler, no workers, tasks lost to dying workers): one line."""


@runtime_checkable
class Executor(Protocol):
    """Runs independent tasks somewhere; see the module docstring."""

    def map_unordered(self, fn: Callable[[T], R], tasks: Sequence[T]) -> Iterator[tuple[int, R]]:
        """``(i, fn(tasks[i]))`` for every task, as they finish. Closing the iterator early
        (an exception, Ctrl-C in the consumer) cancels the tasks not yet done."""
        ...

    @property
    def workers(self) -> int:
        """How many tasks can run at once (for messages)."""
        ...

    def describe(self) -> str:
        """Where the tasks run, for messages: ``2 worker processes``, ``Dask LocalCluster of 2 workers``, ..."""
        ...

    def close(self) -> None: ...

    def __enter__(self) -> "Executor": ...

    def __exit__(self, *exc: object) -> None: ...


class ProcessPoolExecutor:
    """``jobs`` spawned worker processes (fresh interpreters: no inherited state, the same numbers
    as in-process); with ``jobs`` 1, or a single task, the tasks run in this process. The pool is
    started by the first ``map_unordered`` that needs it (with no more workers than tasks) and kept
    until :meth:`close`."""

    def __init__(self, jobs: int | None = None) -> None:
        self.jobs = max(1, jobs if jobs is not None else (os.cpu_count() or 1))
        self._pool: cf.ProcessPoolExecutor | None = None
        self._size = 0

    @property
    def workers(self) -> int:
        return self.jobs

    def describe(self) -> str:
        return f"{self.jobs} worker process{'es' if self.jobs != 1 else ''}" if self.jobs > 1 else "1 process (this one)"

    def map_unordered(self, fn: Callable[[T], R], tasks: Sequence[T]) -> Iterator[tuple[int, R]]:
        if self.jobs == 1 or len(tasks) <= 1:
            for i, task in enumerate(tasks):
                yield i, fn(task)
            return
        if self._pool is None:
            self._size = min(self.jobs, len(tasks))
            self._pool = cf.ProcessPoolExecutor(max_workers=self._size, mp_context=mp.get_context("spawn"))
        futures = {self._pool.submit(fn, t): i for i, t in enumerate(tasks)}
        try:
            for fut in cf.as_completed(futures):
                yield futures[fut], fut.result()
        finally:
            for fut in futures:
                fut.cancel()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self) -> "ProcessPoolExecutor":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def normalize_address(text: str) -> str:
    """A Dask scheduler address: ``tcp://HOST:PORT`` (``tls://`` too); ``HOST:PORT`` means tcp. ValueError otherwise."""
    scheme, sep, rest = text.partition("://")
    if not sep:
        scheme, rest = "tcp", text
    if scheme not in ("tcp", "tls"):
        raise ValueError(f"expected tcp://HOST:PORT, got {text!r}")
    host, colon, port = rest.rpartition(":")
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not colon or not host or not 0 < number < 65536:
        raise ValueError(f"expected tcp://HOST:PORT, got {text!r}")
    return f"{scheme}://{host}:{number}"


def quiet_worker_log() -> object:
    """A Dask worker plugin that puts each worker's own loggers at ERROR (a class made here, so that
    importing this module does not import Dask; cloudpickle sends it to the workers by value)."""
    from distributed import WorkerPlugin

    class QuietWorkerLog(WorkerPlugin):
        def setup(self, worker: object) -> None:
            import logging

            logging.getLogger("distributed.worker").setLevel(logging.ERROR)

    return QuietWorkerLog()


class DaskExecutor:
    """Tasks on Dask distributed: a ``LocalCluster`` of ``n_workers`` processes (one thread each,
    127.0.0.1, no dashboard) or, with ``address``, an existing scheduler and its workers.

    The workers import the task functions by name: on an existing cluster they need this project
    installed (the same version); started with ``DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False``
    they run the blocks about 20 % faster (no statistical profiler, as on the LocalCluster).
    Opened by ``with`` (or :meth:`open`); :meth:`close` shuts a LocalCluster down and disconnects
    from a scheduler.
    """

    def __init__(self, address: str | None = None, n_workers: int | None = None, *,
                 connect_timeout: float = CONNECT_TIMEOUT, wait_workers: float = WAIT_WORKERS) -> None:  # fmt: skip
        if address is not None and n_workers is not None:
            raise ValueError("give a scheduler address or a number of local workers, not both")
        self.address = None if address is None else normalize_address(address)
        self.n_workers = max(1, n_workers if n_workers is not None else (os.cpu_count() or 1))
        self.connect_timeout = connect_timeout
        self.wait_workers = wait_workers
        self.client: Any = None
        self.cluster: Any = None

    def open(self) -> "DaskExecutor":
        if self.client is not None:
            return self
        import logging

        import dask
        from distributed import Client, LocalCluster

        # the cluster's own INFO chatter (scheduler and workers starting, closing) is not the command's output
        for name in ("distributed", "distributed.scheduler", "distributed.nanny", "distributed.worker", "distributed.core"):
            logging.getLogger(name).setLevel(logging.WARNING)
        try:
            if self.address is None:
                # the workers' statistical profiler samples the task thread's stack every 10 ms, under the
                # GIL: a block runs about 20 % slower with it, and without a dashboard nobody sees a profile
                with dask.config.set({"distributed.worker.profile.enabled": False}):
                    self.cluster = LocalCluster(
                        n_workers=self.n_workers,
                        threads_per_worker=1,
                        processes=True,
                        host="127.0.0.1",
                        dashboard_address=None,
                        # no dashboard; the scheduler's small HTTP server (health, metrics) on a free loopback
                        # port rather than 8787, which another cluster may hold (and a warning say so)
                        scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"},
                    )
                self.client = Client(self.cluster)
                # the worker processes' own log: the cancelled tasks of an interrupted run are no news (worker
                # deaths and restarts are the nannies' log, in this process: still said)
                self.client.register_plugin(quiet_worker_log(), name="swarm-quiet-worker-log")
            else:
                try:
                    self.client = Client(self.address, timeout=self.connect_timeout)
                except (OSError, TimeoutError) as exc:
                    raise ExecutorError(f"cannot reach the Dask scheduler at {self.address}: {exc}") from None
                try:
                    self.client.wait_for_workers(1, timeout=self.wait_workers)
                except (TimeoutError, OSError):
                    raise ExecutorError(f"the Dask scheduler at {self.address} has no workers after {self.wait_workers:g} s") from None
        except BaseException:
            self.close()
            raise
        return self

    @property
    def workers(self) -> int:
        if self.client is None:
            return self.n_workers if self.address is None else 0
        return len(self.client.nthreads())

    def describe(self) -> str:
        n = self.workers
        where = f"Dask scheduler {self.address}" if self.address else "Dask LocalCluster (127.0.0.1)"
        return f"{where}, {n} worker{'s' if n != 1 else ''}"

    def worker_pids(self) -> dict[str, int]:
        """{worker address: process id} of the workers now connected."""
        return dict(self.client.run(os.getpid))

    def map_unordered(self, fn: Callable[[T], R], tasks: Sequence[T]) -> Iterator[tuple[int, R]]:
        from distributed import KilledWorker, as_completed

        self.open()
        # pure=False: every task is computed, never matched with another client's equal-looking one;
        # submission order is the scheduler's priority order (the caller orders the tasks)
        futures = [self.client.submit(fn, t, pure=False) for t in tasks]
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for fut in as_completed(futures):
                try:
                    result = fut.result()
                except KilledWorker as exc:
                    raise ExecutorError(f"a task was lost with every worker that ran it: {exc}") from None
                except ImportError as exc:  # raised on a worker: the project is not installed where it runs
                    raise ExecutorError(f"the Dask workers cannot import the tasks ({exc}): install this project, the same version, where they run") from None
                i = index[fut.key]
                futures[i] = None  # type: ignore[call-overload]  # nothing left to cancel for this one
                fut.release()
                yield i, result
        finally:
            pending = [f for f in futures if f is not None and not f.done()]
            if pending and self.client is not None:
                try:
                    self.client.cancel(pending)
                except Exception:  # noqa: BLE001 - closing anyway
                    pass

    def close(self) -> None:
        client, cluster = self.client, self.cluster
        self.client = self.cluster = None
        try:
            if client is not None:
                client.close()
        finally:
            if cluster is not None:
                cluster.close()

    def __enter__(self) -> "DaskExecutor":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()
