"""The controller's decision variables, their bounds, and the map to the plant's inputs.

A controller chooses ``m`` commands ``u`` inside a box ``lower <= u <= upper``. The plant may
take more signals than that: the paper's arm has an inlet and an exhaust valve per muscle, and
the exhaust is driven with ``v = 1 - u`` (paper, Sec. "Setup and Training"). An
:class:`InputMap` holds the box and the affine map ``plant = P u + p0`` from commands to plant
signals, so controllers never write ``1 - u`` themselves.

A model may be identified on the commands alone (the 3 inlets, the default) or on every plant
signal (inlets and exhausts); :meth:`InputMap.model_input_map` gives the affine map to whichever
the model uses, so controllers substitute ``v = 1 - u`` exactly instead of treating the
exhausts as free inputs.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from koopmpc._validation import as_array, positive_int
from koopmpc.errors import KoopmpcError

__all__ = ["InputMap"]


class InputMap:
    """Box-bounded decision variables and their affine map to the plant's inputs.

    Parameters
    ----------
    lower, upper : array_like of shape (n_variables,)
        Bounds on the decision variables (plant units, e.g. duty cycle in [0, 1]).
        ``lower <= upper`` elementwise, all finite.
    plant_matrix : array_like of shape (n_plant_inputs, n_variables), optional
        ``P`` in ``plant = P u + p0``; identity when omitted.
    plant_offset : array_like of shape (n_plant_inputs,), optional
        ``p0`` in ``plant = P u + p0``; zero when omitted.
    name : str, optional
        Label used by ``repr``: ``"box"`` for the identity map, ``"custom"`` otherwise.

    Attributes
    ----------
    n_variables : int
        Number of decision variables ``m``.
    n_plant_inputs : int
        Number of plant signals.
    lower, upper : numpy.ndarray of shape (n_variables,)
        The bounds (read-only copies).

    Examples
    --------
    >>> im = InputMap.valves()
    >>> im.plant_inputs([0.5, 0.3, 0.85]).round(2).tolist()
    [0.5, 0.3, 0.85, 0.5, 0.7, 0.15]
    >>> M, c = im.model_input_map(6)
    >>> M.shape, c.tolist()
    ((6, 3), [0.0, 0.0, 0.0, 1.0, 1.0, 1.0])
    """

    def __init__(
        self,
        lower: Any,
        upper: Any,
        *,
        plant_matrix: Any = None,
        plant_offset: Any = None,
        name: str | None = None,
    ) -> None:
        lo = as_array(lower, "lower", ndim=1)
        hi = as_array(upper, "upper", ndim=1)
        if lo.shape != hi.shape:
            raise KoopmpcError(f"lower and upper must have the same shape, got {lo.shape} and {hi.shape}")
        if lo.size == 0:
            raise KoopmpcError("lower must have at least one entry, got shape (0,)")
        bad = np.flatnonzero(lo > hi)
        if bad.size:
            i = int(bad[0])
            raise KoopmpcError(f"lower must not exceed upper: lower[{i}] = {lo[i]:g} > upper[{i}] = {hi[i]:g}")
        m = lo.size
        if plant_matrix is None:
            P = np.eye(m)
        else:
            P = as_array(plant_matrix, "plant_matrix", ndim=2)
            if P.shape[1] != m:
                raise KoopmpcError(f"plant_matrix must have {m} columns (one per variable), got {P.shape}")
        if plant_offset is None:
            p0 = np.zeros(P.shape[0])
        else:
            p0 = as_array(plant_offset, "plant_offset", ndim=1)
            if p0.shape != (P.shape[0],):
                raise KoopmpcError(f"plant_offset must have shape ({P.shape[0]},), got {p0.shape}")
        for arr in (lo, hi, P, p0):
            arr.setflags(write=False)
        self._lower, self._upper = lo, hi
        self._P, self._p0 = P, p0
        if name is None:
            identity = P.shape == (m, m) and np.array_equal(P, np.eye(m)) and not p0.any()
            name = "box" if identity else "custom"
        self.name = str(name)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def box(cls, lower: Any, upper: Any, *, n_inputs: int | None = None) -> InputMap:
        """Identity map onto the plant with box bounds.

        Parameters
        ----------
        lower, upper : float or array_like of shape (m,)
            Bounds. Scalars broadcast to ``n_inputs`` entries (or to the other bound's length).
        n_inputs : int, optional
            Number of variables; required when both bounds are scalars.

        Returns
        -------
        InputMap
        """
        lo = as_array(lower, "lower", ndim=(0, 1))
        hi = as_array(upper, "upper", ndim=(0, 1))
        if n_inputs is not None:
            m = positive_int(n_inputs, "n_inputs")
        elif lo.ndim == 1:
            m = lo.size
        elif hi.ndim == 1:
            m = hi.size
        else:
            raise KoopmpcError("n_inputs must be given when lower and upper are both scalars")
        for arr, name in ((lo, "lower"), (hi, "upper")):
            if arr.ndim == 1 and arr.shape != (m,):
                raise KoopmpcError(f"{name} must have shape ({m},), got {arr.shape}")
        return cls(np.broadcast_to(lo, (m,)), np.broadcast_to(hi, (m,)), name="box")

    @classmethod
    def valves(cls, n_muscles: int = 3, lower: Any = 0.3, upper: Any = 0.85) -> InputMap:
        """The arm's valves: one inlet command per muscle, exhaust driven with ``v = 1 - u``.

        Parameters
        ----------
        n_muscles : int
            Number of muscles (decision variables).
        lower, upper : float or array_like of shape (n_muscles,)
            Inlet duty-cycle bounds; the paper's active valve region is [0.3, 0.85].

        Returns
        -------
        InputMap
            ``plant_inputs(u)`` returns ``[u, 1 - u]`` (shape ``(2 n_muscles,)``).
        """
        m = positive_int(n_muscles, "n_muscles")
        base = cls.box(lower, upper, n_inputs=m)
        outside = np.flatnonzero((base.lower < 0.0) | (base.upper > 1.0))
        if outside.size:
            i = int(outside[0])
            raise KoopmpcError(
                f"valve duty-cycle bounds must lie in [0, 1] (the exhaust is driven with 1 - u), got "
                f"lower[{i}] = {base.lower[i]:g}, upper[{i}] = {base.upper[i]:g}"
            )
        P = np.vstack([np.eye(m), -np.eye(m)]) + 0.0  # + 0.0 turns -0.0 into 0.0
        p0 = np.concatenate([np.zeros(m), np.ones(m)])
        return cls(base.lower, base.upper, plant_matrix=P, plant_offset=p0, name="valves")

    # ------------------------------------------------------------------ attributes
    @property
    def n_variables(self) -> int:
        """Number of decision variables ``m``."""
        return self._lower.size

    @property
    def n_plant_inputs(self) -> int:
        """Number of plant signals produced by :meth:`plant_inputs`."""
        return self._P.shape[0]

    @property
    def lower(self) -> np.ndarray:
        """Lower bounds, shape ``(n_variables,)``."""
        return self._lower.copy()

    @property
    def upper(self) -> np.ndarray:
        """Upper bounds, shape ``(n_variables,)``."""
        return self._upper.copy()

    @property
    def plant_matrix(self) -> np.ndarray:
        """``P`` of ``plant = P u + p0``, shape ``(n_plant_inputs, n_variables)``."""
        return self._P.copy()

    @property
    def plant_offset(self) -> np.ndarray:
        """``p0`` of ``plant = P u + p0``, shape ``(n_plant_inputs,)``."""
        return self._p0.copy()

    # ------------------------------------------------------------------ maps
    def _commands(self, u: Any, name: str = "u") -> np.ndarray:
        arr = as_array(u, name, ndim=(1, 2))
        if arr.shape[-1] != self.n_variables:
            raise KoopmpcError(f"{name} must have {self.n_variables} entries in its last axis, got shape {arr.shape}")
        return arr

    def plant_inputs(self, u: Any) -> np.ndarray:
        """Plant signals for commands ``u``.

        Parameters
        ----------
        u : array_like of shape (n_variables,) or (T, n_variables)

        Returns
        -------
        numpy.ndarray of shape (n_plant_inputs,) or (T, n_plant_inputs)
        """
        arr = self._commands(u)
        return arr @ self._P.T + self._p0

    def model_input_map(self, n_model_inputs: int) -> tuple[np.ndarray, np.ndarray]:
        """Affine map from commands to a model's inputs: ``model_u = M @ u + c``.

        Parameters
        ----------
        n_model_inputs : int
            The model's ``B.shape[1]``: either ``n_variables`` (model identified on the commands,
            ``M = I, c = 0``) or ``n_plant_inputs`` (identified on every plant signal, e.g. the
            6 valve signals: ``M = [I; -I], c = [0; 1]``).

        Returns
        -------
        M : numpy.ndarray of shape (n_model_inputs, n_variables)
        c : numpy.ndarray of shape (n_model_inputs,)

        Raises
        ------
        KoopmpcError
            When ``n_model_inputs`` is neither.
        """
        k = positive_int(n_model_inputs, "n_model_inputs")
        if k == self.n_variables:
            return np.eye(k), np.zeros(k)
        if k == self.n_plant_inputs:
            return self._P.copy(), self._p0.copy()
        raise KoopmpcError(
            f"n_model_inputs must be {self.n_variables} (the commands) or {self.n_plant_inputs} "
            f"(the plant signals) for this {self.name} input map, got {k}"
        )

    def project(self, u: Any) -> np.ndarray:
        """Clip ``u`` to the bounds (the exact Euclidean projection onto the box).

        Parameters
        ----------
        u : array_like of shape (n_variables,) or (T, n_variables)

        Returns
        -------
        numpy.ndarray, same shape as ``u``, within ``[lower, upper]`` exactly.
        """
        return np.clip(self._commands(u), self._lower, self._upper)

    def require_within(self, u: Any, name: str = "u", tol: float = 1e-9) -> np.ndarray:
        """``u`` as an array, after checking that it lies within the bounds (widened by ``tol``).

        Raises
        ------
        KoopmpcError
            Naming the first entry outside the bounds.
        """
        arr = self._commands(u, name)
        out = np.flatnonzero(((arr < self._lower - tol) | (arr > self._upper + tol)).reshape(-1, self.n_variables)
                             .any(axis=0))
        if out.size:
            j = int(out[0])
            raise KoopmpcError(
                f"{name} must lie within the input bounds: entry {j} is outside "
                f"[{self._lower[j]:g}, {self._upper[j]:g}] (got {np.asarray(arr)[..., j].tolist()})"
            )
        return arr

    def contains(self, u: Any, tol: float = 1e-9) -> bool:
        """Whether every row of ``u`` lies within the bounds widened by ``tol``."""
        arr = self._commands(u)
        return bool(np.all(arr >= self._lower - tol) and np.all(arr <= self._upper + tol))

    def __repr__(self) -> str:
        lo = np.array2string(self._lower, precision=4, separator=", ")
        hi = np.array2string(self._upper, precision=4, separator=", ")
        extra = "" if self.name == "box" else f", n_plant_inputs={self.n_plant_inputs}"
        head = f"InputMap.{self.name}" if self.name in ("box", "valves") else f"InputMap[{self.name}]"
        return f"{head}(n_variables={self.n_variables}, lower={lo}, upper={hi}{extra})"
