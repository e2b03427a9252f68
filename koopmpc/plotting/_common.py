"""Shared matplotlib set-up: headless backend, consistent saving."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from koopmpc.errors import require
from koopmpc.files import save_figure_atomic


def pyplot() -> Any:
    """Return ``matplotlib.pyplot`` on the headless ``Agg`` backend.

    Raises
    ------
    MissingExtraError
        If matplotlib (the ``plot`` extra) is not installed.
    """
    matplotlib = require("matplotlib", "plot", "plotting")
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | Path, *, dpi: int = 130) -> Path:
    """Save ``fig`` as PNG at ``path`` (parents created, written atomically), close it and return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        save_figure_atomic(fig, path, dpi=dpi, bbox_inches="tight")
    finally:
        pyplot().close(fig)
    return path
