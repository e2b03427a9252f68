"""Steady-state targets: the fixed-point equations of the lifted model, against exact systems."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from conftest import stable_matrix
from hypothesis import given, settings
from hypothesis import strategies as st

from koopmpc import Delays, KoopmanModel, NumericalWarning
from koopmpc.control import InputMap, SteadyStateSolver, natural_z_ref, steady_state_target
from koopmpc.observables import Projected


def random_model(n: int, m: int, p: int, seed: int, radius: float = 0.9) -> KoopmanModel:
    rng = np.random.default_rng(seed)
    A = stable_matrix(rng, n, radius)
    return KoopmanModel(A, rng.normal(size=(n, m)), rng.normal(size=(p, n)), dt=0.05)


def delay_model(n_delays: int, input_delays: int = 0, p: int = 2, seed: int = 0) -> KoopmanModel:
    """An exact system in delay coordinates: y+ = sum_k a_k y_{t-k} + b u_t + sum_j e_j u_{t-j}."""
    rng = np.random.default_rng(seed)
    obs = Delays(n_delays, input_delays)
    m = p
    n = obs.n_features(p, m)
    A = np.zeros((n, n))
    B = np.zeros((n, m))
    for k in range(n_delays + 1):
        A[:p, k * p : (k + 1) * p] = 0.3 / (k + 1) * np.eye(p) + 0.05 * rng.normal(size=(p, p))
    for k in range(1, n_delays + 1):  # shift of the output slots
        A[k * p : (k + 1) * p, (k - 1) * p : k * p] = np.eye(p)
    B[:p] = np.eye(p) + 0.1 * rng.normal(size=(p, m))
    base = (n_delays + 1) * p
    if input_delays:
        A[:p, base : base + m] = 0.2 * rng.normal(size=(p, m))
        B[base : base + m] = np.eye(m)  # newest input slot is u_t
        for k in range(2, input_delays + 1):
            A[base + (k - 1) * m : base + k * m, base + (k - 2) * m : base + (k - 1) * m] = np.eye(m)
    C = np.zeros((p, n))
    C[:, :p] = np.eye(p)
    return KoopmanModel(A, B, C, dt=0.05, observables=obs)


def fixed_point_residual(model, z, model_u, y_ref):
    return (
        np.linalg.norm(z - model.A @ z - model.B @ model_u),
        np.linalg.norm(model.C @ z - y_ref),
    )


def test_square_system_target_is_exact_fixed_point():
    model = random_model(6, 3, 3, seed=1)
    y_ref = np.array([1.0, -2.0, 0.5])
    ss = steady_state_target(model, y_ref)
    dyn, out = fixed_point_residual(model, ss.z_ref, ss.u_ref, y_ref)
    assert dyn < 1e-10 and out < 1e-10
    assert ss.reachable and ss.residual < 1e-10
    assert ss.z_ref.shape == (6,) and ss.u_ref.shape == (3,)


def test_overdetermined_reachable_pose_recovers_the_input():
    model = random_model(10, 2, 5, seed=2)
    u_s = np.array([0.4, 0.7])
    z_s = np.linalg.solve(np.eye(10) - model.A, model.B @ u_s)
    y_ref = model.C @ z_s
    with warnings.catch_warnings():
        warnings.simplefilter("error", NumericalWarning)
        ss = steady_state_target(model, y_ref)
    np.testing.assert_allclose(ss.u_ref, u_s, atol=1e-9)
    np.testing.assert_allclose(ss.z_ref, z_s, atol=1e-9)
    assert ss.reachable


def test_unreachable_pose_is_flagged_and_least_squares():
    model = random_model(8, 2, 5, seed=3)
    y_ref = np.arange(5.0)
    with pytest.warns(NumericalWarning, match="cannot hold y_ref"):
        ss = steady_state_target(model, y_ref)
    assert not ss.reachable
    # independent least-squares solution of the stacked system
    n, m, p = 8, 2, 5
    G = np.block([[np.eye(n) - model.A, -model.B], [model.C, np.zeros((p, m))]])
    x, *_ = np.linalg.lstsq(G, np.concatenate([np.zeros(n), y_ref]), rcond=None)
    np.testing.assert_allclose(np.concatenate([ss.z_ref, ss.u_ref]), x, atol=1e-9)
    np.testing.assert_allclose(ss.residual, np.linalg.norm(G @ x - np.r_[np.zeros(n), y_ref]), rtol=1e-9)
    assert ss.output_error <= ss.residual + 1e-12


def test_given_u_ref_solves_for_z_only():
    model = random_model(6, 3, 3, seed=4)
    u_s = np.array([0.1, 0.2, 0.3])
    z_s = np.linalg.solve(np.eye(6) - model.A, model.B @ u_s)
    ss = steady_state_target(model, model.C @ z_s, u_ref=u_s)
    np.testing.assert_array_equal(ss.u_ref, u_s)
    np.testing.assert_allclose(ss.z_ref, z_s, atol=1e-10)
    assert ss.reachable


def test_solver_is_reusable_and_matches_one_off_function():
    model = random_model(6, 3, 3, seed=5)
    solver = SteadyStateSolver(model)
    for k in range(3):
        y_ref = np.full(3, float(k))
        a = solver.solve(y_ref)
        b = steady_state_target(model, y_ref)
        np.testing.assert_allclose(a.z_ref, b.z_ref)
        np.testing.assert_allclose(a.u_ref, b.u_ref)


def test_six_input_model_substitutes_exhaust_exactly():
    """A model identified on inlets and exhausts: the target holds with v = 1 - u."""
    model = random_model(6, 6, 3, seed=6)
    im = InputMap.valves()
    y_ref = np.array([0.3, -0.1, 0.2])
    ss = steady_state_target(model, y_ref, input_map=im)
    assert ss.u_ref.shape == (3,)
    dyn, out = fixed_point_residual(model, ss.z_ref, im.plant_inputs(ss.u_ref), y_ref)
    assert dyn < 1e-10 and out < 1e-10


def test_natural_target_repeats_the_pose_and_is_a_fixed_point():
    model = delay_model(2)
    y_ref = np.array([0.7, -0.4])
    z_nat = natural_z_ref(model, y_ref)
    np.testing.assert_array_equal(z_nat, np.tile(y_ref, 3))
    # with as many inputs as outputs the steady state is unique, so both targets agree
    ss = steady_state_target(model, y_ref)
    np.testing.assert_allclose(ss.z_ref, z_nat, atol=1e-10)


def test_natural_target_with_input_delays_holds_the_steady_input():
    model = delay_model(1, input_delays=2)
    y_ref = np.array([0.2, 0.5])
    ss = steady_state_target(model, y_ref)
    z_nat = natural_z_ref(model, y_ref)
    np.testing.assert_allclose(z_nat, np.r_[y_ref, y_ref, ss.u_ref, ss.u_ref], atol=1e-12)
    np.testing.assert_allclose(z_nat, ss.z_ref, atol=1e-10)
    u_given = np.array([1.0, 2.0])
    np.testing.assert_allclose(natural_z_ref(model, y_ref, u_ref=u_given)[4:], np.r_[u_given, u_given])


def test_natural_target_of_a_projected_model_lifts_through_the_projection():
    full = delay_model(2)
    rng = np.random.default_rng(7)
    T = np.linalg.qr(rng.normal(size=(6, 6)))[0]  # invertible change of coordinates z' = T z
    obs = Projected(full.observables, T)
    reduced = KoopmanModel(T @ full.A @ T.T, T @ full.B, full.C @ T.T, dt=full.dt, observables=obs)
    y_ref = np.array([0.1, 0.3])
    np.testing.assert_allclose(natural_z_ref(reduced, y_ref), T @ np.tile(y_ref, 3), atol=1e-12)


@pytest.mark.parametrize(
    ("y_ref", "match"),
    [
        (np.zeros(2), r"y_ref must have shape \(3,\)"),
        (np.array([0.0, np.nan, 1.0]), "y_ref contains NaN"),
        (np.zeros((3, 1)), "y_ref must have 1 dimension"),
    ],
)
def test_bad_y_ref_raises(y_ref, match):
    model = random_model(6, 3, 3, seed=8)
    with pytest.raises(ValueError, match=match):
        steady_state_target(model, y_ref)


def test_bad_arguments_raise():
    model = random_model(6, 3, 3, seed=9)
    with pytest.raises(ValueError, match=r"u_ref must have shape \(3,\)"):
        steady_state_target(model, np.zeros(3), u_ref=np.zeros(2))
    with pytest.raises(ValueError, match="tol"):
        SteadyStateSolver(model, tol=-1.0)
    with pytest.raises(ValueError, match="n_model_inputs"):
        SteadyStateSolver(random_model(6, 4, 3, seed=9), input_map=InputMap.valves())
    with pytest.raises(ValueError, match="observables"):
        natural_z_ref(model, np.zeros(3))


def test_equilibrium_method_holds_the_dynamics_exactly():
    model = random_model(8, 2, 5, seed=10)
    y_ref = np.arange(5.0)
    with pytest.warns(NumericalWarning):
        ss = steady_state_target(model, y_ref, method="equilibrium")
    dyn, out = fixed_point_residual(model, ss.z_ref, ss.u_ref, y_ref)
    assert dyn < 1e-10
    # independent: equilibria z = (I - A)^{-1} B u, best u by least squares on the output
    S = model.C @ np.linalg.solve(np.eye(8) - model.A, model.B)
    u_best = np.linalg.lstsq(S, y_ref, rcond=None)[0]
    np.testing.assert_allclose(ss.u_ref, u_best, atol=1e-9)
    np.testing.assert_allclose(out, np.linalg.norm(S @ u_best - y_ref), rtol=1e-9)
    # with a given u_ref the equilibrium is (I - A)^{-1} B u_ref, however far y_ref is
    with pytest.warns(NumericalWarning):
        ss_u = steady_state_target(model, y_ref, u_ref=np.ones(2), method="equilibrium")
    np.testing.assert_allclose(ss_u.z_ref, np.linalg.solve(np.eye(8) - model.A, model.B @ np.ones(2)))


@pytest.mark.parametrize("method", ["least_squares", "equilibrium"])
def test_methods_agree_on_reachable_poses_with_valves(method):
    model = random_model(10, 6, 5, seed=12)
    im = InputMap.valves()
    u_s = np.array([0.4, 0.5, 0.6])
    z_s = np.linalg.solve(np.eye(10) - model.A, model.B @ im.plant_inputs(u_s))
    ss = steady_state_target(model, model.C @ z_s, input_map=im, method=method)
    np.testing.assert_allclose(ss.u_ref, u_s, atol=1e-9)
    assert ss.reachable


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 8), m=st.integers(1, 3))
def test_property_target_of_a_held_pose_is_a_fixed_point(seed, n, m):
    """Any pose the model holds (y = C (I - A)^{-1} B u) gets a target with zero residual."""
    model = random_model(n, m, 2, seed=seed, radius=0.95)
    u_s = np.random.default_rng(seed).uniform(-1, 1, m)
    y_ref = model.C @ np.linalg.solve(np.eye(n) - model.A, model.B @ u_s)
    ss = steady_state_target(model, y_ref)
    dyn, out = fixed_point_residual(model, ss.z_ref, ss.u_ref, y_ref)
    scale = max(1.0, np.linalg.norm(y_ref), np.linalg.norm(ss.z_ref))
    assert dyn <= 1e-8 * scale and out <= 1e-8 * scale
    assert ss.reachable
