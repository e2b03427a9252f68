"""The typed seams of the library: what a model, a plant, a controller and an estimator provide.

The control and estimation layers and the loop (:mod:`koopmpc.loop`) take any object with the
members below, not only the library's own classes (:class:`~koopmpc.KoopmanModel`,
:class:`~koopmpc.plants.HelicalArm`, :class:`~koopmpc.control.MPC`,
:class:`~koopmpc.control.LQR`, :class:`~koopmpc.control.KoopmanController`,
:class:`~koopmpc.estimation.LiftedKalmanFilter`). They are :class:`typing.Protocol` classes:
a type checker verifies a stand-in statically; the two marked ``runtime_checkable`` are also
what the loop tests at run time to tell kinds of controller apart (an object's members, never
its signature). Shapes: ``n`` lifted states, ``m`` model inputs, ``p`` outputs, ``k`` plant
signals. The time convention is ``docs/architecture.md``'s: ``u_k`` is held from sample ``k``
to ``k + 1``.

This module imports nothing but numpy and :mod:`typing`, so any layer may use it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Literal, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

if TYPE_CHECKING:  # pragma: no cover
    from koopmpc.control.input_map import InputMap

__all__ = [
    "ControlLaw",
    "Estimator",
    "LinearModel",
    "OutputFeedback",
    "OutputFeedbackStatus",
    "Plant",
    "RateAwareController",
    "StateFeedback",
    "StateSpaceModel",
]


# ---------------------------------------------------------------------- models
class StateSpaceModel(Protocol):
    """``z+ = A z + B u``, ``y = C z`` (paper eq. liftedSystem): what controllers and filters read.

    ``A (n, n)``, ``B (n, m)``, ``C (p, n)``; checked where they are used
    (:func:`koopmpc._validation.model_matrices`).
    """

    @property
    def A(self) -> np.ndarray: ...

    @property
    def B(self) -> np.ndarray: ...

    @property
    def C(self) -> np.ndarray: ...


class LinearModel(StateSpaceModel, Protocol):
    """A lifted model with its sample period and its lifting (e.g. :class:`~koopmpc.KoopmanModel`)."""

    @property
    def dt(self) -> float:
        """Sample period, s."""
        ...

    def lift(self, y_history: np.ndarray, u_history: np.ndarray | None = None, /) -> np.ndarray:
        """Lifted state ``(n,)`` of a measured history ``(h, p)`` (oldest first) and past inputs."""
        ...


# ---------------------------------------------------------------------- plants
class Plant(Protocol):
    """A sampled plant (e.g. :class:`~koopmpc.plants.HelicalArm`).

    The loop also records, when the plant has them, the noise-free outputs ``true_output()`` or
    ``markers_mm`` (``(p,)``) and the duty cycles the valves held, ``valve_duty`` (``(k_eff,)``):
    optional members, looked up by name.
    """

    @property
    def dt(self) -> float:
        """Sample period, s."""
        ...

    def reset(self) -> ArrayLike:
        """Restart; returns the first measurement ``y (p,)`` (NaN: lost markers)."""
        ...

    def step(self, plant_inputs: np.ndarray, /) -> ArrayLike:
        """Hold ``plant_inputs (k,)`` for one sample; returns the next measurement ``y (p,)``."""
        ...


# ---------------------------------------------------------------------- controllers
@runtime_checkable
class StateFeedback(Protocol):
    """A controller of the lifted state (:class:`~koopmpc.control.MPC`, :class:`~koopmpc.control.LQR`).

    ``step(z (n,), y_ref (p,) or (N, p), disturbance=None) -> u (m,)``. ``disturbance`` is an
    output-disturbance estimate ``d (p,)`` (``y = C z + d``): the controller tracks
    ``y_ref - d``. A ``status`` member, if any, is recorded after each step.
    """

    def step(self, z: np.ndarray, y_ref: np.ndarray, /, disturbance: np.ndarray | None = None) -> ArrayLike: ...


@runtime_checkable
class RateAwareController(StateFeedback, Protocol):
    """A state feedback that remembers the input applied last (:class:`~koopmpc.control.MPC`).

    ``u_prev`` is ``u_{-1}`` of its rate terms (None before the first move).

    The loop tells it the input held before the start with ``reset(u_prev=...)``, so that its
    rate penalty and limits apply from the first move.
    """

    @property
    def u_prev(self) -> np.ndarray | None: ...

    def reset(self, u_prev: ArrayLike | None = None) -> None: ...


#: A plain control law ``(z (n,), y_ref (p,)) -> u (m,)``; with an output-disturbance estimate
#: ``d`` the loop passes ``y_ref - d`` (offset-free tracking without a ``disturbance`` argument).
ControlLaw = Callable[[np.ndarray, np.ndarray], ArrayLike]


class OutputFeedbackStatus(Protocol):
    """What :func:`koopmpc.loop.run_controller` reads of an output-feedback controller's status."""

    @property
    def estimate(self) -> ArrayLike:
        """The lifted state estimate ``(n,)`` the move was computed from."""
        ...

    @property
    def disturbance(self) -> ArrayLike | None:
        """The disturbance estimate, if the estimator has one."""
        ...

    @property
    def mpc_time_s(self) -> float: ...

    @property
    def estimator_time_s(self) -> float: ...


class OutputFeedback(Protocol):
    """A controller of the measured outputs with its own estimator (:class:`~koopmpc.control.KoopmanController`)."""

    @property
    def input_map(self) -> InputMap: ...

    @property
    def horizon(self) -> int: ...

    @property
    def status(self) -> OutputFeedbackStatus | None: ...

    def reset(
        self, y_history: ArrayLike, u_history: ArrayLike | None = None, *, u_held: ArrayLike | None = None
    ) -> None:
        """Start from measurements ``(h, p)`` and commands ``(h, m)`` before the first step."""
        ...

    def step(self, y: np.ndarray, y_ref: np.ndarray, /) -> np.ndarray:
        """The newest measurement ``y (p,)`` and the target ``(p,)`` or preview ``(N, p)``; returns ``u (m,)``."""
        ...


# ---------------------------------------------------------------------- estimators
class Estimator(Protocol):
    """A state estimator of a lifted model (:class:`~koopmpc.estimation.LiftedKalmanFilter`).

    ``disturbance_model`` says what :attr:`disturbance` is: ``"output"`` (``y = C z + d``,
    ``d (p,)``), ``"input"`` (``z+ = A z + B (u + d)``, ``d (m,)``) or None (no disturbance).
    """

    @property
    def model(self) -> StateSpaceModel: ...

    @property
    def history_length(self) -> int:
        """Rows of ``y`` history :meth:`initialize_from_history` needs."""
        ...

    @property
    def input_history_length(self) -> int:
        """Rows of past model inputs it needs."""
        ...

    @property
    def z(self) -> np.ndarray:
        """The lifted state estimate ``(n,)``."""
        ...

    @property
    def disturbance(self) -> np.ndarray | None: ...

    @property
    def disturbance_model(self) -> Literal["output", "input"] | None: ...

    def initialize_from_history(
        self, y_history: ArrayLike, u_history: ArrayLike | None = None, *, warn: bool = True
    ) -> np.ndarray:
        """Start from the lift of ``y_history (h, p)`` (NaN: lost) and ``u_history (k, m)``.

        ``warn``: whether a channel lost during the whole history is worth a warning (the loop
        passes False when it assumes a start from rest).
        """
        ...

    def update(self, y: ArrayLike, u: ArrayLike | None = None, /) -> np.ndarray:
        """Predict with the model input ``u (m,)`` held since the last update, correct with ``y (p,)``."""
        ...
