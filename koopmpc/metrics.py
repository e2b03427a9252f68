"""Prediction error metrics: the paper's one-step e_RMS and robust companions.

The paper scores a model by the per-sample ratio
``e_i = ||y+_pred - y+_actual|| / ||y+_actual - y_i||`` and its RMS over samples. The ratio
divides by the motion of one sample, so near-stationary samples (and marker noise) dominate it;
:class:`OneStepError` therefore also reports the aggregate ratio of sums
``sqrt(sum ||err||^2 / sum ||motion||^2)`` and the median of the per-sample ratios.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np

from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError

if TYPE_CHECKING:  # pragma: no cover
    from koopmpc.model import KoopmanModel


@dataclass(frozen=True)
class OneStepError:
    """One-step prediction error of a model on a dataset.

    Attributes
    ----------
    rms : float
        The paper's e_RMS: RMS over samples of ``||y+_pred - y+|| / ||y+ - y||``. Samples
        with no motion at all (``y+ == y`` exactly, e.g. a noise-free arm at rest) have no
        defined ratio and are left out (counted in ``n_stationary``).
    aggregate : float
        ``sqrt(sum ||y+_pred - y+||^2 / sum ||y+ - y||^2)`` over all pairs: robust to
        near-stationary samples.
    median : float
        Median of the per-sample ratios.
    rmse : float
        RMS of the prediction error per output coordinate (output units, e.g. mm).
    n_pairs : int
        Snapshot pairs evaluated (NaN pairs are dropped beforehand).
    n_stationary : int
        Pairs left out of ``rms`` and ``median`` for zero motion.
    n_dropped : int
        Pairs dropped because NaN touched them.
    """

    rms: float
    aggregate: float
    median: float
    rmse: float
    n_pairs: int
    n_stationary: int
    n_dropped: int

    def as_dict(self) -> dict[str, float | int]:
        """The fields as a plain dict (for JSON)."""
        return asdict(self)


def one_step_error(model: KoopmanModel, data: Dataset) -> OneStepError:
    """Evaluate one-step predictions ``y+_pred = C (A z + B u)`` on every snapshot pair of ``data``.

    Parameters
    ----------
    model : KoopmanModel
        A model with observables (to lift ``data``).
    data : Dataset
        Verification data with the model's numbers of outputs and inputs.

    Returns
    -------
    OneStepError
    """
    if model.observables is None:
        raise KoopmpcError("model has no observables; cannot lift data to evaluate it")
    if data.n_outputs != model.n_outputs or data.n_inputs != model.n_inputs:
        raise KoopmpcError(
            f"data has {data.n_outputs} outputs and {data.n_inputs} inputs; the model has "
            f"{model.n_outputs} and {model.n_inputs}"
        )
    ratios, err_sq, motion_sq = [], 0.0, 0.0
    n_pairs = n_dropped = n_entries = 0
    CA, CB = model.C @ model.A, model.C @ model.B
    for chunk in model.observables.snapshot_chunks(data):
        n_dropped += chunk.n_dropped
        if chunk.Z.shape[0] == 0:
            continue
        pred = chunk.Z @ CA.T + chunk.U @ CB.T
        err = np.linalg.norm(pred - chunk.Y_next, axis=1)
        motion = np.linalg.norm(chunk.Y_next - chunk.Y, axis=1)
        err_sq += float(err @ err)
        motion_sq += float(motion @ motion)
        moving = motion > 0
        ratios.append(err[moving] / motion[moving])
        n_pairs += err.size
        n_entries += chunk.Y.size
    if n_pairs == 0:
        raise KoopmpcError(
            f"data has no usable snapshot pairs for {model.observables!r} ({n_dropped} dropped for NaN)"
        )
    r = np.concatenate(ratios)
    return OneStepError(
        rms=float(np.sqrt(np.mean(r**2))) if r.size else float("nan"),
        aggregate=float(np.sqrt(err_sq / motion_sq)) if motion_sq > 0 else float("nan"),
        median=float(np.median(r)) if r.size else float("nan"),
        rmse=float(np.sqrt(err_sq / n_entries)),
        n_pairs=n_pairs,
        n_stationary=n_pairs - r.size,
        n_dropped=n_dropped,
    )


def reconstruct(model: KoopmanModel, episode: Dataset, *, start: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Multi-step reconstruction with known inputs (paper, Fig. predResults).

    The state is lifted once from the measured history up to ``start`` and then propagated
    with the recorded inputs only: no measurement is used afterwards.

    Parameters
    ----------
    model : KoopmanModel
    episode : Dataset
        A single episode.
    start : int, optional
        Sample at which to lift the initial state; default the first complete window.

    Returns
    -------
    t_index : ndarray, shape (L,)
        Sample indices ``start .. T-1`` of the reconstruction.
    y_pred : ndarray, shape (L, p)
        Predicted outputs, ``y_pred[0] = C z_start``.
    """
    if model.observables is None:
        raise KoopmpcError("model has no observables; cannot lift the initial state")
    if episode.n_episodes != 1:
        raise KoopmpcError(f"episode must hold one episode, got {episode.n_episodes}")
    y, u = next(episode.iter_arrays())
    obs = model.observables
    first = obs.offset
    start = first if start is None else int(start)
    if not first <= start < y.shape[0]:
        raise KoopmpcError(f"start must be in {first}..{y.shape[0] - 1}, got {start}")
    k_u = obs.input_history_length
    z0 = model.lift(y[start - obs.offset : start + 1], u[start - k_u : start] if k_u else None)
    if not np.isfinite(z0).all():
        raise KoopmpcError(f"the history before start={start} contains NaN; choose another start")
    y_pred = model.simulate(z0, u[start : y.shape[0] - 1])
    return np.arange(start, y.shape[0]), y_pred
