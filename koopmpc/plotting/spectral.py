"""Figures of the Koopman spectrum (paper, Fig. "eig"): eigenvalues sized by mode power."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from koopmpc.errors import KoopmpcError
from koopmpc.plotting._common import pyplot, save_figure
from koopmpc.spectral.reduce import reduced_modes
from koopmpc.spectral.spectrum import Spectrum

KEPT_COLOR = "tab:green"  # the paper's colour for the kept modes
OTHER_COLOR = "0.45"
UNSTABLE_EDGE = "tab:red"


def plot_eigenvalues(
    spectrum: Spectrum,
    path: str | Path,
    *,
    kept: Sequence[int] | np.ndarray | Any | None = None,
    zoom: float | None = 0.1,
    max_bubble: float = 400.0,
    title: str | None = None,
) -> Path:
    """Eigenvalues in the complex plane, bubble area proportional to mode power (paper, Fig. "eig").

    Parameters
    ----------
    spectrum : Spectrum
        From :func:`koopmpc.spectral.spectrum`; without power all bubbles have one size.
    path : str or Path
        Output PNG.
    kept : sequence of int or KoopmanModel, optional
        Indices of kept modes (into ``spectrum``), or a model returned by
        :func:`koopmpc.spectral.reduce` (its ``fit_info["kept_modes"]``); drawn in green.
    zoom : float or None
        Half-width of a second panel centred on ``(1, 0)``, where the slow modes of a
        finely sampled system crowd (paper, bottom panel); None for one panel.
    max_bubble : float
        Marker area (points^2) of the most powerful mode.
    title : str, optional
        Figure title.

    Returns
    -------
    Path
        ``path``. Unstable modes (``|lambda| > 1 + tol``) have a red edge.
    """
    if zoom is not None and (isinstance(zoom, bool) or not np.isfinite(zoom) or zoom <= 0):
        raise KoopmpcError(f"zoom must be a positive number or None, got {zoom!r}")
    plt = pyplot()
    lam = spectrum.eigenvalues
    mask = _kept_mask(spectrum, kept)
    sizes = _bubble_sizes(spectrum, max_bubble)
    edge_widths = np.where(np.isin(np.arange(lam.size), spectrum.unstable), 1.5, 0.0)
    panels = 1 if zoom is None else 2
    fig, axes = plt.subplots(1, panels, figsize=(5.2 * panels, 5.0), squeeze=False)
    theta = np.linspace(0.0, 2.0 * np.pi, 721)
    for k, ax in enumerate(axes[0]):
        ax.plot(np.cos(theta), np.sin(theta), color="0.6", lw=0.8, ls="--", zorder=0)
        ax.axhline(0.0, color="0.85", lw=0.6, zorder=0)
        ax.axvline(0.0, color="0.85", lw=0.6, zorder=0)
        for sel, color, label in ((~mask, OTHER_COLOR, "other modes"), (mask, KEPT_COLOR, "kept modes")):
            if sel.any():
                ax.scatter(
                    lam.real[sel],
                    lam.imag[sel],
                    s=sizes[sel],
                    c=color,
                    alpha=0.55,
                    edgecolors=UNSTABLE_EDGE,
                    linewidths=edge_widths[sel],
                    label=label,
                    zorder=2,
                )
        ax.set_aspect("equal")
        ax.set_xlabel("Re $\\lambda$")
        ax.set_ylabel("Im $\\lambda$")
        if k == 1:
            half = float(zoom)  # type: ignore[arg-type]  # zoom is not None with two panels
            ax.set_xlim(1.0 - half, 1.0 + half)
            ax.set_ylim(-half, half)
            ax.set_title(f"near (1, 0), half-width {half:g}")
        else:
            r = max(1.05, float(np.abs(lam).max()) * 1.05)
            ax.set_xlim(-r, r)
            ax.set_ylim(-r, r)
            n_kept = int(mask.sum())
            what = f"{n_kept} kept of {lam.size}" if kept is not None else f"{lam.size} modes"
            size_note = "size ~ mode power" if spectrum.has_power else "no power: uniform size"
            ax.set_title(f"Koopman eigenvalues ({what}; {size_note})")
            if kept is not None:
                ax.legend(loc="lower left", fontsize=8, markerscale=0.5)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_mode_power(
    spectrum: Spectrum,
    path: str | Path,
    *,
    kept: Sequence[int] | np.ndarray | Any | None = None,
    top: int | None = None,
    title: str | None = None,
) -> Path:
    """Mode power sorted in decreasing order (stems, log scale) with its cumulative share.

    Parameters
    ----------
    spectrum : Spectrum
        Must carry power (computed with data).
    path : str or Path
        Output PNG.
    kept : sequence of int or KoopmanModel, optional
        Kept modes, drawn in green (see :func:`plot_eigenvalues`).
    top : int, optional
        Show only the ``top`` most powerful modes.
    title : str, optional

    Returns
    -------
    Path
    """
    plt = pyplot()
    power = spectrum.power  # raises a clear error without power
    order = np.argsort(-power, kind="stable")
    if top is not None:
        if isinstance(top, bool) or not isinstance(top, (int, np.integer)) or top < 1:
            raise KoopmpcError(f"top must be a positive integer or None, got {top!r}")
        order = order[: int(top)]
    mask = _kept_mask(spectrum, kept)[order]
    x = np.arange(1, order.size + 1)
    fig, ax = plt.subplots(figsize=(8.0, 4.0))
    floor = max(float(power[order].min()), 1e-300)
    for sel, color, label in ((~mask, OTHER_COLOR, "other modes"), (mask, KEPT_COLOR, "kept modes")):
        if sel.any():
            ax.vlines(x[sel], floor, power[order][sel], color=color, lw=1.2)
            ax.scatter(x[sel], power[order][sel], s=12, c=color, label=label, zorder=3)
    ax.set_yscale("log")
    ax.set_xlabel("mode rank by power")
    ax.set_ylabel("mode power  mean $|\\phi_i(z)|$")
    twin = ax.twinx()
    total = power.sum()
    twin.plot(x, np.cumsum(power[order]) / total if total > 0 else np.zeros(x.size), color="tab:blue", lw=1.0)
    twin.set_ylim(0.0, 1.02)
    twin.set_ylabel("cumulative share of power", color="tab:blue")
    if kept is not None:
        ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title or f"Koopman mode power ({spectrum.n_modes} modes, {spectrum.n_power_samples} states)")
    fig.tight_layout()
    return save_figure(fig, path)


REDUCED_MARKERS = ("o", "s", "^", "D", "v", "P", "X")


def plot_reduced_eigenvalues(
    spectrum: Spectrum,
    models: Mapping[str, Any],
    path: str | Path,
    *,
    zoom: float | None = 0.1,
    title: str | None = None,
) -> Path:
    """Eigenvalues of reduced models over the full model's (grey bubbles sized by mode power).

    Parameters
    ----------
    spectrum : Spectrum
        The full model's (with power for bubble sizes).
    models : mapping of str to KoopmanModel
        Label -> reduced model; each drawn with its own marker and colour.
    path : str or Path
        Output PNG.
    zoom : float or None
        Half-width of a second panel centred on ``(1, 0)``; None for one panel.
    title : str, optional

    Returns
    -------
    Path
    """
    plt = pyplot()
    lam = spectrum.eigenvalues
    sizes = _bubble_sizes(spectrum, 300.0)
    panels = 1 if zoom is None else 2
    fig, axes = plt.subplots(1, panels, figsize=(5.4 * panels, 5.2), squeeze=False)
    theta = np.linspace(0.0, 2.0 * np.pi, 721)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, ax in enumerate(axes[0]):
        ax.plot(np.cos(theta), np.sin(theta), color="0.6", lw=0.8, ls="--", zorder=0)
        ax.scatter(lam.real, lam.imag, s=sizes, c=OTHER_COLOR, alpha=0.35, label=f"full (n={lam.size})", zorder=1)
        for i, (label, model) in enumerate(models.items()):
            ev = np.linalg.eigvals(np.asarray(model.A))
            ax.scatter(ev.real, ev.imag, s=22, marker=REDUCED_MARKERS[i % len(REDUCED_MARKERS)],
                       facecolors="none", edgecolors=colors[i % len(colors)], linewidths=1.1,
                       label=f"{label} (n={ev.size})", zorder=3)
        ax.set_aspect("equal")
        ax.set_xlabel("Re $\\lambda$")
        ax.set_ylabel("Im $\\lambda$")
        if k == 1:
            ax.set_xlim(1.0 - float(zoom), 1.0 + float(zoom))  # type: ignore[arg-type]
            ax.set_ylim(-float(zoom), float(zoom))  # type: ignore[arg-type]
            ax.set_title(f"near (1, 0), half-width {zoom:g}")
        else:
            r = max(1.05, float(np.abs(lam).max()) * 1.05)
            ax.set_xlim(-r, r)
            ax.set_ylim(-r, r)
            ax.set_title("Koopman eigenvalues: full model and reductions")
            ax.legend(loc="lower left", fontsize=7, markerscale=0.7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_output_modes(
    models: Mapping[str, Any],
    path: str | Path,
    *,
    n_modes: int = 4,
    group: int = 3,
    title: str | None = None,
) -> Path:
    """The slowest modes of each model in output (marker) space, side by side.

    Each panel is one model; a line per mode (one per conjugate pair) gives, for each marker
    (``group`` consecutive output coordinates), the norm of the mode's output shape
    (:func:`koopmpc.spectral.reduced_modes`, unit norm over all outputs), labelled by its
    eigenvalue's magnitude and frequency.

    Parameters
    ----------
    models : mapping of str to KoopmanModel
        Label -> model (the full one and reductions).
    path : str or Path
    n_modes : int
        Modes drawn per model (the slowest: largest ``|lambda|``).
    group : int
        Output coordinates per marker (3 for x, y, z).
    title : str, optional

    Returns
    -------
    Path
    """
    plt = pyplot()
    fig, axes = plt.subplots(1, len(models), figsize=(3.6 * max(1, len(models)), 3.4), squeeze=False, sharey=True)
    for ax, (label, model) in zip(axes[0], models.items()):
        lam, Y = reduced_modes(model)
        keep = np.flatnonzero(lam.imag >= 0)[:n_modes]
        p = Y.shape[0]
        n_groups = p // group if group > 0 and p % group == 0 else p
        for i in keep:
            amp = np.linalg.norm(Y[:, i].reshape(n_groups, -1), axis=1)
            f_hz = abs(np.angle(lam[i])) / (2.0 * np.pi * float(model.dt))
            ax.plot(np.arange(1, n_groups + 1), amp, marker=".", lw=1.0,
                    label=f"|$\\lambda$| {abs(lam[i]):.4f}, {f_hz:.2f} Hz")
        ax.set_title(f"{label} (n={lam.size})", fontsize=9)
        ax.set_xlabel("marker index")
        ax.legend(fontsize=6)
    axes[0][0].set_ylabel("|mode shape| per marker")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_tradeoff(
    rows: Sequence[Mapping[str, Any]],
    path: str | Path,
    *,
    title: str | None = None,
) -> Path:
    """One-step and closed-loop error against model size per method, controller cost on a second axis.

    Parameters
    ----------
    rows : sequence of mapping
        One per model: ``method`` (line label, e.g. ``"modes (paper)"``; ``"full"`` is drawn in
        black with its own markers), ``n_lift``,
        ``one_step_mm`` and optionally ``closed_loop_mm`` and ``step_us`` (None or absent:
        not drawn).
    path : str or Path
    title : str, optional

    Returns
    -------
    Path
    """
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8.0, 4.6))
    twin = ax.twinx()
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    methods = list(dict.fromkeys(str(r["method"]) for r in rows))
    any_cl = False
    for i, method in enumerate(methods):
        sel = sorted((r for r in rows if str(r["method"]) == method), key=lambda r: r["n_lift"])
        n = np.array([r["n_lift"] for r in sel], dtype=float)
        full = method == "full"
        color = "k" if full else colors[i % len(colors)]
        big = {"markersize": 9} if full else {}
        one = np.array([np.nan if r.get("one_step_mm") is None else r["one_step_mm"] for r in sel], dtype=float)
        ax.plot(n, one, marker="*" if full else "o", color=color, lw=1.4, label=f"{method}: one-step RMSE", **big)
        cl = np.array([np.nan if r.get("closed_loop_mm") is None else r["closed_loop_mm"] for r in sel], dtype=float)
        if np.isfinite(cl).any():
            any_cl = True
            ax.plot(n, cl, marker="P" if full else "s", color=color, lw=1.2, ls="--",
                    label=f"{method}: closed-loop steady state", **big)
        cost = np.array([np.nan if r.get("step_us") is None else r["step_us"] for r in sel], dtype=float)
        if np.isfinite(cost).any():
            twin.plot(n, cost, marker="x", color=color, lw=0.8, ls=":", alpha=0.8, **big)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("model states n")
    ax.set_ylabel("error (mm): one-step (solid), closed-loop steady state (dashed)")
    twin.set_ylabel("estimator + controller per sample (us, dotted)")
    if not any_cl:
        ax.text(0.02, 0.02, "closed loop not run", transform=ax.transAxes, fontsize=8, color="0.4")
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title(title or "Model size trade-off")
    fig.tight_layout()
    return save_figure(fig, path)


def _kept_mask(spectrum: Spectrum, kept: Any) -> np.ndarray:
    """Boolean mask of kept modes from indices or a reduced model's ``fit_info``."""
    n = spectrum.n_modes
    mask = np.zeros(n, dtype=bool)
    if kept is None:
        return mask
    fit_info = getattr(kept, "fit_info", None)
    if isinstance(fit_info, dict):
        if "kept_modes" not in fit_info:
            raise KoopmpcError("kept is a model without fit_info['kept_modes']; pass a model from reduce()")
        kept = fit_info["kept_modes"]
    idx = np.asarray(kept)
    if idx.ndim != 1 or (idx.size and not np.issubdtype(idx.dtype, np.integer)):
        raise KoopmpcError(f"kept must be a 1-D sequence of mode indices, got {kept!r:.100}")
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise KoopmpcError(f"kept holds indices outside 0..{n - 1}")
    mask[idx] = True
    return mask


def _bubble_sizes(spectrum: Spectrum, max_bubble: float) -> np.ndarray:
    if not spectrum.has_power:
        return np.full(spectrum.n_modes, 0.15 * max_bubble)
    p = spectrum.power
    top = p.max()
    rel = p / top if top > 0 else np.zeros_like(p)
    return np.maximum(rel * max_bubble, 3.0)


__all__ = ["plot_eigenvalues", "plot_mode_power", "plot_output_modes", "plot_reduced_eigenvalues", "plot_tradeoff"]
