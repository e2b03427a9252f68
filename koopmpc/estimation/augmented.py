"""The disturbance-augmented system of the lifted Kalman filter (offset-free estimation).

:class:`~koopmpc.estimation.LiftedKalmanFilter` estimates ``x = [z; d]`` of

    x+ = F x + G u + w_x,    y = H x + v,

the lifted model (paper eq. liftedSystem) augmented with a constant disturbance ``d`` driven by
a small random walk ``d+ = d + w_d``: at the outputs (``"output"``: ``y = C z + d``) or at the
inputs (``"input"``: ``z+ = A z + B (u + d)``). Without a disturbance ``x = z`` and
``(F, G, H) = (A, B, C)``. This module builds ``(F, G, H, Q_x)`` and the default random-walk
covariance; the filter itself (its modes, gains and lost markers) is :mod:`koopmpc.estimation.kalman`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from koopmpc._validation import weight_matrix
from koopmpc.errors import KoopmpcError

__all__ = ["DEFAULT_DISTURBANCE_RATIO", "AugmentedSystem", "DisturbanceModel", "augmented_system"]

DisturbanceModel = Literal["output", "input"]

#: Default random-walk variance of a disturbance per sample, relative to the measurement noise
#: (see :class:`~koopmpc.estimation.LiftedKalmanFilter`): the disturbance settles in roughly
#: ``1/sqrt(ratio)`` samples.
DEFAULT_DISTURBANCE_RATIO = 1e-2


@dataclass(frozen=True)
class AugmentedSystem:
    """``x+ = F x + G u + w_x``, ``y = H x + v`` with ``x = [z; d]`` and ``w_x ~ N(0, Q)``.

    Attributes
    ----------
    F : ndarray, shape (n + n_d, n + n_d)
    G : ndarray, shape (n + n_d, m)
    H : ndarray, shape (p, n + n_d)
    Q : ndarray, shape (n + n_d, n + n_d)
        Process noise of ``z`` (top left) and the disturbance's random walk (bottom right).
    n_disturbance : int
        ``n_d``: ``p`` (output), ``m`` (input) or 0.
    """

    F: np.ndarray
    G: np.ndarray
    H: np.ndarray
    Q: np.ndarray
    n_disturbance: int


def augmented_system(
    A: np.ndarray,
    B: np.ndarray,
    C: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    disturbance: DisturbanceModel | None,
    disturbance_noise: Any = None,
) -> AugmentedSystem:
    """The filter's system for the lifted model ``(A (n, n), B (n, m), C (p, n))``.

    Parameters
    ----------
    A, B, C : ndarray
        The lifted model, checked.
    Q : ndarray, shape (n, n)
        Process noise covariance of ``z`` per sample (lifted units squared).
    R : ndarray, shape (p, p)
        Measurement noise covariance (output units squared), positive definite.
    disturbance : {None, "output", "input"}
        Where the constant disturbance enters.
    disturbance_noise : float, array_like, optional
        Random-walk covariance ``Q_d`` of the disturbance per sample; default
        :func:`default_disturbance_noise`. Only with ``disturbance`` set.

    Returns
    -------
    AugmentedSystem
    """
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    n_d = {None: 0, "output": p, "input": m}[disturbance]
    na = n + n_d
    F = np.zeros((na, na))
    F[:n, :n] = A
    F[n:, n:] = np.eye(n_d)
    G = np.zeros((na, m))
    G[:n] = B
    H = np.zeros((p, na))
    H[:, :n] = C
    Qa = np.zeros((na, na))
    Qa[:n, :n] = Q
    if disturbance == "output":
        H[:, n:] = np.eye(p)  # y = C z + d
    elif disturbance == "input":
        F[:n, n:] = B  # z+ = A z + B (u + d)
    if n_d:
        assert disturbance is not None  # (n_d > 0 only with a disturbance)
        if disturbance_noise is None:
            Qd = default_disturbance_noise(A, B, C, R, disturbance)
        else:
            Qd = weight_matrix(disturbance_noise, n_d, "disturbance_noise", definite=True)
        Qa[n:, n:] = Qd
    elif disturbance_noise is not None:
        raise KoopmpcError("disturbance_noise was given but disturbance is None; set disturbance=")
    return AugmentedSystem(F=F, G=G, H=H, Q=Qa, n_disturbance=n_d)


def default_disturbance_noise(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, R: np.ndarray, disturbance: DisturbanceModel
) -> np.ndarray:
    """Default random-walk covariance ``Q_d`` of the disturbance per sample.

    ``DEFAULT_DISTURBANCE_RATIO * diag(R)`` for ``"output"`` (shape ``(p, p)``); for ``"input"``
    the same output-level variance mapped through the model's steady-state gain
    ``G = C (I - A)^-1 B``: ``Q_d[j, j] = ratio * mean(diag R) / (||G[:, j]||^2 / p)`` (shape
    ``(m, m)``).
    """
    r = np.diag(R)
    if disturbance == "output":
        return np.diag(DEFAULT_DISTURBANCE_RATIO * r)
    gain = steady_state_gain(A, B, C)
    col = np.sum(gain**2, axis=0) / C.shape[0]
    if not np.all(np.isfinite(col)) or np.any(col <= 0):
        raise KoopmpcError(
            "disturbance_noise must be given for disturbance='input': the model's steady-state "
            "gain C (I - A)^-1 B has zero or non-finite columns"
        )
    return np.diag(DEFAULT_DISTURBANCE_RATIO * r.mean() / col)


def steady_state_gain(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Output steady-state gain ``C (I - A)^-1 B``, shape ``(p, m)`` (least squares if ``I - A`` is singular)."""
    X, *_ = np.linalg.lstsq(np.eye(A.shape[0]) - A, B, rcond=None)
    return C @ X
