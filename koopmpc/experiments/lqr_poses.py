"""One open-loop LQR run to a pose (paper, "Control with Reduced Dimension Model", eq. optControl).

:func:`run_lqr_pose` lifts ``z0`` from the arm's rest history, plans with :class:`LQR`, plays the
plan open loop on a fresh arm (same seed, so the same rest history) and measures the error
``e(t) = sqrt(mean_k ||marker_k(t) - target_k||^2)`` (:func:`koopmpc.metrics.marker_error_mm`) on the
arm's *true* (noise-free) markers. As in the paper, the target ``z_ref`` is the lifted state of the
arm resting at the pose and the plan is rolled out on the model without bounds, its commands
clipped to the valves' active region when sent (``clip="deploy"``); the variants of
:data:`VARIANTS` change one of these.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from koopmpc._validation import as_array, positive_float, positive_int
from koopmpc.control.input_map import InputMap
from koopmpc.control.lqr import LQR
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.experiments.pose_selection import TargetPose
from koopmpc.loop import run_open_loop
from koopmpc.metrics import marker_error_mm
from koopmpc.model import KoopmanModel

#: The LQR's law and target (:class:`koopmpc.control.LQR`) and where the plan is clipped (:func:`run_lqr_pose`).
Law = Literal["steady_state", "paper"]
Target = Literal["steady_state", "equilibrium", "natural"]
Clip = Literal["deploy", "rollout"]

__all__ = [
    "ARM_SEED_OFFSET",
    "DEFAULT_Q_PER_MM2",
    "DEFAULT_R_PER_DUTY2",
    "LATE_AFTER_S",
    "R_SENSITIVITY",
    "STEADY_WINDOW_S",
    "VARIANTS",
    "PoseRun",
    "count_bound_violations",
    "history_length",
    "make_lqr",
    "pose_error_mm",
    "rest_history",
    "run_lqr_pose",
]

#: Output weight of the study, per mm^2 on every marker coordinate, and the command weight per
#: duty^2 (docs/plant.md, "Controller weights": with Q = 1 per mm^2, R = 10 the full model came to 13-28% of
#: the start error on the realistic arm; chosen once, not tuned per model or pose).
DEFAULT_Q_PER_MM2 = 1.0
DEFAULT_R_PER_DUTY2 = 10.0
#: Steady-state window (s) counted back from the end of a run, and the paper's "beyond 25 s".
STEADY_WINDOW_S = 2.0
LATE_AFTER_S = 25.0
#: Offset from the reproduction seed to the seed of the arm used for the pose experiments (the
#: data's arm gets seeds derived from ``seed`` itself).
ARM_SEED_OFFSET = 101

#: Variants of a run: name -> (law, target, clip). "deploy" is the main result: the paper's target
#: z_ref (the pose in every delay slot) and procedure (rolled out unbounded, clipped when sent),
#: with the steady-state-corrected law.
VARIANTS: dict[str, tuple[Law, Target, Clip]] = {
    "deploy": ("steady_state", "natural", "deploy"),
    "least_squares_target": ("steady_state", "steady_state", "deploy"),
    "rollout": ("steady_state", "natural", "rollout"),
    "literal": ("paper", "natural", "deploy"),
}
#: Command weights of the sensitivity check (full run only; not used to choose R).
R_SENSITIVITY = (1e3, 1e5)



def history_length(model: KoopmanModel) -> int:
    """Measurements the model's lifting needs to start (``model.observables.history_length``)."""
    if model.observables is None:
        raise KoopmpcError("model must have observables (to lift the rest history), got none")
    return int(model.observables.history_length)


def rest_history(plant: Any, n_rows: int, u_rest: np.ndarray) -> np.ndarray:
    """Reset ``plant`` and hold ``u_rest`` until ``n_rows`` measurements exist.

    Parameters
    ----------
    plant : object
        ``.reset() -> y (p,)`` and ``.step(plant_input) -> y (p,)``.
    n_rows : int
        Rows wanted (the model's ``history_length``); ``n_rows - 1`` steps are taken.
    u_rest : numpy.ndarray of shape (k,)
        The plant signals held (e.g. the valves ``[0.3, 0.3, 0.3, 0.7, 0.7, 0.7]``).

    Returns
    -------
    numpy.ndarray of shape (n_rows, p)
        Measurements oldest first; the last row is the current one.
    """
    n_rows = positive_int(n_rows, "n_rows")
    rows = [np.asarray(plant.reset(), dtype=float)]
    for _ in range(n_rows - 1):
        rows.append(np.asarray(plant.step(u_rest), dtype=float))
    return np.vstack(rows)


def pose_error_mm(Y: np.ndarray, y_ref: np.ndarray, dt: float = 1.0) -> np.ndarray:
    """Per-sample error ``sqrt(mean over markers of ||marker_k - target_k||^2)`` (mm).

    :func:`koopmpc.metrics.marker_error_mm` with xyz markers; kept for the pose studies' callers.

    Parameters
    ----------
    Y : numpy.ndarray of shape (T, p)
        Marker coordinates (mm), ``p`` a multiple of 3.
    y_ref : numpy.ndarray of shape (p,) or (T, p)
        Target.
    dt : float
        Sample period (s); not used by the error (kept for the callers).

    Returns
    -------
    numpy.ndarray of shape (T,)
    """
    return marker_error_mm(Y, y_ref)


@dataclass
class PoseRun:
    """One open-loop LQR run to a pose (``t = 0`` at the lifted rest state, first planned command).

    Attributes
    ----------
    pose, model : str
        Names of the pose and the model (``"full"``, ``"35"``, ...).
    law : str
        ``"steady_state"`` or the paper's literal ``"paper"`` (see :class:`koopmpc.control.LQR`).
    n_lift : int
        The model's lifted dimension.
    t : numpy.ndarray of shape (T + 1,)
        Time (s).
    y, y_true : numpy.ndarray of shape (T + 1, p)
        Measured (noisy) and true markers (mm).
    u : numpy.ndarray of shape (T, m)
        Commands played (the plan).
    valves : numpy.ndarray of shape (T, k)
        Plant signals (inlets then exhausts).
    y_pred : numpy.ndarray of shape (T + 1, p)
        The model's predicted outputs for the commands sent (after clipping).
    y_ref : numpy.ndarray of shape (p,)
        Target.
    dt : float
        Sample period (s).
    error_mm, error_measured_mm, predicted_error_mm : numpy.ndarray of shape (T + 1,)
        ``e(t)`` on the true markers, on the measured ones, and on the model's prediction.
    start_error_mm, steady_state_error_mm : float
        ``e(0)``; RMS of ``e`` over the last :data:`STEADY_WINDOW_S` seconds.
    steady_state_ratio : float
        ``steady_state_error_mm / start_error_mm`` (paper: about 0.25 for pose 1).
    late_error_mm : float or None
        RMS of ``e`` beyond :data:`LATE_AFTER_S` s (the paper's "beyond 25 s"), if the run is longer.
    predicted_steady_state_mm : float
        The model's own steady-state error of the plan (what it believes it reaches).
    n_clipped : int
        Plan steps whose unconstrained command left the bounds.
    bound_violations : int
        Commands or plant signals outside the input map's bounds (must be 0).
    info : dict
        ``clip``, ``R``, ``target`` kind, ``u_ref``, ``target_output_error_mm`` (the model's own
        output at ``z_ref`` vs the pose, RMS over markers), ``target_dynamics_residual``,
        ``u_ref_within_bounds``, ``unclipped_command_range``, the closed loop's spectral radius,
        the Riccati method and time, whether the fresh plant reproduced the lifted history,
        planning time and the numerical warnings of the plan.
    """

    pose: str
    model: str
    law: str
    n_lift: int
    t: np.ndarray
    y: np.ndarray
    y_true: np.ndarray
    u: np.ndarray
    valves: np.ndarray
    y_pred: np.ndarray
    y_ref: np.ndarray
    dt: float
    error_mm: np.ndarray
    error_measured_mm: np.ndarray
    predicted_error_mm: np.ndarray
    start_error_mm: float
    steady_state_error_mm: float
    steady_state_ratio: float
    late_error_mm: float | None
    predicted_steady_state_mm: float
    n_clipped: int
    bound_violations: int
    info: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """The scalar results (for CSV/JSON)."""
        return {
            "pose": self.pose, "model": self.model, "law": self.law, "n_lift": self.n_lift,
            "seconds": float(self.t[-1]),
            "start_error_mm": self.start_error_mm,
            "steady_state_error_mm": self.steady_state_error_mm,
            "steady_state_percent": 100.0 * self.steady_state_ratio,
            "late_error_mm": self.late_error_mm,
            "predicted_steady_state_mm": self.predicted_steady_state_mm,
            "min_error_mm": float(np.nanmin(self.error_mm)),
            "n_clipped": self.n_clipped, "bound_violations": self.bound_violations,
            **{k: v for k, v in self.info.items() if not isinstance(v, (list, np.ndarray))},
            "u_ref": [float(x) for x in np.asarray(self.info.get("u_ref", []))],
        }


def _plant_signal_bounds(im: InputMap) -> tuple[np.ndarray, np.ndarray]:
    """Range of each plant signal ``P u + p0`` over the command box (exact for an affine map)."""
    P, p0 = im.plant_matrix, im.plant_offset
    lo, hi = P * im.lower, P * im.upper
    return p0 + np.minimum(lo, hi).sum(axis=1), p0 + np.maximum(lo, hi).sum(axis=1)


def count_bound_violations(u: np.ndarray, valves: np.ndarray, im: InputMap, tol: float = 1e-12) -> int:
    """Entries of the commands ``u (T, m)`` and plant signals ``valves (T, k)`` outside their bounds."""
    lo, hi = _plant_signal_bounds(im)
    bad_u = (u < im.lower - tol) | (u > im.upper + tol)
    bad_v = (valves < lo - tol) | (valves > hi + tol)
    return int(bad_u.sum() + bad_v.sum())


def make_lqr(
    model: Any,
    *,
    Q: Any = DEFAULT_Q_PER_MM2,
    R: Any = DEFAULT_R_PER_DUTY2,
    law: Literal["steady_state", "paper"] = "steady_state",
    target: Literal["steady_state", "equilibrium", "natural"] = "natural",
    input_map: InputMap | None = None,
) -> LQR:
    """The study's LQR of ``model``: ``Q`` per mm^2, ``R`` per duty^2, valve bounds, the paper's target.

    ``target="natural"`` is the paper's ``z_ref``: the lifted state of the arm resting at the pose
    (the pose in every delay slot, projected onto the kept modes for a reduced model); see
    :class:`koopmpc.control.LQR` for the others.
    """
    im = input_map if input_map is not None else InputMap.valves()
    return LQR(model, Q, R, input_map=im, law=law, target=target)


def run_lqr_pose(
    model: Any,
    arm_factory: Any,
    pose: TargetPose | Any,
    *,
    seconds: float,
    Q: Any = DEFAULT_Q_PER_MM2,
    R: Any = DEFAULT_R_PER_DUTY2,
    law: Literal["steady_state", "paper"] = "steady_state",
    target: Literal["steady_state", "equilibrium", "natural"] = "natural",
    clip: Literal["deploy", "rollout"] = "deploy",
    input_map: InputMap | None = None,
    controller: LQR | None = None,
    model_label: str = "",
    history: np.ndarray | None = None,
) -> PoseRun:
    """Command a plant from rest to a pose with the open-loop LQR plan (paper eq. optControl).

    1. A plant from ``arm_factory()`` is reset and held at the rest command (the input map's
       lower bound, 0 kPa) for ``history_length - 1`` samples to fill the delay window; ``z0`` is
       lifted from those measurements (noisy, as a real controller would see them).
    2. The LQR law is rolled out on the model for ``seconds`` (the plan).
    3. The plan is played open loop on a *fresh* plant from ``arm_factory()`` (same seed: the same
       rest history), after the same rest hold.

    Parameters
    ----------
    model : KoopmanModel
        With observables (its ``lift`` maps the history to ``z0``; reduced models included).
    arm_factory : callable
        ``arm_factory()`` returns a fresh plant with ``reset()``, ``step(plant_input)``, ``dt``
        and (for the true error) ``markers_mm``; e.g. a :class:`~koopmpc.plants.ArmSpec`.
    pose : TargetPose or array_like of shape (p,)
        Target (mm).
    seconds : float
        Length of the plan (s).
    Q : float or array_like
        Output weight, per mm^2 (default 1: every marker coordinate alike).
    R : float or array_like
        Command weight, per duty^2 (default 10; see :data:`DEFAULT_R_PER_DUTY2`).
    law, target : str
        Passed to :class:`LQR` (default: ``u = u_ref - K (z - z_ref)`` with the paper's target
        ``z_ref``, the pose in every delay slot; ``law="paper"`` is the literal
        ``u = -K (z - z_ref)``, ``target="steady_state"`` the least-squares steady state).
    clip : {"deploy", "rollout"}
        ``"deploy"`` (the paper's procedure): eq. optControl is rolled out on the model without
        bounds ("determined in simulation") and the commands are clipped to the valves' active
        region when sent. ``"rollout"``: :meth:`LQR.plan` with the bounds, so the model follows
        the clipped commands and the law reacts to them. Either way the plant receives commands
        within the bounds.
    input_map : InputMap, optional
        Bounds and plant signals; default :meth:`InputMap.valves` (inlets in [0.3, 0.85],
        exhausts ``1 - u``). Ignored when ``controller`` is given (its map is used).
    controller : LQR, optional
        A prebuilt, bounded LQR of this model (saves the Riccati solve when planning several
        poses or variants); its ``law`` is used.
    model_label : str
        Name recorded in the result.
    history : numpy.ndarray of shape (h, p), optional
        The rest history measured by a previous call (saves a simulation).

    Returns
    -------
    PoseRun
        ``n_clipped`` counts the plan steps whose command was clipped (by the rollout or at
        deployment); ``y_pred`` is the model's prediction of the commands actually sent.
    """
    seconds = positive_float(seconds, "seconds")
    if clip not in ("deploy", "rollout"):
        raise KoopmpcError(f"clip must be 'deploy' or 'rollout', got {clip!r}")
    observables = getattr(model, "observables", None)
    if observables is None:
        raise KoopmpcError("model must have observables (to lift the rest history), got none")
    if controller is None:
        controller = make_lqr(model, Q=Q, R=R, law=law, target=target, input_map=input_map)
    im = controller.input_map
    if im is None:
        raise KoopmpcError("controller must have an input_map (bounds and the plant signals)")
    y_ref = pose.y_ref if isinstance(pose, TargetPose) else as_array(pose, "pose", ndim=1)
    pose_name = pose.name if isinstance(pose, TargetPose) else "pose"
    t_start = time.perf_counter()

    h = observables.history_length
    u_rest = im.lower
    first = arm_factory()
    dt = positive_float(getattr(first, "dt", None), "plant.dt")
    if history is None:
        history = rest_history(first, h, im.plant_inputs(u_rest))
    M, c = im.model_input_map(int(np.asarray(model.B).shape[1]))
    k_u = observables.input_history_length
    u_hist = np.tile(M @ u_rest + c, (k_u, 1)) if k_u else None
    z0 = model.lift(history, u_hist)

    steps = max(1, round(seconds / dt))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", NumericalWarning)
        U = controller.plan(z0, y_ref, steps, clip=clip)  # paper eq. optControl, limited to the bounds
        z_ref, u_ref = controller.target(y_ref)
    plan_info = controller.last_plan_info
    if plan_info is None:  # pragma: no cover - plan() always records it
        raise KoopmpcError("the LQR recorded no plan information")
    n_clipped = plan_info.n_clipped
    U_raw = plan_info.u_unclipped if clip == "deploy" and plan_info.u_unclipped is not None else U
    y_pred = model.simulate(z0, U @ M.T + c)  # what the model expects of the commands sent
    # how well the model holds its own target: its output there (RMS over markers, mm) and the
    # fixed-point residual |z_ref - A z_ref - B (M u_ref + c)| (lifted units)
    A_m, B_m, C_m = (np.asarray(getattr(model, k), dtype=float) for k in ("A", "B", "C"))
    target_output_error = float(pose_error_mm((C_m @ z_ref)[None, :], y_ref)[0])
    target_residual = float(np.linalg.norm(z_ref - A_m @ z_ref - B_m @ (M @ u_ref + c)))
    t_plan = time.perf_counter() - t_start

    # play on a fresh plant: the same rest hold, then the plan (run_open_loop resets it)
    warm = np.tile(u_rest, (h - 1, 1))
    result = run_open_loop(arm_factory(), np.vstack([warm, U]) if h > 1 else U, input_map=im)
    k0 = h - 1
    y = result.y[k0:]
    y_true = result.y_true[k0:] if result.y_true is not None else y
    reproduced = bool(np.array_equal(np.nan_to_num(result.y[:h]), np.nan_to_num(history)))
    if not reproduced:
        warnings.warn(
            "the fresh plant did not reproduce the rest history the plan was lifted from (is arm_factory "
            "deterministic?); the plan starts from a slightly different state",
            NumericalWarning,
            stacklevel=2,
        )
    t = np.arange(y.shape[0]) * dt
    error = pose_error_mm(y_true, y_ref, dt)
    error_meas = pose_error_mm(y, y_ref, dt)
    error_pred = pose_error_mm(y_pred, y_ref, dt)
    k_ss = max(1, min(error.size, round(STEADY_WINDOW_S / dt)))
    late = t > LATE_AFTER_S
    start_err = float(error[0])
    ss_err = float(np.sqrt(np.nanmean(error[-k_ss:] ** 2)))
    info: dict[str, Any] = {
        "clip": clip,
        "R": float(np.mean(np.diag(controller.R))),
        "u_ref": u_ref.tolist(),
        "target": controller.target_kind,
        "target_output_error_mm": target_output_error,
        "target_dynamics_residual": target_residual,
        "u_ref_within_bounds": bool(im.contains(u_ref)),
        "unclipped_command_range": [float(U_raw.min()), float(U_raw.max())],
        "closed_loop_spectral_radius": controller.spectral_radius,
        "riccati_method": controller.riccati_info.get("method"),
        "riccati_time_s": controller.riccati_info.get("time_s"),
        "history_reproduced": reproduced,
        "plan_time_s": t_plan,
        "warnings": [str(w.message) for w in caught],
    }
    return PoseRun(
        pose=pose_name, model=model_label, law=controller.law, n_lift=int(np.asarray(model.A).shape[0]),
        t=t, y=y, y_true=y_true, u=result.u[k0:], valves=result.valves[k0:], y_pred=y_pred, y_ref=y_ref,
        dt=dt, error_mm=error, error_measured_mm=error_meas, predicted_error_mm=error_pred,
        start_error_mm=start_err, steady_state_error_mm=ss_err,
        steady_state_ratio=ss_err / start_err if start_err > 0 else float("nan"),
        late_error_mm=float(np.sqrt(np.nanmean(error[late] ** 2))) if late.sum() >= k_ss else None,
        predicted_steady_state_mm=float(np.sqrt(np.mean(error_pred[-k_ss:] ** 2))),
        n_clipped=int(n_clipped),
        bound_violations=count_bound_violations(result.u[k0:], result.valves[k0:], im),
        info=info,
    )

