"""Reduction methods of koopmpc.spectral.reduce against known truth (exact LTI systems)."""

import warnings

import numpy as np
import pytest
from conftest import simulate_lti, stable_matrix

from koopmpc import Dataset, Delays, Identity, KoopmanModel, KoopmpcError, NumericalWarning, fit_hdmd
from koopmpc.metrics import reconstruct
from koopmpc.observables import Affine, Projected, observable_from_config
from koopmpc.spectral import reduce, reduced_modes, spectrum
from koopmpc.spectral.balanced import marginal_split

DT = 0.1
N_TRUE, P_OUT, M_IN, N_DELAYS = 4, 2, 1, 2


def sorted_eigs(A):
    lam = np.linalg.eigvals(A)
    return lam[np.lexsort((lam.imag, lam.real))]


def make_delay_system(n_delays):
    """A 4-state, 2-output, 1-input LTI system and its exact Hankel DMD with ``n_delays`` output and input delays."""
    rng = np.random.default_rng(3)
    A = stable_matrix(rng, N_TRUE, 0.9)
    B, C = rng.normal(size=(N_TRUE, M_IN)), rng.normal(size=(P_OUT, N_TRUE))
    u = rng.normal(size=(700, M_IN))
    y = simulate_lti(A, B, u) @ C.T  # from rest: every lifted state is reachable
    data = Dataset(y, u, DT)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)  # defective shift blocks, rank deficiency
        model = fit_hdmd(data, Delays(n_delays, input_delays=n_delays))
    return A, B, C, data, model


@pytest.fixture(scope="module")
def delay_system():
    """With one delay ``z = [y_t; y_{t-1}; u_{t-1}]`` (5 features) holds the 4 states and one input slot."""
    return make_delay_system(1)


def _one_step(model, data):
    """One-step predictions of every snapshot pair (rows) and the measured next outputs."""
    chunk = next(model.observables.snapshot_chunks(data))
    return (chunk.Z @ model.A.T + chunk.U @ model.B.T) @ model.C.T, chunk.Y_next


def test_the_fixture_is_exact(delay_system):
    _, _, _, data, model = delay_system
    pred, y_next = _one_step(model, data)
    np.testing.assert_allclose(pred, y_next, atol=1e-9 * np.abs(y_next).max())


@pytest.mark.parametrize("method", ["modes", "balanced"])
def test_io_methods_reduce_to_the_true_order(delay_system, method):
    """Modes (ranked by |lambda|: the input shift's modes are at 0) and balanced truncation find the 4 true
    states of the 5-dimensional delay model (the fifth, the input slot, has eigenvalue 0)."""
    A, _, _, data, model = delay_system
    options = {"by": "magnitude"} if method == "modes" else {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        reduced = reduce(model, N_TRUE, data, method=method, **options)
    assert reduced.n_lift == N_TRUE and isinstance(reduced.observables, Projected)
    np.testing.assert_allclose(sorted_eigs(reduced.A), sorted_eigs(A), atol=1e-8)
    pred, y_next = _one_step(reduced, data)
    np.testing.assert_allclose(pred, y_next, atol=1e-8 * np.abs(y_next).max())
    # the Koopman reading is recorded with the model
    got = np.array([complex(*z) for z in reduced.fit_info["eigenvalues"]])
    np.testing.assert_allclose(np.sort_complex(got), np.sort_complex(np.linalg.eigvals(A)), atol=1e-8)


def test_pod_reduces_to_the_dimension_of_the_data():
    """With two delays the lifted space has 8 features but the data span only the 4 true states and the 2
    input slots: POD to 6 states is exact, its eigenvalues the true ones plus the input shift's zeros
    (a Jordan block: those are accurate only to about sqrt(eps))."""
    A, _, _, data, model = make_delay_system(2)
    reduced = reduce(model, N_TRUE + 2 * M_IN, data, method="pod")
    lam = sorted_eigs(reduced.A)
    nonzero = lam[np.abs(lam) > 1e-3]
    np.testing.assert_allclose(nonzero, sorted_eigs(A), atol=1e-8)
    assert np.abs(lam[np.abs(lam) <= 1e-3]).max() < 1e-6 and lam.size - nonzero.size == 2
    pred, y_next = _one_step(reduced, data)
    np.testing.assert_allclose(pred, y_next, atol=1e-8 * np.abs(y_next).max())


def test_pod_of_an_autonomous_delay_model_is_its_true_order():
    """Without inputs the delay-embedded states live in the range of the observability matrix (n dims)."""
    rng = np.random.default_rng(5)
    A = stable_matrix(rng, 3, 0.95)
    C = rng.normal(size=(1, 3))
    x = simulate_lti(A, np.zeros((3, 1)), np.zeros((400, 1)), rng.normal(size=3))
    data = Dataset(x @ C.T, np.zeros((400, 1)), DT)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)  # no input excitation: rank deficient
        model = fit_hdmd(data, Delays(5))
    reduced = reduce(model, 3, data, method="pod")
    np.testing.assert_allclose(sorted_eigs(reduced.A), sorted_eigs(A), atol=1e-8)
    _, y_red = reconstruct(reduced, data.head(100), start=5)
    np.testing.assert_allclose(y_red, data.y[5:100], atol=1e-8 * np.abs(data.y).max())


@pytest.fixture(scope="module")
def generic_system():
    """A generic 6-state model (every Gramian full rank) identified exactly with Identity observables."""
    rng = np.random.default_rng(8)
    A = stable_matrix(rng, 6, 0.9)
    B = rng.normal(size=(6, 2))
    u = rng.normal(size=(300, 2))
    x = simulate_lti(A, B, u, rng.normal(size=6))
    data = Dataset(x, u, DT)
    return A, data, fit_hdmd(data, Identity())


@pytest.mark.parametrize("method", ["modes", "pod", "balanced"])
def test_keeping_every_state_gives_the_full_model_back(generic_system, method):
    A, data, model = generic_system
    reduced = reduce(model, 6, data, method=method)
    np.testing.assert_allclose(sorted_eigs(reduced.A), sorted_eigs(A), atol=1e-9)
    for red_pred, full_pred in zip(_one_step(reduced, data), _one_step(model, data)):
        np.testing.assert_allclose(red_pred, full_pred, atol=1e-8 * np.abs(full_pred).max())
    # the same input-output map: impulse responses C A^k B
    for k in range(5):
        np.testing.assert_allclose(reduced.C @ np.linalg.matrix_power(reduced.A, k) @ reduced.B,
                                   model.C @ np.linalg.matrix_power(model.A, k) @ model.B, atol=1e-9)


@pytest.mark.parametrize("method", ["modes", "pod", "balanced"])
def test_reduced_models_round_trip_through_save_and_load(delay_system, method, tmp_path):
    _, _, _, data, model = delay_system
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        reduced = reduce(model, N_TRUE, data, method=method)
    loaded = KoopmanModel.load(reduced.save(tmp_path / f"{method}.npz"))
    np.testing.assert_array_equal(loaded.A, reduced.A)
    np.testing.assert_array_equal(loaded.C, reduced.C)
    assert loaded.observables == reduced.observables
    assert loaded.fit_info == reduced.fit_info
    hist_y, hist_u = data.y[:10], data.u[:9]
    np.testing.assert_array_equal(loaded.lift(hist_y, hist_u), reduced.lift(hist_y, hist_u))


def test_balanced_keeps_the_steady_state_gain_and_marginal_modes():
    """An integrator-like mode (eigenvalue 1) is kept exactly; the stable part's DC gain is kept to the
    Hankel-singular-value bound."""
    rng = np.random.default_rng(2)
    A = np.zeros((5, 5))
    A[0, 0] = 1.0
    A[1:, 1:] = stable_matrix(rng, 4, 0.8)
    B, C = rng.normal(size=(5, 1)), rng.normal(size=(2, 5))
    model = KoopmanModel(A, B, C, DT)
    T11, T22, *_ = marginal_split(A)
    assert T11.shape == (1, 1) and T11[0, 0] == pytest.approx(1.0)
    reduced = reduce(model, 3, method="balanced")
    assert np.isclose(np.linalg.eigvals(reduced.A), 1.0, atol=1e-12).sum() == 1
    assert reduced.fit_info["n_marginal"] == 1 and reduced.fit_info["error_bound"] > 0
    with pytest.raises(KoopmpcError, match="marginal"):
        reduce(KoopmanModel(np.eye(2), np.ones((2, 1)), np.ones((1, 2)), DT), 1, method="balanced")


def test_reduced_modes_map_to_the_outputs(generic_system):
    A, data, model = generic_system
    reduced = reduce(model, 6, data, method="balanced")
    lam, Y = reduced_modes(reduced)
    assert Y.shape == (model.n_outputs, 6)
    # every mode in marker space is C times an eigenvector of the full A: A x = lam x for x = C^-1 y
    for i in range(6):
        x = np.linalg.solve(model.C, Y[:, i])
        np.testing.assert_allclose(A @ x, lam[i] * x, atol=1e-8 * np.abs(x).max())


def test_affine_fit_makes_the_offset_one_exact_mode():
    rng = np.random.default_rng(4)
    A = stable_matrix(rng, 3, 0.9)
    B, c = rng.normal(size=(3, 1)), np.array([5.0, -2.0, 1.0])
    u = rng.normal(size=(300, 1))
    x = np.zeros((300, 3))
    for t in range(299):
        x[t + 1] = A @ x[t] + B @ u[t] + c
    data = Dataset(x, u, DT)
    model = fit_hdmd(data, Identity(), affine=True)
    assert model.observables == Affine(Identity())
    np.testing.assert_allclose(model.A[:3, :3], A, atol=1e-9)
    np.testing.assert_allclose(model.A[:3, 3], c, atol=1e-8)
    np.testing.assert_array_equal(model.A[3], [0.0, 0.0, 0.0, 1.0])
    lam = spectrum(model).eigenvalues
    assert np.sum(lam == 1.0) == 1 and np.abs(lam[1:]).max() < 0.95
    # without the constant the offset is smeared: the plain fit cannot represent it exactly
    plain = fit_hdmd(data, Identity())
    assert np.abs(plain.A - A).max() > 1e-3
    # the POD of an affine model keeps the constant as one exact state
    red = reduce(model, 4, data, method="pod")
    assert np.sum(np.isclose(np.linalg.eigvals(red.A), 1.0, atol=1e-12)) == 1
    assert red.lift(data.y[7])[0] == 1.0  # the constant state, exactly


def test_affine_observable_config_and_shift_structure():
    obs = Affine(Delays(2, input_delays=1))
    assert observable_from_config(obs.to_config()) == obs
    s = obs.shift_structure(2, 1)
    n = obs.n_features(2, 1)
    assert n == 2 * 3 + 1 + 1 and s[-1] == n - 1
    assert s[6] == n  # the newest input slot is u_t, one place further than in the base
    with pytest.raises(KoopmpcError, match="Affine"):
        Affine(obs)


def test_projected_equality_compares_the_projection():
    a = Projected(Delays(1), np.eye(2, 4))
    b = Projected(Delays(1), np.eye(2, 4) * 2.0)
    assert a != b and a == Projected(Delays(1), np.eye(2, 4)) and hash(a) == hash(Projected(Delays(1), np.eye(2, 4)))
    assert len({a, b}) == 2


def test_bad_method_arguments_raise(delay_system):
    _, _, _, data, model = delay_system
    with pytest.raises(KoopmpcError, match="method"):
        reduce(model, 3, data, method="nope")
    with pytest.raises(KoopmpcError, match="needs data"):
        reduce(model, 3, method="pod")
    with pytest.raises(KoopmpcError, match="steady_state"):
        reduce(model, 3, data, steady_state=True)


def test_tradeoff_step_with_and_without_the_closed_loop(tmp_path):
    from types import SimpleNamespace

    from koopmpc.experiments.context import ReducedModels, StudyContext
    from koopmpc.experiments.reduction_study import run_tradeoff

    ctx = StudyContext(config=SimpleNamespace(mode_counts=(16, 7)), out=tmp_path)
    one_step = {"full": 0.2, "16": 17.0, "7": 17.0, "balanced16": 0.6, "balanced7": 1.7}
    reduction = ReducedModels(models={}, control_models={}, one_step_rmse_mm=one_step,
                              n_lift={"full": 495, "16": 16, "7": 7, "balanced16": 16, "balanced7": 7})
    without = run_tradeoff(ctx, reduction)  # a run with the closed loop off
    rows = {r["key"]: r for r in without.summary["reduction_tradeoff"]}
    assert (tmp_path / "reduction_tradeoff.png").is_file()
    assert rows["balanced16"]["one_step_mm"] == 0.6 and rows["16"]["method"] == "modes (paper)"
    assert all(r["closed_loop_mm"] is None for r in rows.values())
    assert "closed loop did not run" in without.report
    assert "not reproduced" in without.report and "**reproduced**" in without.report
    closed_loop_by_model = {
        "full": {"n_lift": 495, "steady_state_mm": {"static": 1.0, "transient": 3.0}, "rms_mm": 4.0,
                 "step_us": 800.0},
        "balanced16": {"n_lift": 16, "steady_state_mm": 0.5, "rms_mm": 4.5, "step_us": 300.0}}
    with_cl = run_tradeoff(ctx, reduction, closed_loop_by_model)
    rows = {r["key"]: r for r in with_cl.summary["reduction_tradeoff"]}
    assert rows["full"]["closed_loop_mm"] == 2.0  # the mean over the poses
    assert rows["balanced16"]["step_us"] == 300.0 and rows["7"]["closed_loop_mm"] is None
    assert "closed loop did not run" not in with_cl.report


def test_pod_with_steady_states_keeps_the_steady_state_gain():
    """An affine system reduced to 3 of its 5 lifted states by POD with steady_state=True holds every steady
    state of the full model exactly (one-sided interpolation at z = 1), plain POD does not."""
    rng = np.random.default_rng(6)
    A = stable_matrix(rng, 4, 0.9)
    B, c = rng.normal(size=(4, 1)), rng.normal(size=4)
    u = rng.normal(size=(400, 1))
    x = np.zeros((400, 4))
    for t in range(399):
        x[t + 1] = A @ x[t] + B @ u[t] + c
    model = fit_hdmd(Dataset(x, u, DT), Identity(), affine=True)
    data = Dataset(x, u, DT)

    def steady_output(m, u0):
        # the constant state is the first (pod) or last (full) coordinate; solve with it pinned to 1
        Am, Bm = np.asarray(m.A), np.asarray(m.B)
        k = 0 if isinstance(m.observables, Projected) else m.n_lift - 1
        rest = np.delete(np.arange(m.n_lift), k)
        w = np.linalg.solve(np.eye(rest.size) - Am[np.ix_(rest, rest)], Am[rest, k] + Bm[rest] @ u0)
        z = np.zeros(m.n_lift)
        z[k], z[rest] = 1.0, w
        return np.asarray(m.C) @ z

    kept = reduce(model, 3, data, method="pod", steady_state=True)
    plain = reduce(model, 3, data, method="pod")
    assert kept.fit_info["steady_state"] and not plain.fit_info["steady_state"]
    for u0 in (np.array([-1.0]), np.array([0.3]), np.array([2.0])):
        full_y = steady_output(model, u0)
        np.testing.assert_allclose(steady_output(kept, u0), full_y, atol=1e-9 * np.abs(full_y).max())
    assert np.abs(steady_output(plain, np.array([2.0])) - steady_output(model, np.array([2.0]))).max() > 1e-6
