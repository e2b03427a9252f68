"""Figures of model selection: score against model size, and prediction error against horizon."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from koopmpc.plotting._common import pyplot, save_figure


def plot_selection(
    table: Sequence[dict[str, Any]], path: str | Path, *, horizon: int = 30, dt: float | None = None
) -> Path:
    """Score (normalised multi-step error, log scale) against lifted size, one marker per candidate.

    ``table`` is :attr:`koopmpc.selection.SelectionResult.table`. Each lifting family (delays
    without input delays, with input delays, chains) has its own colour; for each lifting only
    its best regularisation is joined by a line; the chosen candidate is circled.
    """
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.0, 4.2))
    rows = [r for r in table if r.get("score") is not None and math.isfinite(r["score"])]

    def family(r: dict[str, Any]) -> str:
        if r.get("family") == "Delays":
            return "delays + input delays" if r.get("input_delays") else "delays"
        return str(r.get("family"))

    names = sorted({family(r) for r in rows})
    colours = plt.get_cmap("tab10")
    for i, name in enumerate(names):
        sel = [r for r in rows if family(r) == name]
        ax.scatter([r["n_lift"] for r in sel], [r["score"] for r in sel], s=10, alpha=0.35, color=colours(i))
        best: dict[int, float] = {}
        for r in sel:
            best[r["n_lift"]] = min(best.get(r["n_lift"], math.inf), r["score"])
        xs = sorted(best)
        ax.plot(xs, [best[x] for x in xs], "o-", ms=3, color=colours(i), label=f"{name} (best regularisation)")
    chosen = [r for r in table if r.get("chosen")]
    if chosen:
        c = chosen[0]
        ax.scatter([c["n_lift"]], [c["score"]], s=140, facecolors="none", edgecolors="k", linewidths=1.5,
                   label=f"chosen: {c['description']}", zorder=5)
    ax.set_yscale("log")
    if rows:  # a diverged candidate must not squash the rest
        low = min(r["score"] for r in rows)
        ax.set_ylim(top=min(max(r["score"] for r in rows) * 1.5, max(low * 300, 1e-12)))
    ax.set_xlabel("lifted states n")
    span = f"1..{horizon} samples" + (f" ({horizon * dt:.2g} s)" if dt else "")
    ax.set_ylabel(f"held-out error over {span}\n(RMS, fraction of output range)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    n_failed = len(table) - len(rows)
    ax.set_title(f"{len(table)} candidates" + (f" ({n_failed} not scored)" if n_failed else ""), fontsize=9)
    return save_figure(fig, path)


def plot_prediction_errors(errors: Any, path: str | Path, *, title: str | None = None) -> Path:
    """Open-loop prediction error against horizon: output units (left) and normalised (right).

    ``errors`` is one :class:`koopmpc.prediction.PredictionErrors` or a mapping label -> one,
    drawn as one line each (thin lines: the episodes).
    """
    plt = pyplot()
    items: Mapping[str, Any] = errors if isinstance(errors, Mapping) else {"model": errors}
    fig, axes = plt.subplots(1, 2, figsize=(10.0, 3.8))
    colours = plt.get_cmap("tab10")
    for i, (label, pe) in enumerate(items.items()):
        t = np.asarray(pe.horizons_s)
        for ax, total, per_episode in ((axes[0], pe.rmse, pe.episode_rmse), (axes[1], pe.nrmse, pe.episode_nrmse)):
            ax.plot(t, total, "o-", ms=3, color=colours(i), label=label)
            if per_episode.shape[0] > 1:
                for row in per_episode:
                    ax.plot(t, row, "-", lw=0.7, alpha=0.4, color=colours(i))
    axes[0].set_ylabel("RMS error (output units)")
    axes[1].set_ylabel("RMS error / output range")
    for ax in axes:
        ax.set_xlabel("prediction horizon [s]")
        ax.grid(True, alpha=0.3)
        ax.set_ylim(bottom=0)
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path)


__all__ = ["plot_prediction_errors", "plot_selection"]
