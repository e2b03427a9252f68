"""The sparse MPC quadratic program: inputs and states as variables, the dynamics as equality rows.

The same cost as the condensed QP (:mod:`koopmpc.control.condensed`, whose data structures and
row builders it shares), written on the states ``z_1..z_N`` of the lifted model (paper eq.
liftedSystem); larger, but its matrices are sparse and do not grow with the horizon squared.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from koopmpc.control.condensed import (
    MPCData,
    ParametricQP,
    _assemble,
    _difference_operator,
    _rate_preview,
    _rate_rows,
    _shift_index,
    _soft_output_rows,
)

__all__ = ["sparse_qp"]


def sparse_qp(data: MPCData, *, first_move_free: bool = False) -> ParametricQP:
    """The sparse QP in ``x = [U; z_1; ...; z_N; s]`` with the dynamics as equality rows.

    The cost is the same as :func:`condensed_qp`'s, written on the states:
    ``sum_k (C z_k - y_t)' Q (C z_k - y_t) + ...``; rows ``z_1 - B_u u_0 = A z_0 + w`` and
    ``z_{k+1} - A z_k - B_u u_k = w`` carry the state ``z_0`` into the bounds.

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
    nu, nz = N * m, N * n
    lo_idx, hi_idx = data.bounded_outputs()
    ns = np.union1d(lo_idx, hi_idx).size
    nv = nu + nz + ns
    D = _difference_operator(N, m, first_move_free)
    Sbar = sp.kron(sp.eye(D.shape[0] // m), data.S, format="csr")
    CQC = sp.csr_matrix(C.T @ data.Q @ C)
    blocks_zz = [CQC] * N
    if data.P is not None:
        blocks_zz[-1] = CQC + sp.csr_matrix(data.P)
    Hc = sp.block_diag([sp.kron(sp.eye(N), data.R) + D.T @ Sbar @ D, *blocks_zz, sp.csr_matrix((ns, ns))], format="csc")
    H_lil = (2 * s * Hc).tolil()
    if ns:
        # scipy-stubs types lil __setitem__ for scalar values only; scipy takes a sparse block
        H_lil[nu + nz :, nu + nz :] = sp.eye(ns) * 1e-6  # type: ignore[assignment]
    H = H_lil.tocsc()
    CQ = C.T @ data.Q  # (n, p)
    q_y = np.zeros((nv, p))
    q_y[:nu] = -np.tile(data.R, (N, 1)) @ data.K_u
    q_y[nu : nu + nz] = -np.tile(CQ, (N, 1))
    q_0 = np.zeros(nv)
    q_0[:nu] = -np.tile(data.R @ data.u_ref0, N)
    if data.P is not None:
        q_y[nu + nz - n : nu + nz] -= data.P @ data.K_z
        q_0[nu + nz - n : nu + nz] -= data.P @ data.z_ref0
    # preview: stage k's input and state z_{k+1} take y_t,k+1
    terminal = sp.csr_matrix((n, N * p))
    if data.P is not None:
        terminal = sp.hstack([sp.csr_matrix((n, (N - 1) * p)), sp.csr_matrix(data.P @ data.K_z)], format="csr")
    q_Y = -2 * s * sp.vstack([
        sp.kron(sp.eye(N), sp.csr_matrix(data.R @ data.K_u))
        + sp.csr_matrix(D.T @ (Sbar @ _rate_preview(data, first_move_free))),
        sp.kron(sp.eye(N), sp.csr_matrix(CQ)) + sp.vstack([sp.csr_matrix((nz - n, N * p)), terminal]),
        sp.csr_matrix((ns, N * p)),
    ], format="csr")  # fmt: skip
    q_y *= 2 * s
    q_0 *= 2 * s
    if ns:
        q_0[nu + nz :] = s * data.soft_penalty
    q_u = None
    if not first_move_free and np.any(data.S):
        E1 = np.zeros((D.shape[0], m))
        E1[:m] = np.eye(m)
        q_u = np.zeros((nv, m))
        q_u[:nu] = -2 * s * (D.T @ (Sbar @ E1))

    # dynamics: [-B_u (x) I] U + [I - shift(A)] Z = [A z_0 + w; w; ...]
    dyn = sp.hstack(
        [
            -sp.kron(sp.eye(N), Bu),
            sp.eye(nz) - sp.kron(sp.eye(N, k=-1), A),
            sp.csr_matrix((nz, ns)),
        ],
        format="csr",
    )
    w_all = np.tile(w, N)
    dyn_rows = (dyn, w_all, w_all.copy())
    rate_rows = _rate_rows(data, nv, offset=0)

    def stage_rows(k: int, idx: np.ndarray) -> sp.csr_matrix:
        block = sp.lil_matrix((idx.size, nu + nz))
        block[:, nu + k * n : nu + (k + 1) * n] = C[idx]
        return block.tocsr()

    out_rows = _soft_output_rows(data, nv, nu + nz, stage_rows, lambda k, idx: np.zeros(idx.size))
    return _assemble(
        data,
        H=H,
        q_0=q_0,
        q_z=sp.csr_matrix((nv, n)),
        q_y=q_y,
        q_u=q_u,
        q_Y=q_Y,
        simple=(
            np.concatenate([np.tile(data.lower, N), np.full(nz, -np.inf), np.zeros(ns)]),
            np.concatenate([np.tile(data.upper, N), np.full(nz, np.inf), np.full(ns, np.inf)]),
        ),
        blocks=[("dynamics", *dyn_rows), ("rate", *rate_rows), ("output", *out_rows)],
        b_z=("dynamics", A),  # the first dynamics block carries A z_0
        x_shift=np.concatenate(
            [_shift_index(N, m, 0, dual=False), _shift_index(N, n, nu, dual=False), nu + nz + np.arange(ns)]
        ),
        simple_dual_shift=np.concatenate(
            [_shift_index(N, m, 0, dual=True), _shift_index(N, n, nu, dual=True), nu + nz + np.arange(ns)]
        ),
        first_move_free=first_move_free,
        formulation="sparse",
        prediction={"N": N, "C": C},
        dense=False,
    )
