"""Data-driven reduction: Galerkin projection onto the lifted data's principal directions.

The DMD way of reducing a lifted model (Schmid 2010; PyDMD's ``svd_rank``): the leading ``r``
left singular vectors ``U_r`` of the lifted training snapshots ``Z = [z_1 ... z_K]`` (proper
orthogonal decomposition, POD) span the subspace in which the data live, and the model is
projected onto it, ``z_r = U_r^T z``, ``A_r = U_r^T A U_r``, ``B_r = U_r^T B``, ``C_r = C U_r``.
Unlike a modal truncation the kept subspace is chosen by how much of the *data* it holds, so
the lifted state of every sample is reconstructed as well as ``r`` directions allow.

Affine models (``fit_hdmd(..., affine=True)``, a constant feature ``1`` last in ``z``) are
reduced in affine coordinates: ``z ~ z_0 + V x`` with the constant kept as a state, i.e. the
basis ``T = [[z_0, V], [1, 0]]`` and the projector ``P = [[0, 1], [V^T, -V^T z_0]]`` (``P T =
I``), so that ``z_r = P z = [1; V^T (z_b - z_0)]``: the offset is one exact eigenvalue-1 state
and the other ``r - 1`` directions are the POD of the data about ``z_0``.

``steady_state=True`` puts the full model's steady states into the kept subspace: for an affine
model with stable ``A_bb`` (the block without the constant) every steady state is
``z*(u) = z*_0 + S u`` with ``S = (I - A_bb)^{-1} B_b``; ``z_0 = z*(u_mean)`` and the ``m``
columns of ``S`` are kept first, and the POD fills the rest of the subspace orthogonal to them.
Any projection whose basis contains the steady states reproduces them (rational
interpolation at ``z = 1``: if ``z* = T x*`` then ``P (I - A) T x* = P B u``), so the reduced
model's steady-state gain and its output at every steady state are the full model's, which is
what a controller's steady-state targets (and offset-free control) rely on.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.model import KoopmanModel
from koopmpc.observables import constant_feature

#: ``cond(I - A_bb)`` above which the steady states are not used (an eigenvalue at or near 1).
STEADY_STATE_COND_LIMIT = 1e10


@dataclass(frozen=True)
class SnapshotPOD:
    """Principal directions of a model's lifted training states.

    Attributes
    ----------
    modes : ndarray, shape (n_b, n_b)
        Orthonormal directions in columns, decreasing energy (``n_b`` = lifted size without the
        constant feature).
    energy : ndarray, shape (n_b,)
        Squared singular values: the data's energy along each direction (lifted units squared).
    mean : ndarray, shape (n_b,) or None
        The centre the directions are taken about (affine models), None for raw snapshots.
    n_samples : int
        Lifted states used.
    """

    modes: np.ndarray
    energy: np.ndarray
    mean: np.ndarray | None
    n_samples: int


def lifted_gram(model: KoopmanModel, data: Dataset | np.ndarray, *, chunk_rows: int = 8192) -> tuple[np.ndarray,
                                                                                                      np.ndarray, int]:
    """``(sum_t z_t z_t^T, sum_t z_t, K)`` over every complete lifted state of ``data``.

    Parameters
    ----------
    model : KoopmanModel
        Its observables lift ``data`` (a Dataset); an array is taken as lifted states ``(K, n)``.
    data : Dataset or array_like of shape (K, n)
    chunk_rows : int
        Rows lifted at a time (memory ``O(chunk_rows n)``).

    Returns
    -------
    gram : ndarray, shape (n, n)
    total : ndarray, shape (n,)
    count : int
    """
    n = model.n_lift
    gram, total, count = np.zeros((n, n)), np.zeros(n), 0
    for Z in _lifted_chunks(model, data, chunk_rows):
        if Z.shape[1] != n:
            raise KoopmpcError(f"lifted states must have {n} columns (the model's lifted size), got {Z.shape[1]}")
        gram += Z.T @ Z
        total += Z.sum(axis=0)
        count += Z.shape[0]
    if count == 0:
        raise KoopmpcError("data has no complete lifted state (shorter than the observable's window or all NaN)")
    return gram, total, count


def _lifted_chunks(model: KoopmanModel, data: Any, chunk_rows: int):
    if not isinstance(data, Dataset):
        Z = np.asarray(data, dtype=float)
        if Z.ndim != 2:
            raise KoopmpcError(f"data must be a Dataset or lifted states (K, n), got shape {Z.shape}")
        Z = Z[np.isfinite(Z).all(axis=1)]
        for a in range(0, Z.shape[0], chunk_rows):
            yield Z[a : a + chunk_rows]
        return
    obs = model.observables
    if obs is None:
        raise KoopmpcError("the model has no observables to lift data with; pass lifted states (K, n) instead")
    if data.n_outputs != model.n_outputs or data.n_inputs != model.n_inputs:
        raise KoopmpcError(f"data has {data.n_outputs} outputs and {data.n_inputs} inputs; the model has "
                           f"{model.n_outputs} and {model.n_inputs}")
    off = obs.history_length - 1
    for y, u in data.iter_arrays():
        for a in range(off, y.shape[0], chunk_rows):
            b = min(a + chunk_rows, y.shape[0])
            Z = obs.lift_episode(y[a - off : b], u[a - off : b])
            yield Z[np.isfinite(Z).all(axis=1)]


def snapshot_pod(model: KoopmanModel, data: Dataset | np.ndarray, *, centre: bool | None = None) -> SnapshotPOD:
    """POD of the lifted training states (left singular vectors of ``Z``, via its Gram matrix).

    Parameters
    ----------
    model : KoopmanModel
    data : Dataset or array_like of shape (K, n)
        Training data (lifted with the model's observables) or lifted states.
    centre : bool, optional
        Take the directions about the mean. Default: True for an affine model (whose constant
        feature is then left out of the directions), False otherwise (the DMD convention).

    Returns
    -------
    SnapshotPOD
    """
    gram, total, count = lifted_gram(model, data)
    c = constant_feature(model.observables, model.n_outputs, model.n_inputs)
    keep = np.arange(model.n_lift) if c is None else np.delete(np.arange(model.n_lift), c)
    gram, total = gram[np.ix_(keep, keep)], total[keep]
    centre = c is not None if centre is None else bool(centre)
    mean = total / count if centre else None
    if mean is not None:
        gram = gram - count * np.outer(mean, mean)
    energy, modes = np.linalg.eigh(0.5 * (gram + gram.T))
    order = np.argsort(energy)[::-1]
    return SnapshotPOD(modes[:, order], np.maximum(energy[order], 0.0), mean, count)


def _orthonormal_complement_pod(pod_modes: np.ndarray, energy: np.ndarray, Q: np.ndarray, k: int,
                                extra: np.ndarray | None = None) -> np.ndarray:
    """``k`` orthonormal directions orthogonal to ``Q`` holding most of the POD energy left.

    The data's second moment ``U diag(energy) U^T (+ extra extra^T)`` is deflated by ``Q``
    (``(I - QQ^T) ... (I - QQ^T)``) and its leading eigenvectors are taken.
    """
    if k <= 0:
        return np.zeros((pod_modes.shape[0], 0))
    F = pod_modes * np.sqrt(energy)  # second-moment factor
    if extra is not None:
        F = np.hstack([F, extra.reshape(F.shape[0], -1)])
    F = F - Q @ (Q.T @ F)
    W, _s, _ = np.linalg.svd(F, full_matrices=False)
    return W[:, :k]


def pod_reduction(
    model: KoopmanModel,
    n_states: int,
    data: Dataset | np.ndarray,
    *,
    steady_state: bool = False,
    u_centre: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Basis ``T (n, r)`` and projector ``P (r, n)`` (``P T = I``) of the POD Galerkin reduction.

    Parameters
    ----------
    model : KoopmanModel
        The full model (affine or not).
    n_states : int
        ``r``: reduced states (for an affine model the constant is one of them).
    data : Dataset or array_like of shape (K, n)
        Training data.
    steady_state : bool
        Keep the full model's steady states in the subspace (see the module docstring); needs
        an affine model with ``I - A_bb`` invertible, or a raw one with ``I - A`` invertible,
        and ``r >= m + 1`` (affine) or ``r >= m`` (raw).
    u_centre : ndarray of shape (m,), optional
        The input about which the steady states are centred (affine models); default the
        mean input of ``data`` when it is a Dataset, else zero.

    Returns
    -------
    T, P : ndarray
    info : dict
        ``energy_fraction`` (share of the data's energy about the centre kept by the POD part),
        ``steady_state`` (whether steady states were kept), ``centred``.
    """
    n, m = model.n_lift, model.n_inputs
    A, B = np.asarray(model.A), np.asarray(model.B)
    c = constant_feature(model.observables, model.n_outputs, model.n_inputs)
    pod = snapshot_pod(model, data)
    n_b = pod.modes.shape[0]
    r_free = n_states - (1 if c is not None else 0)  # directions besides the constant
    if r_free < 0 or r_free > n_b:
        raise KoopmpcError(f"n_modes = {n_states} is not possible for this model (lifted size {n}"
                           f"{', one state is the constant' if c is not None else ''})")
    info: dict[str, Any] = {"steady_state": False, "centred": pod.mean is not None}
    keep = np.arange(n) if c is None else np.delete(np.arange(n), c)
    Q = np.zeros((n_b, 0))
    z0 = pod.mean
    if steady_state:
        S, z0_ss = _steady_states(A, B, c, keep, model, data, u_centre)
        if S is None:
            warnings.warn("reduce(method='pod', steady_state=True): I - A is singular or nearly so (a mode at "
                          "eigenvalue 1 in the states; fit with affine=True to make the offset exact); the "
                          "steady states are not kept", NumericalWarning, stacklevel=3)
        elif r_free < m:
            raise KoopmpcError(f"steady_state=True keeps the {m} steady-state directions besides the constant: "
                               f"n_modes must be at least {m + (1 if c is not None else 0)}, got {n_states}")
        else:
            Q, _ = np.linalg.qr(S)
            if z0_ss is not None:
                z0 = z0_ss
            info["steady_state"] = True
    # the data about the centre actually used: its covariance plus the shift of the centre
    shift = None if z0 is None or pod.mean is None else np.sqrt(pod.n_samples) * (pod.mean - z0)
    V = np.hstack([Q, _orthonormal_complement_pod(pod.modes, pod.energy, Q, r_free - Q.shape[1], shift)])
    total_energy = float(pod.energy.sum())
    info["energy_fraction"] = float(pod.energy[:r_free].sum() / total_energy) if total_energy > 0 else 1.0
    T = np.zeros((n, n_states))
    P = np.zeros((n_states, n))
    if c is None:
        T[:, :] = V
        P[:, :] = V.T
    else:
        T[c, 0] = 1.0
        T[keep, 0] = z0
        T[np.ix_(keep, np.arange(1, n_states))] = V
        P[0, c] = 1.0
        P[np.ix_(np.arange(1, n_states), keep)] = V.T
        P[1:, c] = -V.T @ z0
    return T, P, info


def _steady_states(A: np.ndarray, B: np.ndarray, c: int | None, keep: np.ndarray, model: KoopmanModel, data: Any,
                   u_centre: np.ndarray | None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Directions ``S = (I - A_bb)^{-1} B_b`` and the steady state at ``u_centre`` (affine), or None."""
    A_bb = A[np.ix_(keep, keep)]
    M = np.eye(keep.size) - A_bb
    if not np.isfinite(M).all() or np.linalg.cond(M) > STEADY_STATE_COND_LIMIT:
        return None, None
    S = np.linalg.solve(M, B[keep])
    if c is None:
        return S, None
    if u_centre is None:
        u_centre = data.u[np.isfinite(data.u).all(axis=1)].mean(axis=0) if isinstance(data, Dataset) else (
            np.zeros(B.shape[1]))
    z0 = np.linalg.solve(M, A[keep, c] + B[keep] @ np.asarray(u_centre, dtype=float))
    return S, z0
