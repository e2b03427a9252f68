"""One picklable description of a simulated arm for experiments: seed, sensing, mismatch, pushes.

An experiment needs the *same* arm many times (plan on one, play on a fresh one; run in a worker
process), so it passes around a recipe instead of a plant: an :class:`ArmSpec` is a frozen
dataclass that pickles, compares by value and returns a fresh :class:`~koopmpc.plants.HelicalArm`
when called. It covers

* the seed, marker noise and the fraction of lost marker readings;
* physical mismatch from the nominal :class:`~koopmpc.plants.ArmParameters` (heavier tip,
  weaker muscles: :meth:`ArmSpec.mismatched`) and further parameter changes (an imperfection
  switched off, ``overrides``);
* a :class:`Push`: a force on the tip during part of the run (a side load when it lasts to the
  end; :func:`side_load` picks its direction), applied by :class:`PushedArm`.

The arm's parameters, imperfections and measured behaviour: ``docs/plant.md``.
Constructing a plant imports MuJoCo (the ``sim`` extra); importing this module does not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, cast

import numpy as np

from koopmpc._validation import positive_float
from koopmpc.errors import KoopmpcError
from koopmpc.plants.helical_arm import HelicalArm
from koopmpc.plants.parameters import N_SEGMENTS, ArmParameters

__all__ = ["DEFAULT_DROPOUT", "ArmSpec", "Push", "PushedArm", "side_load"]

#: Fraction of marker readings lost per sample in the closed-loop trials (:attr:`ArmSpec.dropout`).
DEFAULT_DROPOUT = 0.1


@dataclass(frozen=True)
class Push:
    """A force on the arm's tip during part of a run.

    Attributes
    ----------
    force_N : tuple of float
        World-frame force (N) on the last segment, e.g. ``(0.1, 0, 0)`` sideways.
    start_s : float
        When it starts (s after the plant's reset).
    duration_s : float
        How long it lasts (``inf``: to the end, a constant side load).
    """

    force_N: tuple[float, float, float] = (0.1, 0.0, 0.0)
    start_s: float = 10.0
    duration_s: float = math.inf

    def active(self, t_s: float) -> bool:
        """Whether the push acts at time ``t_s`` (s after the reset)."""
        return self.start_s <= t_s < self.start_s + self.duration_s


class PushedArm:
    """A :class:`~koopmpc.plants.HelicalArm` whose tip is pushed by a :class:`Push`.

    Forwards every attribute of the arm; :meth:`step` sets MuJoCo's applied force on the last
    segment (world frame, at the body's origin) for the sample.
    """

    def __init__(self, arm: HelicalArm, push: Push) -> None:
        import mujoco  # the sim extra (the arm itself already needed it)

        self._arm = arm
        self.push = push
        self._body = mujoco.mj_name2id(arm.model, mujoco.mjtObj.mjOBJ_BODY, f"seg{N_SEGMENTS - 1}")
        if self._body < 0:
            raise KoopmpcError(f"the arm has no body 'seg{N_SEGMENTS - 1}' to push")
        self._k = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._arm, name)

    @property
    def dt(self) -> float:
        """Sample period of the arm (s)."""
        return self._arm.dt

    def reset(self, *args: Any, **kwargs: Any) -> np.ndarray:
        """Reset the arm and the push's clock."""
        self._k = 0
        self._arm.data.xfrc_applied[self._body] = 0.0
        return self._arm.reset(*args, **kwargs)

    def step(self, u: Any) -> np.ndarray:
        """Hold ``u`` for one sample, the push applied while it is active."""
        on = self.push.active(self._k * self._arm.dt)
        self._arm.data.xfrc_applied[self._body, :3] = np.asarray(self.push.force_N, dtype=float) if on else 0.0
        self._k += 1
        return self._arm.step(u)


@dataclass(frozen=True, repr=False)
class ArmSpec:
    """Picklable recipe of a simulated arm: calling it returns a fresh plant.

    Two plants from one spec given the same commands produce bit-identical data (same seed,
    same build), so a plan computed on one can be played on another.

    Attributes
    ----------
    seed : int
        Seed of the plant's noise (markers, lost readings, supply fluctuation).
    marker_noise_mm : float
        Standard deviation of the marker noise (mm).
    dropout : float
        Probability that a marker is lost in a sample (default :data:`DEFAULT_DROPOUT`, the
        closed-loop trials'; the open-loop pose study uses 0).
    tip_mass_kg, muscle_gain_factor : float, optional
        Physical changes from the nominal :class:`~koopmpc.plants.ArmParameters` (the
        mismatched arm: 0.05 kg instead of 0.04, muscles at 0.85 of their strength).
    push : Push, optional
        A force on the tip (the plant is then a :class:`PushedArm`).
    overrides : tuple of (name, value)
        Further :class:`~koopmpc.plants.ArmParameters` changes (e.g. ``(("valve_play", 0.0),)``:
        an imperfection switched off).

    Examples
    --------
    >>> import pickle
    >>> spec = ArmSpec.mismatched(seed=3, overrides=(("valve_play", 0.0),))
    >>> pickle.loads(pickle.dumps(spec)) == spec, spec.label, spec.parameters().tip_mass_kg
    (True, 'mismatched', 0.05)
    """

    seed: int = 0
    marker_noise_mm: float = 0.1
    dropout: float = DEFAULT_DROPOUT
    tip_mass_kg: float | None = None
    muscle_gain_factor: float | None = None
    push: Push | None = None
    overrides: tuple[tuple[str, float], ...] = ()

    def __repr__(self) -> str:
        """The fields that differ from the defaults, e.g. ``ArmSpec(seed=101, dropout=0.0)``."""
        changed = (f"{f.name}={getattr(self, f.name)!r}" for f in fields(self) if getattr(self, f.name) != f.default)
        return f"{type(self).__name__}({', '.join(changed)})"

    @classmethod
    def mismatched(cls, seed: int = 0, **kwargs: Any) -> ArmSpec:
        """The arm with a 50 g tip mass and muscles 15% weaker than in training (:meth:`ArmParameters.mismatched`)."""
        ref = ArmParameters.mismatched()
        return cls(seed=seed, tip_mass_kg=ref.tip_mass_kg, muscle_gain_factor=ref.muscle_gain_factor, **kwargs)

    @property
    def is_mismatched(self) -> bool:
        """Whether the physics differ from the nominal arm."""
        return self.tip_mass_kg is not None or self.muscle_gain_factor is not None

    @property
    def label(self) -> str:
        """``"nominal"`` or ``"mismatched"`` (``"+push"`` with a push)."""
        return ("mismatched" if self.is_mismatched else "nominal") + ("+push" if self.push else "")

    def parameters(self) -> ArmParameters:
        """The :class:`~koopmpc.plants.ArmParameters` of this arm."""
        changes: dict[str, Any] = {k: v for k, v in (("tip_mass_kg", self.tip_mass_kg),
                                     ("muscle_gain_factor", self.muscle_gain_factor)) if v is not None}
        changes.update(dict(self.overrides))
        return ArmParameters(**changes)

    def rest_markers_mm(self) -> np.ndarray:
        """The true (noise-free) markers of a fresh arm of this spec after its reset, shape (45,), mm."""
        arm = self()
        arm.reset()
        return np.array(arm.markers_mm, dtype=float)

    def __call__(self) -> HelicalArm | PushedArm:
        arm = HelicalArm(seed=self.seed, marker_noise_mm=self.marker_noise_mm, dropout=self.dropout,
                         params=self.parameters())
        return arm if self.push is None else PushedArm(arm, self.push)


def side_load(rest_y: np.ndarray, target_y: np.ndarray, magnitude_N: float = 0.1) -> tuple[float, float, float]:
    """A horizontal force (N) on the tip at right angles to its displacement from rest to the target.

    Parameters
    ----------
    rest_y, target_y : numpy.ndarray of shape (p,)
        Marker coordinates (mm) at rest and at the target; the last three are the tip's.
    magnitude_N : float
        Size of the force (N).

    Returns
    -------
    tuple of float
        The force ``(fx, fy, 0)`` (N), along +x when the tip does not move sideways.
    """
    d = (np.asarray(target_y, dtype=float) - np.asarray(rest_y, dtype=float))[-3:]
    side = np.array([-d[1], d[0], 0.0])
    norm = float(np.linalg.norm(side))
    side = np.array([1.0, 0.0, 0.0]) if norm < 1e-9 else side / norm
    force = tuple(float(v) for v in positive_float(magnitude_N, "magnitude_N") * side)
    return cast(tuple[float, float, float], force)  # (side has 3 entries)
