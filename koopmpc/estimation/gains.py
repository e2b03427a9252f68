"""Gains of the steady-state lifted Kalman filter: the converged gain and the lost-marker gains.

In ``"steady_state"`` mode :class:`~koopmpc.estimation.LiftedKalmanFilter` corrects with the
gain of the converged filter, ``K = P H' (H P H' + R)^-1`` with ``P`` the prior covariance of
the filter's discrete algebraic Riccati equation (:func:`steady_state_prior`). A sample with
lost markers (NaN) keeps only its finite entries ``s``; its gain is the exact one-step
correction from that prior, ``K_s = P H_s' (H_s P H_s' + R_ss)^-1``. With few entries lost it
comes from ``K`` and ``S^-1`` by a block inverse (:func:`correct_lost`, no per-pattern solve);
otherwise it is solved once per pattern and cached (:class:`PatternGains`).
"""

from __future__ import annotations

import warnings
from collections import OrderedDict
from dataclasses import dataclass
from typing import Literal

import numpy as np

from koopmpc.errors import NumericalWarning
from koopmpc.riccati import solve_dare

__all__ = ["MAX_CACHED_PATTERNS", "PatternGains", "SteadyStatePrior", "correct_lost", "steady_state_prior"]

#: Patterns of lost markers whose one-off gains the steady-state filter keeps (least recently
#: used ones are dropped beyond this).
MAX_CACHED_PATTERNS = 256


def symmetric(M: np.ndarray) -> np.ndarray:
    """``(M + M') / 2``."""
    return 0.5 * (M + M.T)


@dataclass(frozen=True)
class SteadyStatePrior:
    """The converged filter, for ``x`` of size ``n_x`` and ``p`` outputs.

    Attributes
    ----------
    P : ndarray, shape (n_x, n_x)
        Prior covariance (the dual DARE's solution).
    PHt : ndarray, shape (n_x, p)
        ``P H'``.
    S : ndarray, shape (p, p)
        Innovation covariance ``H P H' + R``.
    gain : ndarray, shape (n_x, p)
        ``K = P H' S^-1``.
    S_inv : ndarray, shape (p, p)
        ``S^-1``.
    """

    P: np.ndarray
    PHt: np.ndarray
    S: np.ndarray
    gain: np.ndarray
    S_inv: np.ndarray


def steady_state_prior(
    F: np.ndarray,
    H: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    method: Literal["doubling", "scipy"],
    *,
    stacklevel: int = 2,
) -> SteadyStatePrior:
    """Solve the filter's Riccati equation for ``x+ = F x + w (Q)``, ``y = H x + v (R)``.

    ``method``: ``"doubling"`` (:func:`koopmpc.riccati.solve_dare` with its scipy fallback,
    warned about) or ``"scipy"``. ``stacklevel``: of the fallback warning, counted from the
    caller of this function.
    """
    P, info = solve_dare(F.T, H.T, Q, R, method="auto" if method == "doubling" else method)
    if info["fallback"]:
        warnings.warn(
            "the doubling solution of the filter's Riccati equation was rejected; "
            "scipy.linalg.solve_discrete_are was used instead",
            NumericalWarning,
            stacklevel=stacklevel + 1,
        )
    PHt = P @ H.T
    S = symmetric(H @ PHt + R)
    gain = np.linalg.solve(S, PHt.T).T
    S_inv = symmetric(np.linalg.inv(S))
    return SteadyStatePrior(P=P, PHt=PHt, S=S, gain=gain, S_inv=S_inv)


class PatternGains:
    """One-off gains ``K_s`` per pattern ``s`` of finite entries, the :data:`MAX_CACHED_PATTERNS` most recent."""

    def __init__(self, maxsize: int = MAX_CACHED_PATTERNS) -> None:
        self._cache: OrderedDict[bytes, np.ndarray] = OrderedDict()
        self._maxsize = maxsize

    def __len__(self) -> int:
        return len(self._cache)

    def clear(self) -> None:
        """Forget every pattern."""
        self._cache.clear()

    def gain(self, finite: np.ndarray, prior: SteadyStatePrior) -> np.ndarray:
        """``K_s``, shape ``(n_x, k)`` for the ``k`` finite entries ``finite (p,)`` (bool)."""
        if finite.all():
            return prior.gain
        key = np.packbits(finite).tobytes()
        gain = self._cache.get(key)
        if gain is None:
            S = prior.S[np.ix_(finite, finite)]
            gain = np.linalg.solve(S, prior.PHt[:, finite].T).T  # small (k, k): less overhead than scipy
            self._cache[key] = gain
            if len(self._cache) > self._maxsize:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(key)
        return gain


def correct_lost(
    x: np.ndarray, y: np.ndarray, finite: np.ndarray, H: np.ndarray, prior: SteadyStatePrior, gains: PatternGains
) -> tuple[np.ndarray, np.ndarray]:
    """Correct the prior state ``x (n_x,)`` with the finite entries of ``y (p,)`` (some lost).

    Returns the corrected state and the innovation of the finite entries, shape ``(k,)``.
    """
    lost = ~finite
    if np.count_nonzero(lost) <= y.shape[0] // 2:
        # few lost: the exact gain of the finite entries from the full gain and S^-1 (block inverse),
        # K_s e_s = K w - K[:, l] (Sinv_ll^-1 (Sinv w)_l) with w = e on s, 0 on l; no per-pattern solve
        w = np.where(finite, y - H @ x, 0.0)
        Sinv = prior.S_inv
        g = np.linalg.solve(Sinv[np.ix_(lost, lost)], Sinv[lost] @ w)
        return x + prior.gain @ w - prior.gain[:, lost] @ g, w[finite]
    innovation = y[finite] - H[finite] @ x
    return x + gains.gain(finite, prior) @ innovation, innovation
