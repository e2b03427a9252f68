"""What an :class:`~koopmpc.control.MPC` solve reports: its status and, on request, the whole plan."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

__all__ = ["Fallback", "MPCPlan", "MPCStatus"]

Fallback = Literal["shifted_plan", "reference_input"]


@dataclass(slots=True)
class MPCStatus:
    """What the last solve did.

    Attributes
    ----------
    solver : str
        Backend name.
    status : str
        Backend status text (``"solved"`` on success), or the error a backend raised.
    success : bool
        Whether the QP was solved (otherwise a fallback was used).
    iterations : int
        Backend iterations.
    solve_time_s : float
        Wall time of the backend call, seconds.
    step_time_s : float
        Wall time of the whole call (linear term, solve, projection), seconds.
    objective : float
        The cost ``J`` of the solver's plan up to the terms that do not depend on the inputs
        (physical units; NaN when the solve failed).
    fallback : {None, "shifted_plan", "reference_input"}
        ``None`` when the QP solution was used; otherwise the previous plan shifted by one step,
        or the steady-state input ``u_ref`` projected onto the bounds.
    formulation : str
        ``"condensed"`` or ``"sparse"``.
    """

    solver: str
    status: str
    success: bool
    iterations: int
    solve_time_s: float
    step_time_s: float
    objective: float
    fallback: Fallback | None
    formulation: str


@dataclass(frozen=True)
class MPCPlan:
    """The whole optimised input sequence and its predicted outputs.

    Attributes
    ----------
    u : numpy.ndarray of shape (N, m)
        Inputs ``u_0..u_{N-1}`` (``u[0]`` projected onto the first move's feasible set, the others
        onto the bounds).
    y : numpy.ndarray of shape (N, p)
        Predicted outputs ``C z_k + d``, ``k = 1..N``, of the model under ``u``.
    u_ref : numpy.ndarray of shape (m,) or (N, m)
        The steady-state input the cost pulls toward (per stage with reference preview).
    cost : float
        ``J`` of ``u`` (physical units, all terms).
    status : MPCStatus
    """

    u: np.ndarray
    y: np.ndarray
    u_ref: np.ndarray
    cost: float
    status: MPCStatus
