"""QP backends against an independent cvxpy + Clarabel solution of the same standard-form QP."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from koopmpc.control.qp import BACKENDS, DAQPSolver, OSQPSolver, QPSolver, make_solver
from koopmpc.errors import KoopmpcError

NAMES = sorted(BACKENDS)
TOL = {"daqp": 1e-8, "osqp": 1e-4, "clarabel": 1e-6, "cvxpy": 1e-6, "kqp": 1e-8}


def random_qp(seed: int, nv: int = 12, n_rows: int = 6, equality: bool = True):
    rng = np.random.default_rng(seed)
    L = rng.normal(size=(nv, nv))
    H = L @ L.T / nv + 0.1 * np.eye(nv)
    A = rng.normal(size=(n_rows, nv))
    lb, ub = -np.ones(nv), np.ones(nv)
    lb[0], ub[1] = -np.inf, np.inf  # one-sided simple bounds
    rl, ru = -0.5 * np.ones(n_rows), 0.5 * np.ones(n_rows)
    if n_rows > 1:
        rl[1] = -np.inf
    if equality:
        rl[2] = ru[2] = 0.1
    q = 3 * rng.normal(size=nv)
    return H, A, np.concatenate([lb, rl]), np.concatenate([ub, ru]), q


def reference(H, A, l, u, q):
    nv = H.shape[0]
    x = cp.Variable(nv)
    M = np.vstack([np.eye(nv), A])
    cons = []
    for i in range(M.shape[0]):
        if l[i] == u[i]:
            cons.append(M[i] @ x == l[i])
            continue
        if np.isfinite(u[i]):
            cons.append(M[i] @ x <= u[i])
        if np.isfinite(l[i]):
            cons.append(M[i] @ x >= l[i])
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(x, cp.psd_wrap(H)) + q @ x), cons)
    prob.solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    assert prob.status == "optimal"
    return x.value, prob.value


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_backend_matches_independent_solution(name, seed):
    H, A, l, u, q = random_qp(seed)
    x_ref, f_ref = reference(H, A, l, u, q)
    solver = make_solver(name)
    solver.set_limits(max_iter=None, time_limit=None)
    solver.setup(H, A, l, u)
    x, info = solver.solve(q)
    assert info.success, info.status
    np.testing.assert_allclose(x, x_ref, atol=TOL[name])
    assert info.objective == pytest.approx(f_ref, rel=1e-6, abs=1e-6)
    assert info.objective == pytest.approx(0.5 * x @ H @ x + q @ x, rel=1e-6, abs=1e-6)
    assert info.iterations >= 0 and info.solve_time_s > 0


@pytest.mark.parametrize("name", NAMES)
def test_repeated_solves_with_new_data_match_fresh_solutions(name):
    H, A, l, u, q = random_qp(5)
    solver = make_solver(name)
    solver.setup(H, A, l, u)
    rng = np.random.default_rng(6)
    x_prev, dual_prev = None, None
    for k in range(4):
        q_k = q + rng.normal(size=q.size)
        l_k, u_k = l.copy(), u.copy()
        u_k[3] = 0.2 + 0.1 * k  # the bounds change too
        warm = None if x_prev is None else (x_prev, dual_prev)
        x, info = solver.solve(q_k, l_k, u_k, warm)
        assert info.success
        np.testing.assert_allclose(x, reference(H, A, l_k, u_k, q_k)[0], atol=TOL[name])
        x_prev, dual_prev = x, info.dual
    # bounds of None keep the last ones
    x_same, _ = solver.solve(q_k, None, None, None)
    np.testing.assert_allclose(x_same, x_prev, atol=TOL[name])


def test_daqp_warm_working_set_needs_fewer_iterations_and_gives_the_same_answer():
    H, A, l, u, q = random_qp(7, nv=40, n_rows=0, equality=False)
    solver = DAQPSolver()
    solver.setup(H, None, l[:40], u[:40])
    x_cold, cold = solver.solve(20 * q)
    x_warm, warm = solver.solve(20 * q * 1.001, warm_start=(None, None))
    x_ref, _ = solver.solve(20 * q * 1.001)  # cold again
    assert cold.iterations > 5 and warm.iterations < cold.iterations
    np.testing.assert_allclose(x_warm, x_ref, atol=1e-10)


def test_daqp_working_set_from_a_shifted_dual_guess_gives_the_same_answer():
    H, A, l, u, q = random_qp(10, nv=30, n_rows=8, equality=True)
    guessing, plain = DAQPSolver(shift_after=-1), DAQPSolver()
    guessing.setup(H, A, l, u)
    plain.setup(H, A, l, u)
    assert guessing.wants_warm_guess
    x, info = guessing.solve(20 * q)
    rng = np.random.default_rng(11)
    for _ in range(3):
        q_k = 20 * q + rng.normal(size=q.size)
        guess = (x, np.roll(info.dual, 1))  # any sign pattern is a valid start
        x, info = guessing.solve(q_k, warm_start=guess)
        assert info.success
        np.testing.assert_allclose(x, plain.solve(q_k)[0], atol=1e-9)


def test_dual_signs_are_positive_at_upper_bounds_for_daqp_and_osqp():
    H = np.eye(2)
    l, u = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    q = np.array([-5.0, 5.0])  # x0 -> upper bound, x1 -> lower bound
    for solver in (DAQPSolver(), OSQPSolver()):
        solver.setup(H, None, l, u)
        x, info = solver.solve(q)
        np.testing.assert_allclose(x, [1.0, -1.0], atol=1e-6)
        assert info.dual[0] > 0 and info.dual[1] < 0


@pytest.mark.parametrize("name", ["daqp", "osqp", "clarabel"])
def test_iteration_limit_is_reported_not_raised(name):
    H, A, l, u, q = random_qp(8, nv=30, n_rows=10, equality=False)
    solver = make_solver(name)
    solver.set_limits(max_iter=1, time_limit=None)
    solver.setup(H, A, l, u)
    x, info = solver.solve(50 * q)
    assert not info.success and np.isnan(info.objective)
    solver.set_limits(max_iter=None, time_limit=None)
    x, info = solver.solve(50 * q)
    assert info.success


@pytest.mark.parametrize("name", NAMES)
def test_infeasible_problem_is_reported_not_raised(name):
    H = np.eye(2)
    A = np.array([[1.0, 1.0]])
    l = np.array([-1.0, -1.0, 5.0])  # x0 + x1 >= 5 with |x| <= 1
    u = np.array([1.0, 1.0, np.inf])
    solver = make_solver(name)
    solver.setup(H, A, l, u)
    _, info = solver.solve(np.zeros(2))
    assert not info.success


def test_make_solver_names_instances_and_errors():
    assert make_solver("DAQP").name == "daqp"
    s = OSQPSolver(eps_abs=1e-7)
    assert make_solver(s) is s
    assert isinstance(s, QPSolver)
    with pytest.raises(KoopmpcError, match="solver"):
        make_solver("mosek")
    with pytest.raises(KoopmpcError, match="solver"):
        make_solver(42)
    with pytest.raises(KoopmpcError, match="shape"):
        DAQPSolver().setup(np.eye(2), None, np.zeros(3), np.ones(3))


def test_cvxpy_backend_exposes_problem_and_takes_extra_constraints():
    H, A, l, u, q = random_qp(9, equality=False)
    solver = make_solver("cvxpy")
    solver.setup(H, A, l, u)
    assert isinstance(solver.problem, cp.Problem) and solver.problem.is_dpp()
    solver.add_constraints([solver.x[0] == 0.25])
    x, info = solver.solve(q)
    assert info.success and x[0] == pytest.approx(0.25, abs=1e-7)
