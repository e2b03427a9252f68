"""The record of a closed- or open-loop run, its error metrics and its files (NPZ, CSV).

:class:`LoopResult` is what :func:`koopmpc.loop.run_closed_loop`, :func:`koopmpc.loop.run_controller`
and :func:`koopmpc.loop.run_open_loop` return (re-exported by :mod:`koopmpc.loop`). Time
convention as in ``docs/architecture.md``: ``u[k]`` is held from sample ``k`` to ``k + 1``;
``y[0]`` is the measurement after the plant's reset.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from koopmpc._loaders import loop_result_fields
from koopmpc._validation import as_array, check_shape, positive_float, positive_int
from koopmpc.errors import KoopmpcError
from koopmpc.files import atomic_open, savez_atomic

__all__ = ["LoopResult"]


@dataclass
class LoopResult:
    """Record of a closed- or open-loop run of ``steps`` samples.

    Attributes
    ----------
    t : ndarray, shape (steps + 1,)
        Sample times (s), ``t[0] = 0`` at the first recorded measurement.
    y : ndarray, shape (steps + 1, p)
        Measured outputs as the controller saw them (noisy; NaN where markers were lost), mm.
    u : ndarray, shape (steps, m)
        Commands; ``u[k]`` is held from ``t[k]`` to ``t[k + 1]``.
    valves : ndarray, shape (steps, k)
        Signals the plant received (for the arm's valve map: inlets ``u`` then exhausts ``1 - u``).
    dt : float
        Sample period (s).
    z_hat : ndarray of shape (steps + 1, n), or None
        Lifted state estimates after each measurement (None in an open-loop run without estimator).
    disturbance_hat : ndarray of shape (steps + 1, n_d), or None
        Disturbance estimates of an offset-free estimator.
    y_ref : ndarray of shape (steps + 1, p), or None
        Reference at each sample (None in an open-loop run).
    y_true : ndarray of shape (steps + 1, p), or None
        Noise-free outputs, when the plant offers them (``true_output()`` or ``markers_mm``).
    valves_effective : ndarray of shape (steps, k_eff), or None
        Duty cycles the plant's valves actually held (after clipping and play), when the plant
        offers them (``valve_duty``), read after each step.
    status : list
        Per step: a copy of the controller's ``status`` after its call (None if it has none).
    step_time_s : ndarray, shape (steps,)
        Controller plus estimator time per step (s); the plant's simulation time is excluded.
    controller_time_s, estimator_time_s : ndarray, shape (steps,)
        The two parts of ``step_time_s``.
    """

    t: np.ndarray
    y: np.ndarray
    u: np.ndarray
    valves: np.ndarray
    dt: float
    z_hat: np.ndarray | None = None
    disturbance_hat: np.ndarray | None = None
    y_ref: np.ndarray | None = None
    y_true: np.ndarray | None = None
    valves_effective: np.ndarray | None = None
    status: list[Any] = field(default_factory=list)
    step_time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    controller_time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    estimator_time_s: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def steps(self) -> int:
        """Number of control steps (inputs)."""
        return self.u.shape[0]

    # ------------------------------------------------------------------ errors
    def marker_error_mm(
        self, y_true: np.ndarray | None = None, *, coords_per_marker: int | None = None
    ) -> np.ndarray:
        """Per-sample tracking error: RMS over markers of the marker position error, mm.

        Parameters
        ----------
        y_true : ndarray of shape (steps + 1, p), optional
            Outputs to compare with :attr:`y_ref`. Default: :attr:`y_true` if recorded, else
            the measured :attr:`y` (then marker noise adds to the error; lost markers are
            skipped).
        coords_per_marker : int, optional
            Coordinates per marker (3 for xyz markers). Default 3 when ``p`` is a multiple of
            3, else 1 (each output its own "marker").

        Returns
        -------
        ndarray, shape (steps + 1,)
            ``sqrt(mean_markers ||y_marker - y_ref_marker||^2)``; NaN where no marker was seen.
        """
        if self.y_ref is None:
            raise KoopmpcError("this result has no y_ref (an open-loop run); the error needs a reference")
        Y = self._outputs(y_true)
        p = Y.shape[1]
        if coords_per_marker is None:
            c = 3 if p % 3 == 0 else 1
        else:
            c = positive_int(coords_per_marker, "coords_per_marker")
        if p % c:
            raise KoopmpcError(f"coords_per_marker = {c} does not divide the {p} outputs")
        sq = ((Y - self.y_ref) ** 2).reshape(Y.shape[0], p // c, c).sum(axis=2)
        seen = np.isfinite(sq)
        counts = seen.sum(axis=1)
        total = np.where(seen, sq, 0.0).sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(counts > 0, np.sqrt(total / np.maximum(counts, 1)), np.nan)

    def rms_error_mm(
        self,
        last_s: float = 2.0,
        y_true: np.ndarray | None = None,
        *,
        coords_per_marker: int | None = None,
    ) -> float:
        """RMS over markers and samples of the tracking error over the last ``last_s`` seconds, mm.

        Parameters
        ----------
        last_s : float
            Window length (s), counted back from the last sample; the window holds
            ``round(last_s / dt)`` samples (at least 1).
        y_true, coords_per_marker
            As in :meth:`marker_error_mm` (by default the noise-free outputs when recorded).

        Returns
        -------
        float
            ``sqrt(mean over samples and markers of ||y_marker - y_ref_marker||^2)``.
        """
        last_s = positive_float(last_s, "last_s")
        err = self.marker_error_mm(y_true, coords_per_marker=coords_per_marker)
        k = max(1, min(err.shape[0], round(last_s / self.dt)))
        window = err[-k:]
        window = window[np.isfinite(window)]
        if window.size == 0:
            raise KoopmpcError(f"no marker was seen in the last {last_s} s")
        return float(np.sqrt(np.mean(window**2)))

    def _outputs(self, y_true: np.ndarray | None) -> np.ndarray:
        if y_true is None:
            return self.y_true if self.y_true is not None else self.y
        Y = as_array(y_true, "y_true", ndim=2, allow_nan=True)
        check_shape(Y, self.y.shape, "y_true")
        return Y

    # ------------------------------------------------------------------ files
    def _arrays(self) -> dict[str, np.ndarray]:
        out = {
            "t": self.t,
            "y": self.y,
            "u": self.u,
            "valves": self.valves,
            "dt": np.array(self.dt),
            "step_time_s": self.step_time_s,
            "controller_time_s": self.controller_time_s,
            "estimator_time_s": self.estimator_time_s,
        }
        for name in ("z_hat", "disturbance_hat", "y_ref", "y_true", "valves_effective"):
            value = getattr(self, name)
            if value is not None:
                out[name] = value
        return out

    def to_npz(self, path: str | Path) -> Path:
        """Write every array (and the statuses as text) to an NPZ file, without pickle, atomically; returns the path."""
        arrays: dict[str, Any] = self._arrays()
        arrays["status"] = np.array([_status_text(s) for s in self.status], dtype=str)
        return savez_atomic(path, **arrays)

    @classmethod
    def from_npz(cls, path: str | Path) -> LoopResult:
        """Read a file written by :meth:`to_npz` (statuses come back as their text).

        Raises
        ------
        ModelFileError
            If the file is missing, unreadable or truncated, or a field is missing, unknown, or of
            the wrong type or shape (the message names the file and the field).
        """
        return cls(**loop_result_fields(Path(path)))

    def to_csv(self, path: str | Path) -> Path:
        """One row per sample: ``t``, outputs, references, true outputs, disturbances, commands, valves,
        timing and status (the last sample has no command). ``z_hat`` is left out (see :meth:`to_npz`).
        """
        path = Path(path)
        n = self.t.shape[0]
        columns: list[tuple[str, np.ndarray]] = [("t_s", self.t[:, None])]

        def add(prefix: str, arr: np.ndarray | None, pad: bool = False) -> None:
            if arr is None:
                return
            if pad:
                arr = np.vstack([arr, np.full((1, arr.shape[1]), np.nan)])
            columns.append((prefix, arr))

        add("y", self.y)
        add("y_ref", self.y_ref)
        add("y_true", self.y_true)
        add("d", self.disturbance_hat)
        add("u", self.u, pad=True)
        add("valve", self.valves, pad=True)
        add("valve_effective", self.valves_effective, pad=True)
        add("step_time_s", self.step_time_s[:, None], pad=True)
        header = []
        for prefix, arr in columns:
            header += [prefix] if arr.shape[1] == 1 and prefix.endswith("_s") else [
                f"{prefix}{j}" for j in range(arr.shape[1])
            ]
        table = np.hstack([arr for _, arr in columns])
        status = [_status_text(s) for s in self.status] + [""] * (n - len(self.status))
        with atomic_open(path, "w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow([*header, "status"])
            for i in range(n):
                writer.writerow([*("" if np.isnan(v) else repr(float(v)) for v in table[i]), status[i]])
        return path


def _status_text(status: Any) -> str:
    return "" if status is None else str(status)
