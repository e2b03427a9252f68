import warnings

import numpy as np
import pytest
from conftest import simulate_lti, stable_matrix

from koopmpc import Dataset, Delays, Identity, KoopmanModel, KoopmpcError, Monomials, NumericalWarning, fit_hdmd
from koopmpc.fit import HDMDAccumulator


def test_identity_recovers_full_state_lti(lti_system):
    A, B, u, x = lti_system
    model = fit_hdmd(Dataset(x, u, 0.1), Identity())
    np.testing.assert_allclose(model.A, A, atol=1e-8)
    np.testing.assert_allclose(model.B, B, atol=1e-8)
    np.testing.assert_array_equal(model.C, np.eye(4))
    assert model.fit_info["n_pairs"] == 399


def test_delays_make_partially_observed_lti_exact():
    rng = np.random.default_rng(3)
    n, m = 5, 2
    A, B = stable_matrix(rng, n, 0.95), rng.normal(size=(n, m))
    C = rng.normal(size=(2, n))
    u = rng.normal(size=(3000, m))
    y = simulate_lti(A, B, u, rng.normal(size=n)) @ C.T
    train, test = Dataset(y, u, 0.1).split(0.5)
    d = 4  # (d+1) p >= n and d input delays: an ARX form of order d is exact
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)  # more delays than needed: rank deficient
        model = fit_hdmd(train, Delays(d, input_delays=d))
    err = model.one_step_errors(test)
    assert err.rms < 1e-8 and err.aggregate < 1e-8
    few = fit_hdmd(train, Delays(0))
    assert few.one_step_errors(test).aggregate > 1e-2  # no delays: cannot be exact


def test_streaming_equals_batch_and_iterator():
    rng = np.random.default_rng(5)
    eps = [Dataset(rng.normal(size=(T, 3)), rng.normal(size=(T, 2)), 0.1) for T in (80, 120, 95)]
    obs = Delays(2, input_delays=1)
    batch = fit_hdmd(Dataset.concat(eps), obs, chunk_rows=10_000)
    chunked = fit_hdmd(Dataset.concat(eps), obs, chunk_rows=13)
    streamed = fit_hdmd(iter(eps), obs)
    for other in (chunked, streamed):
        np.testing.assert_allclose(other.A, batch.A, atol=1e-10)
        np.testing.assert_allclose(other.B, batch.B, atol=1e-10)


def test_matches_pseudoinverse_formula():
    """The paper's eq. (ABdefinition): [A B] = Z+ [Z; U]^+ on the explicit snapshot matrices."""
    rng = np.random.default_rng(7)
    data = Dataset(rng.normal(size=(300, 3)), rng.normal(size=(300, 2)), 0.1)
    for obs in (Delays(2), Monomials(2)):
        Z, Zn, U = obs.lift_dataset(data)
        AB = Zn.T @ np.linalg.pinv(np.vstack([Z.T, U.T]))
        model = fit_hdmd(data, obs)
        np.testing.assert_allclose(np.hstack([model.A, model.B]), AB, atol=1e-9)


def test_structure_rows_are_exact_and_equal_unstructured():
    rng = np.random.default_rng(8)
    data = Dataset(rng.normal(size=(400, 3)), rng.normal(size=(400, 2)), 0.1)
    obs = Delays(3, input_delays=2)
    fast = fit_hdmd(data, obs)
    slow = fit_hdmd(data, obs, exploit_structure=False)
    np.testing.assert_allclose(fast.A, slow.A, atol=1e-9)
    np.testing.assert_allclose(fast.B, slow.B, atol=1e-9)
    assert fast.A[3, 0] == 1.0 and fast.fit_info["structure_rows_fixed"] == obs.n_features(3, 2) - 3


def test_merge_equals_single_accumulator():
    rng = np.random.default_rng(9)
    a = Dataset(rng.normal(size=(100, 2)), rng.normal(size=(100, 1)), 0.1)
    b = Dataset(rng.normal(size=(150, 2)), rng.normal(size=(150, 1)), 0.1)
    obs = Delays(2)
    one = fit_hdmd(Dataset.concat([a, b]), obs)
    acc_a, acc_b = HDMDAccumulator(obs, 2, 1), HDMDAccumulator(obs, 2, 1)
    acc_a.add_dataset(a)
    acc_b.add_dataset(b)
    merged = acc_b.merge(acc_a).solve(0.1)
    np.testing.assert_allclose(merged.A, one.A, atol=1e-10)


def test_nan_pairs_dropped_and_reported(lti_system):
    A, B, u, x = lti_system
    x = x.copy()
    x[100, 2] = np.nan
    with pytest.warns(NumericalWarning, match="dropped 2 snapshot pairs"):
        model = fit_hdmd(Dataset(x, u, 0.1), Identity())
    np.testing.assert_allclose(model.A, A, atol=1e-8)
    assert model.fit_info["n_dropped"] == 2


def test_too_few_samples_refused_with_hint():
    d = Dataset(np.zeros((20, 5)), np.zeros((20, 1)), 0.1)
    with pytest.raises(KoopmpcError, match="too few samples"):
        fit_hdmd(d, Delays(3))
    y = np.full((30, 2), np.nan)
    with pytest.raises(KoopmpcError, match="no usable snapshot pairs"):
        fit_hdmd(Dataset(y, np.zeros((30, 1)), 0.1), Identity())


def test_rank_deficiency_is_reported():
    rng = np.random.default_rng(1)
    y = rng.normal(size=(100, 1)) @ np.ones((1, 3))  # three identical outputs
    with pytest.warns(NumericalWarning, match="rank deficient"):
        model = fit_hdmd(Dataset(y, rng.normal(size=(100, 1)), 0.1), Identity())
    assert model.fit_info["rank"] == 2


def test_ridge_and_bad_arguments(lti_system):
    A, B, u, x = lti_system
    data = Dataset(x, u, 0.1)
    ridged = fit_hdmd(data, Identity(), ridge=10.0)
    assert not np.allclose(ridged.A, A, atol=1e-6)
    with pytest.raises(KoopmpcError, match="ridge"):
        fit_hdmd(data, Identity(), ridge=-1)
    with pytest.raises(KoopmpcError, match="observables"):
        fit_hdmd(data, "delays")
    with pytest.raises(KoopmpcError, match="data"):
        fit_hdmd([np.zeros(3)], Identity())
    assert isinstance(ridged, KoopmanModel)


@pytest.mark.parametrize("d, du", [(0, 0), (3, 0), (2, 4), (5, 5), (10, 1)])
def test_hankel_fast_path_equals_lifted_sums(d, du):
    """The lag-recursion sums of the Delays fast path equal the sums over lifted snapshots."""
    rng = np.random.default_rng(d * 10 + du)
    y, u = rng.normal(size=(120, 3)), rng.normal(size=(120, 2))
    obs = Delays(d, input_delays=du)
    fast = HDMDAccumulator(obs, 3, 2)
    fast.add_dataset(Dataset(y, u, 0.1))
    slow = HDMDAccumulator(obs, 3, 2)
    for chunk in obs.snapshot_chunks(Dataset(y, u, 0.1)):
        slow.add(chunk)
    assert fast.n_pairs == slow.n_pairs
    np.testing.assert_allclose(fast.gram, slow.gram, rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(fast.cross, slow.cross, rtol=1e-12, atol=1e-10)


def test_fast_path_and_nan_episodes_mix():
    rng = np.random.default_rng(11)
    clean = Dataset(rng.normal(size=(200, 2)), rng.normal(size=(200, 1)), 0.1)
    y = rng.normal(size=(150, 2))
    y[40, 0] = np.nan
    lossy = Dataset(y, rng.normal(size=(150, 1)), 0.1)
    with pytest.warns(NumericalWarning):
        model = fit_hdmd(Dataset.concat([clean, lossy]), Delays(2))
    Z, Zn, U = Delays(2).lift_dataset(Dataset.concat([clean, lossy]))
    AB = Zn.T @ np.linalg.pinv(np.vstack([Z.T, U.T]))
    np.testing.assert_allclose(np.hstack([model.A, model.B])[:2], AB[:2], atol=1e-9)
