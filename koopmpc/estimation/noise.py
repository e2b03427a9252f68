"""Noise covariances for :class:`~koopmpc.estimation.LiftedKalmanFilter`, estimated from data.

* :func:`estimate_process_noise`: ``Q`` from the model's one-step lifted residuals
  ``z_{t+1} - A z_t - B u_t`` (what the lifted model, paper eq. liftedSystem, fails to predict).
* :func:`estimate_lifted_process_noise`: ``Q`` of a reduced model whose lift reads a richer
  lifting (``z_r = L z``): ``L Sigma L^T``, with ``Sigma`` what the richer lifting's
  least-squares one-step predictor cannot predict, so that the reduction's own (deterministic)
  truncation error is not taken for random process noise.
* :func:`noise_model`: both covariances a lifted filter needs from a model's residuals on a
  recording it was not fitted on (:class:`NoiseModel`): ``Q`` as above (the lifted one for a
  reduced model) and the per-channel variance of what the lifted state cannot reconstruct of
  the current measurement.
* :func:`estimate_measurement_noise`: ``R`` (diagonal) from the high-frequency content of each
  output channel: the ``k``-th differences of white noise of variance ``s^2`` have variance
  ``binom(2k, k) s^2`` (6 s^2 for second differences), while a motion that is smooth at the
  sample rate contributes little to them (its ``k``-th difference shrinks like ``(omega dt)^k``).
"""

from __future__ import annotations

from dataclasses import dataclass
from math import comb
from types import SimpleNamespace
from typing import Any

import numpy as np

from koopmpc._validation import positive_float, positive_int
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError
from koopmpc.observables import Projected
from koopmpc.spectral.balanced import regression_lift

__all__ = ["NoiseModel", "estimate_lifted_process_noise", "estimate_measurement_noise", "estimate_process_noise",
           "model_process_noise", "noise_model"]

#: Weight of the dynamic-consistency term of the reading that carries a reduced model's process noise
#: (:func:`estimate_lifted_process_noise`; the lift's own weight is 3.5). The arm's balanced truncation to 16
#: states, nominal arm seeds 101-110, both poses: steady-state error 0.63-1.24x the full model's (weight 3000),
#: 0.68-1.34x (300), 0.72-1.61x (10), 0.76-1.70x (the lift itself); docs/reduction.md, "The reduced filter's
#: covariances".
READING_CONSISTENCY = 3000.0

#: Ratio of a normal distribution's standard deviation to its median absolute deviation.
_MAD_TO_STD = 1.482602218505602


def estimate_process_noise(model: Any, data: Dataset, *, center: bool = False) -> np.ndarray:
    """Process-noise covariance ``Q`` from the one-step residuals of the lifted model.

    Parameters
    ----------
    model : KoopmanModel
        A model with observables (``model.observables`` lifts ``data``).
    data : Dataset
        Recordings with the model's outputs and inputs. Use data the model was not fitted on
        for an honest estimate (in-sample residuals are slightly too small).
    center : bool
        Subtract the residuals' mean (a covariance) instead of using their second moment
        (default: a mean residual is a model error the filter should also cover).

    Returns
    -------
    ndarray, shape (n, n)
        ``Q = E'E / K`` with ``E = Z_next - Z A' - U B'`` over the ``K`` snapshot pairs
        (pairs touched by lost markers are dropped; pairs never straddle episodes). Rows of
        delay-shift coordinates are zero, as the shift is exact. Computed chunk by chunk, so
        memory is ``O(n^2)`` whatever the length of ``data``.

    Notes
    -----
    With noisy markers the lifted state itself holds measurement noise, so these residuals
    include (a transformed copy of) it; a filter given this ``Q`` and a separate ``R`` counts
    that noise partly twice and trusts the model a little less than it could.
    """
    obs = getattr(model, "observables", None)
    if obs is None:
        raise KoopmpcError("model must have observables (to lift data) to estimate the process noise")
    if not isinstance(data, Dataset):
        raise KoopmpcError(f"data must be a koopmpc.Dataset, got {type(data).__name__}")
    A, B = np.asarray(model.A), np.asarray(model.B)
    n, m = B.shape
    if data.n_inputs != m:
        raise KoopmpcError(f"data must have {m} inputs (the model's), got {data.n_inputs}")
    second = np.zeros((n, n))
    total = np.zeros(n)
    count = 0
    for chunk in obs.snapshot_chunks(data):
        E = chunk.Z_next - chunk.Z @ A.T - chunk.U @ B.T
        second += E.T @ E
        total += E.sum(axis=0)
        count += E.shape[0]
    if count == 0:
        raise KoopmpcError("data holds no complete snapshot pair (too short or every pair touched by NaN)")
    Q = second / count
    if center:
        mean = total / count
        Q -= np.outer(mean, mean)
    return 0.5 * (Q + Q.T)


def estimate_lifted_process_noise(model: Any, data: Dataset, *,
                                  consistency: float | None = READING_CONSISTENCY) -> np.ndarray:
    """Process-noise covariance of a reduced model's state, carried from the lifting its lift reads.

    A reduced model (:func:`koopmpc.spectral.reduce`) has the observables
    ``Projected(base, L)``: its state is ``x_t = L z_t`` of the base lifting ``z_t`` (the full
    model's delay window). Its own one-step residual ``x_{t+1} - A_r x_t - B_r u_t`` holds two
    things: what the measured history cannot predict, and the truncation's error, a fixed linear
    function ``(L A - A_r L) z_t + (L B - B_r) u_t`` of the dropped coordinates. A Kalman filter
    takes its process noise as white and unpredictable, so only the first belongs there. Here it
    is estimated as ``M Sigma M^T``, ``Sigma`` the second moment of the residuals of the
    least-squares one-step predictor of the base lifting on ``data``
    (``z_{t+1} ~ W [z_t; u_t]``, the Hankel DMD regression of the paper's eq. liftedSystem,
    refitted on ``data``), and ``M`` the reading of the base lifting whose sequence the reduced
    dynamics explain best: :func:`koopmpc.spectral.balanced.regression_lift` on ``data`` with
    the dynamic-consistency weight ``consistency`` (the state the filter propagates follows
    ``A_r``, so the innovation enters it as it enters that reading), from ``L``.

    Parameters
    ----------
    model : KoopmanModel
        With ``Projected`` observables, ``r`` states.
    data : Dataset
        Recordings with the model's outputs and inputs (the verification half). The predictor is
        fitted on them: with ``K`` snapshot pairs and ``n + m`` regressors the second moment is
        low by about the factor ``1 - (n + m) / K`` (2% on the arm's verification half).
    consistency : float or None
        Weight of the reading's dynamic-consistency term (default :data:`READING_CONSISTENCY`);
        None: ``M = L``, the model's own lift.

    Returns
    -------
    ndarray, shape (r, r)
        ``E_r' E_r / K`` with ``E_r = (Z_next - [Z, U] W) M'`` over the ``K`` snapshot pairs of
        ``data`` (pairs touched by lost markers dropped, none straddling episodes); zero for
        data an exact linear system in the base lifting produced, whatever ``A_r``.
    """
    obs = getattr(model, "observables", None)
    if not isinstance(obs, Projected):
        raise KoopmpcError(f"model must have Projected observables (a reduced model), got {type(obs).__name__}")
    if not isinstance(data, Dataset):
        raise KoopmpcError(f"data must be a koopmpc.Dataset, got {type(data).__name__}")
    L = np.asarray(obs.projection, dtype=float)
    m = np.asarray(model.B).shape[1]
    if data.n_inputs != m:
        raise KoopmpcError(f"data must have {m} inputs (the model's), got {data.n_inputs}")
    base = obs.base
    if consistency is not None:  # (regression_lift reads a lifting's observables and sizes: the base lifting's here)
        lifting = SimpleNamespace(observables=base, n_lift=L.shape[1], n_outputs=np.asarray(model.C).shape[0],
                                  n_inputs=m)
        L = regression_lift(lifting, np.asarray(model.A, dtype=float), np.asarray(model.B, dtype=float),
                            np.asarray(model.C, dtype=float), data, L, consistency=float(consistency))
    n = L.shape[1]
    G, X, count = np.zeros((n + m, n + m)), np.zeros((n + m, n)), 0
    for chunk in base.snapshot_chunks(data):
        R = np.hstack([chunk.Z, chunk.U])
        G += R.T @ R
        X += R.T @ chunk.Z_next
        count += R.shape[0]
    if count == 0:
        raise KoopmpcError("data holds no complete snapshot pair (too short or every pair touched by NaN)")
    # minimum-norm least squares: exact linear data make the regressors rank deficient (delays of a
    # low-order system); the residual is what matters, and the second pass computes it directly
    scale = np.sqrt(np.maximum(np.diag(G), np.finfo(float).tiny))
    W = np.linalg.lstsq(G / scale[:, None] / scale[None, :], (X / scale[:, None]) @ L.T, rcond=1e-12)[0]
    W /= scale[:, None]
    r = L.shape[0]
    Q = np.zeros((r, r))
    for chunk in base.snapshot_chunks(data):
        E = chunk.Z_next @ L.T - np.hstack([chunk.Z, chunk.U]) @ W
        Q += E.T @ E
    Q /= count
    return 0.5 * (Q + Q.T)


def estimate_measurement_noise(
    data: Dataset,
    *,
    order: int = 6,
    robust: bool = True,
    floor: float = 1e-8,
) -> np.ndarray:
    """Per-channel measurement-noise variance from ``order``-th differences of the outputs.

    Parameters
    ----------
    data : Dataset
        Recordings; NaN (lost markers) are skipped channel by channel, and differences never
        straddle two episodes.
    order : int
        Difference order ``k`` >= 1. Higher orders suppress smooth motion more (by
        ``(omega dt)^k``); a lost reading spoils ``k + 1`` differences. Default 6: on the
        simulated arm with 0.1 mm marker noise and random-step inputs, order 2 overestimated the
        noise's standard deviation by up to 4.5x on the markers that ring most (the 2 Hz ringing
        leaks into second differences), order 4 by up to 17%, order 6 by up to 8%.
    robust : bool
        Use the median absolute deviation of the differences (default), which ignores the
        minority of samples with fast motion (steps, ringing); else their plain variance.
    floor : float
        Lower bound of each variance, in output units squared (keeps ``R`` positive definite
        for noise-free simulations).

    Returns
    -------
    ndarray, shape (p,)
        Variances (mm^2 for the arm), ``var(diff^k y) / binom(2k, k)``, for use as a diagonal
        ``measurement_noise``.

    Notes
    -----
    The estimate is too large when the outputs move fast compared with the sample rate most
    of the time (the differences then hold motion as well as noise); data with quiet
    stretches (random steps that settle, the arm at rest) give the best estimates.
    """
    if not isinstance(data, Dataset):
        raise KoopmpcError(f"data must be a koopmpc.Dataset, got {type(data).__name__}")
    k = positive_int(order, "order")
    floor = positive_float(floor, "floor")
    parts = [np.diff(y, n=k, axis=0) for y, _ in data.iter_arrays() if y.shape[0] > k]
    if not parts:
        raise KoopmpcError(f"data must have an episode longer than order = {k} samples")
    D = np.concatenate(parts)
    p = D.shape[1]
    var = np.empty(p)
    for j in range(p):
        d = D[np.isfinite(D[:, j]), j]
        if d.size < 2:
            raise KoopmpcError(f"output channel {j} has fewer than 2 finite {k}-th differences")
        if robust:
            var[j] = (_MAD_TO_STD * np.median(np.abs(d - np.median(d)))) ** 2
        else:
            var[j] = np.var(d)
    return np.maximum(var / comb(2 * k, k), floor)


@dataclass(frozen=True)
class NoiseModel:
    """Covariances for a model's filter, estimated from (verification) data.

    Attributes
    ----------
    process_noise : numpy.ndarray of shape (n, n)
        Second moment of the one-step lifted residuals (:func:`estimate_process_noise`), for a
        reduced model the part its base lifting cannot predict
        (:func:`estimate_lifted_process_noise`).
    reconstruction_variance : numpy.ndarray of shape (p,)
        Per-channel variance (output units squared) about its mean of ``y_t - C lift(history_t)``:
        what the lifted state cannot represent of the current measurement (zero for a full delay
        model, whose ``C`` selects ``y_t``; several mm^2 for the arm's modal reductions).
    reconstruction_rms_mm : float
        RMS over channels and samples of that error, mean included (for reports).
    output_variance : float
        Mean over channels of the measurements' variance on the same samples (output units
        squared; 0 when not estimated).

    Notes
    -----
    :attr:`unexplained_fraction` is ``reconstruction_rms_mm^2 / output_variance``: the share
    of the markers' motion on the data that the lifted state cannot represent. A full delay
    model has 0; balanced truncation of the arm's 10-delay model 0.04% (16 states) to 0.5%
    (7 states); the paper's mode-power truncation 10-42% (35 to 7 modes).
    """

    process_noise: np.ndarray
    reconstruction_variance: np.ndarray
    reconstruction_rms_mm: float = 0.0
    output_variance: float = 0.0

    @property
    def unexplained_fraction(self) -> float:
        """Share of the output variance the lift cannot reconstruct (0 when ``output_variance`` is 0)."""
        return self.reconstruction_rms_mm**2 / self.output_variance if self.output_variance > 0 else 0.0


def model_process_noise(model: Any, data: Dataset) -> np.ndarray:
    """The process-noise covariance a lifted filter of ``model`` uses, from ``data``.

    :func:`estimate_lifted_process_noise` for a reduced model (``Projected`` observables: its own
    residual is mostly its truncation error, which is deterministic), else
    :func:`estimate_process_noise` (the model's one-step lifted residuals).

    Returns
    -------
    numpy.ndarray of shape (n, n)
    """
    if isinstance(getattr(model, "observables", None), Projected):
        return estimate_lifted_process_noise(model, data)
    return estimate_process_noise(model, data)


def noise_model(model: Any, data: Dataset) -> NoiseModel:
    """Estimate the :class:`NoiseModel` of ``model`` from ``data``.

    Parameters
    ----------
    model : KoopmanModel
        With observables (reduced models included).
    data : Dataset
        Recordings the model was not fitted on (e.g. the verification half).

    Returns
    -------
    NoiseModel

    Notes
    -----
    For a reduced model (``Projected`` observables) the process noise is
    :func:`estimate_lifted_process_noise`, not the reduced model's own residual: on the arm's
    balanced truncation to 16 states its trace is 0.12 mm^2 against 4.9 mm^2 for its own
    residual, and the closed loop's steady-state error on the nominal arm falls from 1.2-2.5x the
    full model's to 0.6-1.1x on arm seeds 101-105 (docs/reduction.md, "The reduced filter's
    covariances").
    """
    obs = getattr(model, "observables", None)
    if obs is None:
        raise KoopmpcError("model must have observables (to lift data), got none")
    Q = model_process_noise(model, data)
    C = np.asarray(model.C)
    p = C.shape[0]
    total, total_sq, count = np.zeros(p), np.zeros(p), 0
    y_sum, y_sq = np.zeros(p), np.zeros(p)
    for chunk in obs.snapshot_chunks(data):
        E = chunk.Y - chunk.Z @ C.T
        total += E.sum(axis=0)
        total_sq += (E**2).sum(axis=0)
        count += E.shape[0]
        y_sum += chunk.Y.sum(axis=0)
        y_sq += (chunk.Y**2).sum(axis=0)
    if count == 0:
        raise KoopmpcError("data holds no complete snapshot pair to estimate the reconstruction error from")
    mean = total / count
    var = np.maximum(total_sq / count - mean**2, 0.0)
    y_var = float(np.mean(np.maximum(y_sq / count - (y_sum / count) ** 2, 0.0)))
    return NoiseModel(process_noise=Q, reconstruction_variance=var,
                      reconstruction_rms_mm=float(np.sqrt(np.mean(total_sq / count))), output_variance=y_var)
