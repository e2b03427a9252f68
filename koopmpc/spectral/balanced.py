"""Balanced truncation of a lifted model, its marginal modes kept exactly.

Square-root balanced truncation (Moore 1981; Antoulas, *Approximation of Large-Scale Dynamical
Systems*, 2005, ch. 7) keeps the states that are both strongly driven by the inputs and
strongly seen in the outputs: with the Gramians ``W_c = A W_c A^T + B B^T`` and
``W_o = A^T W_o A + C^T C`` factored as ``W_c = L_c L_c^T``, ``W_o = L_o L_o^T`` and the SVD
``L_o^T L_c = U Sigma V^T`` (``Sigma``: the Hankel singular values), the reduced model is
``T_r = L_c V_r Sigma_r^{-1/2}``, ``W_r = L_o U_r Sigma_r^{-1/2}`` (``W_r^T T_r = I``). Its
input-output error is bounded by twice the sum of the dropped Hankel singular values, so the
reduced model keeps what a controller needs: the response of the outputs to the inputs at every
frequency, the steady-state gain included.

Gramians exist only for a stable ``A``. A Koopman model of raw coordinates has modes on or near
the unit circle (the markers' offset: an eigenvalue ``1.0000003`` here, exactly 1 for
``fit_hdmd(..., affine=True)``), so the marginal modes ``|lambda| >= 1 - margin`` are split off
first: the real Schur form is reordered with them first, ``A = Q [[T11, T12], [0, T22]] Q^T``,
and block-diagonalised by the Sylvester solution ``T11 X - X T22 = -T12``. The marginal part
``(T11, (Q1^T - X Q2^T) B, C Q1)`` is kept exactly; the stable part ``(T22, Q2^T B,
C (Q2 + Q1 X))`` is balanced and truncated. The reduced coordinates are
``z_r = [(Q1^T - X Q2^T) z; W_r^T Q2^T z]``: a fixed linear map of the lifted state, so ``lift``
still maps measurement histories straight to them.

Frequency-limited balancing (``band_hz``; Gawronski & Juang 1990, *Int. J. Systems Sci.* 21;
Gugercin & Antoulas 2004, *Int. J. Control* 77, sec. 4) replaces the Gramians by their share of
the band ``|theta| <= Omega = 2 pi band_hz dt``,
``W_c(Omega) = (1/2pi) int_{-Omega}^{Omega} (e^{j theta} I - A)^{-1} B B^T (e^{j theta} I - A)^{-H} d theta``
(and ``W_o(Omega)`` alike), which in closed form is

``W_c(Omega) = (Omega/pi) W_c + L W_c + W_c L^T``, ``W_o(Omega) = (Omega/pi) W_o + L^T W_o + W_o L``,
``L = -(1/pi) Im log(I - e^{j Omega} A)``

(from ``B B^T = W_c - A W_c A^T`` and ``(1/2pi) int (e^{j theta} I - A)^{-1} A d theta = L``); at
the Nyquist frequency ``L = 0`` and the ordinary Gramians come back. A weight ``w`` of the
frequencies outside the band (``out_of_band_weight``) balances ``(1 - w) W(Omega) + w W`` (a
frequency weighting of 1 inside the band and ``w`` outside; ``w = 1``: ordinary balancing). The
reduced model then
matches the full one inside the band (the arm's closed loop: 0-1 Hz) at the price of the
frequencies above it; the ``H_inf`` bound of ordinary balanced truncation does not hold.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import scipy.linalg

from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.observables import constant_feature
from koopmpc.spectral.pod import lifted_gram

#: Modes with ``|lambda| >= 1 - MARGINAL_MARGIN`` are kept exactly, not balanced.
MARGINAL_MARGIN = 1e-3


def _psd_factor(W: np.ndarray) -> np.ndarray:
    """``L`` with ``L L^T = W`` for a symmetric positive semi-definite ``W`` (negative rounding clipped)."""
    e, V = np.linalg.eigh(0.5 * (W + W.T))
    return V * np.sqrt(np.maximum(e, 0.0))


def marginal_split(A: np.ndarray, margin: float = MARGINAL_MARGIN) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                              np.ndarray, np.ndarray]:
    """Split ``A`` into its marginal (``|lambda| >= 1 - margin``) and stable invariant subspaces.

    Returns
    -------
    T11 : ndarray, shape (k, k)
        ``A`` on the marginal subspace.
    T22 : ndarray, shape (n - k, n - k)
        ``A`` on the stable part (strictly inside the circle of radius ``1 - margin``).
    basis_m, basis_s : ndarray, shapes (n, k), (n, n - k)
        ``z = basis_m x_m + basis_s x_s``.
    proj_m : ndarray, shape (k, n)
        ``x_m = proj_m z`` (the spectral projector's rows, ``Q1^T - X Q2^T``); the stable
        coordinates are ``x_s = Q2^T z`` with ``Q2 = (I - Q1 Q1^T) basis_s``.
    """
    thr = 1.0 - float(margin)
    T, Q, k = scipy.linalg.schur(A, output="real", sort=lambda re, im: np.hypot(re, im) >= thr)
    Q1, Q2 = Q[:, :k], Q[:, k:]
    if k == 0:
        return T[:0, :0], T, Q1, Q2, np.zeros((0, A.shape[0]))
    if k == A.shape[0]:
        return T, T[:0, :0], Q1, Q2, Q1.T
    X = scipy.linalg.solve_sylvester(T[:k, :k], -T[k:, k:], -T[:k, k:])
    return T[:k, :k], T[k:, k:], Q1, Q2 + Q1 @ X, Q1.T - X @ Q2.T


def band_gramians(A: np.ndarray, B: np.ndarray, C: np.ndarray, omega: float | None = None,
                  out_of_band_weight: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Controllability and observability Gramians of a stable ``(A, B, C)``, over ``|theta| <= omega`` if given.

    Parameters
    ----------
    A : ndarray, shape (n, n)
        Spectral radius below 1.
    B : ndarray, shape (n, m)
    C : ndarray, shape (p, n)
    omega : float, optional
        Band edge in radians per sample, ``0 < omega <= pi`` (``2 pi f dt`` for ``f`` in Hz);
        None: the whole circle (the ordinary Gramians).
    out_of_band_weight : float
        ``w`` in ``[0, 1]``: the Gramians ``(1 - w) W(omega) + w W`` (the frequencies outside
        the band weighted by ``w``).

    Returns
    -------
    Wc, Wo : ndarray, shape (n, n)
        Symmetric positive semi-definite (the module docstring's closed form).
    """
    Wc = scipy.linalg.solve_discrete_lyapunov(A, B @ B.T)
    Wo = scipy.linalg.solve_discrete_lyapunov(A.T, C.T @ C)
    if omega is None or omega >= np.pi:
        return Wc, Wo
    n = A.shape[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # logm's own accuracy estimate
        log = scipy.linalg.logm(np.eye(n) - np.exp(1j * omega) * A)
    L = -np.imag(log) / np.pi
    w = float(out_of_band_weight)
    Wc_b = (1.0 - w) * (omega / np.pi * Wc + L @ Wc + Wc @ L.T) + w * Wc
    Wo_b = (1.0 - w) * (omega / np.pi * Wo + L.T @ Wo + Wo @ L) + w * Wo
    return 0.5 * (Wc_b + Wc_b.T), 0.5 * (Wo_b + Wo_b.T)


def balanced_reduction(model: Any, n_states: int, data: Any = None, *, margin: float = MARGINAL_MARGIN,
                       band_hz: float | None = None, out_of_band_weight: float = 0.0) -> tuple[
        np.ndarray, np.ndarray, dict[str, Any]]:
    """Basis ``T (n, r)`` and projector ``P (r, n)`` (``P T = I``) of balanced truncation.

    Parameters
    ----------
    model : KoopmanModel
    n_states : int
        ``r``, the marginal modes included; must be at least their number.
    data : Dataset, optional
        Training data. When given, the stable states are truncated about the model's steady
        state at the data's mean input (per unit of the marginal coordinates' mean), not
        about the steady state at zero input: the dropped states then carry only deviations
        from the operating point (for an affine model the constant's basis vector becomes
        that steady state).
    margin : float
        Modes with ``|lambda| >= 1 - margin`` are kept exactly.
    band_hz : float, optional
        Frequency-limited balancing over ``0 .. band_hz`` Hz (the module docstring),
        ``0 < band_hz <= 1 / (2 dt)``; None (default): ordinary balanced truncation.
    out_of_band_weight : float
        With ``band_hz``: the weight ``w`` in ``[0, 1]`` of the frequencies above the band
        (0, the default: frequency-limited Gramians; 1: the ordinary ones).

    Returns
    -------
    T, P : ndarray
    info : dict
        ``n_marginal``, ``hankel_singular_values`` (the stable part's, leading 50; the
        band-limited ones with ``band_hz``), ``error_bound`` (``2 sum`` of the dropped ones: a
        bound on the stable part's ``H_inf`` error, output units per input unit; None with
        ``band_hz``, where no such bound holds), ``band_hz``.
    """
    A, B, C = (np.asarray(getattr(model, k), dtype=float) for k in ("A", "B", "C"))
    n = A.shape[0]
    omega = None
    if band_hz is not None:
        nyquist = 0.5 / float(model.dt)
        if not (np.isfinite(band_hz) and 0.0 < band_hz <= nyquist):
            raise KoopmpcError(f"band_hz must be in (0, {nyquist:g}] Hz (the Nyquist frequency of dt = "
                               f"{float(model.dt):g} s), got {band_hz}")
        omega = 2.0 * np.pi * float(band_hz) * float(model.dt)
    w = float(out_of_band_weight)
    if not 0.0 <= w <= 1.0:
        raise KoopmpcError(f"out_of_band_weight must be in [0, 1], got {out_of_band_weight}")
    if w != 0.0 and band_hz is None:
        raise KoopmpcError("out_of_band_weight needs band_hz (the band it weighs against)")
    T11, T22, basis_m, basis_s, proj_m = marginal_split(A, margin)
    k = T11.shape[0]
    if n_states < k:
        raise KoopmpcError(f"n_modes = {n_states} is below the {k} marginal modes (|lambda| >= {1 - margin:g}) "
                           f"that balanced truncation keeps exactly")
    # x_s = Q2^T z on the stable subspace (basis_s = Q2 + Q1 X, Q2^T basis_s = I, Q2^T basis_m = 0)
    proj_s = _stable_orthobasis(basis_s, basis_m).T
    Bs, Cs = proj_s @ B, C @ basis_s
    r_s = n_states - k
    info: dict[str, Any] = {"n_marginal": int(k)}
    if T22.shape[0] == 0 or r_s == 0:
        T_r, W_r, hsv = np.zeros((n - k, 0)), np.zeros((n - k, 0)), np.zeros(0)
    else:
        Wc, Wo = band_gramians(T22, Bs, Cs, omega, w)
        Lc, Lo = _psd_factor(Wc), _psd_factor(Wo)
        U, hsv, Vt = np.linalg.svd(Lo.T @ Lc)
        if r_s > int(np.sum(hsv > hsv[0] * 1e-14)):
            raise KoopmpcError(f"n_modes = {n_states}: the stable part has only {int(np.sum(hsv > hsv[0] * 1e-14))} "
                               f"states of nonzero Hankel singular value besides the {k} marginal modes")
        scale = 1.0 / np.sqrt(hsv[:r_s])
        T_r, W_r = Lc @ Vt[:r_s].T * scale, Lo @ U[:, :r_s] * scale
    info["hankel_singular_values"] = [float(s) for s in hsv[:50]]
    info["error_bound"] = None if omega is not None else float(2.0 * hsv[r_s:].sum()) if hsv.size else 0.0
    info["band_hz"] = None if band_hz is None else float(band_hz)
    info["out_of_band_weight"] = w
    info["centred"] = False
    if data is not None and k > 0 and T22.shape[0] > 0:
        if isinstance(data, Dataset):
            _, total, count = lifted_gram(model, data)
            u_mean = data.u[np.isfinite(data.u).all(axis=1)].mean(axis=0)
            x_m = proj_m @ (total / count)
            if float(x_m @ x_m) > 0:
                # the stable coordinates' steady state at the mean input, carried by the marginal ones
                c_s = np.linalg.solve(np.eye(T22.shape[0]) - T22, Bs @ u_mean)
                delta = np.outer(c_s, x_m) / float(x_m @ x_m)  # (n - k, k): delta x_m_mean = c_s
                basis_m = basis_m + basis_s @ delta
                proj_s = proj_s - delta @ proj_m
                info["centred"] = True
    T = np.hstack([basis_m, basis_s @ T_r])
    P = np.vstack([proj_m, W_r.T @ proj_s])
    return T, P, info


#: Weight of the dynamic-consistency term of :func:`regression_lift` per reduced state relative to
#: one output (the term is scaled by ``p / r``). On the simulated arm (16 states, weights 0.01 / 1 / 10
#: after scaling) one-step errors were 0.30 / 0.42 / 0.62 mm and the filter's process-noise traces
#: 95 / 8.8 / 4.9 (the projector: 1.36 mm, 47); only the consistent lifts worked in closed loop.
LIFT_CONSISTENCY = 3.5


def regression_lift(model: Any, A_r: np.ndarray, B_r: np.ndarray, C_r: np.ndarray, data: Any, P: np.ndarray, *,
                    consistency: float = LIFT_CONSISTENCY, tol: float = 1e-10, max_iter: int = 3000) -> np.ndarray:
    """The linear map ``L (r, n)`` from lifted states to reduced states fitted to the data.

    Minimises over the snapshot pairs ``(z_t, u_t, z_{t+1})`` of ``data``

    ``sum_t ||y_t - C_r L z_t||^2 + ||y_{t+1} - C_r (A_r L z_t + B_r u_t)||^2
    + mu ||L z_{t+1} - A_r L z_t - B_r u_t||^2``:

    the reduced model's error in the current and the next output from ``x_t = L z_t``, and
    ``mu = consistency * p / r`` times the lifted states' disagreement with the reduced dynamics
    (the same weight per reduced state as per output whatever ``r``), a least-squares state
    estimate from the measured history. The oblique projector ``P`` of a
    balanced truncation reads the data's weakly controllable directions with large gains and
    loses the dropped states' share of the outputs; a fit of the outputs alone (``mu = 0``) is
    not consistent with the dynamics, so the residuals a Kalman filter takes as process noise
    grow. The normal equations
    ``K L G + mu (L G_+ - A_r L X - A_r^T L X^T + A_r^T A_r L G) = R`` (``K = C_r^T C_r +
    (C_r A_r)^T C_r A_r``, ``G = sum z z^T``, ``G_+ = sum z_+ z_+^T``, ``X = sum z z_+^T``) are
    solved by preconditioned conjugate gradients from ``P``. Rows of ``P`` that read the
    constant feature of an affine lifting alone are kept, so the constant stays exact.

    Returns
    -------
    ndarray, shape (r, n)
    """
    import scipy.sparse.linalg as spla

    obs = model.observables
    n, r = model.n_lift, A_r.shape[0]
    mu = float(consistency)
    if not np.isfinite(mu) or mu < 0:
        raise KoopmpcError(f"consistency must be a finite number >= 0, got {consistency}")
    mu *= C_r.shape[0] / max(r, 1)
    G, Gn, X = np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n))
    ZY, ZYn = np.zeros((n, C_r.shape[0])), np.zeros((n, C_r.shape[0]))
    ZU, ZnU = np.zeros((n, B_r.shape[1])), np.zeros((n, B_r.shape[1]))
    for ch in obs.snapshot_chunks(data):
        G += ch.Z.T @ ch.Z
        Gn += ch.Z_next.T @ ch.Z_next
        X += ch.Z.T @ ch.Z_next
        ZY += ch.Z.T @ ch.Y
        ZYn += ch.Z.T @ ch.Y_next
        ZU += ch.Z.T @ ch.U
        ZnU += ch.Z_next.T @ ch.U
    CA, CB = C_r @ A_r, C_r @ B_r
    K = C_r.T @ C_r + CA.T @ CA
    AtA = A_r.T @ A_r
    rhs = C_r.T @ ZY.T + CA.T @ (ZYn - ZU @ CB.T).T + mu * (B_r @ ZnU.T - A_r.T @ B_r @ ZU.T)

    def apply(v: np.ndarray) -> np.ndarray:
        L = v.reshape(r, n)
        return (K @ L @ G + mu * (L @ Gn - A_r @ L @ X - A_r.T @ L @ X.T + AtA @ L @ G)).ravel()

    # preconditioner: the operator without the cross terms, (K + mu (I + A^T A)) L G = R
    d = np.sqrt(np.maximum(np.diag(G), np.finfo(float).tiny))
    factor = scipy.linalg.cho_factor(G / d[:, None] / d[None, :] + 1e-10 * np.eye(n))
    Kp = K + mu * (np.eye(r) + AtA)

    def precondition(v: np.ndarray) -> np.ndarray:
        Y = np.linalg.solve(Kp, v.reshape(r, n))
        return (scipy.linalg.cho_solve(factor, (Y / d[None, :]).T).T / d[None, :]).ravel()

    op = spla.LinearOperator((r * n, r * n), matvec=apply, dtype=float)
    pre = spla.LinearOperator((r * n, r * n), matvec=precondition, dtype=float)
    sol, status = spla.cg(op, rhs.ravel(), x0=np.asarray(P, dtype=float).ravel(), M=pre, rtol=tol, maxiter=max_iter)
    if status != 0:
        warnings.warn(f"the least-squares lift did not converge in {max_iter} conjugate-gradient iterations "
                      f"(status {status}); its last iterate is used", NumericalWarning, stacklevel=3)
    L = sol.reshape(r, n)
    c = constant_feature(obs, model.n_outputs, model.n_inputs)
    if c is not None:
        e_c = np.zeros(n)
        e_c[c] = 1.0
        fixed = np.flatnonzero(np.all(np.isclose(P, e_c[None, :], atol=1e-12), axis=1))
        L[fixed] = P[fixed]
    return L


def _stable_orthobasis(basis_s: np.ndarray, basis_m: np.ndarray) -> np.ndarray:
    """``Q2``: the orthonormal Schur basis of the stable subspace's complement coordinates.

    ``basis_s = Q2 + Q1 X`` with ``Q1 = basis_m`` orthonormal and ``Q1^T Q2 = 0``, so
    ``Q2 = (I - Q1 Q1^T) basis_s``.
    """
    return basis_s - basis_m @ (basis_m.T @ basis_s)
