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
from typing import Any

import numpy as np

from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.model import KoopmanModel
from koopmpc.observables import DEFAULT_CHUNK_ROWS, Delays, Observable, SnapshotChunk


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

        Episodes without NaN lifted by plain :class:`~koopmpc.observables.Delays` take the
        Hankel fast path (:meth:`add_delay_episode`), which never forms the lifted matrices.
        """
        if data.n_outputs != self.n_outputs or data.n_inputs != self.n_inputs:
            raise KoopmpcError(
                f"data has {data.n_outputs} outputs and {data.n_inputs} inputs; this fit expects "
                f"{self.n_outputs} and {self.n_inputs}"
            )
        hankel = self.exploit_structure and type(self.observables) is Delays and not self.fit_output
        for episode in data.episodes:
            y, u = next(episode.iter_arrays())
            if hankel and y.shape[0] > self.observables.offset + 1 and np.isfinite(y).all():
                self.add_delay_episode(y, u)
                if progress is not None:
                    progress.update(y.shape[0])
                continue
            for chunk in self.observables.snapshot_chunks(episode, chunk_rows=chunk_rows):
                self.add(chunk)
                if progress is not None:
                    progress.update(chunk.Z.shape[0] + chunk.n_dropped)

    def add_delay_episode(self, y: np.ndarray, u: np.ndarray) -> None:
        """Add one NaN-free episode lifted by ``Delays`` using the Hankel structure of the sums.

        Every block of ``G`` and ``H`` is a lagged product ``S(a, i, b, j) = sum_t a_{t-i}
        b_{t-j}^T`` of the signals ``a, b in {y, u}`` over the pairs ``t = t0 .. t1``. Shifting
        both lags by one only moves the summation window by one sample, so all blocks with the
        same lag difference follow from one full product plus a few rank-one edge terms:
        ``O((d + 2) p^2 T)`` work instead of ``O((d + 1)^2 p^2 T)``, and no lifted matrix.
        """
        obs = self.observables
        d, du, off = obs.n_delays, obs.input_delays, obs.offset
        t0, t1 = off, y.shape[0] - 2  # pairs (t, t+1)
        sig = {"y": y, "u": u}
        # [z_t; u_t] = [y_t .. y_{t-d}, u_{t-1} .. u_{t-du}, u_t] as (signal, lag) blocks
        blocks = [("y", i) for i in range(d + 1)] + [("u", i) for i in range(1, du + 1)] + [("u", 0)]
        sizes = [sig[a].shape[1] for a, _ in blocks]
        starts = np.concatenate([[0], np.cumsum(sizes)])
        base: dict[tuple[str, int, str, int], np.ndarray] = {}

        def window(a: str, lag: int, lo: int, hi: int) -> np.ndarray:
            return sig[a][lo - lag : hi + 1 - lag]

        def lagged(a: str, i: int, b: str, j: int) -> np.ndarray:
            r = min(i, j)
            if t0 - (i - r) < 0 or t0 - (j - r) < 0:
                # the moved window would leave the episode: one direct product instead
                return window(a, i, t0, t1).T @ window(b, j, t0, t1)
            key, mirror = (a, i - r, b, j - r), (b, j - r, a, i - r)
            if key not in base:
                if mirror in base:
                    base[key] = base[mirror].T
                else:
                    base[key] = window(a, i - r, t0, t1).T @ window(b, j - r, t0, t1)
            out = base[key].copy()
            # sum over t in [t0, t1] of a_{t-i} b_{t-j}^T = the base window moved by -r
            if r > 0:
                add_lo, add_hi, rem_lo, rem_hi = t0 - r, t0 - 1, t1 - r + 1, t1
            elif r < 0:
                add_lo, add_hi, rem_lo, rem_hi = t1 + 1, t1 - r, t0, t0 - r - 1
            else:
                return out
            i0, j0 = i - r, j - r
            out += window(a, i0, add_lo, add_hi).T @ window(b, j0, add_lo, add_hi)
            out -= window(a, i0, rem_lo, rem_hi).T @ window(b, j0, rem_lo, rem_hi)
            return out

        for bi, (a, i) in enumerate(blocks):
            for bj in range(bi, len(blocks)):
                b, j = blocks[bj]
                blk = lagged(a, i, b, j)
                self.gram[starts[bi] : starts[bi + 1], starts[bj] : starts[bj + 1]] += blk
                if bj != bi:
                    self.gram[starts[bj] : starts[bj + 1], starts[bi] : starts[bi + 1]] += blk.T
            # the unknown rows of [A B] predict y_{t+1}: signal y at lag -1
            self.cross[starts[bi] : starts[bi + 1]] += lagged(a, i, "y", -1)
        self.n_pairs += t1 - t0 + 1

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

    def solve(self, dt: float, *, rcond: float | None = None, ridge: float = 0.0) -> KoopmanModel:
        """Solve the normal equations for ``A``, ``B`` (and ``C`` when not a selection).

        Parameters
        ----------
        dt : float
            Sample period in seconds, stored in the model.
        rcond : float, optional
            Relative cut-off on the singular values of ``[Z; U]`` below which directions are
            treated as zero (minimum-norm solution). Default: ``sqrt((n + m) * eps)``, the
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
            raise KoopmpcError(
                f"no usable snapshot pairs: the data are shorter than the observable's window "
                f"({self.observables.history_length} samples) or every pair touches a NaN "
                f"({self.n_dropped} dropped)"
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
        evals, evecs = np.linalg.eigh(gs)
        top = max(evals[-1], 0.0)
        if rcond is None:
            cutoff = q * np.finfo(float).eps * top
        else:
            if not np.isfinite(rcond) or rcond < 0:
                raise KoopmpcError(f"rcond must be a finite number >= 0, got {rcond}")
            cutoff = max(float(rcond) ** 2, q * np.finfo(float).eps) * top
        keep = evals > cutoff
        rank = int(keep.sum())
        if rank < q:
            warnings.warn(
                f"HDMD regression is rank deficient: effective rank {rank} of {q} regressors "
                f"({self.n_pairs} pairs); the minimum-norm solution is used",
                NumericalWarning,
                stacklevel=3,
            )
        inv = (evecs[:, keep] / evals[keep]) @ evecs[:, keep].T
        theta = scale[:, None] * (inv @ (scale[:, None] * self.cross))  # (q, n_unknown)
        AB = np.zeros((n, q))
        AB[self.unknown] = theta.T
        known = np.flatnonzero(self.shift >= 0)
        AB[known, self.shift[known]] = 1.0
        A, B = AB[:, :n], AB[:, n:]
        if self.fit_output:
            gz = self.gram[:n, :n]
            C = np.linalg.lstsq(gz + ridge * np.eye(n), self.cross_y, rcond=None)[0].T
        else:
            C = np.zeros((p, n))
            C[np.arange(p), self.observables.output_indices(p, m)] = 1.0
        cond = float(evals[-1] / evals[keep][0]) if rank else np.inf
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


def fit_hdmd(
    data: Dataset | Iterable[Dataset],
    observables: Observable,
    *,
    rcond: float | None = None,
    ridge: float = 0.0,
    chunk_rows: int = DEFAULT_CHUNK_ROWS,
    exploit_structure: bool = True,
    progress: bool = False,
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
    episodes = [data] if isinstance(data, Dataset) else data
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
            elif not np.isclose(d.dt, dt, rtol=1e-9, atol=0.0):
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
