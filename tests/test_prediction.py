import warnings

import numpy as np
import pytest
from conftest import observed_lti_episodes
from hypothesis import given, settings
from hypothesis import strategies as st

from koopmpc import Chain, Dataset, Delays, Identity, KoopmanModel, KoopmpcError, Monomials, NumericalWarning, fit_hdmd
from koopmpc.prediction import PredictionErrors, check_horizons, prediction_errors, range_of_outputs


def _lti_data(seed=0, n=5, p=2, m=2, lengths=(400, 300), noise=0.02):
    return observed_lti_episodes(np.random.default_rng(seed), n, p, m, lengths, noise, 0.1, 0.95)


def _explicit(model, data, horizons, stride, rng):
    """The definition: lift at each start, model.simulate with the recorded inputs, compare."""
    obs = model.observables
    H = max(horizons)
    se = np.zeros((len(horizons), data.n_outputs))
    cnt = np.zeros_like(se)
    ep_rmse, ep_nrmse, starts = [], [], []
    for y, u in data.iter_arrays():
        e_se, e_cnt, e_n = np.zeros_like(se), np.zeros_like(se), 0
        for t0 in range(obs.offset, y.shape[0] - H, stride):
            k_u = obs.input_history_length
            z0 = model.lift(y[t0 - obs.offset : t0 + 1], u[t0 - k_u : t0] if k_u else None)
            if not np.isfinite(z0).all():
                continue
            Y = model.simulate(z0, u[t0 : t0 + H])
            e_n += 1
            for k, h in enumerate(horizons):
                err = Y[h] - y[t0 + h]
                ok = np.isfinite(err)
                e_se[k] += np.where(ok, err, 0.0) ** 2
                e_cnt[k] += ok
        se += e_se
        cnt += e_cnt
        starts.append(e_n)
        ep_rmse.append(np.sqrt(e_se.sum(1) / e_cnt.sum(1)))
        ep_nrmse.append(np.sqrt((e_se / rng**2).sum(1) / e_cnt.sum(1)))
    return (np.sqrt(se.sum(1) / cnt.sum(1)), np.sqrt((se / rng**2).sum(1) / cnt.sum(1)),
            np.array(ep_rmse), np.array(ep_nrmse), np.array(starts))


@pytest.mark.parametrize(
    "obs, structure",
    [(Delays(3, input_delays=3), True), (Delays(2), True), (Delays(4, input_delays=1), True),
     (Delays(2, input_delays=2), False), (Chain(Delays(1, input_delays=1), Monomials(2)), True), (Identity(), True)],
)
def test_equals_explicit_simulate_loop(obs, structure):
    data, _ = _lti_data()
    y0, u0 = next(data.iter_arrays())
    y0 = y0.copy()
    y0[50, 1] = np.nan  # a lost reading: starts whose window holds it are skipped, targets excluded
    data = Dataset.concat([Dataset(y0, u0, 0.1), data.episodes[1]])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        model = fit_hdmd(data, obs, exploit_structure=structure)
    horizons = [1, 2, 7, 12]
    pe = prediction_errors(model, data, horizons, stride=3)
    rmse, nrmse, ep_rmse, ep_nrmse, starts = _explicit(model, data, horizons, 3, range_of_outputs(data))
    np.testing.assert_allclose(pe.rmse, rmse, rtol=1e-10)
    np.testing.assert_allclose(pe.nrmse, nrmse, rtol=1e-10)
    np.testing.assert_allclose(pe.episode_rmse, ep_rmse, rtol=1e-10)
    np.testing.assert_allclose(pe.episode_nrmse, ep_nrmse, rtol=1e-10)
    np.testing.assert_array_equal(pe.n_starts, starts)
    np.testing.assert_array_equal(pe.horizons, horizons)
    # the model method is a delegate
    same = model.prediction_errors(data, horizons, stride=3)
    np.testing.assert_array_equal(same.rmse, pe.rmse)


def test_exact_model_has_zero_error_at_every_horizon():
    data, _ = _lti_data(noise=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        model = fit_hdmd(data, Delays(4, input_delays=4))  # (d + 1) p >= n: an exact ARX form
    pe = prediction_errors(model, data, 30)
    assert pe.rmse.shape == (30,) and np.all(pe.rmse < 1e-7) and np.all(pe.nrmse < 1e-8)
    np.testing.assert_allclose(pe.horizons_s, 0.1 * np.arange(1, 31))


def test_zero_model_error_is_the_rms_of_the_targets():
    """A model that predicts y = 0 has, at horizon h, the RMS of the measured y[t0 + h] as its error."""
    rng = np.random.default_rng(1)
    y, u = rng.normal(size=(50, 3)) + 5.0, rng.normal(size=(50, 1))
    data = Dataset(y, u, 0.5)
    model = KoopmanModel(np.zeros((3, 3)), np.zeros((3, 1)), np.eye(3), 0.5, observables=Identity())
    pe = prediction_errors(model, data, [1, 4], stride=2, output_range=np.array([1.0, 2.0, 4.0]))
    starts = np.arange(0, 50 - 4, 2)
    for k, h in enumerate([1, 4]):
        target = y[starts + h]
        assert pe.rmse[k] == pytest.approx(np.sqrt(np.mean(target**2)), rel=1e-12)
        assert pe.nrmse[k] == pytest.approx(np.sqrt(np.mean((target / [1.0, 2.0, 4.0]) ** 2)), rel=1e-12)
    assert pe.at(4)["rmse"] == pe.rmse[1]
    assert pe.score() == pytest.approx(np.sqrt(np.mean(pe.nrmse**2)))


def test_pooled_equals_evaluation_of_the_union():
    data, _ = _lti_data(lengths=(300, 250, 200))
    model = fit_hdmd(data, Delays(2, input_delays=2))
    rng = range_of_outputs(data)
    whole = prediction_errors(model, data, 10, output_range=rng)
    parts = [prediction_errors(model, ep, 10, output_range=rng) for ep in data.episodes]
    pooled = PredictionErrors.pooled(parts)
    np.testing.assert_allclose(pooled.rmse, whole.rmse, rtol=1e-12)
    np.testing.assert_allclose(pooled.nrmse, whole.nrmse, rtol=1e-12)
    np.testing.assert_allclose(pooled.episode_rmse, whole.episode_rmse, rtol=1e-12)


def test_unstable_model_diverges_with_a_warning_not_nan():
    data = Dataset(np.ones((400, 1)), np.zeros((400, 1)), 1.0)
    model = KoopmanModel(np.array([[1e30]]), np.zeros((1, 1)), np.eye(1), 1.0, observables=Identity())
    with pytest.warns(NumericalWarning, match="overflowed"):
        pe = prediction_errors(model, data, 30, output_range=np.ones(1))
    assert np.isinf(pe.rmse[-1]) and not np.isnan(pe.rmse).any()


@pytest.mark.parametrize(
    "kwargs, name",
    [({"horizons": 0}, "horizons"), ({"horizons": []}, "horizons"), ({"horizons": [3, -1]}, r"horizons\[1\]"),
     ({"stride": 0}, "stride"), ({"output_range": np.ones(5)}, "output_range"),
     ({"horizons": 10_000}, "no start")],
)
def test_bad_arguments_name_the_argument(kwargs, name):
    data, _ = _lti_data()
    model = fit_hdmd(data, Delays(1))
    with pytest.raises(KoopmpcError, match=name):
        prediction_errors(model, data, **kwargs)


def test_bad_model_or_data():
    data, _ = _lti_data()
    model = fit_hdmd(data, Delays(1))
    bare = KoopmanModel(model.A, model.B, model.C, 0.1)
    with pytest.raises(KoopmpcError, match="observables"):
        prediction_errors(bare, data)
    with pytest.raises(KoopmpcError, match="outputs"):
        prediction_errors(model, Dataset(np.zeros((50, 3)), np.zeros((50, 2)), 0.1))
    with pytest.raises(KoopmpcError, match="data"):
        prediction_errors(model, np.zeros((50, 2)))
    with pytest.raises(KoopmpcError, match="model"):
        prediction_errors("model", data)
    with pytest.raises(KoopmpcError, match="horizon"):
        prediction_errors(model, data, [1, 2]).at(3)


def test_zero_range_output_is_left_out_with_a_warning():
    rng = np.random.default_rng(2)
    y = np.column_stack([rng.normal(size=200), np.full(200, 3.0)])
    data = Dataset(y, rng.normal(size=(200, 1)), 0.1)
    model = fit_hdmd(data, Identity(), ridge=1e-9)
    with pytest.warns(NumericalWarning, match="zero range"):
        pe = prediction_errors(model, data, 2)
    assert np.isfinite(pe.nrmse).all()


@settings(max_examples=15, deadline=None)
@given(st.lists(st.integers(1, 20), min_size=1, max_size=5), st.integers(1, 7))
def test_horizon_subsets_agree(horizons, stride):
    """Reporting fewer horizons never changes the error at a horizon that is reported."""
    data, _ = _lti_data(seed=3, lengths=(200,))
    model = fit_hdmd(data, Delays(1, input_delays=1))
    full = prediction_errors(model, data, max(horizons), stride=stride)
    some = prediction_errors(model, data, horizons, stride=stride)
    np.testing.assert_allclose(some.rmse, full.rmse[check_horizons(horizons) - 1], rtol=1e-12)
