"""Figures of the prediction studies: convergence (Figs. conv_mono, conv_delay), noise
sensitivity, and the 20-second reconstruction (Fig. predResults)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from koopmpc.plotting._common import pyplot, save_figure


def plot_convergence(
    rows: Sequence[dict[str, Any]], family: str, path: str | Path, *, label: str = "",
    metrics: Sequence[str] = ("rms", "aggregate"),
) -> Path:
    """One-step error vs training samples, one line per observable size, one panel per metric.

    ``rows`` are :class:`koopmpc.experiments.observables_study.ObservablesStudy` rows.
    """
    plt = pyplot()
    fig, axes = plt.subplots(1, len(metrics), figsize=(5.2 * len(metrics), 4.0), squeeze=False)
    sel = [r for r in rows if r["family"] == family and r["label"] == label and r.get("rms") is not None]
    sizes = sorted({r["size"] for r in sel})
    cmap = plt.get_cmap("viridis")
    titles = {"rms": "paper's e_RMS (per-sample ratio)", "aggregate": "ratio of sums (robust)",
              "median": "median per-sample ratio"}
    for ax, metric in zip(axes[0], metrics):
        for i, s in enumerate(sizes):
            pts = sorted((r["n_samples"], r[metric]) for r in sel if r["size"] == s)
            n, e = zip(*pts)
            name = f"{s} delays" if family == "delays" else f"order {s}"
            ax.plot(n, e, "o-", color=cmap(i / max(1, len(sizes) - 1)), label=name, ms=3)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("training samples")
        ax.set_ylabel("one-step error")
        ax.set_title(titles.get(metric, metric))
        ax.grid(True, which="both", alpha=0.3)
    axes[0][-1].legend(fontsize=7, ncol=2)
    name = "time-delay" if family == "delays" else "monomial"
    fig.suptitle(f"One-step error vs training samples, {name} observables {label}".strip())
    return save_figure(fig, path)


def plot_noise_sweep(rows: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """Final one-step errors vs marker noise: paper's metric (left) and ratio of sums (right).

    Rows carry ``label`` = the noise level in mm as a string and are taken at their largest
    training size.
    """
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10.5, 4.0))
    cases = sorted({(r["family"], r["size"]) for r in rows})
    noises = sorted({float(r["label"]) for r in rows})
    for fam, size in cases:
        for ax, metric in zip(axes, ("rms", "aggregate")):
            vals = []
            for nz in noises:
                cand = [r for r in rows if r["family"] == fam and r["size"] == size and float(r["label"]) == nz]
                best = max(cand, key=lambda r: r["n_samples"]) if cand else None
                vals.append(np.nan if best is None or best[metric] is None else best[metric])
            style = "o-" if fam == "delays" else "s--"
            ax.plot([max(nz, 1e-3) for nz in noises], vals, style, ms=4,
                    label=f"{size} delays" if fam == "delays" else f"monomials {size}")
    for ax, title in zip(axes, ("paper's e_RMS", "ratio of sums")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("marker noise std (mm; 0 drawn at 1e-3)")
        ax.set_ylabel("one-step error")
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
    axes[1].legend(fontsize=7, ncol=2)
    fig.suptitle("Sensitivity of the one-step metrics to marker noise")
    return save_figure(fig, path)


def plot_reconstruction(rec: Any, path: str | Path, *, marker: int = 14) -> Path:
    """x, y, z of one marker (default the tip marker of muscle 2) measured vs reconstructed,
    and the per-sample RMS error (the paper's Fig. predResults)."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.0), gridspec_kw={"width_ratios": [2, 1]})
    ax = axes[0]
    for k, (axis, color) in enumerate(zip("xyz", ("C0", "C1", "C2"))):
        j = 3 * marker + k
        ax.plot(rec.t_s, rec.y_true[:, j], color=color, label=f"{axis} measured")
        ax.plot(rec.t_s, rec.y_pred[:, j], "--", color=color, label=f"{axis} model")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"marker {marker} position (mm)")
    ax.legend(fontsize=7, ncol=3)
    ax.set_title(f"{rec.t_s[-1]:.0f} s reconstruction from a step, known inputs")
    axes[1].plot(rec.t_s, rec.rms_per_sample_mm, color="k")
    axes[1].set_xlabel("time (s)")
    axes[1].set_ylabel("RMS error over markers (mm)")
    axes[1].set_title(f"overall RMS {rec.rms_mm:.1f} mm")
    axes[1].grid(True, alpha=0.3)
    return save_figure(fig, path)
