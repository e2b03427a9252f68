"""Lifting episodes: the :class:`Observable` base class that every observable builds on.

An observable maps one *episode* ``(y (T, p), u (T, m))`` to lifted states for the times
``t = offset .. T-1`` at which its window is complete (:meth:`Observable._transform`, the one
hook subclasses implement). This base class does everything episode-related once, for all
observables: chunked lifting, snapshot pairs ``(z_t, z_{t+1}, u_t)`` that never straddle two
episodes (:class:`SnapshotChunk`), dropping pairs touched by NaN (lost markers), and online
lifting of one state from a measurement history (:meth:`Observable.lift`). The concrete
observables (delays, monomials, compositions, projections) are :mod:`koopmpc.observables`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from koopmpc._validation import as_array, positive_int
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError

__all__ = ["DEFAULT_CHUNK_ROWS", "Observable", "SnapshotChunk"]

DEFAULT_CHUNK_ROWS = 8192


@dataclass(frozen=True)
class SnapshotChunk:
    """Snapshot pairs from one piece of one episode (rows are samples).

    Attributes
    ----------
    Z, Z_next : ndarray, shape (K, n)
        Lifted states at ``t`` and ``t + 1``.
    U : ndarray, shape (K, m)
        Inputs ``u_t`` applied between them.
    Y, Y_next : ndarray, shape (K, p)
        The measured outputs at ``t`` and ``t + 1`` (for error metrics).
    n_dropped : int
        Pairs of this piece dropped because NaN touched them.
    """

    Z: np.ndarray
    Z_next: np.ndarray
    U: np.ndarray
    Y: np.ndarray
    Y_next: np.ndarray
    n_dropped: int


class Observable(ABC):
    """Base class of lifting functions; subclasses implement :meth:`_transform` and sizes."""

    #: number of past samples a lifted state needs besides the current one
    offset: int = 0

    # ------------------------------------------------------------------ hooks
    @abstractmethod
    def n_features(self, p: int, m: int) -> int:
        """Length ``n`` of the lifted state for ``p`` outputs and ``m`` inputs."""

    @abstractmethod
    def _transform(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Lift one contiguous piece of an episode.

        Parameters
        ----------
        y : ndarray, shape (T, p)
        u : ndarray, shape (T, m), aligned with ``y`` (``u[t]`` applied after ``y[t]``)

        Returns
        -------
        ndarray, shape (T - offset, n)
            Row ``r`` is the lifted state at time ``t = offset + r``.
        """

    @abstractmethod
    def _input_window(self) -> int:
        """Number of past inputs (``u_{t-1}, ...``) a lifted state uses."""

    def output_indices(self, p: int, m: int) -> np.ndarray:
        """Positions of ``y_t`` (current measurement) inside ``z``: ``C`` selects them.

        Raises
        ------
        KoopmpcError
            If this observable does not contain ``y_t`` verbatim.
        """
        return np.arange(p)

    def shift_structure(self, p: int, m: int) -> np.ndarray | None:
        """Rows of ``z_{t+1}`` known exactly from ``[z_t; u_t]``, or None.

        Returns an int array ``s`` of length ``n``: ``s[i] = -1`` when feature ``i`` of
        ``z_{t+1}`` must be identified, else ``s[i] = j`` with ``z_{t+1}[i] = [z_t; u_t][j]``
        (a delay shift). :func:`koopmpc.fit_hdmd` fills such rows of ``[A B]`` exactly.
        """
        return None

    @abstractmethod
    def to_config(self) -> dict[str, Any]:
        """A JSON-serialisable description (arrays allowed) that :func:`observable_from_config` reads."""

    # ------------------------------------------------------------------ derived sizes
    @property
    def history_length(self) -> int:
        """Rows of ``y`` history (oldest first, current last) that :meth:`lift` needs."""
        return self.offset + 1

    @property
    def input_history_length(self) -> int:
        """Rows of past inputs (oldest first, ``u_{t-1}`` last) that :meth:`lift` needs."""
        return self._input_window()

    # ------------------------------------------------------------------ lifting
    def lift(self, y_history: np.ndarray, u_history: np.ndarray | None = None) -> np.ndarray:
        """Lift one state for online use.

        Parameters
        ----------
        y_history : array_like, shape (h, p) or (p,)
            Measurements, oldest first; the last row is the current sample ``y_t``.
            At least :attr:`history_length` rows; older rows are ignored.
        u_history : array_like, shape (k, m), optional
            Inputs applied before ``y_t`` (``..., u_{t-2}, u_{t-1}``), oldest first; at least
            :attr:`input_history_length` rows. Needed only by observables with input delays.

        Returns
        -------
        ndarray, shape (n,)
        """
        y = as_array(y_history, "y_history", ndim=(1, 2), allow_nan=True)
        if y.ndim == 1:
            y = y[None, :]
        need = self.history_length
        if y.shape[0] < need:
            raise KoopmpcError(
                f"y_history must have at least {need} rows (oldest first, current last) for "
                f"{self!r}, got {y.shape[0]}"
            )
        y = y[-need:]
        k_u = self.input_history_length
        if u_history is None:
            if k_u > 0:
                raise KoopmpcError(f"u_history with at least {k_u} rows is required by {self!r}")
            m = 0
            u_past = np.zeros((0, 0))
        else:
            u_past = as_array(u_history, "u_history", ndim=(1, 2))
            if u_past.ndim == 1:
                u_past = u_past[None, :]
            if u_past.shape[0] < k_u:
                raise KoopmpcError(
                    f"u_history must have at least {k_u} rows (oldest first, u_(t-1) last) for "
                    f"{self!r}, got {u_past.shape[0]}"
                )
            m = u_past.shape[1]
        # Inputs aligned with the y window: u[i] follows y[i]; the current input is unknown
        # (NaN), and inputs older than the window uses are NaN so that any use would show.
        u = np.full((need, m), np.nan)
        take = min(need - 1, u_past.shape[0])
        if take:
            u[need - 1 - take : need - 1] = u_past[-take:]
        z = self._transform(y, u)
        if z.shape[0] != 1:  # pragma: no cover - guards subclass bugs
            raise RuntimeError(f"{self!r} returned {z.shape[0]} rows for one window")
        return z[0]

    def lift_episode(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Lifted states of one episode for ``t = offset .. T-1``, shape ``(T - offset, n)``."""
        if y.shape[0] <= self.offset:
            return np.zeros((0, self.n_features(y.shape[1], u.shape[1])))
        return self._transform(y, u)

    def snapshot_chunks(
        self, data: Dataset, *, chunk_rows: int = DEFAULT_CHUNK_ROWS
    ) -> Iterator[SnapshotChunk]:
        """Yield snapshot pairs chunk by chunk; no pair straddles two episodes.

        Memory is ``O(chunk_rows * n)`` whatever the dataset's length. Pairs in which either
        lifted state (or ``y_t``, ``y_{t+1}``) contains NaN are dropped and counted.
        """
        if not isinstance(data, Dataset):
            raise KoopmpcError(f"data must be a koopmpc.Dataset, got {type(data).__name__}")
        chunk_rows = positive_int(chunk_rows, "chunk_rows")
        off = self.offset
        for y, u in data.iter_arrays():
            T = y.shape[0]
            # pairs (t, t+1) for t = off .. T-2
            for a in range(off, T - 1, chunk_rows):
                b = min(a + chunk_rows, T - 1)  # pairs t in [a, b)
                z = self._transform(y[a - off : b + 1], u[a - off : b + 1])  # rows t = a .. b
                Z, Z_next = z[:-1], z[1:]
                U = u[a:b]
                Y, Y_next = y[a:b], y[a + 1 : b + 1]
                ok = (
                    np.isfinite(Z).all(axis=1)
                    & np.isfinite(Z_next).all(axis=1)
                    & np.isfinite(Y).all(axis=1)
                    & np.isfinite(Y_next).all(axis=1)
                )
                n_bad = int((~ok).sum())
                if n_bad:
                    Z, Z_next, U, Y, Y_next = Z[ok], Z_next[ok], U[ok], Y[ok], Y_next[ok]
                yield SnapshotChunk(Z, Z_next, U, Y, Y_next, n_bad)

    def lift_dataset(self, data: Dataset) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """All snapshot pairs as matrices with samples in rows: ``(Z, Z_next, U)``.

        Shapes ``(K, n)``, ``(K, n)``, ``(K, m)``. Pairs touched by NaN are dropped; pairs never
        straddle two episodes. For long recordings prefer :meth:`snapshot_chunks`.
        """
        chunks = list(self.snapshot_chunks(data))
        n = self.n_features(data.n_outputs, data.n_inputs)
        if not chunks:
            return np.zeros((0, n)), np.zeros((0, n)), np.zeros((0, data.n_inputs))
        return (
            np.concatenate([c.Z for c in chunks]),
            np.concatenate([c.Z_next for c in chunks]),
            np.concatenate([c.U for c in chunks]),
        )

    def lifted_states(self, data: Dataset) -> np.ndarray:
        """Every complete lifted state of every episode, rows in time order, NaN rows dropped."""
        parts = [self.lift_episode(y, u) for y, u in data.iter_arrays()]
        Z = np.concatenate(parts) if parts else np.zeros((0, 0))
        return Z[np.isfinite(Z).all(axis=1)]

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.to_config().items() if k != "type")
        return f"{type(self).__name__}({args})"

    def __eq__(self, other: object) -> bool:
        return type(self) is type(other) and repr(self) == repr(other)

    def __hash__(self) -> int:
        return hash(repr(self))
