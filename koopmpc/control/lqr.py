"""The paper's baseline controller: infinite-horizon LQR on the lifted model.

The cost (paper eq. costFunc) weighs outputs ``y = C z``, so the lifted state weight is
``C' Q C``; the gain ``K`` comes from the discrete algebraic Riccati equation (DARE) of
``(A, B M, C' Q C, R)``, where ``model_u = M u + c`` is the :class:`InputMap`'s map from the
commands to the model's inputs (``v = 1 - u`` substituted exactly when a model was identified on
all six valve signals).

Two control laws (paper eq. optControl and its steady-state-corrected form):

- ``law="steady_state"`` (default): ``u = u_ref - K (z - z_ref)``. When ``(z_ref, u_ref)`` is a
  fixed point of the model the closed loop converges to it, so ``C z -> y_ref``.
- ``law="paper"``: the paper's literal ``u = -K (z - z_ref)``. Its closed-loop fixed point is
  ``z* = (I - A + B M K)^{-1} (B M K z_ref + B c)``, which equals ``z_ref`` only when ``z_ref`` is a
  fixed point of the model under zero input, so in general it leaves a steady-state offset.
  With absolute duty-cycle commands (the arm's bounds [0.3, 0.85]) ``-K (z - z_ref)`` tends to
  zero near the target and is clipped to the lower bound: the literal law suits models identified
  in deviation coordinates; it is kept to reproduce the paper.

Targets: ``target="steady_state"`` takes ``(z_ref, u_ref)`` from the least-squares steady-state
solve (:class:`SteadyStateSolver`); ``target="equilibrium"`` from its ``method="equilibrium"``
variant, an exact fixed point of the model whose output is closest to ``y_ref`` (for a pose the
model cannot hold, the steady-state law then settles exactly at ``z_ref``);
``target="natural"`` uses the paper's target, the pose repeated in every delay slot
(:func:`natural_z_ref`), with ``u_ref`` the command that best holds it (least squares on the
dynamics rows). All three agree for a pose the model holds exactly.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import Any, Literal, cast

import numpy as np

from koopmpc._validation import as_array, model_matrices, positive_int, weight_matrix
from koopmpc.control.input_map import InputMap
from koopmpc.control.steady_state import (
    SteadyStateSolver,
    _resolve_input_map,
    natural_z_ref,
)
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.riccati import RiccatiMethod, solve_dare

__all__ = ["LQR", "LQRPlan", "LQRStatus", "solve_dare"]


# ---------------------------------------------------------------------------------- results
@dataclass(slots=True)
class LQRStatus:
    """What the last :meth:`LQR.control` / :meth:`LQR.plan` call did (fields as in ``MPCStatus``).

    Attributes
    ----------
    solver : str
        ``"riccati"``: the gain is precomputed, a step is a matrix-vector product.
    status : str
        ``"solved"``.
    success : bool
        Always ``True`` (failures raise at construction).
    iterations : int
        0 (the Riccati iterations spent at construction are in ``LQR.riccati_info``).
    solve_time_s, step_time_s : float
        Wall time of the last call, seconds (the same for LQR: there is no separate solve).
    objective : float
        Infinite-horizon cost-to-go ``(z - z_ref)' P (z - z_ref)`` of the unconstrained law from
        the call's state (physical units; ignores clipping).
    fallback : None
        Never used by LQR.
    clipped : bool
        Whether the returned input (or any input of the plan) was clipped to the bounds.
    n_clipped : int
        Number of clipped steps (0 or 1 for ``control``).
    """

    solver: str = "riccati"
    status: str = "solved"
    success: bool = True
    iterations: int = 0
    solve_time_s: float = 0.0
    step_time_s: float = 0.0
    objective: float = 0.0
    fallback: None = None
    clipped: bool = False
    n_clipped: int = 0


@dataclass(frozen=True)
class LQRPlan:
    """An open-loop input sequence rolled out on the model (paper eq. optControl).

    Attributes
    ----------
    u : numpy.ndarray of shape (steps, m)
        Commands, within the input map's bounds.
    z : numpy.ndarray of shape (steps + 1, n)
        Predicted lifted states, the first ``z0``.
    y_pred : numpy.ndarray of shape (steps + 1, p)
        Predicted outputs ``C z``.
    n_clipped : int
        Number of steps whose unconstrained input left the bounds.
    u_unclipped : numpy.ndarray of shape (steps, m), optional
        With ``clip="deploy"``: the law's sequence before it was limited to the bounds.
    """

    u: np.ndarray
    z: np.ndarray
    y_pred: np.ndarray
    n_clipped: int
    u_unclipped: np.ndarray | None = None


# ---------------------------------------------------------------------------------- LQR
class LQR:
    """Infinite-horizon LQR of a lifted Koopman model tracking an output pose.

    Parameters
    ----------
    model : KoopmanModel
        ``A (n, n)``, ``B (n, k)``, ``C (p, n)``; ``observables`` and ``lift`` for the natural target.
    Q : float, array_like of shape (p,) or (p, p)
        Output weight (positive semi-definite), paper eq. costFunc; the state weight is ``C' Q C``.
    R : float, array_like of shape (m,) or (m, m)
        Command weight, positive definite.
    input_map : InputMap, optional
        Bounds and map to the model's inputs; without one the commands are the model's inputs,
        unbounded.
    law : {"steady_state", "paper"}
        ``u = u_ref - K (z - z_ref)`` or the paper's literal ``u = -K (z - z_ref)``.
    target : {"steady_state", "equilibrium", "natural"}
        How ``z_ref`` is chosen (see the module docstring).
    riccati : {"auto", "doubling", "scipy"}
        DARE solver (:func:`solve_dare`).
    tol : float
        Relative steady-state residual above which a pose is flagged unreachable.

    Attributes
    ----------
    K : numpy.ndarray of shape (m, n)
        Feedback gain.
    P : numpy.ndarray of shape (n, n)
        Riccati solution.
    spectral_radius : float
        Largest eigenvalue modulus of the closed loop ``A - B M K``.
    riccati_info : dict
        ``method`` that produced ``P`` ("doubling" or "scipy"), ``iterations``, relative
        ``residual``, ``fallback`` (doubling fell back to scipy) and ``time_s`` of the Riccati solve.
    status : LQRStatus
        What the last call did.
    last_plan_info : LQRPlan or None
        Details of the last :meth:`plan`.

    Examples
    --------
    >>> import numpy as np
    >>> from types import SimpleNamespace
    >>> model = SimpleNamespace(A=np.array([[0.9]]), B=np.array([[0.1]]), C=np.array([[1.0]]))
    >>> lqr = LQR(model, Q=1.0, R=0.1)
    >>> z_ref, u_ref = lqr.target([2.0])
    >>> round(float(z_ref[0]), 6), round(float(u_ref[0]), 6)
    (2.0, 2.0)
    """

    def __init__(
        self,
        model: Any,
        Q: Any,
        R: Any,
        *,
        input_map: InputMap | None = None,
        law: Literal["steady_state", "paper"] = "steady_state",
        target: Literal["steady_state", "equilibrium", "natural"] = "steady_state",
        riccati: RiccatiMethod = "auto",
        tol: float = 1e-3,
    ) -> None:
        if law not in ("steady_state", "paper"):
            raise KoopmpcError(f"law must be 'steady_state' or 'paper', got {law!r}")
        if target not in ("steady_state", "equilibrium", "natural"):
            raise KoopmpcError(f"target must be 'steady_state', 'equilibrium' or 'natural', got {target!r}")
        A, B, C = model_matrices(model)
        self.model = model
        self.law = law
        self.target_kind = target
        self.input_map = input_map
        M, c = _resolve_input_map(input_map, B.shape[1])
        self._A, self._C = A, C
        self._BM = B @ M
        self._Bc = B @ c
        self.n_lift, self.n_inputs, self.n_outputs = A.shape[0], M.shape[1], C.shape[0]
        self.Q = weight_matrix(Q, self.n_outputs, "Q")
        self.R = weight_matrix(R, self.n_inputs, "R", definite=True)
        method: Literal["least_squares", "equilibrium"] = "equilibrium" if target == "equilibrium" else "least_squares"
        self._solver = SteadyStateSolver(model, input_map=input_map, tol=tol, method=method)

        start = time.perf_counter()
        if riccati not in ("auto", "doubling", "scipy"):
            raise KoopmpcError(f"riccati must be 'auto', 'doubling' or 'scipy', got {riccati!r}")
        P, info = solve_dare(A, self._BM, C.T @ self.Q @ C, self.R, method=riccati)
        BtP = self._BM.T @ P
        self.K = np.linalg.solve(self.R + BtP @ self._BM, BtP @ A)  # K = (R + B'PB)^{-1} B'PA
        self.P = P
        info["time_s"] = time.perf_counter() - start
        self.riccati_info = info
        self.spectral_radius = float(np.max(np.abs(np.linalg.eigvals(A - self._BM @ self.K))))
        if self.spectral_radius >= 1.0:
            raise KoopmpcError(
                f"the LQR closed loop is not stable (spectral radius {self.spectral_radius:.6g}); "
                "the model's (A, B) is probably not stabilisable or Q does not see an unstable mode"
            )
        if info["residual"] > 1e-8:
            warnings.warn(
                f"Riccati solution is inaccurate (relative residual {info['residual']:.3g})",
                NumericalWarning,
                stacklevel=2,
            )
        self.status = LQRStatus()
        self.last_plan_info: LQRPlan | None = None
        self._BM_pinv: np.ndarray | None = None  # for the natural target's u_ref, built on first use
        # the last target: a controller is called every step with the same pose
        self._last_target: tuple[bytes, np.ndarray, np.ndarray] | None = None

    # ------------------------------------------------------------------ targets
    def target(self, y_ref: Any) -> tuple[np.ndarray, np.ndarray]:
        """Target lifted state and steady command for the pose ``y_ref``.

        Parameters
        ----------
        y_ref : array_like of shape (p,)

        Returns
        -------
        z_ref : numpy.ndarray of shape (n,)
        u_ref : numpy.ndarray of shape (m,)
        """
        y = self._check_output(y_ref, "y_ref")
        key = y.tobytes()
        if self._last_target is None or self._last_target[0] != key:
            self._last_target = (key, *self._compute_target(y))
        return self._last_target[1].copy(), self._last_target[2].copy()

    def _compute_target(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.target_kind != "natural":
            ss = self._solver.solve(y)
            return ss.z_ref, ss.u_ref
        ss = self._solver.solve(y, warn=False)
        z_ref = natural_z_ref(self.model, y, u_ref=ss.u_ref, input_map=self.input_map)
        if self._BM_pinv is None:
            self._BM_pinv = np.linalg.pinv(self._BM)
        # the command that best holds z_ref: least squares on (I - A) z_ref = B (M u + c)
        u_ref = self._BM_pinv @ (z_ref - self._A @ z_ref - self._Bc)
        return z_ref, u_ref

    def _check_output(self, value: Any, name: str) -> np.ndarray:
        arr = as_array(value, name, ndim=1)
        if arr.shape != (self.n_outputs,):
            raise KoopmpcError(f"{name} must have shape ({self.n_outputs},), got {arr.shape}")
        return arr

    def _tracked_output(self, y_ref: Any, disturbance: Any) -> np.ndarray:
        y = self._check_output(y_ref, "y_ref")
        if disturbance is None:
            return y
        return y - self._check_output(disturbance, "disturbance")  # y = C z + d: track y_ref - d

    def _check_state(self, z: Any, name: str) -> np.ndarray:
        arr = as_array(z, name, ndim=1)
        if arr.shape != (self.n_lift,):
            raise KoopmpcError(f"{name} must have shape ({self.n_lift},), got {arr.shape}")
        return arr

    def _law(self, z: np.ndarray, z_ref: np.ndarray, u_ref: np.ndarray) -> np.ndarray:
        u = -self.K @ (z - z_ref)  # paper eq. optControl
        return u + u_ref if self.law == "steady_state" else u

    def _limit(self, u: np.ndarray) -> tuple[np.ndarray, bool]:
        if self.input_map is None:
            return u, False
        limited = self.input_map.project(u)
        return limited, bool(np.any(limited != u))

    # ------------------------------------------------------------------ control
    def control(self, z: Any, y_ref: Any, disturbance: Any = None) -> np.ndarray:
        """Feedback command for the lifted state ``z``.

        Parameters
        ----------
        z : array_like of shape (n,)
            Current (estimated) lifted state.
        y_ref : array_like of shape (p,)
            Desired output.
        disturbance : array_like of shape (p,), optional
            Estimated constant output disturbance ``d`` (``y = C z + d``); ``y_ref - d`` is tracked.

        Returns
        -------
        numpy.ndarray of shape (m,)
            ``u_ref - K (z - z_ref)`` (or ``-K (z - z_ref)`` for ``law="paper"``), clipped to the
            input map's bounds.
        """
        start = time.perf_counter()
        zz = self._check_state(z, "z")
        z_ref, u_ref = self.target(self._tracked_output(y_ref, disturbance))
        u, clipped = self._limit(self._law(zz, z_ref, u_ref))
        self._record(start, zz - z_ref, int(clipped))
        return u

    def step(self, z: Any, y_ref: Any, disturbance: Any = None) -> np.ndarray:
        """Alias of :meth:`control`, so LQR and MPC share the controller interface ``step(z, y_ref)``."""
        return self.control(z, y_ref, disturbance)

    def with_options(self, *, law: str | None = None, target: str | None = None) -> LQR:
        """The same regulator (gain and Riccati solution shared, no new solve) with another law or target.

        Parameters
        ----------
        law : {"steady_state", "paper"}, optional
        target : {"steady_state", "natural"}, optional
            ``"equilibrium"`` needs its own steady-state solver: construct a new LQR for it.
        """
        import copy

        out = copy.copy(self)
        if law is not None:
            if law not in ("steady_state", "paper"):
                raise KoopmpcError(f"law must be 'steady_state' or 'paper', got {law!r}")
            out.law = cast(Literal["steady_state", "paper"], law)  # (checked just above)
        if target is not None and target != self.target_kind:
            if "equilibrium" in (target, self.target_kind) or target not in ("steady_state", "natural"):
                raise KoopmpcError(
                    f"with_options can switch target between 'steady_state' and 'natural', got {target!r}; "
                    "construct a new LQR for an 'equilibrium' target"
                )
            out.target_kind = cast(Literal["steady_state", "natural"], target)  # (checked just above)
            out._last_target = None  # the cached target belongs to the other kind
        return out

    def plan(
        self,
        z0: Any,
        y_ref: Any,
        steps: int,
        disturbance: Any = None,
        *,
        clip: Literal["deploy", "rollout"] = "deploy",
    ) -> np.ndarray:
        """Open-loop command sequence from ``z0`` toward ``y_ref`` (paper eq. optControl).

        The law is rolled forward on the model, ``u_i = law(z_i)``, ``z_{i+1} = A z_i + B (M u_i
        + c)``, and the sequence is limited to the input map's bounds (the baseline has no
        constraint handling). ``clip="deploy"`` (default: the paper's procedure, whose input sequences are
        "determined in simulation") rolls the law out unconstrained and clips the finished sequence, as the
        valves clip what they are sent; ``clip="rollout"`` clips inside the rollout, so the law
        reacts to the saturation (on the arm this chattered between the bounds: it is a
        different, not a better, controller). Either way :attr:`last_plan_info` holds the
        model's prediction for the commands actually returned and the number of clipped steps.

        Parameters
        ----------
        z0 : array_like of shape (n,)
        y_ref : array_like of shape (p,) or (steps, p)
            The target, or one target per step (a moving target: step ``i`` steers toward the
            steady state of ``y_ref[i]``, as :meth:`control` would at that step).
        steps : int
        disturbance : array_like of shape (p,), optional

        Returns
        -------
        numpy.ndarray of shape (steps, m)
        """
        start = time.perf_counter()
        z = self._check_state(z0, "z0")
        steps = positive_int(steps, "steps")
        refs = as_array(y_ref, "y_ref", ndim=(1, 2))
        if refs.ndim == 2 and refs.shape[0] != steps:
            raise KoopmpcError(f"y_ref must have shape ({self.n_outputs},) or ({steps}, {self.n_outputs}) for "
                               f"steps={steps}, got {refs.shape}")
        targets = [self.target(self._tracked_output(r, disturbance)) for r in (refs if refs.ndim == 2 else [refs])]
        U = np.empty((steps, self.n_inputs))
        Z = np.empty((steps + 1, self.n_lift))
        Z[0] = z
        if clip not in ("deploy", "rollout"):
            raise KoopmpcError(f"clip must be 'deploy' or 'rollout', got {clip!r}")
        n_clipped = 0
        for i in range(steps):
            z_ref, u_ref = targets[i if len(targets) > 1 else 0]
            u = self._law(Z[i], z_ref, u_ref)
            if clip == "rollout":
                u, clipped = self._limit(u)
                n_clipped += clipped
            U[i] = u
            Z[i + 1] = self._A @ Z[i] + self._BM @ U[i] + self._Bc
        unclipped = U.copy() if clip == "deploy" else None
        if clip == "deploy" and self.input_map is not None:
            bounded = self.input_map.project(U)
            n_clipped = int(np.any(bounded != U, axis=1).sum())
            U = bounded
            for i in range(steps):  # the model's prediction for the commands sent
                Z[i + 1] = self._A @ Z[i] + self._BM @ U[i] + self._Bc
        self.last_plan_info = LQRPlan(u=U, z=Z, y_pred=Z @ self._C.T, n_clipped=n_clipped, u_unclipped=unclipped)
        self._record(start, z - targets[0][0], n_clipped)
        return U.copy()

    def _record(self, start: float, dz: np.ndarray, n_clipped: int) -> None:
        elapsed = time.perf_counter() - start
        self.status = LQRStatus(
            solve_time_s=elapsed,
            step_time_s=elapsed,
            objective=float(dz @ self.P @ dz),
            clipped=n_clipped > 0,
            n_clipped=n_clipped,
        )

    def __repr__(self) -> str:
        return (
            f"LQR(n_lift={self.n_lift}, n_inputs={self.n_inputs}, n_outputs={self.n_outputs}, "
            f"law={self.law!r}, target={self.target_kind!r}, spectral_radius={self.spectral_radius:.4f})"
        )
