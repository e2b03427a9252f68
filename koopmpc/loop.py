"""Closed- and open-loop runs of a plant: controller and estimator see only what a real one would.

Each sample of :func:`run_closed_loop`:

1. the controller computes the command ``u_k`` from the estimate ``z_k`` (and the disturbance
   estimate, for offset-free control) and the reference ``y_ref(t_k)``;
2. the plant receives the input map's plant signals for ``u_k`` (``[u, 1 - u]`` for the arm's
   valves) and returns the next measurement ``y_{k+1}``: noisy, with NaN for lost markers;
3. the estimator is updated with ``(y_{k+1}, u_k)`` and gives ``z_{k+1}``.

Only steps 1 and 3 count in :attr:`LoopResult.step_time_s`: the time a real controller would
spend per sample. Time convention as in ``docs/architecture.md``: ``u[k]`` is held from sample ``k`` to
``k + 1``; ``y[0]`` is the measurement after the plant's reset.
"""

from __future__ import annotations

import copy
import csv
import inspect
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from koopmpc._validation import as_array, check_shape, positive_float, positive_int
from koopmpc.errors import KoopmpcError
from koopmpc.files import atomic_open, savez_atomic

__all__ = ["LoopResult", "run_closed_loop", "run_controller", "run_open_loop"]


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
        from koopmpc._loaders import loop_result_fields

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


# ---------------------------------------------------------------------- runs
def run_closed_loop(
    plant: Any,
    controller: Any,
    estimator: Any,
    y_ref: Any,
    steps: int,
    *,
    input_map: Any = None,
    y0_history: Any = None,
    u0: Any = None,
    warmup_steps: int = 0,
    progress: bool = False,
) -> LoopResult:
    """Run ``steps`` samples of output feedback: controller on the estimator's state, plant in the loop.

    Parameters
    ----------
    plant : object
        ``.reset() -> y (p,)``, ``.step(plant_inputs) -> y (p,)``, ``.dt`` (s), e.g.
        :class:`koopmpc.plants.HelicalArm`. Optional: ``.true_output()`` or ``.markers_mm``
        (noise-free outputs, recorded as :attr:`LoopResult.y_true`) and ``.valve_duty``.
    controller : object
        ``.step(z, y_ref, disturbance=None) -> u`` (MPC), ``.control(z, y_ref, disturbance=None)
        -> u`` (LQR), or a callable ``(z, y_ref) -> u``; its ``.status`` is recorded each step.
        With an output-disturbance estimator the disturbance is passed as ``disturbance=`` (or,
        to a controller without that argument, the reference ``y_ref - d`` is passed instead).
    estimator : LiftedKalmanFilter
        Anything with ``.initialize_from_history(y_history, u_history)``, ``.update(y, u) -> z``,
        ``.model`` (its ``n_inputs``), ``.history_length``, ``.input_history_length`` and
        ``.disturbance``/``.disturbance_model``. With ``disturbance_model == "input"`` the
        command sent is the controller's minus the disturbance estimate (``u - d``, so that the
        plant's effective input is what the controller asked for), clipped to the bounds.
    y_ref : array_like of shape (p,) or (steps, p) or (steps + 1, p), or callable
        Constant pose, a trajectory (row ``k`` used at sample ``k``), or a function of time
        ``t`` (s) returning the pose (a moving target).
    steps : int
        Number of control steps.
    input_map : InputMap, optional
        Bounds and map to the plant's signals; default ``controller.input_map`` if it has one,
        else the raw command goes to the plant. With a map, commands are clipped to its bounds
        (a no-op for MPC, which respects them) and the estimator receives the model's inputs
        (``input_map.model_input_map(model.n_inputs)``).
    y0_history : array_like of shape (h, p), optional
        Measurements before the reset, oldest first, to which the reset measurement is
        appended to lift the initial state. Default: the reset measurement repeated (the plant
        starts at rest).
    u0 : array_like of shape (m,), optional
        Command held before the start and during the warm-up. Default: the input map's lower
        bound (the arm's rest, 0 kPa) or zeros without a map.
    warmup_steps : int
        Samples run with ``u0`` before control starts, feeding the estimator only (not
        recorded; ``t = 0`` is the first controlled sample). Fills a delay window with real
        measurements.
    progress : bool
        Show a tqdm progress bar.

    Returns
    -------
    LoopResult
    """
    steps = positive_int(steps, "steps")
    warmup_steps = positive_int(warmup_steps, "warmup_steps", minimum=0)
    dt = positive_float(getattr(plant, "dt", None), "plant.dt")
    law = _control_law(controller)
    if input_map is None:
        input_map = getattr(controller, "input_map", None)
    model = getattr(estimator, "model", None)
    if model is None:
        raise KoopmpcError(f"estimator must have a model attribute, got {type(estimator).__name__}")
    io = _InputPath(input_map, int(np.asarray(model.B).shape[1]), u0)
    kind = getattr(estimator, "disturbance_model", None)

    reset = getattr(controller, "reset", None)
    if callable(reset) and "u_prev" in inspect.signature(reset).parameters:
        # the controller learns the input applied before the loop (MPC: its rate penalty and
        # limits apply from the first move, and no second QP is built during the loop)
        reset(u_prev=io.u0)
    y0 = _measurement(plant.reset(), "plant.reset()")
    p = y0.shape[0]
    ref_rows = _reference(y_ref, steps, p, dt)
    _initialize(estimator, y0, y0_history, io.model_input(io.u0))
    for _ in range(warmup_steps):
        y0 = _measurement(plant.step(io.plant_input(io.u0)), "plant.step()")
        estimator.update(y0, io.model_input(io.u0))

    rec = _Recorder(steps, p, io.n_commands, io.n_plant, plant)
    rec.sample(0, y0, estimator)
    iterator: Iterable[int] = range(steps)
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(iterator, desc="closed loop", unit="step")
    for k in iterator:
        t0 = time.perf_counter()
        d = estimator.disturbance
        u = law(estimator.z, ref_rows[k], d if kind == "output" else None)
        if kind == "input":
            u = u - io.command_offset(d)  # z+ = A z + B (u + d): ask for u - d
        u = io.clip(u)
        t1 = time.perf_counter()
        status = copy.copy(getattr(controller, "status", None))
        plant_in = io.plant_input(u)
        y = _measurement(plant.step(plant_in), "plant.step()")
        t2 = time.perf_counter()
        estimator.update(y, io.model_input(u))
        t3 = time.perf_counter()
        rec.step(k, u, plant_in, status, t1 - t0, t3 - t2)
        rec.sample(k + 1, y, estimator)
    return rec.result(dt, ref_rows)


def run_controller(
    plant: Any,
    controller: Any,
    y_ref: Any,
    steps: int,
    *,
    warmup_steps: int = 0,
    u0: Any = None,
    preview: bool = True,
    progress: bool = False,
) -> LoopResult:
    """Run ``steps`` samples of a :class:`~koopmpc.control.KoopmanController` on a plant.

    The plant is reset and held at ``u0`` for ``warmup_steps`` samples; the controller is reset
    with those measurements but the newest (``u_history`` = ``u0``), and every sample then
    takes the newest measurement and returns the command: ``u_k = controller.step(y_k, ref)``,
    ``y_{k+1} = plant.step(input_map.plant_inputs(u_k))``.

    Parameters
    ----------
    plant : object
        As in :func:`run_closed_loop`.
    controller : KoopmanController
        Anything with ``reset(y_history, u_history)``, ``step(y, y_ref) -> u``, ``input_map``,
        ``horizon`` and ``status`` (its ``estimate`` and ``disturbance`` are recorded).
    y_ref : array_like of shape (p,), (steps, p) or (steps + 1, p), or callable
        Target: constant, one row per sample, or a function of time (s, ``t = 0`` at the first
        controlled sample).
    steps : int
    warmup_steps : int
        Samples at ``u0`` before control starts (fill a delay window with real measurements).
    u0 : array_like of shape (m,), optional
        Command held before control; default the input map's lower bound.
    preview : bool
        Give a trajectory's next ``horizon`` rows to the controller (reference preview), or only
        the current row.
    progress : bool
        Show a tqdm progress bar.

    Returns
    -------
    LoopResult
        ``step_time_s`` is the controller's whole step (filter + MPC), split into
        ``estimator_time_s`` and ``controller_time_s``.
    """
    steps = positive_int(steps, "steps")
    warmup_steps = positive_int(warmup_steps, "warmup_steps", minimum=0)
    dt = positive_float(getattr(plant, "dt", None), "plant.dt")
    im = controller.input_map
    u0 = im.lower if u0 is None else as_array(u0, "u0", ndim=1)
    y0 = _measurement(plant.reset(), "plant.reset()")
    p = y0.shape[0]
    history = [y0]
    for _ in range(warmup_steps):
        history.append(_measurement(plant.step(im.plant_inputs(u0)), "plant.step()"))
    ref_rows = _reference(y_ref, steps, p, dt)
    start = history[:-1] or history[:1]
    controller.reset(np.vstack(start), np.tile(u0, (len(start), 1)), u_held=u0)
    N = int(getattr(controller, "horizon", 1))
    moving = not np.all(ref_rows == ref_rows[:1])
    rec = _Recorder(steps, p, im.n_variables, im.n_plant_inputs, plant, estimate=False)
    z_hat, d_hat = [], []
    y = history[-1]
    rec.sample(0, y, None)
    iterator: Iterable[int] = range(steps)
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(iterator, desc="closed loop", unit="step")
    for k in iterator:
        ref = ref_rows[k + 1 : k + 1 + N] if (preview and moving) else ref_rows[k]
        if preview and moving and ref.shape[0] == 0:
            ref = ref_rows[-1]
        u = controller.step(y, ref)
        st = controller.status
        z_hat.append(np.asarray(st.estimate, dtype=float))
        if st.disturbance is not None:
            d_hat.append(np.asarray(st.disturbance, dtype=float))
        plant_in = im.plant_inputs(u)
        y = _measurement(plant.step(plant_in), "plant.step()")
        rec.step(k, u, plant_in, st, st.mpc_time_s, st.estimator_time_s)
        rec.sample(k + 1, y, None)
    res = rec.result(dt, ref_rows)
    res.z_hat = np.array(z_hat) if z_hat else None
    res.disturbance_hat = np.array(d_hat) if d_hat else None
    return res


def run_open_loop(
    plant: Any,
    U: Any,
    *,
    estimator: Any = None,
    input_map: Any = None,
    y0_history: Any = None,
    progress: bool = False,
) -> LoopResult:
    """Play a precomputed command sequence ``U (steps, m)`` on the plant from its reset.

    Parameters
    ----------
    plant : object
        As in :func:`run_closed_loop`.
    U : array_like, shape (steps, m)
        Commands; ``U[k]`` is held from sample ``k`` to ``k + 1`` (e.g. ``LQR.plan``'s output).
    estimator : LiftedKalmanFilter, optional
        If given, run alongside (initialised as in :func:`run_closed_loop` with ``u0 = U[0]``)
        and its estimates recorded, e.g. to judge a filter on open-loop data.
    input_map : InputMap, optional
        Map from commands to the plant's signals (no clipping here: the sequence is played as
        given); default the raw commands.
    y0_history, progress
        As in :func:`run_closed_loop`.

    Returns
    -------
    LoopResult
        With ``y_ref = None``, ``status`` all None; ``step_time_s`` is the estimator's time.
    """
    U = as_array(U, "U", ndim=2)
    steps = positive_int(U.shape[0], "len(U)")
    dt = positive_float(getattr(plant, "dt", None), "plant.dt")
    n_model = U.shape[1]
    if estimator is not None:
        n_model = int(np.asarray(estimator.model.B).shape[1])
    io = _InputPath(input_map, n_model, U[0], clip=False)
    if io.n_commands != U.shape[1]:
        raise KoopmpcError(f"U must have {io.n_commands} columns (the input map's commands), got {U.shape}")
    y0 = _measurement(plant.reset(), "plant.reset()")
    p = y0.shape[0]
    if estimator is not None:
        _initialize(estimator, y0, y0_history, io.model_input(U[0]))
    rec = _Recorder(steps, p, io.n_commands, io.n_plant, plant, estimate=estimator is not None)
    rec.sample(0, y0, estimator)
    iterator: Iterable[int] = range(steps)
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(iterator, desc="open loop", unit="step")
    for k in iterator:
        plant_in = io.plant_input(U[k])
        y = _measurement(plant.step(plant_in), "plant.step()")
        t0 = time.perf_counter()
        if estimator is not None:
            estimator.update(y, io.model_input(U[k]))
        t1 = time.perf_counter()
        rec.step(k, U[k], plant_in, None, 0.0, t1 - t0)
        rec.sample(k + 1, y, estimator)
    return rec.result(dt, None)


# ---------------------------------------------------------------------- internals
class _InputPath:
    """Commands -> (clipped) commands, plant signals and model inputs, through an optional InputMap."""

    def __init__(self, input_map: Any, n_model_inputs: int, u0: Any, *, clip: bool = True) -> None:
        self.map = input_map
        self._clip = clip and input_map is not None
        if input_map is None:
            self.n_commands = self.n_plant = n_model_inputs
            self._M, self._c = np.eye(n_model_inputs), np.zeros(n_model_inputs)
        else:
            self.n_commands, self.n_plant = input_map.n_variables, input_map.n_plant_inputs
            self._M, self._c = input_map.model_input_map(n_model_inputs)
        if u0 is None:
            u0 = input_map.lower if input_map is not None else np.zeros(self.n_commands)
        u0 = as_array(u0, "u0", ndim=(0, 1)).reshape(-1)
        check_shape(u0, (self.n_commands,), "u0")
        self.u0 = u0
        self._M_pinv: np.ndarray | None = None

    def clip(self, u: Any) -> np.ndarray:
        u = as_array(u, "controller output u", ndim=(0, 1)).reshape(-1)
        check_shape(u, (self.n_commands,), "controller output u")
        return self.map.project(u) if self._clip else u

    def plant_input(self, u: np.ndarray) -> np.ndarray:
        return self.map.plant_inputs(u) if self.map is not None else np.asarray(u, dtype=float)

    def model_input(self, u: np.ndarray) -> np.ndarray:
        return self._M @ u + self._c

    def command_offset(self, d_model: np.ndarray) -> np.ndarray:
        """Commands whose model-input change is closest to ``d_model`` (``M^+ d``)."""
        if self._M_pinv is None:
            self._M_pinv = np.linalg.pinv(self._M)
        return self._M_pinv @ d_model


class _Recorder:
    """Preallocated arrays of a run."""

    def __init__(self, steps: int, p: int, m: int, k: int, plant: Any, *, estimate: bool = True) -> None:
        self.plant = plant
        self.estimate = estimate
        self.y = np.full((steps + 1, p), np.nan)
        self.u = np.zeros((steps, m))
        self.valves = np.zeros((steps, k))
        self.y_true = np.full((steps + 1, p), np.nan) if _true_output(plant) is not None else None
        duty = _valve_duty(plant)
        self.duty = None if duty is None else np.zeros((steps, duty.shape[0]))
        self.z: list[np.ndarray] = []
        self.d: list[np.ndarray] = []
        self.status: list[Any] = [None] * steps
        self.controller_time = np.zeros(steps)
        self.estimator_time = np.zeros(steps)

    def sample(self, i: int, y: np.ndarray, estimator: Any) -> None:
        self.y[i] = y
        if self.y_true is not None:
            self.y_true[i] = _true_output(self.plant)
        if self.estimate and estimator is not None:
            self.z.append(np.asarray(estimator.z, dtype=float).copy())
            d = getattr(estimator, "disturbance", None)
            if d is not None:
                self.d.append(np.asarray(d, dtype=float).copy())

    def step(self, k: int, u: np.ndarray, plant_in: np.ndarray, status: Any, t_ctrl: float, t_est: float) -> None:
        self.u[k] = u
        self.valves[k] = plant_in
        if self.duty is not None:
            self.duty[k] = _valve_duty(self.plant)
        self.status[k] = status
        self.controller_time[k] = t_ctrl
        self.estimator_time[k] = t_est

    def result(self, dt: float, y_ref: np.ndarray | None) -> LoopResult:
        n = self.y.shape[0]
        return LoopResult(
            t=np.arange(n) * dt,
            y=self.y,
            u=self.u,
            valves=self.valves,
            dt=dt,
            z_hat=np.array(self.z) if self.z else None,
            disturbance_hat=np.array(self.d) if self.d else None,
            y_ref=y_ref,
            y_true=self.y_true,
            valves_effective=self.duty,
            status=self.status,
            step_time_s=self.controller_time + self.estimator_time,
            controller_time_s=self.controller_time,
            estimator_time_s=self.estimator_time,
        )


def _control_law(controller: Any) -> Callable[[np.ndarray, np.ndarray, np.ndarray | None], Any]:
    """``law(z, y_ref, d)`` calling the controller's ``step``/``control``/``__call__``."""
    for name in ("step", "control"):
        fn = getattr(controller, name, None)
        if callable(fn):
            break
    else:
        if not callable(controller):
            raise KoopmpcError(
                f"controller must have a step(z, y_ref) or control(z, y_ref) method or be callable, "
                f"got {type(controller).__name__}"
            )
        fn = controller
    try:
        params = inspect.signature(fn).parameters.values()
        takes_d = any(q.name == "disturbance" or q.kind is q.VAR_KEYWORD for q in params)
    except (TypeError, ValueError):  # builtins without a signature
        takes_d = False

    def law(z: np.ndarray, y_ref: np.ndarray, d: np.ndarray | None) -> Any:
        if d is None:
            return fn(z, y_ref)
        if takes_d:
            return fn(z, y_ref, disturbance=d)
        return fn(z, y_ref - d)  # the contract: offset-free control tracks y_ref - d

    return law


def _reference(y_ref: Any, steps: int, p: int, dt: float) -> np.ndarray:
    """Reference rows ``(steps + 1, p)`` from a constant, a trajectory or a function of time."""
    if callable(y_ref):
        rows = np.empty((steps + 1, p))
        for k in range(steps + 1):
            r = as_array(y_ref(k * dt), f"y_ref({k * dt:g})", ndim=1)
            check_shape(r, (p,), f"y_ref({k * dt:g})")
            rows[k] = r
    else:
        arr = as_array(y_ref, "y_ref", ndim=(1, 2))
        if arr.ndim == 1:
            check_shape(arr, (p,), "y_ref")
            rows = np.tile(arr, (steps + 1, 1))
        else:
            if arr.shape[1] != p or arr.shape[0] not in (steps, steps + 1):
                raise KoopmpcError(
                    f"y_ref as a trajectory must have shape ({steps}, {p}) or ({steps + 1}, {p}), got {arr.shape}"
                )
            rows = arr if arr.shape[0] == steps + 1 else np.vstack([arr, arr[-1:]])
    return rows


def _initialize(estimator: Any, y0: np.ndarray, y0_history: Any, u_model: np.ndarray) -> None:
    """Start the estimator from the lift of the initial history, the model input held before it.

    Without ``y0_history`` the plant is taken to start at rest: the reset measurement repeated, and
    a marker lost at the reset takes the model's rest output (no warning: that is the assumption).
    """
    from koopmpc.estimation import LiftedKalmanFilter

    if y0_history is None:
        y_hist = np.tile(y0, (max(1, int(getattr(estimator, "history_length", 1))), 1))
    else:
        hist = as_array(y0_history, "y0_history", ndim=2, allow_nan=True)
        check_shape(hist, (None, y0.shape[0]), "y0_history")
        y_hist = np.vstack([hist, y0[None, :]])
    u_hist = np.tile(u_model, (max(1, int(getattr(estimator, "input_history_length", 0))), 1))
    if isinstance(estimator, LiftedKalmanFilter):
        estimator.initialize_from_history(y_hist, u_hist, warn=y0_history is not None)
    else:
        estimator.initialize_from_history(y_hist, u_hist)


def _measurement(y: Any, where: str) -> np.ndarray:
    return as_array(y, f"the measurement returned by {where}", ndim=1, allow_nan=True)


def _true_output(plant: Any) -> np.ndarray | None:
    fn = getattr(plant, "true_output", None)
    if callable(fn):
        return np.asarray(fn(), dtype=float)
    value = getattr(plant, "markers_mm", None)
    return None if value is None else np.asarray(value, dtype=float)


def _valve_duty(plant: Any) -> np.ndarray | None:
    value = getattr(plant, "valve_duty", None)
    return None if value is None else np.asarray(value, dtype=float).reshape(-1)


def _status_text(status: Any) -> str:
    return "" if status is None else str(status)
