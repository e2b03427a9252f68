"""Quadratic-program backends behind one small interface.

Every MPC problem is handed to a backend in one standard form (DAQP's)::

    minimise    0.5 x' H x + q' x
    subject to  l[:nv] <= x        <= u[:nv]      (simple bounds, one per variable; +-inf allowed)
                l[nv:] <= A_ineq x <= u[nv:]      (general rows; l == u marks an equality)

A backend follows the life cycle of OSQP's Python interface: :meth:`QPSolver.setup` once with the
matrices (factorisations and workspaces are built here), then :meth:`QPSolver.solve` per
control step with the new linear term and, only when they changed, new bounds. Backends never
raise for a failed solve: they return ``info.success = False`` with the backend's status text,
and the controller decides what to do.

Backends
--------
``"daqp"``      dual active-set method on the dense Hessian; exact (it solves the KKT system of
                the optimal active set) and keeps its working set between solves, the warm start
                that matters for MPC. The MPC's default for the condensed formulation.
``"osqp"``      ADMM on sparse data, accurate to its tolerances (1e-6 here); warm-started from a
                primal/dual guess. The MPC's default for the sparse formulation.
``"clarabel"``  interior-point method on sparse data; no warm start, high accuracy (1e-9 here).
``"cvxpy"``     a DPP-parametrised cvxpy problem solved by any cvxpy solver (Clarabel by default):
                slow, but its ``problem`` and ``x`` are exposed so users can add constraints.
``"kqp"``       Goldfarb-Idnani dual active-set method on the precomputed inverse Cholesky factor of
                the dense Hessian, keeping its active set between solves: the solver inside the C
                library of :func:`koopmpc.export.export_c` (compiled on first use, needs a C compiler).

Measured per-step times are in ``benchmarks/bench_mpc.py``.
"""

from __future__ import annotations

import time
from typing import Any, Literal, cast

import numpy as np
import scipy.sparse as sp

from koopmpc.control.kqp import KQPSolver
from koopmpc.control.qp_types import QPInfo, QPSolver
from koopmpc.errors import KoopmpcError, require

__all__ = [
    "BACKENDS",
    "ClarabelSolver",
    "CvxpySolver",
    "DAQPSolver",
    "OSQPSolver",
    "QPInfo",
    "QPSolver",
    "make_solver",
]

_INF = 1e30  # DAQP's and OSQP's infinity


# ---------------------------------------------------------------------------- helpers
def _dense(M: Any) -> np.ndarray:
    # (scipy-stubs' issparse narrows to the abstract SparseABC, which declares no methods: cast back)
    return np.ascontiguousarray(cast(Any, M).toarray() if sp.issparse(M) else np.asarray(M, dtype=float))


def _sparse(M: Any) -> sp.csc_matrix:
    return sp.csc_matrix(M) if not sp.issparse(M) else cast(Any, M).tocsc()


def _sparse_problem(
    H: Any, A_ineq: Any, l: np.ndarray, u: np.ndarray, fmt: Literal["csc", "csr"]
) -> tuple[Any, Any, Any, int, int]:
    """``(H, triu(H), [I; A_ineq], nv, n_rows)`` as sparse matrices (the stacked rows in format ``fmt``)."""
    Hs = _sparse(H)
    nv, n_rows = _check_setup(Hs, A_ineq, l, u)
    blocks: list[Any] = [sp.identity(nv, format="csc")] + ([_sparse(A_ineq)] if n_rows else [])
    return Hs, sp.triu(Hs, format="csc"), sp.vstack(blocks, format=fmt), nv, n_rows


def _updated_bounds(l_old, u_old, l, u) -> tuple[np.ndarray, np.ndarray]:
    """The new bounds where given (``None`` keeps the old ones), as private float copies."""
    return (l_old if l is None else np.array(l, float)), (u_old if u is None else np.array(u, float))


def _objective(H: Any, q: np.ndarray, x: np.ndarray) -> float:
    return float(0.5 * x @ (H @ x) + q @ x)


def _check_setup(H: Any, A_ineq: Any, l: np.ndarray, u: np.ndarray) -> tuple[int, int]:
    nv = H.shape[0]
    if H.shape != (nv, nv):
        raise KoopmpcError(f"H must be square, got shape {H.shape}")
    n_rows = 0 if A_ineq is None else A_ineq.shape[0]
    if A_ineq is not None and A_ineq.shape[1] != nv:
        raise KoopmpcError(f"A_ineq must have {nv} columns, got shape {A_ineq.shape}")
    for name, b in (("l", l), ("u", u)):
        if np.shape(b) != (nv + n_rows,):
            raise KoopmpcError(f"{name} must have shape ({nv + n_rows},), got {np.shape(b)}")
    return nv, n_rows


def _failed(status: str, t0: float, iterations: int = 0) -> QPInfo:
    return QPInfo(status, False, iterations, time.perf_counter() - t0, float("nan"))


# ---------------------------------------------------------------------------- DAQP
class DAQPSolver:
    """Dense dual active-set QP solver DAQP, workspace set up once and reused.

    Parameters
    ----------
    primal_tol : float
        Primal feasibility tolerance (DAQP's default is 1e-6; the controller projects the first
        move exactly anyway).
    shift_after : int, optional
        Iteration count above which the next warm start uses the caller's dual guess
        (``None``: never, the default; see Notes).
    **settings
        Further DAQP settings (``dual_tol``, ``eps_prox``, ...; ``iter_limit`` and ``time_limit``
        come from :meth:`set_limits`).

    Notes
    -----
    The fastest repeated-solve path of DAQP's Python interface is one ``daqp.Model``: ``setup``
    factors ``H`` once; per step ``update(f=...)`` (and ``bupper``/``blower`` only when they
    changed) and ``solve()``. The model keeps the working set of the previous solve, so a slowly
    changing MPC problem is solved in a few active-set iterations. Setting a working set through
    ``update(sense=...)`` refactors it, which costs more than a few iterations (measured at the
    arm's n = 495, N = 30: 3 iterations per step, a step about three times slower shifted) but less than
    many: on a reduced model whose active set moves with the horizon (34 iterations per step kept
    vs 11 shifted) the shifted working set saves a third of the step time, and with rate limits
    at n = 495 a shifted guess made things worse (5 iterations per step kept, 59 with a guess
    after every solve of more than 8 iterations). So by default the working set is kept; with
    ``shift_after=k`` it is taken from the caller's shifted dual guess after a solve that needed
    more than ``k`` iterations (:attr:`wants_warm_guess`).
    """

    name = "daqp"

    def __init__(self, primal_tol: float = 1e-9, shift_after: int | None = None, **settings: Any) -> None:
        import daqp  # (fail early when missing; instances hold no module, so they deep-copy)

        known = set(daqp.Model().settings)
        unknown = sorted(set(settings) - known)
        if unknown:
            raise KoopmpcError(f"unknown DAQP settings {unknown}; DAQP knows {sorted(known)}")
        self._settings = {"primal_tol": float(primal_tol), **settings}
        self.shift_after = None if shift_after is None else int(shift_after)
        self._model: Any = None
        self._last_iterations = 0

    @property
    def wants_warm_guess(self) -> bool:
        """Whether the next solve would use a ``(x, dual)`` guess (else its own working set)."""
        return self.shift_after is not None and self._last_iterations > self.shift_after

    def setup(self, H: Any, A_ineq: Any, l: np.ndarray, u: np.ndarray) -> None:
        H = _dense(H)
        nv, n_rows = _check_setup(H, A_ineq, l, u)
        A = np.zeros((0, nv)) if A_ineq is None else _dense(A_ineq)
        self._H = H
        self._m = nv + n_rows
        self._cold_sense = np.zeros(self._m, dtype=np.intc)
        self._cold_sense[np.asarray(l) == np.asarray(u)] = 5  # DAQP: ACTIVE + IMMUTABLE = equality
        import daqp

        self._model = daqp.Model()
        flag, _ = self._model.setup(H, np.zeros(nv), A, self._clip(u), self._clip(l), self._cold_sense.copy())
        if flag < 0:
            raise KoopmpcError(f"DAQP could not set up the QP (exit flag {flag}); is H positive definite?")
        self._model.settings = self._settings
        self._needs_cold = False

    @staticmethod
    def _clip(b: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(b, dtype=float), -_INF, _INF)

    def set_limits(self, *, max_iter: int | None, time_limit: float | None) -> None:
        self._settings["iter_limit"] = 10000 if max_iter is None else int(max_iter)
        self._settings["time_limit"] = 0.0 if time_limit is None else float(time_limit)
        if self._model is not None:
            self._model.settings = self._settings

    def solve(self, q, l=None, u=None, warm_start=None):
        t0 = time.perf_counter()
        model = self._model
        cold = warm_start is None or self._needs_cold
        sense = self._cold_sense if cold else None
        if not cold and warm_start[1] is not None and self.wants_warm_guess:
            # working set from the guess's signs: positive dual = active upper, negative = lower (DAQP_LOWER)
            dual = warm_start[1]
            sense = self._cold_sense.copy()
            free = sense == 0
            sense[free & (dual > 0)] = 1
            sense[free & (dual < 0)] = 3
        if l is None and u is None and sense is None:
            model.update(f=q)  # the common MPC step: only the linear term changes
        else:
            model.update(
                f=q,
                bupper=None if u is None else self._clip(u),
                blower=None if l is None else self._clip(l),
                sense=sense,
            )
        x, fval, flag, info = model.solve()
        if flag < 0 and sense is not None and sense is not self._cold_sense and flag not in (-4, -7):
            # a guessed working set DAQP cannot start from (e.g. dependent rows): once more, cold
            model.update(sense=self._cold_sense)
            x, fval, flag, info = model.solve()
        elapsed = time.perf_counter() - t0
        self._last_iterations = info["iterations"]
        if flag == 1:
            self._needs_cold = False
            return x, QPInfo("solved", True, info["iterations"], elapsed, fval, info["lam"])
        self._needs_cold = True  # a failed solve leaves a meaningless working set
        status = _DAQP_STATUS.get(int(flag), f"exit flag {flag}")
        return x, QPInfo(status, False, int(info["iterations"]), elapsed, float("nan"), info["lam"])


_DAQP_STATUS = {
    1: "solved",
    2: "solved (soft constraints violated)",
    -1: "primal infeasible",
    -2: "cycling detected",
    -3: "unbounded",
    -4: "iteration limit reached",
    -5: "nonconvex problem",
    -6: "overdetermined initial working set",
    -7: "time limit reached",
}


# ---------------------------------------------------------------------------- OSQP
class OSQPSolver:
    """OSQP (ADMM), set up once; per step ``update(q, l, u)``, warm start, ``solve``.

    Parameters
    ----------
    eps_abs, eps_rel : float
        Convergence tolerances.
    polishing : bool
        Polish the ADMM solution on the detected active set (exact when it succeeds). Off by
        default: OSQP 1.x prints "Polishing not needed" to the C-level stdout, ignoring
        ``verbose=False``, on every solve without an active constraint, which would flood a
        control loop's output.
    **settings
        Further OSQP settings.
    """

    name = "osqp"

    def __init__(self, eps_abs: float = 1e-6, eps_rel: float = 1e-6, polishing: bool = False, **settings: Any) -> None:
        import osqp  # noqa: F401

        self._settings = {
            "eps_abs": float(eps_abs),
            "eps_rel": float(eps_rel),
            "polishing": bool(polishing),
            "verbose": False,
            "warm_starting": True,
            "max_iter": 10000,
            **settings,
        }
        self._solver: Any = None

    def setup(self, H: Any, A_ineq: Any, l: np.ndarray, u: np.ndarray) -> None:
        self._H, self._P, self._A, nv, n_rows = _sparse_problem(H, A_ineq, l, u, "csc")
        self._nv, self._m = nv, nv + n_rows
        import osqp

        self._solver = osqp.OSQP()
        self._solver.setup(self._P, np.zeros(nv), self._A, np.asarray(l, float), np.asarray(u, float), **self._settings)

    def set_limits(self, *, max_iter: int | None, time_limit: float | None) -> None:
        self._settings["max_iter"] = 10000 if max_iter is None else int(max_iter)
        self._settings["time_limit"] = 1e10 if time_limit is None else float(time_limit)  # OSQP: no limit
        if self._solver is not None:
            self._solver.update_settings(max_iter=self._settings["max_iter"], time_limit=self._settings["time_limit"])

    def solve(self, q, l=None, u=None, warm_start=None):
        t0 = time.perf_counter()
        self._solver.update(q=q, l=l, u=u)
        x0, y0 = (None, None) if warm_start is None else warm_start
        self._solver.warm_start(x=np.zeros(self._nv) if x0 is None else x0, y=np.zeros(self._m) if y0 is None else y0)
        res = self._solver.solve(raise_error=False)
        elapsed = time.perf_counter() - t0
        status = str(res.info.status)
        x = np.array(res.x, dtype=float)
        ok = status in ("solved", "solved inaccurate") and bool(np.all(np.isfinite(x)))
        obj = float(res.info.obj_val) if ok else float("nan")
        y = np.array(res.y, dtype=float) if ok else None
        return x, QPInfo(status, ok, int(res.info.iter), elapsed, obj, y)


# ---------------------------------------------------------------------------- Clarabel
class ClarabelSolver:
    """Clarabel (interior point). Rows ``l <= a'x <= u`` become non-negative cone rows, ``l == u`` zero-cone rows.

    Parameters
    ----------
    tol : float
        ``tol_gap_abs``, ``tol_gap_rel`` and ``tol_feas``.
    **settings
        Further Clarabel settings.
    """

    name = "clarabel"

    def __init__(self, tol: float = 1e-9, **settings: Any) -> None:
        import clarabel  # noqa: F401

        self._settings = {
            "tol_gap_abs": tol,
            "tol_gap_rel": tol,
            "tol_feas": tol,
            "verbose": False,
            "presolve_enable": False,  # keeps data updates allowed
            **settings,
        }
        self._solver: Any = None

    def setup(self, H: Any, A_ineq: Any, l: np.ndarray, u: np.ndarray) -> None:
        self._H, self._P, self._A_all, self._nv, _ = _sparse_problem(H, A_ineq, l, u, "csr")
        self._l, self._u = np.asarray(l, float).copy(), np.asarray(u, float).copy()
        self._pattern: tuple | None = None
        self._solver = None

    def set_limits(self, *, max_iter: int | None, time_limit: float | None) -> None:
        self._settings["max_iter"] = 200 if max_iter is None else int(max_iter)
        self._settings["time_limit"] = float("inf") if time_limit is None else float(time_limit)
        self._solver = None  # rebuilt with the new settings

    def _build(self, q: np.ndarray) -> np.ndarray:
        import clarabel

        l, u = self._l, self._u
        eq = np.flatnonzero(l == u)
        up = np.flatnonzero(np.isfinite(u) & (u < _INF) & (l != u))
        lo = np.flatnonzero(np.isfinite(l) & (l > -_INF) & (l != u))
        pattern = (eq.tobytes(), up.tobytes(), lo.tobytes())
        b = np.concatenate([u[eq], u[up], -l[lo]])
        if self._solver is not None and pattern == self._pattern:
            self._solver.update(q=q, b=b)
            return b
        A = sp.vstack([self._A_all[eq], self._A_all[up], -self._A_all[lo]], format="csc")
        cones = []
        if eq.size:
            cones.append(clarabel.ZeroConeT(eq.size))
        if up.size + lo.size:
            cones.append(clarabel.NonnegativeConeT(up.size + lo.size))
        settings = clarabel.DefaultSettings()
        for key, value in self._settings.items():
            setattr(settings, key, value)
        self._solver = clarabel.DefaultSolver(self._P, q, A, b, cones, settings)
        self._pattern = pattern
        return b

    def solve(self, q, l=None, u=None, warm_start=None):
        t0 = time.perf_counter()
        self._l, self._u = _updated_bounds(self._l, self._u, l, u)
        self._build(np.asarray(q, float))
        res = self._solver.solve()
        elapsed = time.perf_counter() - t0
        status = str(res.status)
        x = np.array(res.x, dtype=float)
        ok = status in ("Solved", "AlmostSolved") and bool(np.all(np.isfinite(x)))
        obj = _objective(self._H, q, x) if ok else float("nan")
        return x, QPInfo(status.lower(), ok, int(res.iterations), elapsed, obj, None)


# ---------------------------------------------------------------------------- cvxpy
class CvxpySolver:
    """The QP as a DPP-parametrised cvxpy problem (linear term and bounds are Parameters).

    Parameters
    ----------
    cvxpy_solver : str
        A cvxpy solver name, ``"CLARABEL"`` by default.
    **solver_options
        Passed to ``problem.solve``.

    Attributes
    ----------
    problem : cvxpy.Problem
        The parametrised problem; :meth:`add_constraints` rebuilds it with extra constraints.
    x : cvxpy.Variable of shape (nv,)
        The decision vector (for the MPC: the stacked inputs, then any slacks).
    parameters : dict of str to cvxpy.Parameter
        ``"q"``, ``"l"``, ``"u"`` and any added with :meth:`add_parameter`.
    """

    name = "cvxpy"

    def __init__(self, cvxpy_solver: str = "CLARABEL", **solver_options: Any) -> None:
        require("cvxpy", "all", "the cvxpy MPC backend")
        self.cvxpy_solver = str(cvxpy_solver).upper()
        self._options = dict(solver_options)
        self.parameters: dict[str, Any] = {}
        self._extra: list[Any] = []
        self.problem: Any = None

    def add_parameter(self, name: str, shape: tuple[int, ...]) -> Any:
        """Create (or return) a named cvxpy Parameter that constraints added later may use."""
        if name not in self.parameters:
            import cvxpy as cp

            self.parameters[name] = cp.Parameter(shape, name=name)
        return self.parameters[name]

    def setup(self, H: Any, A_ineq: Any, l: np.ndarray, u: np.ndarray) -> None:
        import cvxpy as cp

        nv, n_rows = _check_setup(H, A_ineq, l, u)
        self._nv = nv
        if sp.issparse(H):
            self._H, _, self._A_all, _, _ = _sparse_problem(H, A_ineq, l, u, "csr")
        else:
            self._H = _dense(H)
            self._A_all = np.vstack([np.eye(nv), _dense(A_ineq) if n_rows else np.zeros((0, nv))])
        self.x = cp.Variable(nv, name="x")
        self._l, self._u = np.asarray(l, float).copy(), np.asarray(u, float).copy()
        self._pattern: tuple | None = None
        self._build()

    def set_limits(self, *, max_iter: int | None, time_limit: float | None) -> None:
        if max_iter is not None:
            self._options["max_iter"] = int(max_iter)
        if time_limit is not None:
            self._options["time_limit"] = float(time_limit)

    def _build(self) -> None:
        import cvxpy as cp

        l, u = self._l, self._u
        up = np.flatnonzero(np.isfinite(u) & (u < _INF))
        lo = np.flatnonzero(np.isfinite(l) & (l > -_INF))
        self._pattern = (up.tobytes(), lo.tobytes())
        self._up, self._lo = up, lo
        q = self.parameters.get("q")
        if q is None or q.shape != (self._nv,):
            q = self.parameters["q"] = cp.Parameter(self._nv, name="q")
        self.parameters["u"] = cp.Parameter(up.size, name="u")
        self.parameters["l"] = cp.Parameter(lo.size, name="l")
        # psd_wrap: H is PSD by construction, skip cvxpy's eigenvalue check
        objective = cp.Minimize(0.5 * cp.quad_form(self.x, cp.psd_wrap(self._H)) + q @ self.x)
        constraints = []
        if up.size:
            constraints.append(self._A_all[up] @ self.x <= self.parameters["u"])
        if lo.size:
            constraints.append(self._A_all[lo] @ self.x >= self.parameters["l"])
        self._base_constraints = constraints
        self.problem = cp.Problem(objective, constraints + self._extra)

    def add_constraints(self, constraints: list[Any]) -> None:
        """Add cvxpy constraints (in :attr:`x` and :attr:`parameters`) to every later solve."""
        self._extra.extend(constraints)
        import cvxpy as cp

        self.problem = cp.Problem(self.problem.objective, self._base_constraints + self._extra)

    def solve(self, q, l=None, u=None, warm_start=None):
        t0 = time.perf_counter()
        self._l, self._u = _updated_bounds(self._l, self._u, l, u)
        up = np.flatnonzero(np.isfinite(self._u) & (self._u < _INF))
        lo = np.flatnonzero(np.isfinite(self._l) & (self._l > -_INF))
        if (up.tobytes(), lo.tobytes()) != self._pattern:
            self._build()
        self.parameters["q"].value = np.asarray(q, float)
        self.parameters["u"].value = self._u[self._up]
        self.parameters["l"].value = self._l[self._lo]
        try:
            self.problem.solve(solver=self.cvxpy_solver, warm_start=warm_start is not None, **self._options)
        except Exception as exc:  # the controller falls back; never raise in the loop
            return np.full(self._nv, np.nan), _failed(f"error: {type(exc).__name__}: {exc}", t0)
        elapsed = time.perf_counter() - t0
        status = str(self.problem.status)
        x = self.x.value
        ok = status in ("optimal", "optimal_inaccurate") and x is not None and bool(np.all(np.isfinite(x)))
        if not ok:
            return np.full(self._nv, np.nan), QPInfo(status, False, 0, elapsed, float("nan"))
        stats = self.problem.solver_stats
        iters = int(stats.num_iters) if stats is not None and stats.num_iters is not None else 0
        x = np.asarray(x, dtype=float)
        return x, QPInfo(status, True, iters, elapsed, _objective(self._H, q, x), None)


# ---------------------------------------------------------------------------- factory
BACKENDS: dict[str, type] = {
    "daqp": DAQPSolver,
    "osqp": OSQPSolver,
    "clarabel": ClarabelSolver,
    "cvxpy": CvxpySolver,
    "kqp": KQPSolver,
}

SolverName = Literal["daqp", "osqp", "clarabel", "cvxpy", "kqp"]


def make_solver(solver: str | QPSolver, **options: Any) -> QPSolver:
    """A backend from its name (``"daqp"``, ``"osqp"``, ``"clarabel"``, ``"cvxpy"``) or a ready instance.

    Parameters
    ----------
    solver : str or QPSolver
        Backend name, case-insensitive; an object with ``setup``/``solve``/``set_limits`` is
        returned as is.
    **options
        Backend settings (e.g. ``eps_abs`` for OSQP, ``primal_tol`` for DAQP).

    Returns
    -------
    QPSolver
    """
    if not isinstance(solver, str):
        if isinstance(solver, QPSolver):
            return solver
        raise KoopmpcError(
            f"solver must be one of {sorted(BACKENDS)} or a QPSolver object, got {type(solver).__name__}"
        )
    key = solver.lower()
    if key not in BACKENDS:
        raise KoopmpcError(f"solver must be one of {sorted(BACKENDS)}, got {solver!r}")
    return BACKENDS[key](**options)
