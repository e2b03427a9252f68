"""Closed-loop Koopman MPC with a lifted Kalman filter on the simulated arm (beyond the paper).

The paper plays its LQR input sequence open loop (eq. optControl): nothing corrects what the
model gets wrong. Here the same lifted models (the full 10-delay model and its modal
reductions) run in closed loop on noisy markers with lost readings:

* :func:`make_estimator`: a steady-state :class:`~koopmpc.estimation.LiftedKalmanFilter` with an
  output disturbance (offset-free estimation), process noise from the model's one-step lifted
  residuals, and a measurement noise that adds to the markers' noise what the model's lifted
  state cannot reconstruct of them (:func:`noise_model`; zero for the full delay model, several
  mm for modal reductions). :class:`RestStartFilter` starts it from the arm at rest.
* :func:`make_controller`: constrained MPC with weights in physical units (per mm^2 of marker
  error, per duty^2 of command and of command change); :func:`recommended_weights` gives the
  ones that worked for full and reduced models.
* :class:`ArmSpec` and :class:`Push`: picklable descriptions of the arm (nominal or mismatched,
  marker noise and dropout, an optional push on the tip) so that runs can go to worker
  processes.
* :func:`run_pose_closed_loop`, :func:`run_open_loop_lqr`, :func:`replay_open_loop`,
  :func:`run_tracking`, :func:`run_tracking_open_loop`: one experiment each, returning a
  :class:`ClosedLoopRun` with its error metrics and per-sample timing.
* :func:`run_closed_loop_study`: step 6 of :mod:`koopmpc.reproduce` (tables, figures, report).

Why these settings: ``docs/closed_loop.md``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from koopmpc._validation import as_array, check_shape, positive_float, positive_int
from koopmpc.control.input_map import InputMap
from koopmpc.control.lqr import LQR
from koopmpc.control.mpc import MPC
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.estimation.kalman import LiftedKalmanFilter, fill_missing_history
from koopmpc.estimation.noise import estimate_process_noise
from koopmpc.experiments.poses import DEFAULT_Q_PER_MM2, STEADY_WINDOW_S, write_rows_csv
from koopmpc.files import write_text_atomic
from koopmpc.loop import LoopResult, run_closed_loop, run_open_loop

__all__ = [
    "ArmSpec",
    "ClosedLoopRun",
    "DirectLift",
    "EstimatorSettings",
    "NoiseModel",
    "Push",
    "PushedArm",
    "RestStartFilter",
    "make_controller",
    "make_estimator",
    "noise_model",
    "recommended_weights",
    "replay_open_loop",
    "rotating_trajectory",
    "run_closed_loop_study",
    "run_open_loop_lqr",
    "run_pose_closed_loop",
    "run_tracking",
    "run_tracking_open_loop",
    "side_load",
]

#: MPC horizon (samples, 1 s); the output weight (per mm^2 on every marker coordinate) and the
#: steady-state window are the open-loop pose study's (DEFAULT_Q_PER_MM2, STEADY_WINDOW_S).
DEFAULT_HORIZON = 30
#: Command and command-change weights (per duty^2) that worked on the realistic arm: the
#: values for the full delay model (docs/plant.md, "Controller weights"), ten times the
#: rate weight for modal reductions, whose larger prediction errors made the lighter weights
#: unstable (``docs/closed_loop.md``).
FULL_MODEL_WEIGHTS = (3e5, 1e5)
REDUCED_MODEL_WEIGHTS = (1e6, 1e6)
#: Random-walk variance of the output disturbance per sample (mm^2): it follows a new offset
#: within a few samples; 1e-4 (the filter's default ratio for 0.1 mm markers) took tens of
#: seconds on the raw-coordinate model, whose constant mode (eigenvalue 1) it competes with.
DEFAULT_DISTURBANCE_NOISE_MM2 = 0.1
#: Fraction of marker readings lost in the closed-loop trials.
DEFAULT_DROPOUT = 0.1


# ============================================================================ estimators
@dataclass(frozen=True)
class NoiseModel:
    """Covariances for a model's filter, estimated from (verification) data.

    Attributes
    ----------
    process_noise : numpy.ndarray of shape (n, n)
        Second moment of the one-step lifted residuals (:func:`estimate_process_noise`).
    reconstruction_variance : numpy.ndarray of shape (p,)
        Per-channel variance (mm^2) about its mean of ``y_t - C lift(history_t)``: what the
        lifted state cannot represent of the current measurement (zero for a full delay
        model, whose ``C`` selects ``y_t``; several mm^2 for modal reductions).
    reconstruction_rms_mm : float
        RMS over channels and samples of that error, mean included (for reports).
    """

    process_noise: np.ndarray
    reconstruction_variance: np.ndarray
    reconstruction_rms_mm: float = 0.0


def noise_model(model: Any, data: Dataset) -> NoiseModel:
    """Estimate the :class:`NoiseModel` of ``model`` from ``data``.

    Parameters
    ----------
    model : KoopmanModel
        With observables (reduced models included).
    data : Dataset
        Recordings the model was not fitted on (the verification half).

    Returns
    -------
    NoiseModel
    """
    obs = getattr(model, "observables", None)
    if obs is None:
        raise KoopmpcError("model must have observables (to lift data), got none")
    Q = estimate_process_noise(model, data)
    C = np.asarray(model.C)
    total, total_sq, count = np.zeros(C.shape[0]), np.zeros(C.shape[0]), 0
    for chunk in obs.snapshot_chunks(data):
        E = chunk.Y - chunk.Z @ C.T
        total += E.sum(axis=0)
        total_sq += (E**2).sum(axis=0)
        count += E.shape[0]
    if count == 0:
        raise KoopmpcError("data holds no complete snapshot pair to estimate the reconstruction error from")
    mean = total / count
    var = np.maximum(total_sq / count - mean**2, 0.0)
    return NoiseModel(process_noise=Q, reconstruction_variance=var,
                      reconstruction_rms_mm=float(np.sqrt(np.mean(total_sq / count))))


def _start_history(model: Any, y_history: Any, u_history: Any, rest_output: np.ndarray | None) -> np.ndarray:
    """The measurement history with lost readings held; never-seen channels take ``rest_output``.

    Where ``rest_output`` is NaN (or not given) they take the model's equilibrium output for the
    last command of ``u_history`` instead.
    """
    y = as_array(y_history, "y_history", ndim=(1, 2), allow_nan=True)
    y = y[None, :] if y.ndim == 1 else y
    p = int(np.asarray(model.C).shape[0])
    check_shape(y, (None, p), "y_history")
    fallback = np.full(p, np.nan) if rest_output is None else np.array(rest_output, dtype=float)
    unseen = ~np.isfinite(y).any(axis=0)
    if np.any(unseen & ~np.isfinite(fallback)):
        # the model's own equilibrium for the held command (unreliable for a raw-coordinate fit)
        A, B, C = np.asarray(model.A), np.asarray(model.B), np.asarray(model.C)
        m = B.shape[1]
        u = np.zeros((1, m)) if u_history is None else as_array(u_history, "u_history", ndim=(1, 2)).reshape(-1, m)
        z_eq, *_ = np.linalg.lstsq(np.eye(A.shape[0]) - A, B @ u[-1], rcond=None)
        fallback = np.where(np.isfinite(fallback), fallback, C @ z_eq)
    return fill_missing_history(y, fallback)


def _rest_vector(rest_output: Any, p: int) -> np.ndarray | None:
    if rest_output is None:
        return None
    r = as_array(rest_output, "rest_output", ndim=1, allow_nan=True)
    check_shape(r, (p,), "rest_output")
    return r


class RestStartFilter(LiftedKalmanFilter):
    """A lifted Kalman filter that starts from the arm at rest.

    Differs from :class:`~koopmpc.estimation.LiftedKalmanFilter` only in
    :meth:`initialize_from_history`: a marker lost in the whole start-up history takes its
    value in ``rest_output`` (the arm's rest pose; a raw-coordinate model's own equilibrium,
    the base class's fallback, is meaningless when ``A`` has an eigenvalue at 1), and the
    output disturbance starts at the lift's reconstruction error of the current sample
    ``y_t - C z_0`` (zero for a full delay model; several mm for a modal reduction, which would
    otherwise start with a large output error it does not have).

    Parameters
    ----------
    model, process_noise, measurement_noise
        As for :class:`~koopmpc.estimation.LiftedKalmanFilter`.
    rest_output : array_like of shape (p,), optional
        Outputs at rest (mm); NaN entries unknown (those take the model's equilibrium).
    **kwargs
        Further :class:`~koopmpc.estimation.LiftedKalmanFilter` arguments (default mode
        ``"steady_state"``: a fixed gain; timings in ``docs/benchmarks.md``).
    """

    def __init__(self, model: Any, process_noise: Any, measurement_noise: Any, *, rest_output: Any = None,
                 **kwargs: Any) -> None:
        kwargs.setdefault("mode", "steady_state")
        super().__init__(model, process_noise, measurement_noise, **kwargs)
        self.rest_output = _rest_vector(rest_output, int(np.asarray(model.C).shape[0]))

    def initialize_from_history(
        self, y_history: Any, u_history: Any = None, *, P0: Any = None, d0: Any = None, warn: bool = True
    ) -> np.ndarray:
        """Reset from the lift of a measured history (see the class notes) and return ``z``.

        Parameters
        ----------
        y_history : array_like of shape (h, p)
            Oldest first, the current sample last; NaN = lost.
        u_history : array_like of shape (k, m), optional
            Model inputs before the current sample.
        P0, d0
            As in :meth:`LiftedKalmanFilter.reset`.
        warn : bool
            Warn when a channel was never seen and no ``rest_output`` was given.

        Returns
        -------
        numpy.ndarray of shape (n,)
        """
        y = as_array(y_history, "y_history", ndim=(1, 2), allow_nan=True)
        known = np.zeros(y.shape[-1], dtype=bool) if self.rest_output is None else np.isfinite(self.rest_output)
        if warn and not (np.isfinite(y.reshape(-1, y.shape[-1])).any(axis=0) | known).all():
            warnings.warn("y_history has channels without any finite value and no rest_output was given; "
                          "using the model's steady-state output for them", NumericalWarning, stacklevel=2)
        filled = _start_history(self.model, y, u_history, self.rest_output)
        k_u = self.input_history_length
        u = None if not k_u else as_array(u_history, "u_history", ndim=2)
        z0 = self.model.lift(filled, u)
        if d0 is None and self.disturbance_model == "output":
            d0 = filled[-1] - np.asarray(self.model.C) @ z0
        self.reset(z0, P0=P0, d0=d0)
        return self.z


class DirectLift:
    """No filter: ``z`` is the lift of the last measurements, lost readings held (the baseline).

    Has the estimator interface of :func:`koopmpc.loop.run_closed_loop` (no disturbance).

    Parameters
    ----------
    model : KoopmanModel
        With observables.
    rest_output : array_like of shape (p,), optional
        Values of markers lost since the start (mm).
    """

    disturbance = None
    disturbance_model = None

    def __init__(self, model: Any, rest_output: Any = None) -> None:
        obs = getattr(model, "observables", None)
        if obs is None:
            raise KoopmpcError("model must have observables (to lift measurements), got none")
        self.model = model
        self.rest_output = _rest_vector(rest_output, int(np.asarray(model.C).shape[0]))
        self.history_length = obs.history_length
        self.input_history_length = obs.input_history_length
        self._y: np.ndarray | None = None
        self._u: np.ndarray | None = None
        self.z = np.zeros(int(np.asarray(model.A).shape[0]))

    def initialize_from_history(self, y_history: Any, u_history: Any = None, **_: Any) -> np.ndarray:
        """Fill the delay window from a history (lost readings as in :class:`RestStartFilter`)."""
        y = _start_history(self.model, y_history, u_history, self.rest_output)
        m = int(np.asarray(self.model.B).shape[1])
        u = np.zeros((1, m)) if u_history is None else as_array(u_history, "u_history", ndim=(1, 2)).reshape(-1, m)
        h, k = self.history_length, max(1, self.input_history_length)
        self._y = np.vstack([np.tile(y[:1], (max(0, h - y.shape[0]), 1)), y])[-h:]
        self._u = np.vstack([np.tile(u[:1], (max(0, k - u.shape[0]), 1)), u])[-k:]
        self._lift()
        return self.z.copy()

    def update(self, y: Any, u: Any = None) -> np.ndarray:
        """Shift in the new measurement (lost readings keep their last value) and lift."""
        if self._y is None:
            raise KoopmpcError("DirectLift has no history yet: call initialize_from_history()")
        y = as_array(y, "y", ndim=1, allow_nan=True)
        self._y = np.vstack([self._y[1:], np.where(np.isfinite(y), y, self._y[-1])])
        if u is not None:
            self._u = np.vstack([self._u[1:], np.asarray(u, dtype=float).reshape(1, -1)])
        self._lift()
        return self.z.copy()

    def _lift(self) -> None:
        k = self.input_history_length
        self.z = self.model.lift(self._y, self._u[-k:] if k else None)


@dataclass(frozen=True)
class EstimatorSettings:
    """How the lifted state is estimated from the markers.

    Attributes
    ----------
    kind : {"kalman", "lift"}
        :class:`RestStartFilter`, or :class:`DirectLift` (no filter).
    offset_free : bool
        Estimate a constant output disturbance ``y = C z + d`` (Kalman only).
    marker_noise_mm : float
        Marker noise standard deviation in the measurement noise (mm).
    reconstruction_noise : bool
        Add the lift's reconstruction-error variance (:class:`NoiseModel`) to the measurement
        noise: the filter of a reduced model must not believe ``y = C z`` to 0.1 mm when its
        modes reconstruct the markers only to several mm.
    disturbance_noise_mm2 : float
        Random-walk variance of ``d`` per sample (mm^2).
    process_noise_scale : float
        Factor on the residual-based process noise.
    """

    kind: Literal["kalman", "lift"] = "kalman"
    offset_free: bool = True
    marker_noise_mm: float = 0.1
    reconstruction_noise: bool = True
    disturbance_noise_mm2: float = DEFAULT_DISTURBANCE_NOISE_MM2
    process_noise_scale: float = 1.0

    def describe(self) -> str:
        """One line for reports."""
        if self.kind == "lift":
            return "no filter (lift of the last noisy measurements)"
        text = (f"Kalman filter (R = ({self.marker_noise_mm:g} mm)^2"
                + (" + reconstruction error" if self.reconstruction_noise else "") + ")")
        if self.offset_free:
            text += f", offset-free (d random walk {self.disturbance_noise_mm2:g} mm^2/sample)"
        else:
            text += ", no disturbance estimate"
        return text


def make_estimator(
    model: Any,
    noise: NoiseModel | Dataset | None = None,
    settings: EstimatorSettings | None = None,
    *,
    rest_output: Any = None,
) -> RestStartFilter | DirectLift:
    """The state estimator of ``settings`` for ``model``.

    Parameters
    ----------
    model : KoopmanModel
    noise : NoiseModel or Dataset, optional
        Covariances (or verification data to estimate them from); required for the filter.
    settings : EstimatorSettings, optional
        Default: the offset-free Kalman filter of :class:`EstimatorSettings`.
    rest_output : array_like of shape (p,), optional
        The arm's outputs at rest (mm): values of markers lost since the start.

    Returns
    -------
    RestStartFilter or DirectLift
    """
    settings = settings or EstimatorSettings()
    if settings.kind == "lift":
        return DirectLift(model, rest_output)
    if settings.kind != "kalman":
        raise KoopmpcError(f"settings.kind must be 'kalman' or 'lift', got {settings.kind!r}")
    if noise is None:
        raise KoopmpcError("noise (a NoiseModel or a verification Dataset) is required for the Kalman filter")
    if isinstance(noise, Dataset):
        noise = noise_model(model, noise)
    p = int(np.asarray(model.C).shape[0])
    r = np.full(p, positive_float(settings.marker_noise_mm, "marker_noise_mm") ** 2)
    if settings.reconstruction_noise:
        r = r + noise.reconstruction_variance
    Q = noise.process_noise * positive_float(settings.process_noise_scale, "process_noise_scale")
    kwargs: dict[str, Any] = {}
    if settings.offset_free:
        kwargs = {"disturbance": "output",
                  "disturbance_noise": positive_float(settings.disturbance_noise_mm2, "disturbance_noise_mm2")}
    return RestStartFilter(model, Q, np.maximum(r, 1e-8), rest_output=rest_output, **kwargs)


# ============================================================================ controllers
def recommended_weights(model: Any) -> tuple[float, float]:
    """``(R, S)`` per duty^2 that worked on the realistic arm for this kind of model.

    :data:`FULL_MODEL_WEIGHTS` for a model whose ``C`` reads the measurement from its state
    (a full delay model), :data:`REDUCED_MODEL_WEIGHTS` for a projected (reduced) one.
    """
    from koopmpc.observables import Projected

    return REDUCED_MODEL_WEIGHTS if isinstance(getattr(model, "observables", None), Projected) else FULL_MODEL_WEIGHTS


def make_controller(
    model: Any,
    kind: Literal["mpc", "lqr"] = "mpc",
    *,
    horizon: int = DEFAULT_HORIZON,
    Q: Any = DEFAULT_Q_PER_MM2,
    R: Any = None,
    S: Any = None,
    input_map: InputMap | None = None,
    **options: Any,
) -> MPC | LQR:
    """The arm's controller with weights in physical units.

    Parameters
    ----------
    model : KoopmanModel
    kind : {"mpc", "lqr"}
        Constrained MPC (:class:`~koopmpc.control.MPC`) or the paper's LQR.
    horizon : int
        MPC horizon (samples).
    Q : float or array_like
        Per mm^2 of marker error (every coordinate alike by default).
    R : float or array_like, optional
        Per duty^2 of the command's distance from the steady-state input; default
        :func:`recommended_weights` (MPC) or 10 (LQR).
    S : float or array_like, optional
        Per duty^2 of the command's change per sample (MPC only); default
        :func:`recommended_weights`.
    input_map : InputMap, optional
        Default :meth:`InputMap.valves` (inlets in [0.3, 0.85], exhausts ``1 - u``).
    **options
        Further :class:`~koopmpc.control.MPC` (or :class:`~koopmpc.control.LQR`) arguments.

    Returns
    -------
    MPC or LQR
    """
    im = input_map if input_map is not None else InputMap.valves()
    if kind == "mpc":
        R0, S0 = recommended_weights(model)
        return MPC(model, positive_int(horizon, "horizon"), Q, R0 if R is None else R, input_map=im,
                   S=S0 if S is None else S, **options)
    if kind == "lqr":
        return LQR(model, Q, 10.0 if R is None else R, input_map=im, **options)
    raise KoopmpcError(f"kind must be 'mpc' or 'lqr', got {kind!r}")


# ============================================================================ the arm
@dataclass(frozen=True)
class Push:
    """A force on the arm's tip during part of a run.

    Attributes
    ----------
    force_N : tuple of float
        World-frame force (N) on the last segment, e.g. ``(0.1, 0, 0)`` sideways.
    start_s : float
        When it starts (s after the plant's reset).
    duration_s : float
        How long it lasts (``inf``: to the end).
    """

    force_N: tuple[float, float, float] = (0.1, 0.0, 0.0)
    start_s: float = 10.0
    duration_s: float = math.inf

    def active(self, t_s: float) -> bool:
        """Whether the push acts at time ``t_s``."""
        return self.start_s <= t_s < self.start_s + self.duration_s


class PushedArm:
    """A :class:`~koopmpc.plants.HelicalArm` whose tip is pushed by a :class:`Push`.

    Forwards every attribute of the arm; :meth:`step` sets MuJoCo's applied force on the last
    segment (world frame, at the body's origin) for the sample.
    """

    def __init__(self, arm: Any, push: Push) -> None:
        import mujoco

        from koopmpc.plants.parameters import N_SEGMENTS

        self._arm = arm
        self.push = push
        self._body = mujoco.mj_name2id(arm.model, mujoco.mjtObj.mjOBJ_BODY, f"seg{N_SEGMENTS - 1}")
        if self._body < 0:
            raise KoopmpcError(f"the arm has no body 'seg{N_SEGMENTS - 1}' to push")
        self._k = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._arm, name)

    def reset(self, *args: Any, **kwargs: Any) -> np.ndarray:
        """Reset the arm and the push's clock."""
        self._k = 0
        self._arm.data.xfrc_applied[self._body] = 0.0
        return self._arm.reset(*args, **kwargs)

    def step(self, u: Any) -> np.ndarray:
        """Hold ``u`` for one sample, the push applied while it is active."""
        on = self.push.active(self._k * self._arm.dt)
        self._arm.data.xfrc_applied[self._body, :3] = np.asarray(self.push.force_N, dtype=float) if on else 0.0
        self._k += 1
        return self._arm.step(u)


@dataclass(frozen=True)
class ArmSpec:
    """Picklable recipe of a simulated arm: calling it returns a fresh plant.

    Attributes
    ----------
    seed : int
    marker_noise_mm : float
    dropout : float
        Probability that a marker is lost in a sample.
    tip_mass_kg, muscle_gain_factor : float, optional
        Physical changes from the nominal :class:`~koopmpc.plants.ArmParameters` (the
        mismatched arm: 0.05 kg instead of 0.04, muscles at 0.85 of their strength).
    push : Push, optional
    """

    seed: int = 0
    marker_noise_mm: float = 0.1
    dropout: float = DEFAULT_DROPOUT
    tip_mass_kg: float | None = None
    muscle_gain_factor: float | None = None
    push: Push | None = None

    @classmethod
    def mismatched(cls, seed: int = 0, **kwargs: Any) -> ArmSpec:
        """The arm with a 50 g tip mass and muscles 15% weaker than in training."""
        from koopmpc.plants.parameters import ArmParameters

        ref = ArmParameters.mismatched()
        return cls(seed=seed, tip_mass_kg=ref.tip_mass_kg, muscle_gain_factor=ref.muscle_gain_factor, **kwargs)

    @property
    def is_mismatched(self) -> bool:
        """Whether the physics differ from the nominal arm."""
        return self.tip_mass_kg is not None or self.muscle_gain_factor is not None

    @property
    def label(self) -> str:
        """``"nominal"`` or ``"mismatched"`` (``"+push"`` with a push)."""
        return ("mismatched" if self.is_mismatched else "nominal") + ("+push" if self.push else "")

    def parameters(self) -> Any:
        """The :class:`~koopmpc.plants.ArmParameters` of this arm."""
        from koopmpc.plants.parameters import ArmParameters

        changes = {k: v for k, v in (("tip_mass_kg", self.tip_mass_kg),
                                     ("muscle_gain_factor", self.muscle_gain_factor)) if v is not None}
        return ArmParameters(**changes)

    def __call__(self) -> Any:
        from koopmpc.plants.helical_arm import HelicalArm

        arm = HelicalArm(seed=self.seed, marker_noise_mm=self.marker_noise_mm, dropout=self.dropout,
                         params=self.parameters())
        return arm if self.push is None else PushedArm(arm, self.push)


# ============================================================================ runs
@dataclass
class ClosedLoopRun:
    """One run on the arm (closed or open loop) with its metrics.

    Attributes
    ----------
    name : str
        What ran (``"closed_loop_mpc"``, ``"open_loop_lqr"``, an ablation's name, ...).
    pose, arm, model : str
        Target name, :attr:`ArmSpec.label`, model label (``"full"``, ``"35"``, ...).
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


def _bound_violations(u: np.ndarray, valves: np.ndarray, im: InputMap) -> int:
    from koopmpc.experiments.poses import count_bound_violations

    return count_bound_violations(u, valves, im)


def _target(pose: Any) -> tuple[np.ndarray, str]:
    y_ref = getattr(pose, "y_ref", pose)
    return as_array(y_ref, "pose", ndim=(1, 2)), str(getattr(pose, "name", "pose"))


def _mean_abs_du(u: np.ndarray) -> float:
    return float(np.mean(np.abs(np.diff(u, axis=0)))) if u.shape[0] > 1 else 0.0


def _error(Y: np.ndarray, y_ref: np.ndarray) -> np.ndarray:
    from koopmpc.experiments.poses import pose_error_mm

    return pose_error_mm(Y, y_ref)


def run_pose_closed_loop(
    model: Any,
    arm: Callable[[], Any],
    pose: Any,
    seconds: float,
    *,
    controller: Any = None,
    estimator: Any = None,
    noise: NoiseModel | Dataset | None = None,
    estimator_settings: EstimatorSettings | None = None,
    rest_output: Any = None,
    name: str = "closed_loop_mpc",
    model_label: str = "full",
) -> ClosedLoopRun:
    """Closed-loop control from rest to a pose (or along a trajectory) on a fresh plant.

    The plant is reset and held at the rest command (the input map's lower bound, 0 kPa) for
    ``history_length - 1`` samples that fill the delay window (the estimator sees them, as in
    the open-loop study); then every sample: estimate -> controller -> plant
    (:func:`koopmpc.loop.run_closed_loop`). The MPC's previous move starts at the rest command.

    Parameters
    ----------
    model : KoopmanModel
    arm : callable
        Returns a fresh plant (e.g. an :class:`ArmSpec`).
    pose : TargetPose or array_like of shape (p,) or (T + 1, p)
        Target (mm): constant, or one row per sample.
    seconds : float
        Controlled time (s).
    controller : MPC or LQR, optional
        Default :func:`make_controller` (MPC, recommended weights).
    estimator : optional
        Default :func:`make_estimator` with ``noise``, ``estimator_settings`` and
        ``rest_output``; an estimator given is re-initialised (one filter serves many runs).
    noise, estimator_settings, rest_output
        For the default estimator.
    name, model_label : str
        Recorded in the result.

    Returns
    -------
    ClosedLoopRun
    """
    seconds = positive_float(seconds, "seconds")
    controller = controller if controller is not None else make_controller(model)
    im = getattr(controller, "input_map", None) or InputMap.valves()
    if isinstance(controller, MPC):
        controller.reset(u_prev=im.lower)  # what the valves held during the rest hold
    if estimator is None:
        estimator = make_estimator(model, noise, estimator_settings, rest_output=rest_output)
    y_ref, pose_name = _target(pose)
    plant = arm()
    dt = positive_float(plant.dt, "plant.dt")
    steps = max(1, round(seconds / dt))
    if y_ref.ndim == 2 and y_ref.shape[0] not in (steps, steps + 1):
        raise KoopmpcError(f"pose as a trajectory must have {steps + 1} rows for {seconds} s, got {y_ref.shape[0]}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        res = run_closed_loop(plant, controller, estimator, y_ref, steps, input_map=im, u0=im.lower,
                              warmup_steps=model.observables.history_length - 1)
    return _from_loop(res, name, pose_name, getattr(arm, "label", type(plant).__name__), model_label,
                      int(np.asarray(model.A).shape[0]), im)


def _from_loop(res: LoopResult, name: str, pose: str, arm: str, model: str, n_lift: int, im: InputMap) -> ClosedLoopRun:
    err = res.marker_error_mm()
    start, ss, rms = _metrics(err, res.dt)
    times = res.step_time_s * 1e3
    return ClosedLoopRun(
        name=name, pose=pose, arm=arm, model=model, n_lift=n_lift, t=res.t, y=res.y,
        y_true=res.y_true if res.y_true is not None else res.y, u=res.u, y_ref=res.y_ref, error_mm=err,
        start_error_mm=start, steady_state_error_mm=ss, rms_error_mm=rms, mean_abs_du=_mean_abs_du(res.u),
        bound_violations=_bound_violations(res.u, res.valves, im),
        step_time_ms={"median": float(np.median(times)), "p95": float(np.percentile(times, 95)),
                      "max": float(np.max(times))},
        n_fallbacks=sum(1 for s in res.status if getattr(s, "fallback", None) is not None),
        disturbance=res.disturbance_hat,
    )


def _rest_history(arm: Callable[[], Any], h: int, im: InputMap, rest_output: Any) -> np.ndarray:
    from koopmpc.experiments.poses import rest_history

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
    err = _error(y_true, y_ref)
    start, ss, rms = _metrics(err, res.dt)
    return ClosedLoopRun(
        name=name, pose=pose_name, arm=getattr(arm, "label", "arm"), model=model_label, n_lift=n_lift,
        t=np.arange(y.shape[0]) * res.dt, y=y, y_true=y_true, u=res.u[k0:], y_ref=y_ref, error_mm=err,
        start_error_mm=start, steady_state_error_mm=ss, rms_error_mm=rms, mean_abs_du=_mean_abs_du(U),
        bound_violations=_bound_violations(res.u[k0:], res.valves[k0:], im),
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
        Returns a fresh plant (deterministic for its seed), e.g. :class:`ArmSpec`.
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
    from koopmpc.experiments.poses import make_lqr, run_lqr_pose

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
    from koopmpc.plants.helical_arm import HelicalArm
    from koopmpc.plants.parameters import ArmParameters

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


def run_tracking(
    model: Any,
    arm: Callable[[], Any],
    trajectory: Any,
    *,
    controller: Any = None,
    estimator: Any = None,
    noise: NoiseModel | Dataset | None = None,
    rest_output: Any = None,
    lookahead_s: float = 0.3,
    name: str = "closed_loop_mpc",
    model_label: str = "full",
) -> ClosedLoopRun:
    """Closed-loop tracking of a moving target (e.g. :func:`rotating_trajectory`).

    Parameters
    ----------
    model, arm, controller, estimator, noise, rest_output
        As for :func:`run_pose_closed_loop`.
    trajectory : array_like of shape (T + 1, p)
        Target per sample (mm).
    lookahead_s : float
        At sample ``k`` the controller is given the target ``lookahead_s`` ahead: the MPC holds
        its target constant over the horizon, and looking ahead makes up for part of the lag
        (0.3 s was best among 0, 0.3 and 0.6 s on a 12 s circle).
    name, model_label : str

    Returns
    -------
    ClosedLoopRun
        Its error is measured against the true (not the look-ahead) target.
    """
    traj = as_array(trajectory, "trajectory", ndim=2)
    dt = 1.0 / 30.0
    shift = round(max(0.0, float(lookahead_s)) / dt)
    ahead = np.vstack([traj[shift:], np.tile(traj[-1:], (shift, 1))]) if shift else traj
    run = run_pose_closed_loop(model, arm, ahead, (traj.shape[0] - 1) * dt, controller=controller,
                               estimator=estimator, noise=noise, rest_output=rest_output, name=name,
                               model_label=model_label)
    err = _error(run.y_true, traj)
    run.y_ref, run.error_mm = traj, err
    run.start_error_mm, run.steady_state_error_mm, run.rms_error_mm = _metrics(err, dt)
    run.pose = "trajectory"
    run.info["lookahead_s"] = shift * dt
    return run


def _lqr_rollout(lqr: LQR, model: Any, z0: np.ndarray, y_ref: np.ndarray) -> np.ndarray:
    """The LQR law rolled out on the model toward a moving target (an open-loop plan)."""
    im = lqr.input_map or InputMap.valves()
    M, c = im.model_input_map(int(np.asarray(model.B).shape[1]))
    A, B = np.asarray(model.A), np.asarray(model.B)
    z = np.asarray(z0, dtype=float)
    U = np.empty((y_ref.shape[0] - 1, im.n_variables))
    for k in range(U.shape[0]):
        U[k] = lqr.control(z, y_ref[k])
        z = A @ z + B @ (M @ U[k] + c)
    return U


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
    from koopmpc.experiments.poses import make_lqr

    traj = as_array(trajectory, "trajectory", ndim=2)
    h = model.observables.history_length
    if U is None:
        lqr = make_lqr(model, **({} if R is None else {"R": R}))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumericalWarning)
            z0 = model.lift(_rest_history(arm, h, lqr.input_map, rest_output))
            U = _lqr_rollout(lqr, model, z0, traj)
    run = replay_open_loop(InputMap.valves().project(as_array(U, "U", ndim=2)), arm, traj, warmup_steps=h - 1,
                           name=name, model_label=model_label, n_lift=int(np.asarray(model.A).shape[0]))
    run.pose = "trajectory"
    return run


# ============================================================================ the study
#: Offset from the reproduction seed to the seed of the experiments' arm (the pose study's).
ARM_SEED_OFFSET = 101
#: Command weights (per duty^2) at which the open loop is also run, besides the pose study's.
OPEN_LOOP_R_SENSITIVITY = (1e3, 1e5)
#: A constant side load on the tip for the disturbance experiment (N): a quarter of the tip's
#: weight, about 16 mm of static deflection of the straight arm. It acts horizontally at right
#: angles to the target's tip displacement from rest, so that it neither helps nor hinders the
#: open loop's approach.
SIDE_LOAD_MAGNITUDE_N = 0.1


def side_load(
    rest_y: np.ndarray, target_y: np.ndarray, magnitude_N: float = SIDE_LOAD_MAGNITUDE_N
) -> tuple[float, ...]:
    """A horizontal force (N) on the tip at right angles to its displacement from rest to the target."""
    d = (np.asarray(target_y, dtype=float) - np.asarray(rest_y, dtype=float))[-3:]
    side = np.array([-d[1], d[0], 0.0])
    norm = float(np.linalg.norm(side))
    side = np.array([1.0, 0.0, 0.0]) if norm < 1e-9 else side / norm
    return tuple(float(v) for v in positive_float(magnitude_N, "magnitude_N") * side)


@dataclass(frozen=True)
class _Case:
    """One closed-loop configuration (a row of the ablation, or the final recipe)."""

    name: str
    model_key: str
    estimator: EstimatorSettings = EstimatorSettings()
    R: float | None = None
    S: float | None = None

    def weights(self, model: Any) -> tuple[float, float]:
        R0, S0 = recommended_weights(model)
        return (R0 if self.R is None else self.R, S0 if self.S is None else self.S)

    def describe(self, model: Any) -> str:
        R, S = self.weights(model)
        return f"{self.estimator.describe()}; MPC R = {R:g}, S = {S:g} per duty^2"


@dataclass(frozen=True)
class _PoseTask:
    """A case run on every (arm, pose), plus open-loop plans replayed on the same arms (picklable)."""

    case: _Case
    model: Any
    noise: NoiseModel | None
    rest_y: np.ndarray
    poses: tuple[Any, ...]
    arms: tuple[ArmSpec, ...]
    seconds: float
    plans: tuple[tuple[str, np.ndarray], ...] = ()
    lqr_R: float = 10.0
    open_loop: bool = False
    extra_R: tuple[float, ...] = ()
    light: bool = False


def _light(run: ClosedLoopRun) -> ClosedLoopRun:
    """Drop the marker arrays (ablation runs only report numbers)."""
    empty = np.zeros((0, run.y.shape[1] if run.y.ndim == 2 else 0))
    return dataclasses.replace(run, y=empty, y_true=empty, disturbance=None,
                               y_ref=run.y_ref if run.y_ref.ndim == 1 else run.y_ref[-1])


def _run_pose_task(task: _PoseTask) -> list[ClosedLoopRun]:
    """Every (arm, pose) of one case with one controller and one filter (worker function)."""
    case, model = task.case, task.model
    R, S = case.weights(model)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        controller = make_controller(model, R=R, S=S)
        estimator = make_estimator(model, task.noise, case.estimator, rest_output=task.rest_y)
    runs = []
    for arm in task.arms:
        for pose in task.poses:
            run = run_pose_closed_loop(model, arm, pose, task.seconds, controller=controller, estimator=estimator,
                                       name=case.name, model_label=case.model_key)
            run.info["seed"] = arm.seed
            runs.append(_light(run) if task.light else run)
    if task.open_loop:
        plans = dict(task.plans)
        lqr = None
        for arm in task.arms:
            for pose in task.poses:
                if pose.name in plans:
                    run = replay_open_loop(plans[pose.name], arm, pose,
                                           warmup_steps=model.observables.history_length - 1,
                                           model_label=case.model_key, n_lift=int(np.asarray(model.A).shape[0]))
                else:
                    if lqr is None:
                        from koopmpc.experiments.poses import make_lqr

                        lqr = make_lqr(model, R=task.lqr_R)
                    run = run_open_loop_lqr(model, arm, pose, task.seconds, controller=lqr, rest_output=task.rest_y,
                                            model_label=case.model_key)
                run.info["seed"] = arm.seed
                runs.append(run)
    for R in task.extra_R:  # the open loop's sensitivity to its command weight
        from koopmpc.experiments.poses import make_lqr

        lqr = make_lqr(model, R=R)
        for arm in task.arms:
            for pose in task.poses:
                run = run_open_loop_lqr(model, arm, pose, task.seconds, controller=lqr, rest_output=task.rest_y,
                                        model_label=case.model_key)
                run.name = f"open_loop_lqr_R={R:g}"
                runs.append(run)
    return runs


@dataclass(frozen=True)
class _TrackingTask:
    """The moving-target experiment (picklable)."""

    models: tuple[tuple[str, Any, NoiseModel], ...]
    rest_y: np.ndarray
    arms: tuple[ArmSpec, ...]
    seconds: float
    period_s: float
    figure_eight: bool
    lqr_R: float
    extra_R: tuple[float, ...] = ()


def _run_tracking_task(task: _TrackingTask) -> dict[str, Any]:
    traj, u_ff = rotating_trajectory(task.seconds, period_s=task.period_s, figure_eight=task.figure_eight)
    runs: list[ClosedLoopRun] = []
    for key, model, noise in task.models:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumericalWarning)
            est = make_estimator(model, noise, rest_output=task.rest_y)
            ctrl = make_controller(model)
        for arm in task.arms:
            runs.append(run_tracking(model, arm, traj, controller=ctrl, estimator=est, model_label=key))
            if key == task.models[0][0]:
                for R in (task.lqr_R, *task.extra_R):
                    run = run_tracking_open_loop(model, arm, traj, R=R, rest_output=task.rest_y, model_label=key)
                    run.name = "open_loop_lqr" if R == task.lqr_R else f"open_loop_lqr_R={R:g}"
                    runs.append(run)
                runs.append(run_tracking_open_loop(model, arm, traj, U=u_ff, name="feed_forward", model_label=key))
    return {"trajectory": traj, "runs": runs}


@dataclass(frozen=True)
class _PushTask:
    """The side-load experiment (picklable)."""

    model: Any
    noise: NoiseModel
    rest_y: np.ndarray
    pose: Any
    arm: ArmSpec
    seconds: float
    plan: np.ndarray | None
    lqr_R: float


def _run_push_task(task: _PushTask) -> list[ClosedLoopRun]:
    model = task.model
    runs = []
    for name, settings in (("closed_loop_mpc", EstimatorSettings()),
                           ("closed_loop_mpc_no_offset_free", EstimatorSettings(offset_free=False))):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumericalWarning)
            est = make_estimator(model, task.noise, settings, rest_output=task.rest_y)
        runs.append(run_pose_closed_loop(model, task.arm, task.pose, task.seconds, estimator=est, name=name))
    for r in runs:
        r.info["force_N"] = list(task.arm.push.force_N) if task.arm.push else []
    if task.plan is not None:
        runs.append(replay_open_loop(task.plan, task.arm, task.pose, warmup_steps=model.observables.history_length - 1))
    else:
        runs.append(run_open_loop_lqr(model, task.arm, task.pose, task.seconds, R=task.lqr_R, rest_output=task.rest_y))
    runs[-1].info["force_N"] = runs[0].info["force_N"]
    return runs


def _run_any(task: Any) -> Any:
    """Dispatch for the executor (one top-level function for every kind of task)."""
    if isinstance(task, _PoseTask):
        return _run_pose_task(task)
    if isinstance(task, _TrackingTask):
        return _run_tracking_task(task)
    if isinstance(task, _PushTask):
        return _run_push_task(task)
    raise KoopmpcError(f"unknown task {type(task).__name__}")


def _ablation_cases(keys: Sequence[str]) -> list[_Case]:
    """The rows of the ablation: full model (docs/plant.md's weights, one change at a time), one reduced model."""
    E = EstimatorSettings
    cases = [
        _Case("no filter, no rate penalty (S = 0)", "full", E(kind="lift"), S=0.0),
        _Case("no filter, with rate penalty", "full", E(kind="lift")),
        _Case("Kalman filter, no disturbance estimate", "full", E(offset_free=False)),
        _Case("offset-free, slow disturbance (1e-4 mm^2/sample)", "full", E(disturbance_noise_mm2=1e-4)),
        _Case("final: offset-free, disturbance 0.1 mm^2/sample", "full", E()),
        _Case("final without rate penalty (S = 0)", "full", E(), S=0.0),
        _Case("final with the reduced models' weights (R = S = 1e6)", "full", E(), *REDUCED_MODEL_WEIGHTS),
    ]
    reduced = [k for k in keys if k != "full"]
    if reduced:
        k = "16" if "16" in reduced else reduced[len(reduced) // 2]
        cases += [
            _Case("no filter", k, E(kind="lift")),
            _Case("filter trusting y = C z to 0.1 mm (no reconstruction noise)", k, E(reconstruction_noise=False)),
            _Case("full model's weights (R = 3e5, S = 1e5)", k, E(), *FULL_MODEL_WEIGHTS),
            _Case("final: reconstruction noise, offset-free, R = S = 1e6", k, E()),
        ]
    return cases


def _model_name(key: str, n_lift: int) -> str:
    return f"full (n={n_lift})" if key == "full" else f"{key} modes (n={n_lift})"


def _fmt(x: Any, digits: int = 1) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{digits}f}"


@dataclass
class StudyContext:
    """The parts of :mod:`koopmpc.reproduce`'s context the study uses (for running it on its own).

    Attributes
    ----------
    config : ReproduceConfig
    out : Path
    executor : Executor or None
    data : dict of str to Dataset
        ``"verify"`` (and ``"train"``).
    models : dict of str to KoopmanModel
        ``"full"`` and ``str(n)`` for each of ``config.mode_counts``.
    shared : dict
        Filled by earlier steps (``"poses"``, ``"lqr_plans"``, ``"lqr_settings"``).
    figures : dict of str to str
    """

    config: Any
    out: Path
    executor: Any = None
    data: dict[str, Any] = field(default_factory=dict)
    models: dict[str, Any] = field(default_factory=dict)
    shared: dict[str, Any] = field(default_factory=dict)
    figures: dict[str, str] = field(default_factory=dict)

    def figure(self, key: str, path: Path) -> str:
        """Register a figure; returns its path relative to :attr:`out`."""
        rel = str(Path(path).relative_to(self.out))
        self.figures[key] = rel
        return rel


def run_closed_loop_study(ctx: Any) -> dict[str, Any]:
    """Step 6 of :mod:`koopmpc.reproduce`: closed-loop MPC + lifted Kalman filter on the simulated arm.

    Uses ``ctx.config`` (``seed``, ``mode_counts``, ``control_seconds``, ``quick_mode``,
    ``marker_noise_mm``), ``ctx.data["verify"]``, ``ctx.models`` (the paper's models: the full
    10-delay fit and its reductions), ``ctx.shared`` from the open-loop pose study (``"poses"``,
    ``"lqr_plans"``, ``"lqr_settings"``; computed here when missing), ``ctx.out``,
    ``ctx.figure`` and ``ctx.executor``.

    Experiments (quick mode: both poses with the full model only, short runs, no ablation):

    * both poses, every model size, nominal and mismatched arm (tip 50 g, muscles 15% weaker),
      marker noise and 10% lost markers: closed-loop MPC + offset-free Kalman filter, and the
      pose study's open-loop LQR plans replayed on the same arms;
    * an ablation over three arm seeds (what each ingredient contributes);
    * a moving target (the tip swinging round a closed loop), closed vs open loop;
    * a constant side load on the tip, with and without offset-free estimation.

    Returns
    -------
    dict
        ``{"poses": {pose: {"closed_loop_mpc": {model: mm}, "mismatch_open_loop_lqr": {...},
        "mismatch_closed_loop_mpc": {...}, ... (RMS companions)}}, "bounds_violations": int,
        "report": markdown, "extra": {"tracking": ..., "disturbance": ..., "tuning": ...}}``.
    """
    # the summaries, figures and report live in their own module (it imports this one)
    from koopmpc._json import to_jsonable
    from koopmpc.experiments.closed_loop_report import (
        _figures,
        _push_summary,
        _report,
        _targets,
        _tracking_summary,
    )
    from koopmpc.experiments.poses import DEFAULT_R_PER_DUTY2 as LQR_R
    from koopmpc.experiments.poses import choose_poses

    t_start = time.perf_counter()
    c = ctx.config
    quick = bool(getattr(c, "quick_mode", False))
    out = Path(ctx.out)
    out.mkdir(parents=True, exist_ok=True)
    seconds = float(c.control_seconds)
    noise_mm = float(getattr(c, "marker_noise_mm", 0.1))
    arm_seed = int(c.seed) + ARM_SEED_OFFSET
    nominal = ArmSpec(seed=arm_seed, marker_noise_mm=noise_mm)
    mismatched = ArmSpec.mismatched(seed=arm_seed, marker_noise_mm=noise_mm)
    rest_probe = nominal()
    rest_probe.reset()
    rest_y = np.asarray(rest_probe.markers_mm, dtype=float)

    poses = ctx.shared.get("poses") or choose_poses(ctx.data["verify"], seed=int(c.seed), rest_y=rest_y)
    lqr_settings = ctx.shared.get("lqr_settings") or {}
    lqr_R = float(lqr_settings.get("R", LQR_R))
    plans_all = ctx.shared.get("lqr_plans") or {}
    keys = ["full"] + [str(n) for n in c.mode_counts if str(n) in ctx.models]
    if quick:
        keys = ["full"]
    verify = ctx.data["verify"]
    noises = {k: noise_model(ctx.models[k], verify) for k in keys}
    pose_list = tuple(poses.values())
    arms = (nominal, mismatched)

    # ---------------------------------------------------------------- tasks
    tasks: list[Any] = []
    for k in keys:
        plans = tuple((p, np.asarray(plans_all[p][k])) for p in poses if p in plans_all and k in plans_all[p]
                      and np.asarray(plans_all[p][k]).shape[0] == round(seconds * 30))
        tasks.append(_PoseTask(_Case("closed_loop_mpc", k), ctx.models[k], noises[k], rest_y, pose_list, arms,
                               seconds, plans=plans, lqr_R=lqr_R, open_loop=True,
                               extra_R=() if quick else tuple(R for R in OPEN_LOOP_R_SENSITIVITY if R != lqr_R)))
    n_main = len(tasks)
    ablation = [] if quick else _ablation_cases(keys)
    seeds = (arm_seed, arm_seed + 1, arm_seed + 2)
    for case in ablation:
        ab_arms = tuple(spec for s in seeds for spec in (dataclasses.replace(nominal, seed=s),
                                                        dataclasses.replace(mismatched, seed=s)))
        tasks.append(_PoseTask(case, ctx.models[case.model_key], noises[case.model_key], rest_y, pose_list, ab_arms,
                               seconds, light=True))
    track_keys = ["full"] + ([] if quick else [k for k in ("16",) if k in keys][:1])
    track_seconds = seconds if quick else max(24.0, seconds)
    tasks.append(_TrackingTask(tuple((k, ctx.models[k], noises[k]) for k in track_keys), rest_y,
                               (nominal,) if quick else arms, track_seconds, period_s=12.0, figure_eight=False,
                               lqr_R=lqr_R, extra_R=() if quick else tuple(R for R in OPEN_LOOP_R_SENSITIVITY
                                                                            if R != lqr_R)))
    push_pose = poses.get("static", pose_list[0])
    push_start = 3.0 if quick else 10.0
    push_plan = plans_all.get(push_pose.name, {}).get("full")
    load = side_load(rest_y, push_pose.y_ref)
    tasks.append(_PushTask(ctx.models["full"], noises["full"], rest_y, push_pose,
                           dataclasses.replace(nominal, push=Push(load, push_start)), seconds,
                           None if push_plan is None else np.asarray(push_plan), lqr_R))

    if quick or ctx.executor is None:
        outcomes = [_run_any(t) for t in tasks]
    else:
        outcomes = ctx.executor.map(_run_any, tasks, desc="closed-loop MPC")
    main_runs = [r for o in outcomes[:n_main] for r in o]
    ablation_runs = {case.name + " | " + case.model_key: o
                     for case, o in zip(ablation, outcomes[n_main:n_main + len(ablation)])}
    tracking = outcomes[n_main + len(ablation)]
    push_runs = outcomes[n_main + len(ablation) + 1]
    elapsed = time.perf_counter() - t_start

    # ---------------------------------------------------------------- numbers
    def pick(name: str, arm: str, pose: str, key: str) -> ClosedLoopRun | None:
        return next((r for r in main_runs if (r.name, r.arm, r.pose, r.model) == (name, arm, pose, key)), None)

    summary_poses: dict[str, Any] = {}
    for p in poses:
        entry: dict[str, Any] = {}
        for label, name, arm in (("closed_loop_mpc", "closed_loop_mpc", "nominal"),
                                 ("open_loop_lqr_replayed", "open_loop_lqr", "nominal"),
                                 ("mismatch_open_loop_lqr", "open_loop_lqr", "mismatched"),
                                 ("mismatch_closed_loop_mpc", "closed_loop_mpc", "mismatched")):
            runs = {k: pick(name, arm, p, k) for k in keys}
            entry[label] = {k: r.steady_state_error_mm for k, r in runs.items() if r is not None}
            entry[label + "_rms"] = {k: r.rms_error_mm for k, r in runs.items() if r is not None}
        sens_names = sorted({r.name for r in main_runs if r.name.startswith("open_loop_lqr_R=")})
        for arm, label in (("nominal", "nominal_open_loop_lqr_R_sensitivity"),
                           ("mismatched", "mismatch_open_loop_lqr_R_sensitivity")):
            entry[label] = {n.split("_R=")[1]: {k: r.steady_state_error_mm for k in keys
                                                 if (r := pick(n, arm, p, k)) is not None} for n in sens_names}
        summary_poses[p] = entry
    all_runs = main_runs + [r for o in ablation_runs.values() for r in o] + tracking["runs"] + push_runs
    violations = int(sum(r.bound_violations for r in all_runs))
    timing = {}
    for k in keys:
        cl = [r for r in main_runs if r.model == k and r.name == "closed_loop_mpc"]
        if cl:
            timing[k] = {"n_lift": cl[0].n_lift,
                         "median_ms": float(np.median([r.step_time_ms["median"] for r in cl])),
                         "p95_ms": float(np.max([r.step_time_ms["p95"] for r in cl])),
                         "max_ms": float(np.max([r.step_time_ms["max"] for r in cl])),
                         "fallbacks": int(sum(r.n_fallbacks for r in cl))}
    ablation_summary = {}
    for case in ablation:
        runs = ablation_runs[case.name + " | " + case.model_key]
        cells = {}
        for arm in ("nominal", "mismatched"):
            for p in poses:
                v = np.array([r.steady_state_error_mm for r in runs if r.arm == arm and r.pose == p])
                w = np.array([r.rms_error_mm for r in runs if r.arm == arm and r.pose == p])
                cells[f"{arm}/{p}"] = {"ss_mean_mm": float(np.mean(v)), "ss_std_mm": float(np.std(v)),
                                       "rms_mean_mm": float(np.mean(w))}
        ss_all = [r.steady_state_error_mm for r in runs]
        ablation_summary[case.name + " | " + case.model_key] = {
            "model": case.model_key, "settings": case.describe(ctx.models[case.model_key]), "cells": cells,
            "ss_mean_mm": float(np.mean(ss_all)), "ss_max_mm": float(np.max(ss_all)),
            "mean_abs_du": float(np.mean([r.mean_abs_du for r in runs])), "seeds": list(seeds)}
    track_summary = _tracking_summary(tracking)
    push_summary = _push_summary(push_runs, push_start, load)
    no_load = {"closed_loop_mpc": pick("closed_loop_mpc", "nominal", push_pose.name, "full"),
               "open_loop_lqr": pick("open_loop_lqr", "nominal", push_pose.name, "full")}
    for name, r in no_load.items():
        if r is not None and name in push_summary["runs"]:
            push_summary["runs"][name]["steady_state_without_load_mm"] = r.steady_state_error_mm
    targets = _targets(summary_poses, keys)
    settings = {
        "horizon": DEFAULT_HORIZON, "Q_per_mm2": DEFAULT_Q_PER_MM2,
        "full_model_R_S_per_duty2": FULL_MODEL_WEIGHTS, "reduced_model_R_S_per_duty2": REDUCED_MODEL_WEIGHTS,
        "disturbance_noise_mm2": DEFAULT_DISTURBANCE_NOISE_MM2, "marker_noise_mm": noise_mm,
        "dropout": DEFAULT_DROPOUT, "arm_seed": arm_seed, "seconds": seconds, "open_loop_R_per_duty2": lqr_R,
        "reconstruction_rms_mm": {k: n.reconstruction_rms_mm for k, n in noises.items()},
        "runtime_s": elapsed,
    }

    # ---------------------------------------------------------------- files and figures
    write_rows_csv(out / "closed_loop_runs.csv", [r.summary() for r in all_runs])
    figures = _figures(ctx, out, poses, keys, main_runs, tracking, push_runs, push_start, quick)
    write_text_atomic(out / "closed_loop.json", json.dumps(to_jsonable({
        "poses": summary_poses, "targets": targets, "timing": timing, "ablation": ablation_summary,
        "tracking": track_summary, "disturbance": push_summary, "settings": settings, "figures": figures,
    }), indent=2))
    report = _report(poses, keys, ctx.models, summary_poses, targets, ablation_summary, track_summary,
                     push_summary, timing, settings, figures, violations, quick)
    return {
        "poses": summary_poses,
        "bounds_violations": violations,
        "report": report,
        "extra": {"tracking": track_summary, "disturbance": push_summary,
                  "tuning": {"settings": settings, "ablation": ablation_summary, "timing": timing,
                             "targets": targets}},
    }
