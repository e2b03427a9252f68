"""The paper's 20-second reconstruction (Fig. predResults).

From the initial condition of a step input in the verification data, the model is iterated
forward with the recorded inputs only; the error stays bounded rather than compounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError
from koopmpc.metrics import reconstruct
from koopmpc.model import KoopmanModel


@dataclass(frozen=True)
class Reconstruction:
    """Result of a multi-step reconstruction.

    Attributes
    ----------
    t_s : ndarray, shape (L,)
        Time from the start of the reconstruction in seconds.
    y_true, y_pred : ndarray, shape (L, p)
        Measured and predicted outputs (mm).
    u : ndarray, shape (L - 1, m)
        The recorded inputs that drove the prediction.
    rms_mm : float
        RMS error over all coordinates and samples (mm).
    rms_per_sample_mm : ndarray, shape (L,)
        RMS over coordinates at each sample (mm), the paper's right panel.
    start : int
        Sample index in the episode where the state was lifted.
    """

    t_s: np.ndarray
    y_true: np.ndarray
    y_pred: np.ndarray
    u: np.ndarray
    rms_mm: float
    rms_per_sample_mm: np.ndarray
    start: int

    @property
    def bounded(self) -> bool:
        """Whether the error in the last quarter is below three times that of the first quarter."""
        q = max(1, len(self.t_s) // 4)
        return bool(np.nanmean(self.rms_per_sample_mm[-q:]) < 3 * np.nanmean(self.rms_per_sample_mm[:q]) + 1.0)


def find_step_onset(u: np.ndarray, *, min_jump: float = 0.1, after: int = 0) -> int:
    """Index of the first sample after ``after`` where some input jumps by at least ``min_jump``."""
    jumps = np.abs(np.diff(u, axis=0)).max(axis=1)
    idx = np.flatnonzero(jumps[after:] >= min_jump)
    if idx.size == 0:
        raise KoopmpcError(f"u has no jump of at least {min_jump} after sample {after}")
    return int(after + idx[0] + 1)


def run_reconstruction(
    model: KoopmanModel, episode: Dataset, *, duration_s: float = 20.0, start: int | None = None
) -> Reconstruction:
    """Reconstruct ``duration_s`` seconds of ``episode`` from its state at ``start``.

    Parameters
    ----------
    model : KoopmanModel
    episode : Dataset
        One episode, e.g. the verification part of the random-steps regime.
    duration_s : float
        Length of the reconstruction (paper: 20 s).
    start : int, optional
        Where to lift the initial state; default: the first step onset after the model's
        window is complete.
    """
    y, u = next(episode.iter_arrays())
    if start is None:
        start = find_step_onset(u, after=model.observables.offset if model.observables else 0)
    L = round(duration_s / episode.dt) + 1
    stop = min(y.shape[0], start + L)
    piece = Dataset(y[: stop], u[: stop], episode.dt)
    idx, y_pred = reconstruct(model, piece, start=start)
    y_true = y[idx]
    err = y_pred - y_true
    per_sample = np.sqrt(np.nanmean(err**2, axis=1))
    return Reconstruction(
        t_s=(idx - start) * episode.dt,
        y_true=y_true,
        y_pred=y_pred,
        u=u[start : stop - 1],
        rms_mm=float(np.sqrt(np.nanmean(err**2))),
        rms_per_sample_mm=per_sample,
        start=int(start),
    )
