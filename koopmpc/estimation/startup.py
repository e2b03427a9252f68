"""Starting a filter from a measured history: lost markers filled, a start from rest.

A delay model's lifted state is the lift of the last ``h`` measurements (and inputs), so a
filter starts from :meth:`~koopmpc.estimation.LiftedKalmanFilter.initialize_from_history`. The
history may hold lost markers (NaN): :func:`fill_missing_history` fills each channel from its
neighbouring finite values, and :func:`start_history` gives a channel lost during the whole
history the plant's rest output, when known, or else the model's steady-state output
``C (I - A)^-1 B u`` for the input held (paper eq. liftedSystem at rest).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from koopmpc._validation import as_array, check_shape
from koopmpc.errors import KoopmpcError, NumericalWarning

__all__ = ["checked_histories", "fill_missing_history", "start_history", "steady_state"]


def fill_missing_history(y_history: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray:
    """Replace NaN in a measurement history, channel by channel.

    Each NaN takes the last finite value before it in its column; NaN before a column's first
    finite value take that first value; a column without any finite value takes
    ``fallback[j]``.

    Parameters
    ----------
    y_history : ndarray, shape (h, p)
        Rows oldest first.
    fallback : ndarray, shape (p,), optional
        Values for columns that are entirely NaN (required only if there are such columns).

    Returns
    -------
    ndarray, shape (h, p)
        A finite copy.
    """
    y = np.array(y_history, dtype=float)
    finite = np.isfinite(y)
    if finite.all():
        return y
    h = y.shape[0]
    rows = np.where(finite, np.arange(h)[:, None], -1)
    last = np.maximum.accumulate(rows, axis=0)  # row of the last finite value at or before t
    first = np.argmax(finite, axis=0)  # row of the first finite value (0 if none)
    last = np.where(last < 0, first[None, :], last)
    cols = np.broadcast_to(np.arange(y.shape[1]), y.shape)
    out = y[last, cols]
    empty = ~finite.any(axis=0)
    if empty.any():
        if fallback is None:
            raise KoopmpcError(
                f"y_history columns {np.flatnonzero(empty).tolist()} have no finite value and no fallback was given"
            )
        out[:, empty] = np.asarray(fallback, dtype=float)[empty]
    return out


def checked_histories(y_history: Any, u_history: Any, p: int, m: int) -> tuple[np.ndarray, np.ndarray | None]:
    """``y_history`` as ``(h, p)`` (NaN allowed) and ``u_history`` as ``(k, m)`` or None, checked (1-D: one row)."""
    y = as_array(y_history, "y_history", ndim=(1, 2), allow_nan=True)
    if y.ndim == 1:
        y = y[None, :]
    check_shape(y, (None, p), "y_history")
    u = None
    if u_history is not None:
        u = as_array(u_history, "u_history", ndim=(1, 2))
        if u.ndim == 1:
            u = u[None, :]
        check_shape(u, (None, m), "u_history")
    return y, u


def start_history(
    y_history: np.ndarray,
    u_history: np.ndarray | None,
    model: tuple[np.ndarray, np.ndarray, np.ndarray],
    *,
    fallback_output: np.ndarray | None,
    warn: bool,
    stacklevel: int = 2,
) -> np.ndarray:
    """The measured history ``y_history (h, p)`` made finite for the lift.

    Parameters
    ----------
    y_history : ndarray, shape (h, p)
        Checked measurements, oldest first; NaN are lost markers.
    u_history : ndarray of shape (k, m), or None
        Checked model inputs before the current sample (its last row is the input held).
    model : (A, B, C)
        The lifted model's matrices, shapes ``(n, n)``, ``(n, m)``, ``(p, n)``.
    fallback_output : ndarray of shape (p,), or None
        Values for channels without any finite value (the rest output); NaN entries, or all
        channels without it, take the steady-state output ``C (I - A)^-1 B u`` for the last
        input (zero input without ``u_history``).
    warn : bool
        Warn (:class:`NumericalWarning`) when a channel takes the steady-state output.
    stacklevel : int
        Of the warning, counted from the caller of this function.

    Returns
    -------
    ndarray, shape (h, p)
        The history filled by :func:`fill_missing_history`.
    """
    A, B, C = model
    empty = ~np.isfinite(y_history).any(axis=0)
    fallback = None
    if empty.any():
        fallback = fallback_output
        unknown = empty & (~np.isfinite(fallback) if fallback is not None else True)
        if unknown.any():
            u_last = u_history[-1] if u_history is not None and u_history.shape[0] else np.zeros(B.shape[1])
            steady = C @ steady_state(A, B, u_last)
            fallback = steady if fallback is None else np.where(np.isfinite(fallback), fallback, steady)
            if warn:
                warnings.warn(
                    f"y_history channels {np.flatnonzero(unknown).tolist()} have no finite value; "
                    "using the model's steady-state output for them",
                    NumericalWarning,
                    stacklevel=stacklevel + 1,
                )
    return fill_missing_history(y_history, fallback)


def rest_output(value: object, p: int, name: str) -> np.ndarray:
    """A rest output (or fallback output) of shape ``(p,)``, NaN allowed (unknown entries)."""
    r = as_array(value, name, ndim=1, allow_nan=True)
    check_shape(r, (p,), name)
    return r


def steady_state(A: np.ndarray, B: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Lifted steady state ``(I - A)^-1 B u`` (least squares if ``I - A`` is singular), shape ``(n,)``."""
    z, *_ = np.linalg.lstsq(np.eye(A.shape[0]) - A, B @ u, rcond=None)
    return z
