"""The box-only path of the exported QP solver (``csrc/kbox.c``, used by ``solver="kqp"`` for QPs without
general rows) against known solutions.

Known truth: a QP built from its solution (``x*`` with entries at either bound or inside, multipliers
of the right sign at the bound ones, ``q = -H x* - dual``: the KKT conditions then make ``x*`` the
unique minimiser), the diagonal case (``clip(-q / h)``), and DAQP at ``primal_tol=1e-12``.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from koopmpc.control.kqp import KQPSolver

pytest.importorskip("koopmpc.control._ccompile").find_compiler()


def _spd(rng: np.random.Generator, nv: int, cond: float = 1e3) -> np.ndarray:
    """A random symmetric positive definite matrix with condition number ``cond``."""
    Q, _ = np.linalg.qr(rng.standard_normal((nv, nv)))
    return (Q * np.geomspace(1.0, 1.0 / cond, nv)) @ Q.T


def _qp_with_solution(rng, H, lo, hi, p_lower=0.3, p_upper=0.3, degenerate=0.0):
    """``q`` and the solution ``x*`` of a box QP: entries at the lower / upper bound with these shares,
    the rest inside; the bound ones' multipliers positive, a share ``degenerate`` of them exactly 0."""
    nv = H.shape[0]
    r = rng.random(nv)
    at_lo, at_hi = r < p_lower, (r >= p_lower) & (r < p_lower + p_upper)
    x = lo + (hi - lo) * rng.uniform(0.05, 0.95, nv)
    x[at_lo], x[at_hi] = lo[at_lo], hi[at_hi]
    mult = rng.uniform(0.1, 2.0, nv) * (rng.random(nv) >= degenerate)
    dual = np.where(at_hi, mult, np.where(at_lo, -mult, 0.0))  # H x + q + dual = 0
    return -H @ x - dual, x, dual


def _solve(solver, q, lo, hi, warm=True):
    x, info = solver.solve(q, lo, hi, (None, None) if warm else None)
    assert info.success, info.status
    assert solver._s.method == 1, "a box-only QP goes to kbox"
    return x, info


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), N=st.integers(1, 12), m=st.integers(1, 3), degenerate=st.sampled_from([0.0, 0.5]))
def test_box_qp_from_its_solution_over_a_warm_started_sequence(seed, N, m, degenerate):
    """Sequences of QPs with known solutions (both bounds active, some multipliers exactly zero), each
    warm-started from the last one's (unrelated) active set, shifted one stage as in MPC."""
    rng = np.random.default_rng(seed)
    nv = N * m
    H = _spd(rng, nv)
    lo, hi = -rng.uniform(0.5, 1.5, nv), rng.uniform(0.5, 1.5, nv)
    solver = KQPSolver(stage_vars=m, box_pause=0)
    solver.setup(H, None, lo, hi)
    for rep in range(5):
        q, x_true, dual_true = _qp_with_solution(rng, H, lo, hi, degenerate=degenerate)
        x, info = _solve(solver, q, lo, hi, warm=rep > 0)
        np.testing.assert_allclose(x, x_true, atol=1e-9)
        assert np.all(x >= lo) and np.all(x <= hi)  # exactly within the bounds
        np.testing.assert_allclose(info.dual, dual_true, atol=1e-8)


def test_diagonal_hessian_gives_the_clipped_minimiser_with_ties():
    """H diagonal: x = clip(-q / h); equal entries block at the same step (ties), some exactly at a bound."""
    h = np.array([1.0, 1.0, 2.0, 2.0, 1.0, 4.0])
    H = np.diag(h)
    lo, hi = -np.ones(6), np.ones(6)
    solver = KQPSolver(stage_vars=2, box_pause=0)
    solver.setup(H, None, lo, hi)
    for q in (np.array([3.0, 3.0, -4.0, -4.0, 1.0, 0.0]), np.array([-3.0, 3.0, 2.0, -2.0, -1.0, 8.0]), np.zeros(6)):
        x, _ = _solve(solver, q, lo, hi)
        np.testing.assert_allclose(x, np.clip(-q / h, lo, hi), rtol=0, atol=1e-15)  # (H from its factor)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), nv=st.integers(1, 60), scale=st.sampled_from([0.1, 3.0, 30.0]))
def test_random_box_qps_equal_daqp(seed, nv, scale):
    """Random SPD box QPs (from a few to all bounds active; some bounds infinite) against DAQP, warm-started."""
    import daqp

    rng = np.random.default_rng(seed)
    H = _spd(rng, nv, cond=10 ** rng.uniform(0, 4))
    solver = KQPSolver(stage_vars=0, box_pause=0)
    lo, hi = -rng.random(nv), rng.random(nv)
    lo[rng.random(nv) < 0.1], hi[rng.random(nv) < 0.1] = -np.inf, np.inf
    solver.setup(H, None, lo, hi)
    for rep in range(4):
        q = scale * rng.standard_normal(nv)
        x, info = _solve(solver, q, lo, hi, warm=rep > 0)
        ref, _, flag, _ = daqp.solve(H, q, np.zeros((0, nv)), np.minimum(hi, 1e30), np.maximum(lo, -1e30),
                                     np.zeros(nv, np.intc), primal_tol=1e-12)  # fmt: skip
        assert flag == 1
        np.testing.assert_allclose(x, ref, atol=1e-9 * max(1.0, np.abs(ref).max()))
        g = H @ x + q
        np.testing.assert_allclose(g + info.dual, 0.0, atol=1e-9)  # stationary, the multipliers of H x + q + dual = 0


def test_warm_start_from_the_opposite_active_set():
    """A plan at its upper bounds, then the QP whose solution sits at the lower ones (and one inside): the
    warm start fixes every variable at the wrong bound and must free and refix all of them."""
    rng = np.random.default_rng(7)
    nv = 30
    H = _spd(rng, nv, cond=100.0)
    lo, hi = np.zeros(nv), np.ones(nv)
    solver = KQPSolver(stage_vars=3, box_pause=0)
    solver.setup(H, None, lo, hi)
    x_up = np.ones(nv)
    x, _ = _solve(solver, -H @ x_up - 1.0, lo, hi, warm=False)
    np.testing.assert_allclose(x, x_up, atol=1e-12)
    x_true = np.zeros(nv)
    x_true[4] = 0.5
    dual = np.where(np.arange(nv) == 4, 0.0, -1.0)
    x, info = _solve(solver, -H @ x_true - dual, lo, hi)
    np.testing.assert_allclose(x, x_true, atol=1e-10)
    assert info.iterations > 0


def test_box_path_and_dual_method_agree_and_rows_use_the_dual_method():
    """The same sequence with kbox switched off (kqp's dual method) gives the same solutions; a QP with a
    general row goes to the dual method."""
    import scipy.sparse as sp

    rng = np.random.default_rng(11)
    nv = 24
    H = _spd(rng, nv)
    lo, hi = -np.ones(nv), np.ones(nv)
    box, dual = KQPSolver(stage_vars=3, box_pause=0), KQPSolver(stage_vars=3)
    box.setup(H, None, lo, hi)
    dual.setup(H, None, lo, hi)
    dual._s.use_box = 0
    for _ in range(6):
        q = 4.0 * rng.standard_normal(nv)
        x_box, _ = _solve(box, q, lo, hi)
        x_dual, info = dual.solve(q, lo, hi, (None, None))
        assert info.success and dual._s.method == 2
        np.testing.assert_allclose(x_box, x_dual, atol=1e-10)
    rows = KQPSolver()
    A = sp.csr_matrix(np.ones((1, nv)))
    rows.setup(H, A, np.r_[lo, -0.5], np.r_[hi, 0.5])
    x, info = rows.solve(4.0 * rng.standard_normal(nv), None, None, None)
    assert info.success and rows._s.method == 2 and abs(x.sum()) <= 0.5 + 1e-9


def test_no_iterations_allowed_fails_and_the_box_path_reports_its_limit():
    """max_iter = 0 is a forced failure (no solve at all), as for the dual method."""
    rng = np.random.default_rng(2)
    H = _spd(rng, 6)
    solver = KQPSolver()
    solver.setup(H, None, -np.ones(6), np.ones(6))
    solver.set_limits(max_iter=0, time_limit=None)
    x, info = solver.solve(rng.standard_normal(6), None, None, None)
    assert not info.success and info.status == "iteration limit reached"


def test_dear_box_solves_pause_for_the_dual_method_and_stay_exact():
    """Unrelated QPs with few bounds active (the free set changes all over at every solve, so kbox refactors
    each time): after three dear solves the dual method takes box_pause solves, then kbox again, every
    solution DAQP's."""
    import daqp

    rng = np.random.default_rng(0)
    nv = 60
    H = _spd(rng, nv)
    lo, hi = -np.ones(nv), np.ones(nv)
    solver = KQPSolver(stage_vars=3, box_pause=5)
    solver.setup(H, None, lo, hi)
    methods = []
    for _ in range(20):
        q = 0.01 * rng.standard_normal(nv)
        x, info = solver.solve(q, lo, hi, (None, None))
        assert info.success
        methods.append(int(solver._s.method))
        ref, _, flag, _ = daqp.solve(H, q, np.zeros((0, nv)), hi, lo, np.zeros(nv, np.intc), primal_tol=1e-12)
        assert flag == 1
        np.testing.assert_allclose(x, ref, atol=1e-9)
    pattern = "".join(map(str, methods))
    assert "1112" in pattern and "21" in pattern, pattern  # kbox, the pause, kbox again
