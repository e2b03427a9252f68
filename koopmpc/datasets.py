"""Datasets from the simulated arm: the paper's training data, step responses, settled poses.

:func:`paper_dataset` records the paper's 30 minutes of training data in its two input
regimes (``koopmpc.signals``), half the time each, as two episodes: the smooth Gaussian-sum
regime first, then the random-step regime. The arm is reset to rest between them, so each
episode starts from the same known state and neither depends on where the other ended.
:func:`train_verify_split` then cuts every episode in half: the first halves train, the
second halves verify (paper: "The model was trained on half the data, while the other half
was used for reconstruction").

Needs the ``sim`` extra (MuJoCo).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np

from koopmpc._memory import check_allocation
from koopmpc._validation import positive_float, positive_int
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError, ModelFileError
from koopmpc.plants.helical_arm import HelicalArm
from koopmpc.plants.parameters import N_MUSCLES, PLANT_VERSION, SAMPLE_PERIOD_S, ArmParameters
from koopmpc.signals import DUTY_BOUNDS, gaussian_sum, random_steps

__all__ = [
    "Pose",
    "StepResponse",
    "paper_dataset",
    "settled_pose",
    "single_muscle_poses",
    "step_response",
    "train_verify_split",
]

#: Version of the recipe in :func:`paper_dataset`; part of the cache key.
DATASET_RECIPE_VERSION = "1"
#: Samples simulated per progress-bar update.
_CHUNK = 900


def _derived_seeds(seed: int, n: int) -> list[int]:
    """``n`` independent integer seeds derived from ``seed`` (stable across runs and platforms)."""
    return [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(n)]


def _cache_key(record: dict) -> str:
    text = json.dumps(record, sort_keys=True, default=list)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def paper_dataset(
    duration_s: float = 1800.0,
    *,
    marker_noise_mm: float = 0.1,
    seed: int = 0,
    params: ArmParameters | None = None,
    cache_dir: str | Path | None = None,
    progress: bool = True,
    dropout: float = 0.0,
    n_gaussians: int = 150,
    width_s: tuple[float, float] = (1.0, 5.0),
    hold_s: tuple[float, float] = (2.0, 6.0),
    bounds: tuple[float, float] = DUTY_BOUNDS,
) -> Dataset:
    """Simulate the paper's training data: two episodes, Gaussian-sum then random-step inputs.

    Parameters
    ----------
    duration_s : float
        Total simulated time in seconds (paper: 30 min = 1800 s, i.e. 54,000 samples); each
        regime gets half, as its own episode starting from rest.
    marker_noise_mm : float
        Marker noise standard deviation (mm).
    seed : int
        Seeds the two input signals and the arm (supply fluctuation, noise, dropout).
    params : ArmParameters, optional
        The arm's physics (default ``ArmParameters()``, imperfections on).
    cache_dir : str or Path, optional
        If given, the dataset is read from / written to an NPZ file there, keyed by a hash of
        every argument, every physical parameter, the plant and recipe versions and the
        MuJoCo version.
    progress : bool
        Show a tqdm progress bar while simulating.
    dropout : float
        Marker dropout probability per sample.
    n_gaussians, width_s : see :func:`koopmpc.signals.gaussian_sum`
    hold_s : see :func:`koopmpc.signals.random_steps`
    bounds : (float, float)
        Duty-cycle range of both input signals.

    Returns
    -------
    Dataset
        Two episodes of ``round(duration_s / 2 * 30)`` samples each, ``y`` (T, 45) in mm,
        ``u`` (T, 3) inlet duty cycles (exhausts ``1 - u``), ``dt = 1/30`` s.
    """
    duration_s = positive_float(duration_s, "duration_s")
    seed = positive_int(seed, "seed", minimum=0)
    params = params or ArmParameters()
    half = duration_s / 2.0 / SAMPLE_PERIOD_S  # samples per regime (inf for absurd durations)
    # inputs, markers and their copies while joining chunks: about 3 (3 + 45) floats per sample
    check_allocation(2.0 * half * 3 * (N_MUSCLES + 45) * 8, f"simulating {duration_s:g} s of arm data",
                     "choose a shorter duration")
    n_half = round(half)
    if n_half < 2:
        raise KoopmpcError(f"duration_s must give at least 2 samples per regime, got {duration_s} s")
    record = {
        "recipe": "paper_dataset",
        "recipe_version": DATASET_RECIPE_VERSION,
        "plant_version": PLANT_VERSION,
        "mujoco": _mujoco_version(),
        "samples_per_regime": n_half,
        "marker_noise_mm": float(marker_noise_mm),
        "dropout": float(dropout),
        "seed": int(seed),
        "params": params.as_dict(),
        "n_gaussians": int(n_gaussians),
        "width_s": [float(w) for w in width_s],
        "hold_s": [float(h) for h in hold_s],
        "bounds": [float(b) for b in bounds],
    }
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"paper_dataset_{_cache_key(record)}.npz"
        if path.is_file():
            try:
                return Dataset.load(path)
            except ModelFileError:
                pass  # a corrupt or stale file: simulate again and overwrite it
    gauss_seed, steps_seed, arm_seed = _derived_seeds(int(seed), 3)
    inputs = [
        gaussian_sum(n_half, N_MUSCLES, n_gaussians, bounds, gauss_seed, width_s=width_s, dt=SAMPLE_PERIOD_S),
        random_steps(n_half, N_MUSCLES, bounds, hold_s, SAMPLE_PERIOD_S, steps_seed),
    ]
    arm = HelicalArm(seed=arm_seed, marker_noise_mm=marker_noise_mm, dropout=dropout, params=params)
    episodes = []
    from tqdm.auto import tqdm

    with tqdm(total=2 * n_half, unit="sample", desc="simulating arm", disable=not progress) as bar:
        for U in inputs:
            arm.reset()
            chunks = []
            # successive runs join seamlessly (each starts from the last measurement)
            for start in range(0, n_half, _CHUNK):
                chunks.append(arm.run(U[start : start + _CHUNK]))
                bar.update(chunks[-1].n_samples)
            y = np.concatenate([c.y for c in chunks])
            episodes.append(Dataset(y, U, SAMPLE_PERIOD_S, output_names=arm.output_names,
                                    input_names=[f"u{j}" for j in range(N_MUSCLES)]))
    data = Dataset.concat(episodes)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        data.save(path)  # atomic: concurrent readers see the old file or the whole new one
    return data


def _mujoco_version() -> str:
    try:
        return metadata.version("mujoco")
    except metadata.PackageNotFoundError:  # pragma: no cover - HelicalArm will say what is missing
        return "missing"


def train_verify_split(data: Dataset, fraction: float = 0.5) -> tuple[Dataset, Dataset]:
    """Split every episode (regime) in time: the first ``fraction`` trains, the rest verifies.

    Returns
    -------
    train, verify : Dataset
        Each holds one piece of every episode of ``data``.
    """
    return data.split(fraction, per_episode=True)


# ---------------------------------------------------------------------------- step responses
@dataclass(frozen=True)
class StepResponse:
    """A recorded step of one muscle's command, with the true tip trajectory and pressures.

    Attributes
    ----------
    t_s : numpy.ndarray of shape (T,)
        Time (s); the step happens at ``t_s[step_index]``.
    u : numpy.ndarray of shape (T, 3)
        Inlet commands.
    y : numpy.ndarray of shape (T, 45)
        Measured markers (mm).
    tip_position_mm : numpy.ndarray of shape (T, 3)
        True tip position (axis at s = L).
    pressures_kpa : numpy.ndarray of shape (T, 3)
    muscle : int
    step_index : int
    """

    t_s: np.ndarray
    u: np.ndarray
    y: np.ndarray
    tip_position_mm: np.ndarray
    pressures_kpa: np.ndarray
    muscle: int
    step_index: int

    @property
    def final_displacement_mm(self) -> np.ndarray:
        """Tip displacement (3,) from before the step to the end (mean of the last 0.5 s)."""
        tail = max(1, round(0.5 / SAMPLE_PERIOD_S))
        return self.tip_position_mm[-tail:].mean(axis=0) - self.tip_position_mm[self.step_index]

    @property
    def _progress(self) -> np.ndarray:
        """Tip motion after the step projected on the final displacement, as a fraction of it."""
        final = self.final_displacement_mm
        norm = float(np.linalg.norm(final))
        if norm == 0.0:
            return np.zeros(self.t_s.size - self.step_index)
        moved = self.tip_position_mm[self.step_index :] - self.tip_position_mm[self.step_index]
        return moved @ final / norm**2

    @property
    def overshoot(self) -> float:
        """Peak motion past the final displacement, along it, as a fraction (0.47 = 47%)."""
        return float(self._progress.max() - 1.0)

    def settling_time_s(self, tolerance: float = 0.02) -> float:
        """Time after the step until the tip stays within ``tolerance`` of the final move's size."""
        final = self.final_displacement_mm
        moved = self.tip_position_mm[self.step_index :] - self.tip_position_mm[self.step_index]
        err = np.linalg.norm(moved - final, axis=1)
        outside = np.flatnonzero(err > tolerance * np.linalg.norm(final))
        return 0.0 if outside.size == 0 else float((outside[-1] + 1) * SAMPLE_PERIOD_S)

    @property
    def ringing_hz(self) -> float:
        """Frequency (Hz) of the tip's oscillation about its final position after the step.

        From the crossings of the final value during the first 3 s after the step (a cycle
        has two crossings); NaN if there are fewer than three.
        """
        residual = self._progress[: round(3.0 / SAMPLE_PERIOD_S)] - 1.0
        crossings = np.flatnonzero(np.diff(np.sign(residual)) != 0)
        if crossings.size < 3:
            return float("nan")
        cycles = (crossings.size - 1) / 2.0
        return float(cycles / ((crossings[-1] - crossings[0]) * SAMPLE_PERIOD_S))


def _held(base: float | Sequence[float], muscle: int, value: float) -> np.ndarray:
    u = np.broadcast_to(np.asarray(base, float), (N_MUSCLES,)).copy()
    u[muscle] = value
    return u


def step_response(
    arm: HelicalArm,
    muscle: int,
    *,
    start: float = 0.3,
    end: float = 0.85,
    base: float | Sequence[float] = 0.3,
    settle_s: float = 0.0,
    before_s: float = 0.5,
    after_s: float = 6.0,
) -> StepResponse:
    """Reset ``arm``, hold ``start`` on ``muscle``, then step it to ``end``; record the response.

    Parameters
    ----------
    arm : HelicalArm
        The arm (it is reset; its random streams continue).
    muscle : int
        Which muscle steps (0, 1 or 2).
    start, end : float
        Command of that muscle before and after the step (duty cycle).
    base : float or sequence of 3 floats
        Commands of the other muscles, held throughout.
    settle_s : float
        Unrecorded time at ``start`` before the recording begins (needed when ``start`` is not
        the rest command, e.g. for a release step).
    before_s, after_s : float
        Recorded time before and after the step (s).

    Returns
    -------
    StepResponse
    """
    if muscle not in range(N_MUSCLES):
        raise KoopmpcError(f"muscle must be 0, 1 or 2, got {muscle!r}")
    n_settle = round(settle_s / SAMPLE_PERIOD_S)
    n_before = max(1, round(before_s / SAMPLE_PERIOD_S))
    n_after = max(2, round(after_s / SAMPLE_PERIOD_S))
    arm.reset()
    if n_settle:
        arm.run(np.tile(_held(base, muscle, start), (n_settle, 1)))
    U = np.vstack([np.tile(_held(base, muscle, start), (n_before, 1)),
                   np.tile(_held(base, muscle, end), (n_after, 1))])
    data, states = arm.run_with_states(U)
    return StepResponse(
        t_s=np.arange(U.shape[0]) * SAMPLE_PERIOD_S,
        u=U,
        y=data.y,
        tip_position_mm=states["tip_position_mm"],
        pressures_kpa=states["pressures_kpa"],
        muscle=int(muscle),
        step_index=n_before,
    )


# ---------------------------------------------------------------------------- settled poses
@dataclass(frozen=True)
class Pose:
    """The arm's settled shape under a constant command (true, noise-free values)."""

    u: np.ndarray
    markers_mm: np.ndarray
    tip_position_mm: np.ndarray
    tip_bend_deg: float
    tip_twist_deg: float
    pressures_kpa: np.ndarray


def settled_pose(
    arm: HelicalArm, u: Sequence[float] | np.ndarray, *, settle_s: float = 8.0, reset: bool = True
) -> Pose:
    """Hold ``u`` for ``settle_s`` seconds (from rest if ``reset``) and return the pose reached."""
    if reset:
        arm.reset()
    n = max(1, round(settle_s / SAMPLE_PERIOD_S))
    arm.run(np.tile(np.asarray(u, float), (n, 1)))
    return Pose(
        u=np.asarray(u, float).copy(),
        markers_mm=arm.markers_mm,
        tip_position_mm=arm.tip_position_mm,
        tip_bend_deg=arm.tip_bend_deg,
        tip_twist_deg=arm.tip_twist_deg,
        pressures_kpa=arm.pressures_kpa,
    )


def single_muscle_poses(
    arm: HelicalArm | None = None,
    *,
    level: float = 0.85,
    rest: float = 0.3,
    settle_s: float = 8.0,
    include_all: bool = True,
    params: ArmParameters | None = None,
    seed: int = 0,
) -> dict[str, Pose]:
    """The rest pose, each muscle alone at ``level``, and (optionally) all muscles at ``level``.

    Parameters
    ----------
    arm : HelicalArm, optional
        The arm to use; by default a noise-free ``HelicalArm(seed, params=params)``.
    level, rest : float
        Command of the active muscle(s) and of the others.
    settle_s : float
        Holding time per pose (s); the step response settles to 2% in ~3 s.

    Returns
    -------
    dict of str to Pose
        Keys ``"rest"``, ``"muscle 0"``, ``"muscle 1"``, ``"muscle 2"`` and ``"all muscles"``.
    """
    if arm is None:
        arm = HelicalArm(seed=seed, marker_noise_mm=0.0, params=params)
    poses = {"rest": settled_pose(arm, [rest] * N_MUSCLES, settle_s=settle_s)}
    for j in range(N_MUSCLES):
        poses[f"muscle {j}"] = settled_pose(arm, _held(rest, j, level), settle_s=settle_s)
    if include_all:
        poses["all muscles"] = settled_pose(arm, [level] * N_MUSCLES, settle_s=settle_s)
    return poses
