"""Small argument checks shared by every stage; each names the argument it checks."""

from __future__ import annotations

from typing import Any

import numpy as np

from koopmpc.errors import KoopmpcError


def as_array(
    value: Any,
    name: str,
    *,
    ndim: int | tuple[int, ...] | None = None,
    allow_nan: bool = False,
    dtype: type = float,
) -> np.ndarray:
    """Convert ``value`` to a float array and check its rank and finiteness.

    Parameters
    ----------
    value : array_like
        The user's argument.
    name : str
        The argument's name, used in error messages.
    ndim : int or tuple of int, optional
        Accepted numbers of dimensions.
    allow_nan : bool
        Whether NaN entries are allowed (infinities never are).

    Returns
    -------
    numpy.ndarray
        A new float array (never a view of the caller's data).
    """
    try:
        complex_in = dtype is float and np.iscomplexobj(value)
        arr: np.ndarray | None = None if complex_in else np.array(value, dtype=dtype, copy=True)
    except (TypeError, ValueError) as exc:
        raise KoopmpcError(f"{name} must be numeric array-like, got {type(value).__name__}") from exc
    if arr is None:
        raise KoopmpcError(f"{name} must be real, got complex values (the imaginary part would be lost)")
    if ndim is not None:
        allowed = (ndim,) if isinstance(ndim, int) else tuple(ndim)
        if arr.ndim not in allowed:
            raise KoopmpcError(
                f"{name} must have {' or '.join(map(str, allowed))} dimension(s), "
                f"got shape {arr.shape}"
            )
    if np.iscomplexobj(arr):
        return arr
    if np.isinf(arr).any():
        raise KoopmpcError(f"{name} contains infinite values")
    if not allow_nan and np.isnan(arr).any():
        raise KoopmpcError(f"{name} contains NaN values")
    return arr


def check_shape(arr: np.ndarray, shape: tuple[int | None, ...], name: str) -> None:
    """Raise unless ``arr.shape`` matches ``shape`` (``None`` matches any length)."""
    ok = arr.ndim == len(shape) and all(s is None or s == a for s, a in zip(shape, arr.shape))
    if not ok:
        want = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"
        raise KoopmpcError(f"{name} must have shape {want}, got {arr.shape}")


def positive_int(value: Any, name: str, *, minimum: int = 1) -> int:
    """Return ``value`` as an int, checking that it is an integer >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise KoopmpcError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise KoopmpcError(f"{name} must be an integer >= {minimum}, got {value}")
    return int(value)


def positive_float(value: Any, name: str) -> float:
    """Return ``value`` as a finite float > 0."""
    try:
        out = float(value)
    except (TypeError, ValueError) as exc:
        raise KoopmpcError(f"{name} must be a positive number, got {value!r}") from exc
    if not np.isfinite(out) or out <= 0:
        raise KoopmpcError(f"{name} must be a finite number > 0, got {value!r}")
    return out


def weight_matrix(value: Any, size: int, name: str, *, definite: bool = False) -> np.ndarray:
    """Expand a scalar, vector (diagonal) or matrix weight to a symmetric ``(size, size)`` matrix.

    Parameters
    ----------
    value : float, array_like of shape (size,) or (size, size)
        The weight.
    size : int
        Dimension of the weighted vector.
    name : str
        Argument name for messages.
    definite : bool
        Require positive definiteness instead of semi-definiteness.

    Returns
    -------
    numpy.ndarray of shape (size, size)
    """
    arr = as_array(value, name, ndim=(0, 1, 2))
    if arr.ndim == 0:
        mat = float(arr) * np.eye(size)
    elif arr.ndim == 1:
        if arr.shape != (size,):
            raise KoopmpcError(f"{name} as a vector must have length {size}, got {arr.shape}")
        mat = np.diag(arr)
    else:
        if arr.shape != (size, size):
            raise KoopmpcError(f"{name} as a matrix must have shape ({size}, {size}), got {arr.shape}")
        if not np.allclose(arr, arr.T, rtol=1e-10, atol=1e-12 * max(1.0, np.abs(arr).max())):
            raise KoopmpcError(f"{name} must be symmetric")
        mat = 0.5 * (arr + arr.T)
    eigmin = np.linalg.eigvalsh(mat).min() if size else 0.0
    scale = max(1.0, np.abs(mat).max()) if size else 1.0
    if definite and eigmin <= 1e-12 * scale:
        raise KoopmpcError(f"{name} must be positive definite (smallest eigenvalue {eigmin:.3g})")
    if eigmin < -1e-10 * scale:
        raise KoopmpcError(f"{name} must be positive semi-definite (smallest eigenvalue {eigmin:.3g})")
    return mat


def model_matrices(model: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(A, B, C)`` of any object with those attributes, checked: shapes ``(n, n)``, ``(n, m)``, ``(p, n)``, finite.

    Controllers and filters accept a :class:`koopmpc.KoopmanModel` or any stand-in with the
    three matrices; this is the one place that checks them.
    """
    try:
        A, B, C = model.A, model.B, model.C
    except AttributeError as exc:
        raise KoopmpcError(
            f"model must have A, B and C matrices (a KoopmanModel), got {type(model).__name__}"
        ) from exc
    A = as_array(A, "model.A", ndim=2)
    n = A.shape[0]
    check_shape(A, (n, n), "model.A")
    B = as_array(B, "model.B", ndim=2)
    check_shape(B, (n, None), "model.B")
    C = as_array(C, "model.C", ndim=2)
    check_shape(C, (None, n), "model.C")
    return A, B, C
