"""LQR on lifted models: gain against an independent Riccati recursion, targets, plans, laws."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from test_steady_state import delay_model, random_model

from koopmpc import KoopmanModel, NumericalWarning
from koopmpc.control import LQR, InputMap, natural_z_ref, steady_state_target
from koopmpc.errors import KoopmpcError
from koopmpc.riccati import solve_dare


def riccati_recursion(A, B, Q, R, tol=1e-14, max_iter=200_000):
    """Value iteration of the finite-horizon Riccati recursion until it stops changing.

    Written in Joseph form, ``P+ = Q + (A - BK)' P (A - BK) + K' R K``, which stays accurate where
    the textbook form ``Q + A'PA - A'PB (R + B'PB)^{-1} B'PA`` loses to cancellation.
    """
    P = Q.copy()
    for _ in range(max_iter):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        A_cl = A - B @ K
        P_next = Q + A_cl.T @ P @ A_cl + K.T @ R @ K
        if np.abs(P_next - P).max() <= tol * max(1.0, np.abs(P_next).max()):
            P = P_next
            break
        P = P_next
    else:  # pragma: no cover - the test systems converge
        raise AssertionError("Riccati recursion did not converge")
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A), P


@pytest.mark.parametrize("riccati", ["auto", "doubling", "scipy"])
@pytest.mark.parametrize(
    ("n", "m", "p", "radius", "seed"),
    [(4, 1, 1, 0.8, 0), (6, 2, 3, 1.1, 1), (10, 3, 4, 0.99, 2), (8, 3, 8, 1.3, 3)],
)
def test_gain_matches_independent_riccati_recursion(riccati, n, m, p, radius, seed):
    model = random_model(n, m, p, seed=seed, radius=radius)
    Q = np.linspace(1.0, 2.0, p)
    R = 0.1 * np.eye(m) + 0.02
    lqr = LQR(model, Q, R, riccati=riccati)
    K_ref, P_ref = riccati_recursion(model.A, model.B, model.C.T @ np.diag(Q) @ model.C, lqr.R)
    np.testing.assert_allclose(lqr.K, K_ref, rtol=1e-7, atol=1e-9 * np.abs(K_ref).max())
    np.testing.assert_allclose(lqr.P, P_ref, rtol=1e-7, atol=1e-9 * np.abs(P_ref).max())
    closed = model.A - model.B @ lqr.K
    assert lqr.spectral_radius == pytest.approx(np.abs(np.linalg.eigvals(closed)).max())
    assert lqr.spectral_radius < 1.0
    assert lqr.riccati_info["residual"] < 1e-8
    assert lqr.K.shape == (m, n)


def test_doubling_and_scipy_agree_on_a_delay_model():
    model = delay_model(4, input_delays=2, p=3)
    Qz = model.C.T @ model.C
    R = np.eye(3)
    X_d, info_d = solve_dare(model.A, model.B, Qz, R, method="doubling")
    X_s, info_s = solve_dare(model.A, model.B, Qz, R, method="scipy")
    assert info_d["method"] == "doubling" and info_d["iterations"] > 0
    assert info_s["method"] == "scipy"
    np.testing.assert_allclose(X_d, X_s, rtol=1e-8, atol=1e-10 * np.abs(X_s).max())


def test_valves_on_a_six_input_model_use_the_coupled_input_matrix():
    model = random_model(6, 6, 3, seed=4)
    im = InputMap.box([-10.0] * 3, [10.0] * 3)
    valves = InputMap(
        im.lower, im.upper, plant_matrix=np.vstack([np.eye(3), -np.eye(3)]), plant_offset=np.r_[np.zeros(3), np.ones(3)]
    )
    lqr = LQR(model, 1.0, 0.5, input_map=valves)
    B_eff = model.B[:, :3] - model.B[:, 3:]  # u enters the inlets, -u the exhausts
    K_ref, _ = riccati_recursion(model.A, B_eff, model.C.T @ model.C, 0.5 * np.eye(3))
    np.testing.assert_allclose(lqr.K, K_ref, rtol=1e-7, atol=1e-10)
    y_ref = np.array([0.2, -0.3, 0.1])
    z_ref, u_ref = lqr.target(y_ref)
    np.testing.assert_allclose(model.A @ z_ref + model.B @ valves.plant_inputs(u_ref), z_ref, atol=1e-10)
    np.testing.assert_allclose(model.C @ z_ref, y_ref, atol=1e-10)


def test_target_satisfies_the_steady_state_equations():
    model = random_model(7, 3, 3, seed=5)
    lqr = LQR(model, 1.0, 0.1)
    y_ref = np.array([1.0, 0.5, -0.5])
    z_ref, u_ref = lqr.target(y_ref)
    np.testing.assert_allclose(model.A @ z_ref + model.B @ u_ref, z_ref, atol=1e-10)
    np.testing.assert_allclose(model.C @ z_ref, y_ref, atol=1e-10)


def test_plan_drives_the_model_to_the_pose():
    model = random_model(8, 3, 5, seed=6, radius=1.05)
    u_s = np.array([0.2, -0.1, 0.3])
    y_ref = model.C @ np.linalg.solve(np.eye(8) - model.A, model.B @ u_s)  # a pose the model holds
    lqr = LQR(model, 10.0, 0.1)
    U = lqr.plan(np.zeros(8), y_ref, 300)
    assert U.shape == (300, 3)
    info = lqr.last_plan_info
    assert info.n_clipped == 0 and not lqr.status.clipped
    np.testing.assert_allclose(info.y_pred[-1], y_ref, atol=1e-8)
    np.testing.assert_allclose(U[-1], u_s, atol=1e-8)
    # the prediction is the model's own simulation of the returned inputs
    np.testing.assert_allclose(model.simulate(np.zeros(8), U), info.y_pred, atol=1e-9)
    # closed-loop control along the same trajectory gives the same inputs
    for k in (0, 10, 299):
        np.testing.assert_allclose(lqr.control(info.z[k], y_ref), U[k], atol=1e-12)


def test_plan_clips_to_bounds_and_counts_clipped_steps():
    model = random_model(6, 2, 2, seed=7)
    im = InputMap.box([-0.2, -0.2], [0.2, 0.2])
    lqr = LQR(model, 100.0, 0.01, input_map=im)
    y_ref = np.array([3.0, -2.0])
    U = lqr.plan(np.zeros(6), y_ref, 60)
    assert im.contains(U, tol=0.0)
    # independent roll-out: unconstrained law, then clip, count steps that needed it
    z_ref, u_ref = lqr.target(y_ref)
    z, count = np.zeros(6), 0
    for k in range(60):
        raw = u_ref - lqr.K @ (z - z_ref)
        u = np.clip(raw, -0.2, 0.2)
        count += bool(np.any(u != raw))
        np.testing.assert_allclose(U[k], u, atol=1e-12)
        z = model.A @ z + model.B @ u
    assert count > 0
    assert lqr.last_plan_info.n_clipped == count == lqr.status.n_clipped
    assert lqr.status.clipped and lqr.status.solver == "riccati"


def test_plan_along_a_moving_target_follows_a_reachable_trajectory():
    # the target moves between poses the model holds; each step steers toward its own target
    model = random_model(8, 3, 5, seed=6, radius=1.05)
    poses = [model.C @ np.linalg.solve(np.eye(8) - model.A, model.B @ u)
             for u in (np.array([0.2, -0.1, 0.3]), np.array([-0.1, 0.25, 0.0]))]
    traj = np.array([poses[0]] * 150 + [poses[1]] * 150)
    lqr = LQR(model, 10.0, 0.1)
    U = lqr.plan(np.zeros(8), traj, 300)
    y = lqr.last_plan_info.y_pred
    np.testing.assert_allclose(y[149], poses[0], atol=1e-7)
    np.testing.assert_allclose(y[300], poses[1], atol=1e-7)
    # a trajectory of one repeated target is the constant-target plan, bit for bit
    np.testing.assert_array_equal(lqr.plan(np.zeros(8), np.tile(poses[0], (40, 1)), 40),
                                  lqr.plan(np.zeros(8), poses[0], 40))
    # with clip="rollout" it is the law applied step by step on the model, as control() would
    im = InputMap.box([-0.2] * 3, [0.2] * 3)
    boxed = LQR(model, 10.0, 0.1, input_map=im)
    U = boxed.plan(np.zeros(8), traj, 300, clip="rollout")
    z = np.zeros(8)
    for k in range(300):
        np.testing.assert_allclose(U[k], boxed.control(z, traj[k]), atol=1e-12)
        z = model.A @ z + model.B @ U[k]
    with pytest.raises(KoopmpcError, match=r"y_ref must have shape \(5,\) or \(10, 5\)"):
        lqr.plan(np.zeros(8), traj[:9], 10)


def test_control_is_bounded_and_reports_clipping():
    model = random_model(6, 2, 2, seed=7)
    im = InputMap.box(-0.2, 0.2, n_inputs=2)
    lqr = LQR(model, 100.0, 0.01, input_map=im)
    u = lqr.control(np.zeros(6), np.array([3.0, -2.0]))
    assert im.contains(u, tol=0.0) and lqr.status.clipped and lqr.status.n_clipped == 1
    u = lqr.control(np.zeros(6), np.zeros(2))
    assert not lqr.status.clipped
    np.testing.assert_allclose(u, 0.0, atol=1e-12)


def test_paper_law_leaves_the_predicted_offset():
    model = random_model(6, 3, 3, seed=8)
    y_ref = np.array([1.0, -1.0, 0.5])
    paper = LQR(model, 1.0, 0.1, law="paper")
    corrected = LQR(model, 1.0, 0.1)
    paper.plan(np.zeros(6), y_ref, 400)
    corrected.plan(np.zeros(6), y_ref, 400)
    z_ref, _ = paper.target(y_ref)
    # fixed point of z+ = A z - B K (z - z_ref)
    BK = model.B @ paper.K
    z_star = np.linalg.solve(np.eye(6) - model.A + BK, BK @ z_ref)
    np.testing.assert_allclose(paper.last_plan_info.z[-1], z_star, atol=1e-9)
    offset = np.linalg.norm(paper.last_plan_info.y_pred[-1] - y_ref)
    assert offset > 0.05
    np.testing.assert_allclose(corrected.last_plan_info.y_pred[-1], y_ref, atol=1e-9)
    z = np.ones(6)
    np.testing.assert_allclose(paper.control(z, y_ref), -paper.K @ (z - z_ref))


def test_disturbance_shifts_the_tracked_output():
    model = random_model(6, 3, 3, seed=9)
    lqr = LQR(model, 1.0, 0.1)
    z = np.arange(6.0) / 10
    y_ref, d = np.array([1.0, 0.0, 0.5]), np.array([0.1, -0.2, 0.3])
    np.testing.assert_allclose(lqr.control(z, y_ref, disturbance=d), lqr.control(z, y_ref - d))
    z_ref, u_ref = lqr.target(y_ref - d)
    np.testing.assert_allclose(lqr.control(z, y_ref, d), u_ref - lqr.K @ (z - z_ref))


def test_natural_target_on_a_delay_model():
    model = delay_model(3, p=2)
    lqr = LQR(model, 1.0, 0.1, target="natural")
    y_ref = np.array([0.4, -0.6])
    z_ref, u_ref = lqr.target(y_ref)
    np.testing.assert_allclose(z_ref, np.tile(y_ref, 4))
    np.testing.assert_allclose(z_ref, natural_z_ref(model, y_ref))
    np.testing.assert_allclose(model.A @ z_ref + model.B @ u_ref, z_ref, atol=1e-10)
    lqr.plan(np.zeros(8), y_ref, 200)
    np.testing.assert_allclose(lqr.last_plan_info.y_pred[-1], y_ref, atol=1e-8)


def test_equilibrium_target_settles_exactly_at_an_unreachable_pose_target():
    model = random_model(8, 2, 5, seed=10)
    y_ref = np.arange(5.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        lqr = LQR(model, 1.0, 0.1, target="equilibrium")
        lqr.plan(np.zeros(8), y_ref, 500)
        z_ref, _ = lqr.target(y_ref)
        best = steady_state_target(model, y_ref, method="equilibrium")
    np.testing.assert_allclose(lqr.last_plan_info.z[-1], z_ref, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(lqr.last_plan_info.y_pred[-1] - y_ref), best.output_error, rtol=1e-8)


def test_not_stabilisable_raises():
    # mode 1.2 is unstable and untouched by the input
    model = KoopmanModel(np.diag([1.2, 0.5]), np.array([[0.0], [1.0]]), np.array([[1.0, 1.0]]), dt=0.1)
    for riccati in ("auto", "doubling", "scipy"):
        with pytest.raises(KoopmpcError, match="stabilis"):
            LQR(model, 1.0, 1.0, riccati=riccati)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"R": 0.0}, "R must be positive definite"),
        ({"R": np.diag([1.0, -1.0, 1.0])}, "R must be positive definite"),
        ({"Q": np.ones(4)}, r"Q as a vector must have length 3"),
        ({"Q": np.eye(2)}, r"Q as a matrix must have shape \(3, 3\)"),
        ({"Q": -1.0}, "Q must be positive semi-definite"),
        ({"law": "textbook"}, "law must be"),
        ({"target": "somewhere"}, "target must be"),
        ({"riccati": "newton"}, "riccati must be"),
    ],
)
def test_bad_construction_arguments(kwargs, match):
    model = random_model(6, 3, 3, seed=11)
    args = {"Q": 1.0, "R": 1.0, **kwargs}
    with pytest.raises(ValueError, match=match):
        LQR(model, args.pop("Q"), args.pop("R"), **args)


def test_bad_call_arguments():
    model = random_model(6, 3, 3, seed=12)
    lqr = LQR(model, 1.0, 1.0)
    with pytest.raises(ValueError, match=r"y_ref must have shape \(3,\)"):
        lqr.control(np.zeros(6), np.zeros(4))
    with pytest.raises(ValueError, match="y_ref contains NaN"):
        lqr.plan(np.zeros(6), np.array([0.0, np.nan, 0.0]), 5)
    with pytest.raises(ValueError, match=r"z must have shape \(6,\)"):
        lqr.control(np.zeros(5), np.zeros(3))
    with pytest.raises(ValueError, match="steps"):
        lqr.plan(np.zeros(6), np.zeros(3), 0)
    with pytest.raises(ValueError, match=r"disturbance must have shape \(3,\)"):
        lqr.control(np.zeros(6), np.zeros(3), disturbance=np.zeros(2))
    with pytest.raises(ValueError, match="n_model_inputs"):
        LQR(model, 1.0, 1.0, input_map=InputMap.valves(2))


def test_step_alias_and_target_cache_are_safe():
    model = random_model(6, 3, 3, seed=13)
    lqr = LQR(model, 1.0, 0.1)
    y_ref = np.array([0.5, 0.1, -0.2])
    z = np.full(6, 0.3)
    np.testing.assert_array_equal(lqr.step(z, y_ref), lqr.control(z, y_ref))
    z_ref, u_ref = lqr.target(y_ref)
    z_ref[:] = 99.0  # the caller's copy; the cached target must not change
    np.testing.assert_allclose(lqr.target(y_ref)[0], steady_state_target(model, y_ref).z_ref)
    other = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(lqr.target(other)[1], steady_state_target(model, other).u_ref)


def test_unreachable_pose_warns_once_per_target():
    model = random_model(8, 2, 5, seed=14)
    lqr = LQR(model, 1.0, 0.1)
    with pytest.warns(NumericalWarning, match="cannot hold y_ref") as record:
        for _ in range(3):
            lqr.control(np.zeros(8), np.arange(5.0))
    assert len([w for w in record if issubclass(w.category, NumericalWarning)]) == 1


def test_status_objective_is_the_cost_to_go_of_the_rollout():
    model = random_model(6, 2, 3, seed=15)
    lqr = LQR(model, 2.0, 0.5)
    y_ref = model.C @ np.linalg.solve(np.eye(6) - model.A, model.B @ np.array([0.3, -0.2]))
    z0 = np.linspace(-1, 1, 6)
    lqr.plan(z0, y_ref, 400)
    z_ref, u_ref = lqr.target(y_ref)
    info = lqr.last_plan_info
    dz, du = info.z[:-1] - z_ref, info.u - u_ref
    cost = np.sum((dz @ model.C.T) ** 2) * 2.0 + np.sum(du**2) * 0.5
    assert lqr.status.objective == pytest.approx(cost, rel=1e-9)
    assert lqr.status.success and lqr.status.fallback is None and lqr.status.step_time_s > 0


def test_deploy_clipping_clips_the_unconstrained_rollout():
    """clip="deploy" (default): eq. optControl rolled out without bounds, then limited."""
    model = random_model(6, 2, 2, seed=3)
    im = InputMap.box([-0.5, -0.5], [0.5, 0.5])
    lqr = LQR(model, 10.0, 0.1, input_map=im)
    free = LQR(model, 10.0, 0.1)  # same gain, no bounds
    y_ref = np.array([2.0, -1.0])
    U_free = free.plan(np.zeros(6), y_ref, 80)
    U = lqr.plan(np.zeros(6), y_ref, 80)
    np.testing.assert_allclose(lqr.last_plan_info.u_unclipped, U_free, atol=1e-12)
    np.testing.assert_allclose(U, np.clip(U_free, -0.5, 0.5), atol=0.0)
    assert lqr.last_plan_info.n_clipped == int(np.any(np.abs(U_free) > 0.5, axis=1).sum()) > 0
    # the stored prediction is the model's response to the commands returned
    np.testing.assert_allclose(lqr.last_plan_info.y_pred, model.simulate(np.zeros(6), U), atol=1e-9)
    with pytest.raises(KoopmpcError, match="clip"):
        lqr.plan(np.zeros(6), y_ref, 5, clip="never")
