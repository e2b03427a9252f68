"""Prediction and cost matrices of the MPC quadratic program, condensed and sparse.

The lifted model with the input map ``model_u = M u + c`` (:class:`~koopmpc.control.InputMap`)
is ``z_{k+1} = A z_k + B_u u_k + w`` with ``B_u = B M`` and ``w = B c`` (paper eq.
liftedSystem). Over a horizon of ``N`` moves ``U = [u_0; ...; u_{N-1}]`` the outputs
``Y = [y_1; ...; y_N]``, ``y_k = C z_k``, are affine in the current state (condensed form)::

    Y = Phi z_0 + Gamma U + psi                                     (prediction equation)

and the MPC cost (see :class:`~koopmpc.control.MPC`) becomes ``U' H_c U + 2 U' g + const``. The
backends take ``0.5 x' H x + q' x`` with ``H = 2 s H_c`` and ``q = 2 s g``, where the cost scale
``s`` brings the mean curvature per move to one, so physical weights such as ``R = 3e5`` per
duty^2 stay well conditioned. ``g`` is affine in the per-step data: ``q = F z + G y_t + D u_prev
+ h``; ``F = 2 s Gamma' Qbar Phi`` (+ terminal part) is precomputed, so a step costs one
``(N m, n)`` matrix-vector product and never forms ``Phi z``.

With reference preview (Korda and Mezic 2018, the tracked output given along the horizon,
``Y_t = [y_t,1; ...; y_t,N]``) the constant-target column block ``G`` becomes ``G_N`` acting on
the stacked ``Y_t``: ``q = F z + G_N Y_t + D u_prev + h``, still one matrix-vector product per
step. ``G = G_N (1_N (x) I_p)``: a constant target is the special case of equal rows. Stage
``k`` pulls ``u_k`` toward the steady-state input of ``y_t,k+1`` (the output it moves toward),
and the rate weight acts on ``u_k - u_{k-1}`` minus the change of those steady-state inputs, so
that a move at the target's own pace costs nothing (both vanish for a constant target).

The sparse form (:mod:`koopmpc.control.sparse`) keeps the states ``z_1..z_N`` as variables with
the dynamics as equality rows; it is larger but its matrices are sparse and do not grow with
``N`` squared.

The condensed form is the "dense form" of Korda and Mezić's Koopman MPC [1]_: with the lifted
states eliminated, the QP has ``N m`` variables whatever the lifted dimension ``n``, and the
lifted state enters only its linear term.

References
----------
.. [1] M. Korda and I. Mezić, "Linear predictors for nonlinear dynamical systems: Koopman
   operator meets model predictive control", *Automatica* 93 (2018), 149-160,
   doi:10.1016/j.automatica.2018.03.046.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import scipy.sparse as sp

__all__ = ["MPCData", "ParametricQP", "condensed_qp", "cost_scale"]


@dataclass(frozen=True)
class MPCData:
    """Everything that defines the MPC problem apart from the per-step data.

    Attributes
    ----------
    A : (n, n); B_u : (n, m); w : (n,); C : (p, n)
        Lifted model in the controller's variables (``B_u = B M``, ``w = B c``).
    horizon : int
        ``N``.
    Q : (p, p); R : (m, m); S : (m, m)
        Output, input and input-rate weights (symmetric PSD).
    P : (n, n) or None
        Terminal weight on ``z_N - z_ref``.
    lower, upper : (m,)
        Input bounds.
    du_max : (m,) or None
        Rate limits (``inf`` where unlimited).
    y_lower, y_upper : (p,) or None
        Soft output bounds (``-inf``/``inf`` where unbounded).
    soft_penalty : float
        Exact-penalty (linear) weight per output unit of the largest bound violation.
    u_ref0, K_u : (m,), (m, p)
        ``u_ref = u_ref0 + K_u y_t`` (``K_u = 0`` for a given ``u_ref``).
    z_ref0, K_z : (n,), (n, p) or None
        ``z_ref = z_ref0 + K_z y_t`` (needed with a terminal cost only).
    scale : float
        Cost scale ``s`` (see module docstring).
    """

    A: np.ndarray
    B_u: np.ndarray
    w: np.ndarray
    C: np.ndarray
    horizon: int
    Q: np.ndarray
    R: np.ndarray
    S: np.ndarray
    P: np.ndarray | None
    lower: np.ndarray
    upper: np.ndarray
    du_max: np.ndarray | None
    y_lower: np.ndarray | None
    y_upper: np.ndarray | None
    soft_penalty: float
    u_ref0: np.ndarray
    K_u: np.ndarray
    z_ref0: np.ndarray | None
    K_z: np.ndarray | None
    scale: float

    @property
    def n_lift(self) -> int:
        return self.A.shape[0]

    @property
    def n_inputs(self) -> int:
        return self.B_u.shape[1]

    @property
    def n_outputs(self) -> int:
        return self.C.shape[0]

    def bounded_outputs(self) -> tuple[np.ndarray, np.ndarray]:
        """Indices of outputs with a finite lower, and with a finite upper bound."""
        if self.y_lower is None:
            return np.zeros(0, int), np.zeros(0, int)
        assert self.y_upper is not None  # (the MPC sets both output bounds or neither)
        return np.flatnonzero(np.isfinite(self.y_lower)), np.flatnonzero(np.isfinite(self.y_upper))

    def rate_limited(self) -> np.ndarray:
        """Indices of inputs with a finite rate limit."""
        if self.du_max is None:
            return np.zeros(0, int)
        return np.flatnonzero(np.isfinite(self.du_max))


@dataclass
class ParametricQP:
    """A QP ``0.5 x'Hx + q'x, l <= [I; A_ineq] x <= u`` whose data are affine in the step data.

    Per step the linear term is ``q = q_z z + q_y y_t + q_u u_prev + q_0`` (with reference
    preview ``q_Y Y_t`` replaces ``q_y y_t``, ``Y_t`` the ``(N p,)`` stacked tracked outputs
    ``y_1..y_N``) and the bounds are
    ``l_0``/``u_0`` shifted by ``z_matrix z`` on the rows ``z_rows`` and by ``-d[d_index]`` on
    the rows ``d_rows``; the first move's simple bounds are intersected with the rate limit
    around ``u_prev`` (``first_move_box``). The first ``nv`` entries of the bounds are the
    simple bounds on ``x``.

    Attributes
    ----------
    H : (nv, nv) dense or sparse
    A_ineq : (n_rows, nv) dense or sparse, or None
    n_u : int
        ``N m``: the inputs are ``x[:n_u]`` stage by stage.
    x_shift, dual_shift : int arrays of shape (nv,) and (nv + n_rows,)
        Index maps for a shifted warm start: ``x_warm = x[x_shift]``; ``dual_warm = dual[dual_shift]``
        with the entries where ``dual_shift == -1`` set to zero.
    scale : float
        Cost scale: the QP objective is ``scale`` times the MPC cost (up to a constant).
    prediction : dict
        What :meth:`predict` needs: ``Phi, Gamma, psi`` (condensed) or ``C`` (sparse), and ``N``.
    """

    H: Any
    A_ineq: Any
    n_u: int
    q_0: np.ndarray
    q_z: Any
    q_y: np.ndarray
    q_u: np.ndarray | None
    q_Y: Any
    l_0: np.ndarray
    u_0: np.ndarray
    z_rows: np.ndarray
    z_matrix: Any
    d_rows: np.ndarray
    d_index: np.ndarray
    first_move_box: tuple[np.ndarray, np.ndarray] | None
    x_shift: np.ndarray
    dual_shift: np.ndarray
    scale: float
    formulation: str
    prediction: dict

    def predict(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Predicted model outputs ``C z_k``, ``k = 1..N``, for the QP solution ``x``; shape ``(N, p)``."""
        P = self.prediction
        if self.formulation == "condensed":
            return (P["Phi"] @ z + P["Gamma"] @ x[: self.n_u] + P["psi"]).reshape(P["N"], -1)
        n = P["C"].shape[1]
        return x[self.n_u : self.n_u + P["N"] * n].reshape(P["N"], n) @ P["C"].T

    @property
    def n_variables(self) -> int:
        return self.H.shape[0]

    @property
    def bounds_static(self) -> bool:
        """Whether the bounds never change from step to step."""
        return self.z_matrix is None and not self.d_rows.size and self.first_move_box is None

    def __post_init__(self) -> None:
        self.static_bounds = self.bounds_static  # looked up every step
        # dense case: one matrix-vector product [q_z q_y q_u] @ [z; y_t; u_prev] per step
        self._stacked: np.ndarray | None = None
        self._stacked_preview: np.ndarray | None = None
        self._p = self.q_y.shape[1]
        if not sp.issparse(self.q_z):
            u_part = [self.q_u] if self.q_u is not None else []
            self._stacked = np.ascontiguousarray(np.hstack([self.q_z, self.q_y, *u_part]))
            self._theta = np.zeros(self._stacked.shape[1])
            self._n = self.q_z.shape[1]
            self._u_part = u_part

    def linear_term(self, z: np.ndarray, y_t: np.ndarray, u_prev: np.ndarray | None) -> np.ndarray:
        """``q = q_z z + q_y y_t + q_u u_prev + q_0`` for the step data (scaled units).

        ``y_t`` of shape ``(p,)`` is a target held over the horizon; of shape ``(N, p)`` it is
        the tracked output along the horizon (row ``k`` for ``y_{k+1}``, reference preview).
        """
        preview = y_t.ndim == 2
        if self._stacked is not None:
            if preview and self._stacked_preview is None:  # built on first use: (N m, n + N p + m)
                self._stacked_preview = np.ascontiguousarray(np.hstack([self.q_z, self.q_Y, *self._u_part]))
                self._theta_preview = np.zeros(self._stacked_preview.shape[1])
            M, theta = (self._stacked_preview, self._theta_preview) if preview else (self._stacked, self._theta)
            assert M is not None  # (the preview matrix is built above on first use)
            n = self._n
            k = n + y_t.size
            theta[:n] = z
            theta[n:k] = y_t.reshape(-1)
            if self.q_u is not None:
                theta[k:] = 0.0 if u_prev is None else u_prev
            q = M @ theta
            q += self.q_0
            return q
        q = self.q_z @ z
        q += self.q_Y @ y_t.reshape(-1) if preview else self.q_y @ y_t
        q += self.q_0
        if self.q_u is not None and u_prev is not None:
            q += self.q_u @ u_prev
        return q

    def bounds(self, z: np.ndarray, d: np.ndarray | None, u_prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """``(l, u)`` for the step data."""
        lo, hi = self.l_0.copy(), self.u_0.copy()
        if self.z_matrix is not None:
            shift = self.z_matrix @ z
            lo[self.z_rows] += shift
            hi[self.z_rows] += shift
        if d is not None and self.d_rows.size:
            lo[self.d_rows] -= d[self.d_index]
            hi[self.d_rows] -= d[self.d_index]
        if self.first_move_box is not None and u_prev is not None:
            idx, du = self.first_move_box
            lo[idx] = np.maximum(lo[idx], u_prev[idx] - du)
            hi[idx] = np.minimum(hi[idx], u_prev[idx] + du)
        return lo, hi


def _assemble(
    data: MPCData,
    *,
    H: Any,
    q_0: np.ndarray,
    q_z: Any,
    q_y: np.ndarray,
    q_u: np.ndarray | None,
    q_Y: Any,
    simple: tuple[np.ndarray, np.ndarray],
    blocks: list[tuple],
    b_z: tuple[str, Any] | None,
    x_shift: np.ndarray,
    simple_dual_shift: np.ndarray,
    first_move_free: bool,
    formulation: str,
    prediction: dict,
    dense: bool,
) -> ParametricQP:
    """Stack the row blocks ``(name, rows, lower, upper[, output index])`` into a :class:`ParametricQP`."""
    nv = H.shape[0]
    mats, lows, highs, duals = [], [simple[0]], [simple[1]], [simple_dual_shift]
    start = {}
    row = nv
    d_rows, d_index = np.zeros(0, int), np.zeros(0, int)
    for name, M, lo, hi, *rest in blocks:
        start[name] = row
        k = M.shape[0]
        if k:
            mats.append(M)
            lows.append(lo)
            highs.append(hi)
            stages = data.horizon - 1 if name == "rate" else data.horizon
            duals.append(_shift_index(stages, k // stages, row, dual=True))
            if name == "output":
                d_rows, d_index = np.arange(row, row + k), rest[0]
        row += k
    A_ineq = None
    if mats:
        A_ineq = sp.vstack(mats, format="csr")
        if dense:
            A_ineq = A_ineq.toarray()
    z_rows, z_matrix = np.zeros(0, int), None
    if b_z is not None:
        z_matrix = b_z[1]
        z_rows = start[b_z[0]] + np.arange(z_matrix.shape[0])
    rate = data.rate_limited()
    first_box = (rate, cast(np.ndarray, data.du_max)[rate]) if rate.size and not first_move_free else None
    return ParametricQP(
        H=H,
        A_ineq=A_ineq,
        n_u=data.horizon * data.n_inputs,
        q_0=q_0,
        q_z=q_z,
        q_y=q_y,
        q_u=q_u,
        q_Y=q_Y,
        l_0=np.concatenate(lows),
        u_0=np.concatenate(highs),
        z_rows=z_rows,
        z_matrix=z_matrix,
        d_rows=d_rows,
        d_index=d_index,
        first_move_box=first_box,
        x_shift=x_shift,
        dual_shift=np.concatenate(duals),
        scale=data.scale,
        formulation=formulation,
        prediction=prediction,
    )


# ---------------------------------------------------------------------------- prediction
def _markov_parameters(A: np.ndarray, B: np.ndarray, C: np.ndarray, N: int) -> np.ndarray:
    """``C A^k B`` for ``k = 0..N-1``, shape ``(N, p, columns of B)``."""
    out = np.empty((N, C.shape[0], B.shape[1]))
    V = B.copy()
    for k in range(N):
        out[k] = C @ V
        V = A @ V
    return out


def _condensed_matrices(A: np.ndarray, B: np.ndarray, C: np.ndarray, N: int) -> tuple[np.ndarray, np.ndarray]:
    """Prediction matrices of the condensed form ``Y = Phi z_0 + Gamma U``.

    With ``z_{k+1} = A z_k + B u_k`` and ``y_k = C z_k``, stacking ``Y = [y_1; ...; y_N]`` and
    ``U = [u_0; ...; u_{N-1}]`` gives ``y_k = C A^k z_0 + sum_{j<k} C A^{k-1-j} B u_j``, i.e.
    ``Phi = [C A; C A^2; ...; C A^N]`` and the block lower-triangular Toeplitz matrix
    ``Gamma[k-1, j] = C A^{k-1-j} B`` (``j < k``).

    Parameters
    ----------
    A : (n, n); B : (n, m); C : (p, n)
    N : int
        Horizon.

    Returns
    -------
    Phi : numpy.ndarray of shape (N p, n)
    Gamma : numpy.ndarray of shape (N p, N m)
    """
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    Phi = np.empty((N, p, n))
    CA = C
    for k in range(N):
        CA = CA @ A
        Phi[k] = CA
    markov = _markov_parameters(A, B, C, N)
    Gamma = np.zeros((N, p, N, m))
    for k in range(N):  # output y_{k+1}
        for j in range(k + 1):
            Gamma[k, :, j, :] = markov[k - j]
    return Phi.reshape(N * p, n), Gamma.reshape(N * p, N * m)


def _terminal_matrices(A: np.ndarray, B: np.ndarray, N: int) -> tuple[np.ndarray, np.ndarray]:
    """``z_N = A^N z_0 + Gamma_N U`` with ``Gamma_N = [A^{N-1} B, ..., A B, B]``; returns ``(A^N, Gamma_N)``."""
    n, m = B.shape
    GN = np.empty((n, N * m))
    V = B.copy()
    for j in range(N - 1, -1, -1):
        GN[:, j * m : (j + 1) * m] = V
        V = A @ V
    return np.linalg.matrix_power(A, N), GN


def _difference_operator(N: int, m: int, first_move_free: bool) -> sp.csr_matrix:
    """``D U`` stacks ``u_0, u_1 - u_0, ..., u_{N-1} - u_{N-2}`` (first block dropped when ``u_{-1}`` is unknown)."""
    D_lil = sp.eye(N * m, format="lil") - sp.eye(N * m, k=-m, format="lil")
    D = D_lil.tocsr()
    return D[m:] if first_move_free else D


def cost_scale(
    A: np.ndarray, B_u: np.ndarray, C: np.ndarray, N: int, Q: np.ndarray, R: np.ndarray, S: np.ndarray
) -> float:
    """``1 / mean diag(H_c)`` of the condensed Hessian (without terminal part), from the Markov parameters.

    Any positive scale leaves the minimiser unchanged; this one makes the QP's curvature per
    move about one, whatever the physical units of the weights.
    """
    markov = _markov_parameters(A, B_u, C, N)  # (N, p, m)
    # diag of Gamma' Qbar Gamma: for input j of move i, sum over outputs k > i
    diag = 0.0
    for k in range(N):
        diag += (N - k) * np.einsum("pm,pq,qm->m", markov[k], Q, markov[k]).sum()
    diag += N * np.trace(R) + 2 * N * np.trace(S)
    mean = diag / (N * B_u.shape[1])
    return 1.0 / mean if mean > 0 else 1.0


# ---------------------------------------------------------------------------- shifts
def _shift_index(n_blocks: int, block: int, offset: int, dual: bool) -> np.ndarray:
    """Stage ``k`` takes stage ``k+1``; the last stage repeats itself (primal) or is zero (dual)."""
    idx = np.arange(n_blocks * block).reshape(n_blocks, block)
    out = np.empty_like(idx)
    out[:-1] = idx[1:] + offset
    out[-1] = -1 if dual else idx[-1] + offset
    return out.ravel()


# ---------------------------------------------------------------------------- condensed
def condensed_qp(data: MPCData, *, first_move_free: bool = False) -> ParametricQP:
    """The condensed QP in ``x = [U; s]`` (``s``: one slack per soft-bounded output).

    Parameters
    ----------
    data : MPCData
    first_move_free : bool
        ``u_{-1}`` unknown: no rate penalty or rate limit on the first move.

    Returns
    -------
    ParametricQP
    """
    A, Bu, w, C, N = data.A, data.B_u, data.w, data.C, data.horizon
    n, m, p = data.n_lift, data.n_inputs, data.n_outputs
    s = data.scale
    nu = N * m
    # prediction Y = Phi z + Gamma U + psi, with the input offset w as an extra input column
    Phi, Gamma_aug = _condensed_matrices(A, np.column_stack([Bu, w]), C, N)
    Gamma_aug = Gamma_aug.reshape(N * p, N, m + 1)
    Gamma = Gamma_aug[:, :, :m].reshape(N * p, nu)
    psi = Gamma_aug[:, :, m].sum(axis=1)
    Qbar_Gamma = _block_apply(data.Q, Gamma, N)  # (N p, N m)
    Rbar = np.kron(np.eye(N), data.R)
    D = _difference_operator(N, m, first_move_free)
    Sbar = sp.kron(sp.eye(D.shape[0] // m), data.S, format="csr")
    # J = U'Hc U + 2 U'g + const with
    # g = Gamma'Qbar(Phi z + psi - 1 y_t) - Rbar 1 u_ref - D'Sbar e1 u_prev + GN'P(A^N z + wN - z_ref)
    Hc = Gamma.T @ Qbar_Gamma + Rbar + (D.T @ Sbar @ D).toarray()
    F = Qbar_Gamma.T @ Phi  # (N m, n): Gamma' Qbar Phi, precomputed once
    # preview: column block j of G_N multiplies y_t,j+1 (stage j's output and its steady-state input);
    # the rate term weighs each move's change relative to the change of the steady-state input along
    # the previewed target, (D U - L Y_t)' Sbar (D U - L Y_t), so that S resists deviations from the
    # target's own pace, not the pace itself (L Y_t = 0 for a constant target)
    G_N = -Qbar_Gamma.T - np.kron(np.eye(N), data.R @ data.K_u)
    G_N -= D.T @ (Sbar @ _rate_preview(data, first_move_free))
    h = Qbar_Gamma.T @ psi - np.tile(data.R @ data.u_ref0, N)
    q_u = None
    if not first_move_free and np.any(data.S):
        E1 = np.zeros((D.shape[0], m))
        E1[:m] = np.eye(m)
        q_u = -(D.T @ (Sbar @ E1))
    if data.P is not None:
        AN, GN = _terminal_matrices(A, Bu, N)
        wN = _terminal_matrices(A, w[:, None], N)[1].sum(axis=1)
        GNP = GN.T @ data.P
        Hc += GNP @ GN
        F += GNP @ AN
        G_N[:, (N - 1) * p :] -= GNP @ data.K_z  # the terminal target is that of the last output
        h += GNP @ (wN - data.z_ref0)
    Hc = 0.5 * (Hc + Hc.T)
    G = G_N.reshape(nu, N, p).sum(axis=1)  # a constant target: every row of Y_t equal

    # slack variables and soft output rows: Gamma_j U + s_j >= lo_j - Phi_j z - psi_j - d_j, and <=
    lo_idx, hi_idx = data.bounded_outputs()
    bounded = np.union1d(lo_idx, hi_idx)
    ns = bounded.size
    nv = nu + ns
    H = np.zeros((nv, nv))
    H[:nu, :nu] = 2 * s * Hc
    q_0 = np.zeros(nv)
    q_0[:nu] = 2 * s * h
    q_z = np.zeros((nv, n))
    q_z[:nu] = 2 * s * F
    q_y = np.zeros((nv, p))
    q_y[:nu] = 2 * s * G
    q_Y = np.zeros((nv, N * p))
    q_Y[:nu] = 2 * s * G_N
    q_uprev = None
    if q_u is not None:
        q_uprev = np.zeros((nv, m))
        q_uprev[:nu] = 2 * s * np.asarray(q_u)
    if ns:
        H[nu:, nu:] = np.eye(ns) * 1e-6  # tiny curvature keeps H definite; the linear term is exact
        q_0[nu:] = s * data.soft_penalty

    rate_rows = _rate_rows(data, nv, offset=0)
    out_rows = _soft_output_rows(data, nv, nu, lambda k, idx: Gamma[k * p + idx], lambda k, idx: psi[k * p + idx])
    b_z = None
    if out_rows[0].shape[0]:  # the bounds of the soft output rows move with -Phi z
        b_z = ("output", -np.vstack([Phi[k * p + idx] for k in range(N) for idx in (lo_idx, hi_idx) if idx.size]))
    return _assemble(
        data,
        H=H,
        q_0=q_0,
        q_z=q_z,
        q_y=q_y,
        q_u=q_uprev,
        q_Y=q_Y,
        simple=(
            np.concatenate([np.tile(data.lower, N), np.zeros(ns)]),
            np.concatenate([np.tile(data.upper, N), np.full(ns, np.inf)]),
        ),
        blocks=[("rate", *rate_rows), ("output", *out_rows)],
        b_z=b_z,
        x_shift=np.concatenate([_shift_index(N, m, 0, dual=False), nu + np.arange(ns)]),
        simple_dual_shift=np.concatenate([_shift_index(N, m, 0, dual=True), nu + np.arange(ns)]),
        first_move_free=first_move_free,
        formulation="condensed",
        prediction={"N": N, "Phi": Phi, "Gamma": Gamma, "psi": psi},
        dense=True,
    )


# ---------------------------------------------------------------------------- shared rows
def _rate_rows(data: MPCData, nv: int, offset: int) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray]:
    """Rows ``-du <= u_k - u_{k-1} <= du`` for moves ``k >= 1``, stage by stage.

    The first move's limit ``|u_0 - u_{-1}| <= du`` is folded into its simple bounds instead.
    """
    N, m = data.horizon, data.n_inputs
    rate = data.rate_limited()
    if not rate.size or N == 1:
        return sp.csr_matrix((0, nv)), np.zeros(0), np.zeros(0)
    r = rate.size
    rows = np.arange((N - 1) * r)
    k = np.repeat(np.arange(1, N), r)
    j = np.tile(rate, N - 1)
    data_ = np.concatenate([np.ones(rows.size), -np.ones(rows.size)])
    cols = np.concatenate([offset + k * m + j, offset + (k - 1) * m + j])
    M = sp.csr_matrix((data_, (np.concatenate([rows, rows]), cols)), shape=(rows.size, nv))
    assert data.du_max is not None  # (some input is rate limited)
    du = np.tile(data.du_max[rate], N - 1)
    return M, -du, du


def _soft_output_rows(data: MPCData, nv: int, slack_start: int, stage_rows, stage_offset):
    """Soft rows per stage: ``y_kj + s_j >= lo_j`` (lower rows first), then ``y_kj - s_j <= hi_j``.

    ``stage_rows(k, idx)`` gives the coefficients of ``y_{k+1}[idx]`` in the non-slack variables
    (``slack_start`` columns), ``stage_offset(k, idx)`` its constant part; the state- and
    disturbance-dependent parts of the bounds are added per step.

    Returns
    -------
    rows : sparse (n_rows, nv); lower, upper : (n_rows,); output : (n_rows,) int
        ``output[r]`` is the output that row ``r`` bounds (its disturbance shifts the bound).
    """
    lo_idx, hi_idx = data.bounded_outputs()
    bounded = np.union1d(lo_idx, hi_idx)
    if not bounded.size:
        return sp.csr_matrix((0, nv)), np.zeros(0), np.zeros(0), np.zeros(0, int)
    assert data.y_lower is not None and data.y_upper is not None  # (some output is bounded)
    col = {int(j): i for i, j in enumerate(bounded)}
    rows, lo, hi, which = [], [], [], []
    for k in range(data.horizon):
        for side, idx in ((+1, lo_idx), (-1, hi_idx)):
            if not idx.size:
                continue
            coef = sp.csr_matrix(stage_rows(k, idx))
            slack = sp.csr_matrix(
                (np.full(idx.size, float(side)), (np.arange(idx.size), [col[int(j)] for j in idx])),
                shape=(idx.size, nv - slack_start),
            )
            rows.append(sp.hstack([coef, slack]))
            which.append(idx)
            bound = (data.y_lower if side > 0 else data.y_upper)[idx] - stage_offset(k, idx)
            lo.append(bound if side > 0 else np.full(idx.size, -np.inf))
            hi.append(np.full(idx.size, np.inf) if side > 0 else bound)
    return sp.vstack(rows, format="csr"), np.concatenate(lo), np.concatenate(hi), np.concatenate(which)


def _rate_preview(data: MPCData, first_move_free: bool) -> np.ndarray:
    """``L`` with ``(L Y_t)_k = K_u (y_t,k+1 - y_t,k)`` for moves ``k >= 1`` (zero for ``k = 0``), rows as ``D U``."""
    N, m, p = data.horizon, data.n_inputs, data.n_outputs
    L: np.ndarray = np.zeros((N, m, N, p))
    for k in range(1, N):
        L[k, :, k, :] = data.K_u
        L[k, :, k - 1, :] = -data.K_u
    L = L.reshape(N * m, N * p)
    return L[m:] if first_move_free else L


def _block_apply(Q: np.ndarray, V: np.ndarray, N: int) -> np.ndarray:
    """``Qbar V`` for ``Qbar = I_N (x) Q`` and ``V`` of shape ``(N p,)`` or ``(N p, k)``."""
    p = Q.shape[0]
    blocks = V.reshape(N, p, -1)
    return np.einsum("ij,kjl->kil", Q, blocks).reshape(V.shape)
