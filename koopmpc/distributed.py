"""Out-of-core and parallel HDMD: partial normal-equation sums on workers, merged, solved once.

The normal equations of Hankel DMD (paper, eq. ABdefinition) are sums over snapshot pairs
(:class:`koopmpc.fit.HDMDAccumulator`), so disjoint sets of pairs can be summed anywhere and
added (:meth:`HDMDAccumulator.merge`). :func:`fit_hdmd_distributed` cuts the recording into
*windows*, each owning a contiguous range of pairs ``t in [a, b)`` of one episode, ships every
window with the ``offset`` rows of history its first lifted state needs and the one row its
last ``z_{t+1}`` needs (rows ``[a - offset, b + 1)``), sums each window's pairs on a worker and
merges the partial sums in window order. Because a window's pairs are exactly the pairs of
those rows, nothing is counted twice or lost at a window boundary, and the model equals
:func:`koopmpc.fit_hdmd` on the same data up to floating-point rounding of the sums.

Three kinds of input:

- a :class:`Dataset` or a list of them (episodes): long episodes are cut into windows, short
  ones grouped, so the tasks are balanced;
- a list of paths to Dataset files (:meth:`Dataset.save`): each worker loads its own file, so
  the client never holds the data;
- a Dask array ``y`` of shape ``(T, p)`` chunked along time, with ``u`` ``(T, m)`` (Dask or
  NumPy) and ``dt``: one window per chunk of ``y``, sliced lazily so that with a Dask executor
  each worker reads only its chunk and the overlap rows from its neighbour.
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from koopmpc._validation import as_array, positive_float, positive_int
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.fit import HDMDAccumulator
from koopmpc.model import KoopmanModel
from koopmpc.observables import DEFAULT_CHUNK_ROWS, Observable
from koopmpc.parallel import Executor, _call_with_blas_threads, _progress, get_executor

#: smallest number of snapshot pairs per task chosen automatically (smaller tasks cost more in
#: scheduling and in shipping the O(n^2) partial sums back than they save)
MIN_PARTITION_ROWS = 2048


@dataclass(frozen=True)
class _FitSpec:
    """What every worker needs to build an accumulator (small, picklable)."""

    observables: Observable
    n_outputs: int
    n_inputs: int
    dt: float
    exploit_structure: bool
    chunk_rows: int

    def new(self) -> HDMDAccumulator:
        return HDMDAccumulator(self.observables, self.n_outputs, self.n_inputs, self.exploit_structure)


@dataclass(frozen=True)
class _ArrayTask:
    """Windows ``(y rows, u rows)`` of episodes; each window's pairs are all its own."""

    spec: _FitSpec
    windows: tuple[tuple[np.ndarray, np.ndarray], ...]


@dataclass(frozen=True)
class _FileTask:
    """One Dataset file, loaded on the worker."""

    spec: _FitSpec
    path: str


def _accumulate(task: _ArrayTask | _FileTask) -> HDMDAccumulator:
    """Partial HDMD sums of one task (runs on a worker; top level so it pickles)."""
    spec = task.spec
    acc = spec.new()
    if isinstance(task, _FileTask):
        data = Dataset.load(task.path)
        if not np.isclose(data.dt, spec.dt, rtol=1e-9, atol=0.0):
            raise KoopmpcError(f"file {task.path!r} has dt = {data.dt}; expected {spec.dt} like the first file")
        acc.add_dataset(data, chunk_rows=spec.chunk_rows)
        return acc
    for y, u in task.windows:
        acc.add_dataset(Dataset(y, u, spec.dt), chunk_rows=spec.chunk_rows)
    return acc


def _accumulate_window(y: np.ndarray, u: np.ndarray, spec: _FitSpec, blas_threads: int | None) -> HDMDAccumulator:
    """Partial sums of one window given as arrays (the Dask-array path)."""
    task = _ArrayTask(spec, ((np.asarray(y), np.asarray(u)),))
    return _call_with_blas_threads(_accumulate, task, blas_threads)


def _merge_two(first: HDMDAccumulator, second: HDMDAccumulator) -> HDMDAccumulator:
    """``first + second`` without modifying either (Dask may hold on to its inputs)."""
    return copy.deepcopy(first).merge(second)


def _pair_windows(n_rows: int, offset: int, partition_rows: int) -> Iterator[tuple[int, int]]:
    """Row ranges ``[a - offset, b + 1)`` of windows owning pairs ``[a, b)`` of one episode."""
    for a in range(offset, n_rows - 1, partition_rows):
        b = min(a + partition_rows, n_rows - 1)
        yield a - offset, b + 1


def fit_hdmd_distributed(
    data: Dataset | Sequence[Dataset] | Sequence[str | Path] | Any,
    observables: Observable,
    *,
    u: Any = None,
    dt: float | None = None,
    executor: Executor | str | None = None,
    partition_rows: int | None = None,
    rcond: float | None = None,
    ridge: float = 0.0,
    chunk_rows: int = DEFAULT_CHUNK_ROWS,
    exploit_structure: bool = True,
) -> KoopmanModel:
    """Hankel DMD with the normal-equation sums computed in parallel or out of core.

    Parameters
    ----------
    data : Dataset, sequence of Dataset, sequence of paths, or dask array of shape (T, p)
        The training data (see the module docstring). Paths name files written by
        :meth:`Dataset.save`. A Dask array holds the outputs ``y`` of one episode, chunked
        along time (axis 0); it needs ``u`` and ``dt``.
    observables : Observable
        The lifting, e.g. ``Delays(10)``.
    u : dask or numpy array of shape (T, m), optional
        Inputs, with a Dask array ``data`` only.
    dt : float, optional
        Sample period in seconds, with a Dask array ``data`` only.
    executor : Executor or {"sequential", "process", "dask"}, optional
        Where the partial sums are computed (:func:`koopmpc.parallel.get_executor`); an
        executor created here from a name is closed before returning. Default: sequential,
        except that a Dask array uses the active ``dask.distributed`` client if there is one.
    partition_rows : int, optional
        Snapshot pairs per task for Dataset input (default: about four tasks per worker, at
        least :data:`MIN_PARTITION_ROWS`). Ignored for files (one task per file) and Dask
        arrays (one task per chunk of ``y``).
    rcond, ridge, chunk_rows, exploit_structure
        As in :func:`koopmpc.fit_hdmd`.

    Returns
    -------
    KoopmanModel
        The model :func:`koopmpc.fit_hdmd` would fit on the same data; ``fit_info`` also
        holds ``"n_tasks"`` and ``"executor"``.

    Raises
    ------
    KoopmpcError
        On bad arguments (inconsistent episodes, missing ``u``/``dt`` with a Dask array, ...)
        and the errors of :meth:`HDMDAccumulator.solve`.

    Warns
    -----
    NumericalWarning
        When pairs were dropped for NaN, or the regression is rank deficient.

    Examples
    --------
    >>> import numpy as np
    >>> from koopmpc import Dataset, Delays, fit_hdmd
    >>> rng = np.random.default_rng(0)
    >>> data = Dataset(rng.normal(size=(500, 2)), rng.normal(size=(500, 1)), dt=0.1)
    >>> model = fit_hdmd_distributed(data, Delays(2), executor="sequential", partition_rows=100)
    >>> bool(np.allclose(model.A, fit_hdmd(data, Delays(2)).A, atol=1e-10))
    True
    """
    if not isinstance(observables, Observable):
        raise KoopmpcError(f"observables must be a koopmpc Observable, got {type(observables).__name__}")
    chunk_rows = positive_int(chunk_rows, "chunk_rows")
    if _is_dask_array(data):
        return _fit_dask_array(
            data, u, dt, observables, executor, rcond=rcond, ridge=ridge, chunk_rows=chunk_rows,
            exploit_structure=exploit_structure,
        )
    if u is not None or dt is not None:
        raise KoopmpcError("u and dt are only given with a Dask array of outputs; a Dataset carries its own")
    ex, owned = _resolve_executor(executor)
    try:
        if isinstance(data, (str, Path)):
            data = [data]
        if isinstance(data, Dataset):
            data = [data]
        items = list(data)
        if not items:
            raise KoopmpcError("data must hold at least one Dataset or path, got none")
        tasks: Sequence[_ArrayTask | _FileTask]
        if all(isinstance(d, (str, Path)) for d in items):
            tasks, spec = _file_tasks(items, observables, exploit_structure, chunk_rows)
        elif all(isinstance(d, Dataset) for d in items):
            tasks, spec = _dataset_tasks(
                items, observables, exploit_structure, chunk_rows, partition_rows, ex.n_workers
            )
        else:
            kinds = sorted({type(d).__name__ for d in items})
            raise KoopmpcError(f"data must be Datasets or paths (not a mixture), got {kinds}")
        acc = _run_tasks(tasks, ex)
    finally:
        if owned:
            ex.close()
    return _solve(acc, spec, ex.kind, len(tasks), rcond=rcond, ridge=ridge)


def _resolve_executor(executor: Executor | str | None) -> tuple[Executor, bool]:
    if executor is None:
        return get_executor("sequential", progress=False), True
    if isinstance(executor, Executor):
        return executor, False
    if isinstance(executor, str):
        return get_executor(executor), True  # type: ignore[arg-type]
    raise KoopmpcError(f"executor must be an Executor, a kind name or None, got {type(executor).__name__}")


def _dataset_tasks(
    datasets: list[Dataset],
    observables: Observable,
    exploit_structure: bool,
    chunk_rows: int,
    partition_rows: int | None,
    n_workers: int,
) -> tuple[list[_ArrayTask], _FitSpec]:
    first = datasets[0]
    for i, d in enumerate(datasets[1:], start=1):
        if d.n_outputs != first.n_outputs or d.n_inputs != first.n_inputs:
            raise KoopmpcError(
                f"data[{i}] has {d.n_outputs} outputs and {d.n_inputs} inputs; expected "
                f"{first.n_outputs} and {first.n_inputs} like data[0]"
            )
        if not np.isclose(d.dt, first.dt, rtol=1e-9, atol=0.0):
            raise KoopmpcError(f"data[{i}].dt = {d.dt} differs from data[0].dt = {first.dt}")
    spec = _FitSpec(observables, first.n_outputs, first.n_inputs, first.dt, exploit_structure, chunk_rows)
    off = observables.offset
    episodes = [(y, u) for d in datasets for y, u in d.iter_arrays()]
    total_pairs = sum(max(y.shape[0] - off - 1, 0) for y, _ in episodes)
    if partition_rows is None:
        partition_rows = max(math.ceil(total_pairs / (4 * n_workers)), MIN_PARTITION_ROWS)
    else:
        partition_rows = positive_int(partition_rows, "partition_rows")
    tasks: list[_ArrayTask] = []
    group: list[tuple[np.ndarray, np.ndarray]] = []
    group_pairs = 0
    for y, u in episodes:
        for r0, r1 in _pair_windows(y.shape[0], off, partition_rows):
            pairs = r1 - r0 - off - 1
            if group and group_pairs + pairs > partition_rows:
                tasks.append(_ArrayTask(spec, tuple(group)))
                group, group_pairs = [], 0
            group.append((y[r0:r1], u[r0:r1]))
            group_pairs += pairs
    if group:
        tasks.append(_ArrayTask(spec, tuple(group)))
    return tasks, spec


def _file_tasks(
    paths: list[str | Path], observables: Observable, exploit_structure: bool, chunk_rows: int
) -> tuple[list[_FileTask], _FitSpec]:
    # the first file's header fixes p, m and dt; workers check theirs against it
    head = Dataset.load(paths[0])
    spec = _FitSpec(observables, head.n_outputs, head.n_inputs, head.dt, exploit_structure, chunk_rows)
    for i, pth in enumerate(paths):
        if not Path(pth).is_file():
            raise KoopmpcError(f"data[{i}] = {str(pth)!r} is not a file")
    return [_FileTask(spec, str(Path(p).resolve())) for p in paths], spec


def _run_tasks(tasks: Sequence[_ArrayTask | _FileTask], ex: Executor) -> HDMDAccumulator | None:
    """Partial sums of every task, added in task order (so every executor gives the same sums)."""
    if ex.kind == "dask":
        client = ex.client  # type: ignore[attr-defined]
        # scatter first: the arrays go straight to the workers instead of into the task graph
        data = client.scatter(list(tasks))
        parts = client.map(
            _call_with_blas_threads, [_accumulate] * len(tasks), data, [ex.blas_threads] * len(tasks),
            pure=False,
        )
        return _dask_fold(parts, ex)
    acc: HDMDAccumulator | None = None
    batch = 4 * ex.n_workers  # bounded: at most `batch` partial sums (O(n^2) each) at a time
    for i in range(0, len(tasks), batch):
        for part in ex.map(_accumulate, tasks[i : i + batch], desc="fit_hdmd_distributed"):
            acc = part if acc is None else acc.merge(part)
    return acc


def _dask_fold(parts: list[Any], ex: Executor) -> HDMDAccumulator | None:
    """Add partial accumulators (futures) on the cluster in list order and fetch the total."""
    if not parts:
        return None
    client = ex.client  # type: ignore[attr-defined]
    total = parts[0]
    for part in parts[1:]:  # a chain, not a tree: the same order of additions as the local path
        total = client.submit(_merge_two, total, part, pure=False)
    from distributed import as_completed

    with _progress(len(parts), "fit_hdmd_distributed", ex.progress) as bar:
        for _ in as_completed(parts):
            bar.update(1)
    return total.result()


def _solve(
    acc: HDMDAccumulator | None,
    spec: _FitSpec,
    kind: str,
    n_tasks: int,
    *,
    rcond: float | None,
    ridge: float,
) -> KoopmanModel:
    if acc is None:
        raise KoopmpcError(
            f"no usable snapshot pairs: every episode is shorter than the observable's window "
            f"({spec.observables.history_length} samples) plus one"
        )
    if acc.n_dropped:
        warnings.warn(
            f"fit_hdmd_distributed dropped {acc.n_dropped} snapshot pairs touched by NaN (lost "
            f"readings); {acc.n_pairs} pairs used",
            NumericalWarning,
            stacklevel=3,
        )
    model = acc.solve(spec.dt, rcond=rcond, ridge=ridge)
    model.fit_info.update({"n_tasks": n_tasks, "executor": kind})
    return model


# ---------------------------------------------------------------------- Dask arrays
def _is_dask_array(obj: Any) -> bool:
    # without importing dask: a Dask collection has a __dask_graph__ method
    return hasattr(obj, "__dask_graph__") and hasattr(obj, "chunks") and hasattr(obj, "ndim")


def _fit_dask_array(
    y: Any,
    u: Any,
    dt: float | None,
    observables: Observable,
    executor: Executor | str | None,
    *,
    rcond: float | None,
    ridge: float,
    chunk_rows: int,
    exploit_structure: bool,
) -> KoopmanModel:
    if y.ndim != 2:
        raise KoopmpcError(f"data as a Dask array must have shape (T, p), got shape {y.shape}")
    if u is None or dt is None:
        raise KoopmpcError("a Dask array of outputs needs the inputs u (T, m) and the sample period dt")
    dt = positive_float(dt, "dt")
    if not _is_dask_array(u):
        u = as_array(u, "u", ndim=(1, 2))
        if u.ndim == 1:
            u = u[:, None]
    if u.ndim != 2 or u.shape[0] != y.shape[0]:
        raise KoopmpcError(f"u must have shape ({y.shape[0]}, m) like the rows of y, got {u.shape}")
    T, p = (int(s) for s in y.shape)
    spec = _FitSpec(observables, p, int(u.shape[1]), dt, exploit_structure, chunk_rows)
    off = observables.offset
    windows: list[tuple[int, int]] = []
    start = 0
    for size in y.chunks[0]:  # chunk [start, stop) owns pairs t in [max(start, off), min(stop, T-1))
        a, b = max(start, off), min(start + size, T - 1)
        if b > a:
            windows.append((a - off, b + 1))
        start += size
    if not windows:
        raise KoopmpcError(
            f"no usable snapshot pairs: y has {T} rows, fewer than the observable's window "
            f"({observables.history_length}) plus one"
        )
    ex, owned = _resolve_dask_executor(executor)
    try:
        if ex.kind == "dask":
            import dask

            run = dask.delayed(_accumulate_window, pure=False)
            # slices of the lazy arrays: each worker reads its chunk and the overlap rows only
            lazy = [run(y[r0:r1], u[r0:r1], spec, ex.blas_threads) for r0, r1 in windows]
            acc = _dask_fold(ex.client.compute(lazy), ex)  # type: ignore[attr-defined]
        else:
            acc = None
            batch = 2 * ex.n_workers  # bounded: at most `batch` windows in this process at a time
            for i in range(0, len(windows), batch):
                tasks = [
                    _ArrayTask(spec, ((np.asarray(y[r0:r1]), np.asarray(u[r0:r1])),))
                    for r0, r1 in windows[i : i + batch]
                ]
                for part in ex.map(_accumulate, tasks, desc="fit_hdmd_distributed"):
                    acc = part if acc is None else acc.merge(part)
    finally:
        if owned:
            ex.close()
    return _solve(acc, spec, ex.kind, len(windows), rcond=rcond, ridge=ridge)


def _resolve_dask_executor(executor: Executor | str | None) -> tuple[Executor, bool]:
    if executor is not None:
        return _resolve_executor(executor)
    try:
        from distributed import get_client

        client = get_client()
    except (ImportError, ValueError):  # no dask.distributed, or no active client
        return get_executor("sequential", progress=False), True
    return get_executor("dask", scheduler=client, progress=False), False


__all__ = ["MIN_PARTITION_ROWS", "fit_hdmd_distributed"]
