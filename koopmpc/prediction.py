"""Open-loop multi-step prediction error: what an MPC over a horizon of ``H`` samples relies on.

The paper scores its models one step ahead (:mod:`koopmpc.metrics`); an MPC with a 1 s horizon
(30 samples) uses the model's prediction 1 to 30 steps ahead from the current lifted state
under a planned input sequence. :func:`prediction_errors` measures exactly that on recorded
data: from every (or every ``stride``-th) start ``t0`` of every episode the state ``z_t0`` is
lifted from the measured history, propagated with the *recorded* inputs ``u_t0 ..
u_t0+h-1`` only, and ``C z`` is compared with the measured ``y_t0+h`` for each horizon ``h``.

All starts are propagated at once, by one of three equivalent evaluations:

* *ARX recursion* for a :class:`~koopmpc.observables.Delays` model fitted with its shift
  structure: its first ``p`` rows of ``[A B]`` applied to a sliding window of a buffer that holds
  the measured history and the predictions so far, ``O(S H p ((d + 1) p + (d_u + 1) m))`` for
  ``S`` starts, nothing lifted or gathered;
* otherwise, whichever costs fewer operations: *shift propagation* (rows of ``[A B]`` that copy
  one entry are gathers, only the others are a product, ``O(S H n_unknown (n + m))``) or
  *Markov parameters* (``y_t0+h = C A^h z_t0 + sum_j C A^(h-1-j) B u_t0+j`` with ``C A^k``
  computed once, ``O(H p n^2 + S H n p)``, which wins for a dense ``A`` when ``S > p``).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from koopmpc._validation import as_array, positive_int
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.observables import Delays

if TYPE_CHECKING:  # pragma: no cover
    from koopmpc.model import KoopmanModel

#: starts lifted and propagated together (bounds memory at ``O(START_BLOCK (n + H p))``)
START_BLOCK = 4096


@dataclass(frozen=True)
class PredictionErrors:
    """Open-loop prediction errors of a model on a dataset, per horizon.

    Attributes
    ----------
    horizons : ndarray of int, shape (H,)
        Prediction horizons in samples.
    dt : float
        Sample period in seconds.
    rmse : ndarray, shape (H,)
        RMS over starts, episodes and outputs of ``y_pred - y`` (output units, e.g. mm).
    nrmse : ndarray, shape (H,)
        The same with each output divided by its range (dimensionless; 0.01 = 1 % of the range).
    episode_rmse, episode_nrmse : ndarray, shape (E, H)
        Per episode (NaN for an episode with no usable start, see ``n_starts``).
    output_rmse : ndarray, shape (H, p)
        Per output coordinate, over all episodes (output units).
    n_starts : ndarray of int, shape (E,)
        Starts evaluated per episode (a start needs a complete NaN-free history window and
        ``max(horizons)`` recorded samples after it).
    output_range : ndarray, shape (p,)
        The range (max - min) used for normalisation; outputs of zero range are left out of
        ``nrmse``.
    squared_error_sum, n_terms : ndarray, shape (H, p)
        Sums of squared errors and numbers of finite terms behind ``rmse`` (for pooling
        several evaluations with :meth:`pooled`).
    """

    horizons: np.ndarray
    dt: float
    rmse: np.ndarray
    nrmse: np.ndarray
    episode_rmse: np.ndarray
    episode_nrmse: np.ndarray
    output_rmse: np.ndarray
    n_starts: np.ndarray
    output_range: np.ndarray
    squared_error_sum: np.ndarray
    n_terms: np.ndarray

    @property
    def horizons_s(self) -> np.ndarray:
        """Horizons in seconds, shape ``(H,)``."""
        return self.horizons * self.dt

    def at(self, horizon: int) -> dict[str, float]:
        """``{"rmse": ..., "nrmse": ...}`` at one of the evaluated horizons (samples)."""
        hit = np.flatnonzero(self.horizons == int(horizon))
        if hit.size == 0:
            raise KoopmpcError(f"horizon must be one of {self.horizons.tolist()}, got {horizon!r}")
        return {"rmse": float(self.rmse[hit[0]]), "nrmse": float(self.nrmse[hit[0]])}

    def score(self) -> float:
        """``sqrt(mean_h nrmse_h^2)``: the normalised error over all evaluated horizons in one number."""
        return float(np.sqrt(np.mean(self.nrmse**2)))

    def as_dict(self) -> dict[str, Any]:
        """Plain lists and numbers (for JSON)."""
        return {
            "horizons": self.horizons.tolist(),
            "horizons_s": self.horizons_s.tolist(),
            "rmse": self.rmse.tolist(),
            "nrmse": self.nrmse.tolist(),
            "episode_rmse": self.episode_rmse.tolist(),
            "episode_nrmse": self.episode_nrmse.tolist(),
            "n_starts": self.n_starts.tolist(),
        }

    @classmethod
    def pooled(cls, parts: Sequence[PredictionErrors]) -> PredictionErrors:
        """Combine evaluations on disjoint data (same horizons and ``output_range``) as if on their union.

        The episodes of the result are those of ``parts``, in order.
        """
        if not parts:
            raise KoopmpcError("parts must hold at least one PredictionErrors, got none")
        first = parts[0]
        for i, q in enumerate(parts[1:], 1):
            if not np.array_equal(q.horizons, first.horizons) or not np.array_equal(q.output_range, first.output_range):
                raise KoopmpcError(f"parts[{i}] has other horizons or another output_range than parts[0]")
        return _summarise(
            first.horizons, first.dt, cast(np.ndarray, sum(q.squared_error_sum for q in parts)),
            cast(np.ndarray, sum(q.n_terms for q in parts)),
            np.concatenate([q.episode_rmse for q in parts]), np.concatenate([q.episode_nrmse for q in parts]),
            np.concatenate([q.n_starts for q in parts]), first.output_range,
        )


def check_horizons(horizons: int | Sequence[int] | np.ndarray, name: str = "horizons") -> np.ndarray:
    """``1..H`` for an int ``H``, else the sorted distinct positive ints given; shape ``(H,)``."""
    if isinstance(horizons, (int, np.integer)) and not isinstance(horizons, bool):
        return np.arange(1, positive_int(horizons, name) + 1)
    try:
        values = [positive_int(h, f"{name}[{i}]") for i, h in enumerate(horizons)]  # type: ignore[arg-type]
    except TypeError as exc:
        raise KoopmpcError(f"{name} must be a positive int or a sequence of them, got {horizons!r}") from exc
    if not values:
        raise KoopmpcError(f"{name} must hold at least one horizon, got none")
    return np.array(sorted(set(values)), dtype=int)


def range_of_outputs(data: Dataset) -> np.ndarray:
    """Per-output ``max - min`` over every episode of ``data``, ignoring NaN; shape ``(p,)``."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns give NaN, handled below
        lo = np.nanmin(np.vstack([np.nanmin(y, axis=0) for y, _ in data.iter_arrays()]), axis=0)
        hi = np.nanmax(np.vstack([np.nanmax(y, axis=0) for y, _ in data.iter_arrays()]), axis=0)
    return np.nan_to_num(hi - lo, nan=0.0)


def prediction_errors(
    model: KoopmanModel,
    data: Dataset,
    horizons: int | Sequence[int] | np.ndarray = 30,
    *,
    stride: int = 1,
    output_range: np.ndarray | None = None,
) -> PredictionErrors:
    """Open-loop prediction error of ``model`` on ``data`` for each horizon, from many starts.

    Parameters
    ----------
    model : KoopmanModel
        A model with observables (to lift the measured history at each start).
    data : Dataset
        Recordings with the model's outputs and inputs; no prediction crosses an episode end.
    horizons : int or sequence of int
        Horizons in samples: ``H`` means ``1..H``; a sequence gives the ones to report
        (default 30, the MPC's 1 s at 30 Hz).
    stride : int
        Use every ``stride``-th start (1 = every sample with a complete history).
    output_range : array_like, shape (p,), optional
        Ranges for the normalised error; default the range of each output over ``data``.
        Pass a fixed one to compare evaluations on different data.

    Returns
    -------
    PredictionErrors

    Raises
    ------
    KoopmpcError
        For a model without observables, data of other shapes, bad horizons or stride, or no
        episode long enough for one start.

    Warns
    -----
    NumericalWarning
        When predictions overflow (an unstable model over a long horizon: the error is inf)
        or an output of zero range is left out of the normalised error.
    """
    # duck-typed (this module sits below koopmpc.model, which delegates to it)
    if not all(hasattr(model, name) for name in ("A", "B", "C", "observables", "lift")):
        raise KoopmpcError(f"model must be a KoopmanModel, got {type(model).__name__}")
    if model.observables is None:
        raise KoopmpcError("model has no observables; cannot lift the measured history at each start")
    if not isinstance(data, Dataset):
        raise KoopmpcError(f"data must be a koopmpc.Dataset, got {type(data).__name__}")
    if data.n_outputs != model.n_outputs or data.n_inputs != model.n_inputs:
        raise KoopmpcError(
            f"data has {data.n_outputs} outputs and {data.n_inputs} inputs; the model has "
            f"{model.n_outputs} and {model.n_inputs}"
        )
    hs = check_horizons(horizons)
    stride = positive_int(stride, "stride")
    p = model.n_outputs
    if output_range is None:
        rng = range_of_outputs(data)
    else:
        rng = as_array(output_range, "output_range", ndim=1)
        if rng.shape != (p,) or (rng < 0).any():
            raise KoopmpcError(f"output_range must have shape ({p},) with entries >= 0, got {rng.shape}")
    if (rng == 0).any():
        warnings.warn(
            f"{int((rng == 0).sum())} output(s) have zero range and are left out of the normalised error",
            NumericalWarning,
            stacklevel=2,
        )
    obs = model.observables
    H = int(hs[-1])
    episodes = list(data.iter_arrays())
    all_starts = [np.arange(obs.offset, y.shape[0] - H, stride) for y, _ in episodes]
    lift, propagate = _propagator(model, hs, sum(t.size for t in all_starts))
    n_ep = len(episodes)
    se = np.zeros((n_ep, hs.size, p))
    cnt = np.zeros((n_ep, hs.size, p))
    n_starts = np.zeros(n_ep, dtype=int)
    diverged = False
    for e, ((y, u), starts) in enumerate(zip(episodes, all_starts)):
        for block in range(0, starts.size, START_BLOCK):
            t0 = starts[block : block + START_BLOCK]
            Z0 = lift(y, u, t0)
            ok = np.isfinite(Z0).all(axis=1)
            t0, Z0 = t0[ok], Z0[ok]
            if t0.size == 0:
                continue
            U = u[t0[:, None] + np.arange(H)[None, :]]  # (S, H, m)
            target = y[t0[:, None] + hs[None, :]]  # (S, len(hs), p), NaN = lost reading
            finite_target = np.isfinite(target)
            with np.errstate(over="ignore", invalid="ignore"):
                err = propagate(Z0, U) - target
                bad_pred = ~np.isfinite(err) & finite_target
                if bad_pred.any():
                    diverged = True
                    err = np.where(bad_pred, np.inf, err)
                err = np.where(finite_target, err, 0.0)
                se[e] += np.einsum("shp,shp->hp", err, err)
            cnt[e] += finite_target.sum(axis=0)
            n_starts[e] += t0.size
    if n_starts.sum() == 0:
        raise KoopmpcError(
            f"data has no start with a complete history ({obs.history_length} samples) and {H} samples "
            f"after it; episodes hold {[yy.shape[0] for yy, _ in episodes]} samples"
        )
    if diverged:
        warnings.warn(
            f"predictions of {model!r} overflowed within {H} steps (unstable model): its error is inf",
            NumericalWarning,
            stacklevel=2,
        )
    keep = rng > 0
    norm = np.where(keep, 1.0 / np.where(keep, rng, 1.0) ** 2, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        ep_rmse = np.sqrt(se.sum(axis=2) / cnt.sum(axis=2))
        ep_nrmse = np.sqrt(np.einsum("ehp,p->eh", se, norm) / cnt[:, :, keep].sum(axis=2))
    return _summarise(hs, model.dt, se.sum(axis=0), cnt.sum(axis=0), ep_rmse, ep_nrmse, n_starts, rng)


def _summarise(
    hs: np.ndarray,
    dt: float,
    se: np.ndarray,
    cnt: np.ndarray,
    ep_rmse: np.ndarray,
    ep_nrmse: np.ndarray,
    n_starts: np.ndarray,
    rng: np.ndarray,
) -> PredictionErrors:
    """Root means from the sums ``se`` and counts ``cnt`` of squared errors, shape ``(H, p)``."""
    keep = rng > 0
    norm = np.where(keep, 1.0 / np.where(keep, rng, 1.0) ** 2, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        rmse = np.sqrt(se.sum(axis=1) / cnt.sum(axis=1))
        nrmse = np.sqrt((se * norm).sum(axis=1) / cnt[:, keep].sum(axis=1))
        output_rmse = np.sqrt(se / cnt)
    return PredictionErrors(
        horizons=hs, dt=float(dt), rmse=rmse, nrmse=nrmse, episode_rmse=ep_rmse, episode_nrmse=ep_nrmse,
        output_rmse=output_rmse, n_starts=n_starts, output_range=rng, squared_error_sum=se, n_terms=cnt,
    )


def _lift_starts(obs: Any, y: np.ndarray, u: np.ndarray, t0: np.ndarray) -> np.ndarray:
    """Lifted states at the sample indices ``t0`` (ascending) of one episode, shape ``(S, n)``."""
    off = obs.offset
    a, b = int(t0[0]), int(t0[-1]) + 1
    Z = obs.lift_episode(y[a - off : b], u[a - off : b])  # rows t = a .. b-1
    return Z[t0 - a]


def _propagator(model: KoopmanModel, hs: np.ndarray, n_starts: int) -> tuple[Any, Any]:
    """``(lift, run)``: ``lift(y, u, t0) -> X0 (S, k)`` the start states of one episode (NaN rows are
    dropped by the caller) and ``run(X0, U (S, H, m)) -> Y (S, len(hs), p)``, the cheapest
    evaluation for ``n_starts`` starts."""
    delays = _delay_recursion(model, hs)
    if delays is not None:
        return delays
    obs = model.observables

    def lift(y: np.ndarray, u: np.ndarray, t0: np.ndarray) -> np.ndarray:
        return _lift_starts(obs, y, u, t0)

    A, B, C = model.A, model.B, model.C
    n, m = B.shape
    p = C.shape[0]
    H = int(hs[-1])
    AB = np.hstack([A, B])
    nnz = (AB != 0).sum(axis=1)
    copy_rows = (nnz == 1) & (AB.max(axis=1) == 1.0) & (AB.min(axis=1) == 0.0)
    src = np.argmax(AB[copy_rows] != 0, axis=1)
    unknown = np.flatnonzero(~copy_rows)
    theta_T = AB[unknown].T  # (n + m, n_unknown)
    # operations besides the S |hs| n p of reading the outputs, which both evaluations share
    cost_shift = n_starts * H * unknown.size * (n + m)
    cost_markov = H * p * n * n + n_starts * int(hs.sum()) * m * p

    def by_shift(Z0: np.ndarray, U: np.ndarray) -> np.ndarray:
        S = Z0.shape[0]
        out = np.empty((S, hs.size, p))
        phi = np.empty((S, n + m))
        phi[:, :n] = Z0
        z = np.empty((S, n))
        k = 0
        for j in range(H):
            phi[:, n:] = U[:, j]
            z[:, copy_rows] = phi[:, src]
            z[:, unknown] = phi @ theta_T
            phi[:, :n] = z
            if hs[k] == j + 1:
                out[:, k] = z @ C.T
                k += 1
        return out

    if cost_shift <= cost_markov:
        return lift, by_shift

    # Markov parameters C A^k (k = 0..H) and C A^k B
    CA = np.empty((H + 1, p, n))
    CA[0] = C
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(1, H + 1):
            CA[k] = CA[k - 1] @ A
        G = CA[:H] @ B  # (H, p, m): G[k] = C A^k B

    def by_markov(Z0: np.ndarray, U: np.ndarray) -> np.ndarray:
        S = Z0.shape[0]
        out = np.empty((S, hs.size, p))
        for k, h in enumerate(hs):
            # sum_{j<h} G[h-1-j] u_j: inputs flattened against the reversed Markov parameters
            Gr = G[:h][::-1].transpose(0, 2, 1).reshape(h * m, p)
            out[:, k] = Z0 @ CA[h].T + U[:, :h].reshape(S, h * m) @ Gr
        return out

    return lift, by_markov


def _delay_recursion(model: KoopmanModel, hs: np.ndarray) -> tuple[Any, Any] | None:
    """The output recursion of a ``Delays`` model fitted with its shift structure, or None.

    Such a model is the ARX predictor ``y_{t+1} = sum_k Theta_k y_{t-k} + sum_k Theta^u_k u_{t-k}``
    (its first ``p`` rows of ``[A B]``; the other rows copy). Predictions are appended to a
    buffer of the measured history, each step one product of a contiguous window of it: no
    lifted state is formed and nothing is gathered.
    """
    obs = model.observables
    if type(obs) is not Delays:
        return None
    p, m, n = model.n_outputs, model.n_inputs, model.n_lift
    d, du = obs.n_delays, obs.input_delays
    shift = obs.shift_structure(p, m)
    AB = np.hstack([model.A, model.B])
    known = np.flatnonzero(shift >= 0)
    copies = np.zeros((known.size, n + m))
    copies[np.arange(known.size), shift[known]] = 1.0
    selection = np.zeros((p, n))
    selection[np.arange(p), np.arange(p)] = 1.0
    if not (np.array_equal(AB[known], copies) and np.array_equal(model.C, selection)):
        return None  # e.g. fitted with exploit_structure=False: use the generic evaluation
    theta = AB[:p]
    base = (d + 1) * p
    # window columns in time order (oldest first): y lags d..0, u lags du..0
    W_y = np.vstack([theta[:, k * p : (k + 1) * p].T for k in range(d, -1, -1)])
    u_lag = [theta[:, base + (k - 1) * m : base + k * m] for k in range(1, du + 1)]
    W_u = np.vstack([blk.T for blk in u_lag[::-1]] + [theta[:, n : n + m].T])
    H = int(hs[-1])

    def lift(y: np.ndarray, u: np.ndarray, t0: np.ndarray) -> np.ndarray:
        S = t0.size
        Yh = y[t0[:, None] + np.arange(-d, 1)[None, :]].reshape(S, base)
        Uh = u[t0[:, None] + np.arange(-du, 0)[None, :]].reshape(S, du * m)
        return np.hstack([Yh, Uh])

    def run(X0: np.ndarray, U: np.ndarray) -> np.ndarray:
        S = X0.shape[0]
        Yb = np.empty((S, d + 1 + H, p))
        Yb[:, : d + 1] = X0[:, :base].reshape(S, d + 1, p)
        Ub = np.empty((S, du + H, m))
        Ub[:, :du] = X0[:, base:].reshape(S, du, m)
        Ub[:, du:] = U
        windows = np.lib.stride_tricks.sliding_window_view(Ub, du + 1, axis=1)  # (S, H, m, du + 1)
        inputs = windows.transpose(0, 1, 3, 2).reshape(S, H, (du + 1) * m) @ W_u  # (S, H, p)
        for j in range(H):
            Yb[:, d + 1 + j] = Yb[:, j : j + d + 1].reshape(S, base) @ W_y + inputs[:, j]
        return Yb[:, d + hs]

    return lift, run


__all__ = ["PredictionErrors", "check_horizons", "prediction_errors", "range_of_outputs"]
