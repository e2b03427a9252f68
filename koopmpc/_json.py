"""Conversion of results to plain JSON types (numpy scalars and arrays, NaN/inf -> null), bounded reading."""

from __future__ import annotations

import json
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


#: Deepest nesting of lists/objects that :func:`loads_bounded` accepts.
MAX_JSON_DEPTH = 64


def loads_bounded(text: str, *, max_depth: int = MAX_JSON_DEPTH, allow_nan: bool = True) -> Any:
    """``json.loads(text)`` that refuses nesting deeper than ``max_depth`` (and, optionally, NaN/Infinity).

    Raises
    ------
    ValueError
        On malformed JSON, a constant such as ``NaN`` when ``allow_nan`` is False, or too deep nesting (checked before
        parsing, so a hostile string cannot exhaust the recursion limit).
    """
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:  # brackets outside strings give the nesting depth
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
            if deepest > max_depth:
                raise ValueError(f"JSON nested deeper than {max_depth} levels")
        elif ch in "]}":
            depth -= 1

    def refuse(name: str) -> Any:
        raise ValueError(f"JSON constant {name} is not allowed")

    try:
        return json.loads(text) if allow_nan else json.loads(text, parse_constant=refuse)
    except RecursionError as exc:  # pragma: no cover - excluded by the depth scan
        raise ValueError("JSON nested too deeply") from exc
