"""Executors for parameter sweeps: the same ``map`` on one process, a process pool or a Dask cluster.

A sweep (over observables, horizons, seeds, ...) is a list of independent items and one
function. :func:`get_executor` returns an object whose :meth:`Executor.map` applies the function
to every item and returns the results *in item order*, with a tqdm progress bar, whichever
kind ran it:

``"sequential"``
    In this process, one item after the other (debugging, tiny sweeps, the reference).
``"process"``
    A :class:`concurrent.futures.ProcessPoolExecutor` with the ``spawn`` start method, which
    behaves the same on Linux, macOS and Windows and is safe next to threaded BLAS. The function
    and the items must be picklable: a function defined at the top level of an importable
    module (not a lambda, not a closure, not in ``__main__`` of an interactive session), and a
    script that creates the pool needs the usual ``if __name__ == "__main__":`` guard.
``"dask"``
    A ``dask.distributed`` cluster (the ``dist`` extra): a scheduler address such as
    ``"tcp://10.0.0.5:8786"``, an existing ``Client`` or ``LocalCluster``, or, when no
    scheduler is given, a ``LocalCluster`` started for this executor and closed with it.

The studies hand their work over as *tasks*: picklable objects (frozen dataclasses) with a
``run()`` method that carry everything the work needs (:class:`Task`); :func:`run_tasks` runs
a list of them on an executor, or in this process, and returns the results in task order.

Determinism: results are identical bit for bit across the three kinds because every call
runs with the same number of BLAS threads (``blas_threads``, default 1, set with
threadpoolctl; OpenBLAS sums in a different order with 2 threads than with 1, which changes
the last bits of a Gram matrix). Seeds belong in the items, never in global state.

``import koopmpc`` does not import this module's optional dependencies; Dask is imported only
when a ``"dask"`` executor is created.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from typing import Any, Literal, Protocol, TypeVar

from koopmpc._validation import positive_int
from koopmpc.errors import KoopmpcError, require

T = TypeVar("T")
R = TypeVar("R")
R_co = TypeVar("R_co", covariant=True)

ExecutorKind = Literal["sequential", "process", "dask"]


def _call_with_blas_threads(fn: Callable[[T], R], item: T, blas_threads: int | None) -> R:
    """Apply ``fn`` to ``item`` with ``blas_threads`` BLAS threads (top level: picklable)."""
    if blas_threads is None:
        return fn(item)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl ships with scipy's usual stacks
        return fn(item)
    with threadpool_limits(limits=blas_threads, user_api="blas"):
        return fn(item)


def _check_picklable(fn: Callable[..., Any]) -> None:
    """Fail early, with a useful message, for functions worker processes cannot import."""
    import pickle

    try:
        pickle.dumps(fn)
    except (pickle.PicklingError, AttributeError, TypeError) as exc:
        raise KoopmpcError(
            f"fn = {getattr(fn, '__qualname__', fn)!r} cannot be sent to worker processes ({exc}); use a "
            "function defined at the top level of an importable module (not a lambda or a nested function)"
        ) from exc


def _progress(total: int, desc: str | None, enabled: bool) -> Any:
    from tqdm.auto import tqdm

    # disable=None hides the bar when stderr is not a terminal (logs, CI)
    return tqdm(total=total, desc=desc, unit="item", disable=None if enabled else True)


class Executor:
    """Common interface: ``map(fn, items, *, desc=None) -> list`` in item order.

    Use as a context manager (or call :meth:`close`) to release worker processes.

    Attributes
    ----------
    kind : str
        ``"sequential"``, ``"process"`` or ``"dask"``.
    n_workers : int
        Number of items processed at the same time.
    blas_threads : int or None
        BLAS threads per call (None: leave the BLAS library's setting alone).
    progress : bool
        Whether :meth:`map` shows a tqdm bar (only on a terminal).
    """

    kind: str = "abstract"

    def __init__(self, *, blas_threads: int | None = 1, progress: bool = True) -> None:
        self.blas_threads = None if blas_threads is None else positive_int(blas_threads, "blas_threads")
        self.progress = bool(progress)

    @property
    def n_workers(self) -> int:
        """Items processed concurrently."""
        return 1

    def map(self, fn: Callable[[T], R], items: Iterable[T], *, desc: str | None = None) -> list[R]:
        """Apply ``fn`` to every item; results in the order of ``items``.

        Parameters
        ----------
        fn : callable
            A function of one argument. For ``"process"`` and ``"dask"`` it must be picklable
            (defined at the top level of an importable module).
        items : iterable
            The sweep's items (materialised into a list first).
        desc : str, optional
            Label of the progress bar.

        Returns
        -------
        list
            ``[fn(item) for item in items]``.

        Raises
        ------
        Exception
            The first exception raised by ``fn`` (in completion order) is re-raised; items not
            yet started are cancelled.
        """
        raise NotImplementedError

    def close(self) -> None:
        """Release workers this executor started (a no-op for borrowed ones)."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_workers={self.n_workers}, blas_threads={self.blas_threads})"


class SequentialExecutor(Executor):
    """Runs every item in this process, in order (the reference for the other kinds)."""

    kind = "sequential"

    def map(self, fn: Callable[[T], R], items: Iterable[T], *, desc: str | None = None) -> list[R]:
        items = list(items)
        out: list[R] = []
        with _progress(len(items), desc, self.progress) as bar:
            for item in items:
                out.append(_call_with_blas_threads(fn, item, self.blas_threads))
                bar.update(1)
        return out


class ProcessExecutor(Executor):
    """A pool of worker processes (``spawn`` start method by default).

    Parameters
    ----------
    max_workers : int, optional
        Worker processes; default ``os.cpu_count()``.
    start_method : {"spawn", "forkserver", "fork"}
        Multiprocessing start method. ``spawn`` is the portable, thread-safe default.
    blas_threads, progress
        See :class:`Executor`.

    Notes
    -----
    The pool is created on the first :meth:`map` and reused until :meth:`close`, so several
    sweeps share the start-up cost (about a second for ``spawn`` workers importing numpy).
    """

    kind = "process"

    def __init__(
        self,
        max_workers: int | None = None,
        *,
        start_method: str = "spawn",
        blas_threads: int | None = 1,
        progress: bool = True,
    ) -> None:
        super().__init__(blas_threads=blas_threads, progress=progress)
        self.max_workers = (os.cpu_count() or 1) if max_workers is None else positive_int(max_workers, "max_workers")
        if start_method not in multiprocessing.get_all_start_methods():
            raise KoopmpcError(
                f"start_method must be one of {multiprocessing.get_all_start_methods()}, got {start_method!r}"
            )
        self.start_method = start_method
        self._pool: ProcessPoolExecutor | None = None

    @property
    def n_workers(self) -> int:
        return self.max_workers

    def _get_pool(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                max_workers=self.max_workers, mp_context=multiprocessing.get_context(self.start_method)
            )
        return self._pool

    def map(self, fn: Callable[[T], R], items: Iterable[T], *, desc: str | None = None) -> list[R]:
        items = list(items)
        if not items:
            return []
        _check_picklable(fn)
        pool = self._get_pool()
        futures: list[Future[R]] = [
            pool.submit(_call_with_blas_threads, fn, item, self.blas_threads) for item in items
        ]
        index = {f: i for i, f in enumerate(futures)}
        out: list[Any] = [None] * len(items)
        try:
            with _progress(len(items), desc, self.progress) as bar:
                for f in as_completed(futures):
                    out[index[f]] = f.result()
                    bar.update(1)
        except BaseException:
            for f in futures:
                f.cancel()
            raise
        return out

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class DaskExecutor(Executor):
    """Items as tasks on a ``dask.distributed`` cluster.

    Parameters
    ----------
    scheduler : str, Client, LocalCluster (or any cluster object), optional
        Where to run. A string is a scheduler address (``"tcp://host:8786"``); a ``Client`` is
        used as it is and left open; a cluster gets a new ``Client`` that :meth:`close`
        closes. None starts a ``LocalCluster`` of ``max_workers`` single-threaded worker
        processes, closed by :meth:`close`.
    max_workers : int, optional
        Workers of the LocalCluster started when ``scheduler`` is None (default: CPU count).
    blas_threads, progress
        See :class:`Executor`.

    Notes
    -----
    Bit-identical results need worker *processes* (the default LocalCluster, ``dask worker``
    on the command line). Threaded workers (``LocalCluster(processes=False)``) share one BLAS
    thread pool, whose limit threadpoolctl can only set process-wide, so concurrent tasks may
    run with different thread counts and differ in the last bits.
    """

    kind = "dask"

    def __init__(
        self,
        scheduler: Any = None,
        *,
        max_workers: int | None = None,
        blas_threads: int | None = 1,
        progress: bool = True,
    ) -> None:
        super().__init__(blas_threads=blas_threads, progress=progress)
        distributed = require("distributed", "dist", "the 'dask' executor")
        self._owned: list[Any] = []
        if scheduler is None:
            workers = (os.cpu_count() or 1) if max_workers is None else positive_int(max_workers, "max_workers")
            cluster = distributed.LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None
            )
            self._owned.append(cluster)
            self.client = distributed.Client(cluster)
            self._owned.insert(0, self.client)
        elif isinstance(scheduler, distributed.Client):
            self.client = scheduler
        elif isinstance(scheduler, str) or hasattr(scheduler, "scheduler_address"):
            self.client = distributed.Client(scheduler)
            self._owned.append(self.client)
        else:
            raise KoopmpcError(
                "scheduler must be a scheduler address (str), a dask.distributed Client, a cluster "
                f"such as LocalCluster, or None; got {type(scheduler).__name__}"
            )

    @property
    def n_workers(self) -> int:
        info = self.client.scheduler_info()
        threads = sum(w.get("nthreads", 1) for w in info.get("workers", {}).values())
        return max(int(threads), 1)

    def map(self, fn: Callable[[T], R], items: Iterable[T], *, desc: str | None = None) -> list[R]:
        from distributed import as_completed as dask_as_completed

        items = list(items)
        if not items:
            return []
        # pure=False: items are not hashed for de-duplication (they may be large arrays)
        futures = self.client.map(
            _call_with_blas_threads, [fn] * len(items), items, [self.blas_threads] * len(items), pure=False
        )
        try:
            with _progress(len(items), desc, self.progress) as bar:
                for _ in dask_as_completed(futures):
                    bar.update(1)
            return list(self.client.gather(futures))
        except BaseException:
            self.client.cancel(futures)
            raise

    def close(self) -> None:
        for obj in self._owned:
            obj.close()
        self._owned = []


def get_executor(
    kind: ExecutorKind | Executor = "process",
    *,
    max_workers: int | None = None,
    scheduler: Any = None,
    blas_threads: int | None = 1,
    progress: bool = True,
) -> Executor:
    """Return an executor whose ``map(fn, items, *, desc=None)`` runs a sweep.

    Parameters
    ----------
    kind : {"process", "sequential", "dask"} or Executor
        Where the items run (see the module docstring). An :class:`Executor` is returned as
        it is.
    max_workers : int, optional
        Worker processes for ``"process"`` (and for the LocalCluster ``"dask"`` starts when no
        scheduler is given). Default: the CPU count.
    scheduler : str, Client or LocalCluster, optional
        The Dask cluster for ``kind="dask"``; giving one with another kind is an error.
    blas_threads : int or None
        BLAS threads per item (default 1: identical results on every kind, no
        oversubscription when several items run at once). None leaves BLAS alone.
    progress : bool
        Show a tqdm bar on a terminal.

    Returns
    -------
    Executor

    Examples
    --------
    >>> from koopmpc.parallel import get_executor
    >>> with get_executor("sequential", progress=False) as ex:
    ...     ex.map(abs, [-2, 1, -3])
    [2, 1, 3]
    """
    if isinstance(kind, Executor):
        return kind
    if scheduler is not None and kind != "dask":
        raise KoopmpcError(f"scheduler is only used with kind='dask', got kind={kind!r}")
    if kind == "sequential":
        return SequentialExecutor(blas_threads=blas_threads, progress=progress)
    if kind == "process":
        return ProcessExecutor(max_workers, blas_threads=blas_threads, progress=progress)
    if kind == "dask":
        return DaskExecutor(scheduler, max_workers=max_workers, blas_threads=blas_threads, progress=progress)
    raise KoopmpcError(f"kind must be 'sequential', 'process' or 'dask', got {kind!r}")



class Task(Protocol[R_co]):
    """One unit of a study's parallel work: a picklable object (a frozen dataclass) with ``run()``.

    Everything the work needs is in its fields (models, arms, seeds), so it runs the same in
    this process, a worker process or on a Dask worker.
    """

    def run(self) -> R_co:
        """Do the work; the result must be picklable."""
        ...


def run_task(task: Task[R]) -> R:
    """``task.run()`` (top level, so that every executor can send it to workers)."""
    return task.run()


def run_tasks(tasks: Iterable[Task[R]], executor: Executor | None = None, *, desc: str | None = None) -> list[R]:
    """Run every task on ``executor`` (in this process when None); results in task order.

    Parameters
    ----------
    tasks : iterable of Task
        Picklable objects with ``run()``.
    executor : Executor, optional
        From :func:`get_executor`. None runs the tasks here, one after the other, with one BLAS
        thread as in the workers (the same numbers either way) and no progress bar.
    desc : str, optional
        Label of the executor's progress bar.

    Returns
    -------
    list
        ``[task.run() for task in tasks]``.

    Examples
    --------
    >>> from dataclasses import dataclass
    >>> @dataclass(frozen=True)
    ... class Square:
    ...     x: int
    ...     def run(self) -> int:
    ...         return self.x * self.x
    >>> run_tasks([Square(2), Square(3)])
    [4, 9]
    """
    if executor is None:
        with SequentialExecutor(progress=False) as sequential:
            return sequential.map(run_task, tasks, desc=desc)
    return executor.map(run_task, tasks, desc=desc)

__all__ = [
    "DaskExecutor",
    "Executor",
    "ExecutorKind",
    "ProcessExecutor",
    "SequentialExecutor",
    "Task",
    "get_executor",
    "run_task",
    "run_tasks",
]
