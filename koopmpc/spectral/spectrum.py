"""Koopman spectrum of a lifted model: eigenvalues, modes, eigenfunctions and mode power.

The paper (section "Approximation of Koopman Operators") takes the Koopman eigenvalues
``lambda_i`` and modes ``v_i`` as the eigenvalues and eigenvectors of the HDMD matrix ``A``; the
eigenfunctions need the left eigenvectors ``w_i`` (eigenvectors of ``A^H``) normalised so that
``<v_i, w_j> = delta_ij``, and are then ``phi_i(z) = <z, w_i> = w_i^H z``. The mode power of
the paper's Fig. "eig" is the mean of ``|phi_i(z)|`` over every lifted state of the training
data.

Conventions used here, so that results are reproducible:

- eigenvalues are sorted by decreasing magnitude; a complex-conjugate pair is adjacent, the
  member with positive imaginary part first, and the pair's modes are exact conjugates;
- modes ``V`` have unit 2-norm; a real mode has its largest-magnitude entry positive; a complex
  mode is rotated so that ``Re v`` and ``Im v`` are orthogonal with ``|Re v| >= |Im v|`` (the
  best-conditioned real basis ``[Re v, Im v]`` of the pair, used by :func:`reduce`);
- left modes ``W`` satisfy ``W^H V = I``, i.e. ``W^H`` is ``V^{-1}``.

Defective or nearly defective ``A`` (repeated eigenvalues are common with delay and input-delay
observables, whose shift blocks are nilpotent) has no usable eigenbasis: the condition number
of ``V`` is then huge, ``W^H V = I`` cannot hold to working precision and eigenfunctions and
power lose their meaning. :func:`spectrum` reports this with a :class:`NumericalWarning` and
the attributes :attr:`Spectrum.condition_number` and :attr:`Spectrum.biorthogonality_error`;
:func:`koopmpc.spectral.reduce` then falls back to a Schur basis.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import scipy.linalg

from koopmpc._validation import as_array, positive_float, positive_int
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.observables import Observable

Ranking = Literal["power", "magnitude", "frequency"]

#: ``cond(V)`` above which the eigenbasis is reported as unusable (about ``1 / sqrt(eps)``).
ILL_CONDITIONED = 1e8
#: ``max |W^H V - I|`` above which left modes are reported as inaccurate.
BIORTHOGONALITY_TOL = 1e-8
DEFAULT_CHUNK_ROWS = 8192


@dataclass(frozen=True, eq=False)
class Spectrum:
    """Eigen-decomposition of a Koopman model's ``A`` (paper, "Selection of Koopman Modes").

    Attributes
    ----------
    eigenvalues : ndarray of complex, shape (n,)
        Discrete-time eigenvalues ``lambda_i`` of ``A``, sorted by decreasing magnitude,
        conjugate pairs adjacent (positive imaginary part first).
    modes : ndarray of complex, shape (n, n)
        Right eigenvectors (Koopman modes) ``v_i`` in columns, unit 2-norm. Alias :attr:`V`.
    left_modes : ndarray of complex, shape (n, n)
        Left eigenvectors ``w_i`` in columns with ``W^H V = I``. Alias :attr:`W`.
    dt : float
        Sample period of the model in seconds.
    partners : ndarray of int, shape (n,)
        ``partners[i]`` is the index of the conjugate of mode ``i`` (``i`` itself for a real
        eigenvalue).
    condition_number : float
        2-norm condition number of ``V`` (1 for a normal ``A``; ``> 1e8`` means the eigenbasis
        is unusable: ``A`` is defective or nearly so).
    biorthogonality_error : float
        ``max |W^H V - I|``, the achieved accuracy of the left modes.
    unstable_tol : float
        Modes with ``|lambda| > 1 + unstable_tol`` are listed in :attr:`unstable`.
    observables : Observable or None
        The model's lifting, used when :meth:`eigenfunctions` or :meth:`mode_power` get a
        :class:`Dataset`.
    n_power_samples : int
        Lifted states the :attr:`power` was averaged over (0 without data).
    """

    eigenvalues: np.ndarray
    modes: np.ndarray = field(repr=False)
    left_modes: np.ndarray = field(repr=False)
    dt: float
    partners: np.ndarray = field(repr=False)
    condition_number: float
    biorthogonality_error: float
    unstable_tol: float = 1e-6
    observables: Observable | None = field(default=None, repr=False)
    n_power_samples: int = 0
    _power: np.ndarray | None = field(default=None, repr=False)

    # ------------------------------------------------------------------ aliases and sizes
    @property
    def V(self) -> np.ndarray:
        """Right modes, shape ``(n, n)`` (same as :attr:`modes`)."""
        return self.modes

    @property
    def W(self) -> np.ndarray:
        """Left modes, shape ``(n, n)``, ``W^H V = I`` (same as :attr:`left_modes`)."""
        return self.left_modes

    @property
    def n_modes(self) -> int:
        """Number of modes ``n`` (the lifted dimension)."""
        return self.eigenvalues.shape[0]

    @property
    def has_power(self) -> bool:
        """Whether :attr:`power` was computed (data were given)."""
        return self._power is not None

    @property
    def power(self) -> np.ndarray:
        """Mode power ``mean_z |phi_i(z)|`` over the data's lifted states, shape ``(n,)``.

        Raises
        ------
        KoopmpcError
            If the spectrum was computed without data (pass ``data`` to :func:`spectrum`, or
            call :meth:`mode_power`).
        """
        if self._power is None:
            raise KoopmpcError(
                "this Spectrum has no mode power: it was computed without data; call "
                "spectrum(model, data) or Spectrum.mode_power(data)"
            )
        return self._power

    @property
    def is_real_mode(self) -> np.ndarray:
        """Boolean mask, shape ``(n,)``: the eigenvalue is real."""
        return self.partners == np.arange(self.n_modes)

    # ------------------------------------------------------------------ continuous time
    @property
    def magnitudes(self) -> np.ndarray:
        """``|lambda_i|``, shape ``(n,)``."""
        return np.abs(self.eigenvalues)

    @property
    def continuous_eigenvalues(self) -> np.ndarray:
        """``s_i = log(lambda_i) / dt`` in 1/s (principal branch; ``-inf`` for ``lambda = 0``)."""
        s = np.empty(self.n_modes, dtype=complex)
        with np.errstate(divide="ignore"):
            s.real = np.log(self.magnitudes) / self.dt  # built by parts: no inf * 0 = NaN
        s.imag = np.angle(self.eigenvalues) / self.dt
        return s

    @property
    def frequencies_hz(self) -> np.ndarray:
        """Oscillation frequencies ``|Im s_i| / (2 pi)`` in Hz, shape ``(n,)``.

        At most the Nyquist frequency ``1 / (2 dt)`` (negative real eigenvalues).
        """
        return np.abs(np.angle(self.eigenvalues)) / (2.0 * np.pi * self.dt)

    @property
    def damping_ratios(self) -> np.ndarray:
        """Damping ratios ``-Re s_i / |s_i|``, shape ``(n,)``.

        1 for a decaying real mode (and for ``lambda = 0``), 0 for ``lambda = 1`` or an
        undamped oscillation, negative for a growing mode.
        """
        mag = self.magnitudes
        with np.errstate(divide="ignore", invalid="ignore"):
            sigma = np.log(mag)  # Re s * dt
            omega = np.angle(self.eigenvalues)  # Im s * dt
            ratio = -sigma / np.hypot(sigma, omega)
        ratio = np.where(mag == 0.0, 1.0, ratio)
        return np.where((mag == 1.0) & (omega == 0.0), 0.0, ratio)

    @property
    def time_constants_s(self) -> np.ndarray:
        """Time constants ``-1 / Re s_i`` in seconds, shape ``(n,)``.

        Positive for decaying modes (``|lambda| < 1``), ``inf`` on the unit circle, negative
        (the e-folding time of growth) for unstable modes, 0 for ``lambda = 0``.
        """
        mag = self.magnitudes
        with np.errstate(divide="ignore"):
            sigma = np.log(mag) / self.dt  # Re s: -inf for lambda = 0, 0 on the unit circle
            return np.where(sigma == 0.0, np.inf, -1.0 / np.where(sigma == 0.0, 1.0, sigma))

    @property
    def unstable(self) -> np.ndarray:
        """Indices of modes with ``|lambda| > 1 + unstable_tol``."""
        return np.flatnonzero(self.magnitudes > 1.0 + self.unstable_tol)

    # ------------------------------------------------------------------ eigenfunctions
    def eigenfunctions(self, Z: np.ndarray | Dataset) -> np.ndarray:
        """Koopman eigenfunctions ``phi_i(z) = w_i^H z`` of lifted states.

        Parameters
        ----------
        Z : array_like, shape (K, n) or (n,), or Dataset
            Lifted states in rows, or raw measurements, which are lifted with the model's
            observables (every complete lifted state, NaN rows dropped).

        Returns
        -------
        ndarray of complex, shape (K, n) (or (n,) for one state)
            ``phi[k, i] = phi_i(z_k)``. For real ``z`` the columns of a conjugate pair are
            conjugates.
        """
        if isinstance(Z, Dataset):
            Z = self._observables_for("eigenfunctions").lifted_states(Z)
        arr = as_array(Z, "Z", ndim=(1, 2), dtype=complex if np.iscomplexobj(Z) else float)
        if arr.shape[-1] != self.n_modes:
            raise KoopmpcError(f"Z must have {self.n_modes} columns (lifted states), got shape {arr.shape}")
        return arr @ self.left_modes.conj()

    def mode_power(self, data: Dataset | np.ndarray, *, chunk_rows: int = DEFAULT_CHUNK_ROWS) -> np.ndarray:
        """Mean ``|phi_i(z)|`` over every lifted state of ``data`` (paper, Fig. "eig").

        Power depends on the trajectory (paper, section "Control with Reduced Dimension
        Model"), so it can be evaluated on other data than the spectrum's.

        Parameters
        ----------
        data : Dataset or array_like of shape (K, n)
            Measurements (lifted with the model's observables, NaN rows dropped) or lifted
            states in rows.
        chunk_rows : int
            Lifted states processed at a time; memory is ``O(chunk_rows n)``.

        Returns
        -------
        ndarray, shape (n,)
        """
        return self.with_power(data, chunk_rows=chunk_rows).power

    def with_power(self, data: Dataset | np.ndarray, *, chunk_rows: int = DEFAULT_CHUNK_ROWS) -> Spectrum:
        """A copy of this spectrum whose :attr:`power` is the :meth:`mode_power` of ``data``."""
        total, count = _power_sums(self, data, positive_int(chunk_rows, "chunk_rows"))
        return _freeze(dataclasses.replace(self, _power=total / count, n_power_samples=count))

    def ranking(self, by: Ranking = "power") -> np.ndarray:
        """Mode indices from most to least important, conjugate partners adjacent.

        Parameters
        ----------
        by : {"power", "magnitude", "frequency"}
            ``"power"``: decreasing :attr:`power` (paper; needs data). ``"magnitude"``:
            decreasing ``|lambda|`` (slowest decay first). ``"frequency"``: increasing
            :attr:`frequencies_hz`, ties (e.g. all real modes) by decreasing ``|lambda|``.

        Returns
        -------
        ndarray of int, shape (n,)
            A permutation of ``0 .. n-1``; a complex pair appears as two consecutive entries,
            positive imaginary part first.
        """
        if by == "power":
            if self._power is None:
                raise KoopmpcError(
                    "by='power' needs mode power, but the spectrum was computed without data; "
                    "pass data (the training Dataset) or choose by='magnitude' or 'frequency'"
                )
            keys: tuple[np.ndarray, ...] = (-self._power,)
        elif by == "magnitude":
            keys = (-self.magnitudes,)
        elif by == "frequency":
            keys = (-self.magnitudes, self.frequencies_hz)  # lexsort: last key is primary
        else:
            raise KoopmpcError(f"by must be 'power', 'magnitude' or 'frequency', got {by!r}")
        leaders = np.flatnonzero(self.partners >= np.arange(self.n_modes))  # real or Im > 0
        order = leaders[np.lexsort(tuple(k[leaders] for k in keys))]
        out = []
        for i in order:
            out.append(i)
            if self.partners[i] != i:
                out.append(self.partners[i])
        return np.asarray(out, dtype=int)

    # ------------------------------------------------------------------ helpers
    def _observables_for(self, what: str) -> Observable:
        if self.observables is None:
            raise KoopmpcError(
                f"{what} got a Dataset but the model has no observables to lift it; pass lifted "
                f"states (K, {self.n_modes}) instead"
            )
        return self.observables

    def __repr__(self) -> str:
        power = f", power over {self.n_power_samples} states" if self.has_power else ", no power"
        return (
            f"Spectrum(n={self.n_modes}, spectral radius={self.magnitudes.max(initial=0.0):.6g}, "
            f"unstable={self.unstable.size}, cond(V)={self.condition_number:.3g}{power})"
        )


def spectrum(
    model: Any,
    data: Dataset | np.ndarray | None = None,
    *,
    unstable_tol: float = 1e-6,
    chunk_rows: int = DEFAULT_CHUNK_ROWS,
) -> Spectrum:
    """Koopman eigenvalues, modes, left modes and (with data) mode power of a model.

    Parameters
    ----------
    model : KoopmanModel
        Anything with ``A (n, n)`` and ``dt`` (s); ``observables`` is used to lift a Dataset.
    data : Dataset or array_like of shape (K, n), optional
        Data whose lifted states define the mode power (paper: the training data). A Dataset
        must have the model's numbers of outputs and inputs.
    unstable_tol : float
        Tolerance for reporting ``|lambda| > 1 + unstable_tol`` as unstable.
    chunk_rows : int
        Lifted states processed at a time when computing power.

    Returns
    -------
    Spectrum

    Raises
    ------
    KoopmpcError
        If the model has no square ``A``, ``data`` does not fit the model, or has no complete
        lifted state.

    Warns
    -----
    NumericalWarning
        When modes are unstable (with their eigenvalues), or ``V`` is ill-conditioned
        (``cond(V) > 1e8``) or ``W^H V`` misses ``I`` by more than ``1e-8``.

    Examples
    --------
    >>> import numpy as np
    >>> from koopmpc import KoopmanModel
    >>> model = KoopmanModel(np.diag([0.5, 0.9]), np.ones((2, 1)), np.eye(2), dt=0.1)
    >>> spectrum(model).eigenvalues.real.tolist()
    [0.9, 0.5]
    """
    A = as_array(getattr(model, "A", None), "model.A", ndim=2)
    if A.shape[0] != A.shape[1] or A.shape[0] == 0:
        raise KoopmpcError(f"model.A must be a non-empty square matrix, got shape {A.shape}")
    dt = positive_float(getattr(model, "dt", None), "model.dt")
    unstable_tol = float(unstable_tol)
    if not np.isfinite(unstable_tol) or unstable_tol < 0:
        raise KoopmpcError(f"unstable_tol must be a finite number >= 0, got {unstable_tol}")
    chunk_rows = positive_int(chunk_rows, "chunk_rows")

    lam, V, W, partners = _eigen_decomposition(A)
    cond = float(np.linalg.cond(V))
    W, bi_err = _biorthogonalise(V, W, partners)
    spec = Spectrum(
        eigenvalues=lam,
        modes=V,
        left_modes=W,
        dt=dt,
        partners=partners,
        condition_number=cond,
        biorthogonality_error=bi_err,
        unstable_tol=unstable_tol,
        observables=getattr(model, "observables", None),
    )
    _report(spec)
    return _freeze(spec) if data is None else spec.with_power(data, chunk_rows=chunk_rows)


# ---------------------------------------------------------------------- decomposition
def _eigen_decomposition(A: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sorted eigenvalues, normalised right modes, raw left modes and conjugate partners."""
    lam, VL, VR = scipy.linalg.eig(A, left=True, right=True)
    lam = lam.astype(complex)
    n = lam.size
    partners = _conjugate_partners(lam)
    # Sort pairs/singles by decreasing magnitude, then increasing |angle|, stable.
    leaders = np.flatnonzero(partners >= np.arange(n))
    leaders = leaders[np.lexsort((np.abs(np.angle(lam[leaders])), -np.abs(lam[leaders])))]
    order_list: list[int] = []
    for lead in leaders:
        order_list.append(int(lead))
        if partners[lead] != lead:
            order_list.append(int(partners[lead]))
    order = np.asarray(order_list, dtype=int)
    lam, VL, VR = lam[order], VL[:, order], VR[:, order]
    new_partners = np.arange(n)
    V = np.empty((n, n), dtype=complex)
    W = np.empty((n, n), dtype=complex)
    i = 0
    while i < n:
        if partners[order[i]] == order[i]:  # real eigenvalue
            V[:, i] = _normalise_real(VR[:, i].real)
            W[:, i] = VL[:, i].real
            lam[i] = lam[i].real
            i += 1
        else:
            v = _normalise_complex(VR[:, i])
            V[:, i], V[:, i + 1] = v, v.conj()
            W[:, i], W[:, i + 1] = VL[:, i], VL[:, i].conj()
            lam[i + 1] = lam[i].conjugate()
            new_partners[i], new_partners[i + 1] = i + 1, i
            i += 2
    return lam, V, W, new_partners


def _conjugate_partners(lam: np.ndarray) -> np.ndarray:
    """Index of each eigenvalue's conjugate (LAPACK returns exact, adjacent pairs for real A)."""
    n = lam.size
    partners = np.arange(n)
    taken = np.zeros(n, dtype=bool)
    for i in range(n):
        if taken[i] or lam[i].imag == 0.0:
            continue
        j = i + 1
        if not (j < n and lam[j] == lam[i].conjugate()):
            cand = np.flatnonzero(~taken & (np.arange(n) != i) & (np.sign(lam.imag) == -np.sign(lam[i].imag)))
            j = int(cand[np.argmin(np.abs(lam[cand] - lam[i].conjugate()))])
        lead, follow = (i, j) if lam[i].imag > 0 else (j, i)
        partners[lead], partners[follow] = follow, lead
        taken[i] = taken[j] = True
    return partners


def _normalise_real(v: np.ndarray) -> np.ndarray:
    v = v / np.linalg.norm(v)
    return v if v[np.argmax(np.abs(v))] > 0 else -v


def _normalise_complex(v: np.ndarray) -> np.ndarray:
    """Unit norm and the phase that makes ``Re v`` orthogonal to ``Im v``, ``|Re v| >= |Im v|``."""
    v = v / np.linalg.norm(v)
    s = v @ v  # non-conjugated: |Re v|^2 - |Im v|^2 + 2i Re v . Im v
    if abs(s) > 0:
        v = v * np.exp(-0.5j * np.angle(s))
    k = np.argmax(np.abs(v.real))
    return v if v.real[k] >= 0 else -v


def _biorthogonalise(V: np.ndarray, W_raw: np.ndarray, partners: np.ndarray) -> tuple[np.ndarray, float]:
    """Scale left eigenvectors so that ``W^H V = I``; use ``V^{-1}`` where that fails.

    Left eigenvectors of distinct eigenvalues are orthogonal to the other right ones, so the
    scaling ``w_i <- w_i / conj(w_i^H v_i)`` suffices; for repeated eigenvalues with several
    eigenvectors they are not, and the rows of ``V^{-1}`` are taken instead when more accurate.
    """
    n = V.shape[0]
    d = np.einsum("ij,ij->j", W_raw.conj(), V)
    tiny = np.abs(d) <= np.finfo(float).eps * np.linalg.norm(W_raw, axis=0)
    W = W_raw / np.where(tiny, 1.0, d).conj()  # exactly defective: w_i^H v_i = 0, keep unscaled
    err = float(np.abs(W.conj().T @ V - np.eye(n)).max())
    if err > BIORTHOGONALITY_TOL:
        try:
            Winv = np.linalg.inv(V).conj().T
        except np.linalg.LinAlgError:
            Winv = None
        if Winv is not None and np.isfinite(Winv).all():
            # exact conjugate pairs for the partners, as for W
            lead = np.flatnonzero(partners > np.arange(n))
            Winv[:, partners[lead]] = Winv[:, lead].conj()
            err_inv = float(np.abs(Winv.conj().T @ V - np.eye(n)).max())
            if err_inv < err:
                W, err = Winv, err_inv
    return W, err


def _report(spec: Spectrum) -> None:
    unstable = spec.unstable
    if unstable.size:
        shown = ", ".join(f"{z:.6g}" for z in spec.eigenvalues[unstable][:6])
        more = ", ..." if unstable.size > 6 else ""
        warnings.warn(
            f"{unstable.size} unstable mode(s) with |lambda| > 1 + {spec.unstable_tol:g}: {shown}{more} "
            f"(spectral radius {spec.magnitudes.max():.6g})",
            NumericalWarning,
            stacklevel=3,
        )
    if spec.condition_number > ILL_CONDITIONED or spec.biorthogonality_error > BIORTHOGONALITY_TOL:
        warnings.warn(
            f"the eigenvector matrix V is ill-conditioned (cond(V) = {spec.condition_number:.3g}, "
            f"max |W^H V - I| = {spec.biorthogonality_error:.3g}): A is defective or nearly so "
            f"(repeated eigenvalues, e.g. from delay shift blocks); eigenfunctions and mode power "
            f"are unreliable, and reduce() uses a Schur basis where the modal one fails",
            NumericalWarning,
            stacklevel=3,
        )


def _freeze(spec: Spectrum) -> Spectrum:
    for name in ("eigenvalues", "modes", "left_modes", "partners", "_power"):
        arr = getattr(spec, name)
        if arr is not None:
            arr.setflags(write=False)
    return spec


# ---------------------------------------------------------------------- power
def _power_sums(spec: Spectrum, data: Dataset | np.ndarray, chunk_rows: int) -> tuple[np.ndarray, int]:
    """Sum of ``|phi_i(z)|`` over the lifted states of ``data`` and their number.

    For real ``z`` the eigenfunctions of a conjugate pair are conjugates, so one real product
    ``Z @ [w_real | Re w_pair | Im w_pair]`` (half the work of the complex ``Z @ conj(W)``)
    gives every ``|phi_i|``.
    """
    n = spec.n_modes
    real = np.flatnonzero(spec.is_real_mode)
    lead = np.flatnonzero(spec.partners > np.arange(n))
    W = spec.left_modes
    # phi = w^H z = (Re w)^T z - i (Im w)^T z for real z
    M = np.hstack([W[:, real].real, W[:, lead].real, W[:, lead].imag])
    total = np.zeros(n)
    count = 0
    for Z in _lifted_chunks(spec, data, chunk_rows):
        if Z.shape[1] != n:
            raise KoopmpcError(f"lifted states must have {n} columns, got shape {Z.shape}")
        F = Z @ M
        total[real] += np.abs(F[:, : real.size]).sum(axis=0)
        re, im = F[:, real.size : real.size + lead.size], F[:, real.size + lead.size :]
        pair = np.hypot(re, im).sum(axis=0)
        total[lead] += pair
        total[spec.partners[lead]] += pair
        count += Z.shape[0]
    if count == 0:
        raise KoopmpcError("data has no complete lifted state (shorter than the observable's window or all NaN)")
    return total, count


def _lifted_chunks(spec: Spectrum, data: Dataset | np.ndarray, chunk_rows: int) -> Iterator[np.ndarray]:
    """Finite lifted states of ``data`` in chunks of at most ``chunk_rows`` rows."""
    if not isinstance(data, Dataset):
        Z = as_array(data, "data", ndim=2)
        for a in range(0, Z.shape[0], chunk_rows):
            yield Z[a : a + chunk_rows]
        return
    obs = spec._observables_for("mode power")
    n_features = obs.n_features(data.n_outputs, data.n_inputs)
    if n_features != spec.n_modes:
        raise KoopmpcError(
            f"data with {data.n_outputs} outputs and {data.n_inputs} inputs lift to {n_features} "
            f"features with {obs!r}, but the model has {spec.n_modes} modes"
        )
    off = obs.history_length - 1
    for y, u in data.iter_arrays():
        for a in range(off, y.shape[0], chunk_rows):
            b = min(a + chunk_rows, y.shape[0])
            Z = obs.lift_episode(y[a - off : b], u[a - off : b])  # rows t = a .. b-1
            yield Z[np.isfinite(Z).all(axis=1)]
