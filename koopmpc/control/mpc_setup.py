"""Building an :class:`~koopmpc.control.MPC`: its arguments checked, its terminal cost, target maps and backend.

Everything here runs once, at construction: the rate limits and output bounds parsed, the
terminal weight ``P`` (``"lqr"``: from the Riccati equation, so that the MPC cost is the
infinite-horizon LQR cost), the affine steady-state target maps ``u_ref = u_ref0 + K_u y_t``,
``z_ref = z_ref0 + K_z y_t``, the Hessian check, and the factory of QP backends. The per-step
solve is :mod:`koopmpc.control.mpc`.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from koopmpc._validation import as_array, weight_matrix
from koopmpc.control.condensed import ParametricQP
from koopmpc.control.qp import QPSolver, make_solver
from koopmpc.control.steady_state import SteadyStateSolver
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.riccati import solve_dare

__all__ = [
    "backend_factory",
    "check_hessian",
    "check_vector",
    "parse_output_bounds",
    "parse_rate",
    "target_maps",
    "terminal_weight",
]


def check_vector(value: Any, size: int, name: str) -> np.ndarray:
    """A finite vector of shape ``(size,)`` (a scalar is broadcast), named ``name`` in errors."""
    arr = as_array(value, name, ndim=(0, 1))
    arr = np.broadcast_to(arr, (size,)).copy() if arr.ndim == 0 else arr
    if arr.shape != (size,):
        raise KoopmpcError(f"{name} must have shape ({size},), got {arr.shape}")
    return arr


def parse_rate(du_max: Any, m: int) -> np.ndarray | None:
    """Rate limits ``du_max`` (scalar or ``(m,)``, ``> 0``, ``inf`` unlimited) as ``(m,)``, or None."""
    if du_max is None:
        return None
    arr = np.array(du_max, dtype=float)
    if arr.ndim == 0:
        arr = np.full(m, float(arr))
    if arr.shape != (m,):
        raise KoopmpcError(f"du_max must be a scalar or have shape ({m},), got {arr.shape}")
    if np.isnan(arr).any() or np.any(arr <= 0):
        raise KoopmpcError(f"du_max must be > 0 (inf for unlimited), got {arr.tolist()}")
    return arr


def parse_output_bounds(bounds: Any, p: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Soft output bounds ``(lower, upper)`` (scalars or ``(p,)``) as two ``(p,)`` arrays.

    ``(None, None)`` without bounds or when every entry is infinite.
    """
    if bounds is None:
        return None, None
    try:
        lower, upper = bounds
    except (TypeError, ValueError) as exc:
        raise KoopmpcError("output_bounds must be a pair (lower, upper)") from exc
    out = []
    for name, value in (("output_bounds lower", lower), ("output_bounds upper", upper)):
        arr = np.array(value, dtype=float)
        arr = np.full(p, float(arr)) if arr.ndim == 0 else arr
        if arr.shape != (p,) or np.isnan(arr).any():
            raise KoopmpcError(f"{name} must be a scalar or have shape ({p},) without NaN, got {arr.shape}")
        out.append(arr)
    if np.any(out[0] > out[1]):
        raise KoopmpcError("output_bounds lower must not exceed upper")
    if np.all(np.isinf(out[0])) and np.all(np.isinf(out[1])):
        return None, None
    return out[0], out[1]


def terminal_weight(
    terminal_cost: Any, A: np.ndarray, Bu: np.ndarray, C: np.ndarray, Q: np.ndarray, R: np.ndarray
) -> np.ndarray | None:
    """``P (n, n)`` of the terminal cost: None, ``"lqr"`` or a given PSD matrix.

    ``"lqr"``: ``P = X - C'QC`` with ``X`` the Riccati solution of ``(A, Bu, C'QC, R)`` (needs
    ``R > 0``); the output sum already weighs ``y_N``, so the cost-to-go beyond it is ``X - C'QC``.
    """
    if terminal_cost is None:
        return None
    n = A.shape[0]
    if isinstance(terminal_cost, str):
        if terminal_cost != "lqr":
            raise KoopmpcError(f"terminal_cost must be None, 'lqr' or an (n, n) matrix, got {terminal_cost!r}")
        R = weight_matrix(R, R.shape[0], "R", definite=True)  # the Riccati needs R > 0
        Qz = C.T @ Q @ C
        P, _ = solve_dare(A, Bu, Qz, R)
        # the output sum already weighs y_N, so the cost-to-go beyond it is P - C'QC (PSD)
        P = P - Qz
        return 0.5 * (P + P.T)
    P = as_array(terminal_cost, "terminal_cost", ndim=2)
    if P.shape != (n, n):
        raise KoopmpcError(f"terminal_cost must have shape ({n}, {n}), got {P.shape}")
    return weight_matrix(P, n, "terminal_cost")


def target_maps(
    targets: SteadyStateSolver, fixed: np.ndarray | None, p: int, m: int, n: int, with_state: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """``u_ref = u_ref0 + K_u y_t`` and ``z_ref = z_ref0 + K_z y_t`` (affine: probed at 0 and unit vectors).

    Returns ``u_ref0 (m,)``, ``K_u (m, p)`` (zero with a fixed ``u_ref``), and with ``with_state``
    ``z_ref0 (n,)`` and ``K_z (n, p)`` (else None, None).
    """
    base = targets.solve(np.zeros(p), u_ref=fixed, warn=False)
    K_u, K_z = np.zeros((m, p)), np.zeros((n, p)) if with_state else None
    for j in range(p):
        e = np.zeros(p)
        e[j] = 1.0
        ss = targets.solve(e, u_ref=fixed, warn=False)
        if fixed is None:
            K_u[:, j] = ss.u_ref - base.u_ref
        if with_state:
            assert K_z is not None  # (made above when with_state)
            K_z[:, j] = ss.z_ref - base.z_ref
    u_ref0 = base.u_ref if fixed is None else fixed
    return u_ref0, K_u, (base.z_ref if with_state else None), K_z


def check_hessian(qp: ParametricQP, warn: bool = True, *, stacklevel: int = 2) -> None:
    """Add a small ridge to a singular condensed Hessian (in place), with a warning unless ``warn`` is False.

    ``stacklevel``: of the warning, counted from the caller of this function.
    """
    if qp.formulation != "condensed":
        return
    try:
        np.linalg.cholesky(qp.H)
    except np.linalg.LinAlgError:
        ridge = 1e-9 * float(np.mean(np.diag(qp.H)) or 1.0)
        qp.H[np.diag_indices_from(qp.H)] += ridge
        if not warn:
            return
        warnings.warn(
            f"the MPC Hessian is singular (R = 0 and S = 0?); added a ridge {ridge:.3g} to solve it",
            NumericalWarning,
            stacklevel=stacklevel + 1,
        )


def backend_factory(solver: str | QPSolver, formulation: str, options: dict[str, Any]) -> Callable[[], QPSolver]:
    """A function returning a fresh backend: a named one made with ``options``, or copies of a user's object.

    The MPC needs a second backend for the QP without ``u_{-1}`` (first move free of the rate
    terms); a user's backend object that cannot be deep-copied is re-made from its type.
    """
    if isinstance(solver, str):
        if solver.lower() == "daqp" and formulation == "sparse":
            raise KoopmpcError("solver 'daqp' is dense: use formulation='condensed' with it")
        return lambda: make_solver(solver, **options)
    make_solver(solver)  # checks the interface
    try:
        template = copy.deepcopy(solver)
        return lambda: copy.deepcopy(template)
    except Exception:  # e.g. a backend that holds an already set-up C workspace
        return type(solver)
