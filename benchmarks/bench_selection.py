"""Model selection at the paper's scale: ``koopmpc.selection.select`` against fitting every candidate from scratch.

Data: the synthetic paper-scale recording of ``bench_fit`` (27,000 samples of 45 outputs and 3
inputs; 5,400 in quick mode). Candidates: ``Delays(d)`` and ``Delays(d, input_delays=d)`` for
``d = 0..15`` (31 liftings, up to 768 lifted states) with ridge 0 and ``1e-8`` relative to the
data's scale: 62 candidates, each scored by 5-fold cross-validation on the open-loop error 1..30
steps ahead (stride 30).

Cases (one run, same data, same folds, same scores):

* ``select (reuse)``: :func:`koopmpc.selection.select`, sequential, and on a 2-process pool: one
  window Gram per piece serves every delay count, each fold is the total minus its sums, every
  ridge value reuses them; its ``sums + fold subtraction + solves``, ``sums only`` and
  ``scoring only`` parts (from the table's ``fit_s`` / ``score_s`` and ``info["sums_s"]``);
* ``from scratch``: for every candidate and fold, ``fit_hdmd`` on that fold's training data and
  the same scoring (:func:`koopmpc.prediction.prediction_errors`); its ``fits only`` and
  ``scoring only`` parts are timed separately;
* ``ratio`` = time / ``select (reuse, sequential)``; ``max_score_diff`` = largest relative
  difference of a candidate's score between the two, ``same_choice`` whether both choose the same.

Run: ``PYTHONPATH=. python benchmarks/bench_selection.py [--quick]``.
"""

from __future__ import annotations

import sys
import time
import warnings
from typing import Any

import numpy as np

N_FOLDS, HORIZON, MAX_DELAYS = 5, 30, 15


def _candidates(data: Any) -> list[Any]:
    from koopmpc import Delays
    from koopmpc.selection import candidate_grid, ridge_reference

    liftings = [Delays(d, input_delays=du) for d in range(MAX_DELAYS + 1) for du in sorted({0, d})]
    return candidate_grid(liftings, [0.0, 1e-8 * ridge_reference(data)])


def from_scratch(data: Any, candidates: list[Any]) -> tuple[list[float], float, float]:
    """Scores of every candidate by refitting each fold; ``(scores, fit seconds, scoring seconds)``."""
    from koopmpc import Dataset
    from koopmpc.prediction import PredictionErrors, prediction_errors, range_of_outputs
    from koopmpc.selection import fold_pieces, fold_training_data

    rng = range_of_outputs(data)
    trains = fold_training_data(data, N_FOLDS)
    held = [Dataset.concat([Dataset(y, u, data.dt) for y, u in part]) for part in fold_pieces(data, N_FOLDS)]
    fit_s = score_s = 0.0
    scores = []
    for cand in candidates:
        parts = []
        for train, test in zip(trains, held):
            t0 = time.perf_counter()
            model = cand.fit(train)
            t1 = time.perf_counter()
            parts.append(prediction_errors(model, test, HORIZON, stride=HORIZON, output_range=rng))
            fit_s += t1 - t0
            score_s += time.perf_counter() - t1
        scores.append(PredictionErrors.pooled(parts).score())
    return scores, fit_s, score_s


def run(quick: bool = False) -> list[dict]:
    """Time the search both ways on the same data; one dict per case."""
    from benchmarks.bench_fit import synthetic_data
    from koopmpc.parallel import get_executor
    from koopmpc.selection import choose, select

    samples = 5_400 if quick else 27_000
    data = synthetic_data(samples)
    cands = _candidates(data)
    rows: list[dict[str, Any]] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # rank-deficient candidates warn; not what is measured
        t0 = time.perf_counter()
        result = select(data, cands, horizon=HORIZON, folds=N_FOLDS, progress=False)
        t_reuse = time.perf_counter() - t0
        with get_executor("process", max_workers=2, progress=False) as pool:
            pool.map(abs, [0, 1])  # start the workers outside the timing
            t0 = time.perf_counter()
            pooled = select(data, cands, horizon=HORIZON, folds=N_FOLDS, executor=pool)
            t_pool = time.perf_counter() - t0
        t0 = time.perf_counter()
        scores, fit_s, score_s = from_scratch(data, cands)
        t_scratch = time.perf_counter() - t0
    reuse_scores = np.array([r["score"] for r in result.table])
    diff = float(np.max(np.abs(reuse_scores - np.array(scores)) / np.abs(reuse_scores)))
    table = [{"index": i, "n_lift": r["n_lift"], "score": s} for i, (r, s) in enumerate(zip(result.table, scores))]
    same = choose(table, 0.01) == result.best["index"]
    base = {"benchmark": "selection", "samples": samples, "candidates": len(cands), "folds": N_FOLDS,
            "horizon": HORIZON}
    reuse_fit = result.info["sums_s"] + sum(r["fit_s"] for r in result.table)
    reuse_score = sum(r["score_s"] for r in result.table)
    for case, t, extra in (
        ("select (reuse, sequential)", t_reuse, {"max_score_diff": diff, "same_choice": same,
                                                 "chosen": result.best["description"]}),
        ("select: sums + fold subtraction + solves", reuse_fit, {}),
        ("select: sums only", result.info["sums_s"], {}),
        ("select: scoring only", reuse_score, {}),
        ("select (reuse, 2 processes)", t_pool, {"same_choice": pooled.best["index"] == result.best["index"]}),
        ("from scratch: fit every fold + score", t_scratch, {"max_score_diff": diff, "same_choice": same}),
        ("from scratch: fits only", fit_s, {}),
        ("from scratch: scoring only", score_s, {}),
    ):
        rows.append({**base, "case": case, "time_s": t, "per_candidate_ms": 1e3 * t / len(cands),
                     "ratio": t / t_reuse, **extra})
    return rows


if __name__ == "__main__":
    for r in run(quick="--quick" in sys.argv):
        print(f"{r['case']:40s} {r['time_s']:8.2f} s  x{r['ratio']:.2f}  {r.get('max_score_diff', '')}")
