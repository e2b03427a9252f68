"""Measured data: :class:`Dataset`, a list of episodes of outputs ``y``, inputs ``u`` and ``dt``.

Time convention (see ``docs/architecture.md``): ``y[t]`` is measured at sample ``t`` and ``u[t]`` is held
from sample ``t`` to ``t + 1``, so the snapshot pair ``(y[t], y[t+1])`` belongs to ``u[t]``.
NaN in ``y`` marks a lost marker reading; inputs must always be finite. No lifted window or
snapshot pair may straddle two episodes, which is why episodes stay separate here.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from koopmpc._loaders import field_array, field_float, field_int, field_str, field_str_list, read_npz, where
from koopmpc._validation import as_array, positive_float
from koopmpc.errors import KoopmpcError, ModelFileError
from koopmpc.files import atomic_open, savez_atomic

DATASET_FORMAT_VERSION = 1


class Dataset:
    """One or more episodes of sampled outputs and inputs with a common sample period.

    Parameters
    ----------
    y : array_like, shape (T, p)
        Outputs (for the arm: 45 marker coordinates in millimetres). NaN marks a lost reading.
    u : array_like, shape (T, m)
        Inputs; ``u[t]`` is applied from sample ``t`` to ``t + 1``. Must be finite.
    dt : float
        Sample period in seconds, > 0.
    output_names, input_names : sequence of str, optional
        Column names, kept through save/load and concatenation.

    Examples
    --------
    >>> import numpy as np
    >>> data = Dataset(np.zeros((100, 2)), np.zeros((100, 1)), dt=0.1)
    >>> train, test = data.split(0.5)
    >>> train.n_samples, test.n_samples
    (50, 50)
    """

    def __init__(
        self,
        y: np.ndarray,
        u: np.ndarray,
        dt: float,
        *,
        output_names: Sequence[str] | None = None,
        input_names: Sequence[str] | None = None,
    ) -> None:
        y_arr = as_array(y, "y", ndim=(1, 2), allow_nan=True)
        u_arr = as_array(u, "u", ndim=(1, 2))
        if y_arr.ndim == 1:
            y_arr = y_arr[:, None]
        if u_arr.ndim == 1:
            u_arr = u_arr[:, None]
        if y_arr.shape[0] != u_arr.shape[0]:
            raise KoopmpcError(
                f"y and u must have the same number of samples (rows), got y {y_arr.shape} "
                f"and u {u_arr.shape}"
            )
        if y_arr.shape[0] < 1:
            raise KoopmpcError("y must hold at least one sample (row), got 0")
        if y_arr.shape[1] < 1:
            raise KoopmpcError(f"y must have at least one output column, got shape {y_arr.shape}")
        self._episodes: list[tuple[np.ndarray, np.ndarray]] = [(y_arr, u_arr)]
        self._dt = positive_float(dt, "dt")
        self._output_names = _names(output_names, y_arr.shape[1], "output_names")
        self._input_names = _names(input_names, u_arr.shape[1], "input_names")
        for arr in (y_arr, u_arr):
            arr.setflags(write=False)

    # ------------------------------------------------------------------ construction
    @classmethod
    def _from_episodes(
        cls,
        episodes: list[tuple[np.ndarray, np.ndarray]],
        dt: float,
        output_names: tuple[str, ...] | None,
        input_names: tuple[str, ...] | None,
    ) -> Dataset:
        first = cls(episodes[0][0], episodes[0][1], dt, output_names=output_names, input_names=input_names)
        for y, u in episodes[1:]:
            other = cls(y, u, dt)
            first._episodes.extend(other._episodes)
        first._check_consistent()
        return first

    @classmethod
    def concat(cls, datasets: Iterable[Dataset]) -> Dataset:
        """Join datasets into one whose episodes are all of theirs, in order.

        Parameters
        ----------
        datasets : iterable of Dataset
            Same ``dt`` and the same numbers of outputs and inputs.

        Returns
        -------
        Dataset
        """
        items = list(datasets)
        if not items:
            raise KoopmpcError("datasets must hold at least one Dataset, got none")
        for i, d in enumerate(items):
            if not isinstance(d, Dataset):
                raise KoopmpcError(f"datasets[{i}] must be a Dataset, got {type(d).__name__}")
            if not np.isclose(d.dt, items[0].dt, rtol=1e-9, atol=0.0):
                raise KoopmpcError(f"datasets[{i}].dt = {d.dt} differs from datasets[0].dt = {items[0].dt}")
        episodes = [ep for d in items for ep in d._episodes]
        return cls._from_episodes(episodes, items[0].dt, items[0]._output_names, items[0]._input_names)

    def _check_consistent(self) -> None:
        p, m = self._episodes[0][0].shape[1], self._episodes[0][1].shape[1]
        for i, (y, u) in enumerate(self._episodes):
            if y.shape[1] != p or u.shape[1] != m:
                raise KoopmpcError(
                    f"episode {i} has {y.shape[1]} outputs and {u.shape[1]} inputs; "
                    f"expected {p} and {m} like episode 0"
                )

    # ------------------------------------------------------------------ properties
    @property
    def dt(self) -> float:
        """Sample period in seconds."""
        return self._dt

    @property
    def episodes(self) -> tuple[Dataset, ...]:
        """The episodes, each as a single-episode :class:`Dataset`."""
        return tuple(
            Dataset(y, u, self._dt, output_names=self._output_names, input_names=self._input_names)
            for y, u in self._episodes
        )

    def iter_arrays(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Yield ``(y, u)`` read-only arrays of shapes ``(T_i, p)`` and ``(T_i, m)`` per episode."""
        yield from self._episodes

    @property
    def n_episodes(self) -> int:
        """Number of episodes."""
        return len(self._episodes)

    @property
    def y(self) -> np.ndarray:
        """Outputs of all episodes stacked in time order, shape ``(T, p)`` (a copy)."""
        return np.concatenate([y for y, _ in self._episodes], axis=0)

    @property
    def u(self) -> np.ndarray:
        """Inputs of all episodes stacked in time order, shape ``(T, m)`` (a copy)."""
        return np.concatenate([u for _, u in self._episodes], axis=0)

    @property
    def n_samples(self) -> int:
        """Total number of samples over all episodes."""
        return sum(y.shape[0] for y, _ in self._episodes)

    @property
    def n_outputs(self) -> int:
        """Number of outputs ``p``."""
        return self._episodes[0][0].shape[1]

    @property
    def n_inputs(self) -> int:
        """Number of inputs ``m``."""
        return self._episodes[0][1].shape[1]

    @property
    def duration_s(self) -> float:
        """Total duration in seconds (samples times ``dt``)."""
        return self.n_samples * self._dt

    @property
    def output_names(self) -> tuple[str, ...] | None:
        """Output column names, if known."""
        return self._output_names

    @property
    def input_names(self) -> tuple[str, ...] | None:
        """Input column names, if known."""
        return self._input_names

    @property
    def missing_fraction(self) -> float:
        """Fraction of output entries that are NaN (lost readings)."""
        total = sum(y.size for y, _ in self._episodes)
        return sum(int(np.isnan(y).sum()) for y, _ in self._episodes) / total

    def __len__(self) -> int:
        return self.n_samples

    def __repr__(self) -> str:
        return (
            f"Dataset(episodes={self.n_episodes}, samples={self.n_samples}, outputs={self.n_outputs}, "
            f"inputs={self.n_inputs}, dt={self._dt:g} s, duration={self.duration_s:.1f} s)"
        )

    # ------------------------------------------------------------------ slicing
    def split(self, fraction: float, *, per_episode: bool = False) -> tuple[Dataset, Dataset]:
        """Split in time order into ``(first, rest)``.

        Parameters
        ----------
        fraction : float
            Fraction of samples in the first part, strictly between 0 and 1. The paper
            trains on the first half and verifies on the second (``fraction=0.5``).
        per_episode : bool
            If True, split every episode at ``fraction`` of its own length (so both parts
            contain a piece of each episode, e.g. of both input regimes). If False, split the
            whole recording at ``fraction`` of all samples, cutting one episode in two.

        Returns
        -------
        first, rest : Dataset
        """
        fraction = float(fraction)
        if not 0.0 < fraction < 1.0:
            raise KoopmpcError(f"fraction must lie strictly between 0 and 1, got {fraction}")
        first: list[tuple[np.ndarray, np.ndarray]] = []
        rest: list[tuple[np.ndarray, np.ndarray]] = []
        if per_episode:
            for y, u in self._episodes:
                k = round(fraction * y.shape[0])
                if k < 1 or k >= y.shape[0]:
                    raise KoopmpcError(
                        f"fraction={fraction} leaves an empty part of an episode of {y.shape[0]} samples"
                    )
                first.append((y[:k], u[:k]))
                rest.append((y[k:], u[k:]))
        else:
            cut = round(fraction * self.n_samples)
            if cut < 1 or cut >= self.n_samples:
                raise KoopmpcError(f"fraction={fraction} leaves an empty part of {self.n_samples} samples")
            start = 0
            for y, u in self._episodes:
                stop = start + y.shape[0]
                if stop <= cut:
                    first.append((y, u))
                elif start >= cut:
                    rest.append((y, u))
                else:
                    k = cut - start
                    first.append((y[:k], u[:k]))
                    rest.append((y[k:], u[k:]))
                start = stop
        return (
            Dataset._from_episodes(first, self._dt, self._output_names, self._input_names),
            Dataset._from_episodes(rest, self._dt, self._output_names, self._input_names),
        )

    def head(self, n_samples: int) -> Dataset:
        """The first ``n_samples`` samples in time order (across episodes), as a Dataset."""
        if not 1 <= int(n_samples) <= self.n_samples:
            raise KoopmpcError(f"n_samples must be in 1..{self.n_samples}, got {n_samples}")
        if int(n_samples) == self.n_samples:
            return self
        return self.split(int(n_samples) / self.n_samples)[0] if n_samples > 1 else Dataset(
            self._episodes[0][0][:1], self._episodes[0][1][:1], self._dt
        )

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> Path:
        """Write the dataset to an NPZ file (no pickle), atomically. Returns the path written.

        The file is written beside ``path`` and moved over it only when complete, so a failure
        (e.g. a full disk) leaves any previous file intact (see :mod:`koopmpc.files`).
        """
        path = Path(path)
        arrays: dict[str, Any] = {
            "format": np.array("koopmpc.Dataset"),
            "format_version": np.array(DATASET_FORMAT_VERSION),
            "dt": np.array(self._dt),
            "n_episodes": np.array(self.n_episodes),
        }
        if self._output_names is not None:
            arrays["output_names"] = np.array(self._output_names)
        if self._input_names is not None:
            arrays["input_names"] = np.array(self._input_names)
        for i, (y, u) in enumerate(self._episodes):
            arrays[f"y_{i}"] = y
            arrays[f"u_{i}"] = u
        return savez_atomic(path, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> Dataset:
        """Read a dataset written by :meth:`save`.

        Raises
        ------
        ModelFileError
            If the file is missing, unreadable or truncated, not a koopmpc dataset, of another
            format version, or any field has the wrong type, shape or value (the message names
            the file and the field).
        """
        path = Path(path)
        files = read_npz(path, "koopmpc Dataset")
        if field_str(files, "format", path, default="") != "koopmpc.Dataset":
            raise ModelFileError(f"{where(path)} is not a koopmpc Dataset file (no format 'koopmpc.Dataset')")
        version = field_int(files, "format_version", path)
        if version != DATASET_FORMAT_VERSION:
            raise ModelFileError(
                f"{where(path)} has dataset format version {version}; this koopmpc reads "
                f"version {DATASET_FORMAT_VERSION}"
            )
        dt = field_float(files, "dt", path, positive=True)
        n = field_int(files, "n_episodes", path, minimum=1, maximum=len(files))
        episodes = [
            (field_array(files, f"y_{i}", path, ndim=(1, 2), allow_nan=True),
             field_array(files, f"u_{i}", path, ndim=(1, 2)))
            for i in range(n)
        ]
        names = [field_str_list(files, key, path) if key in files else None for key in ("output_names", "input_names")]
        try:
            return cls._from_episodes(episodes, dt, *names)
        except KoopmpcError as exc:
            raise ModelFileError(f"{where(path)} holds an invalid dataset: {exc}") from exc

    def to_csv(self, path: str | Path) -> Path:
        """Write a CSV with columns ``episode, t_s``, the outputs, then the inputs (atomically).

        Every number is written at full precision (``repr``), so :meth:`from_csv` with
        ``time_column="t_s", episode_column="episode"`` gives back exactly this dataset, ``dt``
        included.
        """
        path = Path(path)
        out_names = self._output_names or tuple(f"y{i}" for i in range(self.n_outputs))
        in_names = self._input_names or tuple(f"u{i}" for i in range(self.n_inputs))
        header = ["episode", "t_s", *out_names, *in_names]
        dups = sorted({h for h in header if header.count(h) > 1})
        if dups:
            raise KoopmpcError(f"column names must be unique in a CSV file, got duplicates {dups}")
        with atomic_open(path, "w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(header)
            for e, (y, u) in enumerate(self._episodes):
                t = np.arange(y.shape[0]) * self._dt
                for k in range(y.shape[0]):
                    writer.writerow([e, repr(float(t[k])), *map(repr, y[k].tolist()), *map(repr, u[k].tolist())])
        return path

    @classmethod
    def from_csv(
        cls,
        path: str | Path,
        *,
        output_columns: Sequence[str],
        input_columns: Sequence[str],
        dt: float | None = None,
        time_column: str | None = None,
        episode_column: str | None = None,
    ) -> Dataset:
        """Read a CSV file with a header row of column names.

        Parameters
        ----------
        path : str or Path
            The file.
        output_columns, input_columns : sequence of str
            Names of the output (``y``) and input (``u``) columns, in the order wanted.
            Empty cells or ``nan`` in output columns are read as lost readings.
        dt : float, optional
            Sample period in seconds. If omitted, ``time_column`` must be given and uniformly
            spaced (to 1% of its median step).
        time_column : str, optional
            Name of a time column in seconds.
        episode_column : str, optional
            Name of a column whose value changes at each new episode.

        Returns
        -------
        Dataset

        Raises
        ------
        ModelFileError
            If the file is missing, not UTF-8, not valid CSV, lacks a column or names one twice,
            or a cell is not a number (the message names the file, the column and the row).
        """
        path = Path(path)
        if not output_columns or not input_columns:
            raise KoopmpcError("output_columns and input_columns must each name at least one column")
        header, rows = _read_csv(path)
        wanted = list(output_columns) + list(input_columns)
        wanted += [c for c in (time_column, episode_column) if c is not None]
        dups = sorted({c for c in wanted if header.count(c) > 1})
        if dups:
            raise ModelFileError(f"{where(path)} has the columns {dups} more than once; which to use is ambiguous")
        missing = [c for c in wanted if c not in header]
        if missing:
            raise ModelFileError(f"columns {missing} not found in {where(path)}; its columns are {header}")

        def column(name: str) -> np.ndarray:
            j = header.index(name)
            out = np.empty(len(rows))
            for i, r in enumerate(rows):
                try:
                    out[i] = float(r[j]) if r[j].strip() else np.nan
                except (ValueError, IndexError) as exc:
                    cell = "is missing" if j >= len(r) else f"holds {r[j][:40]!r}"
                    raise ModelFileError(f"{where(path, name)}: row {i + 2} {cell}, not a number") from exc
            return out

        y = np.column_stack([column(c) for c in output_columns])
        u = np.column_stack([column(c) for c in input_columns])
        bounds = [0, len(rows)]
        if episode_column is not None:
            ep = column(episode_column)
            if not np.isfinite(ep).all():
                raise ModelFileError(f"{where(path, episode_column)} has an empty or non-finite cell")
            bounds = [0, *(np.flatnonzero(np.diff(ep) != 0) + 1).tolist(), len(ep)]
        if dt is None:
            if time_column is None:
                raise KoopmpcError("give dt (seconds) or time_column to read a CSV")
            dt = _infer_dt(column(time_column), bounds, where(path, time_column))
        try:
            episodes = [(y[a:b], u[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]
            return cls._from_episodes(episodes, dt, tuple(output_columns), tuple(input_columns))
        except KoopmpcError as exc:
            raise ModelFileError(f"{where(path)} holds an invalid dataset: {exc}") from exc

    @classmethod
    def from_mat(
        cls,
        path: str | Path,
        *,
        y_key: str = "y",
        u_key: str = "u",
        dt: float | None = None,
        dt_key: str = "dt",
        episodes_key: str | None = None,
    ) -> Dataset:
        """Read a MATLAB ``.mat`` file (through ``scipy.io.loadmat``).

        Three layouts are understood:

        * variables ``y`` (T x p) and ``u`` (T x m): one episode;
        * ``y`` and ``u`` as cell arrays of equal length: one episode per cell;
        * a struct array named ``episodes_key`` with fields ``y_key`` and ``u_key``.

        ``dt`` is read from the variable ``dt_key`` unless given. A damaged file, a missing
        variable, or an empty, text or complex one raises :class:`ModelFileError` naming it.
        """
        import scipy.io

        path = Path(path)
        if not path.is_file():
            raise ModelFileError(f"{where(path)} does not exist or is not a file")
        try:
            mat = scipy.io.loadmat(path, squeeze_me=False, struct_as_record=False)
        except Exception as exc:  # scipy raises ValueError, TypeError, OSError, zlib errors, ... on damage
            raise ModelFileError(f"{where(path)} is not a readable .mat file ({type(exc).__name__})") from exc
        variables = sorted(k for k in mat if not k.startswith("__"))

        def var(key: str) -> Any:
            if key not in mat:
                raise ModelFileError(f"{where(path)} has no variable {key!r}; its variables are {variables}")
            return mat[key]

        def real(value: Any, key: str) -> np.ndarray:
            if not isinstance(value, np.ndarray) or value.dtype.kind not in "fiub" or value.ndim > 2:
                raise ModelFileError(f"{where(path, key)} must be a real numeric matrix, got "
                                     f"{getattr(value, 'dtype', type(value).__name__)}")
            return value

        if dt is None:
            dt_arr = real(var(dt_key), dt_key)
            if dt_arr.size != 1:
                raise ModelFileError(f"{where(path, dt_key)} must be one number, got shape {dt_arr.shape}; or pass dt")
            dt = float(dt_arr.ravel()[0])
        pairs: list[tuple[np.ndarray, np.ndarray]] = []
        if episodes_key is not None:
            for i, rec in enumerate(np.asarray(var(episodes_key)).ravel()):
                if not all(hasattr(rec, k) for k in (y_key, u_key)):
                    raise ModelFileError(f"{where(path, episodes_key)}[{i}] lacks the fields {y_key!r} and {u_key!r}")
                pairs.append((real(getattr(rec, y_key), f"{episodes_key}[{i}].{y_key}"),
                              real(getattr(rec, u_key), f"{episodes_key}[{i}].{u_key}")))
        else:
            ys, us = var(y_key), var(u_key)
            if ys.dtype == object:
                ys_l, us_l = list(ys.ravel()), list(np.asarray(us).ravel())
                if len(ys_l) != len(us_l):
                    raise ModelFileError(f"{where(path)}: {y_key!r} has {len(ys_l)} episodes but {u_key!r} "
                                         f"has {len(us_l)}")
                pairs = [(real(a, f"{y_key}{{{i}}}"), real(b, f"{u_key}{{{i}}}"))
                         for i, (a, b) in enumerate(zip(ys_l, us_l))]
            else:
                pairs = [(real(ys, y_key), real(us, u_key))]
        if not pairs:
            raise ModelFileError(f"{where(path)} holds no episodes")
        try:
            return cls._from_episodes(pairs, dt, None, None)
        except KoopmpcError as exc:
            raise ModelFileError(f"{where(path)} holds an invalid dataset: {exc}") from exc


def _read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    """Header (stripped names) and non-empty rows of a UTF-8 CSV file."""
    if not path.is_file():
        raise ModelFileError(f"{where(path)} does not exist or is not a file")
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            rows = [r for r in reader if r]
    except UnicodeDecodeError as exc:
        raise ModelFileError(f"{where(path)} is not UTF-8 text (byte {exc.start} cannot be decoded)") from exc
    except csv.Error as exc:
        raise ModelFileError(f"{where(path)} is not a readable CSV file: {exc}") from exc
    except OSError as exc:
        raise ModelFileError(f"{where(path)} cannot be read: {exc.strerror or exc}") from exc
    if header is None:
        raise ModelFileError(f"{where(path)} is empty; expected a header row")
    return [h.strip() for h in header], rows


def _infer_dt(t: np.ndarray, bounds: list[int], name: str) -> float:
    """Sample period from a time column, exact when the column is ``t0 + k dt`` to the last bit."""
    if not np.isfinite(t).all():
        raise ModelFileError(f"{name} has an empty or non-finite cell")
    segments = [t[a:b] for a, b in zip(bounds[:-1], bounds[1:])]
    steps = np.concatenate([np.diff(seg) for seg in segments])
    if steps.size == 0:
        raise ModelFileError(f"{name} needs at least two samples in an episode to infer dt")
    dt = float(np.median(steps))
    if not dt > 0 or np.max(np.abs(steps - dt)) > 0.01 * dt:
        raise ModelFileError(f"{name} is not uniformly increasing (median step {dt:g} s)")
    # to_csv writes t_k = k * dt at full precision: find the dt that reproduces every cell exactly
    longest = max(segments, key=len)
    guess = (longest[-1] - longest[0]) / (len(longest) - 1)
    candidates, up, down = [float(guess), dt], guess, guess
    for _ in range(3):
        up, down = np.nextafter(up, np.inf), np.nextafter(down, -np.inf)
        candidates += [float(up), float(down)]
    for c in candidates:
        if all(np.array_equal(seg[0] + np.arange(len(seg)) * c, seg) for seg in segments):
            return float(c)
    return dt


def _names(names: Sequence[str] | None, count: int, arg: str) -> tuple[str, ...] | None:
    if names is None:
        return None
    out = tuple(str(n) for n in names)
    if len(out) != count:
        raise KoopmpcError(f"{arg} must have {count} entries, got {len(out)}")
    return out
