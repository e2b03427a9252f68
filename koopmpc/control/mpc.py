"""Constrained Koopman MPC, solved as a quadratic program that is built once.

At every step the controller minimises over ``u_0..u_{N-1}``::

    J = sum_{k=1..N}   (C z_k - y_ref)' Q (C z_k - y_ref)
      + sum_{k=0..N-1} (u_k - u_ref)' R (u_k - u_ref)
      + sum_{k=0..N-1} (u_k - u_{k-1})' S (u_k - u_{k-1})
      [+ (z_N - z_ref)' P (z_N - z_ref)]                           (optional terminal cost)
      [+ soft_penalty * sum_j s_j]                                  (optional soft output bounds)

subject to ``z_{k+1} = A z_k + B (M u_k + c)`` (the lifted model, paper eq. liftedSystem, with the
:class:`InputMap`'s ``model_u = M u + c``), ``lower <= u_k <= upper``, optionally
``|u_k - u_{k-1}| <= du_max`` (``u_{-1}`` = the input applied last) and optionally
``y_lower - s <= C z_k <= y_upper + s``, ``s >= 0``. The QP data are built at construction
(:mod:`koopmpc.control.condensed`); a step only forms the linear term and calls a backend
(:mod:`koopmpc.control.qp`). The construction pieces (arguments checked, terminal cost, target
maps, backend factory) are :mod:`koopmpc.control.mpc_setup`, the status and plan types
:mod:`koopmpc.control.mpc_types`, the cvxpy constraints :mod:`koopmpc.control.mpc_cvxpy`.
"""

from __future__ import annotations

import math
import time
from typing import Any, Literal, cast

import numpy as np

from koopmpc._validation import as_array, model_matrices, positive_float, positive_int, weight_matrix
from koopmpc.control.condensed import MPCData, ParametricQP, condensed_qp, cost_scale
from koopmpc.control.input_map import InputMap
from koopmpc.control.mpc_cvxpy import CvxpyConstraints
from koopmpc.control.mpc_setup import (
    backend_factory,
    check_hessian,
    check_vector,
    parse_output_bounds,
    parse_rate,
    target_maps,
    terminal_weight,
)
from koopmpc.control.mpc_types import Fallback, MPCPlan, MPCStatus
from koopmpc.control.qp import CvxpySolver, QPInfo, QPSolver
from koopmpc.control.sparse import sparse_qp
from koopmpc.control.steady_state import SteadyStateSolver
from koopmpc.errors import KoopmpcError
from koopmpc.protocols import StateSpaceModel

__all__ = ["MPC", "MPCPlan", "MPCStatus"]

class MPC(CvxpyConstraints):
    r"""Constrained model predictive control of a lifted (Koopman) model.

    Minimises over ``u_0..u_{N-1}``::

        sum_{k=1..N} (C z_k - y_ref)^T Q (C z_k - y_ref) + sum_{k=0..N-1} (u_k - u_ref)^T R (u_k - u_ref)
         + sum_{k=0..N-1} (u_k - u_{k-1})^T S (u_k - u_{k-1})

    s.t. ``z_{k+1} = A z_k + B u_k`` (with the input map's ``v = 1 - u`` substituted for models
    identified on all valve signals), the input map's bounds on every ``u_k``, optional rate
    limits ``|u_k - u_{k-1}| <= du_max`` (``u_{-1}`` = input applied last), optional soft output
    bounds (slack with exact-penalty weight) and an optional terminal cost
    ``(z_N - z_ref)^T P (z_N - z_ref)``. Before the first move is known (after construction or
    :meth:`reset` without ``u_prev``) the first move has no rate penalty or limit.

    Parameters
    ----------
    model : KoopmanModel
        Any object with ``A (n, n)``, ``B (n, k)``, ``C (p, n)``.
    horizon : int
        ``N >= 1`` moves.
    Q : float, array_like (p,) or (p, p)
        Output weight (e.g. per mm^2), symmetric PSD.
    R : float, array_like (m,) or (m, m)
        Input weight (per duty^2), symmetric PSD.
    input_map : InputMap
        Decision variables, their bounds and the map to the model's inputs.
    S : float, array_like (m,) or (m, m)
        Input-rate weight (per duty^2), symmetric PSD; 0 by default.
    du_max : float or array_like (m,), optional
        Rate limits (duty per sample, ``> 0``; ``inf`` entries are unlimited).
    u_ref : array_like (m,), optional
        Fixed input reference. By default the model's steady-state input for the tracked
        output (as :meth:`LQR.target`), recomputed whenever ``y_ref - disturbance`` changes.
    solver : {None, "daqp", "osqp", "clarabel", "cvxpy"} or QPSolver
        Backend. ``None``: DAQP for the condensed formulation (measured fastest, exact),
        OSQP for the sparse one.
    formulation : {"condensed", "sparse"}
        Inputs only as variables (prediction matrices precomputed), or states too.
    terminal_cost : None, "lqr" or array_like (n, n)
        ``P`` of the terminal cost. ``"lqr"``: ``P = X - C'QC`` with ``X`` the Riccati solution of
        ``(A, B M, C'QC, R)`` (the output sum already weighs ``y_N``), so that the MPC cost is the
        infinite-horizon LQR cost and the MPC reproduces :class:`LQR` whenever no constraint binds
        (and ``S = 0``).
    output_bounds : (lower, upper), optional
        Soft bounds on the predicted outputs ``C z_k + d`` (scalars or ``(p,)``; ``+-inf`` where
        unbounded).
    soft_penalty : float, optional
        Linear (exact) penalty per output unit of the largest violation of each bounded output;
        default ``1e4 * N * max(1, |Q|_2)``.
    time_limit : float, optional
        Wall-time budget per solve, seconds (the backend stops and the fallback is used).
    max_iter : int, optional
        Iteration budget per solve.
    warm_start : bool
        Warm-start each solve from the previous one (DAQP: its working set; OSQP: the previous
        solution shifted by one step).
    solver_options : dict, optional
        Backend settings (e.g. ``{"eps_abs": 1e-5}`` for OSQP).

    Attributes
    ----------
    status : MPCStatus or None
        Of the last :meth:`step` or :meth:`plan`.
    qp : ParametricQP
        The QP data (Hessian, linear-term maps, constraints).
    backend : QPSolver
        The backend solving it.

    Raises
    ------
    KoopmpcError
        For a bad configuration (horizon < 1, weights of wrong shape or not PSD, non-positive
        rate limits, bounds in the wrong order, an unknown solver).

    Examples
    --------
    >>> import numpy as np
    >>> from types import SimpleNamespace
    >>> from koopmpc.control import InputMap
    >>> model = SimpleNamespace(A=np.array([[0.9]]), B=np.array([[0.1]]), C=np.array([[1.0]]))
    >>> mpc = MPC(model, 10, Q=1.0, R=0.01, input_map=InputMap.box([-1.0], [1.0]))
    >>> u = mpc.step(np.array([0.0]), np.array([5.0]))
    >>> round(float(u[0]), 6), mpc.status.success
    (1.0, True)
    """

    def __init__(
        self,
        model: StateSpaceModel,
        horizon: int,
        Q: Any,
        R: Any,
        *,
        input_map: InputMap,
        S: Any = 0.0,
        du_max: Any = None,
        u_ref: Any = None,
        solver: str | QPSolver | None = None,
        formulation: Literal["condensed", "sparse"] = "condensed",
        terminal_cost: Literal["lqr"] | Any | None = None,
        output_bounds: tuple[Any, Any] | None = None,
        soft_penalty: float | None = None,
        time_limit: float | None = None,
        max_iter: int | None = None,
        warm_start: bool = True,
        solver_options: dict[str, Any] | None = None,
    ) -> None:
        A, B, C = model_matrices(model)
        if not isinstance(input_map, InputMap):
            raise KoopmpcError(f"input_map must be an InputMap, got {type(input_map).__name__}")
        if formulation not in ("condensed", "sparse"):
            raise KoopmpcError(f"formulation must be 'condensed' or 'sparse', got {formulation!r}")
        N = positive_int(horizon, "horizon")
        M, c = input_map.model_input_map(B.shape[1])
        n, m, p = A.shape[0], M.shape[1], C.shape[0]
        self.model, self.input_map, self.horizon, self.formulation = model, input_map, N, formulation
        self.n_lift, self.n_inputs, self.n_outputs = n, m, p
        self.Q = weight_matrix(Q, p, "Q")
        self.R = weight_matrix(R, m, "R")
        self.S = weight_matrix(S, m, "S")
        Bu, w = B @ M, B @ c
        self._lower, self._upper = input_map.lower, input_map.upper
        self.du_max = parse_rate(du_max, m)
        y_lower, y_upper = parse_output_bounds(output_bounds, p)
        if soft_penalty is None:
            soft_penalty = 1e4 * N * max(1.0, float(np.linalg.norm(self.Q, 2)))
        self.soft_penalty = positive_float(soft_penalty, "soft_penalty")
        self.time_limit = None if time_limit is None else positive_float(time_limit, "time_limit")
        self.max_iter = None if max_iter is None else positive_int(max_iter, "max_iter")
        self.warm_start = bool(warm_start)

        # steady-state targets are affine in the tracked output: u_ref = u_ref0 + K_u y_t (probed once)
        self._targets = SteadyStateSolver(model, input_map=input_map)
        self._fixed_u_ref = None if u_ref is None else input_map.require_within(self._check_vector(u_ref, m, "u_ref"),
                                                                                  "u_ref")
        P = terminal_weight(terminal_cost, A, Bu, C, self.Q, self.R)
        u_ref0, K_u, z_ref0, K_z = target_maps(self._targets, self._fixed_u_ref, p, m, n, P is not None)

        data = MPCData(
            A=A, B_u=Bu, w=w, C=C, horizon=N, Q=self.Q, R=self.R, S=self.S, P=P,
            lower=self._lower, upper=self._upper, du_max=self.du_max, y_lower=y_lower, y_upper=y_upper,
            soft_penalty=self.soft_penalty, u_ref0=u_ref0, K_u=K_u, z_ref0=z_ref0, K_z=K_z,
            scale=cost_scale(A, Bu, C, N, self.Q, self.R, self.S),
        )  # fmt: skip
        self._data = data
        self._u_ref0, self._K_u = u_ref0, K_u
        self._build = condensed_qp if formulation == "condensed" else sparse_qp
        self.qp = self._build(data)
        check_hessian(self.qp)

        if solver is None:
            solver = "daqp" if formulation == "condensed" else "osqp"
        # a user's backend object: the QP without u_{-1} gets a fresh copy of it
        self._make_backend = backend_factory(solver, formulation, dict(solver_options or {}))
        self.backend = self._setup_backend(self._make_backend() if isinstance(solver, str) else solver, self.qp)
        self._free: tuple[ParametricQP, QPSolver] | None = None  # QP without u_{-1}, built on first use
        self._extra_constraints: list[Any] = []
        self._z_parameter: Any = None
        self.status: MPCStatus | None = None
        self.n_fallbacks = 0
        self.reset()

    # ------------------------------------------------------------------ construction helpers
    _check_vector = staticmethod(check_vector)

    def _setup_backend(self, backend: QPSolver, qp: ParametricQP) -> QPSolver:
        if not all(hasattr(backend, k) for k in ("setup", "solve", "set_limits")):
            raise KoopmpcError(f"solver object must provide setup, solve and set_limits, got {type(backend).__name__}")
        backend.set_limits(max_iter=self.max_iter, time_limit=self.time_limit)
        backend.setup(qp.H, qp.A_ineq, qp.l_0, qp.u_0)
        for fn in getattr(self, "_extra_constraints", []):
            self._apply_constraints(backend, qp, fn)
        return backend

    # ------------------------------------------------------------------ state
    def reset(self, u_prev: Any = None) -> None:
        """Forget the warm start, the previous plan and (unless given) the last applied input.

        Parameters
        ----------
        u_prev : array_like of shape (m,), optional
            The input applied last (``u_{-1}`` of the rate terms); must lie within the bounds.
        """
        if u_prev is not None:
            u_prev = self._check_vector(u_prev, self.n_inputs, "u_prev")
            if not self.input_map.contains(u_prev, tol=0.0):
                raise KoopmpcError(
                    f"u_prev must lie within the input bounds [{self._lower}, {self._upper}], got {u_prev}"
                )
        reset_backend = getattr(self.backend, "reset", None)
        if callable(reset_backend):  # a backend that keeps state between solves starts afresh (kqp)
            reset_backend()
        self._u_prev: np.ndarray | None = u_prev
        self._x_prev: np.ndarray | None = None
        self._dual_prev: np.ndarray | None = None
        self._plan: np.ndarray | None = None
        self._plan_age = 0

    @property
    def u_prev(self) -> np.ndarray | None:
        """The input applied last (``None`` before the first step).

        Set it when the plant applied something other than the last :meth:`step`'s move (a
        manual override, another controller); unlike :meth:`reset` this keeps the warm start.
        """
        return None if self._u_prev is None else self._u_prev.copy()

    @u_prev.setter
    def u_prev(self, value: Any) -> None:
        u = self._check_vector(value, self.n_inputs, "u_prev")
        if not self.input_map.contains(u, tol=0.0):
            raise KoopmpcError(f"u_prev must lie within the input bounds [{self._lower}, {self._upper}], got {u}")
        self._u_prev = u

    def target(self, y_ref: Any, disturbance: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """Steady-state target ``(z_ref, u_ref)`` of the tracked output ``y_ref - disturbance``."""
        y_t, _ = self._tracked(y_ref, disturbance)
        ss = self._targets.solve(y_t, u_ref=self._fixed_u_ref, warn=False)
        return ss.z_ref, ss.u_ref

    # ------------------------------------------------------------------ solving
    @staticmethod
    def _vector(value: Any, size: int, name: str) -> np.ndarray:
        """A finite real float vector of shape ``(size,)`` (fast path for the control loop)."""
        arr = np.asarray(value)
        if arr.dtype.kind == "c":
            raise KoopmpcError(f"{name} must be real, got complex values (the imaginary part would be lost)")
        arr = np.asarray(arr, dtype=float)
        if arr.shape != (size,):
            raise KoopmpcError(f"{name} must have shape ({size},), got {arr.shape}")
        if not math.isfinite(arr.dot(arr)):  # NaN or inf somewhere (or an overflow: checked exactly)
            as_array(arr, name)
        return arr

    def _tracked(self, y_ref: Any, disturbance: Any) -> tuple[np.ndarray, np.ndarray | None]:
        arr = np.asarray(y_ref, dtype=float)
        if arr.ndim == 2:  # reference preview: one row per predicted output y_1..y_N
            N, p = self.horizon, self.n_outputs
            if arr.shape != (N, p):
                raise KoopmpcError(f"y_ref as a preview must have shape ({N}, {p}) (horizon, outputs), got {arr.shape}")
            if not math.isfinite(arr.sum()):
                as_array(arr, "y_ref")
            y = arr
        else:
            y = self._vector(y_ref, self.n_outputs, "y_ref")
        if disturbance is None:
            return y, None
        d = self._vector(disturbance, self.n_outputs, "disturbance")
        return y - d, d  # offset-free use: y = C z + d, so C z tracks y_ref - d

    def _instance(self) -> tuple[ParametricQP, QPSolver]:
        if self._u_prev is not None:
            return self.qp, self.backend
        if self._free is None:  # u_{-1} unknown: no rate term on the first move
            qp = self._build(self._data, first_move_free=True)
            check_hessian(qp, warn=False)  # said once at construction
            self._free = (qp, self._setup_backend(self._make_backend(), qp))
        return self._free

    def _solve(self, z: Any, y_ref: Any, disturbance: Any) -> tuple[np.ndarray, float]:
        """Solve (or fall back); returns the plan ``(N, m)`` (first move projected) and the start time."""
        t0 = time.perf_counter()
        zz = self._vector(z, self.n_lift, "z")
        y_t, d = self._tracked(y_ref, disturbance)
        return self._solve_checked(zz, y_t, d, t0), t0

    def _solve_checked(self, zz: np.ndarray, y_t: np.ndarray, d: np.ndarray | None, t0: float) -> np.ndarray:
        """:meth:`_solve` for validated arguments: ``zz (n,)``, tracked output ``y_t`` ``(p,)`` or ``(N, p)``."""
        qp, backend = self._instance()
        u_prev = self._u_prev
        q = qp.linear_term(zz, y_t, u_prev)
        lo = hi = None
        if not qp.static_bounds:
            lo, hi = qp.bounds(zz, d, u_prev)
        if self._z_parameter is not None and "z" in getattr(backend, "parameters", {}):
            cast(CvxpySolver, backend).parameters["z"].value = zz  # cvxpy: user constraints on the predicted outputs
        warm: tuple[np.ndarray | None, np.ndarray | None] | None = None
        if self.warm_start and self._x_prev is not None and self._x_prev.size == qp.n_variables:
            if not getattr(backend, "wants_warm_guess", True):
                warm = (None, None)  # DAQP keeps its own working set: no guess to compute
            else:
                dual = None
                if self._dual_prev is not None and self._dual_prev.size == qp.dual_shift.size:
                    dual = np.where(qp.dual_shift >= 0, self._dual_prev[qp.dual_shift], 0.0)
                warm = (self._x_prev[qp.x_shift], dual)
        try:
            x, info = backend.solve(q, lo, hi, warm)
        except Exception as exc:  # never raise in the loop: report and fall back
            x = None
            info = QPInfo(f"error: {type(exc).__name__}: {exc}", False, 0, time.perf_counter() - t0, math.nan)
        N, m, nu = self.horizon, self.n_inputs, qp.n_u
        fallback: Fallback | None = None
        if info.success and x is not None and math.isfinite(x[:nu].sum()):
            U = x[:nu].reshape(N, m).copy()
            self._x_prev, self._dual_prev = x, info.dual
        else:
            self._x_prev = self._dual_prev = None
            if self._plan is not None and self._plan_age < N - 1:
                U = np.vstack([self._plan[1:], self._plan[-1:]])
                fallback = "shifted_plan"
            else:
                U = np.tile(self._u_ref0, (N, 1)) + np.atleast_2d(y_t) @ self._K_u.T  # (N, m) either way
                fallback = "reference_input"
            self.n_fallbacks += 1
        # the first move is feasible exactly, whatever the solver tolerance
        lo1, hi1 = self._lower, self._upper
        if self.du_max is not None and u_prev is not None:
            lo1 = np.maximum(lo1, u_prev - self.du_max)
            hi1 = np.minimum(hi1, u_prev + self.du_max)
        u0 = U[0]
        np.minimum(np.maximum(u0, lo1, out=u0), hi1, out=u0)
        self.status = MPCStatus(
            solver=backend.name,
            status=info.status,
            success=fallback is None,
            iterations=info.iterations,
            solve_time_s=info.solve_time_s,
            step_time_s=0.0,
            objective=info.objective / qp.scale if fallback is None else math.nan,
            fallback=fallback,
            formulation=qp.formulation,
        )
        return U

    def step(self, z: Any, y_ref: Any, disturbance: Any = None) -> np.ndarray:
        """Solve the MPC problem from ``z`` and return the first move (and remember it as applied).

        For real-time use call :meth:`reset` with ``u_prev`` (the input the plant holds) before
        the first step: without it the first move is free of the rate terms and needs a second
        QP, built on that first call (hundreds of ms at n = 495).

        Parameters
        ----------
        z : array_like of shape (n,)
            Current (estimated) lifted state.
        y_ref : array_like of shape (p,) or (N, p)
            Desired output: held over the horizon, or along it (reference preview, Korda and
            Mezic 2018: row ``k`` is the target of the predicted output ``y_{k+1}``, and the
            input ``u_k`` is pulled toward its steady-state input).
        disturbance : array_like of shape (p,), optional
            Estimated output disturbance ``d`` (``y = C z + d``); ``y_ref - d`` is tracked and the
            output bounds apply to ``C z_k + d``.

        Returns
        -------
        numpy.ndarray of shape (m,)
            Within the bounds and the rate limits around the previous move exactly. When the
            solver fails the move comes from the fallback (see :attr:`status`); this method
            does not raise for solver trouble.
        """
        U, t0 = self._solve(z, y_ref, disturbance)
        return self._apply(U, t0).copy()

    def _step_unchecked(self, z: np.ndarray, y_t: np.ndarray, d: np.ndarray | None) -> np.ndarray:
        """:meth:`step` for validated arguments (the caller checked shapes and finiteness).

        ``z`` float ``(n,)``; ``y_t`` the tracked output ``y_ref - d``, float ``(p,)`` or
        ``(N, p)``; ``d`` float ``(p,)`` or None. Returns the first move (the MPC's own copy:
        read it, do not write to it).
        """
        t0 = time.perf_counter()
        return self._apply(self._solve_checked(z, y_t, d, t0), t0)

    def _apply(self, U: np.ndarray, t0: float) -> np.ndarray:
        """Remember the plan and its first move as applied; returns that move."""
        status = self.status
        assert status is not None  # (set by the solve that made U)
        # a reference-input fallback is no plan to shift: later failures fall back to it again
        self._plan = None if status.fallback == "reference_input" else U
        self._plan_age = self._plan_age + 1 if status.fallback == "shifted_plan" else 0
        u = self._u_prev = U[0].copy()
        status.step_time_s = time.perf_counter() - t0
        return u

    def plan(self, z: Any, y_ref: Any, disturbance: Any = None) -> MPCPlan:
        """The whole optimised input sequence and predicted outputs (nothing is applied).

        Parameters
        ----------
        z, y_ref, disturbance
            As for :meth:`step`.

        Returns
        -------
        MPCPlan
        """
        U, t0 = self._solve(z, y_ref, disturbance)
        if self.horizon > 1:
            U[1:] = np.minimum(np.maximum(U[1:], self._lower), self._upper)
        zz = self._vector(z, self.n_lift, "z")
        y_t, d = self._tracked(y_ref, disturbance)
        u_ref = self._u_ref0 + y_t @ self._K_u.T  # (m,), or (N, m) with preview
        Y = self._predict(zz, U)
        cost = self._cost(zz, U, Y, y_t, u_ref)
        assert self.status is not None  # (set by the solve above)
        self.status.step_time_s = time.perf_counter() - t0
        return MPCPlan(u=U, y=Y if d is None else Y + d, u_ref=u_ref, cost=cost, status=self.status)

    def _predict(self, z: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Model outputs ``C z_k``, ``k = 1..N``, under the inputs ``U``."""
        data = self._data
        Y = np.empty((self.horizon, self.n_outputs))
        zk = z
        for k in range(self.horizon):
            zk = data.A @ zk + data.B_u @ U[k] + data.w
            Y[k] = data.C @ zk
        self._z_terminal = zk
        return Y

    def _cost(self, z: np.ndarray, U: np.ndarray, Y: np.ndarray, y_t: np.ndarray, u_ref: np.ndarray) -> float:
        e = Y - y_t
        du = np.diff(U, axis=0, prepend=U[:1] if self._u_prev is None else self._u_prev[None])
        cost = np.einsum("ki,ij,kj->", e, self.Q, e)
        cost += np.einsum("ki,ij,kj->", U - u_ref, self.R, U - u_ref)
        cost += np.einsum("ki,ij,kj->", du, self.S, du)
        if self._data.P is not None:
            z_ref = self._data.z_ref0 + self._data.K_z @ (y_t if y_t.ndim == 1 else y_t[-1])
            dz = self._z_terminal - z_ref
            cost += dz @ self._data.P @ dz
        return float(cost)

    def __repr__(self) -> str:
        return (
            f"MPC(n_lift={self.n_lift}, n_inputs={self.n_inputs}, n_outputs={self.n_outputs}, "
            f"horizon={self.horizon}, formulation={self.formulation!r}, "
            f"solver={getattr(self.backend, 'name', type(self.backend).__name__)!r})"
        )
