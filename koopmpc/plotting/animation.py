"""Animations of runs on the arm: the markers side by side, GIF via matplotlib's PillowWriter.

Kept cheap on purpose (a few dozen frames, small figures): a picture of what the tables say.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from koopmpc.plotting._common import pyplot

__all__ = ["animate_runs"]

#: Markers per muscle (the arm's 15 markers, 5 along each muscle, base to tip).
MARKERS_PER_MUSCLE = 5


def animate_runs(
    runs: Mapping[str, Any],
    path: str | Path,
    *,
    target: Any = None,
    title: str = "",
    frames: int = 40,
    fps: int = 8,
    dpi: int = 80,
) -> Path:
    """Write a GIF of several runs side by side (side view x-z and the tip's path from below).

    Parameters
    ----------
    runs : mapping of str to run
        Label -> an object with ``t (T + 1,)``, ``y_true (T + 1, 45)`` (mm) and ``error_mm``
        (e.g. :class:`~koopmpc.experiments.closed_loop.ClosedLoopRun`); all of the same length.
    path : path
        The ``.gif`` file (its folder must exist).
    target : array_like of shape (45,) or (T + 1, 45), optional
        The target markers (mm), drawn as open circles (and the tip's target path).
    title : str
    frames : int
        Frames (evenly spaced samples of the runs).
    fps, dpi : int
        Playback speed and resolution.

    Returns
    -------
    Path
    """
    from matplotlib.animation import PillowWriter

    plt = pyplot()
    path = Path(path)
    labels = list(runs)
    T = min(np.asarray(runs[k].y_true).shape[0] for k in labels)
    idx = np.unique(np.linspace(0, T - 1, max(2, int(frames))).round().astype(int))
    ref = None if target is None else np.asarray(target, dtype=float)
    ref_rows = None if ref is None else (np.tile(ref, (T, 1)) if ref.ndim == 1 else ref[:T])
    Ys = [np.asarray(runs[k].y_true, dtype=float)[:T].reshape(T, -1, 3) for k in labels]
    extra = [] if ref_rows is None else [ref_rows.reshape(T, -1, 3)]
    allx = np.concatenate([Y[..., 0].ravel() for Y in Ys + extra])
    allz = np.concatenate([Y[..., 2].ravel() for Y in Ys + extra])
    pad = 20.0
    xlim = (np.nanmin(allx) - pad, np.nanmax(allx) + pad)
    zlim = (min(np.nanmin(allz), -520.0) - pad, max(np.nanmax(allz), 0.0) + pad)
    fig, axes = plt.subplots(1, len(labels), figsize=(3.0 * len(labels), 3.6), squeeze=False)
    artists = []
    for ax, label, Y in zip(axes[0], labels, Ys):
        ax.set_xlim(*xlim)
        ax.set_ylim(*zlim)
        ax.set_aspect("equal")
        ax.set_xlabel("x (mm)", fontsize=7)
        ax.set_ylabel("z (mm)", fontsize=7)
        ax.tick_params(labelsize=6)
        ax.set_title(label, fontsize=8)
        ax.plot([0.0], [0.0], "ks", ms=4)
        goal = ax.plot([], [], "o", mfc="none", mec="k", ms=4, alpha=0.6)[0]
        chains = [ax.plot([], [], "-o", ms=2.5, lw=1.2, color=f"C{j}")[0]
                  for j in range(Y.shape[1] // MARKERS_PER_MUSCLE)]
        trail = ax.plot([], [], "-", lw=0.6, color="0.5")[0]
        text = ax.text(0.02, 0.97, "", transform=ax.transAxes, fontsize=7, va="top")
        artists.append((goal, chains, trail, text))
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    writer = PillowWriter(fps=int(fps))
    tmp = path.with_name("." + path.name + ".tmp.gif")
    with writer.saving(fig, str(tmp), dpi=int(dpi)):
        for i in idx:
            for (goal, chains, trail, text), label, Y in zip(artists, labels, Ys):
                if ref_rows is not None:
                    goal.set_data(ref_rows[i, 0::3], ref_rows[i, 2::3])
                for j, line in enumerate(chains):
                    seg = Y[i, j * MARKERS_PER_MUSCLE:(j + 1) * MARKERS_PER_MUSCLE]
                    line.set_data(np.r_[0.0, seg[:, 0]], np.r_[0.0, seg[:, 2]])
                trail.set_data(Y[: i + 1, -1, 0], Y[: i + 1, -1, 2])
                err = np.asarray(runs[label].error_mm, dtype=float)
                text.set_text(f"t = {runs[label].t[i]:.1f} s, error {err[i]:.1f} mm")
            writer.grab_frame()
    plt.close(fig)
    tmp.replace(path)
    return path
