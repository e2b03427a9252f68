"""Lifted Kalman filter against an independent textbook filter; lost markers; steady state; noise helpers."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import scipy.linalg
from conftest import stable_matrix
from hypothesis import given, settings
from hypothesis import strategies as st

from koopmpc import Dataset, Delays, Identity, KoopmanModel, NumericalWarning
from koopmpc.errors import KoopmpcError
from koopmpc.estimation import (
    LiftedKalmanFilter,
    estimate_measurement_noise,
    estimate_process_noise,
    fill_missing_history,
)
from koopmpc.riccati import dare_residual, solve_dare


# ---------------------------------------------------------------------- the reference
def textbook_kalman(F, G, H, Q, R, x0, P0, Y, U):
    """The textbook filter, written out: predict, then correct with the finite rows of y only.

    x- = F x + G u,  P- = F P F' + Q,
    s = finite entries of y;  S = H_s P- H_s' + R_ss,  K = P- H_s' S^-1,
    x = x- + K (y_s - H_s x-),  P = (I - K H_s) P-.
    A sample without finite entries is a pure prediction.
    """
    x, P = x0.copy(), P0.copy()
    xs, Ps = [], []
    for y, u in zip(Y, U, strict=True):
        x = F @ x + G @ u
        P = F @ P @ F.T + Q
        s = np.isfinite(y)
        if s.any():
            Hs, Rs = H[s], R[np.ix_(s, s)]
            S = Hs @ P @ Hs.T + Rs
            K = P @ Hs.T @ np.linalg.inv(S)
            x = x + K @ (y[s] - Hs @ x)
            P = (np.eye(len(x)) - K @ Hs) @ P
        xs.append(x)
        Ps.append(P)
    return np.array(xs), np.array(Ps)


def augmented(A, B, C, Qz, Qd, kind):
    """The disturbance-augmented system, built independently of the library."""
    n, m = B.shape
    p = C.shape[0]
    if kind is None:
        return A, B, C, Qz
    nd = p if kind == "output" else m
    F = np.block([[A, B if kind == "input" else np.zeros((n, nd))], [np.zeros((nd, n)), np.eye(nd)]])
    G = np.vstack([B, np.zeros((nd, m))])
    H = np.hstack([C, np.eye(p) if kind == "output" else np.zeros((p, nd))])
    return F, G, H, scipy.linalg.block_diag(Qz, Qd)


@pytest.fixture
def system():
    """A known linear system (n=4, p=3, m=2) with noisy, sometimes lost, measurements."""
    rng = np.random.default_rng(7)
    n, m, p, T = 4, 2, 3, 200
    A = stable_matrix(rng, n, 0.95)
    B = rng.normal(size=(n, m))
    C = rng.normal(size=(p, n))
    L = rng.normal(size=(n, n)) * 0.1
    Q = L @ L.T + 1e-3 * np.eye(n)
    R = np.diag([0.05, 0.1, 0.02])
    U = rng.normal(size=(T, m))
    x = rng.normal(size=n)
    Y = np.empty((T, p))
    for t in range(T):
        x = A @ x + B @ U[t] + rng.multivariate_normal(np.zeros(n), Q)
        Y[t] = C @ x + rng.multivariate_normal(np.zeros(p), R)
    model = KoopmanModel(A, B, C, dt=0.1)
    return model, Q, R, U, Y


# ---------------------------------------------------------------------- textbook agreement
@pytest.mark.parametrize("kind", [None, "output", "input"])
def test_time_varying_matches_textbook(system, kind):
    model, Q, R, U, Y = system
    n, m, p = model.n_lift, model.n_inputs, model.n_outputs
    nd = {None: 0, "output": p, "input": m}[kind]
    Qd = 0.01 * np.eye(nd) if nd else None
    kf = LiftedKalmanFilter(model, Q, R, disturbance=kind, disturbance_noise=0.01 if nd else None)
    rng = np.random.default_rng(0)
    x0 = rng.normal(size=n + nd)
    P0 = 2.0 * np.eye(n + nd)
    kf.reset(x0[:n], P0=P0, d0=x0[n:] if nd else None)
    zs, ds, Ps = [], [], []
    for y, u in zip(Y, U, strict=True):
        zs.append(kf.update(y, u))
        ds.append(kf.disturbance)
        Ps.append(kf.P)
    F, G, H, Qa = augmented(model.A, model.B, model.C, Q, Qd, kind)
    x_ref, P_ref = textbook_kalman(F, G, H, Qa, R, x0, P0, Y, U)
    np.testing.assert_allclose(np.array(zs), x_ref[:, :n], rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(np.array(Ps), P_ref, rtol=1e-8, atol=1e-10)
    if nd:
        np.testing.assert_allclose(np.array(ds), x_ref[:, n:], rtol=1e-9, atol=1e-10)
    else:
        assert kf.disturbance is None


@pytest.mark.parametrize("kind", [None, "output"])
def test_missing_entries_are_dropped_rows(system, kind):
    model, Q, R, U, Y = system
    rng = np.random.default_rng(3)
    Y = Y.copy()
    Y[rng.random(Y.shape) < 0.3] = np.nan
    Y[[10, 11, 50]] = np.nan  # samples lost entirely
    n, p = model.n_lift, model.n_outputs
    nd = p if kind else 0
    kf = LiftedKalmanFilter(model, Q, R, disturbance=kind, disturbance_noise=0.01 if nd else None)
    x0, P0 = np.zeros(n + nd), np.eye(n + nd)
    kf.reset(x0[:n], P0=P0)
    states = []
    for t, (y, u) in enumerate(zip(Y, U, strict=True)):
        before = kf.state
        kf.update(y, u)
        states.append(kf.state)
        if t in (10, 11, 50):  # pure prediction
            F, G, _, _ = augmented(model.A, model.B, model.C, Q, 0.01 * np.eye(nd), kind)
            np.testing.assert_allclose(kf.state, F @ before + G @ u, rtol=1e-12, atol=1e-12)
            assert np.isnan(kf.innovation).all()
        else:
            assert np.array_equal(np.isnan(kf.innovation), np.isnan(y))
    F, G, H, Qa = augmented(model.A, model.B, model.C, Q, 0.01 * np.eye(nd) if nd else None, kind)
    x_ref, _ = textbook_kalman(F, G, H, Qa, R, x0, P0, Y, U)
    np.testing.assert_allclose(np.array(states), x_ref, rtol=1e-9, atol=1e-10)


def test_update_without_input_only_corrects(system):
    model, Q, R, _, Y = system
    kf = LiftedKalmanFilter(model, Q, R)
    kf.reset(np.zeros(model.n_lift), P0=np.eye(model.n_lift))
    z = kf.update(Y[0])  # u=None: no prediction
    C = model.C
    K = np.linalg.solve(C @ C.T + R, C).T
    np.testing.assert_allclose(z, K @ Y[0], rtol=1e-12)


# ---------------------------------------------------------------------- steady state
@pytest.mark.parametrize("kind", [None, "output"])
def test_steady_state_equals_converged_time_varying(system, kind):
    model, Q, R, U, Y = system
    n = model.n_lift
    nd = model.n_outputs if kind else 0
    tv = LiftedKalmanFilter(model, Q, R, disturbance=kind)
    ss = LiftedKalmanFilter(model, Q, R, disturbance=kind, mode="steady_state")
    tv.reset(np.ones(n), P0=10.0 * np.eye(n + nd))  # far from converged
    ss.reset(np.ones(n))
    repeat = 10 if kind else 1  # the slow disturbance mode converges over ~1000 samples
    for y, u in zip(np.tile(Y, (repeat, 1)), np.tile(U, (repeat, 1)), strict=True):
        tv.update(y, u)
        ss.update(y, u)
    # the time-varying gain and covariance have converged to the Riccati solution ...
    np.testing.assert_allclose(tv._kf.K, ss.steady_state_gain, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(tv.P, ss.P, rtol=1e-8, atol=1e-12)
    # ... and the estimates with them (the initial difference has died out)
    np.testing.assert_allclose(tv.state, ss.state, rtol=1e-8, atol=1e-9)


def test_steady_state_covariance_solves_filter_riccati(system):
    model, Q, R, _, _ = system
    ss = LiftedKalmanFilter(model, Q, R, mode="steady_state")
    P = ss.steady_state_covariance
    A, C = model.A, model.C
    # P = A P A' - A P C' (C P C' + R)^-1 C P A' + Q
    rhs = A @ P @ A.T - A @ P @ C.T @ np.linalg.solve(C @ P @ C.T + R, C @ P @ A.T) + Q
    np.testing.assert_allclose(P, rhs, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(P, scipy.linalg.solve_discrete_are(A.T, C.T, Q, R), rtol=1e-8)


def test_steady_state_missing_pattern_uses_one_off_gain(system):
    model, Q, R, U, Y = system
    ss = LiftedKalmanFilter(model, Q, R, mode="steady_state")
    P = ss.steady_state_covariance
    x = np.arange(model.n_lift, dtype=float)
    ss.reset(x)
    y = Y[5].copy()
    y[1] = np.nan
    z = ss.update(y, U[5])
    # textbook correction from the steady-state prior, rows of the lost entry dropped
    s = np.isfinite(y)
    x_prior = model.A @ x + model.B @ U[5]
    Cs = model.C[s]
    K = P @ Cs.T @ np.linalg.inv(Cs @ P @ Cs.T + R[np.ix_(s, s)])
    np.testing.assert_allclose(z, x_prior + K @ (y[s] - Cs @ x_prior), rtol=1e-11)
    np.testing.assert_allclose(ss.P, (np.eye(model.n_lift) - K @ Cs) @ P, rtol=1e-9, atol=1e-12)
    assert ss.n_cached_patterns == 1
    ss.update(y, U[6])
    assert ss.n_cached_patterns == 1  # same pattern: cached gain reused
    ss.update(np.full(model.n_outputs, np.nan), U[7])
    np.testing.assert_allclose(ss.P, P)  # pure prediction: the prior


@settings(max_examples=25, deadline=None, derandomize=True)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 12),
    k=st.integers(1, 4),
    radius=st.floats(0.2, 1.3),
)
def test_doubling_riccati_matches_scipy(seed, n, k, radius):
    rng = np.random.default_rng(seed)
    a = stable_matrix(rng, n, radius)
    b = rng.normal(size=(n, k))
    L = rng.normal(size=(n, n))
    q = L @ L.T / n + 1e-3 * np.eye(n)
    r = np.diag(rng.uniform(0.1, 2.0, k))
    X_ref = scipy.linalg.solve_discrete_are(a, b, q, r)
    X, info = solve_dare(a, b, q, r)
    assert info["method"] == "doubling" and not info["fallback"]
    np.testing.assert_allclose(X, X_ref, rtol=1e-7, atol=1e-9 * np.abs(X_ref).max())
    assert dare_residual(a, b, q, r, X) < 1e-9


def test_doubling_riccati_with_delay_structure():
    """Singular Q on shift rows (as HDMD residuals give for delay coordinates)."""
    rng = np.random.default_rng(1)
    p, d = 3, 4
    n = p * (d + 1)
    A = np.zeros((n, n))
    A[:p] = rng.normal(size=(p, n)) * 0.2
    A[p:, :-p] = np.eye(n - p)
    A *= 1.0  # a companion-like matrix, possibly unstable
    C = np.hstack([np.eye(p), np.zeros((p, n - p))])
    Q = np.zeros((n, n))
    Q[:p, :p] = 0.1 * np.eye(p)
    R = 0.01 * np.eye(p)
    P, _ = solve_dare(A.T, C.T, Q, R)
    np.testing.assert_allclose(P, scipy.linalg.solve_discrete_are(A.T, C.T, Q, R), rtol=1e-7, atol=1e-10)


# ---------------------------------------------------------------------- offset-free estimation
def test_output_disturbance_estimates_constant_bias(system):
    model, Q, R, U, _ = system
    rng = np.random.default_rng(11)
    bias = np.array([2.0, -1.0, 0.5])
    x = np.zeros(model.n_lift)
    kf = LiftedKalmanFilter(model, 1e-6, 1e-4, disturbance="output", mode="steady_state")
    kf.reset(np.zeros(model.n_lift))
    for _ in range(400):
        u = rng.normal(size=model.n_inputs)
        x = model.A @ x + model.B @ u
        kf.update(model.C @ x + bias, u)
    np.testing.assert_allclose(kf.disturbance, bias, atol=1e-3)
    np.testing.assert_allclose(kf.z, x, atol=1e-2)


# ---------------------------------------------------------------------- initialisation
def test_initialize_from_history_fills_lost_markers():
    model = KoopmanModel(np.eye(6) * 0.5, np.zeros((6, 1)), np.hstack([np.eye(2), np.zeros((2, 4))]), 0.1,
                         observables=Delays(2))
    kf = LiftedKalmanFilter(model, 0.1, 0.1)
    hist = np.array([[1.0, np.nan], [np.nan, 5.0], [3.0, np.nan]])
    z = kf.initialize_from_history(hist, P0=1.0)
    # rows oldest first -> z = [y_t; y_t-1; y_t-2]; column 0 forward-filled, column 1 back/forward-filled
    np.testing.assert_allclose(z, [3.0, 5.0, 1.0, 5.0, 1.0, 5.0])


def test_fill_missing_history_channel_without_value_takes_fallback():
    y = np.array([[np.nan, 1.0], [np.nan, np.nan]])
    np.testing.assert_allclose(fill_missing_history(y, np.array([7.0, 0.0])), [[7.0, 1.0], [7.0, 1.0]])
    with pytest.raises(KoopmpcError, match="no finite value"):
        fill_missing_history(y)


def test_initialize_from_history_all_lost_channel_uses_steady_state():
    A = np.diag([0.5, 0.8])
    B = np.array([[1.0], [2.0]])
    model = KoopmanModel(A, B, np.eye(2), 0.1, observables=Identity())
    kf = LiftedKalmanFilter(model, 0.1, 0.1, mode="steady_state")
    with pytest.warns(NumericalWarning, match="steady-state output"):
        z = kf.initialize_from_history(np.array([[1.0, np.nan]]), np.array([[0.2]]))
    np.testing.assert_allclose(z, [1.0, 2.0 * 0.2 / 0.2])


def test_initialize_from_history_uses_a_given_fallback_output_without_warning():
    A = np.diag([1.0, 0.8])  # an eigenvalue at 1: the steady-state output is not defined
    model = KoopmanModel(A, np.array([[0.0], [2.0]]), np.eye(2), 0.1, observables=Identity())
    kf = LiftedKalmanFilter(model, 0.1, 0.1, mode="steady_state")
    with warnings.catch_warnings():
        warnings.simplefilter("error", NumericalWarning)
        z = kf.initialize_from_history(np.array([[np.nan, 3.0]]), np.array([[0.2]]), fallback_output=[-4.0, 0.0])
    np.testing.assert_allclose(z, [-4.0, 3.0])
    with pytest.raises(KoopmpcError, match="fallback_output"):
        kf.initialize_from_history(np.array([[np.nan, 3.0]]), fallback_output=[1.0, 2.0, 3.0])


def test_divergence_is_reported_not_silent():
    model = KoopmanModel(np.diag([1e200, 0.5]), np.zeros((2, 1)), np.eye(2), 0.1)
    kf = LiftedKalmanFilter(model, 0.0, 1.0)
    kf.reset(np.array([1e200, 0.0]), P0=1.0)
    with pytest.warns(NumericalWarning, match="no longer finite"), np.errstate(all="ignore"):
        for _ in range(3):
            kf.update(np.array([np.nan, 0.0]), np.zeros(1))


# ---------------------------------------------------------------------- errors
def test_bad_arguments_name_themselves(system):
    model, Q, R, _, _ = system
    with pytest.raises(KoopmpcError, match="measurement_noise"):
        LiftedKalmanFilter(model, Q, np.zeros((3, 3)))
    with pytest.raises(KoopmpcError, match="process_noise"):
        LiftedKalmanFilter(model, np.ones(3), R)
    with pytest.raises(KoopmpcError, match="mode"):
        LiftedKalmanFilter(model, Q, R, mode="fast")
    with pytest.raises(KoopmpcError, match="disturbance"):
        LiftedKalmanFilter(model, Q, R, disturbance="state")
    with pytest.raises(KoopmpcError, match="model must have A, B and C"):
        LiftedKalmanFilter(object(), Q, R)
    kf = LiftedKalmanFilter(model, Q, R)
    with pytest.raises(KoopmpcError, match="reset"):
        kf.update(np.zeros(3), np.zeros(2))
    kf.reset(np.zeros(4))
    with pytest.raises(KoopmpcError, match=r"y must have shape"):
        kf.update(np.zeros(4), np.zeros(2))
    with pytest.raises(KoopmpcError, match=r"u must have shape"):
        kf.update(np.zeros(3), np.zeros(3))
    with pytest.raises(KoopmpcError, match="d0"):
        kf.reset(np.zeros(4), d0=np.zeros(3))
    with pytest.raises(KoopmpcError, match="z0"):
        kf.reset(np.zeros(5))


# ---------------------------------------------------------------------- noise helpers
def test_estimate_process_noise_recovers_known_covariance():
    rng = np.random.default_rng(5)
    n, m, T = 3, 1, 20000
    A = stable_matrix(rng, n, 0.9)
    B = rng.normal(size=(n, m))
    L = rng.normal(size=(n, n)) * 0.3
    Q_true = L @ L.T + 0.01 * np.eye(n)
    U = rng.normal(size=(T, m))
    W = rng.multivariate_normal(np.zeros(n), Q_true, size=T)
    Y = np.zeros((T, n))
    for t in range(T - 1):
        Y[t + 1] = A @ Y[t] + B @ U[t] + W[t]
    data = Dataset(Y, U, dt=0.1)
    model = KoopmanModel(A, B, np.eye(n), 0.1, observables=Identity())
    Q = estimate_process_noise(model, data)
    np.testing.assert_allclose(Q, Q_true, atol=0.05 * np.abs(Q_true).max())


def test_estimate_process_noise_is_zero_on_delay_shift_rows():
    rng = np.random.default_rng(6)
    T = 500
    y = np.cumsum(rng.normal(size=(T, 2)), axis=0) * 0.1
    u = rng.normal(size=(T, 1))
    data = Dataset(y, u, dt=0.1)
    obs = Delays(2)
    n = obs.n_features(2, 1)
    A = np.zeros((n, n))
    A[:2, :2] = np.eye(2)
    A[2:, :-2] = np.eye(n - 2)  # exact shift
    model = KoopmanModel(A, np.zeros((n, 1)), np.eye(2, n), 0.1, observables=obs)
    Q = estimate_process_noise(model, data)
    assert Q.shape == (n, n)
    np.testing.assert_allclose(Q[2:, :], 0.0, atol=1e-24)
    assert np.all(np.linalg.eigvalsh(Q) > -1e-12)


@pytest.mark.parametrize("order", [2, 3, 6])
def test_estimate_measurement_noise_from_smooth_motion(order):
    rng = np.random.default_rng(8)
    T, dt = 6000, 1 / 30
    t = np.arange(T) * dt
    sigma = np.array([0.1, 0.5, 0.02])
    clean = np.column_stack([20 * np.sin(2 * np.pi * 0.05 * t), 5 * np.cos(2 * np.pi * 0.1 * t), np.zeros(T)])
    y = clean + sigma * rng.standard_normal((T, 3))
    y[rng.random(y.shape) < 0.05] = np.nan  # lost markers are skipped
    var = estimate_measurement_noise(Dataset(y, np.zeros((T, 1)), dt), order=order)
    np.testing.assert_allclose(var, sigma**2, rtol=0.12)


def test_estimate_measurement_noise_robust_to_steps():
    rng = np.random.default_rng(9)
    T = 6000
    steps = np.repeat(rng.uniform(-50, 50, size=T // 100), 100)  # jumps every 100 samples
    y = (steps + 0.1 * rng.standard_normal(T))[:, None]
    data = Dataset(y, np.zeros((T, 1)), 1 / 30)
    robust = estimate_measurement_noise(data, order=2)
    plain = estimate_measurement_noise(data, order=2, robust=False)
    np.testing.assert_allclose(robust, 0.01, rtol=0.2)  # 2% of samples hold a jump
    assert plain > 10 * robust  # the jumps spoil the plain variance


def test_estimate_measurement_noise_floor_for_clean_data():
    data = Dataset(np.ones((50, 2)), np.zeros((50, 1)), 0.1)
    np.testing.assert_allclose(estimate_measurement_noise(data, floor=1e-6), 1e-6)


def test_from_data_builds_a_working_filter():
    rng = np.random.default_rng(10)
    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    B = np.array([[0.0], [1.0]])
    T = 3000
    U = rng.normal(size=(T, 1))
    X = np.zeros((T, 2))
    for t in range(T - 1):
        X[t + 1] = A @ X[t] + B @ U[t] + 0.05 * rng.standard_normal(2)
    data = Dataset(X + 0.01 * rng.standard_normal(X.shape), U, 0.1)
    model = KoopmanModel(A, B, np.eye(2), 0.1, observables=Identity())
    kf = LiftedKalmanFilter.from_data(model, data, mode="steady_state")
    assert kf.P.shape == (2, 2)
    kf.initialize_from_history(data.y[:1])
    for t in range(1, 200):
        kf.update(data.y[t], U[t - 1])
    assert np.linalg.norm(kf.z - X[199]) < 0.1


@pytest.mark.parametrize("n_lost", [1, 3, 5])
def test_steady_state_lost_markers_equal_the_gain_of_the_finite_entries(n_lost):
    """Up to p/2 lost: the block-inverse correction; more: the cached gain; both are K_s = P H_s' S_ss^-1."""
    rng = np.random.default_rng(7)
    n, p = 4, 6
    A = 0.9 * np.linalg.qr(rng.normal(size=(n, n)))[0]
    model = KoopmanModel(A, rng.normal(size=(n, 2)), rng.normal(size=(p, n)), dt=1.0)
    kf = LiftedKalmanFilter(model, 0.1, np.linspace(0.1, 0.6, p), disturbance="output", mode="steady_state")
    x0 = rng.normal(size=n)
    kf.reset(x0, d0=np.full(p, 0.2))
    y = rng.normal(size=p)
    lost = rng.choice(p, size=n_lost, replace=False)
    y[lost] = np.nan
    u = rng.normal(size=2)
    z = kf.update(y, u)
    # reference: the textbook correction with the finite rows only
    P = kf.steady_state_covariance
    H = np.hstack([model.C, np.eye(p)])
    s = np.isfinite(y)
    x_prior = np.concatenate([A @ x0 + model.B @ u, np.full(p, 0.2)])
    S = H[s] @ P @ H[s].T + np.diag(np.linspace(0.1, 0.6, p))[np.ix_(s, s)]
    x_post = x_prior + P @ H[s].T @ np.linalg.solve(S, y[s] - H[s] @ x_prior)
    np.testing.assert_allclose(z, x_post[:n], atol=1e-10)
    np.testing.assert_allclose(kf.disturbance, x_post[n:], atol=1e-10)
