"""What every QP backend returns and provides: :class:`QPInfo` and the :class:`QPSolver` protocol.

The standard form is in :mod:`koopmpc.control.qp`; this module holds only the types, so that a
backend defined elsewhere (:mod:`koopmpc.control.kqp`) and the backend registry import them
without importing each other.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["QPInfo", "QPSolver"]


@dataclass(slots=True)
class QPInfo:
    """Outcome of one QP solve.

    Attributes
    ----------
    status : str
        Backend status text (``"solved"`` on success).
    success : bool
        Whether ``x`` is an optimal solution to the backend's tolerance.
    iterations : int
        Backend iterations (active-set changes for DAQP, ADMM or interior-point steps otherwise).
    solve_time_s : float
        Wall time of the solve call, seconds (includes the Python wrapper).
    objective : float
        ``0.5 x' H x + q' x`` at the returned ``x`` (NaN on failure).
    dual : numpy.ndarray of shape (nv + n_rows,) or None
        Multipliers of the bounds then the rows, positive at an upper bound and negative at a
        lower one (``None`` when the backend does not give them in this convention).
    """

    status: str
    success: bool
    iterations: int
    solve_time_s: float
    objective: float
    dual: np.ndarray | None = None


@runtime_checkable
class QPSolver(Protocol):
    """What a QP backend provides (see the module docstring for the standard form)."""

    name: str

    def setup(self, H: Any, A_ineq: Any, l: np.ndarray, u: np.ndarray) -> None:
        """Store the problem structure; ``H (nv, nv)``, ``A_ineq (n_rows, nv)``, bounds ``(nv + n_rows,)``."""
        ...

    def solve(
        self,
        q: np.ndarray,
        l: np.ndarray | None = None,
        u: np.ndarray | None = None,
        warm_start: tuple[np.ndarray | None, np.ndarray | None] | None = None,
    ) -> tuple[np.ndarray, QPInfo]:
        """Solve with linear term ``q (nv,)``; ``l``/``u`` of ``None`` keep the previous bounds.

        ``warm_start`` is ``None`` for a cold start, else a ``(x, dual)`` guess (either may be
        ``None``); backends with better internal state (DAQP's working set) use that instead.
        """
        ...

    def set_limits(self, *, max_iter: int | None, time_limit: float | None) -> None:
        """Iteration and wall-time budget (``None`` = backend default)."""
        ...
