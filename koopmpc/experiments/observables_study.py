"""The paper's observables study (Figs. conv_mono and conv_delay).

One-step e_RMS on the verification half versus the number of training samples, for monomials
of order 1..11 and for 0..10 delays, with the paper's metric and its robust companions
(:class:`koopmpc.metrics.OneStepError`), plus a sweep over marker noise: the paper's metric
divides by the motion of one sample, so marker noise dominates it (``docs/reproduction.md``, section 2).
"""

from __future__ import annotations

import csv
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.files import atomic_open
from koopmpc.fit import fit_hdmd
from koopmpc.observables import Delays, Monomials, Observable
from koopmpc.parallel import Executor, run_tasks


def make_observable(family: str, size: int) -> Observable:
    """``Delays(size)`` for ``family="delays"``, ``Monomials(size)`` for ``"monomials"``."""
    if family == "delays":
        return Delays(size)
    if family == "monomials":
        return Monomials(size)
    raise KoopmpcError(f"family must be 'delays' or 'monomials', got {family!r}")


def subset_per_episode(data: Dataset, n_samples: int) -> Dataset:
    """The first ``n_samples`` samples, taken from every episode in proportion to its length.

    The training half holds both input regimes as separate episodes; a small training set
    should sample both, as the paper's does.
    """
    total = data.n_samples
    if n_samples >= total:
        return data
    if n_samples < data.n_episodes:
        raise KoopmpcError(f"n_samples must be >= the number of episodes ({data.n_episodes}), got {n_samples}")
    parts = []
    for ep in data.episodes:
        k = max(1, round(n_samples * ep.n_samples / total))
        parts.append(ep if k >= ep.n_samples else ep.split(k / ep.n_samples)[0])
    return Dataset.concat(parts)


def add_marker_noise(data: Dataset, std_mm: float, seed: int) -> Dataset:
    """A copy of ``data`` with i.i.d. Gaussian noise of ``std_mm`` added to every output.

    Equivalent in distribution to the arm's own marker noise, so one clean recording serves a
    whole noise sweep. NaN entries stay NaN.
    """
    if std_mm < 0 or not np.isfinite(std_mm):
        raise KoopmpcError(f"std_mm must be a finite number >= 0, got {std_mm}")
    if std_mm == 0:
        return data
    rng = np.random.default_rng(seed)
    eps = [
        Dataset(y + rng.normal(scale=std_mm, size=y.shape), u, data.dt,
                output_names=data.output_names, input_names=data.input_names)
        for y, u in data.iter_arrays()
    ]
    return Dataset.concat(eps)


@dataclass(frozen=True)
class StudyTask:
    """One observable evaluated at several training sizes (one unit of parallel work)."""

    family: str
    size: int
    sample_counts: tuple[int, ...]
    train: Dataset
    verify: Dataset
    label: str = ""

    def run(self) -> list[dict[str, Any]]:
        """:func:`evaluate_task` of this task (in a worker process)."""
        return evaluate_task(self)


def evaluate_task(task: StudyTask) -> list[dict[str, Any]]:
    """Fit ``task``'s observable on growing training subsets; one-step errors on ``verify``.

    Returns one row per training size with the paper's ``rms``, ``aggregate``, ``median``,
    ``rmse_mm``, ``n_lift`` and the fit time. A size with too few samples for the lifted
    dimension is recorded with ``rms = None`` and the reason.
    """
    obs = make_observable(task.family, task.size)
    rows = []
    for n in task.sample_counts:
        row: dict[str, Any] = {"family": task.family, "size": task.size, "n_samples": int(n), "label": task.label,
                               "n_lift": obs.n_features(task.train.n_outputs, task.train.n_inputs)}
        try:
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", NumericalWarning)
                model = fit_hdmd(subset_per_episode(task.train, int(n)), obs)
            row["fit_s"] = time.perf_counter() - t0
            err = model.one_step_errors(task.verify)
            row.update(rms=err.rms, aggregate=err.aggregate, median=err.median, rmse_mm=err.rmse,
                       n_pairs=err.n_pairs, n_stationary=err.n_stationary, rank=model.fit_info["rank"])
        except KoopmpcError as exc:
            row.update(rms=None, aggregate=None, median=None, rmse_mm=None, reason=str(exc))
        rows.append(row)
    return rows


@dataclass
class ObservablesStudy:
    """Rows of the study (one dict per observable x training size x label)."""

    rows: list[dict[str, Any]] = field(default_factory=list)

    def final(self, family: str, metric: str = "rms", label: str = "") -> dict[str, float | None]:
        """``{size: metric}`` at the largest training size, for the summary."""
        out: dict[str, float | None] = {}
        for r in self.rows:
            if r["family"] != family or r["label"] != label:
                continue
            best = max((q for q in self.rows if q["family"] == family and q["size"] == r["size"]
                        and q["label"] == label), key=lambda q: q["n_samples"])
            out[str(r["size"])] = best[metric]
        return dict(sorted(out.items(), key=lambda kv: int(kv[0])))

    def to_csv(self, path: str | Path) -> None:
        """Write every row to CSV."""
        keys = ["label", "family", "size", "n_lift", "n_samples", "rms", "aggregate", "median", "rmse_mm",
                "n_pairs", "n_stationary", "rank", "fit_s", "reason"]
        with atomic_open(path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
            w.writeheader()
            for r in self.rows:
                w.writerow(r)


def run_observables_study(
    train: Dataset,
    verify: Dataset,
    *,
    delays: Sequence[int] = tuple(range(11)),
    monomial_orders: Sequence[int] = tuple(range(1, 12)),
    sample_counts: Sequence[int] = (2000, 4000, 8000, 16000, 27000),
    executor: Executor | None = None,
    label: str = "",
) -> ObservablesStudy:
    """Run the paper's study: every observable at every training size.

    Parameters
    ----------
    train, verify : Dataset
        Training and verification halves (outputs in mm).
    delays, monomial_orders : sequence of int
        The delay counts and monomial orders to study (paper: 0..10 and 1..11).
    sample_counts : sequence of int
        Training sizes (clipped to the training set's length).
    executor : Executor, optional
        From :func:`koopmpc.parallel.get_executor`; in this process when None
        (:func:`koopmpc.parallel.run_tasks`).
    label : str
        Tag stored in every row (e.g. the marker noise level).
    """
    counts = tuple(sorted({min(int(n), train.n_samples) for n in sample_counts}))
    tasks = [StudyTask("delays", d, counts, train, verify, label) for d in delays]
    tasks += [StudyTask("monomials", k, counts, train, verify, label) for k in monomial_orders]
    results = run_tasks(tasks, executor, desc=f"observables study {label}".strip())
    return ObservablesStudy([row for rows in results for row in rows])
