"""The paper's prediction studies on an exact linear system, where the truth is known."""

import numpy as np
import pytest
from conftest import simulate_lti, stable_matrix

from koopmpc import Dataset, Delays, fit_hdmd
from koopmpc.experiments.observables_study import (
    add_marker_noise,
    run_observables_study,
    subset_per_episode,
)
from koopmpc.experiments.reconstruction import find_step_onset, run_reconstruction


def partially_observed(seed=0, T=1500):
    rng = np.random.default_rng(seed)
    A, B = stable_matrix(rng, 4, 0.97), rng.normal(size=(4, 1))
    C = rng.normal(size=(2, 4))
    u = np.repeat(rng.uniform(-1, 1, size=(T // 50, 1)), 50, axis=0)  # steps
    y = simulate_lti(A, B, u) @ C.T
    return Dataset(y, u, 0.1)


def test_delays_beat_no_delays_and_rows_are_complete():
    train, verify = partially_observed().split(0.5)
    study = run_observables_study(train, verify, delays=(0, 4), monomial_orders=(1, 2), sample_counts=(200, 700))
    final = study.final("delays", "aggregate")
    assert final["4"] < 1e-6 < final["0"]  # 4 delays make this system exact, 0 cannot
    assert {(r["family"], r["size"], r["n_samples"]) for r in study.rows} == {
        (f, s, n) for f, ss in (("delays", (0, 4)), ("monomials", (1, 2))) for s in ss for n in (200, 700)
    }


def test_too_small_training_size_is_recorded_not_hidden():
    train, verify = partially_observed().split(0.5)
    study = run_observables_study(train, verify, delays=(10,), monomial_orders=(), sample_counts=(15,))
    (row,) = study.rows
    assert row["rms"] is None and "too few samples" in row["reason"]


def test_subset_takes_every_episode_in_proportion():
    a = Dataset(np.zeros((100, 1)), np.zeros((100, 1)), 1.0)
    b = Dataset(np.ones((300, 1)), np.ones((300, 1)), 1.0)
    sub = subset_per_episode(Dataset.concat([a, b]), 40)
    assert [e.n_samples for e in sub.episodes] == [10, 30]


def test_added_noise_has_the_asked_std_and_keeps_nan():
    y = np.zeros((20000, 2))
    y[3, 1] = np.nan
    noisy = add_marker_noise(Dataset(y, np.zeros((20000, 1)), 0.1), 0.5, seed=1)
    assert np.isnan(noisy.y[3, 1])
    assert np.nanstd(noisy.y) == pytest.approx(0.5, rel=0.02)


@pytest.mark.filterwarnings("ignore::koopmpc.NumericalWarning")
def test_reconstruction_is_exact_for_an_exact_model():
    data = partially_observed(seed=2)
    model = fit_hdmd(data, Delays(4, input_delays=4))
    rec = run_reconstruction(model, data, duration_s=20.0)
    assert rec.start == find_step_onset(data.u, after=4)
    assert len(rec.t_s) == 201 and rec.rms_mm < 1e-6 and rec.bounded
