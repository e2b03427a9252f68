"""Keys of the models of a reproduction: ``"full"``, the paper's mode counts ``"35"`` and other
reductions ``f"{method}{n}"`` (docs/reproduction.md), their readable names, sizes and order."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["model_display_name", "model_label", "model_size", "pick_model_key", "reduced_model_keys"]


def model_label(key: str) -> str:
    """Readable name of a model key: ``"full"``, ``"35"`` (the paper's 35 modes) -> ``"35 modes"``,
    ``"balanced16"`` (``f"{method}{n}"``, docs/reproduction.md) -> ``"balanced 16"``."""
    if key == "full" or not key:
        return key
    if key.isdigit():
        return f"{key} modes"
    head = key.rstrip("0123456789")
    return f"{head} {key[len(head):]}" if head != key else key


def model_size(key: str) -> int | None:
    """The state count in a reduced model's key (``"35"``, ``"balanced16"``), None for ``"full"``."""
    digits = key[len(key.rstrip("0123456789")):]
    return int(digits) if digits else None


def reduced_model_keys(models: Mapping[str, Any], mode_counts: Sequence[int]) -> list[str]:
    """``"full"``, the paper's reductions ``str(n)`` then every other reduced model of ``models``, by method."""
    paper = [str(n) for n in mode_counts if str(n) in models]
    other = sorted((k for k in models if k != "full" and k not in paper and model_size(k) is not None),
                   key=lambda k: (k.rstrip("0123456789"), -(model_size(k) or 0)))
    return (["full"] if "full" in models else []) + paper + other


def model_display_name(key: str, n_lift: int) -> str:
    """``"35 modes (n=35)"``: the readable name and the lifted dimension."""
    return f"{model_label(key)} (n={n_lift})"


def pick_model_key(keys: Sequence[str], wanted: str) -> str:
    """``wanted`` if present, else the paper's reduced model nearest to it in size, else ``"full"``."""
    if wanted in keys:
        return wanted
    reduced = [k for k in keys if k != "full" and k.isdigit()] or [k for k in keys if model_size(k) is not None]
    if not reduced:
        return "full"
    return min(reduced, key=lambda k: abs((model_size(k) or 0) - (model_size(wanted) or 0)))

