"""Conversion of results to plain JSON types (numpy scalars and arrays, NaN/inf -> null)."""

from __future__ import annotations

from typing import Any

import numpy as np


def to_jsonable(x: Any) -> Any:
    """``x`` with dicts, lists, tuples and numpy values turned into JSON-serialisable types."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_jsonable(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    return x
