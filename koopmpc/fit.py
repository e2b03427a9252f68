"""Hankel DMD: least-squares identification of ``z+ = A z + B u`` from lifted snapshots.

The paper's eq. (ABdefinition) is ``[A B] = Z+ [Z; U]^+`` with the snapshot matrices holding
samples in columns. We never form them: with ``Phi_t = [z_t; u_t]`` the normal equations need
only the Gram matrices ``G = sum_t Phi_t Phi_t^T`` and ``H = sum_t Phi_t z_{t+1}^T``, which
are accumulated chunk by chunk and episode by episode (:class:`HDMDAccumulator`), so memory
is ``O(n^2)`` whatever the length of the recording, and partial sums from several workers can
be merged (:meth:`HDMDAccumulator.merge`). The minimum-norm solution is then
``[A B]^T = G^+ H``, the same as the pseudo-inverse of the paper when the data are well
conditioned.

Structure: with delay observables every block of ``z_{t+1}`` except the newest is a copy of
a block of ``z_t`` (:meth:`Observable.shift_structure`); those rows of ``[A B]`` are set
exactly (0/1) and only the ``p`` unknown rows are regressed, which also makes ``H`` ``n/p``
times cheaper to accumulate.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import scipy.linalg

from koopmpc._memory import check_allocation
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.model import KoopmanModel
from koopmpc.observables import DEFAULT_CHUNK_ROWS, Affine, Delays, Observable, SnapshotChunk


@dataclass
class HDMDAccumulator:
    """Running sums of the HDMD normal equations for one observable and data shape.

    Parameters
    ----------
    observables : Observable
        The lifting in use.
    n_outputs, n_inputs : int
        ``p`` and ``m`` of the data.
    exploit_structure : bool
        Regress only the rows of ``[A B]`` that the observable's shift structure leaves unknown.

    Notes
    -----
    ``gram`` is ``sum_t [z_t; u_t][z_t; u_t]^T`` of shape ``(n + m, n + m)`` and ``cross`` is
    ``sum_t [z_t; u_t] z_{t+1}[unknown]^T``. Accumulators of disjoint data can be added with
    :meth:`merge` in any order (the sums are exact up to floating-point rounding).
    """

    observables: Observable
    n_outputs: int
    n_inputs: int
    exploit_structure: bool = True
    n_pairs: int = 0
    n_dropped: int = 0
    gram: np.ndarray = field(init=False, repr=False)
    cross: np.ndarray = field(init=False, repr=False)
    cross_y: np.ndarray | None = field(init=False, repr=False, default=None)
    shift: np.ndarray = field(init=False, repr=False)
    fit_output: bool = field(init=False, default=False)

    def __post_init__(self) -> None:
        p, m = self.n_outputs, self.n_inputs
        n = self.observables.n_features(p, m)
        _check_memory(self.observables, p, m)  # before allocating anything
        self.n_lift = n
        shift = self.observables.shift_structure(p, m) if self.exploit_structure else None
        self.shift = np.full(n, -1, dtype=int) if shift is None else np.asarray(shift, dtype=int)
        self.unknown = np.flatnonzero(self.shift < 0)
        self.gram = np.zeros((n + m, n + m))
        self.cross = np.zeros((n + m, self.unknown.size))
        try:
            self.observables.output_indices(p, m)
        except KoopmpcError:
            # no verbatim y_t in z: C is fitted by least squares as well
            self.fit_output = True
            self.cross_y = np.zeros((n, p))

    def add(self, chunk: SnapshotChunk) -> None:
        """Add the snapshot pairs of one chunk."""
        self.n_dropped += chunk.n_dropped
        K = chunk.Z.shape[0]
        if K == 0:
            return
        phi = np.hstack([chunk.Z, chunk.U])
        self.gram += phi.T @ phi  # symmetric rank-K update (BLAS syrk)
        self.cross += phi.T @ chunk.Z_next[:, self.unknown]
        if self.cross_y is not None:
            self.cross_y += chunk.Z.T @ chunk.Y
        self.n_pairs += K

    def add_dataset(self, data: Dataset, *, chunk_rows: int = DEFAULT_CHUNK_ROWS, progress: Any = None) -> None:
        """Lift ``data`` chunk by chunk and add its pairs.

        Episodes lifted by plain :class:`~koopmpc.observables.Delays` take the Hankel fast path
        (:meth:`add_delay_episode`), which never forms the lifted matrices.
        """
        if data.n_outputs != self.n_outputs or data.n_inputs != self.n_inputs:
            raise KoopmpcError(
                f"data has {data.n_outputs} outputs and {data.n_inputs} inputs; this fit expects "
                f"{self.n_outputs} and {self.n_inputs}"
            )
        hankel = self.exploit_structure and type(self.observables) is Delays and not self.fit_output
        for y, u in data.iter_arrays():
            _check_scale(y, u, data)
            if hankel:
                self.add_delay_episode(y, u)
                if progress is not None:
                    progress.update(y.shape[0])
                continue
            episode = Dataset(y, u, data.dt)
            for chunk in self.observables.snapshot_chunks(episode, chunk_rows=chunk_rows):
                self.add(chunk)
                if progress is not None:
                    progress.update(chunk.Z.shape[0] + chunk.n_dropped)

    def add_delay_episode(self, y: np.ndarray, u: np.ndarray) -> None:
        """Add one episode lifted by ``Delays`` through the Hankel structure of the sums.

        With ``w_t = [y_t; u_t]``, the regressors ``[z_t; u_t]`` and the target ``y_{t+1}`` are
        blocks of the window ``[w_{t+1}; w_t; ...; w_{t-L}]``, ``L = max(d, d_u)``. Over a run of
        consecutive pairs ``t = a .. b-1`` the window's Gram matrix is block Toeplitz up to edge
        terms, ``M[i+1, j+1] = M[i, j] + w_{a-1-i} w_{a-1-j}^T - w_{b-1-i} w_{b-1-j}^T``, so only
        its first block row needs a pass over the data (``L + 2`` products of ``(p + m)``-wide
        views, nothing lifted) and every other block costs two rank-one updates. Pairs touched
        by NaN split the episode into runs of good pairs, each summed exactly.
        """
        obs = cast(Delays, self.observables)  # the Hankel fast path: plain Delays (see add_dataset)
        d, du = obs.n_delays, obs.input_delays
        p, m = self.n_outputs, self.n_inputs
        L = obs.offset
        T = y.shape[0]
        if T < L + 2:
            return
        t = np.arange(L, T - 1)  # candidate pairs (t, t+1)
        bad = ~np.isfinite(y).all(axis=1)
        if bad.any():
            # pair t uses the y rows t-d .. t+1
            seen = np.concatenate([[0], np.cumsum(bad)])
            ok = seen[t + 2] - seen[t - d] == 0
        else:
            ok = np.ones(t.size, dtype=bool)
        w = np.hstack([y, u])
        phi, target = delay_window_positions(d, du, p, m)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
        for start, stop in zip(edges[::2], edges[1::2]):
            M = _window_gram(w, int(t[start]), int(t[stop - 1]) + 1, L)
            self.gram += M[np.ix_(phi, phi)]
            self.cross += M[np.ix_(phi, target)]
        self.n_pairs += int(ok.sum())
        self.n_dropped += int((~ok).sum())

    def merge(self, other: HDMDAccumulator) -> HDMDAccumulator:
        """Add another accumulator's sums into this one (for parallel / distributed fits)."""
        if other.gram.shape != self.gram.shape or other.cross.shape != self.cross.shape:
            raise KoopmpcError("other accumulator was built for a different observable or data shape")
        self.gram += other.gram
        self.cross += other.cross
        if self.cross_y is not None and other.cross_y is not None:
            self.cross_y += other.cross_y
        self.n_pairs += other.n_pairs
        self.n_dropped += other.n_dropped
        return self

    def subtract(self, other: HDMDAccumulator) -> HDMDAccumulator:
        """Remove the sums of a subset of this accumulator's data (the inverse of :meth:`merge`).

        Cross-validation fits each fold by subtracting the held-out part's sums from the total
        instead of summing the rest again; the result equals an accumulator of the remaining
        data up to floating-point rounding of the sums.
        """
        if other.gram.shape != self.gram.shape or other.cross.shape != self.cross.shape:
            raise KoopmpcError("other accumulator was built for a different observable or data shape")
        if other.n_pairs > self.n_pairs:
            raise KoopmpcError(f"other holds {other.n_pairs} pairs, more than this accumulator's {self.n_pairs}")
        self.gram -= other.gram
        self.cross -= other.cross
        if self.cross_y is not None and other.cross_y is not None:
            self.cross_y -= other.cross_y
        self.n_pairs -= other.n_pairs
        self.n_dropped -= other.n_dropped
        return self

    def solve(self, dt: float, *, rcond: float | None = None, ridge: float = 0.0) -> KoopmanModel:
        """Solve the normal equations for ``A``, ``B`` (and ``C`` when not a selection).

        Parameters
        ----------
        dt : float
            Sample period in seconds, stored in the model.
        rcond : float, optional
            Relative cut-off on the singular values of ``[Z; U]`` below which directions are
            treated as zero (minimum-norm solution). Default: a Cholesky solve when the scaled
            Gram matrix is well conditioned, else a cut-off at ``sqrt((n + m) * eps)``, the
            precision the Gram formulation resolves.
        ridge : float
            Tikhonov weight ``>= 0`` added to the diagonal of the Gram matrix (absolute, in the
            squared units of the lifted state).

        Returns
        -------
        KoopmanModel
        """
        n, m, p = self.n_lift, self.n_inputs, self.n_outputs
        q = n + m
        ridge = float(ridge)
        if not np.isfinite(ridge) or ridge < 0:
            raise KoopmpcError(f"ridge must be a finite number >= 0, got {ridge}")
        if self.n_pairs == 0:
            raise _no_pairs_error(self.observables, self.n_dropped)
        bad = np.flatnonzero(~np.isfinite(np.diag(self.gram)))
        if bad.size or not np.isfinite(self.cross).all():
            which = f"regressor {int(bad[0])} of {q}" if bad.size else "a cross term"
            raise KoopmpcError(
                f"the HDMD sums overflowed ({which} is not finite): the lifted values are too large; "
                f"rescale the data or use lower-order observables"
            )
        if self.n_pairs < q and ridge == 0.0:
            raise KoopmpcError(
                f"too few samples: {self.n_pairs} snapshot pairs ({self.n_dropped} dropped for NaN) "
                f"for {q} regressors (lifted size {n} + {m} inputs); record at least {q} pairs, use "
                f"fewer observables, or pass ridge > 0"
            )
        # Jacobi scaling: the columns of [Z; U] differ by orders of magnitude (mm vs duty
        # cycle, y**11 vs y); scaling leaves the least-squares solution unchanged when it is
        # unique and keeps the eigen-decomposition accurate.
        diag = np.diag(self.gram).copy()
        scale = np.where(diag > 0, 1.0 / np.sqrt(np.where(diag > 0, diag, 1.0)), 1.0)
        gs = self.gram * scale[:, None] * scale[None, :]
        if ridge:
            gs[np.diag_indices(q)] += ridge * scale**2
        theta, rank, cond = _solve_normal_equations(gs, scale[:, None] * self.cross, rcond)
        if rank < q:
            warnings.warn(
                f"HDMD regression is rank deficient: effective rank {rank} of {q} regressors "
                f"({self.n_pairs} pairs); the minimum-norm solution is used",
                NumericalWarning,
                stacklevel=3,
            )
        theta = scale[:, None] * theta  # (q, n_unknown)
        AB = np.zeros((n, q))
        AB[self.unknown] = theta.T
        known = np.flatnonzero(self.shift >= 0)
        AB[known, self.shift[known]] = 1.0
        A, B = AB[:, :n], AB[:, n:]
        if self.fit_output:
            gz = self.gram[:n, :n]
            C = np.linalg.lstsq(gz + ridge * np.eye(n), cast(np.ndarray, self.cross_y), rcond=None)[0].T
        else:
            C = np.zeros((p, n))
            C[np.arange(p), self.observables.output_indices(p, m)] = 1.0
        model = KoopmanModel(A, B, C, dt, observables=self.observables)
        model.fit_info = {
            "n_pairs": self.n_pairs,
            "n_dropped": self.n_dropped,
            "rank": rank,
            "n_regressors": q,
            "condition_number_scaled_gram": cond,
            "ridge": ridge,
            "rcond": rcond,
            "structure_rows_fixed": int(known.size),
        }
        return model



def _no_pairs_error(observables: Observable, n_dropped: int) -> KoopmpcError:
    return KoopmpcError(
        f"no usable snapshot pairs: the data are shorter than the observable's window "
        f"({observables.history_length} samples) or every pair touches a NaN "
        f"({n_dropped} dropped)"
    )


def _check_memory(observables: Observable, p: int, m: int) -> None:
    """Room for the Gram matrix of ``observables`` and one working copy of it (scaling, factorisation)."""
    n = observables.n_features(p, m)
    check_allocation(16.0 * (n + m) ** 2, f"HDMD with {observables!r} on {p} outputs and {m} inputs "
                     f"({n + m:,} regressors)", "use fewer observables (e.g. fewer delays)")


def _check_scale(y: np.ndarray, u: np.ndarray, data: Dataset) -> None:
    """Refuse data so large that the sums of products of samples would overflow; names the column."""
    limit = np.sqrt(np.finfo(float).max / (16.0 * max(y.shape[0], 1)))
    for arr, kind, names in ((y, "output", data.output_names), (u, "input", data.input_names)):
        peak = np.fmax.reduce(np.abs(arr), axis=0)  # NaN (lost readings) ignored
        over = np.flatnonzero(peak > limit)
        if over.size:
            j = int(over[0])
            label = f"{kind} column {j}" + (f" ({names[j]!r})" if names else "")
            raise KoopmpcError(
                f"{label} reaches {peak[j]:.3g}: HDMD sums products of samples, which overflow beyond "
                f"about {limit:.3g} for {y.shape[0]} samples; rescale that column"
            )


def _solve_normal_equations(gs: np.ndarray, rhs: np.ndarray, rcond: float | None) -> tuple[np.ndarray, int, float]:
    """Minimum-norm solution of ``gs x = rhs`` for a scaled Gram matrix ``gs`` (unit diagonal).

    A well-conditioned ``gs`` is solved by Cholesky (condition estimated by LAPACK ``pocon``);
    otherwise, or when ``rcond`` is given, by its eigen-decomposition with eigenvalues below
    ``max(rcond**2, q eps) * lambda_max`` treated as zero (the pseudo-inverse of eq.
    ABdefinition, resolved to the precision the Gram formulation has).

    Returns
    -------
    x : ndarray, shape rhs.shape
    rank : int
        Effective rank.
    cond : float
        Condition number of ``gs`` (estimated on the Cholesky path).
    """
    q = gs.shape[0]
    eps = np.finfo(float).eps
    if rcond is None:
        try:
            factor = scipy.linalg.cho_factor(gs, check_finite=False)
            inv_cond, info = scipy.linalg.lapack.dpocon(factor[0], np.abs(gs).sum(axis=0).max())
            if info == 0 and inv_cond > 1e3 * q * eps:
                return scipy.linalg.cho_solve(factor, rhs, check_finite=False), q, float(1.0 / inv_cond)
        except np.linalg.LinAlgError:
            pass  # not positive definite: rank deficient, use the eigen-decomposition
    elif not np.isfinite(rcond) or rcond < 0:
        raise KoopmpcError(f"rcond must be a finite number >= 0, got {rcond}")
    evals, evecs = np.linalg.eigh(gs)
    top = max(evals[-1], 0.0)
    cutoff = (q * eps if rcond is None else max(float(rcond) ** 2, q * eps)) * top
    keep = evals > cutoff
    inv = (evecs[:, keep] / evals[keep]) @ evecs[:, keep].T
    rank = int(keep.sum())
    return inv @ rhs, rank, float(evals[-1] / evals[keep][0]) if rank else float("inf")


def delay_window_positions(n_delays: int, input_delays: int, p: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Where ``Delays(n_delays, input_delays)``'s regressors and target sit in a window Gram.

    With ``q = p + m`` the window Gram of :func:`window_gram` holds lag ``k`` (``-1`` for
    ``w_{t+1}``) of ``w_t = [y_t; u_t]`` at rows ``(k + 1) q ..``; its blocks for a smaller
    delay count are a sub-block of a larger window's, so one window Gram serves every delay
    count up to its own.

    Returns
    -------
    phi : ndarray of int, shape (n + m,)
        Rows of ``[z_t; u_t]``: ``y_t .. y_{t-d}``, ``u_{t-1} .. u_{t-d_u}``, then ``u_t``.
    target : ndarray of int, shape (p,)
        Rows of ``y_{t+1}``.
    """
    q = p + m

    def pos(lag: int, cols: np.ndarray) -> np.ndarray:
        return (lag + 1) * q + cols  # lag -1 is the block of w_{t+1}

    phi = np.concatenate(
        [pos(k, np.arange(p)) for k in range(n_delays + 1)]
        + [pos(k, p + np.arange(m)) for k in range(1, input_delays + 1)]
        + [pos(0, p + np.arange(m))]
    )
    return phi, pos(-1, np.arange(p))


def window_gram(w: np.ndarray, a: int, b: int, L: int) -> np.ndarray:
    """Public name of the window Gram ``M`` of the Hankel fast path (see :func:`_window_gram`)."""
    return _window_gram(w, a, b, L)


def _window_gram(w: np.ndarray, a: int, b: int, L: int) -> np.ndarray:
    """``M[i, j] = sum_{t=a}^{b-1} w_{t-i} w_{t-j}^T`` for lags ``i, j = -1 .. L`` as one matrix.

    The first block row is computed from the data; the rest by the Toeplitz recursion with
    rank-one edge corrections (see :meth:`HDMDAccumulator.add_delay_episode`).
    """
    q = w.shape[1]
    nb = L + 2
    M = np.empty((nb * q, nb * q))

    def blk(i: int) -> slice:
        return slice((i + 1) * q, (i + 2) * q)

    top = w[a + 1 : b + 1]
    for j in range(-1, L + 1):
        M[blk(-1), blk(j)] = top.T @ w[a - j : b - j]
    for i in range(-1, L):
        for j in range(i, L):
            M[blk(i + 1), blk(j + 1)] = (
                M[blk(i), blk(j)] + np.outer(w[a - 1 - i], w[a - 1 - j]) - np.outer(w[b - 1 - i], w[b - 1 - j])
            )
    for i in range(-1, L + 1):  # mirror the upper block triangle
        for j in range(i + 1, L + 1):
            M[blk(j), blk(i)] = M[blk(i), blk(j)].T
    return M


def fit_hdmd(
    data: Dataset | Iterable[Dataset],
    observables: Observable,
    *,
    rcond: float | None = None,
    ridge: float = 0.0,
    chunk_rows: int = DEFAULT_CHUNK_ROWS,
    exploit_structure: bool = True,
    progress: bool = False,
    affine: bool = False,
) -> KoopmanModel:
    """Identify a lifted linear model by Hankel DMD (paper, eq. ABdefinition).

    Solves ``min ||Z+ - A Z - B U||_F`` over the snapshot pairs of every episode, with
    ``C`` the selection of ``y_t`` from ``z``.

    Parameters
    ----------
    data : Dataset or iterable of Dataset
        Training data. An iterable (e.g. a generator reading episodes from disk) is consumed
        once; the result equals that of the concatenated Dataset.
    observables : Observable
        The lifting, e.g. ``Delays(10)`` (paper).
    rcond : float, optional
        Relative singular-value cut-off of ``[Z; U]`` (see :meth:`HDMDAccumulator.solve`).
    ridge : float
        Tikhonov regularisation ``>= 0`` (0 = the paper's pseudo-inverse).
    chunk_rows : int
        Rows lifted at a time; bounds memory at ``O(chunk_rows n)``.
    exploit_structure : bool
        Fix the known shift rows of delay observables exactly (recommended).
    progress : bool
        Show a tqdm progress bar over samples.
    affine : bool
        Append a constant feature (:class:`~koopmpc.observables.Affine`): ``z = [f(y); 1]``, so
        the model is ``z+ = A z + B u + c`` with the offset ``c`` in the last column of ``A`` and
        the markers' offset from the origin one mode of eigenvalue exactly 1 (default False: the
        paper's lifting). The model's observables are then ``Affine(observables)``.

    Returns
    -------
    KoopmanModel
        With ``A (n, n)``, ``B (n, m)``, ``C (p, n)``, ``dt`` and ``fit_info`` (pairs used,
        pairs dropped for NaN, effective rank, condition number).

    Raises
    ------
    KoopmpcError
        On bad arguments, no usable pairs, or fewer pairs than regressors (without ridge).

    Warns
    -----
    NumericalWarning
        When pairs were dropped for NaN (with their number) or the regression is rank deficient.

    Examples
    --------
    >>> import numpy as np
    >>> from koopmpc import Dataset, Identity, fit_hdmd
    >>> rng = np.random.default_rng(0)
    >>> A = np.array([[0.9, 0.1], [0.0, 0.8]]); B = np.array([[0.0], [1.0]])
    >>> u = rng.normal(size=(200, 1)); y = np.zeros((200, 2))
    >>> for t in range(199):
    ...     y[t + 1] = A @ y[t] + B @ u[t]
    >>> model = fit_hdmd(Dataset(y, u, dt=0.1), Identity())
    >>> bool(np.allclose(model.A, A) and np.allclose(model.B, B))
    True
    """
    if not isinstance(observables, Observable):
        raise KoopmpcError(f"observables must be a koopmpc Observable, got {type(observables).__name__}")
    if affine and not isinstance(observables, Affine):
        observables = Affine(observables)
    episodes = [data] if isinstance(data, Dataset) else data
    if isinstance(data, Dataset) and max(y.shape[0] for y, _ in data.iter_arrays()) < observables.offset + 2:
        raise _no_pairs_error(observables, 0)  # before sizing anything by the observable
    if isinstance(data, Dataset):
        _check_memory(observables, data.n_outputs, data.n_inputs)  # before the progress bar starts
    acc: HDMDAccumulator | None = None
    dt: float | None = None
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=data.n_samples if isinstance(data, Dataset) else None, unit="sample", desc="fit_hdmd")
    try:
        for i, d in enumerate(episodes):
            if not isinstance(d, Dataset):
                raise KoopmpcError(f"data[{i}] must be a koopmpc.Dataset, got {type(d).__name__}")
            if acc is None:
                acc = HDMDAccumulator(observables, d.n_outputs, d.n_inputs, exploit_structure)
                dt = d.dt
            elif not np.isclose(d.dt, cast(float, dt), rtol=1e-9, atol=0.0):
                raise KoopmpcError(f"data[{i}].dt = {d.dt} differs from the first episode's dt = {dt}")
            acc.add_dataset(d, chunk_rows=chunk_rows, progress=bar)
    finally:
        if bar is not None:
            bar.close()
    if acc is None or dt is None:
        raise KoopmpcError("data must hold at least one Dataset, got none")
    model = acc.solve(dt, rcond=rcond, ridge=ridge)
    if acc.n_dropped:
        warnings.warn(
            f"fit_hdmd dropped {acc.n_dropped} snapshot pairs touched by NaN (lost readings); "
            f"{acc.n_pairs} pairs used",
            NumericalWarning,
            stacklevel=2,
        )
    return model
