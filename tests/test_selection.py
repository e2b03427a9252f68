import csv
import json
import warnings

import numpy as np
import pytest
from conftest import observed_lti_episodes

from koopmpc import Chain, Dataset, Delays, KoopmanModel, KoopmpcError, Monomials, NumericalWarning
from koopmpc.prediction import prediction_errors, range_of_outputs
from koopmpc.selection import (
    Candidate,
    candidate_grid,
    choose,
    cross_validation_models,
    default_candidates,
    fold_pieces,
    fold_training_data,
    select,
)

DELAY_SEARCH = [Delays(d, input_delays=du) for d in range(5) for du in sorted({0, d})]


def _system(n, p=2, m=2, seed=0, lengths=(900, 700), noise=0.0):
    """Outputs of a random stable LTI system of order n (only p < n of its states' combinations measured)."""
    return observed_lti_episodes(np.random.default_rng(seed), n, p, m, lengths, noise, 0.05, 0.9)[0]


@pytest.mark.parametrize("n, exact_delays", [(4, 1), (6, 2), (8, 3)])
def test_picks_the_delays_that_make_the_system_exact(n, exact_delays):
    """With p = 2 generic outputs an order-n system is an exact ARX model of order n / 2: d = n/2 - 1
    output delays and as many input delays; fewer (or no input delays) cannot be exact, more are bigger."""
    data = _system(n)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)  # over-parameterised candidates are rank deficient
        result = select(data, DELAY_SEARCH, horizon=20, folds=4, progress=False)
    assert result.best_candidate.observables == Delays(exact_delays, input_delays=exact_delays)
    assert result.best["score"] < 1e-8
    smaller = [r for r in result.table if r["n_lift"] < result.best["n_lift"]]
    assert smaller and min(r["score"] for r in smaller) > 1e-3  # every smaller model is clearly inexact
    assert len(result.table) == len(DELAY_SEARCH) and sum(r["chosen"] for r in result.table) == 1


@pytest.mark.parametrize(
    "candidate, max_lag, lengths",
    [
        (Candidate(Delays(2, input_delays=2)), 5, (500, 400)),  # window of more lags: sub-block + head pairs
        (Candidate(Delays(3), ridge=0.5), 3, (500, 400)),
        (Candidate(Delays(1, input_delays=3)), 6, (300, 250, 260, 240, 270, 230)),  # whole episodes per fold
        (Candidate(Chain(Delays(1, input_delays=1), Monomials(2)), ridge=1e-3), None, (500, 400)),
    ],
)
def test_fold_subtraction_equals_refitting_each_fold(candidate, max_lag, lengths):
    data = _system(5, noise=0.05, lengths=lengths)
    models = cross_validation_models(data, candidate, folds=4, max_lag=max_lag)
    refits = [candidate.fit(train) for train in fold_training_data(data, 4)]
    assert len(models) == len(refits) == 4
    for sub, ref in zip(models, refits):
        np.testing.assert_allclose(sub.A, ref.A, rtol=0, atol=1e-10)
        np.testing.assert_allclose(sub.B, ref.B, rtol=0, atol=1e-10)
        assert sub.fit_info["n_pairs"] == ref.fit_info["n_pairs"]


def test_fold_subtraction_with_lost_readings():
    data = _system(5, noise=0.05)
    y, u = next(data.iter_arrays())
    y = y.copy()
    y[[40, 41, 300], 0] = np.nan
    data = Dataset.concat([Dataset(y, u, data.dt), data.episodes[1]])
    cand = Candidate(Delays(2, input_delays=1))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        refits = [cand.fit(train) for train in fold_training_data(data, 3)]
    for sub, ref in zip(cross_validation_models(data, cand, folds=3, max_lag=4), refits):
        np.testing.assert_allclose(np.hstack([sub.A, sub.B]), np.hstack([ref.A, ref.B]), atol=1e-10)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        result = select(data, [cand, Delays(4, input_delays=4)], horizon=10, folds=3, progress=False)
    assert all(np.isfinite(r["score"]) and r["status"] == "ok" for r in result.table)


def test_scores_are_the_prediction_errors_of_the_fold_models():
    """The table's score is the pooled normalised error of each fold's model on its held-out pieces."""
    data = _system(5, noise=0.05)
    cand = Candidate(Delays(2, input_delays=2), ridge=0.1)
    result = select(data, [cand, Candidate(Delays(1))], horizon=8, folds=3, stride=2, progress=False)
    rng = range_of_outputs(data)
    folds = []
    for model, part in zip(cross_validation_models(data, cand, folds=3), fold_pieces(data, 3)):
        held = Dataset.concat([Dataset(y, u, data.dt) for y, u in part])
        folds.append(prediction_errors(model, held, 8, stride=2, output_range=rng))
    nse = sum((q.squared_error_sum / rng**2).sum(axis=1) for q in folds)
    cnt = sum(q.n_terms.sum(axis=1) for q in folds)
    assert result.table[0]["score"] == pytest.approx(float(np.sqrt(np.mean(nse / cnt))), rel=1e-10)
    assert result.table[0]["fold_scores"] == pytest.approx([q.score() for q in folds], rel=1e-10)


def test_validation_set_and_refit_on_all_data():
    data, validation = _system(5, noise=0.05, seed=1), _system(5, noise=0.05, seed=1, lengths=(400,))
    cands = candidate_grid([Delays(1), Delays(3, input_delays=3)], ridge=(0.0, 1.0))
    result = select(data, cands, validation=validation, horizon=10, stride=1, progress=False)
    assert result.folds is None
    for row, cand in zip(result.table, cands):
        model = cand.fit(data)
        expected = prediction_errors(model, validation, 10, output_range=range_of_outputs(validation)).score()
        assert row["score"] == pytest.approx(expected, rel=1e-9)
    ref = result.best_candidate.fit(data)
    np.testing.assert_array_equal(result.model.A, ref.A)
    assert isinstance(result.model, KoopmanModel) and result.model.fit_info["selection"]["candidates"] == 4


def test_process_executor_gives_the_same_table():
    data = _system(4, noise=0.05, lengths=(400, 300))
    cands = candidate_grid([Delays(0), Delays(2, input_delays=2), Chain(Delays(1), Monomials(2))], ridge=(0.0, 0.1))
    seq = select(data, cands, horizon=6, folds=3, progress=False)
    par = select(data, cands, horizon=6, folds=3, executor="process", progress=False)
    assert [r["score"] for r in par.table] == [r["score"] for r in seq.table]
    assert par.best["index"] == seq.best["index"]


def test_choose_prefers_the_smallest_model_within_tolerance():
    table = [{"index": 0, "n_lift": 50, "score": 0.100}, {"index": 1, "n_lift": 20, "score": 0.1005},
             {"index": 2, "n_lift": 10, "score": 0.2}, {"index": 3, "n_lift": 20, "score": 0.1008},
             {"index": 4, "n_lift": 5, "score": float("inf"), "status": "failed"}]
    assert choose(table, 0.01) == 1
    assert choose(table, 0.0) == 0
    with pytest.raises(KoopmpcError, match="no candidate"):
        choose([{"index": 0, "n_lift": 1, "score": float("inf"), "status": "failed: x"}], 0.01)


def test_save_writes_table_model_and_figure(tmp_path):
    data = _system(4, noise=0.05, lengths=(400, 300))
    result = select(data, [Delays(0), Delays(1, input_delays=1)], horizon=5, folds=2, progress=False)
    paths = result.save(tmp_path)
    doc = json.loads(paths["json"].read_text())
    assert len(doc["table"]) == 2 and doc["best"]["description"] == result.best["description"]
    with open(paths["csv"]) as fh:
        rows = list(csv.DictReader(fh))
    assert [r["description"] for r in rows] == [r["description"] for r in result.table]
    loaded = KoopmanModel.load(paths["model"])
    np.testing.assert_array_equal(loaded.A, result.model.A)
    assert paths["figure"].stat().st_size > 1000


def test_default_candidates_cover_the_documented_space():
    data = Dataset(np.random.default_rng(0).normal(size=(200, 45)), np.zeros((200, 3)) + 0.5, 1 / 30)
    cands = default_candidates(data)
    delays = {(c.observables.n_delays, c.observables.input_delays) for c in cands if type(c.observables) is Delays}
    assert delays == {(d, du) for d in range(16) for du in {0, d}}
    chains = [c for c in cands if isinstance(c.observables, Chain)]
    assert chains and all(isinstance(c.observables.stages[1], Monomials) for c in chains)  # 45 outputs: squares
    assert len({c.ridge for c in cands}) == 7 and {c.rcond for c in cands} == {None, 1e-5}


@pytest.mark.parametrize(
    "kwargs, name",
    [({"horizon": 0}, "horizon"), ({"folds": 1}, "folds"), ({"tolerance": -1.0}, "tolerance"),
     ({"stride": 0}, "stride"), ({"candidates": [1]}, r"candidates\[0\]"), ({"candidates": []}, "candidates"),
     ({"candidates": {"ridge": [0]}}, "candidates"), ({"candidates": Delays(1)}, "candidates"),
     ({"validation": np.zeros((10, 2))}, "validation"),
     ({"validation": Dataset(np.zeros((50, 3)), np.zeros((50, 2)), 0.05)}, "validation"),
     ({"executor": 3}, "executor"), ({"candidates": {"observables": [Delays(1)], "ridge": [-1.0]}}, "ridge")],
)
def test_bad_arguments_name_the_argument(kwargs, name):
    data = _system(4, lengths=(200, 200))
    kwargs = {"candidates": [Delays(1)], **kwargs}
    with pytest.raises(KoopmpcError, match=name):
        select(data, horizon=kwargs.pop("horizon", 5), progress=False, **kwargs)


def test_bad_data_and_candidate():
    with pytest.raises(KoopmpcError, match="data"):
        select(np.zeros((10, 2)), [Delays(1)])
    with pytest.raises(KoopmpcError, match="observables"):
        Candidate("Delays(1)")
    with pytest.raises(KoopmpcError, match="rcond"):
        Candidate(Delays(1), rcond=-1.0)
    with pytest.raises(KoopmpcError, match="candidate"):
        cross_validation_models(_system(4), Delays(1))


def test_cli_fit_select(tmp_path, capsys):
    from koopmpc.cli import main

    path = _system(4, m=1, noise=0.01, lengths=(300, 260)).save(tmp_path / "data.npz")
    out = tmp_path / "out"
    argv = ["fit", str(path), "--select", "--horizon", "5", "--folds", "2", "--executor", "sequential",
            "--out", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    doc = json.loads(printed[printed.index("{"):])
    assert doc["selected"] == json.loads((out / "selection.json").read_text())["best"]["description"]
    assert KoopmanModel.load(out / "model.npz").n_lift > 0 and (out / "selection_scores.png").is_file()
    assert main(argv) == 2  # outputs are not overwritten without --force
