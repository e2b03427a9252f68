"""User constraints on an :class:`~koopmpc.control.MPC` through cvxpy (``solver="cvxpy"``).

The cvxpy backend (:class:`~koopmpc.control.qp.CvxpySolver`) exposes its problem; this mixin
gives the MPC's inputs ``U (N, m)`` and predicted outputs ``Y (N, p)`` as cvxpy expressions of
its variables and the current state (a Parameter), so that constraints on them can be added to
every later solve.
"""

from __future__ import annotations

from typing import Any, cast

from koopmpc.control.condensed import ParametricQP
from koopmpc.control.qp import CvxpySolver, QPSolver
from koopmpc.errors import KoopmpcError

__all__ = ["CvxpyConstraints"]


class CvxpyConstraints:
    """Mixin of :class:`~koopmpc.control.MPC`: :meth:`add_constraints` and :meth:`cvxpy_variables`."""

    horizon: int
    n_inputs: int
    n_lift: int
    qp: ParametricQP
    backend: QPSolver
    _free: tuple[ParametricQP, QPSolver] | None
    _extra_constraints: list[Any]
    _z_parameter: Any
    _x_prev: Any

    def add_constraints(self, constraints: Any) -> None:
        """Add cvxpy constraints to every later solve (``solver="cvxpy"`` only).

        Parameters
        ----------
        constraints : callable
            ``constraints(U, Y) -> list of cvxpy constraints`` with the cvxpy expressions
            ``U (N, m)`` of the inputs and ``Y (N, p)`` of the predicted model outputs
            ``C z_k`` (``k = 1..N``, the current state enters as a Parameter). The first move
            returned by :meth:`step` is still projected onto the bounds and rate limits only.
        """
        if getattr(self.backend, "name", None) != "cvxpy":
            raise KoopmpcError("add_constraints needs solver='cvxpy'")
        if not callable(constraints):
            raise KoopmpcError(f"constraints must be a callable (U, Y) -> list, got {type(constraints).__name__}")
        self._extra_constraints.append(constraints)
        instances = [(self.qp, self.backend)] + ([self._free] if self._free is not None else [])
        for qp, backend in instances:
            self._apply_constraints(backend, qp, constraints)
        self._x_prev = None

    def cvxpy_variables(self) -> dict[str, Any]:
        """The cvxpy objects of the main problem: ``problem``, ``x``, ``U (N, m)``, ``Y (N, p)``, ``z``."""
        if getattr(self.backend, "name", None) != "cvxpy":
            raise KoopmpcError("cvxpy_variables needs solver='cvxpy'")
        backend = cast(CvxpySolver, self.backend)  # (checked by name above)
        U, Y = self._expressions(backend, self.qp)
        return {"problem": backend.problem, "x": backend.x, "U": U, "Y": Y, "z": backend.parameters["z"]}

    def _expressions(self, backend: Any, qp: ParametricQP) -> tuple[Any, Any]:
        import cvxpy as cp

        N, m, n = self.horizon, self.n_inputs, self.n_lift
        z = self._z_parameter = backend.add_parameter("z", (n,))
        x = backend.x
        U = cp.reshape(x[: qp.n_u], (N, m), order="C")
        pred = qp.prediction
        if qp.formulation == "condensed":
            Y = cp.reshape(pred["Phi"] @ z + pred["Gamma"] @ x[: qp.n_u] + pred["psi"], (N, -1), order="C")
        else:
            Y = cp.reshape(x[qp.n_u : qp.n_u + N * n], (N, n), order="C") @ pred["C"].T
        return U, Y

    def _apply_constraints(self, backend: Any, qp: ParametricQP, fn: Any) -> None:
        U, Y = self._expressions(backend, qp)
        backend.add_constraints(list(fn(U, Y)))
