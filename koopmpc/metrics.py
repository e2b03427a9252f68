"""Error metrics: the paper's one-step e_RMS and robust companions, and the marker error of a pose.

The paper scores a model by the per-sample ratio
``e_i = ||y+_pred - y+_actual|| / ||y+_actual - y_i||`` and its RMS over samples. The ratio
divides by the motion of one sample, so near-stationary samples (and marker noise) dominate it;
:class:`OneStepError` therefore also reports the aggregate ratio of sums
``sqrt(sum ||err||^2 / sum ||motion||^2)`` and the median of the per-sample ratios.

:func:`marker_error_mm` is the paper's error of the LQR pose experiments (Figs. staticLQRpose,
transientLQRpose): RMS over the markers of each marker's distance to its target.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np

from koopmpc._validation import as_array, positive_int
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError

if TYPE_CHECKING:  # pragma: no cover
    from koopmpc.model import KoopmanModel

__all__ = ["OneStepError", "marker_error_mm", "one_step_error", "reconstruct"]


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


def marker_error_mm(Y: np.ndarray, y_ref: np.ndarray, *, coords_per_marker: int | None = None) -> np.ndarray:
    """Per-sample marker error: RMS over markers of each marker's distance to its target, mm.

    ``e(t) = sqrt(mean_k ||Y_k(t) - y_ref_k||^2)`` over the markers ``k`` seen at ``t`` (paper, Figs.
    staticLQRpose and transientLQRpose); a marker with a NaN coordinate (lost) is left out of the mean.

    Parameters
    ----------
    Y : numpy.ndarray of shape (T, p)
        Marker coordinates over time (mm), ``p / coords_per_marker`` markers of ``coords_per_marker``
        coordinates each, marker after marker (``x1, y1, z1, x2, ...``); NaN marks a lost marker.
    y_ref : numpy.ndarray of shape (p,), (1, p) or (T, p)
        Target coordinates (mm), constant or one row per sample.
    coords_per_marker : int, optional
        Coordinates per marker (3 for xyz markers). Default 3 when ``p`` is a multiple of 3, else 1
        (each output its own "marker").

    Returns
    -------
    numpy.ndarray of shape (T,)
        The error (mm); NaN at samples where no marker was seen.
    """
    Y = as_array(Y, "Y", ndim=2, allow_nan=True)
    ref = as_array(y_ref, "y_ref", ndim=(1, 2))
    p = Y.shape[1]
    if ref.shape[-1] != p or (ref.ndim == 2 and ref.shape[0] not in (1, Y.shape[0])):
        raise KoopmpcError(f"y_ref must have shape ({p},), (1, {p}) or {Y.shape} like Y, got {ref.shape}")
    c = (3 if p % 3 == 0 else 1) if coords_per_marker is None else positive_int(coords_per_marker, "coords_per_marker")
    if p % c:
        raise KoopmpcError(f"coords_per_marker = {c} does not divide the {p} outputs")
    sq = ((Y - ref) ** 2).reshape(Y.shape[0], p // c, c).sum(axis=2)
    seen = np.isfinite(sq)
    counts = seen.sum(axis=1)
    total = np.where(seen, sq, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, np.sqrt(total / np.maximum(counts, 1)), np.nan)
