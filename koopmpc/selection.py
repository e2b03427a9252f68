"""Choosing the lifting and the regularisation by multi-step prediction on held-out episodes.

The paper fixes 10 delays; a lab with its own arm must choose the observables (delays, input
delays, polynomial features), the ridge and the rank cut-off from its recordings. An MPC uses
the model's prediction over its horizon, so :func:`select` scores every candidate by the
open-loop error 1..``horizon`` steps ahead (:mod:`koopmpc.prediction`) on data it was not fitted
on, and returns the smallest model within ``tolerance`` of the best score, refitted on all of
the data.

Held-out data: a given validation set, or leave-episodes-out cross-validation: with at least
``folds`` episodes they are dealt to the folds in turn; with fewer (the paper's recording is
two episodes, one per input regime), every episode is cut into ``folds`` contiguous pieces and
fold ``k`` holds the ``k``-th piece of every episode, so each fold sees every regime.

Cost: the fit needs only the Gram sums of :class:`~koopmpc.fit.HDMDAccumulator`, so

* every regularisation of one lifting shares its sums (only the solve is repeated);
* every :class:`~koopmpc.observables.Delays` candidate is a sub-block of one window Gram of the
  largest delay count (:func:`~koopmpc.fit.delay_window_positions`), plus the few pairs at the
  start of each piece that only the shorter windows have;
* each fold's fit is the total minus that fold's sums (:meth:`HDMDAccumulator.subtract`),
  never a refit of the other folds.

The search runs on the project's executors (:mod:`koopmpc.parallel`) with a progress bar; the
result is a table (one row per candidate, JSON/CSV), the chosen model and a figure of score
against model size (:meth:`SelectionResult.save`). The default search spaces are documented
in ``docs/selection.md``.
"""

from __future__ import annotations

import copy
import json
import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from koopmpc._json import to_jsonable
from koopmpc._validation import positive_int
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.files import atomic_open, write_text_atomic
from koopmpc.fit import HDMDAccumulator, delay_window_positions, window_gram
from koopmpc.model import KoopmanModel
from koopmpc.observables import Delays, Observable
from koopmpc.parallel import Executor, get_executor
from koopmpc.prediction import PredictionErrors, check_horizons, prediction_errors, range_of_outputs
from koopmpc.selection_space import (
    DEFAULT_DELAYS,
    DEFAULT_POLYNOMIAL_DELAYS,
    DEFAULT_RCOND,
    DEFAULT_RELATIVE_RIDGE,
    Candidate,
    as_candidates,
    candidate_grid,
    default_candidates,
    ridge_reference,
)

#: scores below this (normalised: a 1e-9 fraction of the outputs' range) count as exact
SCORE_FLOOR = 1e-9


# ---------------------------------------------------------------------- folds
def fold_pieces(data: Dataset, folds: int) -> list[list[tuple[np.ndarray, np.ndarray]]]:
    """The held-out pieces ``(y, u)`` of each fold of leave-episodes-out cross-validation.

    With at least ``folds`` episodes, episode ``i`` goes to fold ``i % folds``; otherwise every
    episode is cut into ``folds`` contiguous pieces and fold ``k`` holds the ``k``-th piece of
    each. Fold ``k``'s training data are the pieces of every other fold, each its own episode.
    """
    folds = positive_int(folds, "folds", minimum=2)
    episodes = list(data.iter_arrays())
    out: list[list[tuple[np.ndarray, np.ndarray]]] = [[] for _ in range(folds)]
    if len(episodes) >= folds:
        for i, ep in enumerate(episodes):
            out[i % folds].append(ep)
        return out
    for y, u in episodes:
        edges = np.linspace(0, y.shape[0], folds + 1).round().astype(int)
        if np.diff(edges).min() < 2:
            raise KoopmpcError(f"folds={folds} cuts an episode of {y.shape[0]} samples into pieces of < 2 samples")
        for k in range(folds):
            out[k].append((y[edges[k] : edges[k + 1]], u[edges[k] : edges[k + 1]]))
    return out


def fold_training_data(data: Dataset, folds: int) -> list[Dataset]:
    """Training data of each fold (every piece not held out in it), for checks and refits."""
    pieces = fold_pieces(data, folds)
    return [
        Dataset.concat([Dataset(y, u, data.dt) for j, part in enumerate(pieces) if j != k for y, u in part])
        for k in range(len(pieces))
    ]


# ---------------------------------------------------------------------- Gram sums
@dataclass(frozen=True)
class _SumsTask:
    """Sums of one piece: the window Gram of every delay count up to ``max_lag``, or one lifting's."""

    y: np.ndarray
    u: np.ndarray
    dt: float
    max_lag: int | None = None
    observables: Observable | None = None


def _piece_sums(task: _SumsTask) -> Any:
    """Window Gram ``(M, first pair)`` of a NaN-free piece, or an accumulator of one lifting."""
    if task.observables is not None:
        acc = HDMDAccumulator(task.observables, task.y.shape[1], task.u.shape[1])
        acc.add_dataset(Dataset(task.y, task.u, task.dt))
        return acc
    L = int(task.max_lag)  # type: ignore[arg-type]
    T = task.y.shape[0]
    if T < L + 2:
        return None
    w = np.hstack([task.y, task.u])
    return window_gram(w, L, T - 1, L)


def _delay_accumulator(obs: Delays, M: np.ndarray | None, L: int, y: np.ndarray, u: np.ndarray,
                       dt: float) -> HDMDAccumulator:
    """A ``Delays`` candidate's sums on one piece from the window Gram of the largest lag ``L``.

    ``M`` covers the pairs ``t = L .. T-2``; the pairs ``t = offset .. L-1`` that only this
    shorter window has are added from the first ``L + 1`` samples.
    """
    p, m = y.shape[1], u.shape[1]
    acc = HDMDAccumulator(obs, p, m)
    if M is not None:
        phi, target = delay_window_positions(obs.n_delays, obs.input_delays, p, m)
        acc.gram = M[np.ix_(phi, phi)]
        acc.cross = M[np.ix_(phi, target)]
        acc.n_pairs = y.shape[0] - 1 - L
        head = min(y.shape[0], L + 1)
    else:
        head = y.shape[0]
    if head > obs.offset + 1:
        # a few pairs: lifted directly (the Hankel path's recursion would cost more here)
        for chunk in obs.snapshot_chunks(Dataset(y[:head], u[:head], dt)):
            acc.add(chunk)
    return acc


# ---------------------------------------------------------------------- scoring
@dataclass(frozen=True)
class _ScoreTask:
    """One lifting with all its regularisations: total and per-fold sums, held-out data."""

    observables: Observable
    regularisations: tuple[tuple[int, float, float | None], ...]  # (candidate index, ridge, rcond)
    total: HDMDAccumulator
    fold_sums: tuple[HDMDAccumulator | None, ...]  # None: nothing to subtract (a validation set)
    held_out: tuple[Dataset, ...]
    dt: float
    horizons: np.ndarray
    stride: int
    output_range: np.ndarray


def _score_lifting(task: _ScoreTask) -> list[dict[str, Any]]:
    """Fit every fold by subtraction, for every regularisation, and score it on the held-out part.

    Each row also says where its time went: ``fit_s`` (the fold subtractions, shared by the
    lifting's regularisations, count towards its first row, plus its solves) and ``score_s``.
    """
    rows = []
    t0 = time.perf_counter()
    fold_acc = []
    for sums in task.fold_sums:
        acc = copy.deepcopy(task.total)
        fold_acc.append(acc.subtract(sums) if sums is not None else acc)
    fit_s = time.perf_counter() - t0
    for index, ridge, rcond in task.regularisations:
        parts: list[PredictionErrors] = []
        ranks, status, score_s = [], "ok", 0.0
        try:
            for acc, held in zip(fold_acc, task.held_out):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", NumericalWarning)
                    t0 = time.perf_counter()
                    model = acc.solve(task.dt, ridge=ridge, rcond=rcond)
                    t1 = time.perf_counter()
                    parts.append(prediction_errors(model, held, task.horizons, stride=task.stride,
                                                   output_range=task.output_range))
                fit_s += t1 - t0
                score_s += time.perf_counter() - t1
                ranks.append(model.fit_info["rank"])
        except KoopmpcError as exc:
            status = f"failed: {exc}"
        row = _row(index, task, parts if status == "ok" else [], ranks, status)
        rows.append({**row, "fit_s": fit_s, "score_s": score_s})
        fit_s = 0.0
    return rows


def _row(index: int, task: _ScoreTask, parts: list[PredictionErrors], ranks: list[int], status: str) -> dict[str, Any]:
    p, m = task.total.n_outputs, task.total.n_inputs
    row: dict[str, Any] = {"index": index, "n_lift": task.observables.n_features(p, m), "status": status,
                           "min_rank": min(ranks) if ranks else None, "n_regressors": task.total.gram.shape[0]}
    if not parts:
        row.update(score=math.inf, nrmse_at_horizon=math.inf, rmse_at_horizon=math.inf, nrmse_one_step=math.inf,
                   fold_scores=[])
        return row
    pooled = PredictionErrors.pooled(parts)
    score = pooled.score()
    if not math.isfinite(score):
        row["status"] = "diverged: predictions overflowed (unstable model)"
    row.update(
        score=score,
        nrmse_at_horizon=float(pooled.nrmse[-1]),
        rmse_at_horizon=float(pooled.rmse[-1]),
        nrmse_one_step=float(pooled.nrmse[0]),
        fold_scores=[q.score() for q in parts],
    )
    return row


# ---------------------------------------------------------------------- result
@dataclass
class SelectionResult:
    """What :func:`select` found.

    Attributes
    ----------
    model : KoopmanModel
        The chosen candidate refitted on all of the data.
    table : list of dict
        One row per candidate, in candidate order: ``description``, ``observables`` (config),
        ``n_lift``, ``ridge``, ``rcond``, ``score`` (``sqrt(mean_h nrmse_h^2)`` over horizons
        1..``horizon``, pooled over folds; lower is better), ``nrmse_at_horizon``,
        ``rmse_at_horizon`` (output units), ``nrmse_one_step``, ``fold_scores``, ``min_rank``,
        ``status``, ``fit_s`` / ``score_s`` (seconds spent fitting its folds from the sums and
        scoring them) and ``chosen``.
    best : dict
        The chosen candidate's row.
    candidates : list of Candidate
        The candidates, in table order.
    horizon : int
        Horizon of the score, in samples.
    folds : int or None
        Number of cross-validation folds (None: scored on a given validation set).
    info : dict
        ``sums_s`` (wall seconds of the Gram sums of every piece), ``stride``, ``tolerance``,
        numbers of pieces and liftings, held-out samples per fold.
    """

    model: KoopmanModel
    table: list[dict[str, Any]]
    best: dict[str, Any]
    candidates: list[Candidate]
    horizon: int
    folds: int | None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def best_candidate(self) -> Candidate:
        """The chosen :class:`Candidate`."""
        return self.candidates[self.best["index"]]

    def to_json(self, path: str | Path) -> Path:
        """Write the table and the choice as JSON (inf scores as null)."""
        path = Path(path)
        doc = {"horizon": self.horizon, "folds": self.folds, "best": self.best, "info": self.info, "table": self.table}
        write_text_atomic(path, json.dumps(to_jsonable(doc), indent=2))
        return path

    def to_csv(self, path: str | Path) -> Path:
        """Write the table as CSV (lists and configs as JSON text)."""
        import csv

        path = Path(path)
        keys = list(self.table[0])
        with atomic_open(path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=keys)
            w.writeheader()
            for r in self.table:
                w.writerow({k: json.dumps(to_jsonable(v)) if isinstance(v, (list, dict)) else v for k, v in r.items()})
        return path

    def save(self, out_dir: str | Path, *, figure: bool = True) -> dict[str, Path]:
        """Write ``selection.json``, ``selection.csv``, ``selected_model.npz`` and ``selection_scores.png``."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        paths = {"json": self.to_json(out / "selection.json"), "csv": self.to_csv(out / "selection.csv"),
                 "model": self.model.save(out / "selected_model.npz")}
        if figure:
            from koopmpc.plotting.selection import plot_selection

            paths["figure"] = plot_selection(self.table, out / "selection_scores.png", horizon=self.horizon,
                                             dt=self.model.dt)
        return paths


def choose(table: Sequence[dict[str, Any]], tolerance: float) -> int:
    """Index of the smallest model (fewest lifted states) whose score is within ``tolerance`` of the best.

    A row qualifies when ``score <= best * (1 + tolerance) + SCORE_FLOOR``; among qualifying
    rows of the same size the lower score wins. Fewer states make the MPC and the filter
    cheaper, and a model within 1 % of the best predicts as well for control.
    """
    finite = [r for r in table if math.isfinite(r["score"])]
    if not finite:
        raise KoopmpcError("no candidate could be scored: " + "; ".join(sorted({r["status"] for r in table}))[:500])
    best = min(r["score"] for r in finite)
    ok = [r for r in finite if r["score"] <= best * (1 + tolerance) + SCORE_FLOOR]
    return min(ok, key=lambda r: (r["n_lift"], r["score"], r["index"]))["index"]


# ---------------------------------------------------------------------- the search
#: liftings scored per executor call (bounds the memory of the shipped sums)
LIFTINGS_PER_BATCH = 8


def select(
    data: Dataset,
    candidates: Any = None,
    *,
    validation: Dataset | None = None,
    horizon: int = 30,
    executor: Any = None,
    folds: int = 5,
    stride: int | None = None,
    tolerance: float = 0.01,
    progress: bool = True,
) -> SelectionResult:
    """Choose the lifting and regularisation that predict best over ``horizon`` steps on held-out data.

    Parameters
    ----------
    data : Dataset
        Training recordings (outputs e.g. in mm). The chosen candidate is refitted on all of it.
    candidates : sequence of Candidate or Observable, dict, or None
        The search space: candidates (an Observable is ``Candidate(obs)``, no ridge), a grid
        ``{"observables": [...], "ridge": [...], "rcond": [...]}`` (:func:`candidate_grid`),
        or None for :func:`default_candidates` (delays 0..15 with and without input delays,
        quadratic chains, ridge on a log grid).
    validation : Dataset, optional
        Held-out recordings to score on; without one, leave-episodes-out cross-validation
        over ``folds`` folds of ``data`` (:func:`fold_pieces`).
    horizon : int
        Horizon of the score in samples (default 30: the MPC's 1 s at 30 Hz). The score is
        ``sqrt(mean_h nrmse_h^2)`` over ``h = 1..horizon``, with each output's error divided by
        its range over the held-out data (``data`` in cross-validation).
    executor : str or Executor, optional
        ``"sequential"``, ``"process"``, ``"dask"`` or an Executor from
        :func:`koopmpc.parallel.get_executor` (borrowed, not closed); default sequential.
    folds : int
        Cross-validation folds (>= 2; ignored with ``validation``).
    stride : int, optional
        Score from every ``stride``-th start (default ``horizon``: the predictions tile the
        held-out data, every sample is the target once per horizon; consecutive starts share
        almost all of their horizon, so more starts add cost rather than information).
    tolerance : float
        Relative slack of :func:`choose`: the smallest model within it of the best score wins.
    progress : bool
        Show tqdm bars (on a terminal) when the executor is made here.

    Returns
    -------
    SelectionResult
        ``.model`` (refitted on ``data``), ``.table`` (one row per candidate), ``.best``.

    Raises
    ------
    KoopmpcError
        For bad arguments (named), or when no candidate can be fitted and scored.

    Examples
    --------
    >>> import numpy as np
    >>> from koopmpc import Dataset, Delays
    >>> from koopmpc.selection import select
    >>> rng = np.random.default_rng(0)
    >>> u = rng.normal(size=(600, 1)); x = np.zeros((600, 2))
    >>> for t in range(599):
    ...     x[t + 1] = [0.9 * x[t, 0] + 0.2 * x[t, 1], 0.7 * x[t, 1] + u[t, 0]]
    >>> data = Dataset(x[:, :1], u, dt=0.1)   # only the first state is measured
    >>> result = select(data, [Delays(0), Delays(1, input_delays=1), Delays(3, input_delays=3)],
    ...                 horizon=10, progress=False)
    >>> result.best["description"]
    'Delays(n_delays=1, input_delays=1), ridge=0'
    """
    if not isinstance(data, Dataset):
        raise KoopmpcError(f"data must be a koopmpc.Dataset, got {type(data).__name__}")
    if validation is not None:
        if not isinstance(validation, Dataset):
            raise KoopmpcError(f"validation must be a koopmpc.Dataset or None, got {type(validation).__name__}")
        if (validation.n_outputs, validation.n_inputs) != (data.n_outputs, data.n_inputs):
            raise KoopmpcError(
                f"validation has {validation.n_outputs} outputs and {validation.n_inputs} inputs; data has "
                f"{data.n_outputs} and {data.n_inputs}"
            )
        if not np.isclose(validation.dt, data.dt, rtol=1e-9, atol=0.0):
            raise KoopmpcError(f"validation.dt = {validation.dt} differs from data.dt = {data.dt}")
    horizon = positive_int(horizon, "horizon")
    hs = check_horizons(horizon, "horizon")
    stride = horizon if stride is None else positive_int(stride, "stride")
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)) or not (
        math.isfinite(tolerance) and tolerance >= 0
    ):
        raise KoopmpcError(f"tolerance must be a finite number >= 0, got {tolerance!r}")
    cands = as_candidates(candidates, data)
    dt = data.dt
    if validation is None:
        by_fold = fold_pieces(data, folds)
        pieces = [(y, u, k) for k, part in enumerate(by_fold) for y, u in part]
        held_out = tuple(Dataset.concat([Dataset(y, u, dt) for y, u in part]) for part in by_fold)
        rng = range_of_outputs(data)
    else:
        pieces = [(y, u, -1) for y, u in data.iter_arrays()]
        held_out = (validation,)
        rng = range_of_outputs(validation)

    liftings: dict[Observable, list[tuple[int, float, float | None]]] = {}
    for i, c in enumerate(cands):
        liftings.setdefault(c.observables, []).append((i, c.ridge, c.rcond))
    delay_lifts = [o for o in liftings if type(o) is Delays]
    max_lag = max((o.offset for o in delay_lifts), default=0)
    has_nan = [not np.isfinite(y).all() for y, _, _ in pieces]

    sum_tasks: list[_SumsTask] = []
    sum_keys: list[tuple[Any, int]] = []  # ("window", piece) or (observable, piece)
    for i, (y, u, _) in enumerate(pieces):
        if delay_lifts and not has_nan[i]:
            sum_tasks.append(_SumsTask(y, u, dt, max_lag=max_lag))
            sum_keys.append(("window", i))
    for obs in liftings:
        for i, (y, u, _) in enumerate(pieces):
            if type(obs) is not Delays or has_nan[i]:
                sum_tasks.append(_SumsTask(y, u, dt, observables=obs))
                sum_keys.append((obs, i))

    own = executor is None or isinstance(executor, str)
    ex = get_executor(executor or "sequential", progress=progress) if own else executor
    if not isinstance(ex, Executor) and not callable(getattr(ex, "map", None)):
        raise KoopmpcError(f"executor must be None, an executor kind or an Executor, got {type(executor).__name__}")
    try:
        t0 = time.perf_counter()
        sums = dict(zip(sum_keys, ex.map(_piece_sums, sum_tasks, desc="selection: Gram sums")))
        sums_s = time.perf_counter() - t0
        rows: dict[int, dict[str, Any]] = {}
        items = list(liftings.items())
        for start in range(0, len(items), LIFTINGS_PER_BATCH):
            batch = []
            for obs, regs in items[start : start + LIFTINGS_PER_BATCH]:
                accs = [
                    _delay_accumulator(obs, sums[("window", i)], max_lag, y, u, dt)
                    if type(obs) is Delays and not has_nan[i] else sums[(obs, i)]
                    for i, (y, u, _) in enumerate(pieces)
                ]
                batch.append(_ScoreTask(obs, tuple(regs), _merged(accs), _fold_sums(accs, pieces, validation),
                                        held_out, dt, hs, stride, rng))
            desc = f"selection: liftings {start + 1}-{start + len(batch)} of {len(items)}"
            for part in ex.map(_score_lifting, batch, desc=desc):
                rows.update({r["index"]: r for r in part})
    finally:
        if own:
            ex.close()

    table = []
    for i, c in enumerate(cands):
        r = rows[i]
        obs = c.observables
        table.append({
            "index": i, "description": c.describe(), "observables": obs.to_config(),
            "family": type(obs).__name__, "n_delays": getattr(obs, "n_delays", None),
            "input_delays": getattr(obs, "input_delays", None), "n_lift": r["n_lift"], "ridge": c.ridge,
            "rcond": c.rcond, "score": r["score"], "nrmse_at_horizon": r["nrmse_at_horizon"],
            "rmse_at_horizon": r["rmse_at_horizon"], "nrmse_one_step": r["nrmse_one_step"],
            "fold_scores": r["fold_scores"], "min_rank": r["min_rank"], "n_regressors": r["n_regressors"],
            "status": r["status"], "fit_s": r["fit_s"], "score_s": r["score_s"], "chosen": False,
        })
    chosen = choose(table, float(tolerance))
    table[chosen]["chosen"] = True
    model = cands[chosen].fit(data)
    model.fit_info["selection"] = {"description": table[chosen]["description"], "score": table[chosen]["score"],
                                   "horizon": horizon, "candidates": len(cands)}
    info = {"sums_s": sums_s, "stride": stride, "tolerance": float(tolerance), "pieces": len(pieces),
            "liftings": len(liftings), "held_out_samples": [d.n_samples for d in held_out]}
    return SelectionResult(model, table, table[chosen], cands, horizon, None if validation is not None else folds,
                           info)


def _merged(accs: Sequence[HDMDAccumulator]) -> HDMDAccumulator:
    total = copy.deepcopy(accs[0])
    for a in accs[1:]:
        total.merge(a)
    return total


def _fold_sums(accs: Sequence[HDMDAccumulator], pieces: Sequence[tuple[Any, Any, int]],
               validation: Dataset | None) -> tuple[HDMDAccumulator | None, ...]:
    """Each fold's held-out sums (to subtract from the total); ``(None,)`` with a validation set."""
    if validation is not None:
        return (None,)
    n_folds = max(k for _, _, k in pieces) + 1
    return tuple(_merged([a for a, (_, _, k) in zip(accs, pieces) if k == fold]) for fold in range(n_folds))


def cross_validation_models(
    data: Dataset, candidate: Candidate, folds: int = 5, *, max_lag: int | None = None
) -> list[KoopmanModel]:
    """The models :func:`select` scores for one candidate, fold by fold, fitted by subtraction.

    Fold ``k``'s model is solved from the total sums minus fold ``k``'s; it equals
    ``candidate.fit(fold_training_data(data, folds)[k])`` up to rounding. A ``Delays``
    candidate's sums are taken, as in :func:`select`, from the window Gram of ``max_lag``
    lags (default: its own ``offset``; :func:`select` uses the largest among its candidates).
    """
    if not isinstance(candidate, Candidate):
        raise KoopmpcError(f"candidate must be a Candidate, got {type(candidate).__name__}")
    obs = candidate.observables
    lag = obs.offset if max_lag is None else positive_int(max_lag, "max_lag", minimum=0)
    if type(obs) is Delays and lag < obs.offset:
        raise KoopmpcError(f"max_lag must be >= the candidate's offset {obs.offset}, got {lag}")
    by_fold = fold_pieces(data, folds)
    pieces = [(y, u, k) for k, part in enumerate(by_fold) for y, u in part]
    accs = []
    for y, u, _ in pieces:
        if type(obs) is Delays and np.isfinite(y).all():
            M = _piece_sums(_SumsTask(y, u, data.dt, max_lag=lag))
            accs.append(_delay_accumulator(obs, M, lag, y, u, data.dt))
        else:
            accs.append(_piece_sums(_SumsTask(y, u, data.dt, observables=obs)))
    total = _merged(accs)
    models = []
    for sums in _fold_sums(accs, pieces, None):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumericalWarning)
            held_out = cast(HDMDAccumulator, sums)  # no validation set: every fold has its sums
            models.append(copy.deepcopy(total).subtract(held_out).solve(data.dt, ridge=candidate.ridge,
                                                                        rcond=candidate.rcond))
    return models


__all__ = [
    "DEFAULT_DELAYS",
    "DEFAULT_POLYNOMIAL_DELAYS",
    "DEFAULT_RCOND",
    "DEFAULT_RELATIVE_RIDGE",
    "SCORE_FLOOR",
    "Candidate",
    "SelectionResult",
    "candidate_grid",
    "choose",
    "cross_validation_models",
    "default_candidates",
    "fold_pieces",
    "fold_training_data",
    "ridge_reference",
    "select",
]
