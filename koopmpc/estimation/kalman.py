"""The lifted Kalman filter: estimate ``z`` of ``z+ = A z + B u + w``, ``y = C z + v`` from noisy markers.

The model is the paper's lifted system (eq. liftedSystem) with two noise terms added: process
noise ``w ~ N(0, Q)`` on the lifted state and measurement noise ``v ~ N(0, R)`` on the markers.
Two modes share every public method:

``"time_varying"``
    The textbook filter (filterpy's :class:`~filterpy.kalman.KalmanFilter`): the covariance is
    propagated every sample, so the gain adapts to the initial uncertainty and to lost markers.
    Costs ``O(n^3)`` per sample (dense ``A P A'`` and the Joseph-form correction): at ``n = 495``
    a large part of the arm's 33 ms sample, or more (timings: ``docs/benchmarks.md``, "estimation").
``"steady_state"``
    A fixed gain from the filter's discrete algebraic Riccati equation, so one sample costs a
    matrix-vector product with ``A`` and one with the ``(n, p)`` gain (two orders of magnitude
    cheaper than the time-varying filter at ``n = 495``; the Riccati equation is solved once, at
    construction). Samples with lost markers use a one-off gain for that pattern of finite entries,
    computed from the steady-state prior covariance and cached per pattern (see
    :class:`LiftedKalmanFilter`).

Offset-free estimation (``disturbance="output"`` or ``"input"``) augments the state with a
constant disturbance driven by a small random walk; see :class:`LiftedKalmanFilter` for when
each helps.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Literal, cast

import numpy as np

from koopmpc._validation import as_array, check_shape, model_matrices, weight_matrix
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.estimation.augmented import DEFAULT_DISTURBANCE_RATIO, DisturbanceModel, augmented_system
from koopmpc.estimation.gains import MAX_CACHED_PATTERNS, PatternGains, SteadyStatePrior, correct_lost
from koopmpc.estimation.gains import steady_state_prior as _solve_prior
from koopmpc.estimation.gains import symmetric as _symmetric
from koopmpc.estimation.noise import estimate_measurement_noise, model_process_noise
from koopmpc.estimation.startup import checked_histories, fill_missing_history, start_history
from koopmpc.estimation.startup import rest_output as _rest_output
from koopmpc.protocols import LinearModel, StateSpaceModel

__all__ = ["DEFAULT_DISTURBANCE_RATIO", "MAX_CACHED_PATTERNS", "LiftedKalmanFilter", "fill_missing_history"]

FilterMode = Literal["time_varying", "steady_state"]
RiccatiMethod = Literal["doubling", "scipy"]


# ---------------------------------------------------------------------- the filter
class LiftedKalmanFilter:
    """Kalman filter for the lifted model ``z+ = A z + B u + w``, ``y = C z + v`` (paper eq. liftedSystem).

    Parameters
    ----------
    model : KoopmanModel
        Anything with ``A (n, n)``, ``B (n, m)``, ``C (p, n)``; :meth:`initialize_from_history`
        also needs ``model.lift`` (a model with observables).
    process_noise : float, array_like of shape (n,) or (n, n)
        Covariance ``Q`` of ``w`` per sample, in lifted units squared (scalar: ``Q = q I``,
        vector: diagonal). Positive semi-definite.
        :func:`~koopmpc.estimation.noise.model_process_noise` estimates it from the model's
        one-step residuals (a reduced model's: what its base lifting cannot predict).
    measurement_noise : float, array_like of shape (p,) or (p, p)
        Covariance ``R`` of ``v``, in output units squared (mm^2 for the arm). Positive definite.
        :func:`estimate_measurement_noise` estimates it from data.
    disturbance : {None, "output", "input"}
        Offset-free estimation: augment the state with a constant disturbance ``d+ = d + w_d``:

        ``"output"``: ``y = C z + d``, ``d`` of shape ``(p,)``. Gives offset-free tracking of
        any constant mismatch between model and plant seen at the outputs (steady-state gain
        error of the model, marker calibration offsets, slow drifts such as muscle creep, the
        pose left by valve play): a controller that tracks ``y_ref - d``
        (``MPC.step(z, y_ref, disturbance=d)``) removes it. Costs ``p`` extra states and needs
        ``A - I`` nonsingular (detectability; an ``A`` with an eigenvalue near 1 makes ``d``
        and that slow mode hard to tell apart and slows both).
        ``"input"``: ``z+ = A z + B (u + d)``, ``d`` of shape ``(m,)``. Suits mismatch that
        enters through the actuators (valve play, supply-pressure drift, creep scale the
        effective pressure) with only ``m`` extra states and a smoother estimate, but removes
        only the part of an output offset that the inputs can produce (``p = 45`` outputs,
        ``m = 3`` inputs). Compensate by commanding ``u - d`` (what
        :func:`koopmpc.loop.run_closed_loop` does).
        ``None`` (default): no augmentation; right when the model's steady state is accurate or
        the controller has integral action of its own.
    mode : {"time_varying", "steady_state"}
        See the module docstring. ``"steady_state"`` is far cheaper per sample (timings:
        ``docs/benchmarks.md``, "estimation").
    disturbance_noise : float, array_like, optional
        Random-walk covariance ``Q_d`` of the disturbance per sample. Default
        ``DEFAULT_DISTURBANCE_RATIO * diag(R)`` for ``"output"`` (the disturbance then settles
        in roughly 10 samples); for ``"input"`` the same output-level variance mapped through
        the model's steady-state gain ``G = C (I - A)^-1 B``:
        ``Q_d[j, j] = ratio * mean(diag R) / (||G[:, j]||^2 / p)``.
    riccati_method : {"doubling", "scipy"}
        Solver of the filter's Riccati equation (:func:`solve_dare`).
    rest_output : array_like of shape (p,), optional
        A start from rest: the plant's outputs at rest (e.g. the arm's rest pose, mm), the value
        :meth:`initialize_from_history` gives a channel lost in the whole start-up history (NaN
        entries: unknown, those take the model's steady-state output). Prefer it for delay
        models fitted on raw coordinates, whose ``A`` has an eigenvalue at 1 that makes their
        own steady-state output meaningless.

    Notes
    -----
    * **Missing markers.** NaN entries of ``y`` are lost readings. The correction uses only the
      finite entries: the rows of ``C`` and the rows and columns of ``R`` of the lost entries are
      dropped (the textbook treatment); a sample with every entry lost is a pure prediction.
      In ``"steady_state"`` mode the gain for a pattern of finite entries ``s`` is
      ``K_s = P C_s' (C_s P C_s' + R_ss)^-1`` with ``P`` the steady-state prior covariance. This
      is the exact one-step correction from that prior, computed the first time a pattern
      occurs (``O(n k^2 + k^3)`` for ``k`` finite entries, a few times a cached update)
      and kept for the :data:`MAX_CACHED_PATTERNS` most recent patterns. The filter
      does not propagate the larger uncertainty that follows lost samples, so it is
      slightly overconfident right after a dropout; the time-varying mode is exact.
    * **Covariances.** :attr:`P` is the covariance of the whole filter state ``[z; d]`` after the
      last update. In ``"steady_state"`` mode it is the fixed steady-state value (for the last
      pattern of finite entries) and ``P0`` of :meth:`reset` is ignored.
    * The filter must be started with :meth:`reset` or :meth:`initialize_from_history`.

    Examples
    --------
    >>> import numpy as np
    >>> from koopmpc import KoopmanModel
    >>> model = KoopmanModel([[0.9]], [[1.0]], [[1.0]], dt=0.1)
    >>> kf = LiftedKalmanFilter(model, process_noise=0.01, measurement_noise=0.1)
    >>> kf.reset(np.zeros(1), P0=1.0)
    >>> z = kf.update(np.array([1.0]), u=np.array([0.0]))
    >>> z.shape, float(np.round(z[0], 3))
    ((1,), 0.891)
    """

    def __init__(
        self,
        model: StateSpaceModel,
        process_noise: Any,
        measurement_noise: Any,
        *,
        disturbance: DisturbanceModel | None = None,
        mode: FilterMode = "time_varying",
        disturbance_noise: Any = None,
        riccati_method: RiccatiMethod = "doubling",
        rest_output: Any = None,
    ) -> None:
        A, B, C = model_matrices(model)
        n, m, p = A.shape[0], B.shape[1], C.shape[0]
        if disturbance not in (None, "output", "input"):
            raise KoopmpcError(f"disturbance must be None, 'output' or 'input', got {disturbance!r}")
        if mode not in ("time_varying", "steady_state"):
            raise KoopmpcError(f"mode must be 'time_varying' or 'steady_state', got {mode!r}")
        if riccati_method not in ("doubling", "scipy"):
            raise KoopmpcError(f"riccati_method must be 'doubling' or 'scipy', got {riccati_method!r}")
        self.model: StateSpaceModel = model
        self._n, self._m, self._p = n, m, p
        self.rest_output: np.ndarray | None = None
        if rest_output is not None:
            self.rest_output = _rest_output(rest_output, p, "rest_output")
        self._mode: FilterMode = mode
        self._disturbance: DisturbanceModel | None = disturbance
        self._riccati_method: RiccatiMethod = riccati_method
        self._A, self._B, self._C = A, B, C
        Q = weight_matrix(process_noise, n, "process_noise")
        R = weight_matrix(measurement_noise, p, "measurement_noise", definite=True)
        self._R = R

        # Augmented system x = [z; d]: x+ = F x + G u + w_x, y = H x + v (koopmpc.estimation.augmented)
        aug = augmented_system(A, B, C, Q, R, disturbance, disturbance_noise)
        self._n_d = aug.n_disturbance
        F, G, H, Qa = aug.F, aug.G, aug.H, aug.Q
        na = n + self._n_d
        self._F, self._G, self._H, self._Q = F, G, H, Qa

        self._x: np.ndarray | None = None  # filter state in "steady_state" mode
        self._started = False
        self._diverged = False
        self._innovation = np.full(p, np.nan)
        self._P_prior_ss: np.ndarray | None = None  # steady-state prior covariance, lazily
        self._prior: SteadyStatePrior | None = None
        self._gains = PatternGains(MAX_CACHED_PATTERNS)
        self._last_pattern: np.ndarray | None = None  # finite entries of the last corrected y
        self._all_finite = np.ones(p, dtype=bool)  # that pattern when nothing was lost (read only)
        self._all_finite.flags.writeable = False
        self._kf: Any = None
        if mode == "time_varying":
            from filterpy.kalman import KalmanFilter  # slow import (scipy.stats): only when used

            kf = KalmanFilter(dim_x=na, dim_z=p, dim_u=m)
            kf.F, kf.B, kf.H, kf.Q, kf.R = F, G, H, Qa, R
            self._kf = kf
        else:
            self._steady_state_prior()

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def from_data(
        cls,
        model: LinearModel,
        data: Any,
        *,
        disturbance: DisturbanceModel | None = None,
        mode: FilterMode = "time_varying",
        disturbance_noise: Any = None,
        riccati_method: RiccatiMethod = "doubling",
    ) -> LiftedKalmanFilter:
        """A filter whose noise covariances are estimated from ``data`` (a :class:`~koopmpc.Dataset`).

        ``Q`` comes from :func:`~koopmpc.estimation.noise.model_process_noise` (the model's
        one-step lifted residuals; for a reduced model what its base lifting cannot predict) and
        ``R`` from :func:`estimate_measurement_noise` (high-frequency content of each marker
        channel). Other arguments as in the constructor.
        """
        return cls(
            model,
            model_process_noise(model, data),
            estimate_measurement_noise(data),
            disturbance=disturbance,
            mode=mode,
            disturbance_noise=disturbance_noise,
            riccati_method=riccati_method,
        )

    def _steady_state_prior(self) -> np.ndarray:
        """Prior covariance ``P`` of the converged filter (dual DARE), with ``P C'`` and ``C P C' + R``."""
        if self._P_prior_ss is None:
            prior = self._prior = _solve_prior(self._F, self._H, self._Q, self._R, self._riccati_method, stacklevel=3)
            self._P_prior_ss, self._PHt, self._S = prior.P, prior.PHt, prior.S
            self._gain_full, self._S_inv = prior.gain, prior.S_inv
        return self._P_prior_ss

    # ------------------------------------------------------------------ properties
    @property
    def mode(self) -> FilterMode:
        """``"time_varying"`` or ``"steady_state"``."""
        return self._mode

    @property
    def disturbance_model(self) -> DisturbanceModel | None:
        """``"output"``, ``"input"`` or None: which disturbance the state is augmented with."""
        return self._disturbance

    @property
    def n_lift(self) -> int:
        """Lifted dimension ``n``."""
        return self._n

    @property
    def n_state(self) -> int:
        """Filter state dimension ``n + n_d`` (lifted state plus disturbance)."""
        return self._n + self._n_d

    @property
    def history_length(self) -> int:
        """Rows of ``y`` history that :meth:`initialize_from_history` needs (1 without observables)."""
        obs = getattr(self.model, "observables", None)
        return obs.history_length if obs is not None else 1

    @property
    def input_history_length(self) -> int:
        """Rows of past inputs that :meth:`initialize_from_history` needs."""
        obs = getattr(self.model, "observables", None)
        return obs.input_history_length if obs is not None else 0

    @property
    def initialized(self) -> bool:
        """Whether :meth:`reset` or :meth:`initialize_from_history` has been called."""
        return self._started

    @property
    def z(self) -> np.ndarray:
        """Current estimate of the lifted state, shape ``(n,)``."""
        return self._state()[: self._n].copy()

    @property
    def disturbance(self) -> np.ndarray | None:
        """Current disturbance estimate: shape ``(p,)`` (output), ``(m,)`` (input), or None."""
        if not self._n_d:
            return None
        return self._state()[self._n :].copy()

    @property
    def state(self) -> np.ndarray:
        """The whole filter state ``[z; d]``, shape ``(n + n_d,)``."""
        return self._state().copy()

    @property
    def P(self) -> np.ndarray:
        """Covariance of ``[z; d]`` after the last update, shape ``(n + n_d, n + n_d)``."""
        if self._kf is not None:
            self._state()
            return self._kf.P.copy()
        P = self._P_prior_ss
        assert P is not None  # (computed at construction in "steady_state" mode)
        s = self._last_pattern
        if s is None:  # no correction since the reset or the last sample was lost entirely
            return P.copy()
        K = self._gain(s)
        return _symmetric(P - K @ self._PHt[:, s].T)

    @property
    def steady_state_covariance(self) -> np.ndarray:
        """Prior covariance of the converged filter (the DARE solution), shape ``(n + n_d, n + n_d)``.

        Computed on first use in ``"time_varying"`` mode (one Riccati solve).
        """
        return self._steady_state_prior().copy()

    @property
    def steady_state_gain(self) -> np.ndarray:
        """Gain ``K = P C' (C P C' + R)^-1`` of the converged filter, shape ``(n + n_d, p)``."""
        self._steady_state_prior()
        return self._gain_full.copy()

    @property
    def innovation(self) -> np.ndarray:
        """Innovation ``y - C z_prior (- d)`` of the last update, shape ``(p,)``; NaN where lost."""
        return self._innovation.copy()

    @property
    def n_cached_patterns(self) -> int:
        """Number of one-off gains for lost-marker patterns held (``"steady_state"`` mode)."""
        return len(self._gains)

    def clear_gain_cache(self) -> None:
        """Forget the one-off gains of lost-marker patterns (``"steady_state"`` mode)."""
        self._gains.clear()

    # ------------------------------------------------------------------ life cycle
    def reset(self, z0: Any, P0: Any = None, d0: Any = None) -> None:
        """Restart the filter from ``z0``.

        Parameters
        ----------
        z0 : array_like, shape (n,)
            Initial lifted state estimate.
        P0 : float, array_like of shape (n + n_d,) or (n + n_d, n + n_d), optional
            Initial covariance of ``[z; d]``. Default: the steady-state prior covariance (the
            converged filter's uncertainty; one Riccati solve on first use). Ignored in
            ``"steady_state"`` mode.
        d0 : array_like, shape (n_d,), optional
            Initial disturbance estimate; zero by default. Only with ``disturbance`` set.
        """
        z0 = as_array(z0, "z0", ndim=1)
        check_shape(z0, (self._n,), "z0")
        if d0 is None:
            d0 = np.zeros(self._n_d)
        else:
            if not self._n_d:
                raise KoopmpcError("d0 was given but the filter has no disturbance; set disturbance=")
            d0 = as_array(d0, "d0", ndim=1)
            check_shape(d0, (self._n_d,), "d0")
        x = np.concatenate([z0, d0])
        self._innovation = np.full(self._p, np.nan)
        self._last_pattern = None
        self._diverged = False
        if self._kf is None:
            self._x = x
        else:
            P = self._steady_state_prior().copy() if P0 is None else weight_matrix(P0, self.n_state, "P0")
            self._kf.x = x[:, None]
            self._kf.P = P
        self._started = True

    def initialize_from_history(
        self,
        y_history: Any,
        u_history: Any = None,
        *,
        P0: Any = None,
        d0: Any = None,
        warn: bool = True,
        fallback_output: Any = None,
    ) -> np.ndarray:
        """Reset from the lift of a measured history (``model.lift``) and return ``z``.

        Parameters
        ----------
        y_history : array_like, shape (h, p)
            Measurements, oldest first, the last row the current sample; at least
            :attr:`history_length` rows. NaN (lost markers) are filled per channel by
            :func:`fill_missing_history`: the last finite value before it (or the first
            finite value after, for leading NaN); a channel without any finite value takes
            the model's steady-state output ``C (I - A)^-1 B u`` for the last input of
            ``u_history`` (zero input without one), with a :class:`NumericalWarning` unless
            ``warn`` is False.
        u_history : array_like, shape (k, m), optional
            Model inputs before the current sample, oldest first (needed with input delays).
        P0, d0 : optional
            As in :meth:`reset`; with an output disturbance ``d0`` defaults to the lift's
            reconstruction error of the current sample, ``y_t - C z_0`` (zero for a full delay
            model), so that a reduced model does not start with an output error it does not have.
        warn : bool
            Warn when a channel had to take the steady-state output (callers that know the
            plant starts at rest, such as :func:`koopmpc.loop.run_closed_loop`, pass False).
        fallback_output : array_like, shape (p,), optional
            Values for channels without any finite value (e.g. the robot's known rest pose);
            default the filter's ``rest_output``. NaN entries take the steady-state output.
            Prefer it for delay models fitted on raw coordinates: their ``A`` has an eigenvalue
            at 1 (the markers' constant offset), which makes ``C (I - A)^-1 B u`` meaningless.

        Returns
        -------
        ndarray, shape (n,)
        """
        y, u = checked_histories(y_history, u_history, self._p, self._m)
        fallback = None
        if not np.isfinite(y).any(axis=0).all():  # a channel lost in the whole history
            if fallback_output is not None:
                fallback = _rest_output(fallback_output, self._p, "fallback_output")
            elif self.rest_output is not None:
                fallback = self.rest_output
        y = start_history(y, u, (self._A, self._B, self._C), fallback_output=fallback, warn=warn, stacklevel=2)
        if not callable(getattr(self.model, "lift", None)):
            raise KoopmpcError(
                f"model must have a lift method (a KoopmanModel with observables), got {type(self.model).__name__}"
            )
        z0 = cast(LinearModel, self.model).lift(y, u)  # (checked above)
        if d0 is None and self._disturbance == "output":
            # the lift's reconstruction error of the current sample (zero for a delay model, whose
            # C reads y_t from z): a reduced model must not start with an output error it has not
            d0 = y[-1] - self._C @ z0
        self.reset(z0, P0=P0, d0=d0)
        return self.z

    def update(self, y: Any, u: Any = None) -> np.ndarray:
        """Predict with the input held since the last update, then correct with ``y``.

        Parameters
        ----------
        y : array_like, shape (p,)
            The new measurement; NaN entries are lost readings and are skipped (all NaN: pure
            prediction).
        u : array_like, shape (m,), optional
            The model input applied from the previous sample to this one. None skips the
            prediction (correct the current estimate with ``y`` only, e.g. for the first
            sample after :meth:`reset`).

        Returns
        -------
        ndarray, shape (n,)
            The updated lifted state estimate :attr:`z`.
        """
        self._state()
        complete: bool | None
        yy, complete = np.asarray(y), True
        if yy.dtype != np.float64 or yy.shape != (self._p,) or not math.isfinite(yy.sum()):
            yy, complete = as_array(y, "y", ndim=1, allow_nan=True), None  # the full checks, named errors
            check_shape(yy, (self._p,), "y")
        y = yy
        if u is not None:
            uu = np.asarray(u)
            if uu.dtype != np.float64 or uu.shape != (self._m,) or not math.isfinite(uu.sum()):
                uu = as_array(u, "u", ndim=(0, 1)).reshape(-1)
                check_shape(uu, (self._m,), "u")
            if self._kf is None:  # steady state: the lean path, the same arithmetic
                return self._update_unchecked(y, uu, complete)[: self._n].copy()
            self._predict(uu)
        finite = np.isfinite(y)
        self._innovation = np.full(self._p, np.nan)
        if finite.any():
            self._correct(y, finite)
        elif self._kf is None:
            self._last_pattern = None
        z = self.z
        if not self._diverged and not np.isfinite(self._state()).all():
            self._warn_diverged(stacklevel=3)
        return z

    def _update_unchecked(self, y: np.ndarray, u: np.ndarray, complete: bool | None = None) -> np.ndarray:
        """:meth:`update` for already validated arguments; returns the new state ``[z; d]``.

        For a caller that has checked ``y`` (float, shape ``(p,)``, NaN = lost, no infinities)
        and computed ``u`` (float, shape ``(m,)``, finite) itself, e.g.
        :meth:`koopmpc.control.KoopmanController.step`. Same arithmetic as :meth:`update`; in
        ``"steady_state"`` mode without the per-call checks, copies and allocations. The
        returned array is the filter's own state (never modified in place later: every update
        binds a new array): read it, do not write to it. ``complete``: whether every entry of
        ``y`` is finite, if the caller knows (``None``: checked here).
        """
        if self._kf is not None or not self._started:
            self.update(y, u)
            return self._state().copy()
        x = self._F @ self._x + self._G @ u
        if complete if complete is not None else math.isfinite(y.sum()):  # nothing lost: the converged gain
            innovation = y - self._H @ x
            x = x + self._gain_full @ innovation
            self._x, self._innovation, self._last_pattern = x, innovation, self._all_finite
        else:
            self._x = x
            finite = np.isfinite(y)
            self._innovation = np.full(self._p, np.nan)
            if finite.any():
                self._correct(y, finite)
            else:
                self._last_pattern = None
            x = self._x
            assert x is not None  # (set above and by _correct)
        if not self._diverged and not math.isfinite(x.sum()) and not np.isfinite(x).all():
            self._warn_diverged(stacklevel=4)
        return x

    def _warn_diverged(self, stacklevel: int) -> None:
        """Warn, once per reset, that the state is no longer finite (``stacklevel``: the caller's caller)."""
        self._diverged = True
        warnings.warn(
            "the filter state is no longer finite: the estimate diverged (an unstable mode of A "
            "that the available measurements do not observe, or inconsistent data); reset the filter",
            NumericalWarning,
            stacklevel=stacklevel,
        )

    # ------------------------------------------------------------------ internals
    def _state(self) -> np.ndarray:
        if not self._started:
            raise KoopmpcError("the filter has no state yet: call reset() or initialize_from_history()")
        # (started: reset set _x in "steady_state" mode)
        return self._kf.x[:, 0] if self._kf is not None else cast(np.ndarray, self._x)

    def _predict(self, u: np.ndarray) -> None:
        if self._kf is not None:
            self._kf.predict(u=u[:, None])  # x = F x + G u, P = F P F' + Q
            return
        self._x = self._F @ self._x + self._G @ u

    def _correct(self, y: np.ndarray, finite: np.ndarray) -> None:
        full = bool(finite.all())
        if self._kf is not None:
            kf = self._kf
            if full:
                kf.update(y[:, None])
            else:  # drop the rows of C (and rows/columns of R) of the lost entries
                kf.update(y[finite][:, None], R=self._R[np.ix_(finite, finite)], H=self._H[finite])
            kf.P = _symmetric(kf.P)
            self._innovation[finite] = kf.y[:, 0]
            return
        if full:
            innovation = y - self._H @ self._x
            self._x = self._x + self._gain_full @ innovation
        else:
            assert self._prior is not None  # (solved at construction in "steady_state" mode)
            self._x, innovation = correct_lost(cast(np.ndarray, self._x), y, finite, self._H, self._prior, self._gains)
        self._innovation[finite] = innovation
        self._last_pattern = finite

    def _gain(self, finite: np.ndarray) -> np.ndarray:
        """Steady-state gain for the finite entries ``finite`` (cached per pattern)."""
        assert self._prior is not None  # (solved at construction in "steady_state" mode)
        return self._gains.gain(finite, self._prior)

    def __repr__(self) -> str:
        dist = f", disturbance={self._disturbance!r}" if self._disturbance else ""
        return (
            f"LiftedKalmanFilter(n_lift={self._n}, n_outputs={self._p}, n_inputs={self._m}, "
            f"mode={self._mode!r}{dist})"
        )
