"""The discrete algebraic Riccati equation, shared by the LQR, the MPC terminal cost and the
steady-state Kalman filter.

``X = A'XA - A'XB (R + B'XB)^{-1} B'XA + Q`` (scipy's convention; for a Kalman filter of
``z+ = A z + w``, ``y = C z + v`` the prior covariance is ``solve_dare(A.T, C.T, W, V)``).

scipy's :func:`scipy.linalg.solve_discrete_are` (generalised Schur decomposition of a 2n x 2n
pencil) is slow at the paper's n = 495; the structure-preserving doubling algorithm converges
quadratically in typically 10-25 iterations of a few ``n^3`` products and is an order of
magnitude faster there (timings: ``docs/benchmarks.md``, "estimation"). Its answer is verified by
its residual and replaced by scipy's when the check fails.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
import scipy.linalg

from koopmpc.errors import KoopmpcError

RiccatiMethod = Literal["auto", "doubling", "scipy"]

__all__ = ["RiccatiMethod", "dare_residual", "solve_dare"]


def dare_residual(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, X: np.ndarray) -> float:
    """Relative residual ``||A'XA - X - A'XB (R + B'XB)^{-1} B'XA + Q||_F / max(||X||_F, ||Q||_F)``."""
    BXA = B.T @ X @ A
    res = A.T @ X @ A - X - BXA.T @ np.linalg.solve(R + B.T @ X @ B, BXA) + Q
    return float(np.linalg.norm(res)) / max(float(np.linalg.norm(X)), float(np.linalg.norm(Q)), 1e-300)


def _symmetric(M: np.ndarray) -> np.ndarray:
    return 0.5 * (M + M.T)


def _doubling(
    A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, *, tol: float, max_iter: int
) -> tuple[np.ndarray, int, bool]:
    """Structure-preserving doubling (Chu, Fan, Lin & Wang, 2004).

    ``W = I + G H``, ``A+ = A W^{-1} A``, ``G+ = G + A W^{-1} G A'``, ``H+ = H + A' H W^{-1} A``
    from ``(A, B R^{-1} B', Q)``; ``H`` converges to the stabilising solution when ``(A, B)``
    is stabilisable and ``(A, Q)`` detectable.
    """
    n = A.shape[0]
    eye = np.eye(n)
    Ak = A.copy()
    G = _symmetric(B @ np.linalg.solve(R, B.T))
    H = _symmetric(Q.copy())
    previous = np.inf
    for k in range(1, max_iter + 1):
        # one LU of W for both right-hand sides (numpy's solve: scipy's lu_solve has a large
        # per-call overhead with threaded OpenBLAS)
        try:
            WAG = np.linalg.solve(eye + G @ H, np.hstack([Ak, G]))
        except np.linalg.LinAlgError:
            return H, k, False
        WA, WG = WAG[:, :n], WAG[:, n:]
        H_next = _symmetric(H + Ak.T @ (H @ WA))
        G = _symmetric(G + Ak @ WG @ Ak.T)
        Ak = Ak @ WA
        if not np.isfinite(H_next).all():
            return H_next, k, False
        step = float(np.linalg.norm(H_next - H, 1))
        H = H_next
        scale = max(float(np.linalg.norm(H, 1)), float(np.finfo(float).tiny))
        # converged, or at the rounding floor: small steps that stopped shrinking
        if step <= tol * scale or (step <= 1e-8 * scale and step >= previous):
            return H, k, True
        previous = step
    return H, max_iter, False


def solve_dare(
    A: np.ndarray,
    B: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    *,
    method: RiccatiMethod = "auto",
    residual_tol: float = 1e-8,
    tol: float = 1e-13,
    max_iter: int = 100,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Stabilising solution of ``X = A'XA - A'XB (R + B'XB)^{-1} B'XA + Q``.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    B : ndarray, shape (n, m)
    Q : ndarray, shape (n, n)
        Symmetric positive semi-definite.
    R : ndarray, shape (m, m)
        Symmetric positive definite.
    method : {"auto", "doubling", "scipy"}
        ``"doubling"``: structure-preserving doubling only; ``"scipy"``:
        :func:`scipy.linalg.solve_discrete_are`; ``"auto"``: doubling, falling back to scipy
        when it does not converge or its residual exceeds ``residual_tol``.
    residual_tol : float
        Accepted relative residual (:func:`dare_residual`).
    tol, max_iter : float, int
        Stopping rule of the doubling iteration (relative change of ``X`` in the 1-norm).

    Returns
    -------
    X : ndarray, shape (n, n)
        Symmetric stabilising solution.
    info : dict
        ``method`` (the one that produced ``X``), ``iterations``, ``residual``, ``fallback``.

    Raises
    ------
    KoopmpcError
        When no stabilising solution is found: ``(A, B)`` not stabilisable, or an unstable mode
        the cost does not see.
    """
    if method not in ("auto", "doubling", "scipy"):
        raise KoopmpcError(f"method must be 'auto', 'doubling' or 'scipy', got {method!r}")
    A, B, Q, R = (np.asarray(M, dtype=float) for M in (A, B, Q, R))
    info: dict[str, Any] = {"method": method, "iterations": 0, "residual": np.nan, "fallback": False}
    if method in ("auto", "doubling"):
        with np.errstate(all="ignore"):
            X, iterations, converged = _doubling(A, B, Q, R, tol=tol, max_iter=max_iter)
            residual = dare_residual(A, B, Q, R, X) if converged else np.inf
        info.update(method="doubling", iterations=iterations, residual=residual)
        if converged and residual <= residual_tol:
            return X, info
        if method == "doubling":
            raise KoopmpcError(
                f"the Riccati doubling iteration did not converge ({iterations} iterations, relative "
                f"residual {residual:.3g}); (A, B) may not be stabilisable, try method='scipy'"
            )
        info["fallback"] = True
    try:
        X = _symmetric(scipy.linalg.solve_discrete_are(A, B, Q, R))
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise KoopmpcError(
            f"the discrete Riccati equation has no stabilising solution ({exc}); the model's (A, B) "
            "is probably not stabilisable (an unstable mode the inputs cannot move), or Q does not "
            "see an unstable mode; consider a reduced model or ridge regularisation"
        ) from exc
    if not np.all(np.isfinite(X)):
        raise KoopmpcError("the discrete Riccati solution is not finite; (A, B) is probably not stabilisable")
    info.update(method="scipy", iterations=0, residual=dare_residual(A, B, Q, R, X))
    return X, info
