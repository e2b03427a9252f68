"""Physical constants of the simulated helical inertial soft arm (``docs/plant.md``), in one dataclass.

The defaults are the parameter set of ``docs/plant.md``; :meth:`ArmParameters.clean` switches
the three imperfections off and :meth:`ArmParameters.mismatched` builds a plausibly wrong arm for
robustness studies. The segment count and the integration step are part of the plant's
definition (``docs/plant.md``, "Sampling and integration"), so they are module constants, not fields.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from koopmpc.errors import KoopmpcError

#: Version of the plant's definition; part of every dataset cache key. Bump when the physics change.
PLANT_VERSION = "1"

#: Number of rigid segments (each with a joint of two bending hinges and one twisting hinge).
N_SEGMENTS = 15
#: Number of muscles (spatial tendons).
N_MUSCLES = 3
#: Markers (LEDs) per muscle, at s = L/5 ... L.
MARKERS_PER_MUSCLE = 5
#: Sample period of the measurements and valve commands, seconds (30 Hz).
SAMPLE_PERIOD_S = 1.0 / 30.0
#: MuJoCo Euler substeps per sample (time step 1/300 s).
SUBSTEPS = 10


@dataclass(frozen=True)
class ArmParameters:
    """Every physical constant of the arm; SI units unless the name says otherwise.

    Geometry and masses
    -------------------
    length_m : float
        Arm length L (m); the paper gives none, 0.5 m is an assumption.
    body_radius_m : float
        Radius of the arm body (m).
    segment_mass_kg : float
        Mass of each of the 15 segments (kg).
    tip_mass_kg, tip_radius_m, tip_height_m : float
        The inertial tip mass, a cylinder just below the last segment (kg, m, m).
    gravity_m_s2 : float
        Gravity (m/s^2), acting along -z, the direction in which the arm hangs.

    Hinges (per joint, two bending and one twisting)
    ------------------------------------------------
    bending_stiffness_Nm2 : float
        Bending stiffness EI (N m^2); each hinge gets EI / segment length (N m/rad).
    twisting_stiffness_Nm2 : float
        Twisting stiffness GJ (N m^2); each hinge gets GJ / segment length (N m/rad).
    damping_time_s : float
        Stiffness-proportional damping: damping = damping_time_s * stiffness (N m s/rad).
    armature_kgm2 : float
        Added joint inertia for numerical robustness (kg m^2).

    Muscles (helical spatial tendons)
    ---------------------------------
    tendon_radius_m : float
        Distance of the tendon path from the arm axis (m): body radius + muscle radius.
    marker_radius_m : float
        Distance of the LED markers from the axis (m), on the muscle surface.
    muscle_phi0_deg, muscle_dphi_deg : tuple of 3 float
        Angular position of each muscle at the base and its helical offset from base to tip (deg):
        ``phi_j(s) = phi0_j + dphi_j * s / L``.
    muscle_gain_N_per_kPa : float
        Tension per unit pressure at zero contraction (N/kPa).
    max_contraction : float
        Contraction (rest length - length) / rest length at which the pressure term vanishes.
    pretension_N : float
        Tension at zero pressure (N).
    muscle_damping_Ns_per_m : float
        Extra tension per lengthening rate (N s/m).
    max_tension_N : float
        Upper clamp of the tension (N); the lower clamp is 0 (muscles only pull).
    muscle_gain_factor : float
        Multiplies ``muscle_gain_N_per_kPa`` (1 for the nominal arm; < 1 for a weaker one).

    Valves and pressure (``dp/dt = a(u) (ps - p) - b(v) (p - pv)``)
    -------------------------------------------------------------
    supply_kpa, vacuum_kpa : float
        Supply pressure ps and exhaust vacuum pv (kPa, gauge).
    inlet_coefficient_per_s, exhaust_coefficient_per_s, valve_exponent : float
        ``a(u) = inlet_coefficient * u ** valve_exponent`` and likewise ``b(v)`` (1/s).
    duty_min, duty_max : float
        The valves' active region; duty cycles are clipped into it (physics, not an error).

    Imperfections (set each to 0 for the clean arm)
    -----------------------------------------------
    valve_play : float
        Half-width of the play (backlash) operator on every duty cycle (duty units):
        ``u_eff = clip(u_eff, u - play, u + play)``.
    supply_std_kpa : float
        Standard deviation of the Ornstein-Uhlenbeck fluctuation of the supply pressure (kPa).
    supply_correlation_s : float
        Correlation time of that fluctuation (s).
    creep : float
        Muscle creep: the force gain is multiplied by ``1 - creep * c / supply_kpa``, where ``c``
        is the muscle pressure low-passed with ``creep_time_s``.
    creep_time_s : float
        Time constant of the creep low-pass (s).
    """

    # geometry and masses
    length_m: float = 0.50
    body_radius_m: float = 0.010
    segment_mass_kg: float = 0.0008
    tip_mass_kg: float = 0.040
    tip_radius_m: float = 0.015
    tip_height_m: float = 0.020
    gravity_m_s2: float = 9.81
    # hinges
    bending_stiffness_Nm2: float = 0.26
    twisting_stiffness_Nm2: float = 0.015
    damping_time_s: float = 0.017
    armature_kgm2: float = 2e-7
    # muscles
    tendon_radius_m: float = 0.01625
    marker_radius_m: float = 0.0225
    muscle_phi0_deg: tuple[float, float, float] = (90.0, 210.0, 330.0)
    muscle_dphi_deg: tuple[float, float, float] = (20.0, -30.0, 50.0)
    muscle_gain_N_per_kPa: float = 0.18
    max_contraction: float = 0.25
    pretension_N: float = 1.0
    muscle_damping_Ns_per_m: float = 0.5
    max_tension_N: float = 40.0
    muscle_gain_factor: float = 1.0
    # valves and pressure
    supply_kpa: float = 240.0
    vacuum_kpa: float = -60.0
    inlet_coefficient_per_s: float = 12.98
    exhaust_coefficient_per_s: float = 17.8
    valve_exponent: float = 1.262
    duty_min: float = 0.30
    duty_max: float = 0.85
    # imperfections
    valve_play: float = 0.04
    supply_std_kpa: float = 3.0
    supply_correlation_s: float = 1.0
    creep: float = 0.15
    creep_time_s: float = 20.0

    def __post_init__(self) -> None:
        positive = [
            "length_m", "body_radius_m", "segment_mass_kg", "tip_radius_m", "tip_height_m",
            "bending_stiffness_Nm2", "twisting_stiffness_Nm2", "armature_kgm2", "tendon_radius_m",
            "marker_radius_m", "muscle_gain_N_per_kPa", "max_contraction", "max_tension_N",
            "muscle_gain_factor", "supply_kpa", "inlet_coefficient_per_s", "exhaust_coefficient_per_s",
            "valve_exponent", "supply_correlation_s", "creep_time_s",
        ]
        non_negative = [
            "tip_mass_kg", "gravity_m_s2", "damping_time_s", "pretension_N", "muscle_damping_Ns_per_m",
            "valve_play", "supply_std_kpa", "creep",
        ]
        for name in positive + non_negative:
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise KoopmpcError(f"ArmParameters.{name} must be a finite number, got {value!r}")
            if name in positive and value <= 0:
                raise KoopmpcError(f"ArmParameters.{name} must be > 0, got {value}")
            if value < 0:
                raise KoopmpcError(f"ArmParameters.{name} must be >= 0, got {value}")
        for name in ("muscle_phi0_deg", "muscle_dphi_deg"):
            value = getattr(self, name)
            if len(value) != N_MUSCLES or not all(math.isfinite(float(v)) for v in value):
                raise KoopmpcError(f"ArmParameters.{name} must hold {N_MUSCLES} finite angles, got {value!r}")
            object.__setattr__(self, name, tuple(float(v) for v in value))
        if not 0.0 < self.duty_min < self.duty_max <= 1.0:
            raise KoopmpcError(
                f"ArmParameters needs 0 < duty_min < duty_max <= 1, got {self.duty_min}, {self.duty_max}"
            )
        if self.vacuum_kpa >= self.supply_kpa:
            raise KoopmpcError(
                f"ArmParameters.vacuum_kpa ({self.vacuum_kpa}) must be below supply_kpa ({self.supply_kpa})"
            )
        if self.creep >= 1.0:
            raise KoopmpcError(f"ArmParameters.creep must be < 1, got {self.creep}")

    # ------------------------------------------------------------------ constructors
    @classmethod
    def clean(cls, **overrides: float) -> ArmParameters:
        """The arm without imperfections: no valve play, constant supply, no creep."""
        base = {"valve_play": 0.0, "supply_std_kpa": 0.0, "creep": 0.0}
        base.update(overrides)
        return cls(**base)  # type: ignore[arg-type]

    @classmethod
    def mismatched(
        cls, tip_mass_kg: float = 0.05, muscle_gain_factor: float = 0.85, **overrides: float
    ) -> ArmParameters:
        """A deliberately different arm (heavier tip, weaker muscles) for robustness studies."""
        return cls(tip_mass_kg=tip_mass_kg, muscle_gain_factor=muscle_gain_factor, **overrides)  # type: ignore[arg-type]

    def replace(self, **changes: float) -> ArmParameters:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]

    def as_dict(self) -> dict[str, float | tuple[float, ...]]:
        """All fields as a plain dict (for hashing and records)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    # ------------------------------------------------------------------ derived quantities
    @property
    def segment_length_m(self) -> float:
        """Length of one segment (m)."""
        return self.length_m / N_SEGMENTS

    @property
    def bending_hinge_stiffness(self) -> float:
        """Stiffness of one bending hinge, EI / segment length (N m/rad)."""
        return self.bending_stiffness_Nm2 / self.segment_length_m

    @property
    def twisting_hinge_stiffness(self) -> float:
        """Stiffness of one twisting hinge, GJ / segment length (N m/rad)."""
        return self.twisting_stiffness_Nm2 / self.segment_length_m

    def muscle_angle_rad(self, muscle: int, s_m: float) -> float:
        """Angular position ``phi_j(s) = phi0_j + dphi_j s / L`` of muscle ``j`` at arc length ``s`` (rad)."""
        phi = self.muscle_phi0_deg[muscle] + self.muscle_dphi_deg[muscle] * s_m / self.length_m
        return math.radians(phi)
