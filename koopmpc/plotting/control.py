"""Figures of control runs: error vs time for several runs, and one run's 3-D snapshots, inputs and error.

Shared by the open-loop LQR pose experiments (Figs. staticLQRpose, transientLQRpose, 3dHardPose,
introFig) and the closed-loop studies. A *run* is any object with ``t (T + 1,)`` (s), ``y (T + 1, p)``
(measured markers, mm), ``u (T, m)`` (commands) and optionally ``y_true (T + 1, p)`` (noise-free
markers), e.g. :class:`koopmpc.loop.LoopResult` or :class:`koopmpc.experiments.poses.PoseRun`.
Errors are computed by :func:`koopmpc.metrics.marker_error_mm` (RMS over markers).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from koopmpc._validation import as_array
from koopmpc.errors import KoopmpcError
from koopmpc.metrics import marker_error_mm
from koopmpc.plotting._common import pyplot, save_figure

__all__ = ["choose_mid_transient", "plot_control_run", "plot_error_curves"]

#: Colours of the snapshots as in the paper's Fig. introFig: start purple, transient orange,
#: final blue, target red.
SNAPSHOT_COLORS = ("tab:purple", "tab:orange", "tab:blue", "tab:red")


def plot_error_curves(
    curves: Mapping[str, tuple[Any, Any]],
    path: str | Path,
    title: str | None = None,
    *,
    percent_of_start: bool = False,
    styles: Mapping[str, Mapping[str, Any]] | None = None,
    steady_window_s: float | None = None,
    ylabel: str | None = None,
    logy: bool = False,
) -> Path:
    """Error vs time of several runs in one panel (paper's Figs. staticLQRpose, transientLQRpose).

    Parameters
    ----------
    curves : mapping of str to (t, err_mm)
        Label -> time (s, shape (T,)) and error (mm, shape (T,)); e.g. one curve per mode trimming.
    path : str or Path
        Output PNG.
    title : str, optional
    percent_of_start : bool
        Plot ``100 * err / err[0]`` (percent of each run's start error) instead of mm.
    styles : mapping of str to dict, optional
        Extra matplotlib line keywords per label (``{"ls": "--", "color": "0.5"}``).
    steady_window_s : float, optional
        Shade the last ``steady_window_s`` seconds (the steady-state window).
    ylabel : str, optional
        Default "RMS marker error (mm)" or "% of start error".
    logy : bool
        Logarithmic error axis.

    Returns
    -------
    Path
        The file written.
    """
    if not curves:
        raise KoopmpcError("curves must hold at least one (t, err_mm) pair, got none")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7.0, 4.0))
    styles = styles or {}
    t_end = 0.0
    for i, (label, pair) in enumerate(curves.items()):
        try:
            t_raw, e_raw = pair
        except (TypeError, ValueError) as exc:
            raise KoopmpcError(f"curves[{label!r}] must be a pair (t, err_mm), got {type(pair).__name__}") from exc
        t = as_array(t_raw, f"curves[{label!r}] t", ndim=1)
        e = as_array(e_raw, f"curves[{label!r}] err_mm", ndim=1, allow_nan=True)
        if t.shape != e.shape:
            raise KoopmpcError(f"curves[{label!r}]: t {t.shape} and err_mm {e.shape} must have the same shape")
        if percent_of_start:
            e = 100.0 * e / e[0] if e.size and e[0] > 0 else e
        kw = {"color": f"C{i}", "lw": 1.5} | dict(styles.get(label, {}))
        ax.plot(t, e, label=label, **kw)
        t_end = max(t_end, float(t[-1]) if t.size else 0.0)
    if steady_window_s:
        ax.axvspan(t_end - float(steady_window_s), t_end, color="0.9", zorder=0, label="steady-state window")
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel or ("% of start error" if percent_of_start else "RMS marker error (mm)"))
    ax.set_xlim(0.0, t_end if t_end > 0 else None)
    if not logy:
        ax.set_ylim(bottom=0.0)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    return save_figure(fig, path)


def choose_mid_transient(Y: np.ndarray) -> int:
    """Index of the sample farthest from both the first and the last pose (a transient snapshot).

    ``argmax_t min(d(Y_t, Y_0), d(Y_t, Y_end))`` with ``d`` the RMS over markers: with an
    overshoot it finds the peak of the overshoot, without one a pose half way.
    """
    Y = np.asarray(Y, dtype=float)
    if Y.shape[0] < 3:
        return Y.shape[0] // 2
    d0 = marker_error_mm(Y, Y[0])
    d1 = marker_error_mm(Y, Y[-1])
    score = np.nan_to_num(np.minimum(d0, d1), nan=-1.0)
    return int(np.argmax(score))


def plot_control_run(
    result: Any,
    path: str | Path,
    target_y: Any,
    *,
    title: str | None = None,
    input_bounds: Any = (0.3, 0.85),
    mid_time_s: float | None = None,
    prediction: Any = None,
    input_labels: Any = None,
    params: Any = None,
) -> Path:
    """3-D arm at start / mid-transient / end / target, commanded inputs with bounds, and error (Fig. 3dHardPose).

    Parameters
    ----------
    result : run-like
        ``t (T + 1,)``, ``y (T + 1, p)``, ``u (T, m)``, optional ``y_true (T + 1, p)``; the 3-D
        snapshots and the main error curve use ``y_true`` when present, else ``y``.
    path : str or Path
        Output PNG.
    target_y : array_like of shape (p,) or (T + 1, p)
        Target pose (mm), or a moving target per sample (the 3-D view shows its last row).
    title : str, optional
    input_bounds : (float, float), InputMap or None
        Command bounds drawn as dashed lines (an InputMap gives its ``lower``/``upper``).
    mid_time_s : float, optional
        Time of the transient snapshot; default :func:`choose_mid_transient`.
    prediction : array_like of shape (T + 1, p), optional
        A model's predicted outputs of the run, whose error is drawn too.
    input_labels : sequence of str, optional
        Legend labels of the commands (default ``u0, u1, ...``).
    params : ArmParameters, optional
        Geometry of the muscles' base points in the 3-D view.

    Returns
    -------
    Path
        The file written.
    """
    from koopmpc.plants.render import draw_arm_snapshots

    try:
        t = as_array(result.t, "result.t", ndim=1)
        Y = as_array(result.y, "result.y", ndim=2, allow_nan=True)
        U = as_array(result.u, "result.u", ndim=2)
    except AttributeError as exc:
        raise KoopmpcError(f"result must have t, y and u arrays, got {type(result).__name__}") from exc
    if Y.shape[0] != t.shape[0] or U.shape[0] not in (t.shape[0] - 1, t.shape[0]):
        raise KoopmpcError(f"result: t {t.shape}, y {Y.shape} and u {U.shape} are inconsistent")
    y_true = getattr(result, "y_true", None)
    Yt = Y if y_true is None else as_array(y_true, "result.y_true", ndim=2, allow_nan=True)
    ref = as_array(target_y, "target_y", ndim=(1, 2))
    if ref.shape[-1] != Y.shape[1] or (ref.ndim == 2 and ref.shape[0] != Y.shape[0]):
        raise KoopmpcError(f"target_y must have shape ({Y.shape[1]},) or ({Y.shape[0]}, {Y.shape[1]}), got {ref.shape}")
    dt = float(t[1] - t[0]) if t.size > 1 else 1.0
    if mid_time_s is None:
        k_mid = choose_mid_transient(Yt)
    else:
        k_mid = int(np.clip(round(float(mid_time_s) / dt), 0, Y.shape[0] - 1))
    ref_end = ref if ref.ndim == 1 else ref[-1]

    plt = pyplot()
    fig = plt.figure(figsize=(13.0, 5.6))
    grid = fig.add_gridspec(2, 2, width_ratios=(1.0, 1.25))
    ax3 = fig.add_subplot(grid[:, 0], projection="3d")
    ax_u = fig.add_subplot(grid[0, 1])
    ax_e = fig.add_subplot(grid[1, 1], sharex=ax_u)
    # the target first, so that a final pose close to it stays visible on top
    snapshots = {
        "target": ref_end,
        f"start (t = {t[0]:.1f} s)": Yt[0],
        f"transient (t = {t[k_mid]:.1f} s)": Yt[k_mid],
        f"end (t = {t[-1]:.1f} s)": Yt[-1],
    }
    draw_arm_snapshots(ax3, snapshots, colors=SNAPSHOT_COLORS[3:] + SNAPSHOT_COLORS[:3], params=params)

    labels = list(input_labels) if input_labels is not None else [f"u{j}" for j in range(U.shape[1])]
    t_u = t[: U.shape[0]]
    for j in range(U.shape[1]):
        ax_u.step(t_u, U[:, j], where="post", color=f"C{j}", label=labels[j] if j < len(labels) else None)
    if input_bounds is not None:
        lower = getattr(input_bounds, "lower", None)
        if lower is not None:
            bounds = [np.min(lower), np.max(input_bounds.upper)]
        else:
            bounds = list(np.ravel(np.asarray(input_bounds, dtype=float)))
        for b in bounds:
            ax_u.axhline(b, color="k", ls="--", lw=0.8)
    ax_u.set_ylabel("command (duty cycle)")
    ax_u.set_title("commanded inputs (dashed: bounds)")
    ax_u.legend(fontsize=8, ncol=U.shape[1])
    ax_u.grid(True, alpha=0.3)

    err = marker_error_mm(Yt, ref)
    ax_e.plot(t, err, color="k", lw=1.5, label="true markers" if y_true is not None else "measured markers")
    if y_true is not None:
        ax_e.plot(t, marker_error_mm(Y, ref), color="0.6", lw=0.8, label="measured (noisy)")
    if prediction is not None:
        P = as_array(prediction, "prediction", ndim=2)
        if P.shape != Y.shape:
            raise KoopmpcError(f"prediction must have shape {Y.shape}, got {P.shape}")
        ax_e.plot(t, marker_error_mm(P, ref), color="tab:green", ls="--", lw=1.2, label="model's prediction")
    ax_e.axvline(t[k_mid], color=SNAPSHOT_COLORS[1], lw=0.8, ls=":")
    ax_e.set_xlabel("time (s)")
    ax_e.set_ylabel("RMS marker error (mm)")
    ax_e.set_ylim(bottom=0.0)
    ax_e.grid(True, alpha=0.3)
    ax_e.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)
