"""MPC against independent solutions: stacked least squares, Riccati recursions, a states-as-variables QP."""

from __future__ import annotations

import warnings

import cvxpy as cp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from koopmpc import KoopmanModel
from koopmpc.control import LQR, MPC, InputMap, steady_state_target
from koopmpc.control.mpc import MPCPlan
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.riccati import solve_dare

BACKENDS = ["daqp", "osqp", "clarabel", "cvxpy"]

# the random test poses are generally not steady states of the models (the MPC itself does not warn)
pytestmark = pytest.mark.filterwarnings("ignore:the model cannot hold y_ref exactly")


# ---------------------------------------------------------------------------- test systems
def random_model(n: int, m: int, p: int, seed: int, radius: float = 0.9) -> KoopmanModel:
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= radius / np.abs(np.linalg.eigvals(A)).max()
    return KoopmanModel(A, rng.normal(size=(n, m)), rng.normal(size=(p, n)), dt=0.1)


def valve_model(n: int = 5, p: int = 2, seed: int = 3) -> KoopmanModel:
    """A model identified on 6 valve signals (3 inlets, 3 exhausts)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= 0.85 / np.abs(np.linalg.eigvals(A)).max()
    return KoopmanModel(A, rng.normal(size=(n, 6)), rng.normal(size=(p, n)), dt=0.1)


def stacked_prediction(model: KoopmanModel, N: int, M: np.ndarray, c: np.ndarray):
    """``Y = Phi z0 + Gamma U + psi`` by simulating unit responses (independent of koopmpc's builder)."""
    A, B, C = model.A, model.B @ M, model.C
    w = model.B @ c
    n, m = A.shape[0], M.shape[1]

    def outputs(z0, U):
        z, Y = z0, []
        for k in range(N):
            z = A @ z + B @ U[k] + w
            Y.append(C @ z)
        return np.concatenate(Y)

    psi = outputs(np.zeros(n), np.zeros((N, m)))
    Phi = np.column_stack([outputs(e, np.zeros((N, m))) - psi for e in np.eye(n)])
    Gamma = np.column_stack([outputs(np.zeros(n), e.reshape(N, m)) - psi for e in np.eye(N * m)])
    return Phi, Gamma, psi


def unconstrained_least_squares(model, N, Q, R, S, z0, y_ref, u_ref, u_prev, M, c):
    """Minimise the MPC cost without constraints as one least-squares problem on the stacked system."""
    m = M.shape[1]
    Phi, Gamma, psi = stacked_prediction(model, N, M, c)
    Lq = np.linalg.cholesky(np.kron(np.eye(N), Q))
    Lr = np.linalg.cholesky(np.kron(np.eye(N), R))
    D = np.eye(N * m) - np.eye(N * m, k=-m)
    Ls = np.linalg.cholesky(np.kron(np.eye(N), S))
    e1 = np.zeros(N * m)
    e1[:m] = u_prev
    lhs = np.vstack([Lq.T @ Gamma, Lr.T, Ls.T @ D])
    rhs = np.concatenate([Lq.T @ (np.tile(y_ref, N) - Phi @ z0 - psi), Lr.T @ np.tile(u_ref, N), Ls.T @ e1])
    U = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
    return U.reshape(N, m)


def reference_qp(
    model,
    N,
    Q,
    R,
    S,
    z0,
    y_ref,
    u_ref,
    u_prev,
    lower,
    upper,
    M,
    c,
    du_max=None,
    P=None,
    z_ref=None,
    y_bounds=None,
    extra=None,
):
    """The MPC problem with the states as cvxpy variables, solved by Clarabel to tight tolerances."""
    n, m = model.A.shape[0], M.shape[1]
    U = cp.Variable((N, m))
    Z = cp.Variable((N + 1, n))
    cost = 0
    cons = [Z[0] == z0]
    for k in range(N):
        cons.append(Z[k + 1] == model.A @ Z[k] + model.B @ (M @ U[k] + c))
        cons += [U[k] >= lower, U[k] <= upper]
        e = model.C @ Z[k + 1] - y_ref
        cost += cp.quad_form(e, Q) + cp.quad_form(U[k] - u_ref, R)
        prev = u_prev if k == 0 else U[k - 1]
        if prev is not None:
            cost += cp.quad_form(U[k] - prev, S)
            if du_max is not None:
                cons += [cp.abs(U[k] - prev) <= du_max]
        if y_bounds is not None:
            cons += [model.C @ Z[k + 1] >= y_bounds[0], model.C @ Z[k + 1] <= y_bounds[1]]
    if P is not None:
        cost += cp.quad_form(Z[N] - z_ref, P)
    if extra is not None:
        cons += extra(U, Z[1:] @ model.C.T)
    prob = cp.Problem(cp.Minimize(cost), cons)
    prob.solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12, max_iter=500)
    assert prob.status == "optimal"
    return U.value


def identity_map(m):
    return np.eye(m), np.zeros(m)


# ---------------------------------------------------------------------------- unconstrained truth
@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
@pytest.mark.parametrize(("n", "m", "p", "N", "seed"), [(4, 1, 2, 6, 0), (6, 2, 3, 12, 1), (8, 3, 3, 20, 2)])
def test_first_move_equals_unconstrained_least_squares(formulation, n, m, p, N, seed):
    model = random_model(n, m, p, seed)
    rng = np.random.default_rng(seed + 10)
    Q = np.diag(rng.uniform(0.5, 2.0, p))
    R = 0.3 * np.eye(m) + 0.05
    S = 0.2 * np.eye(m)
    z0, y_ref, u_prev = rng.normal(size=n), rng.normal(size=p), 0.1 * rng.normal(size=m)
    big = InputMap.box(-1e6 * np.ones(m), 1e6 * np.ones(m))  # bounds that never bind
    mpc = MPC(model, N, Q, R, S=S, input_map=big, formulation=formulation)
    mpc.reset(u_prev=u_prev)
    plan = mpc.plan(z0, y_ref)
    u_ref = steady_state_target(model, y_ref).u_ref
    U_ref = unconstrained_least_squares(model, N, Q, R, S, z0, y_ref, u_ref, u_prev, *identity_map(m))
    scale = max(1.0, np.abs(U_ref).max())
    np.testing.assert_allclose(plan.u, U_ref, atol=1e-6 * scale)
    u0 = mpc.step(z0, y_ref)
    np.testing.assert_allclose(u0, U_ref[0], atol=1e-6 * scale)
    np.testing.assert_allclose(plan.u_ref, u_ref, atol=1e-9)


def test_regulation_first_move_matches_backward_riccati_recursion():
    """y_ref = 0, u_ref = 0, S = 0: the finite-horizon LQ gain from the backward Riccati recursion."""
    model = random_model(5, 2, 2, seed=4, radius=1.05)  # unstable open loop
    N, Q, R = 15, np.diag([1.0, 2.0]), np.diag([0.5, 0.2])
    Qz = model.C.T @ Q @ model.C
    A, B = model.A, model.B
    P = Qz.copy()  # the cost includes y_N: terminal weight C'QC
    for _ in range(N - 1):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Qz + A.T @ P @ (A - B @ K)
    K0 = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    z0 = np.random.default_rng(5).normal(size=5)
    big = InputMap.box(-1e6 * np.ones(2), 1e6 * np.ones(2))
    mpc = MPC(model, N, Q, R, input_map=big, u_ref=np.zeros(2))
    np.testing.assert_allclose(mpc.step(z0, np.zeros(2)), -K0 @ z0, rtol=1e-7, atol=1e-9)


def test_lqr_terminal_cost_reproduces_infinite_horizon_lqr():
    """With the Riccati terminal cost and no binding bounds, every horizon gives the LQR move."""
    model = random_model(6, 2, 2, seed=6)
    Q, R = np.eye(2), 0.1 * np.eye(2)
    lqr = LQR(model, Q, R)
    rng = np.random.default_rng(7)
    z0, y_ref = rng.normal(size=6), rng.normal(size=2)  # p = m: the pose is reachable
    big = InputMap.box(-1e6 * np.ones(2), 1e6 * np.ones(2))
    for N in (1, 3, 10):
        mpc = MPC(model, N, Q, R, input_map=big, terminal_cost="lqr")
        np.testing.assert_allclose(mpc.step(z0, y_ref), lqr.control(z0, y_ref), rtol=1e-6, atol=1e-8)


# ---------------------------------------------------------------------------- constrained truth
@pytest.fixture(scope="module")
def constrained_case():
    model = random_model(6, 2, 3, seed=11)
    rng = np.random.default_rng(12)
    case = dict(
        model=model, N=10, Q=np.diag([1.0, 0.5, 2.0]), R=0.05 * np.eye(2), S=0.1 * np.eye(2),
        z0=3 * rng.normal(size=6), y_ref=2 * rng.normal(size=3), u_prev=np.array([0.1, -0.2]),
        lower=np.array([-0.5, -0.4]), upper=np.array([0.6, 0.5]), du_max=np.array([0.15, 0.2]),
    )  # fmt: skip
    u_ref = steady_state_target(model, case["y_ref"]).u_ref
    case["u_ref"] = u_ref
    case["truth"] = reference_qp(
        model, case["N"], case["Q"], case["R"], case["S"], case["z0"], case["y_ref"], u_ref, case["u_prev"],
        case["lower"], case["upper"], *identity_map(2), du_max=case["du_max"],
    )  # fmt: skip
    return case


ACCURACY = {"daqp": 1e-7, "osqp": 1e-3, "clarabel": 1e-5, "cvxpy": 1e-5}


@pytest.mark.parametrize(
    ("solver", "formulation"),
    [(s, "condensed") for s in BACKENDS] + [(s, "sparse") for s in BACKENDS if s != "daqp"],
)
def test_binding_bounds_and_rate_limits_match_high_accuracy_qp(constrained_case, solver, formulation):
    c = constrained_case
    im = InputMap.box(c["lower"], c["upper"])
    mpc = MPC(c["model"], c["N"], c["Q"], c["R"], S=c["S"], du_max=c["du_max"], input_map=im,
              solver=solver, formulation=formulation)  # fmt: skip
    mpc.reset(u_prev=c["u_prev"])
    plan = mpc.plan(c["z0"], c["y_ref"])
    truth = c["truth"]
    # the reference really is constrained: bounds and rate limits bind
    assert np.any(np.isclose(truth, c["lower"]) | np.isclose(truth, c["upper"]))
    assert np.any(np.isclose(np.abs(np.diff(truth, axis=0)), c["du_max"]))
    assert mpc.status.success and mpc.status.fallback is None
    np.testing.assert_allclose(plan.u, truth, atol=ACCURACY[solver])
    u0 = plan.u[0]
    assert np.all(u0 >= c["lower"]) and np.all(u0 <= c["upper"])
    assert np.all(np.abs(u0 - c["u_prev"]) <= c["du_max"] + 1e-12)


def test_backends_and_formulations_agree_on_cost(constrained_case):
    c = constrained_case
    im = InputMap.box(c["lower"], c["upper"])
    costs, firsts = {}, {}
    for formulation in ("condensed", "sparse"):
        for solver in BACKENDS:
            if solver == "daqp" and formulation == "sparse":
                continue
            mpc = MPC(c["model"], c["N"], c["Q"], c["R"], S=c["S"], du_max=c["du_max"], input_map=im,
                      solver=solver, formulation=formulation)  # fmt: skip
            mpc.reset(u_prev=c["u_prev"])
            plan = mpc.plan(c["z0"], c["y_ref"])
            costs[solver, formulation] = plan.cost
            firsts[solver, formulation] = plan.u[0]
    ref = costs["daqp", "condensed"]
    for key, value in costs.items():
        assert value == pytest.approx(ref, rel=1e-4), key
        np.testing.assert_allclose(firsts[key], firsts["daqp", "condensed"], atol=1e-3)
    # the QP objective of identical problems agrees across backends too
    objs = []
    for solver in BACKENDS:
        mpc = MPC(c["model"], c["N"], c["Q"], c["R"], S=c["S"], du_max=c["du_max"], input_map=im, solver=solver)
        mpc.reset(u_prev=c["u_prev"])
        mpc.step(c["z0"], c["y_ref"])
        objs.append(mpc.status.objective)
    np.testing.assert_allclose(objs, objs[0], rtol=1e-5)


def test_valve_model_on_six_signals_matches_reference_with_exhaust_substituted():
    model = valve_model()
    im = InputMap.valves(3, 0.3, 0.85)
    M, c = im.model_input_map(6)
    rng = np.random.default_rng(2)
    z0, y_ref = rng.normal(size=5), 3 * rng.normal(size=2)
    N, Q, R, S = 8, np.eye(2), 0.01 * np.eye(3), 0.05 * np.eye(3)
    u_prev = np.array([0.5, 0.5, 0.5])
    mpc = MPC(model, N, Q, R, S=S, du_max=0.1, input_map=im)
    mpc.reset(u_prev=u_prev)
    plan = mpc.plan(z0, y_ref)
    u_ref = steady_state_target(model, y_ref, input_map=im).u_ref
    truth = reference_qp(model, N, Q, R, S, z0, y_ref, u_ref, u_prev, im.lower, im.upper, M, c, du_max=0.1)
    np.testing.assert_allclose(plan.u, truth, atol=1e-7)
    valves = im.plant_inputs(plan.u)
    np.testing.assert_allclose(valves[:, :3] + valves[:, 3:], 1.0, atol=1e-15)


def test_terminal_matrix_and_large_physical_weights_match_reference():
    """R ~ 3e5, S ~ 1e5 per duty^2 and Q ~ 1 per mm^2 with outputs of hundreds of mm stay accurate."""
    model = random_model(6, 3, 4, seed=21)
    model = KoopmanModel(model.A, 40 * model.B, model.C, dt=0.1)  # mm per duty
    rng = np.random.default_rng(22)
    z0, y_ref = 100 * rng.normal(size=6), 100 * rng.normal(size=4)
    lower, upper = np.full(3, 0.3), np.full(3, 0.85)
    N, Q, R, S = 12, np.eye(4), 3e5 * np.eye(3), 1e5 * np.eye(3)
    P = np.diag(rng.uniform(0.5, 1.5, 6))
    u_prev = np.array([0.4, 0.6, 0.8])
    mpc = MPC(model, N, Q, R, S=S, input_map=InputMap.box(lower, upper), terminal_cost=P)
    mpc.reset(u_prev=u_prev)
    plan = mpc.plan(z0, y_ref)
    ss = steady_state_target(model, y_ref)
    truth = reference_qp(model, N, Q, R, S, z0, y_ref, ss.u_ref, u_prev, lower, upper, *identity_map(3), P=P,
                         z_ref=ss.z_ref)  # fmt: skip
    np.testing.assert_allclose(plan.u, truth, atol=1e-7)


def test_soft_output_bounds_are_exact_when_feasible_and_soft_when_not():
    model = random_model(5, 2, 2, seed=31)
    rng = np.random.default_rng(32)
    z0, y_ref = rng.normal(size=5), np.array([3.0, -3.0])
    lower, upper = np.full(2, -2.0), np.full(2, 2.0)
    N, Q, R = 8, np.eye(2), 0.01 * np.eye(2)
    y_bounds = (np.array([-np.inf, -1.0]), np.array([1.0, np.inf]))
    im = InputMap.box(lower, upper)
    u_ref = steady_state_target(model, y_ref).u_ref
    truth = reference_qp(model, N, Q, R, 0 * R, z0, y_ref, u_ref, None, lower, upper, *identity_map(2),
                         y_bounds=y_bounds)  # fmt: skip
    for solver in ("daqp", "osqp", "clarabel"):
        for formulation in ("condensed", "sparse"):
            if solver == "daqp" and formulation == "sparse":
                continue
            mpc = MPC(model, N, Q, R, input_map=im, output_bounds=y_bounds, solver=solver, formulation=formulation)
            plan = mpc.plan(z0, y_ref)
            np.testing.assert_allclose(plan.u, truth, atol=1e-3 if solver == "osqp" else 1e-6)
            assert np.all(plan.y[:, 0] <= 1.0 + 1e-3) and np.all(plan.y[:, 1] >= -1.0 - 1e-3)
    # infeasible hard bounds (the first output cannot move that fast): still solved, violation small
    tight = (np.array([-np.inf, -np.inf]), np.array([-50.0, np.inf]))
    mpc = MPC(model, N, Q, R, input_map=im, output_bounds=tight)
    plan = mpc.plan(z0, y_ref)
    assert mpc.status.success
    assert np.all(np.isfinite(plan.u)) and np.all(plan.u >= lower) and np.all(plan.u <= upper)


def test_disturbance_tracks_y_ref_minus_d_and_shifts_output_bounds():
    model = random_model(5, 2, 2, seed=41)
    rng = np.random.default_rng(42)
    z0, y_ref, d = rng.normal(size=5), rng.normal(size=2), np.array([0.3, -0.2])
    im = InputMap.box(-np.ones(2), np.ones(2))
    a = MPC(model, 10, 1.0, 0.1, input_map=im, S=0.1)
    b = MPC(model, 10, 1.0, 0.1, input_map=im, S=0.1)
    np.testing.assert_allclose(a.step(z0, y_ref, disturbance=d), b.step(z0, y_ref - d), atol=1e-10)
    bounds = (np.full(2, -0.5), np.full(2, 0.5))
    c = MPC(model, 10, 1.0, 0.1, input_map=im, output_bounds=bounds)
    plan = c.plan(z0, y_ref, disturbance=d)
    np.testing.assert_allclose(plan.y - d, c.plan(z0, y_ref, disturbance=d).y - d)
    # the bounds apply to the measured outputs C z + d
    shifted = MPC(model, 10, 1.0, 0.1, input_map=im, output_bounds=(bounds[0] - d, bounds[1] - d))
    np.testing.assert_allclose(plan.u, shifted.plan(z0, y_ref - d).u, atol=1e-8)


def test_plan_predicts_the_model_and_step_applies_its_first_move():
    model = random_model(4, 2, 2, seed=51)
    im = InputMap.box(-np.ones(2), np.ones(2))
    mpc = MPC(model, 7, 1.0, 0.05, input_map=im, S=0.2, du_max=0.3)
    z0, y_ref = np.ones(4), np.array([1.0, -1.0])
    plan = mpc.plan(z0, y_ref)
    assert isinstance(plan, MPCPlan)
    assert plan.u.shape == (7, 2) and plan.y.shape == (7, 2)
    np.testing.assert_allclose(plan.y, model.simulate(z0, plan.u)[1:], atol=1e-10)
    assert mpc.u_prev is None  # plan applies nothing
    np.testing.assert_allclose(mpc.step(z0, y_ref), plan.u[0], atol=1e-12)
    np.testing.assert_allclose(mpc.u_prev, plan.u[0])
    mpc.reset()
    assert mpc.u_prev is None


def test_setting_u_prev_keeps_the_warm_start_and_moves_the_rate_limit():
    model = random_model(4, 2, 2, seed=52)
    im = InputMap.box(-np.ones(2), np.ones(2))
    mpc = MPC(model, 8, 1.0, 0.01, input_map=im, du_max=0.1)
    z0, y_ref = np.ones(4), np.array([5.0, -5.0])
    mpc.step(z0, y_ref)
    x_before = mpc._x_prev
    mpc.u_prev = np.array([0.5, -0.5])  # the plant applied something else
    assert mpc._x_prev is x_before
    u = mpc.step(z0, y_ref)
    assert np.all(np.abs(u - np.array([0.5, -0.5])) <= 0.1 + 1e-12)
    with pytest.raises(KoopmpcError, match="u_prev"):
        mpc.u_prev = np.array([1.5, 0.0])


def test_warm_start_does_not_change_the_answer():
    model = random_model(6, 2, 3, seed=61)
    im = InputMap.box(-0.5 * np.ones(2), 0.5 * np.ones(2))
    rng = np.random.default_rng(62)
    y_ref = 3 * rng.normal(size=3)
    # DAQP keeps its working set, or (shift_after=-1) always takes it from the shifted duals
    for solver, options in (("daqp", {}), ("daqp", {"shift_after": -1}), ("osqp", {})):
        warm = MPC(model, 12, 1.0, 0.01, S=0.1, du_max=0.2, input_map=im, solver=solver, solver_options=options)
        cold = MPC(model, 12, 1.0, 0.01, S=0.1, du_max=0.2, input_map=im, solver=solver, warm_start=False)
        z = rng.normal(size=6)
        for _ in range(15):
            u = warm.step(z, y_ref)
            np.testing.assert_allclose(u, cold.step(z, y_ref), atol=1e-9 if solver == "daqp" else 1e-3)
            z = model.step(z, u)


def test_backend_objects_are_accepted_and_copied_for_the_first_move(constrained_case):
    from koopmpc.control.qp import DAQPSolver, OSQPSolver

    c = constrained_case
    im = InputMap.box(c["lower"], c["upper"])
    for backend in (DAQPSolver(primal_tol=1e-10), OSQPSolver(eps_abs=1e-9, eps_rel=1e-9, polishing=True)):
        mpc = MPC(c["model"], c["N"], c["Q"], c["R"], S=c["S"], du_max=c["du_max"], input_map=im, solver=backend)
        assert mpc.backend is backend
        mpc.step(c["z0"], c["y_ref"])  # no u_prev yet: a copy of the backend solves the other QP
        assert mpc._free[1] is not backend and type(mpc._free[1]) is type(backend)
        mpc.reset(u_prev=c["u_prev"])
        np.testing.assert_allclose(mpc.step(c["z0"], c["y_ref"]), c["truth"][0], atol=1e-6)


# ---------------------------------------------------------------------------- invariants
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(2, 6),
    p=st.integers(1, 3),
    horizon=st.integers(1, 12),
    du=st.floats(0.01, 0.5),
    log_r=st.floats(-4, 2),
    valves=st.booleans(),
)
def test_bounds_coupling_and_rate_limits_hold_over_random_problems(seed, n, p, horizon, du, log_r, valves):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= rng.uniform(0.3, 1.2) / np.abs(np.linalg.eigvals(A)).max()
    im = InputMap.valves(3, 0.3, 0.85) if valves else InputMap.box(-np.ones(2), 2 * np.ones(2))
    k = 6 if valves else 2
    model = KoopmanModel(A, 5 * rng.normal(size=(n, k)), rng.normal(size=(p, n)), dt=0.1)
    m = im.n_variables
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        mpc = MPC(model, horizon, 1.0, 10.0**log_r, S=0.01, du_max=du, input_map=im)
    z = 3 * rng.normal(size=n)
    u_prev = None
    for _ in range(6):
        y_ref = 10 * rng.normal(size=p)
        u = mpc.step(z, y_ref, disturbance=rng.normal(size=p))
        assert u.shape == (m,)
        assert np.all(u >= im.lower) and np.all(u <= im.upper)
        if u_prev is not None:
            assert np.all(np.abs(u - u_prev) <= du + 1e-9)
        plant = im.plant_inputs(u)
        if valves:
            np.testing.assert_allclose(plant[:3] + plant[3:], 1.0, rtol=0, atol=1e-15)
        u_prev = u
        z = np.clip(model.A @ z + model.B @ plant, -1e3, 1e3) if valves else model.step(z, u)


# ---------------------------------------------------------------------------- failures and fallbacks
def test_fallback_to_reference_input_then_shifted_plan_when_the_backend_raises(monkeypatch):
    model = random_model(4, 2, 2, seed=71)
    im = InputMap.box(-np.ones(2), np.ones(2))
    mpc = MPC(model, 6, 1.0, 0.1, S=0.1, du_max=0.25, input_map=im)
    z0, y_ref = np.ones(4), np.array([5.0, -5.0])

    def broken(*args, **kwargs):
        raise RuntimeError("solver crashed")

    # no plan yet: the steady-state input projected onto the bounds (first step, no u_prev)
    monkeypatch.setattr(mpc._instance()[1], "solve", broken)
    u = mpc.step(z0, y_ref)
    assert mpc.status.fallback == "reference_input" and not mpc.status.success
    assert "solver crashed" in mpc.status.status
    np.testing.assert_allclose(u, im.project(mpc.target(y_ref)[1]))
    monkeypatch.undo()
    # a good step, then a failure: the shifted previous plan, projected onto the rate limits
    good = mpc.plan(z0, y_ref)
    u1 = mpc.step(z0, y_ref)
    assert mpc.status.success
    monkeypatch.setattr(mpc.backend, "solve", broken)
    u2 = mpc.step(model.step(z0, u1), y_ref)
    assert mpc.status.fallback == "shifted_plan"
    expected = np.clip(good.u[1], np.maximum(-1, u1 - 0.25), np.minimum(1, u1 + 0.25))
    np.testing.assert_allclose(u2, expected, atol=1e-6)
    # the plan runs out after N - 1 shifts: then the reference input
    for _ in range(6):
        u_last = mpc.u_prev
        u = mpc.step(z0, y_ref)
        assert np.all(np.abs(u - u_last) <= 0.25 + 1e-12)
    assert mpc.status.fallback == "reference_input"
    assert mpc.n_fallbacks == 8


@pytest.mark.parametrize("solver", ["daqp", "osqp", "clarabel"])
def test_iteration_limit_falls_back_without_raising(solver):
    model = random_model(6, 3, 3, seed=81)
    im = InputMap.box(-0.1 * np.ones(3), 0.1 * np.ones(3))  # many active bounds: needs many iterations
    mpc = MPC(model, 15, 1.0, 1e-4, input_map=im, solver=solver, max_iter=1)
    u = mpc.step(10 * np.ones(6), 50 * np.ones(3))
    assert not mpc.status.success and mpc.status.fallback == "reference_input"
    assert np.all(u >= -0.1) and np.all(u <= 0.1)
    assert mpc.status.solver == solver


def test_time_limit_is_accepted_and_never_raises():
    model = random_model(6, 3, 3, seed=82)
    im = InputMap.box(-0.1 * np.ones(3), 0.1 * np.ones(3))
    mpc = MPC(model, 30, 1.0, 1e-4, input_map=im, time_limit=1e-9)
    u = mpc.step(10 * np.ones(6), 50 * np.ones(3))
    assert np.all(np.abs(u) <= 0.1)
    assert mpc.status.success or mpc.status.fallback is not None


# ---------------------------------------------------------------------------- cvxpy extension
def test_cvxpy_backend_exposes_problem_and_accepts_user_constraints():
    model = random_model(4, 2, 2, seed=91)
    im = InputMap.box(-np.ones(2), np.ones(2))
    mpc = MPC(model, 6, 1.0, 0.01, input_map=im, solver="cvxpy")
    handles = mpc.cvxpy_variables()
    assert isinstance(handles["problem"], cp.Problem) and handles["U"].shape == (6, 2)
    mpc.add_constraints(lambda U, Y: [U[:, 0] <= 0.2, Y[:, 1] >= -0.5])
    z0, y_ref = np.zeros(4), np.array([3.0, -3.0])
    plan = mpc.plan(z0, y_ref)
    u_ref = steady_state_target(model, y_ref).u_ref
    truth = reference_qp(model, 6, np.eye(2), 0.01 * np.eye(2), 0 * np.eye(2), z0, y_ref, u_ref, None,
                         -np.ones(2), np.ones(2), *identity_map(2),
                         extra=lambda U, Y: [U[:, 0] <= 0.2, Y[:, 1] >= -0.5])  # fmt: skip
    np.testing.assert_allclose(plan.u, truth, atol=1e-5)
    assert np.all(plan.u[:, 0] <= 0.2 + 1e-6)
    assert np.all(plan.y[:, 1] >= -0.5 - 1e-5)
    with pytest.raises(KoopmpcError, match="cvxpy"):
        MPC(model, 6, 1.0, 0.01, input_map=im).add_constraints(lambda U, Y: [])


# ---------------------------------------------------------------------------- bad configuration
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(horizon=0), "horizon"),
        (dict(Q=np.ones(3)), "Q"),
        (dict(R=-np.eye(2)), "R"),
        (dict(S=np.ones((3, 3))), "S"),
        (dict(du_max=0.0), "du_max"),
        (dict(du_max=[0.1, 0.2, 0.3]), "du_max"),
        (dict(solver="gurobi"), "solver"),
        (dict(solver="daqp", formulation="sparse"), "daqp"),
        (dict(formulation="dense"), "formulation"),
        (dict(output_bounds=(1.0, -1.0)), "output_bounds"),
        (dict(terminal_cost=np.eye(3)), "terminal_cost"),
        (dict(terminal_cost="riccati"), "terminal_cost"),
        (dict(u_ref=[np.nan, 0.0]), "u_ref"),
        (dict(input_map=None), "input_map"),
        (dict(time_limit=-1.0), "time_limit"),
    ],
)
def test_bad_configuration_raises(kwargs, match):
    model = random_model(4, 2, 2, seed=0)
    args = dict(model=model, horizon=5, Q=1.0, R=0.1, input_map=InputMap.box(-np.ones(2), np.ones(2)))
    args.update(kwargs)
    with pytest.raises(KoopmpcError, match=match):
        MPC(**args)


def test_bad_calls_raise():
    model = random_model(4, 2, 2, seed=0)
    mpc = MPC(model, 5, 1.0, 0.1, input_map=InputMap.box(-np.ones(2), np.ones(2)))
    with pytest.raises(KoopmpcError, match="z"):
        mpc.step(np.zeros(3), np.zeros(2))
    with pytest.raises(KoopmpcError, match="y_ref"):
        mpc.step(np.zeros(4), [np.nan, 0.0])
    with pytest.raises(KoopmpcError, match="disturbance"):
        mpc.step(np.zeros(4), np.zeros(2), disturbance=np.zeros(3))
    with pytest.raises(KoopmpcError, match="z"):
        mpc.plan(np.full(4, np.inf), np.zeros(2))
    with pytest.raises(KoopmpcError, match="u_prev"):
        mpc.reset(u_prev=[2.0, 0.0])
    assert "MPC(" in repr(mpc)


def test_singular_hessian_is_regularised_with_a_warning():
    model = random_model(4, 2, 1, seed=1)  # one output, two inputs, R = 0: Hessian singular
    with pytest.warns(NumericalWarning, match="singular"):
        mpc = MPC(model, 1, 1.0, 0.0, input_map=InputMap.box(-np.ones(2), np.ones(2)))
    u = mpc.step(np.ones(4), np.array([0.5]))
    assert mpc.status.success and np.all(np.abs(u) <= 1)


def test_lqr_terminal_cost_and_riccati_agree():
    model = random_model(5, 2, 2, seed=3)
    mpc = MPC(model, 4, 1.0, 0.1, input_map=InputMap.box(-np.ones(2), np.ones(2)), terminal_cost="lqr")
    X, _ = solve_dare(model.A, model.B, model.C.T @ model.C, 0.1 * np.eye(2))
    np.testing.assert_allclose(mpc._data.P, X - model.C.T @ model.C, rtol=1e-9, atol=1e-12)
    assert np.linalg.eigvalsh(mpc._data.P).min() > -1e-10


# ---------------------------------------------------------------------- reference preview
@pytest.mark.parametrize("formulation", ["condensed", "sparse"])
@pytest.mark.parametrize("terminal", [None, "lqr"])
def test_preview_with_equal_rows_is_the_constant_target(formulation, terminal):
    model = random_model(4, 2, 3, seed=11)
    im = InputMap.box([-1.0, -1.0], [1.0, 1.0])
    mpc = MPC(model, 6, 1.0, 0.1, input_map=im, S=0.05, formulation=formulation, terminal_cost=terminal,
              solver="clarabel" if formulation == "sparse" else None)
    z, y, d = np.array([0.3, -0.2, 0.1, 0.0]), np.array([0.5, -0.4, 0.2]), np.array([0.1, 0.0, -0.1])
    mpc.reset(u_prev=np.zeros(2))
    a = mpc.plan(z, y, disturbance=d)
    mpc.reset(u_prev=np.zeros(2))
    b = mpc.plan(z, np.tile(y, (6, 1)), disturbance=d)
    np.testing.assert_allclose(b.u, a.u, atol=1e-6)
    assert b.cost == pytest.approx(a.cost, rel=1e-6, abs=1e-9)


def test_preview_condensed_and_sparse_agree_and_match_a_reference_solver():
    model = random_model(4, 2, 3, seed=12)
    im = InputMap.box([-1.0, -1.0], [1.0, 1.0])
    N = 5
    Y = np.random.default_rng(4).normal(size=(N, 3))
    z = np.array([0.2, 0.1, -0.3, 0.4])
    plans = []
    for formulation, solver in (("condensed", "daqp"), ("sparse", "clarabel")):
        mpc = MPC(model, N, 1.0, 0.1, input_map=im, S=0.0, formulation=formulation, solver=solver)
        mpc.reset(u_prev=np.zeros(2))
        plans.append(mpc.plan(z, Y))
    np.testing.assert_allclose(plans[0].u, plans[1].u, atol=1e-5)
    # the same problem written out in cvxpy: row k of Y is the target of y_{k+1}, u_k pulls to its u_ref
    A, B, C = model.A, model.B, model.C
    steady = mpc._targets
    U = cp.Variable((N, 2))
    zk, cost = z, 0
    for k in range(N):
        zk = A @ zk + B @ U[k]
        u_ref = steady.solve(Y[k], warn=False).u_ref
        cost += cp.sum_squares(C @ zk - Y[k]) + 0.1 * cp.sum_squares(U[k] - u_ref)
    cp.Problem(cp.Minimize(cost), [U >= -1, U <= 1]).solve(solver="CLARABEL")
    np.testing.assert_allclose(plans[0].u, U.value, atol=1e-5)


def test_preview_of_the_wrong_shape_is_refused():
    model = random_model(3, 2, 2, seed=1)
    mpc = MPC(model, 4, 1.0, 0.1, input_map=InputMap.box([-1.0, -1.0], [1.0, 1.0]))
    with pytest.raises(KoopmpcError, match="preview"):
        mpc.step(np.zeros(3), np.zeros((3, 2)))
