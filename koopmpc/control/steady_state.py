"""Steady-state targets: the lifted state and input at which the model holds a pose.

For a pose ``y_ref`` the target ``(z_ref, u_ref)`` solves the fixed-point equations of the
lifted model ``z+ = A z + B u, y = C z`` (paper eq. liftedSystem):

    [[I - A, -B M], [C, 0]] [z; u] = [B c; y_ref]

where ``model_u = M u + c`` is the :class:`~koopmpc.control.InputMap`'s map from commands to
the model's inputs (``M = I, c = 0`` when the model is identified on the commands themselves).
The system is solved in the least-squares, minimum-norm sense with a pseudo-inverse computed
once per model (:class:`SteadyStateSolver`), because an MPC asks for a new target every step.

A fitted model holds only a low-dimensional family of poses (with 3 inputs, at most a
3-parameter family of the 45 marker coordinates), so a measured pose is generally held only
approximately: the residual says how far off, and ``reachable`` is ``False`` (with a
:class:`~koopmpc.errors.NumericalWarning`) when it exceeds ``tol * max(|y_ref|, 1)``.

:func:`natural_z_ref` gives the paper's alternative target: the pose repeated in every delay slot
of the lifting (what the arm's lifted state would be after resting at the pose).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import scipy.linalg

from koopmpc._validation import as_array, model_matrices, positive_float
from koopmpc.control.input_map import InputMap
from koopmpc.errors import KoopmpcError, NumericalWarning

__all__ = ["SteadyState", "SteadyStateSolver", "natural_z_ref", "steady_state_target"]


@dataclass(frozen=True)
class SteadyState:
    """A steady-state target of a lifted model.

    Attributes
    ----------
    z_ref : numpy.ndarray of shape (n,)
        Lifted target state.
    u_ref : numpy.ndarray of shape (m,)
        Steady command (controller variables, i.e. before the input map).
    residual : float
        Euclidean norm of the stacked residual ``[(I - A) z - B (M u + c); C z - y_ref]``
        (output units, e.g. mm, for delay liftings).
    reachable : bool
        Whether ``residual <= tol * max(|y_ref|, 1)``.
    output_error : float
        ``|C z_ref - y_ref|`` alone (output units).
    """

    z_ref: np.ndarray
    u_ref: np.ndarray
    residual: float
    reachable: bool
    output_error: float


def _resolve_input_map(input_map: InputMap | None, n_model_inputs: int) -> tuple[np.ndarray, np.ndarray]:
    """``(M, c)`` with model_u = M u + c; the identity when no input map is given."""
    if input_map is None:
        return np.eye(n_model_inputs), np.zeros(n_model_inputs)
    if not isinstance(input_map, InputMap):
        raise KoopmpcError(f"input_map must be an InputMap, got {type(input_map).__name__}")
    return input_map.model_input_map(n_model_inputs)


class SteadyStateSolver:
    """Steady-state targets of one model, with the pseudo-inverse factored once.

    Parameters
    ----------
    model : KoopmanModel
        Any object with ``A (n, n)``, ``B (n, k)``, ``C (p, n)``.
    input_map : InputMap, optional
        Map from the controller's ``m`` commands to the model's ``k`` inputs; without one the
        commands are the model inputs (``m = k``).
    tol : float
        Relative residual above which a pose is flagged unreachable.
    method : {"least_squares", "equilibrium"}
        ``"least_squares"`` (default): minimum-norm least squares of the whole stacked system, so
        an unreachable pose spreads its error over the dynamics and output rows and ``z_ref`` is
        then not exactly a fixed point. ``"equilibrium"``: the dynamics rows hold exactly (``z_ref``
        is a fixed point under ``u_ref``) and only ``|C z - y_ref|`` is minimised (minimum norm
        among the minimisers); both agree for a reachable pose. The equilibrium family is
        ill-conditioned when ``A`` has an eigenvalue near 1, as fitted delay models of the arm
        do (spectral radius 1.0000003 for ``Delays(10)``): there its ``u_ref`` moved by ~0.03
        between two fits of the same data and left the valve bounds, while the least-squares
        target stayed within 0.07 of the command that produced the pose.

    Examples
    --------
    >>> import numpy as np
    >>> from types import SimpleNamespace
    >>> m = SimpleNamespace(A=np.array([[0.5]]), B=np.array([[1.0]]), C=np.array([[2.0]]))
    >>> SteadyStateSolver(m).solve([4.0]).u_ref.round(6).tolist()
    [1.0]
    """

    def __init__(
        self,
        model: Any,
        *,
        input_map: InputMap | None = None,
        tol: float = 1e-3,
        method: Literal["least_squares", "equilibrium"] = "least_squares",
    ) -> None:
        if method not in ("least_squares", "equilibrium"):
            raise KoopmpcError(f"method must be 'least_squares' or 'equilibrium', got {method!r}")
        self.method = method
        A, B, C = model_matrices(model)
        self.n_lift, self.n_outputs = A.shape[0], C.shape[0]
        M, c = _resolve_input_map(input_map, B.shape[1])
        self.n_inputs = M.shape[1]
        self.tol = positive_float(tol, "tol")
        n, m = self.n_lift, self.n_inputs
        # dynamics rows (I - A) z - B M u = B c, output rows C z = y_ref
        self._I_minus_A = np.eye(n) - A
        self._BM = B @ M
        self._Bc = B @ c
        self._C = C
        # [z; u] = x_offset + out_map @ y_ref: one matrix-vector product per target
        dyn_map, self._out_map = _target_maps(
            np.hstack([self._I_minus_A, -self._BM]), np.hstack([C, np.zeros((self.n_outputs, m))]), method
        )
        self._x_offset = dyn_map @ self._Bc
        self._z_maps: tuple[np.ndarray, np.ndarray] | None = None  # for a given u_ref, built on first use

    def _check_y_ref(self, y_ref: Any) -> np.ndarray:
        y = as_array(y_ref, "y_ref", ndim=1)
        if y.shape != (self.n_outputs,):
            raise KoopmpcError(f"y_ref must have shape ({self.n_outputs},), got {y.shape}")
        return y

    def solve(self, y_ref: Any, *, u_ref: Any = None, warn: bool = True) -> SteadyState:
        """Target for the pose ``y_ref``.

        Parameters
        ----------
        y_ref : array_like of shape (p,)
            Desired output (e.g. marker positions in mm).
        u_ref : array_like of shape (m,), optional
            A given steady command; then only ``z`` is solved for.
        warn : bool
            Emit a :class:`NumericalWarning` for an unreachable pose.

        Returns
        -------
        SteadyState
        """
        y = self._check_y_ref(y_ref)
        if u_ref is None:
            x = self._x_offset + self._out_map @ y
            z, u = x[: self.n_lift], x[self.n_lift :]
        else:
            u = as_array(u_ref, "u_ref", ndim=1)
            if u.shape != (self.n_inputs,):
                raise KoopmpcError(f"u_ref must have shape ({self.n_inputs},), got {u.shape}")
            if self._z_maps is None:
                self._z_maps = _target_maps(self._I_minus_A, self._C, self.method)
            dyn_map, out_map = self._z_maps
            z = dyn_map @ (self._BM @ u + self._Bc) + out_map @ y
        dyn = self._I_minus_A @ z - self._BM @ u - self._Bc
        out = self._C @ z - y
        residual = float(np.sqrt(dyn @ dyn + out @ out))
        reachable = residual <= self.tol * max(float(np.linalg.norm(y)), 1.0)
        if not reachable and warn:
            warnings.warn(
                f"the model cannot hold y_ref exactly: steady-state residual {residual:.3g} "
                f"(|y_ref| = {np.linalg.norm(y):.3g}, tol = {self.tol:g})",
                NumericalWarning,
                stacklevel=2,
            )
        return SteadyState(
            z_ref=z, u_ref=u, residual=residual, reachable=reachable, output_error=float(np.linalg.norm(out))
        )


def _target_maps(E: np.ndarray, F: np.ndarray, method: str) -> tuple[np.ndarray, np.ndarray]:
    """Linear maps ``(G_d, G_y)`` with ``x = G_d r + G_y y`` solving ``E x = r, F x = y``.

    ``"least_squares"``: the minimum-norm least-squares solution of the stacked system
    ``[E; F] x = [r; y]`` (pseudo-inverse of the stacked matrix, split by columns).

    ``"equilibrium"``: ``E x = r`` holds (in the least-squares sense if it has no solution) and
    ``|F x - y|`` is minimised over its solutions ``x = E^+ r + N w``, with ``N`` an orthonormal
    null-space basis of ``E``: ``w = (F N)^+ (y - F E^+ r)``. The minimum-norm ``w`` gives the
    minimum-norm ``x`` because ``E^+ r`` is orthogonal to ``N``.
    """
    if method == "least_squares":
        pinv = scipy.linalg.pinv(np.vstack([E, F]))
        return pinv[:, : E.shape[0]], pinv[:, E.shape[0] :]
    E_pinv = scipy.linalg.pinv(E)
    N = scipy.linalg.null_space(E)
    G_y = N @ scipy.linalg.pinv(F @ N)
    return E_pinv - G_y @ (F @ E_pinv), G_y


def steady_state_target(
    model: Any,
    y_ref: Any,
    *,
    u_ref: Any = None,
    input_map: InputMap | None = None,
    tol: float = 1e-3,
    method: Literal["least_squares", "equilibrium"] = "least_squares",
) -> SteadyState:
    """Steady-state target ``(z_ref, u_ref)`` of ``model`` for the pose ``y_ref``.

    One-off convenience for :class:`SteadyStateSolver`; a controller that needs targets
    repeatedly should keep a solver.

    Parameters
    ----------
    model : KoopmanModel
    y_ref : array_like of shape (p,)
    u_ref : array_like of shape (m,), optional
        Given steady command; then only ``z_ref`` is solved for.
    input_map : InputMap, optional
    tol : float
    method : {"least_squares", "equilibrium"}
        See :class:`SteadyStateSolver`.

    Returns
    -------
    SteadyState
    """
    solver = SteadyStateSolver(model, input_map=input_map, tol=tol, method=method)
    return solver.solve(y_ref, u_ref=u_ref)


def natural_z_ref(model: Any, y_ref: Any, *, u_ref: Any = None, input_map: InputMap | None = None) -> np.ndarray:
    """The paper's target: the lifted state of the arm after resting at ``y_ref``.

    The pose is repeated in every delay slot and lifted with the model's own observables
    (``model.lift``), so reduced (:class:`~koopmpc.observables.Projected`) models get their
    reduced coordinates. Input-delay slots hold the steady command: ``u_ref`` when given,
    otherwise the least-squares steady-state command of :func:`steady_state_target`.

    Parameters
    ----------
    model : KoopmanModel
        Needs ``observables`` (with ``history_length`` and ``input_history_length``) and ``lift``.
    y_ref : array_like of shape (p,)
    u_ref : array_like of shape (m,), optional
        Steady command (controller variables).
    input_map : InputMap, optional

    Returns
    -------
    numpy.ndarray of shape (n,)
    """
    _, B, C = model_matrices(model)
    y = as_array(y_ref, "y_ref", ndim=1)
    if y.shape != (C.shape[0],):
        raise KoopmpcError(f"y_ref must have shape ({C.shape[0]},), got {y.shape}")
    observables = getattr(model, "observables", None)
    if observables is None:
        raise KoopmpcError("model has no observables; the natural target needs model.observables")
    y_history = np.tile(y, (observables.history_length, 1))
    n_u_history = int(getattr(observables, "input_history_length", 0))
    u_history = None
    if n_u_history > 0:
        M, c = _resolve_input_map(input_map, B.shape[1])
        if u_ref is None:
            u_cmd = steady_state_target(model, y, input_map=input_map).u_ref
        else:
            u_cmd = as_array(u_ref, "u_ref", ndim=1)
            if u_cmd.shape != (M.shape[1],):
                raise KoopmpcError(f"u_ref must have shape ({M.shape[1]},), got {u_cmd.shape}")
        u_history = np.tile(M @ u_cmd + c, (n_u_history, 1))
    return np.asarray(model.lift(y_history, u_history), dtype=float)
