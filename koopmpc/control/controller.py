"""The lab's closed loop in one object: lifted Kalman filter + constrained MPC + input map.

:class:`KoopmanController` composes, with working defaults:

* a steady-state :class:`~koopmpc.estimation.LiftedKalmanFilter` whose covariances come from
  the model's residuals on a recording it was not fitted on (:func:`~koopmpc.estimation.noise_model`),
  with an output disturbance ``y = C z + d`` for offset-free control and a start from rest
  for markers lost since the beginning; unless the model's lift cannot reconstruct the
  measurements on that recording (:class:`ModelCheck`): then the state follows the model and
  only the disturbance is estimated (internal model control; ``docs/closed_loop.md``, "Reduced
  models");
* :class:`~koopmpc.control.MPC` on the condensed QP, with weights in physical units (per mm^2
  of marker error, per duty^2 of command and of command change), tracking ``y_ref - d``, with
  an optional reference preview (Korda and Mezic 2018: the target along the horizon);
* the :class:`~koopmpc.control.InputMap` (bounds, and the map to the plant's signals).

Every sample is fixed matrices and clipping (``docs/closed_loop.md`` writes out the
arithmetic): predict the filter with the command held since the last sample, correct it with
the new measurement (lost markers dropped), form the QP's linear term (one matrix-vector
product), solve it, and clip the first move into the bounds and rate limits.
"""

from __future__ import annotations

import json
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from koopmpc._validation import as_array, check_shape, positive_float, positive_int, weight_matrix
from koopmpc.control.input_map import InputMap
from koopmpc.control.model_check import (
    INTERNAL_MODEL_DISTURBANCE_FACTOR,
    INTERNAL_MODEL_PROCESS_SCALE,
    INTERNAL_MODEL_RATE_FACTOR,
    ModelCheck,
    model_check,
)
from koopmpc.control.mpc import MPC
from koopmpc.errors import KoopmpcError, ModelFileError, NumericalWarning
from koopmpc.estimation.kalman import LiftedKalmanFilter
from koopmpc.estimation.noise import noise_model
from koopmpc.files import savez_atomic
from koopmpc.model import KoopmanModel

__all__ = ["ControllerStatus", "KoopmanController", "ModelCheck", "model_check"]  # the check re-exported

#: Output weight per mm^2 on every marker coordinate (1 mm anywhere costs the same).
DEFAULT_Q_PER_MM2 = 1.0
#: Command and command-change weights per duty^2, one setting for every model (chosen once on
#: the simulated arm, arm seeds the models were not fitted on; ``docs/closed_loop.md``): the
#: heavy rate weight keeps marker noise out of the commands. No command weight: ``R`` pulls the
#: plan toward the model's identified steady-state inputs, which a model with input delays gets
#: wrong by 0.17 duty RMS along a moving target (the 10-delay model by 0.05) -- with R = 1e5 its
#: closed loop stops 12-17 mm short of a pose, with R = 0 within 0.5 mm. ``S > 0`` keeps the QP
#: strictly convex without it.
DEFAULT_R_PER_DUTY2 = 0.0
DEFAULT_S_PER_DUTY2 = 1e6
#: MPC horizon (samples; 1 s at 30 Hz).
DEFAULT_HORIZON = 30
#: Marker noise standard deviation the filter assumes (mm).
DEFAULT_MARKER_NOISE_MM = 0.1
#: Random-walk variance of the output disturbance per sample (mm^2): a new offset is followed
#: within a few samples (a slow one competes with the raw-coordinate model's eigenvalue at 1).
DEFAULT_DISTURBANCE_NOISE_MM2 = 0.1

CONTROLLER_FORMAT = "koopmpc.KoopmanController"
CONTROLLER_FORMAT_VERSION = 1


@dataclass(frozen=True, slots=True)
class ControllerStatus:
    """What the last :meth:`KoopmanController.step` did.

    Attributes
    ----------
    solver : str
        QP backend.
    success : bool
        Whether the QP was solved (otherwise ``fallback`` gave the command).
    fallback : {None, "shifted_plan", "reference_input"}
        The MPC's fallback, if one was used.
    iterations : int
        Backend iterations.
    step_time_s, estimator_time_s, mpc_time_s : float
        Wall time of the whole step and of its two parts (s).
    estimate : numpy.ndarray of shape (n,)
        The lifted state estimate the command was computed from.
    disturbance : numpy.ndarray of shape (p,) or None
        The output disturbance estimate (offset-free control).
    n_lost : int
        Lost (NaN) entries of the measurement.
    """

    solver: str
    success: bool
    fallback: str | None
    iterations: int
    step_time_s: float
    estimator_time_s: float
    mpc_time_s: float
    estimate: np.ndarray
    disturbance: np.ndarray | None
    n_lost: int


class KoopmanController:
    r"""Estimator + MPC + input map for a lab's loop, with the recipe that works on the arm as defaults.

    Every sample: ``u = controller.step(y, y_ref)`` with the newest measurement ``y`` (NaN =
    lost marker) and the target; send ``controller.input_map.plant_inputs(u)`` to the plant.

    Parameters
    ----------
    model : KoopmanModel
        A model with observables (``model.lift`` maps measured histories to its state); full
        or reduced, any method.
    data : Dataset, optional
        A recording the model was not fitted on: the filter's process noise is the second
        moment of the model's one-step lifted residuals on it (for a reduced model, the part its
        base lifting cannot predict, :func:`~koopmpc.estimation.noise_model`), and its
        measurement noise is the markers' noise (in the internal-model estimation plus the
        variance of what the lifted state cannot reconstruct of the current measurement).
        Required unless ``process_noise`` is given.
    input_map : InputMap
        Decision variables, their bounds and the map to the plant's signals (e.g.
        :meth:`InputMap.valves`).
    horizon : int
        MPC horizon ``N`` (samples).
    Q : float or array_like, optional
        Output weight (per output unit squared; default 1 per mm^2 on every coordinate).
    R, S : float or array_like, optional
        Weights of the command's distance from the steady-state input and of its change per
        sample (per duty^2; defaults 0 and 1e6, the same for every model). With both 0 the QP
        is only semidefinite (the MPC adds a tiny ridge and warns).
    solver : str or QPSolver, optional
        QP backend (default DAQP on the condensed QP).
    du_max : float or array_like, optional
        Rate limit per sample (duty).
    marker_noise_mm : float
        Standard deviation of the measurement noise the filter assumes (output units).
    noise : NoiseModel, optional
        The model's covariances already estimated from ``data`` (:func:`~koopmpc.estimation.noise_model`);
        used instead of ``data``.
    estimation : {"auto", "filter", "internal_model"}
        How the lifted state is estimated (see :class:`ModelCheck`). ``"auto"``: the filter,
        unless the lift leaves more than
        :data:`~koopmpc.control.model_check.LIFT_UNEXPLAINED_MAX` of the outputs' variance on
        ``data`` unreconstructed; then the measurements cannot tell the model's state (what
        they hold beyond ``C z`` is forced into it, and the loop runs away on the arm with the
        paper's mode truncation), so the state follows the model (internal model control) and a
        :class:`~koopmpc.errors.NumericalWarning` says so. :attr:`check` records the choice.
        Forced on a model that reconstructs the outputs well it needs a slower
        ``disturbance_noise`` (the arm's 16-state balanced model runs away with the default).
    offset_free : bool
        Estimate an output disturbance ``d`` (``y = C z + d``) and track ``y_ref - d``.
    disturbance_noise : float, optional
        Random-walk variance of ``d`` per sample (output units squared; default 0.1, x3 in the
        internal-model estimation).
    reconstruction_noise : bool, optional
        Add the reconstruction-error variance of ``data`` to the measurement noise. None
        (default): only in the internal-model estimation, where it sets how fast the output
        disturbance follows the measurements; the filter estimates the state itself, so what the
        lift cannot reconstruct is not measurement noise (docs/reduction.md, "The reduced
        filter's covariances").
    process_noise, measurement_noise : array_like, optional
        Covariances to use instead of the ones estimated from ``data``: ``(n, n)`` (or
        ``(n,)``/scalar) and ``(p,)`` (or ``(p, p)``/scalar).
    process_noise_scale : float
        Factor on the process noise.
    rest_output : array_like of shape (p,), optional
        The plant's outputs at rest (e.g. the arm's rest pose): what a channel lost in the
        whole start-up history takes (a start from rest). Without it (or where it is NaN) such a
        channel takes the model's steady-state output for the held command, which is
        meaningless for a delay model fitted on raw coordinates (eigenvalue 1): give it.
    dt : float, optional
        Sample period (s) for a callable ``y_ref``; default ``model.dt``.
    valve_play : float
        Half-width of the valves' play (backlash) in command units, measured once for the
        hardware (0.04 duty on the simulated arm): the effective duty ``e`` follows the command
        only once it is more than ``valve_play`` away (``e = clip(e, u - play, u + play)``). With
        ``valve_play > 0`` the MPC plans the effective duty ``v`` (the filter is fed ``e``) and
        the command inverts the play: ``u = v + play`` when ``v > e + play_deadband``,
        ``v - play`` when ``v < e - play_deadband``, else the previous command. 0: no play model.
    play_deadband : float
        Moves of the effective duty smaller than this are not made (avoids command jumps of
        ``2 play`` for noise-sized corrections; 0 by default).
    **mpc_options
        Further :class:`MPC` arguments (``terminal_cost``, ``output_bounds``, ``time_limit``, ...).

    Attributes
    ----------
    model : KoopmanModel
    estimator : LiftedKalmanFilter
        Steady-state filter (``mode="steady_state"``), disturbance ``"output"`` when offset-free.
    mpc : MPC
        Condensed by default.
    input_map : InputMap
    horizon : int
    status : ControllerStatus or None
        Of the last :meth:`step`.
    check : ModelCheck
        The model's consistency with ``data`` and the estimation it led to.

    Examples
    --------
    >>> import numpy as np
    >>> from koopmpc import KoopmanModel, Identity
    >>> model = KoopmanModel([[0.9]], [[0.1]], [[1.0]], dt=0.1, observables=Identity())
    >>> ctrl = KoopmanController(model, input_map=InputMap.box([0.0], [2.0]), horizon=10,
    ...                          process_noise=1e-6, R=1e-3, S=0.0, marker_noise_mm=0.01)
    >>> x = np.array([0.5])                      # the plant: x+ = 0.9 x + 0.1 u + 0.05, y = x
    >>> ctrl.reset(x[None, :], u_held=[0.0])
    >>> for _ in range(300):
    ...     u = ctrl.step(x, np.array([1.0]))
    ...     x = 0.9 * x + 0.1 * u + 0.05
    >>> round(float(x[0]), 3)                     # offset-free: the unmodelled 0.05 is removed
    1.0
    """

    def __init__(
        self,
        model: Any,
        data: Any = None,
        *,
        input_map: InputMap,
        horizon: int = DEFAULT_HORIZON,
        Q: Any = None,
        R: Any = None,
        S: Any = None,
        solver: Any = None,
        du_max: Any = None,
        marker_noise_mm: float = DEFAULT_MARKER_NOISE_MM,
        noise: Any = None,
        estimation: Literal["auto", "filter", "internal_model"] = "auto",
        offset_free: bool = True,
        disturbance_noise: float | None = None,
        reconstruction_noise: bool | None = None,
        process_noise: Any = None,
        measurement_noise: Any = None,
        process_noise_scale: float = 1.0,
        rest_output: Any = None,
        dt: float | None = None,
        valve_play: float = 0.0,
        play_deadband: float = 0.0,
        **mpc_options: Any,
    ) -> None:
        if not isinstance(input_map, InputMap):
            raise KoopmpcError(f"input_map must be an InputMap, got {type(input_map).__name__}")
        if getattr(model, "observables", None) is None:
            raise KoopmpcError("model must have observables (its lift maps measured histories to its state)")
        A, B, C = (np.asarray(model.A), np.asarray(model.B), np.asarray(model.C))
        n, p = A.shape[0], C.shape[0]
        self.model, self.input_map = model, input_map
        self.horizon = positive_int(horizon, "horizon")
        self.dt = positive_float(dt if dt is not None else getattr(model, "dt", 1.0), "dt")
        marker_noise_mm = positive_float(marker_noise_mm, "marker_noise_mm")

        # ------------------------------------------------ covariances (from the model's residuals)
        recon = np.zeros(p)
        if estimation not in ("auto", "filter", "internal_model"):
            raise KoopmpcError(f"estimation must be 'auto', 'filter' or 'internal_model', got {estimation!r}")
        estimated = process_noise is None
        if estimated:
            if noise is None and data is None:
                raise KoopmpcError("data (a recording the model was not fitted on) is required unless "
                                   "process_noise or noise is given")
            noise = noise_model(model, data) if noise is None else noise
            process_noise = noise.process_noise
        self.check = model_check(noise, estimation)
        internal = self.check.estimation == "internal_model"
        if estimated and (internal if reconstruction_noise is None else reconstruction_noise):
            recon = noise.reconstruction_variance
        if internal and estimation == "auto":
            warnings.warn(self.check.message, NumericalWarning, stacklevel=2)
        Qw = weight_matrix(process_noise, n, "process_noise") * positive_float(process_noise_scale,
                                                                               "process_noise_scale")
        if internal:
            Qw = Qw * INTERNAL_MODEL_PROCESS_SCALE
        if disturbance_noise is None:
            disturbance_noise = DEFAULT_DISTURBANCE_NOISE_MM2 * (INTERNAL_MODEL_DISTURBANCE_FACTOR if internal else 1.0)
        if measurement_noise is None:
            Rv = np.maximum(np.full(p, marker_noise_mm**2) + recon, 1e-8)
        else:
            Rv = weight_matrix(measurement_noise, p, "measurement_noise", definite=True)
        self._config: dict[str, Any] = {
            "horizon": self.horizon, "solver": solver if isinstance(solver, str) or solver is None else None,
            "marker_noise_mm": marker_noise_mm, "offset_free": bool(offset_free),
            "disturbance_noise": float(disturbance_noise), "dt": self.dt, "estimation": self.check.estimation,
            "mpc_options": {k: v for k, v in mpc_options.items() if _json_safe(v)},
        }
        self._arrays: dict[str, np.ndarray] = {"process_noise": Qw, "measurement_noise": np.asarray(Rv)}
        kf_kwargs: dict[str, Any] = {"mode": "steady_state"}
        if offset_free:
            kf_kwargs.update(disturbance="output",
                             disturbance_noise=positive_float(disturbance_noise, "disturbance_noise"))
        self.estimator = LiftedKalmanFilter(model, Qw, Rv, rest_output=rest_output, **kf_kwargs)

        # ------------------------------------------------ MPC
        Qy = DEFAULT_Q_PER_MM2 if Q is None else Q
        Ru = DEFAULT_R_PER_DUTY2 if R is None else R
        Su = DEFAULT_S_PER_DUTY2 * (INTERNAL_MODEL_RATE_FACTOR if internal else 1.0) if S is None else S
        self.mpc = MPC(model, self.horizon, Qy, Ru, input_map=input_map, S=Su, du_max=du_max, solver=solver,
                       **mpc_options)
        self._arrays.update(Q=self.mpc.Q, R=self.mpc.R, S=self.mpc.S)
        if self.mpc.du_max is not None:
            self._arrays["du_max"] = self.mpc.du_max
        self._M, self._c = input_map.model_input_map(B.shape[1])
        self._p, self._m = p, input_map.n_variables
        self.valve_play = float(valve_play)
        self.play_deadband = float(play_deadband)
        if self.valve_play < 0 or self.play_deadband < 0:
            raise KoopmpcError(f"valve_play and play_deadband must be >= 0, got {valve_play}, {play_deadband}")
        self._config.update(valve_play=self.valve_play, play_deadband=self.play_deadband)
        self._e: np.ndarray | None = None  # the valves' effective duty (play model)
        self._u: np.ndarray | None = None  # the command held since the last sample
        self._k = 0  # samples since reset (time of the newest measurement = k dt)
        self.status: ControllerStatus | None = None

    # ------------------------------------------------------------------ life cycle
    def reset(self, y_history: Any, u_history: Any = None, *, u_held: Any = None) -> None:
        """Start from the samples seen so far.

        Parameters
        ----------
        y_history : array_like of shape (h, p) or (p,)
            Measurements, oldest first (NaN = lost). Fewer rows than the model's history
            length are padded with the first row (the plant at rest before it). A channel lost
            in every row takes ``rest_output`` (see the constructor).
        u_history : array_like of shape (k, m) or (m,), optional
            Commands (the input map's variables) held before each of the last ``k`` samples,
            oldest first: ``u_history[-1]`` is the command applied before the newest sample.
            Default: the input map's lower bound throughout (a start from rest).
        u_held : array_like of shape (m,), optional
            The command the plant holds now, until the first :meth:`step` (its prediction uses
            it; the MPC's rate terms start from it). Default ``u_history[-1]``.
        """
        y = as_array(y_history, "y_history", ndim=(1, 2), allow_nan=True)
        y = y[None, :] if y.ndim == 1 else y
        check_shape(y, (None, self._p), "y_history")
        h = self.estimator.history_length
        if y.shape[0] < h:
            y = np.vstack([np.tile(y[:1], (h - y.shape[0], 1)), y])
        lo = self.input_map.lower
        if u_history is None:
            u = lo[None, :]
        else:
            u = as_array(u_history, "u_history", ndim=(1, 2))
            u = u[None, :] if u.ndim == 1 else u
            check_shape(u, (None, self._m), "u_history")
        held = u[-1] if u_held is None else as_array(u_held, "u_held", ndim=1)
        check_shape(held, (self._m,), "u_held")
        if not self.input_map.contains(held, tol=0.0):
            raise KoopmpcError(f"u_held must lie within the input bounds [{lo}, {self.input_map.upper}], got {held}")
        k_u = max(1, self.estimator.input_history_length)
        u = np.vstack([np.tile(u[:1], (max(0, k_u - u.shape[0]), 1)), u])
        u_model = u @ self._M.T + self._c
        self.estimator.initialize_from_history(y, u_model, warn=False)
        self.mpc.reset(u_prev=held)
        self._u = held.copy()
        self._e = held.copy()
        self._k = 0
        self.status = None

    def step(self, y: Any, y_ref: Any) -> np.ndarray:
        """Newest measurement in, next command out.

        Parameters
        ----------
        y : array_like of shape (p,)
            The measurement taken after the last command was held for one sample (NaN = lost).
        y_ref : array_like of shape (p,), or (k, p), or callable
            The target: constant, a trajectory of the next ``k`` samples (row ``j`` is the target
            ``j + 1`` samples after ``y``; fewer than ``horizon`` rows are extended with the last,
            more are cut: reference preview), or a function of time ``t`` (s since :meth:`reset`,
            ``y`` taken at ``t = k dt`` after ``k`` steps) evaluated at the horizon's samples.

        Returns
        -------
        numpy.ndarray of shape (m,)
            The command to hold until the next sample, within the input map's bounds (and rate
            limits) whatever the solver did (:attr:`status` says).
        """
        if self._u is None:
            raise KoopmpcError("the controller has no history yet: call reset(y_history, u_history) first")
        t0 = time.perf_counter()
        self._k += 1
        # the checks at this boundary, once per step (fast path: a finite float vector of shape (p,));
        # the filter and the MPC are then called on their unchecked paths with the same arithmetic
        yy = np.asarray(y)
        n_lost = 0
        if yy.dtype != np.float64 or yy.shape != (self._p,) or not math.isfinite(yy.sum()):
            yy = as_array(y, "y", ndim=1, allow_nan=True)
            check_shape(yy, (self._p,), "y")
            n_lost = int(np.count_nonzero(~np.isfinite(yy)))
        est = self.estimator
        play = self.valve_play
        x = est._update_unchecked(yy, self._M @ (self._e if play else self._u) + self._c, n_lost == 0).copy()
        n = est.n_lift
        z = x[:n]
        d = x[n:] if x.size > n else None
        t1 = time.perf_counter()
        rows = self._reference(y_ref)
        lo, hi = self.mpc._lower, self.mpc._upper  # the input map's bounds (read only)
        if rows.shape[-1:] == (self._p,) and math.isfinite(rows.sum()) and not est._diverged:
            # within the bounds (and rate limits) exactly, whatever the solver; not written to in place
            v = self.mpc._step_unchecked(z, rows if d is None else rows - d, d)
        else:  # the MPC's checks name what is wrong (a bad target, a diverged estimate)
            v = self.mpc.step(z, rows, disturbance=d)
            v = np.minimum(np.maximum(v, lo), hi)  # exact, whatever the solver
        if play:
            # play inverse: the valve follows the command only beyond +-play, so ask for v +- play
            # in the direction the effective duty must move (and hold the command inside the band)
            e = self._e
            assert e is not None  # (reset sets it with _u, checked above)
            u = np.where(v > e + self.play_deadband, v + play, np.where(v < e - self.play_deadband, v - play, self._u))
            u = np.minimum(np.maximum(u, lo), hi)
            self._e = np.minimum(np.maximum(e, u - play), u + play)
            self.mpc._u_prev = self._e  # within the bounds exactly (e moves toward u, both in them); never written to
        else:
            u = v
        t2 = time.perf_counter()
        self._u = u
        st = self.mpc.status
        assert st is not None  # (set by the MPC step above)
        self.status = ControllerStatus(
            solver=st.solver, success=st.success, fallback=st.fallback, iterations=st.iterations,
            step_time_s=t2 - t0, estimator_time_s=t1 - t0, mpc_time_s=t2 - t1, estimate=z, disturbance=d,
            n_lost=n_lost,
        )
        return u.copy()

    def _reference(self, y_ref: Any) -> np.ndarray:
        """The MPC's target: ``(p,)``, or ``(N, p)`` along the horizon (preview)."""
        N, p = self.horizon, self._p
        if callable(y_ref):
            t = (self._k + np.arange(1, N + 1)) * self.dt
            rows = np.empty((N, p))
            for j, tj in enumerate(t):
                rows[j] = as_array(y_ref(float(tj)), f"y_ref({tj:g})", ndim=1)
            return rows
        arr = np.asarray(y_ref, dtype=float)
        if arr.ndim == 1:
            return arr
        if arr.ndim != 2 or arr.shape[1] != p or arr.shape[0] == 0:
            raise KoopmpcError(f"y_ref must have shape ({p},), (k, {p}) or be callable, got {arr.shape}")
        if arr.shape[0] >= N:
            return arr[:N]
        return np.vstack([arr, np.tile(arr[-1:], (N - arr.shape[0], 1))])

    @property
    def u(self) -> np.ndarray | None:
        """The command held since the last sample (``None`` before :meth:`reset`)."""
        return None if self._u is None else self._u.copy()

    @property
    def time_s(self) -> float:
        """Time of the newest measurement since :meth:`reset` (s)."""
        return self._k * self.dt

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path, *, model_path: str | Path | None = None) -> Path:
        """Write the configuration to NPZ (no pickle), the model next to it.

        Parameters
        ----------
        path : path
            The controller file (``.npz``).
        model_path : path, optional
            The model's file (e.g. where it was saved after fitting; written by
            :meth:`KoopmanModel.save` if it does not exist). Default ``<path stem>.model.npz``
            beside ``path``, written every time. Stored relative to ``path``'s folder.

        Returns
        -------
        Path
        """
        path = Path(path)
        model_path = Path(model_path) if model_path is not None else path.with_name(path.stem + ".model.npz")
        if not model_path.is_file() or model_path == path.with_name(path.stem + ".model.npz"):
            self.model.save(model_path)
        config = dict(self._config)
        config["input_map"] = {"lower": self.input_map.lower.tolist(), "upper": self.input_map.upper.tolist(),
                               "plant_matrix": self.input_map.plant_matrix.tolist(),
                               "plant_offset": self.input_map.plant_offset.tolist(), "name": self.input_map.name}
        config["rest_output"] = None if self.estimator.rest_output is None else [
            None if not math.isfinite(v) else float(v) for v in self.estimator.rest_output]
        try:
            config["model_file"] = str(model_path.resolve().relative_to(path.resolve().parent))
        except ValueError:
            config["model_file"] = str(model_path.resolve())
        content: dict[str, Any] = {f"array_{k}": np.asarray(v, dtype=float) for k, v in self._arrays.items()}
        content["config"] = np.array(json.dumps(config))
        content["format"] = np.array(CONTROLLER_FORMAT)
        content["format_version"] = np.array(CONTROLLER_FORMAT_VERSION)

        return savez_atomic(path, **content)  # never a half-written file under the final name

    @classmethod
    def load(cls, path: str | Path, *, model: Any = None) -> KoopmanController:
        """Read a controller written by :meth:`save` (and its model, unless ``model`` is given).

        Raises
        ------
        ModelFileError
            Missing or unreadable file, another format or version.
        """

        path = Path(path)
        if not path.is_file():
            raise ModelFileError(f"path {str(path)!r} is not a file")
        try:
            with np.load(path, allow_pickle=False) as npz:
                files = dict(npz.items())
        except Exception as exc:
            raise ModelFileError(f"path {str(path)!r} is not a readable NPZ file: {exc}") from exc
        if str(files.get("format", "")) != CONTROLLER_FORMAT:
            raise ModelFileError(f"path {str(path)!r} is not a koopmpc controller file")
        version = int(files.get("format_version", -1))
        if version != CONTROLLER_FORMAT_VERSION:
            raise ModelFileError(f"path {str(path)!r} has controller format version {version}; this koopmpc "
                                 f"reads {CONTROLLER_FORMAT_VERSION}")
        try:
            config = json.loads(str(files["config"]))
            arrays = {k[len("array_"):]: v for k, v in files.items() if k.startswith("array_")}
            if model is None:
                mp = Path(config["model_file"])
                model = KoopmanModel.load(mp if mp.is_absolute() else path.parent / mp)
            im = config["input_map"]
            input_map = InputMap(im["lower"], im["upper"], plant_matrix=im["plant_matrix"],
                                 plant_offset=im["plant_offset"], name=im["name"])
            rest = config["rest_output"]
            rest = None if rest is None else np.array([np.nan if v is None else v for v in rest], dtype=float)
        except (KeyError, TypeError, json.JSONDecodeError) as exc:
            raise ModelFileError(f"path {str(path)!r} holds an invalid controller: {exc}") from exc
        # the stored covariances and weights are the ones in use (internal-model factors included)
        ctrl = cls(model, input_map=input_map, horizon=config["horizon"], Q=arrays["Q"], R=arrays["R"],
                   S=arrays["S"], solver=config["solver"], du_max=arrays.get("du_max"),
                   marker_noise_mm=config["marker_noise_mm"], offset_free=config["offset_free"],
                   disturbance_noise=config["disturbance_noise"], process_noise=arrays["process_noise"],
                   measurement_noise=arrays["measurement_noise"], rest_output=rest, dt=config["dt"],
                   valve_play=config.get("valve_play", 0.0), play_deadband=config.get("play_deadband", 0.0),
                   estimation="filter", **config["mpc_options"])
        stored = str(config.get("estimation", "filter"))
        ctrl.check = ModelCheck(None, stored, "" if stored == "filter" else "as saved")
        ctrl._config["estimation"] = stored
        return ctrl

    def __repr__(self) -> str:
        return (f"KoopmanController(n_lift={self.estimator.n_lift}, horizon={self.horizon}, "
                f"offset_free={self._config['offset_free']}, solver={self.mpc.backend.name!r})")


def _json_safe(value: Any) -> bool:
    try:
        json.dumps(value)
    except (TypeError, ValueError):
        return False
    return True

