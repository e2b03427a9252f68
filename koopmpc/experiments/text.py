"""Numbers in the studies' report text (markdown tables and sentences)."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["format_number"]


def format_number(x: Any, digits: int = 3, *, fixed: bool = False) -> str:
    """``x`` with ``digits`` significant digits (``fixed``: digits after the point); ``"n/a"`` if missing.

    Parameters
    ----------
    x : float or None
        The number; None, NaN and infinities are written ``"n/a"``.
    digits : int
        Significant digits (``"g"`` format), or digits after the point with ``fixed``.
    fixed : bool
        Fixed-point (``"f"``) instead of significant digits.

    Examples
    --------
    >>> format_number(0.123456), format_number(12.345, 1, fixed=True), format_number(float("nan"))
    ('0.123', '12.3', 'n/a')
    """
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "n/a"
    return f"{x:.{digits}f}" if fixed else f"{x:.{digits}g}"
