"""The exported controller's QP solver as a backend of :class:`koopmpc.control.MPC` (``solver="kqp"``).

The solver (``csrc/kqp.c``, package data beside this module) is Goldfarb and Idnani's dual active-set method on the
precomputed inverse Cholesky factor of the Hessian, keeping its active set and factorisation
between solves. A QP with bounds only (no general rows: the condensed MPC without rate limits) goes
first to ``csrc/kbox.c``, a primal active-set method on a Cholesky factor of the free variables'
Hessian that is updated, not refactored, as variables are fixed or freed, warm-started from the
last solution's active set shifted one stage (with ``stage_vars``); the dual method takes over if
it fails, and for a while when it was dearer than the dual method three solves in a row. On the
arm's MPC sequences whose bounds bind it needs 2.3-2.6 iterations per solve instead of 6.0-6.8,
0.54-0.57x the dual method's instructions (``benchmarks/bench_kbox.py``, ``docs/benchmarks.md``).
Both are exact active-set methods, and both are inside the C library of
:func:`koopmpc.export.export_c`, so a Python controller with ``solver="kqp"`` runs the same
arithmetic. It is compiled once with the system C compiler (cached per source version) and called
through ctypes.
"""

from __future__ import annotations

import ctypes
import time
from typing import Any, cast

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from koopmpc.control._ccompile import cached_solver_library
from koopmpc.control.qp_types import QPInfo
from koopmpc.errors import KoopmpcError

__all__ = ["KQP_STATUS", "KQPSolver"]

KQP_STATUS = {1: "solved", -1: "primal infeasible", -4: "iteration limit reached", -8: "non-finite data"}
_INF = 1e30


class _KBOX(ctypes.Structure):
    _fields_ = [
        *[(name, ctypes.c_int) for name in ("nv", "max_iter", "stage_vars", "block_steps")],
        ("dual_tol", ctypes.c_double),
        *[(name, ctypes.c_void_p) for name in ("H", "L", "x", "c", "w", "v", "xd", "xunc", "dinv", "state", "freel",
                                               "list", "order", "prev")],
        *[(name, ctypes.c_int) for name in ("nf", "has_prev", "shift_next", "status", "iterations", "n_fixed",
                                             "d_same")],
        ("work", ctypes.c_long),
    ]  # fmt: skip


class _KQP(ctypes.Structure):
    _fields_ = [
        ("nv", ctypes.c_int), ("nr", ctypes.c_int),
        ("J0", ctypes.c_void_p), ("row_ptr", ctypes.c_void_p), ("row_idx", ctypes.c_void_p),
        ("row_val", ctypes.c_void_p), ("max_iter", ctypes.c_int), ("tol", ctypes.c_double),
        ("stage_vars", ctypes.c_int), ("stage_rows", ctypes.c_int), ("shift_after", ctypes.c_int),
        *[(name, ctypes.c_void_p) for name in ("J", "R", "Hinv", "x", "d", "z", "r", "u", "tmp", "slack", "dummy",
                                               "act", "pos", "list")],
        ("nact", ctypes.c_int), ("status", ctypes.c_int), ("iterations", ctypes.c_int),
        ("iterations_prev", ctypes.c_int), ("method", ctypes.c_int), ("use_box", ctypes.c_int),
        ("box_pause", ctypes.c_int), ("box_bad", ctypes.c_int), ("box_off", ctypes.c_int), ("box", _KBOX),
    ]  # fmt: skip


def _library() -> Any:
    lib = ctypes.CDLL(str(cached_solver_library()))
    ptr = ctypes.c_void_p
    lib.kqp_setup.argtypes = [ctypes.POINTER(_KQP), ctypes.c_int, ctypes.c_int, ptr, ptr, ptr, ptr, ptr, ptr]
    lib.kqp_setup.restype = None
    lib.kqp_solve.argtypes = [ctypes.POINTER(_KQP), ptr, ptr, ptr, ptr, ptr]
    lib.kqp_solve.restype = ctypes.c_int
    lib.kqp_duals.argtypes = [ctypes.POINTER(_KQP), ptr]
    lib.kqp_duals.restype = None
    lib.kqp_cold.argtypes = [ctypes.POINTER(_KQP)]
    lib.kqp_mem_reals.argtypes = lib.kqp_mem_ints.argtypes = [ctypes.c_int, ctypes.c_int]
    lib.kqp_mem_reals.restype = lib.kqp_mem_ints.restype = lib.kqp_struct_bytes.restype = ctypes.c_size_t
    if lib.kqp_struct_bytes() != ctypes.sizeof(_KQP):  # pragma: no cover - the binding's layout is kqp.h's
        raise KoopmpcError(f"kqp_t is {lib.kqp_struct_bytes()} bytes in C but {ctypes.sizeof(_KQP)} in the binding")
    return lib


def inverse_cholesky(H: np.ndarray) -> np.ndarray:
    """``J0 = L^-T`` (upper triangular) of ``H = L L'``; raises :class:`KoopmpcError` if ``H`` is not definite."""
    try:
        L = np.linalg.cholesky(H)
    except np.linalg.LinAlgError as exc:
        raise KoopmpcError("the QP Hessian H must be positive definite for solver 'kqp'") from exc
    return sla.solve_triangular(L, np.eye(H.shape[0]), lower=True).T.copy()


def csr_rows(A_ineq: Any, nv: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(row_ptr, col_idx, values)`` of the general rows (int32, int32, float64), zeros dropped."""
    if A_ineq is None:
        return np.zeros(1, np.int32), np.zeros(0, np.int32), np.zeros(0)
    A = sp.csr_matrix(A_ineq)
    A.eliminate_zeros()
    if A.shape[1] != nv:
        raise KoopmpcError(f"A_ineq must have {nv} columns, got shape {A.shape}")
    return A.indptr.astype(np.int32), A.indices.astype(np.int32), A.data.astype(float)


#: Iterations per solve when no limit is set (``set_limits(max_iter=None)``), as ``kqp_setup`` sets in C.
DEFAULT_MAX_ITER = 1000


class KQPSolver:
    """Dual active-set QP solver of the exported C controller (see the module docstring).

    Parameters
    ----------
    tol : float
        Constraint-violation tolerance in the rows' units (duty cycles for the MPC).
    stage_vars : int
        Variables per MPC stage (``m``; 0: no shifted warm start). With it, the dual method hands
        the next solve, after one that needed more than ``shift_after`` iterations, its active set
        moved one stage earlier (the MPC problem one sample later) instead of the set itself; the
        box-only method moves its set every time, unless the last solution's set was closer to its
        predecessor unmoved.
    shift_after : int
        See ``stage_vars``.
    box : bool
        Solve a QP without general rows with the box-only primal method first (the default). Off:
        the dual method alone.
    box_pause : int
        Solves handed to the dual method after three in a row in which the box-only method worked
        more than twice as hard as the dual method would have by an estimate from the set's changes
        (a plan whose free set changes at every stage, refactored each time, as when it alternates
        between its bounds from stage to stage; ``docs/benchmarks.md``, export); 0: never.

    Notes
    -----
    Needs a positive definite ``H`` (the condensed MPC's is) and a C compiler at setup. ``iterations``
    counts the box method's fixing and freeing steps, or the dual method's additions and removals.
    Measured against DAQP in ``benchmarks/bench_export.py`` (``docs/benchmarks.md``).
    """

    name = "kqp"
    wants_warm_guess = False  # keeps its own active set

    def __init__(self, tol: float = 1e-11, stage_vars: int = 0, shift_after: int = 8, box: bool = True,
                 box_pause: int = 50) -> None:
        self.tol = float(tol)
        self.stage_vars, self.shift_after = int(stage_vars), int(shift_after)
        self.box, self.box_pause = bool(box), max(0, int(box_pause))
        self._max_iter = DEFAULT_MAX_ITER
        self._s: _KQP | None = None
        self._fresh = False  # set up and not solved since: a reset has nothing to undo

    def setup(self, H: Any, A_ineq: Any, l: np.ndarray, u: np.ndarray) -> None:
        # (scipy-stubs' issparse narrows to the abstract SparseABC, which declares no methods: cast back)
        H = np.asarray(cast(Any, H).toarray() if sp.issparse(H) else H, dtype=float)
        nv = H.shape[0]
        self._J0 = np.asfortranarray(inverse_cholesky(0.5 * (H + H.T)))
        self._H = H
        self._rows = csr_rows(A_ineq, nv)
        nr = self._rows[0].size - 1
        l, u = np.asarray(l, float), np.asarray(u, float)
        if l.shape != (nv + nr,) or u.shape != (nv + nr,):
            raise KoopmpcError(f"l and u must have shape ({nv + nr},), got {l.shape} and {u.shape}")
        if self.stage_vars > 0 and nv % self.stage_vars:
            raise KoopmpcError(f"stage_vars = {self.stage_vars} does not divide the {nv} variables")
        self._lib = _library()
        self._mem = np.zeros(self._lib.kqp_mem_reals(nv, nr))
        self._imem = np.zeros(self._lib.kqp_mem_ints(nv, nr), dtype=np.intc)
        self._s = _KQP()
        self._nv, self._nr = nv, nr
        self._fresh = False
        self.reset()
        self._set_bounds(l, u)
        self._x = np.ctypeslib.as_array((ctypes.c_double * nv).from_address(self._s.x))
        self._dual = np.zeros(nv + nr)

    def reset(self) -> None:
        """Set the C solver up afresh from the QP of :meth:`setup`: no warm start, factor or pause carried
        over (as the exported library's ``kmpc_reset``), so the same QPs give the same solutions bit for bit.
        The iteration limit is kept. (Right after :meth:`setup`, or another reset, without a solve between,
        the solver is fresh already and is not set up again: ``MPC`` resets its backend after setting it up.)"""
        assert self._s is not None, "KQPSolver.reset called before setup"
        nv, nr = self._nv, self._nr
        if not self._fresh:
            self._lib.kqp_setup(ctypes.byref(self._s), nv, nr, self._J0.ctypes.data,
                                *(a.ctypes.data for a in self._rows), self._mem.ctypes.data, self._imem.ctypes.data)
            self._fresh = True
        self._s.tol = self.tol
        self._s.use_box = int(self.box and nr == 0)
        self._s.box_pause = self.box_pause
        if self.stage_vars > 0:
            stages = nv // self.stage_vars
            self._s.stage_vars = self.stage_vars
            self._s.stage_rows = nr // (stages - 1) if stages > 1 else 0
            self._s.shift_after = self.shift_after
        self._s.max_iter = self._max_iter

    def _set_bounds(self, l: np.ndarray, u: np.ndarray) -> None:
        self._l = np.ascontiguousarray(np.clip(l, -_INF, _INF), dtype=float)
        self._u = np.ascontiguousarray(np.clip(u, -_INF, _INF), dtype=float)

    def set_limits(self, *, max_iter: int | None, time_limit: float | None) -> None:
        self._max_iter = DEFAULT_MAX_ITER if max_iter is None else int(max_iter)
        if self._s is not None:
            self._s.max_iter = self._max_iter

    def solve(self, q, l=None, u=None, warm_start=None):
        t0 = time.perf_counter()
        assert self._s is not None, "KQPSolver.solve called before setup"
        self._fresh = False
        if l is not None or u is not None:
            self._set_bounds(self._l if l is None else np.asarray(l, float),
                             self._u if u is None else np.asarray(u, float))
        if warm_start is None:
            self._lib.kqp_cold(ctypes.byref(self._s))
        q = np.ascontiguousarray(q, dtype=float)
        nv = self._nv
        lb, ub = self._l, self._u
        flag = self._lib.kqp_solve(ctypes.byref(self._s), q.ctypes.data, lb.ctypes.data, ub.ctypes.data,
                                   lb[nv:].ctypes.data, ub[nv:].ctypes.data)
        elapsed = time.perf_counter() - t0
        x = self._x.copy()
        iters = int(self._s.iterations)
        if flag != 1:
            return x, QPInfo(KQP_STATUS.get(flag, f"status {flag}"), False, iters, elapsed, float("nan"))
        self._lib.kqp_duals(ctypes.byref(self._s), self._dual.ctypes.data)
        obj = float(0.5 * x @ (self._H @ x) + q @ x)
        return x, QPInfo("solved", True, iters, elapsed, obj, self._dual.copy())
