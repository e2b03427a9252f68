"""The simulated helical inertial soft arm (``docs/plant.md``): MuJoCo physics, valves, markers.

One 30 Hz sample: the valve commands pass the valves' active region and their play, the
pressure ODE ``dp/dt = a(u) (ps - p) - b(v) (p - pv)`` is solved exactly over the sample by
MuJoCo's ``filterexact`` activation (control ``p_inf``, time constant ``1 / (a + b)``), and
MuJoCo advances 10 Euler substeps of 1/300 s in one call; then the slow imperfections (supply
fluctuation, muscle creep) are updated and the 15 markers are measured.

Outputs ``y`` (45,) are marker-major: ``y[3 k : 3 k + 3]`` is marker ``k``'s (x, y, z) in mm in
the base frame (origin at the base, z up; the arm hangs along -z). Marker ``k = 5 * muscle +
level`` sits on muscle ``muscle`` at arc length ``(level + 1) L / 5``; see :attr:`HelicalArm.marker_layout`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from koopmpc._validation import as_array
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError, require
from koopmpc.plants.mjcf import actuator_gain as _actuator_gain
from koopmpc.plants.mjcf import arm_mjcf, marker_layout, tendon_rest_lengths_m
from koopmpc.plants.parameters import (
    MARKERS_PER_MUSCLE,
    N_MUSCLES,
    N_SEGMENTS,
    SAMPLE_PERIOD_S,
    SUBSTEPS,
    ArmParameters,
)

_N_MARKERS = N_MUSCLES * MARKERS_PER_MUSCLE
_AXES = ("x", "y", "z")
#: Simulated time (s) the arm settles at rest when its rest state is first computed, and the
#: factor on the joint damping meanwhile (5x: every mode decays below 1e-12 in 5 s).
_SETTLE_S = 5.0
_SETTLE_DAMPING_FACTOR = 5.0


class SimulationError(RuntimeError):
    """MuJoCo reported an unstable simulation (bad accelerations, velocities or positions)."""


class HelicalArm:
    """The helical soft arm with three pneumatic muscles, measured by 15 markers at 30 Hz.

    Parameters
    ----------
    seed : int
        Seeds the supply-pressure fluctuation, the marker noise and the marker dropout (three
        independent streams, so switching noise off leaves the physics unchanged). The same
        seed gives bit-identical data on the same build.
    marker_noise_mm : float
        Standard deviation of the Gaussian noise on every marker coordinate (mm), >= 0.
    dropout : float
        Probability that a marker is lost in a sample (all three coordinates NaN), in [0, 1).
    params : ArmParameters, optional
        Physical constants; default ``ArmParameters()`` (imperfections on). Use
        ``ArmParameters.clean()`` for the ideal arm.

    Attributes
    ----------
    dt : float
        Sample period, 1/30 s.
    n_outputs, n_inputs : int
        45 marker coordinates, 3 muscle commands.

    Notes
    -----
    Inputs: ``u`` of shape (3,) are the inlet duty cycles, the exhausts get ``1 - u``; shape (6,)
    gives the three inlets then the three exhausts. Inlets are clipped to
    ``[duty_min, duty_max]`` = [0.3, 0.85] and exhausts to the mirrored ``[1 - duty_max,
    1 - duty_min]`` = [0.15, 0.7], which is where the default coupling keeps them (the
    0 kPa at 0.3 and 200 kPa at 0.85 need the exhaust at 0.7 and 0.15). Clipping is the
    valves' physics, not an error.

    Examples
    --------
    >>> arm = HelicalArm(seed=0)                  # doctest: +SKIP
    >>> y0 = arm.reset()                          # doctest: +SKIP
    >>> y1 = arm.step([0.85, 0.3, 0.3])           # doctest: +SKIP
    >>> data = arm.run(np.full((300, 3), 0.5))    # doctest: +SKIP
    """

    n_outputs: int = 3 * _N_MARKERS
    n_inputs: int = N_MUSCLES
    dt: float = SAMPLE_PERIOD_S

    def __init__(
        self,
        seed: int = 0,
        marker_noise_mm: float = 0.1,
        dropout: float = 0.0,
        params: ArmParameters | None = None,
    ) -> None:
        mujoco = require("mujoco", "sim", "the simulated arm (koopmpc.plants.HelicalArm)")
        self._mj = mujoco
        if params is None:
            params = ArmParameters()
        if not isinstance(params, ArmParameters):
            raise KoopmpcError(f"params must be an ArmParameters, got {type(params).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise KoopmpcError(f"seed must be a non-negative integer, got {seed!r}")
        noise = float(marker_noise_mm)
        if not math.isfinite(noise) or noise < 0:
            raise KoopmpcError(f"marker_noise_mm must be a finite number >= 0, got {marker_noise_mm!r}")
        drop = float(dropout)
        if not 0.0 <= drop < 1.0:
            raise KoopmpcError(f"dropout must lie in [0, 1), got {dropout!r}")
        self.params = params
        self.seed = int(seed)
        self.marker_noise_mm = noise
        self.dropout = drop

        model = mujoco.MjModel.from_xml_string(arm_mjcf(params))
        model.opt.timestep = SAMPLE_PERIOD_S / SUBSTEPS
        self._model = model
        self._data = mujoco.MjData(model)
        name = mujoco.mjtObj
        self._marker_ids = np.array(
            [mujoco.mj_name2id(model, name.mjOBJ_SITE, f"marker{k}") for k in range(_N_MARKERS)]
        )
        self._tip_site = mujoco.mj_name2id(model, name.mjOBJ_SITE, "tip")
        self._tip_body = mujoco.mj_name2id(model, name.mjOBJ_BODY, f"seg{N_SEGMENTS - 1}")
        self._bad_warnings = tuple(
            int(w) for w in (
                mujoco.mjtWarning.mjWARN_BADQACC,
                mujoco.mjtWarning.mjWARN_BADQVEL,
                mujoco.mjtWarning.mjWARN_BADQPOS,
            )
        )
        self._rest_length = tendon_rest_lengths_m(params)
        gains = np.array([_actuator_gain(params, float(lr)) for lr in self._rest_length])
        self._gain0, self._gain1 = gains[:, 0].copy(), gains[:, 1].copy()
        p = params
        self._duty_lo = np.array([p.duty_min] * N_MUSCLES + [1.0 - p.duty_max] * N_MUSCLES)
        self._duty_hi = np.array([p.duty_max] * N_MUSCLES + [1.0 - p.duty_min] * N_MUSCLES)
        self._rest_duty = np.array([p.duty_min] * N_MUSCLES + [1.0 - p.duty_min] * N_MUSCLES)
        self._ou_decay = math.exp(-SAMPLE_PERIOD_S / p.supply_correlation_s)
        self._ou_kick = p.supply_std_kpa * math.sqrt(1.0 - self._ou_decay**2)
        self._creep_alpha = 1.0 - math.exp(-SAMPLE_PERIOD_S / p.creep_time_s)
        self._rest_state: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._is_reset = False
        self._seed_streams(self.seed)
        # dynamic state besides MuJoCo's (set by reset)
        self._duty = self._rest_duty.copy()
        self._supply_dev_kpa = 0.0
        self._creep_kpa = np.zeros(N_MUSCLES)
        self._n_samples = 0
        self._last_y = np.full(self.n_outputs, np.nan)

    # ------------------------------------------------------------------ description
    @property
    def marker_layout(self) -> tuple[tuple[int, int], ...]:
        """``(muscle, level)`` of each marker in output order; marker ``k`` is ``y[3k:3k+3]``."""
        return marker_layout()

    @property
    def output_names(self) -> tuple[str, ...]:
        """Names of the 45 outputs: ``m{muscle}_l{level}_{x|y|z}`` (mm)."""
        return tuple(f"m{j}_l{lv}_{a}" for j, lv in marker_layout() for a in _AXES)

    @property
    def model(self) -> Any:
        """The underlying ``mujoco.MjModel`` (advanced use; the arm rewrites its actuator parameters every sample)."""
        return self._model

    @property
    def data(self) -> Any:
        """The underlying ``mujoco.MjData`` (advanced use, e.g. linearisation; do not step it directly)."""
        return self._data

    def __repr__(self) -> str:
        return (
            f"HelicalArm(seed={self.seed}, marker_noise_mm={self.marker_noise_mm:g}, "
            f"dropout={self.dropout:g}, t={self.time_s:.2f} s)"
        )

    # ------------------------------------------------------------------ life cycle
    def _seed_streams(self, seed: int) -> None:
        supply, noise, drop = np.random.SeedSequence(seed).spawn(3)
        self._rng_supply = np.random.default_rng(supply)
        self._rng_noise = np.random.default_rng(noise)
        self._rng_drop = np.random.default_rng(drop)

    def reset(self, seed: int | None = None) -> np.ndarray:
        """Put the arm at rest (all inlets at ``duty_min``) and return the measurement there.

        Parameters
        ----------
        seed : int, optional
            Reseed the random streams (as if constructed with this seed). By default they
            continue, so successive episodes of one arm differ.

        Returns
        -------
        numpy.ndarray of shape (45,)
            Marker coordinates (mm) at rest, with noise and dropout.
        """
        mj, model, data = self._mj, self._model, self._data
        if seed is not None:
            if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
                raise KoopmpcError(f"seed must be a non-negative integer, got {seed!r}")
            self.seed = int(seed)
            self._seed_streams(self.seed)
        if self._rest_state is None:
            self._rest_state = self._settle_at_rest()
        qpos, qvel, act = self._rest_state
        mj.mj_resetData(model, data)
        data.qpos[:] = qpos
        data.qvel[:] = qvel
        data.act[:] = act
        self._duty = self._rest_duty.copy()
        self._creep_kpa = np.zeros(N_MUSCLES)
        # the supply fluctuation starts in its stationary distribution
        self._supply_dev_kpa = self.params.supply_std_kpa * float(self._rng_supply.standard_normal())
        self._set_valve_parameters()
        mj.mj_forward(model, data)
        self._n_samples = 0
        self._is_reset = True
        self._last_y = self._measure()
        return self._last_y.copy()

    def _settle_at_rest(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Simulate the ideal arm at rest inputs until it is still; its state, a pure function of params."""
        mj, model, data = self._mj, self._model, self._data
        mj.mj_resetData(model, data)
        self._duty = self._rest_duty.copy()
        self._creep_kpa = np.zeros(N_MUSCLES)
        self._supply_dev_kpa = 0.0
        p_inf, _ = self._pressure_target()
        data.act[:] = p_inf
        self._set_valve_parameters()
        n_samples = round(_SETTLE_S / SAMPLE_PERIOD_S)
        # extra joint damping only speeds the decay to the static rest pose (which does not
        # depend on damping); implicit Euler damping stays stable
        damping = model.dof_damping.copy()
        model.dof_damping[:] = _SETTLE_DAMPING_FACTOR * damping
        try:
            mj.mj_step(model, data, nstep=SUBSTEPS * n_samples)
        finally:
            model.dof_damping[:] = damping
        self._check_stable("while settling the arm at rest")
        return data.qpos.copy(), data.qvel.copy(), data.act.copy()

    # ------------------------------------------------------------------ one sample
    def _pressure_target(self) -> tuple[np.ndarray, np.ndarray]:
        """Exact pressure solution for the held duty cycles: ``p_inf`` (kPa) and time constant (s)."""
        p = self.params
        a = p.inlet_coefficient_per_s * self._duty[:N_MUSCLES] ** p.valve_exponent
        b = p.exhaust_coefficient_per_s * self._duty[N_MUSCLES:] ** p.valve_exponent
        supply = p.supply_kpa + self._supply_dev_kpa
        rate = a + b
        return (a * supply + b * p.vacuum_kpa) / rate, 1.0 / rate

    def _set_valve_parameters(self) -> None:
        """Write this sample's pressure target, time constant and creep-reduced gain into MuJoCo."""
        p_inf, tau = self._pressure_target()
        self._data.ctrl[:] = p_inf
        self._model.actuator_dynprm[:, 0] = tau
        if self.params.creep > 0.0:
            scale = 1.0 - self.params.creep * self._creep_kpa / self.params.supply_kpa
            self._model.actuator_gainprm[:, 0] = self._gain0 * scale
            self._model.actuator_gainprm[:, 1] = self._gain1 * scale

    def _apply_command(self, command: np.ndarray) -> None:
        """Clip the six duty cycles into the active region, then pass them through the valve play."""
        duty = np.minimum(np.maximum(command, self._duty_lo), self._duty_hi)
        play = self.params.valve_play
        if play > 0.0:
            # play operator: the effective duty moves only when the command is > play away
            duty = np.minimum(np.maximum(self._duty, duty - play), duty + play)
        self._duty = duty

    def _advance(self, command: np.ndarray) -> None:
        """Hold the (6,) command for one sample and advance the physics and slow states."""
        self._apply_command(command)
        self._set_valve_parameters()
        self._mj.mj_step(self._model, self._data, nstep=SUBSTEPS)
        self._check_stable(f"at sample {self._n_samples + 1}")
        p = self.params
        if p.creep > 0.0:
            self._creep_kpa += self._creep_alpha * (self._data.act - self._creep_kpa)
        if p.supply_std_kpa > 0.0:
            # exact discrete Ornstein-Uhlenbeck update over one sample
            kick = self._ou_kick * float(self._rng_supply.standard_normal())
            self._supply_dev_kpa = self._ou_decay * self._supply_dev_kpa + kick
        self._n_samples += 1

    def _check_stable(self, where: str) -> None:
        warning = self._data.warning
        for w in self._bad_warnings:
            if warning[w].number:
                name = self._mj.mjtWarning(w).name
                raise SimulationError(
                    f"MuJoCo reported {name} {where} (t = {self._data.time:.3f} s): the simulation "
                    "went unstable and MuJoCo reset it; the data would be wrong"
                )

    def _measure(self) -> np.ndarray:
        """Marker coordinates (mm) with noise and dropout, shape (45,)."""
        y = self._data.site_xpos[self._marker_ids].ravel() * 1000.0
        if self.marker_noise_mm > 0.0:
            y += self.marker_noise_mm * self._rng_noise.standard_normal(y.shape[0])
        if self.dropout > 0.0:
            lost = self._rng_drop.random(_N_MARKERS) < self.dropout
            if lost.any():
                y.reshape(_N_MARKERS, 3)[lost] = np.nan
        return y

    def _command(self, u: ArrayLike, name: str) -> np.ndarray:
        arr = as_array(u, name, ndim=1)
        if arr.shape == (N_MUSCLES,):
            return np.concatenate([arr, 1.0 - arr])
        if arr.shape == (2 * N_MUSCLES,):
            return arr
        raise KoopmpcError(
            f"{name} must have shape ({N_MUSCLES},) (inlet duty cycles, exhausts 1 - u) or "
            f"({2 * N_MUSCLES},) (inlets then exhausts), got {arr.shape}"
        )

    def step(self, u: ArrayLike) -> np.ndarray:
        """Hold the valve command ``u`` for one sample; return the measurement after it.

        Parameters
        ----------
        u : array_like of shape (3,) or (6,)
            Inlet duty cycles (exhausts ``1 - u``), or inlets then exhausts. Values outside the
            valves' active region are clipped (physics); NaN or a wrong shape raise.

        Returns
        -------
        numpy.ndarray of shape (45,)
            Marker coordinates (mm), marker-major.

        Raises
        ------
        KoopmpcError
            For a non-finite command or a wrong shape.
        SimulationError
            If MuJoCo reports an unstable simulation.
        """
        command = self._command(u, "u")
        if not self._is_reset:
            self.reset()
        self._advance(command)
        self._last_y = self._measure()
        return self._last_y.copy()

    def run(self, U: ArrayLike) -> Dataset:
        """Apply the inputs ``U`` one sample each, from the current state.

        ``y[t]`` of the result is the measurement taken *before* ``U[t]`` is applied; ``y[0]``
        is the current measurement (the one :meth:`reset` or the last :meth:`step` returned).
        An arm never reset is reset first. Afterwards the arm has applied all of ``U``; the
        measurement after ``U[-1]`` is :attr:`last_measurement`, and becomes ``y[0]`` of the
        next run, so successive runs join seamlessly.

        Parameters
        ----------
        U : array_like of shape (T, 3) or (T, 6)
            Valve commands as in :meth:`step`.

        Returns
        -------
        Dataset
            ``y`` (T, 45) in mm, ``u`` = ``U`` as given, ``dt`` = 1/30 s.
        """
        return self.run_with_states(U, record=False)[0]

    def run_with_states(self, U: ArrayLike, *, record: bool = True) -> tuple[Dataset, dict[str, np.ndarray]]:
        """:meth:`run`, also returning the true internal state at each measurement.

        Returns
        -------
        data : Dataset
            As :meth:`run`.
        states : dict of str to numpy.ndarray
            Rows aligned with ``data.y``: ``"t_s"`` (T,), ``"pressures_kpa"`` (T, 3),
            ``"tip_position_mm"`` (T, 3), ``"markers_mm"`` (T, 45) noise-free,
            ``"joint_angles"`` (T, 45) rad, ``"valve_duty"`` (T, 6) effective duty cycles
            (inlets then exhausts) held *before* the sample, ``"supply_kpa"`` (T,).
            Empty if ``record`` is False.
        """
        arr = as_array(U, "U", ndim=2)
        if arr.shape[0] < 1 or arr.shape[1] not in (N_MUSCLES, 2 * N_MUSCLES):
            raise KoopmpcError(
                f"U must have shape (T, {N_MUSCLES}) or (T, {2 * N_MUSCLES}) with T >= 1, got {arr.shape}"
            )
        commands = np.concatenate([arr, 1.0 - arr], axis=1) if arr.shape[1] == N_MUSCLES else arr
        if not self._is_reset:
            self.reset()
        T = arr.shape[0]
        y = np.empty((T, self.n_outputs))
        states: dict[str, np.ndarray] = {}
        if record:
            keys = {"t_s": (), "pressures_kpa": (3,), "tip_position_mm": (3,), "markers_mm": (45,),
                    "joint_angles": (3 * N_SEGMENTS,), "valve_duty": (6,), "supply_kpa": ()}
            states = {k: np.empty((T, *shape)) for k, shape in keys.items()}
        for t in range(T):
            y[t] = self._last_y
            if record:
                states["t_s"][t] = self.time_s
                states["pressures_kpa"][t] = self._data.act
                states["tip_position_mm"][t] = self._data.site_xpos[self._tip_site] * 1000.0
                states["markers_mm"][t] = self._data.site_xpos[self._marker_ids].ravel() * 1000.0
                states["joint_angles"][t] = self._data.qpos
                states["valve_duty"][t] = self._duty
                states["supply_kpa"][t] = self.params.supply_kpa + self._supply_dev_kpa
            self._advance(commands[t])
            self._last_y = self._measure()
        names = [f"u{j}" for j in range(N_MUSCLES)]
        if arr.shape[1] == 2 * N_MUSCLES:
            names += [f"v{j}" for j in range(N_MUSCLES)]
        data = Dataset(y, arr, self.dt, output_names=self.output_names, input_names=names)
        return data, states

    # ------------------------------------------------------------------ true state
    @property
    def time_s(self) -> float:
        """Time since the last reset (s)."""
        return self._n_samples * SAMPLE_PERIOD_S

    @property
    def last_measurement(self) -> np.ndarray:
        """The most recent measurement (45,), mm (NaN before the first reset)."""
        return self._last_y.copy()

    @property
    def pressures_kpa(self) -> np.ndarray:
        """True muscle pressures (3,), kPa."""
        return self._data.act.copy()

    @property
    def joint_angles(self) -> np.ndarray:
        """Hinge angles (45,), rad: per joint i (base to tip) bend x, bend y, twist."""
        return self._data.qpos.copy()

    @property
    def markers_mm(self) -> np.ndarray:
        """True (noise-free) marker coordinates (45,), mm, in output order."""
        return self._data.site_xpos[self._marker_ids].ravel() * 1000.0

    @property
    def tip_position_mm(self) -> np.ndarray:
        """Position of the arm's axis at its tip (s = L) (3,), mm."""
        return self._data.site_xpos[self._tip_site] * 1000.0

    @property
    def valve_duty(self) -> np.ndarray:
        """Effective duty cycles (6,) after clipping and play: inlets, then exhausts."""
        return self._duty.copy()

    @property
    def tip_bend_deg(self) -> float:
        """Angle between the tip's axis and the vertical (deg)."""
        zz = float(self._data.xmat[self._tip_body][8])
        return math.degrees(math.acos(max(-1.0, min(1.0, zz))))

    @property
    def tip_twist_deg(self) -> float:
        """Twist of the tip about its own axis (deg): the twist part of a swing-twist decomposition."""
        w, _, _, z = (float(c) for c in self._data.xquat[self._tip_body])
        angle = math.degrees(2.0 * math.atan2(z, w))
        return (angle + 180.0) % 360.0 - 180.0

    def state(self) -> dict[str, Any]:
        """Snapshot of the true internal state (copies)."""
        return {
            "time_s": self.time_s,
            "qpos": self._data.qpos.copy(),
            "qvel": self._data.qvel.copy(),
            "pressures_kpa": self.pressures_kpa,
            "valve_duty": self.valve_duty,
            "supply_kpa": self.params.supply_kpa + self._supply_dev_kpa,
            "creep_kpa": self._creep_kpa.copy(),
            "markers_mm": self.markers_mm,
            "tip_position_mm": self.tip_position_mm,
            "tip_bend_deg": self.tip_bend_deg,
            "tip_twist_deg": self.tip_twist_deg,
        }
