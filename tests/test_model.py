import numpy as np
import pytest
from conftest import stable_matrix

from koopmpc import Dataset, Delays, KoopmanModel, KoopmpcError, ModelFileError, fit_hdmd
from koopmpc.metrics import one_step_error, reconstruct


def small_model():
    rng = np.random.default_rng(0)
    return KoopmanModel(stable_matrix(rng, 3), rng.normal(size=(3, 1)), np.eye(3)[:2], dt=0.1)


def test_simulate_first_row_is_C_z0_and_matches_loop():
    m = small_model()
    z0 = np.array([1.0, -1.0, 0.5])
    U = np.linspace(0, 1, 6)[:, None]
    Y = m.simulate(z0, U)
    assert Y.shape == (7, 2)
    np.testing.assert_allclose(Y[0], m.C @ z0)
    z = z0
    for t in range(6):
        z = m.step(z, U[t])
    np.testing.assert_allclose(Y[-1], m.C @ z)


@pytest.mark.parametrize(
    "args, word",
    [
        ((np.zeros((3, 2)), np.zeros((3, 1)), np.zeros((1, 3)), 0.1), "A must have shape"),
        ((np.eye(3), np.zeros((2, 1)), np.zeros((1, 3)), 0.1), "B must have shape"),
        ((np.eye(3), np.zeros((3, 1)), np.zeros((1, 2)), 0.1), "C must have shape"),
        ((np.eye(3), np.zeros((3, 1)), np.zeros((1, 3)), 0.0), "dt"),
        ((np.full((3, 3), np.nan), np.zeros((3, 1)), np.zeros((1, 3)), 0.1), "A contains NaN"),
    ],
)
def test_bad_matrices(args, word):
    with pytest.raises(KoopmpcError, match=word):
        KoopmanModel(*args)


def test_step_checks_shapes():
    with pytest.raises(KoopmpcError, match="z must have shape"):
        small_model().step(np.zeros(2), np.zeros(1))


def test_save_load_round_trip_and_tamper(tmp_path):
    rng = np.random.default_rng(1)
    data = Dataset(rng.normal(size=(200, 2)), rng.normal(size=(200, 1)), 0.05)
    model = fit_hdmd(data, Delays(2, input_delays=1))
    path = model.save(tmp_path / "m.npz")
    back = KoopmanModel.load(path)
    np.testing.assert_array_equal(back.A, model.A)
    assert back.observables == model.observables and back.dt == 0.05
    assert back.fit_info["n_pairs"] == model.fit_info["n_pairs"]
    # tamper: change one entry of A and re-save the archive as it is
    with np.load(path) as npz:
        content = dict(npz.items())
    content["A"] = content["A"].copy()
    content["A"][0, 0] += 1.0
    np.savez(tmp_path / "t.npz", **content)
    with pytest.raises(ModelFileError, match="checksum"):
        KoopmanModel.load(tmp_path / "t.npz")
    (tmp_path / "g.npz").write_bytes(b"\x00garbage")
    with pytest.raises(ModelFileError):
        KoopmanModel.load(tmp_path / "g.npz")


def test_one_step_error_definition_by_hand():
    rng = np.random.default_rng(2)
    y = rng.normal(size=(50, 2))
    u = rng.normal(size=(50, 1))
    model = KoopmanModel(0.5 * np.eye(2), np.ones((2, 1)), np.eye(2), 0.1, observables=Delays(0))
    err = one_step_error(model, Dataset(y, u, 0.1))
    pred = 0.5 * y[:-1] + u[:-1]
    e = np.linalg.norm(pred - y[1:], axis=1) / np.linalg.norm(y[1:] - y[:-1], axis=1)
    assert err.rms == pytest.approx(np.sqrt(np.mean(e**2)))
    assert err.median == pytest.approx(np.median(e))
    agg = np.sqrt(np.sum((pred - y[1:]) ** 2) / np.sum((y[1:] - y[:-1]) ** 2))
    assert err.aggregate == pytest.approx(agg)
    assert model.one_step_error(Dataset(y, u, 0.1)) == pytest.approx(err.rms)


def test_stationary_samples_excluded_and_counted():
    y = np.zeros((10, 1))
    y[5:] = 1.0
    model = KoopmanModel(np.eye(1), np.zeros((1, 1)), np.eye(1), 1.0, observables=Delays(0))
    err = one_step_error(model, Dataset(y, np.zeros((10, 1)), 1.0))
    assert err.n_pairs == 9 and err.n_stationary == 8 and err.rms == pytest.approx(1.0)


def test_reconstruct_uses_only_initial_history(lti_system):
    A, B, u, x = lti_system
    model = fit_hdmd(Dataset(x, u, 0.1), Delays(0))
    t, y_pred = reconstruct(model, Dataset(x, u, 0.1), start=10)
    assert t[0] == 10 and y_pred.shape == (390, 4)
    np.testing.assert_allclose(y_pred, x[10:], atol=1e-6)
