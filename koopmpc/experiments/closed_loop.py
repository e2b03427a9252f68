"""Closed-loop Koopman control of the simulated arm (beyond the paper): the runs.

The paper plays its LQR input sequence open loop (eq. optControl): nothing corrects what the
model gets wrong. Here the same lifted models run in closed loop on noisy markers with lost
readings, through the library's :class:`~koopmpc.control.KoopmanController`:

* :func:`arm_controller`: the controller with the library's defaults and the valves' play.
* the arm is described by a :class:`~koopmpc.plants.ArmSpec` (nominal or mismatched,
  imperfections switched off, marker noise and dropout, an optional :class:`~koopmpc.plants.Push`
  on the tip), picklable so that runs can go to worker processes.
* :func:`run_pose_controller`, :func:`run_open_loop_lqr`, :func:`replay_open_loop`,
  :func:`run_tracking_open_loop`: one experiment each, returning a :class:`ClosedLoopRun` with
  its error metrics and per-sample timing; :func:`rotating_trajectory` a moving target.
* :func:`koopmpc.experiments.closed_loop_study.run_closed_loop_study`: step 6 of
  :mod:`koopmpc.reproduce`.

Why these settings: ``docs/closed_loop.md``.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from koopmpc._validation import as_array, positive_float, positive_int
from koopmpc.control.controller import KoopmanController
from koopmpc.control.input_map import InputMap
from koopmpc.control.lqr import LQR
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.estimation.kalman import fill_missing_history
from koopmpc.estimation.noise import NoiseModel, noise_model
from koopmpc.experiments.lqr_poses import (
    STEADY_WINDOW_S,
    count_bound_violations,
    make_lqr,
    pose_error_mm,
    rest_history,
    run_lqr_pose,
)
from koopmpc.loop import LoopResult, run_controller, run_open_loop
from koopmpc.plants.helical_arm import HelicalArm
from koopmpc.plants.parameters import ArmParameters

__all__ = [
    "ARM_VALVE_PLAY",
    "ClosedLoopRun",
    "NoiseModel",
    "arm_controller",
    "noise_model",
    "replay_open_loop",
    "rotating_trajectory",
    "run_open_loop_lqr",
    "run_pose_controller",
    "run_tracking_open_loop",
]

#: The valves' play (half-width, duty): a property of the hardware that a lab measures once
#: (docs/plant.md), given to every model's controller alike.
ARM_VALVE_PLAY = 0.04


# ============================================================================ controllers
def arm_controller(model: Any, noise: NoiseModel | Dataset, *, rest_output: Any = None, **options: Any) -> Any:
    """The arm's :class:`~koopmpc.control.KoopmanController`: the library's defaults and the valves' play.

    Parameters
    ----------
    model : KoopmanModel
        Full or reduced (the same settings for every model).
    noise : NoiseModel or Dataset
        The model's noise model (:func:`~koopmpc.estimation.noise_model`) or the recording to
        estimate it from (the verification half).
    rest_output : array_like of shape (p,), optional
        The arm's rest pose (markers lost since the start take it).
    **options
        :class:`~koopmpc.control.KoopmanController` keywords that differ from the defaults
        (the ablation's rows); ``valve_play`` defaults to :data:`ARM_VALVE_PLAY`.

    Returns
    -------
    KoopmanController
    """
    if isinstance(noise, Dataset):
        noise = noise_model(model, noise)
    options.setdefault("valve_play", ARM_VALVE_PLAY)
    with warnings.catch_warnings():
        # the model check's warning (a lift that leaves the outputs unreconstructed): the study
        # reports the controller's choice, ``controller.check``, in its tables instead
        warnings.simplefilter("ignore", NumericalWarning)
        return KoopmanController(model, noise=noise, input_map=InputMap.valves(), rest_output=rest_output,
                                 **options)



# ============================================================================ runs
@dataclass
class ClosedLoopRun:
    """One run on the arm (closed or open loop) with its metrics.

    Attributes
    ----------
    name : str
        What ran (``"closed_loop_mpc"``, ``"open_loop_lqr"``, an ablation's name, ...).
    pose, arm, model : str
        Target name, :attr:`koopmpc.plants.ArmSpec.label`, model label (``"full"``, ``"35"``, ...).
    n_lift : int
    t : numpy.ndarray of shape (T + 1,)
        Time (s); 0 at the first command after the rest hold.
    y, y_true : numpy.ndarray of shape (T + 1, p)
        Measured (noisy, NaN = lost) and true markers (mm).
    u : numpy.ndarray of shape (T, m)
        Commands.
    y_ref : numpy.ndarray of shape (p,) or (T + 1, p)
        Target (mm).
    error_mm : numpy.ndarray of shape (T + 1,)
        RMS over markers of the true markers' distance to the target.
    start_error_mm, steady_state_error_mm, rms_error_mm : float
        ``error_mm[0]``; RMS of ``error_mm`` over the last :data:`STEADY_WINDOW_S`; over the run.
    mean_abs_du : float
        Mean absolute command change per sample (duty): smoothness.
    bound_violations : int
        Commands or valve signals outside their bounds (must be 0).
    step_time_ms : dict
        Controller + estimator time per sample: ``median``, ``p95``, ``max`` (ms).
    n_fallbacks : int
        MPC solves that failed and used a fallback.
    disturbance : numpy.ndarray of shape (T + 1, p), optional
        The filter's disturbance estimates (offset-free runs).
    info : dict
    """

    name: str
    pose: str
    arm: str
    model: str
    n_lift: int
    t: np.ndarray
    y: np.ndarray
    y_true: np.ndarray
    u: np.ndarray
    y_ref: np.ndarray
    error_mm: np.ndarray
    start_error_mm: float
    steady_state_error_mm: float
    rms_error_mm: float
    mean_abs_du: float
    bound_violations: int
    step_time_ms: dict[str, float] = field(default_factory=dict)
    n_fallbacks: int = 0
    disturbance: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """Scalar results (for CSV/JSON)."""
        return {
            "name": self.name, "pose": self.pose, "arm": self.arm, "model": self.model, "n_lift": self.n_lift,
            "seconds": float(self.t[-1]), "start_error_mm": self.start_error_mm,
            "steady_state_error_mm": self.steady_state_error_mm, "rms_error_mm": self.rms_error_mm,
            "mean_abs_du": self.mean_abs_du, "bound_violations": self.bound_violations,
            "n_fallbacks": self.n_fallbacks, **{f"step_{k}_ms": v for k, v in self.step_time_ms.items()},
            **{k: v for k, v in self.info.items() if isinstance(v, (int, float, str, bool)) or v is None},
        }

    def error_after(self, t_s: float) -> float:
        """RMS of :attr:`error_mm` from ``t_s`` on (mm)."""
        e = self.error_mm[self.t >= t_s]
        e = e[np.isfinite(e)]
        return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


def _metrics(err: np.ndarray, dt: float, window_s: float = STEADY_WINDOW_S) -> tuple[float, float, float]:
    k = max(1, min(err.size, round(window_s / dt)))
    finite = err[np.isfinite(err)]
    rms = float(np.sqrt(np.mean(finite**2))) if finite.size else float("nan")
    return float(err[0]), float(np.sqrt(np.nanmean(err[-k:] ** 2))), rms


def _target(pose: Any) -> tuple[np.ndarray, str]:
    y_ref = getattr(pose, "y_ref", pose)
    return as_array(y_ref, "pose", ndim=(1, 2)), str(getattr(pose, "name", "pose"))


def _mean_abs_du(u: np.ndarray) -> float:
    return float(np.mean(np.abs(np.diff(u, axis=0)))) if u.shape[0] > 1 else 0.0


def run_pose_controller(
    controller: Any,
    arm: Callable[[], Any],
    pose: Any,
    seconds: float,
    *,
    preview: bool = True,
    name: str = "closed_loop_mpc",
    model_label: str = "full",
) -> ClosedLoopRun:
    """A :class:`~koopmpc.control.KoopmanController` from rest to a pose (or along a trajectory) on a fresh plant.

    The plant is reset and held at the rest command (the input map's lower bound, 0 kPa) for
    ``history_length - 1`` samples that fill the delay window; then every sample
    ``u = controller.step(y, y_ref)`` (:func:`koopmpc.loop.run_controller`).

    Parameters
    ----------
    controller : KoopmanController
    arm : callable
        Returns a fresh plant (e.g. a :class:`~koopmpc.plants.ArmSpec`).
    pose : TargetPose or array_like of shape (p,) or (T + 1, p)
        Target (mm): constant, or one row per sample.
    seconds : float
        Controlled time (s).
    preview : bool
        Give a trajectory's next ``horizon`` rows to the controller (reference preview).
    name, model_label : str
        Recorded in the result.

    Returns
    -------
    ClosedLoopRun
    """
    seconds = positive_float(seconds, "seconds")
    y_ref, pose_name = _target(pose)
    plant = arm()
    dt = positive_float(plant.dt, "plant.dt")
    steps = max(1, round(seconds / dt))
    if y_ref.ndim == 2 and y_ref.shape[0] not in (steps, steps + 1):
        raise KoopmpcError(f"pose as a trajectory must have {steps + 1} rows for {seconds} s, got {y_ref.shape[0]}")
    model = controller.model
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        res = run_controller(plant, controller, y_ref, steps, preview=preview,
                             warmup_steps=model.observables.history_length - 1)
    return _from_loop(res, name, pose_name, getattr(arm, "label", type(plant).__name__), model_label,
                      int(np.asarray(model.A).shape[0]), controller.input_map)


def _from_loop(res: LoopResult, name: str, pose: str, arm: str, model: str, n_lift: int, im: InputMap) -> ClosedLoopRun:
    err = res.marker_error_mm()
    start, ss, rms = _metrics(err, res.dt)
    times = res.step_time_s * 1e3
    assert res.y_ref is not None  # (run_controller records the reference)
    return ClosedLoopRun(
        name=name, pose=pose, arm=arm, model=model, n_lift=n_lift, t=res.t, y=res.y,
        y_true=res.y_true if res.y_true is not None else res.y, u=res.u, y_ref=res.y_ref, error_mm=err,
        start_error_mm=start, steady_state_error_mm=ss, rms_error_mm=rms, mean_abs_du=_mean_abs_du(res.u),
        bound_violations=count_bound_violations(res.u, res.valves, im),
        step_time_ms={"median": float(np.median(times)), "p95": float(np.percentile(times, 95)),
                      "max": float(np.max(times))},
        n_fallbacks=sum(1 for s in res.status if getattr(s, "fallback", None) is not None),
        disturbance=res.disturbance_hat,
    )


def _rest_history(arm: Callable[[], Any], h: int, im: InputMap, rest_output: Any) -> np.ndarray:
    hist = rest_history(arm(), h, im.plant_inputs(im.lower))
    return fill_missing_history(hist, None if rest_output is None else as_array(rest_output, "rest_output", ndim=1))


def replay_open_loop(
    U: Any,
    arm: Callable[[], Any],
    pose: Any,
    *,
    warmup_steps: int = 10,
    name: str = "open_loop_lqr",
    model_label: str = "full",
    n_lift: int = 0,
) -> ClosedLoopRun:
    """Play a precomputed plan (e.g. an LQR plan) open loop on a fresh plant after the rest hold.

    Parameters
    ----------
    U : array_like of shape (T, 3)
        Commands (duty).
    arm : callable
        Returns a fresh plant.
    pose : TargetPose or array_like of shape (p,) or (T + 1, p)
        Target for the error (mm).
    warmup_steps : int
        Samples held at the rest command first (the model's ``history_length - 1``).
    name, model_label : str
    n_lift : int
        Recorded.

    Returns
    -------
    ClosedLoopRun
    """
    im = InputMap.valves()
    U = as_array(U, "U", ndim=2)
    y_ref, pose_name = _target(pose)
    warm = np.tile(im.lower, (positive_int(warmup_steps, "warmup_steps", minimum=0), 1))
    res = run_open_loop(arm(), np.vstack([warm, U]), input_map=im)
    k0 = warm.shape[0]
    y = res.y[k0:]
    y_true = (res.y_true if res.y_true is not None else res.y)[k0:]
    err = pose_error_mm(y_true, y_ref)
    start, ss, rms = _metrics(err, res.dt)
    return ClosedLoopRun(
        name=name, pose=pose_name, arm=getattr(arm, "label", "arm"), model=model_label, n_lift=n_lift,
        t=np.arange(y.shape[0]) * res.dt, y=y, y_true=y_true, u=res.u[k0:], y_ref=y_ref, error_mm=err,
        start_error_mm=start, steady_state_error_mm=ss, rms_error_mm=rms, mean_abs_du=_mean_abs_du(U),
        bound_violations=count_bound_violations(res.u[k0:], res.valves[k0:], im),
    )


def run_open_loop_lqr(
    model: Any,
    arm: Callable[[], Any],
    pose: Any,
    seconds: float,
    *,
    R: Any = None,
    controller: LQR | None = None,
    rest_output: Any = None,
    model_label: str = "full",
) -> ClosedLoopRun:
    """The paper's method on an arm, as the open-loop pose study runs it (eq. optControl).

    :func:`koopmpc.experiments.poses.run_lqr_pose` with the study's LQR
    (:func:`~koopmpc.experiments.poses.make_lqr`): the arm is reset and held at rest for
    ``history_length - 1`` samples, ``z0`` is lifted from those noisy samples (lost readings
    held per channel, never-seen markers take ``rest_output``), the plan is computed on the
    model and played on a fresh arm after the same hold.

    Parameters
    ----------
    model : KoopmanModel
    arm : callable
        Returns a fresh plant (deterministic for its seed), e.g. :class:`~koopmpc.plants.ArmSpec`.
    pose : TargetPose or array_like of shape (p,)
    seconds : float
    R : float, optional
        Command weight per duty^2 (default the pose study's).
    controller : LQR, optional
        Prebuilt (saves the Riccati solve).
    rest_output : array_like of shape (p,), optional
    model_label : str

    Returns
    -------
    ClosedLoopRun
        ``info["n_clipped"]``: plan steps clipped to the bounds.
    """
    lqr = controller if controller is not None else make_lqr(model, **({} if R is None else {"R": R}))
    im = lqr.input_map or InputMap.valves()
    history = _rest_history(arm, model.observables.history_length, im, rest_output)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)  # the filled history differs from the raw one
        r = run_lqr_pose(model, arm, pose, seconds=positive_float(seconds, "seconds"), controller=lqr,
                         model_label=model_label, history=history)
    start, ss, rms = _metrics(r.error_mm, r.dt)
    return ClosedLoopRun(
        name="open_loop_lqr", pose=r.pose, arm=getattr(arm, "label", "arm"), model=model_label, n_lift=r.n_lift,
        t=r.t, y=r.y, y_true=r.y_true, u=r.u, y_ref=r.y_ref, error_mm=r.error_mm, start_error_mm=start,
        steady_state_error_mm=ss, rms_error_mm=rms, mean_abs_du=_mean_abs_du(r.u),
        bound_violations=r.bound_violations, info={"n_clipped": int(r.n_clipped)},
    )


# ============================================================================ tracking
def rotating_trajectory(
    seconds: float,
    *,
    period_s: float = 12.0,
    center: float = 0.575,
    amplitude: float = 0.2,
    figure_eight: bool = False,
    settle_s: float = 6.0,
) -> tuple[np.ndarray, np.ndarray]:
    """A reachable moving target: the ideal arm's markers under a rotating muscle activation.

    Muscle ``k`` gets ``center + amplitude * w_k(t)`` with ``w_k = cos(2 pi t / period - 2 pi k
    / 3)`` (a rotating activation that swings the tip around a closed loop about the axis;
    ``figure_eight`` adds a second harmonic so the path folds). The noise-free arm without
    imperfections (:meth:`ArmParameters.clean`) is driven with it after ``settle_s`` of ramp-in
    from rest, and its true markers are the target: reachable by construction for that arm.

    Parameters
    ----------
    seconds : float
        Length of the target (s).
    period_s, center, amplitude : float
        Of the activation (s, duty, duty); ``center +- amplitude`` within [0.3, 0.85].
    figure_eight : bool
    settle_s : float
        Ramp-in before the target starts (s).

    Returns
    -------
    y_ref : numpy.ndarray of shape (T + 1, 45)
        Target markers per sample (mm), ``T = round(seconds * 30)``.
    u_ff : numpy.ndarray of shape (T, 3)
        The activation that produced it (a feed-forward to compare with).
    """
    seconds = positive_float(seconds, "seconds")
    period_s = positive_float(period_s, "period_s")
    if not (0.3 <= center - amplitude and center + amplitude <= 0.85):
        raise KoopmpcError(f"center +- amplitude must lie in [0.3, 0.85], got {center} +- {amplitude}")
    arm = HelicalArm(seed=0, marker_noise_mm=0.0, params=ArmParameters.clean())
    dt = arm.dt
    n_settle = round(max(0.0, settle_s) / dt)
    t = (np.arange(n_settle + round(seconds / dt)) - n_settle) * dt
    phase = 2 * np.pi * t[:, None] / period_s - 2 * np.pi * np.arange(3)[None, :] / 3
    wave = np.cos(phase) + (0.6 * np.cos(2 * phase + np.pi / 2) if figure_eight else 0.0)
    wave = wave / np.max(np.abs(wave))
    ramp = np.clip((t + n_settle * dt) / max(n_settle * dt, dt), 0.0, 1.0)[:, None]
    U = np.clip(0.3 + ramp * ((center - 0.3) + amplitude * wave), 0.3, 0.85)
    arm.reset()
    Y = [arm.markers_mm.copy()]
    for u in U:
        arm.step(u)
        Y.append(arm.markers_mm.copy())
    return np.asarray(Y)[n_settle:], U[n_settle:]


def run_tracking_open_loop(
    model: Any,
    arm: Callable[[], Any],
    trajectory: Any,
    *,
    R: Any = None,
    U: Any = None,
    rest_output: Any = None,
    name: str = "open_loop_lqr",
    model_label: str = "full",
) -> ClosedLoopRun:
    """Open loop along a moving target: the study's LQR law rolled out on the model, or given commands ``U``.

    Parameters
    ----------
    model : KoopmanModel
    arm : callable
    trajectory : array_like of shape (T + 1, p)
    R : float, optional
        LQR command weight per duty^2 (default the pose study's; :func:`~koopmpc.experiments.poses.make_lqr`).
    U : array_like of shape (T, 3), optional
        Commands to play instead (e.g. the feed-forward of :func:`rotating_trajectory`).
    rest_output : array_like of shape (p,), optional
    name, model_label : str

    Returns
    -------
    ClosedLoopRun
    """
    traj = as_array(trajectory, "trajectory", ndim=2)
    h = model.observables.history_length
    if U is None:
        lqr = make_lqr(model, **({} if R is None else {"R": R}))
        assert lqr.input_map is not None  # (make_lqr always sets one)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumericalWarning)
            z0 = model.lift(_rest_history(arm, h, lqr.input_map, rest_output))
            # the law rolled out on the model along the target, clipped as it goes (an open-loop plan)
            U = lqr.plan(z0, traj[:-1], traj.shape[0] - 1, clip="rollout")
    run = replay_open_loop(InputMap.valves().project(as_array(U, "U", ndim=2)), arm, traj, warmup_steps=h - 1,
                           name=name, model_label=model_label, n_lift=int(np.asarray(model.A).shape[0]))
    run.pose = "trajectory"
    return run
