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
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from koopmpc._validation import as_array, check_shape, positive_float, positive_int
from koopmpc.control.input_map import InputMap
from koopmpc.errors import KoopmpcError
from koopmpc.loop_result import LoopResult
from koopmpc.protocols import ControlLaw, Estimator, OutputFeedback, Plant, RateAwareController, StateFeedback

__all__ = ["LoopResult", "run_closed_loop", "run_controller", "run_open_loop"]


# ---------------------------------------------------------------------- runs
def run_closed_loop(
    plant: Plant,
    controller: StateFeedback | ControlLaw,
    estimator: Estimator,
    y_ref: ArrayLike | Callable[[float], ArrayLike],
    steps: int,
    *,
    input_map: InputMap | None = None,
    y0_history: ArrayLike | None = None,
    u0: ArrayLike | None = None,
    warmup_steps: int = 0,
    progress: bool = False,
) -> LoopResult:
    """Run ``steps`` samples of output feedback: controller on the estimator's state, plant in the loop.

    Parameters
    ----------
    plant : Plant
        ``.reset() -> y (p,)``, ``.step(plant_inputs) -> y (p,)``, ``.dt`` (s), e.g.
        :class:`koopmpc.plants.HelicalArm` (:class:`koopmpc.protocols.Plant`). Optional:
        ``.true_output()`` or ``.markers_mm`` (noise-free outputs, recorded as
        :attr:`LoopResult.y_true`) and ``.valve_duty``.
    controller : StateFeedback or ControlLaw
        An object with ``.step(z, y_ref, disturbance=None) -> u`` (:class:`MPC`, :class:`LQR`;
        :class:`koopmpc.protocols.StateFeedback`), or a plain function ``(z, y_ref) -> u``; an
        object's ``.status`` is recorded each step. With an output-disturbance estimator the
        disturbance is passed to an object as ``disturbance=``, and to a function as the
        shifted reference ``y_ref - d``. A controller that remembers its last input
        (:class:`koopmpc.protocols.RateAwareController`: ``u_prev`` and ``reset(u_prev=)``, the
        MPC) is reset with ``u0`` first, so its rate terms apply from the first move and no
        second QP is built during the loop.
    estimator : Estimator
        E.g. :class:`~koopmpc.estimation.LiftedKalmanFilter` (:class:`koopmpc.protocols.Estimator`):
        ``.initialize_from_history(y_history, u_history, warn=)``, ``.update(y, u) -> z``,
        ``.model`` (its ``B`` gives the model's inputs), ``.history_length``,
        ``.input_history_length``, ``.z`` and ``.disturbance``/``.disturbance_model``. With
        ``disturbance_model == "input"`` the command sent is the controller's minus the
        disturbance estimate (``u - d``, so that the plant's effective input is what the
        controller asked for), clipped to the bounds.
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
    kind = estimator.disturbance_model

    if isinstance(controller, RateAwareController):
        # the controller learns the input applied before the loop (MPC: its rate penalty and
        # limits apply from the first move, and no second QP is built during the loop)
        controller.reset(u_prev=io.u0)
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
            assert d is not None  # (an input-disturbance estimator has an estimate)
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
    plant: Plant,
    controller: OutputFeedback,
    y_ref: ArrayLike | Callable[[float], ArrayLike],
    steps: int,
    *,
    warmup_steps: int = 0,
    u0: ArrayLike | None = None,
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
    plant : Plant
        As in :func:`run_closed_loop`.
    controller : OutputFeedback
        E.g. :class:`~koopmpc.control.KoopmanController` (:class:`koopmpc.protocols.OutputFeedback`):
        ``reset(y_history, u_history, u_held=)``, ``step(y, y_ref) -> u``, ``input_map``,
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
        if st is None:
            raise KoopmpcError(f"{type(controller).__name__}.step() left no status")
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
    plant: Plant,
    U: ArrayLike,
    *,
    estimator: Estimator | None = None,
    input_map: InputMap | None = None,
    y0_history: ArrayLike | None = None,
    progress: bool = False,
) -> LoopResult:
    """Play a precomputed command sequence ``U (steps, m)`` on the plant from its reset.

    Parameters
    ----------
    plant : Plant
        As in :func:`run_closed_loop`.
    U : array_like, shape (steps, m)
        Commands; ``U[k]`` is held from sample ``k`` to ``k + 1`` (e.g. ``LQR.plan``'s output).
    estimator : Estimator, optional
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


def _control_law(controller: StateFeedback | ControlLaw) -> Callable[[np.ndarray, np.ndarray, np.ndarray | None], Any]:
    """``law(z, y_ref, d)``: a state feedback's ``step`` (``disturbance=d``) or a control law of ``y_ref - d``."""
    if isinstance(controller, StateFeedback):
        step = controller.step

        def feedback(z: np.ndarray, y_ref: np.ndarray, d: np.ndarray | None) -> Any:
            return step(z, y_ref) if d is None else step(z, y_ref, disturbance=d)

        return feedback
    if not callable(controller):
        raise KoopmpcError(
            f"controller must have a step(z, y_ref, disturbance=None) method or be a function (z, y_ref) -> u, "
            f"got {type(controller).__name__}"
        )
    fn = controller

    def law(z: np.ndarray, y_ref: np.ndarray, d: np.ndarray | None) -> Any:
        if d is None:
            return fn(z, y_ref)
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


def _initialize(estimator: Estimator, y0: np.ndarray, y0_history: ArrayLike | None, u_model: np.ndarray) -> None:
    """Start the estimator from the lift of the initial history, the model input held before it.

    Without ``y0_history`` the plant is taken to start at rest: the reset measurement repeated, and
    a marker lost at the reset takes the model's rest output (no warning: that is the assumption).
    """
    if y0_history is None:
        y_hist = np.tile(y0, (max(1, int(estimator.history_length)), 1))
    else:
        hist = as_array(y0_history, "y0_history", ndim=2, allow_nan=True)
        check_shape(hist, (None, y0.shape[0]), "y0_history")
        y_hist = np.vstack([hist, y0[None, :]])
    u_hist = np.tile(u_model, (max(1, int(estimator.input_history_length)), 1))
    estimator.initialize_from_history(y_hist, u_hist, warn=y0_history is not None)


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
