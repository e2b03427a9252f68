"""Reduced-order Koopman models on a subset of modes (paper, "Selection of Koopman Modes").

The paper keeps the ``N`` modes of largest power, ``V_N = [v_1 ... v_N]``, and projects the
model onto them: ``A~ = V^{-1} A V``, ``B~ = V^{-1} B`` (and ``C~ = C V`` for the outputs).
For ``N < n`` the matrix ``V_N`` is not square, so ``V^{-1}`` needs a reading:

- ``projection="oblique"`` (default, the paper's formula read through its eigenfunctions):
  the kept rows of the full ``V^{-1}``, i.e. the kept left modes ``W_N^H``. The reduced
  coordinates are the Koopman eigenfunctions ``phi_i(z) = w_i^H z`` of the kept modes (the
  paper's ``<z, w_i>``); dropped modes are projected out along their own invariant subspace,
  so the reduced model is the exact modal truncation of the full one.
- ``projection="least_squares"``: the pseudo-inverse ``V_N^+`` (the literal inverse of the
  non-square ``V_N``): coordinates are the least-squares fit of ``z`` by the kept modes, i.e.
  the orthogonal projection onto their span. ``A~`` is the same (the span is invariant) but
  ``B~`` and the lifted coordinates differ.

The reduced model is real: a conjugate pair ``(v, conj v)`` is represented by the real basis
``[Re v, Im v]``, in which ``A~`` has the block ``[[a, b], [-b, a]]`` for ``lambda = a + ib``
and the coordinates are ``(2 Re phi, -2 Im phi)``.

Schur fallback. When the kept modes have no usable eigenbasis (``A`` defective or nearly so
inside the kept set, e.g. a repeated eigenvalue of a delay embedding), the eigenvector-based
projection loses all accuracy. ``basis="auto"`` then uses the real Schur form
``A = Q T Q^T`` reordered (LAPACK ``dtrsen``) so that the kept eigenvalues lead: ``Q_1``, an
orthonormal basis of their invariant subspace, replaces ``V_N``; ``A~ = T_11`` is upper
quasi-triangular; the oblique projection is ``P = Q_1^T - X Q_2^T`` with ``X`` solving the
Sylvester equation ``T_11 X - X T_22 = -T_12`` (the spectral projector), the least-squares one
``P = Q_1^T``. The result is the same model up to a change of coordinates whenever both
exist.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import scipy.linalg

from koopmpc._validation import positive_int
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.model import KoopmanModel
from koopmpc.observables import Projected
from koopmpc.spectral.balanced import MARGINAL_MARGIN, balanced_reduction, regression_lift
from koopmpc.spectral.pod import pod_reduction
from koopmpc.spectral.spectrum import BIORTHOGONALITY_TOL, ILL_CONDITIONED, Ranking, Spectrum
from koopmpc.spectral.spectrum import spectrum as compute_spectrum

Projection = Literal["oblique", "least_squares"]
Basis = Literal["auto", "modal", "schur"]
Method = Literal["modes", "pod", "balanced"]
#: The reduction methods of :func:`reduce`.
METHODS = ("modes", "pod", "balanced")


@dataclass(frozen=True)
class _Reduction:
    """A real reduced model's matrices: ``z_r = P z``, ``A_r = P A T`` in exact arithmetic."""

    A: np.ndarray  # (r, r)
    P: np.ndarray  # (r, n)
    T: np.ndarray  # (n, r) basis of the kept invariant subspace, P @ T = I
    eigenvalues: np.ndarray  # (r,) eigenvalues of A


def reduce(
    model: KoopmanModel,
    n_modes: int,
    data: Dataset | np.ndarray | None = None,
    *,
    method: Method = "modes",
    by: Ranking = "power",
    projection: Projection = "oblique",
    basis: Basis = "auto",
    spectrum: Spectrum | None = None,
    steady_state: bool = False,
    lift: Literal["auto", "projection", "regression"] = "auto",
    band_hz: float | None = None,
    out_of_band_weight: float = 0.0,
) -> KoopmanModel:
    """Reduce a Koopman model to ``n_modes`` states: its most important modes (paper) or its data's POD.

    ``method="modes"`` (default) is the paper's reduction, described below; ``method="pod"``
    is the Galerkin projection onto the leading principal directions of the lifted training
    data (:mod:`koopmpc.spectral.pod`), ``z_r = U_r^T z``, ``A_r = U_r^T A U_r``,
    ``B_r = U_r^T B``, ``C_r = C U_r`` (affine models: in affine coordinates, the constant
    kept as one state), with ``steady_state=True`` keeping the full model's steady states in
    the subspace (the reduced model then has the full model's steady-state gain). Either way
    the result is a real :class:`KoopmanModel` whose ``lift`` maps measurement histories
    straight to its coordinates, and its ``fit_info`` holds its Koopman reading
    (``eigenvalues``; :func:`koopmpc.spectral.reduced_modes` maps its modes to the outputs).

    Parameters
    ----------
    model : KoopmanModel
        The full model, ``A (n, n)``, ``B (n, m)``, ``C (p, n)``.
    n_modes : int
        Number of modes to keep, ``1 <= n_modes <= n``. A conjugate pair counts as two. When
        the last mode selected has its conjugate partner just beyond ``n_modes``, the partner
        is kept too (the model stays real), so the result has ``n_modes + 1`` states; a
        ``UserWarning`` says so and ``fit_info["n_modes"]`` holds the actual number.
    data : Dataset or array_like of shape (K, n), optional
        Data defining the mode power (paper: the training data); required for
        ``by="power"`` unless ``spectrum`` already carries power (then ``data`` is not used).
    by : {"power", "magnitude", "frequency"}
        Ranking of the modes (see :meth:`Spectrum.ranking`); ``"power"`` is the paper's.
    projection : {"oblique", "least_squares"}
        How the state is mapped to the kept modes (see the module docstring); ``"oblique"``
        (left modes, the kept rows of ``V^{-1}``) is the paper's ``V^{-1}``.
    basis : {"auto", "modal", "schur"}
        ``"modal"``: real basis ``[Re v, Im v]`` of the kept eigenvectors (coordinates are
        eigenfunctions). ``"schur"``: orthonormal Schur basis of the kept invariant subspace.
        ``"auto"`` (default): modal unless its checks fail - condition number of the kept
        basis above ``1e8``, ``max |P T - I| > 1e-8``, or (oblique) a relative left-invariance
        residual ``||P A - A~ P||_F / (||A||_F ||P||_F) > 1e-8`` - then Schur.
    spectrum : Spectrum, optional
        A precomputed :func:`spectrum` of ``model`` (saves the eigen-decomposition when
        reducing to several sizes).
    method : {"modes", "pod"}
        The paper's modal truncation, or the POD Galerkin projection (``data`` required;
        ``by``, ``projection``, ``basis`` and ``spectrum`` then do not apply).
    steady_state : bool
        ``method="pod"`` only: keep the full model's steady states (needs ``I - A`` invertible
        without the constant feature; warns and ignores otherwise).
    lift : {"auto", "projection", "regression"}
        ``method="balanced"`` only: how measured histories map to the reduced states.
        ``"projection"``: the truncation's projector ``z_r = P z``; ``"regression"``: the
        least-squares state estimate of :func:`koopmpc.spectral.balanced.regression_lift`
        (needs ``data``); ``"auto"``: regression when ``data`` is a Dataset.
    band_hz : float, optional
        ``method="balanced"`` only: balance the Gramians of the band ``0 .. band_hz`` Hz
        (frequency-limited balanced truncation, :mod:`koopmpc.spectral.balanced`) instead of
        all frequencies; None (default): ordinary balanced truncation. See docs/reduction.md
        for what it changes on the simulated arm.
    out_of_band_weight : float
        With ``band_hz``: the weight in ``[0, 1]`` of the frequencies above the band (0: the
        band alone; 1: ordinary balancing).

    Returns
    -------
    KoopmanModel
        Real ``A~ (r, r)``, ``B~ (r, m)``, ``C~ = C T (p, r)``, the same ``dt``, and
        observables ``Projected(model.observables, P)`` with ``P (r, n)``, so that ``lift``
        maps measurement histories straight to reduced coordinates (None when the model has
        no observables). ``fit_info`` holds ``kept_modes`` (indices into the spectrum),
        ``kept_eigenvalues`` (``[re, im]`` pairs: the eigenvalues of ``A~``, in the order of
        ``kept_modes`` for the modal basis), ``kept_power_fraction`` (kept share of the
        summed power, None without power), ``by``, ``projection``, ``basis`` (the one used),
        ``basis_check`` (why the modal basis failed its checks, or None),
        ``n_modes_requested``, ``n_modes``, ``reduced_from_n_lift``,
        ``condition_number_modes`` (``cond V``), ``condition_number_basis`` and
        ``projector_norm`` (``||P||_2``).

    Raises
    ------
    KoopmpcError
        ``n_modes`` outside ``1 .. n``; ``by="power"`` without data or power; unknown option;
        a ``spectrum`` that is not the model's.

    Warns
    -----
    UserWarning
        When a conjugate pair made the model one state larger than requested.
    NumericalWarning
        Unstable or ill-conditioned modes (from :func:`spectrum`), the Schur fallback, a
        failed Schur reordering, or a projector of norm above ``1e8`` (kept and dropped
        invariant subspaces nearly parallel: the selection splits a near-defective cluster).

    Examples
    --------
    >>> import numpy as np
    >>> from koopmpc import KoopmanModel
    >>> full = KoopmanModel(np.diag([0.9, 0.5, 0.1]), np.ones((3, 1)), np.ones((1, 3)), dt=0.1)
    >>> small = reduce(full, 2, by="magnitude")
    >>> np.round(np.sort(np.linalg.eigvals(small.A).real), 12).tolist()
    [0.5, 0.9]
    """
    if not isinstance(model, KoopmanModel):
        raise KoopmpcError(f"model must be a KoopmanModel, got {type(model).__name__}")
    n = model.n_lift
    n_modes = positive_int(n_modes, "n_modes")
    if n_modes > n:
        raise KoopmpcError(f"n_modes must be at most the lifted dimension n = {n}, got {n_modes}")
    if method not in METHODS:
        raise KoopmpcError(f"method must be one of {', '.join(map(repr, METHODS))}, got {method!r}")
    if lift not in ("auto", "projection", "regression"):
        raise KoopmpcError(f"lift must be 'auto', 'projection' or 'regression', got {lift!r}")
    if (band_hz is not None or out_of_band_weight) and method != "balanced":
        raise KoopmpcError(f"band_hz and out_of_band_weight apply to method='balanced' only, got method={method!r}")
    if method in ("pod", "balanced"):
        return _reduce_projection(model, n_modes, data, method, steady_state=bool(steady_state), lift=lift,
                                  band_hz=band_hz, out_of_band_weight=out_of_band_weight)
    if steady_state:
        raise KoopmpcError("steady_state=True applies to method='pod' only")
    if by not in ("power", "magnitude", "frequency"):
        raise KoopmpcError(f"by must be 'power', 'magnitude' or 'frequency', got {by!r}")
    if projection not in ("oblique", "least_squares"):
        raise KoopmpcError(f"projection must be 'oblique' or 'least_squares', got {projection!r}")
    if basis not in ("auto", "modal", "schur"):
        raise KoopmpcError(f"basis must be 'auto', 'modal' or 'schur', got {basis!r}")
    spec = _model_spectrum(model, data, spectrum, by)

    kept = _select(spec, n_modes, by)
    if kept.size > n_modes:
        warnings.warn(
            f"n_modes={n_modes} would split a complex-conjugate pair; its partner is kept as well, "
            f"so the reduced model has {kept.size} states",
            UserWarning,
            stacklevel=2,
        )

    reduction, reason = None, None
    if basis != "schur":
        reduction, reason = _modal_reduction(model.A, spec, kept, projection)
        if reason is not None and basis == "modal":
            warnings.warn(
                f"the modal basis of the kept modes is inaccurate ({reason}); basis='auto' would use a Schur basis",
                NumericalWarning,
                stacklevel=2,
            )
    used = "modal"
    if basis == "schur" or (basis == "auto" and reason is not None):
        if basis == "auto":
            warnings.warn(
                f"reduce: the modal basis of the kept modes is unusable ({reason}); using an "
                f"orthonormal Schur basis of their invariant subspace instead",
                NumericalWarning,
                stacklevel=2,
            )
        schur = _schur_reduction(model.A, spec, kept, projection)
        if schur is not None:
            reduction, used = schur, "schur"
        elif reduction is None:  # basis="schur" requested but the reordering failed
            reduction, reason = _modal_reduction(model.A, spec, kept, projection)
    assert reduction is not None

    P_norm = float(np.linalg.norm(reduction.P, 2))
    if P_norm > ILL_CONDITIONED:
        warnings.warn(
            f"the projector onto the kept modes has norm {P_norm:.3g}: kept and dropped invariant "
            f"subspaces are nearly parallel (the selection splits a near-defective eigenvalue "
            f"cluster); the reduced model is ill-conditioned",
            NumericalWarning,
            stacklevel=2,
        )
    r = reduction.A.shape[0]
    reduced = _projected_model(model, reduction.A, reduction.P, reduction.T)
    kept_power = None
    if spec.has_power:
        total = float(spec.power.sum())
        kept_power = float(spec.power[kept].sum() / total) if total > 0 else None
    reduced.fit_info = {
        "method": "modes",
        "eigenvalues": _eigen_pairs(reduced.A),
        "reduced_from_n_lift": n,
        "n_modes_requested": n_modes,
        "n_modes": r,
        "kept_modes": [int(i) for i in kept],
        "kept_eigenvalues": [[float(z.real), float(z.imag)] for z in reduction.eigenvalues],
        "kept_power_fraction": kept_power,
        "by": by,
        "projection": projection,
        "basis": used,
        "basis_check": reason,
        "condition_number_modes": spec.condition_number,
        "condition_number_basis": float(np.linalg.cond(reduction.T)),
        "projector_norm": P_norm,
    }
    return reduced


def reduced_modes(model: KoopmanModel) -> tuple[np.ndarray, np.ndarray]:
    """A model's Koopman eigenvalues and its modes mapped to the outputs (marker space).

    For a full delay model ``C v_i`` is the current-output block of the mode; for a reduced model
    ``C_r v_i`` with ``v_i`` an eigenvector of ``A_r``: either way the shape the outputs take
    when that mode alone is excited, so that full and reduced models can be read side by side.

    Parameters
    ----------
    model : KoopmanModel

    Returns
    -------
    eigenvalues : ndarray of complex, shape (r,)
        By decreasing magnitude (conjugate pairs adjacent).
    output_modes : ndarray of complex, shape (p, r)
        ``C V`` with ``V`` the unit-norm eigenvectors of ``A``, scaled to unit 2-norm of ``C V``
        per column where nonzero (the output shape; its size is what the data give it).
    """
    if not isinstance(model, KoopmanModel):
        raise KoopmpcError(f"model must be a KoopmanModel, got {type(model).__name__}")
    lam, V = np.linalg.eig(np.asarray(model.A))
    order = np.lexsort((-lam.imag, -np.abs(lam)))
    lam, V = lam[order], V[:, order]
    Y = np.asarray(model.C) @ V
    norms = np.linalg.norm(Y, axis=0)
    return lam, Y / np.where(norms > 0, norms, 1.0)


# ---------------------------------------------------------------------- shared
def _projected_model(model: KoopmanModel, A_r: np.ndarray, P: np.ndarray, T: np.ndarray) -> KoopmanModel:
    """``KoopmanModel(A_r, P B, C T)`` whose observables apply ``P`` to the full lifting."""
    obs = model.observables
    return KoopmanModel(A_r, P @ model.B, model.C @ T, model.dt,
                        observables=Projected(obs, P) if obs is not None else None)


def _eigen_pairs(A: np.ndarray) -> list[list[float]]:
    """Eigenvalues of ``A`` as ``[re, im]`` pairs, by decreasing magnitude."""
    lam = np.linalg.eigvals(A) if A.size else np.zeros(0, dtype=complex)
    lam = lam[np.lexsort((-lam.imag, -np.abs(lam)))]
    return [[float(z.real), float(z.imag)] for z in lam]


def _reduce_projection(model: KoopmanModel, r: int, data: Any, method: str, *, steady_state: bool,
                       lift: str = "auto", band_hz: float | None = None,
                       out_of_band_weight: float = 0.0) -> KoopmanModel:
    """``method="pod"`` and ``method="balanced"`` of :func:`reduce`: ``A_r = P A T`` for a basis ``T``."""
    if method == "pod":
        if data is None:
            raise KoopmpcError("method='pod' needs data (the training Dataset, or its lifted states) for the POD basis")
        T, P, info = pod_reduction(model, r, data, steady_state=steady_state)
    else:
        if steady_state:
            raise KoopmpcError("steady_state=True applies to method='pod' only")
        T, P, info = balanced_reduction(model, r, data if isinstance(data, Dataset) else None, band_hz=band_hz,
                                        out_of_band_weight=out_of_band_weight)
    A_r = P @ model.A @ T
    if band_hz is not None:
        n_outer = int(np.sum(np.abs(np.linalg.eigvals(A_r)) >= 1.0 - MARGINAL_MARGIN))
        if n_outer > info["n_marginal"]:
            warnings.warn(f"frequency-limited balancing (band_hz = {band_hz:g}) left {n_outer - info['n_marginal']} "
                          f"reduced eigenvalues of the stable part at |lambda| >= {1 - MARGINAL_MARGIN:g}: "
                          f"the reduced model may be unstable; try a wider band", NumericalWarning, stacklevel=3)
    reduced = _projected_model(model, A_r, P, T)
    info["lift"] = "projection"
    if lift == "regression" and (method != "balanced" or not isinstance(data, Dataset) or model.observables is None):
        raise KoopmpcError("lift='regression' needs method='balanced', a model with observables and a training Dataset")
    if method == "balanced" and lift != "projection" and isinstance(data, Dataset) and model.observables is not None:
        L = regression_lift(model, A_r, reduced.B, reduced.C, data, P)
        reduced = KoopmanModel(A_r, reduced.B, reduced.C, model.dt, observables=Projected(model.observables, L))
        info["lift"] = "regression"
        info["lift_norm"] = float(np.linalg.norm(L, 2))
    reduced.fit_info = {
        "method": method,
        "eigenvalues": _eigen_pairs(A_r),
        "reduced_from_n_lift": model.n_lift,
        "n_modes_requested": r,
        "n_modes": r,
        **info,
        "projector_norm": float(np.linalg.norm(P, 2)),
        "condition_number_basis": float(np.linalg.cond(T)),
    }
    return reduced


# ---------------------------------------------------------------------- selection
def _model_spectrum(model: KoopmanModel, data: Any, spec: Spectrum | None, by: str) -> Spectrum:
    """The spectrum to rank with: the given one (checked against the model) or a new one."""
    if spec is None:
        if by == "power" and data is None:
            raise KoopmpcError(
                "by='power' needs data (the training Dataset) to compute mode power; pass data, a "
                "spectrum with power, or choose by='magnitude' or 'frequency'"
            )
        return compute_spectrum(model, data)
    if not isinstance(spec, Spectrum):
        raise KoopmpcError(f"spectrum must be a koopmpc.spectral.Spectrum, got {type(spec).__name__}")
    if spec.n_modes != model.n_lift:
        raise KoopmpcError(f"spectrum has {spec.n_modes} modes but the model's A is {model.n_lift} x {model.n_lift}")
    # A cheap identity check: the spectrum's modes must be eigenvectors of this A.
    resid = np.abs(model.A @ spec.modes - spec.modes * spec.eigenvalues).max()
    if resid > 1e-6 * max(1.0, np.abs(model.A).max()):
        raise KoopmpcError(f"spectrum does not belong to this model (max |A V - V Lambda| = {resid:.3g})")
    if not spec.has_power and data is not None:
        spec = spec.with_power(data)
    if by == "power" and not spec.has_power:
        raise KoopmpcError("by='power' needs data or a spectrum computed with data; neither was given")
    return spec


def _select(spec: Spectrum, n_modes: int, by: Ranking) -> np.ndarray:
    """The first modes of the ranking up to ``n_modes``, never splitting a conjugate pair."""
    order = spec.ranking(by)
    kept: list[int] = []
    for i in order:
        if len(kept) >= n_modes:
            break
        if spec.partners[i] != i and spec.partners[i] in kept:
            continue  # already added with its leader
        kept.append(int(i))
        if spec.partners[i] != i:
            kept.append(int(spec.partners[i]))
    return np.asarray(kept, dtype=int)


# ---------------------------------------------------------------------- modal basis
def _modal_reduction(
    A: np.ndarray, spec: Spectrum, kept: np.ndarray, projection: Projection
) -> tuple[_Reduction, str | None]:
    """Real modal basis ``T = [.., v_real, .., Re v, Im v, ..]`` and its projection ``P``.

    Returns the reduction and None, or the reason why its accuracy checks failed.
    """
    V, W = spec.modes, spec.left_modes
    cols, rows = [], []
    for i in kept:
        if spec.partners[i] == i:
            cols.append(V[:, i].real)
            rows.append(W[:, i].real)  # phi = w^H z
        elif spec.partners[i] > i:  # the leader (Im lambda > 0) of a pair
            v, w = V[:, i], W[:, i]
            cols += [v.real, v.imag]
            # z = v phi + conj(v phi) = Re v (2 Re phi) + Im v (-2 Im phi); phi = w^H z
            rows += [2.0 * w.real, 2.0 * w.imag]
    T = np.column_stack(cols)
    P = np.vstack(rows) if projection == "oblique" else np.linalg.pinv(T)
    A_r = P @ A @ T  # the paper's V^{-1} A V on the kept modes
    reduction = _Reduction(A_r, P, T, spec.eigenvalues[kept])
    cond = float(np.linalg.cond(T))
    r = T.shape[1]
    if not np.isfinite(cond) or cond > ILL_CONDITIONED:
        return reduction, f"condition number of the kept eigenvectors {cond:.3g} > {ILL_CONDITIONED:.0e}"
    bi = float(np.abs(P @ T - np.eye(r)).max())
    if not np.isfinite(bi) or bi > BIORTHOGONALITY_TOL:
        return reduction, f"max |P T - I| = {bi:.3g} > {BIORTHOGONALITY_TOL:g}"
    if projection == "oblique":
        scale = np.linalg.norm(A) * np.linalg.norm(P)  # Frobenius: cheap, and bounds the 2-norms
        left = float(np.linalg.norm(P @ A - A_r @ P) / scale) if scale > 0 else 0.0
        if not np.isfinite(left) or left > BIORTHOGONALITY_TOL:
            return reduction, f"left-invariance residual {left:.3g} > {BIORTHOGONALITY_TOL:g}"
    return reduction, None


# ---------------------------------------------------------------------- Schur basis
def _schur_reduction(A: np.ndarray, spec: Spectrum, kept: np.ndarray, projection: Projection) -> _Reduction | None:
    """Orthonormal basis of the kept invariant subspace from the reordered real Schur form.

    Returns None (with a warning) when LAPACK cannot reorder the Schur form.
    """
    n = A.shape[0]
    Tsch, Q = scipy.linalg.schur(A, output="real")
    select = _schur_selection(Tsch, spec, kept)
    ts, qs, wr, wi, m, _s, _sep, info = scipy.linalg.lapack.dtrsen(select.astype(np.int32), Tsch, Q, job="N")
    if info != 0:
        warnings.warn(
            f"reordering the Schur form failed (LAPACK dtrsen info={info}: eigenvalues too close to "
            f"swap); keeping the modal basis",
            NumericalWarning,
            stacklevel=3,
        )
        return None
    if m != kept.size:
        warnings.warn(
            f"the Schur basis holds {m} states for {kept.size} kept modes: a near-defective "
            f"cluster's eigenvalues are real in one decomposition and complex in the other",
            NumericalWarning,
            stacklevel=3,
        )
    Q1, Q2 = qs[:, :m], qs[:, m:]
    T11 = ts[:m, :m]
    if projection == "least_squares" or m == n:
        P = Q1.T
    else:
        # block-diagonalise T by [[I, X], [0, I]]: T11 X - X T22 = -T12 (spectral projector)
        X = scipy.linalg.solve_sylvester(T11, -ts[m:, m:], -ts[:m, m:])
        P = Q1.T - X @ Q2.T
    return _Reduction(T11.copy(), P, Q1, wr[:m] + 1j * wi[:m])


def _schur_selection(Tsch: np.ndarray, spec: Spectrum, kept: np.ndarray) -> np.ndarray:
    """Diagonal positions of the real Schur form that hold the kept eigenvalues.

    Each kept real eigenvalue or pair is matched to the nearest unused 1x1 or 2x2 diagonal
    block (globally greedy on the distance between eigenvalues with ``Im >= 0``).
    """
    n = Tsch.shape[0]
    starts, sizes, values = [], [], []
    j = 0
    while j < n:
        size = 2 if j + 1 < n and Tsch[j + 1, j] != 0.0 else 1
        block = np.linalg.eigvals(Tsch[j : j + size, j : j + size])
        starts.append(j)
        sizes.append(size)
        values.append(block[np.argmax(block.imag)])
        j += size
    values_arr = np.asarray(values)
    leaders = np.asarray([i for i in kept if spec.partners[i] >= i], dtype=int)
    wanted = spec.eigenvalues[leaders]
    dist = np.abs(wanted[:, None] - values_arr[None, :])
    used_k = np.zeros(leaders.size, dtype=bool)
    used_b = np.zeros(values_arr.size, dtype=bool)
    select = np.zeros(n, dtype=bool)
    for flat in np.argsort(dist, axis=None, kind="stable"):
        k, b = divmod(int(flat), values_arr.size)
        if used_k[k] or used_b[b]:
            continue
        used_k[k] = used_b[b] = True
        select[starts[b] : starts[b] + sizes[b]] = True
        if used_k.all():
            break
    return select
