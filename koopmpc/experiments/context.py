"""What the studies share: one context, the typed hand-offs between studies, one result type.

:mod:`koopmpc.reproduce` runs the studies in order on one :class:`StudyContext`. What a study
hands to a later one is a typed field of the context, set by the reproduction's step from the
study's return value, so the data flow reads in :mod:`koopmpc.reproduce`:

* the spectrum step's reductions (:func:`~koopmpc.experiments.reduction_study.run_reduction_spectrum`)
  -> :class:`ReducedModels` in :attr:`StudyContext.reduction` (its control models join
  :attr:`StudyContext.models`);
* the open-loop pose study (:func:`~koopmpc.experiments.poses.run_pose_study`) ->
  :class:`OpenLoopPoses` in :attr:`StudyContext.open_loop` (the poses, the arm, the LQR
  settings and plans), read by the closed-loop study;
* the closed-loop study (:func:`~koopmpc.experiments.closed_loop_study.run_closed_loop_study`)
  -> :data:`ClosedLoopByModel` in :attr:`StudyContext.closed_loop_by_model`, read with
  :attr:`StudyContext.reduction` by the trade-off
  (:func:`~koopmpc.experiments.reduction_study.run_tradeoff`).

Each study returns its part of the report as a :class:`StudySection`, added with
:meth:`StudyContext.add`. Parallel work goes through :func:`koopmpc.parallel.run_tasks`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from koopmpc.data import Dataset
from koopmpc.experiments.lqr_poses import PoseRun
from koopmpc.experiments.pose_selection import TargetPose
from koopmpc.model import KoopmanModel
from koopmpc.parallel import Executor
from koopmpc.protocols import Plant

__all__ = [
    "ARM_SEED_OFFSET",
    "ClosedLoopByModel",
    "LQRSettings",
    "OpenLoopPoses",
    "ReducedModels",
    "StudyConfig",
    "StudyContext",
    "StudySection",
]

#: Offset from the reproduction seed to the seed of the arm of the control experiments (the
#: data's arm gets seeds derived from ``seed`` itself, so the experiments see other noise).
ARM_SEED_OFFSET = 101


class StudyConfig(Protocol):
    """The settings the studies read (:class:`koopmpc.reproduce.ReproduceConfig` has them all)."""

    @property
    def seed(self) -> int: ...
    @property
    def marker_noise_mm(self) -> float: ...
    @property
    def control_seconds(self) -> float: ...
    @property
    def quick_mode(self) -> bool: ...
    @property
    def mode_counts(self) -> tuple[int, ...]: ...
    @property
    def n_delays_model(self) -> int: ...


@dataclass(frozen=True)
class LQRSettings:
    """The open-loop pose study's LQR and how its plans were played (paper eq. optControl).

    Attributes
    ----------
    Q_per_mm2, R_per_duty2 : float
        Output and command weights.
    seconds : float
        Length of each plan (s).
    clip, law, target : str
        See :func:`koopmpc.experiments.lqr_poses.run_lqr_pose` and :class:`koopmpc.control.LQR`.
    warmup_steps : int
        Samples held at the rest command before the plan (the model's ``history_length - 1``).
    u_rest : numpy.ndarray of shape (m,)
        The rest command (duty).
    """

    Q_per_mm2: float
    R_per_duty2: float
    seconds: float
    clip: str
    law: str
    target: str
    warmup_steps: int
    u_rest: np.ndarray


@dataclass
class OpenLoopPoses:
    """What the open-loop pose study hands to the closed-loop study.

    Attributes
    ----------
    poses : dict of str to TargetPose
        ``"static"`` and ``"transient"``.
    arm : callable
        Returns a fresh plant (an :class:`~koopmpc.plants.ArmSpec` in the reproduction).
    lqr : LQRSettings
    runs : dict
        pose -> model key -> :class:`~koopmpc.experiments.lqr_poses.PoseRun` (main variant).
    """

    poses: dict[str, TargetPose]
    arm: Callable[[], Plant]
    lqr: LQRSettings
    runs: dict[str, dict[str, PoseRun]]

    @property
    def plans(self) -> dict[str, dict[str, np.ndarray]]:
        """pose -> model key -> commands ``(T, 3)`` sent to the arm (the runs' ``u``)."""
        return {p: {k: r.u for k, r in per.items()} for p, per in self.runs.items()}


@dataclass
class ReducedModels:
    """The spectrum step's reductions, beside the paper's.

    Attributes
    ----------
    models : dict of str to KoopmanModel
        Every reduced model by key (``"35"``, ``"balanced16"``, ``"pod7"``, ...).
    control_models : dict of str to KoopmanModel
        The best method's models, which the control studies run beside the paper's.
    one_step_rmse_mm : dict of str to float
        One-step RMSE on the verification half per key (and ``"full"``).
    n_lift : dict of str to int
        Lifted dimension per key (and ``"full"``).
    """

    models: dict[str, KoopmanModel]
    control_models: dict[str, KoopmanModel]
    one_step_rmse_mm: dict[str, float]
    n_lift: dict[str, int]


#: The closed loop per model key: ``n_lift``, ``steady_state_mm``, ``rms_mm`` (means over poses and
#: arms), ``step_us`` (median estimator + controller time per sample) and the cost's tail.
ClosedLoopByModel = dict[str, dict[str, Any]]


@dataclass
class StudySection:
    """A study's part of the reproduction's ``summary.json`` and ``report.md``.

    Attributes
    ----------
    report : str
        Markdown.
    summary : dict
        Top-level entries of the summary.
    poses : dict
        pose -> entries merged into the summary's ``"poses"``.
    bounds_violations : int
        Commands or valve signals outside their bounds in the study's runs (must be 0).
    """

    report: str
    summary: dict[str, Any] = field(default_factory=dict)
    poses: dict[str, dict[str, Any]] = field(default_factory=dict)
    bounds_violations: int = 0


@dataclass
class StudyContext:
    """The shared state of a reproduction: settings, data, models, where results go, hand-offs.

    Attributes
    ----------
    config : StudyConfig
        Usually a :class:`koopmpc.reproduce.ReproduceConfig`.
    out : Path
        Output folder (figures, CSV, JSON).
    executor : Executor, optional
        Runs the studies' parallel tasks (:func:`koopmpc.parallel.run_tasks`); None: in this process.
    data : dict of str to Dataset
        ``"train"``, ``"verify"`` (marker noise added) and their ``"_clean"`` versions.
    models : dict of str to KoopmanModel
        ``"full"``, the paper's reductions ``str(n)`` and the best method's (``"balanced16"``, ...).
    progress : bool
        Show progress bars.
    summary : dict
        ``summary.json`` being built.
    report : list of str
        The sections of ``report.md``.
    figures : dict of str to str
        Figure key -> path relative to :attr:`out`.
    reduction : ReducedModels, optional
        Set after the spectrum step.
    open_loop : OpenLoopPoses, optional
        Set after the open-loop pose study.
    closed_loop_by_model : ClosedLoopByModel, optional
        Set after the closed-loop study.
    """

    config: StudyConfig
    out: Path
    executor: Executor | None = None
    data: dict[str, Dataset] = field(default_factory=dict)
    models: dict[str, KoopmanModel] = field(default_factory=dict)
    progress: bool = True
    summary: dict[str, Any] = field(default_factory=dict)
    report: list[str] = field(default_factory=list)
    figures: dict[str, str] = field(default_factory=dict)
    reduction: ReducedModels | None = None
    open_loop: OpenLoopPoses | None = None
    closed_loop_by_model: ClosedLoopByModel | None = None

    @property
    def arm_seed(self) -> int:
        """Seed of the control experiments' arm: ``config.seed + ARM_SEED_OFFSET``."""
        return int(self.config.seed) + ARM_SEED_OFFSET

    def figure(self, key: str, path: Path) -> str:
        """Register a figure; returns its path relative to :attr:`out`."""
        rel = str(Path(path).relative_to(self.out))
        self.figures[key] = rel
        return rel

    def add(self, section: StudySection) -> None:
        """Add a study's section to :attr:`summary` and :attr:`report`."""
        poses = self.summary.setdefault("poses", {}) if section.poses else {}
        for pose, entries in section.poses.items():
            poses.setdefault(pose, {}).update(entries)
        self.summary["bounds_violations"] = self.summary.get("bounds_violations", 0) + section.bounds_violations
        self.summary.update(section.summary)
        self.report.append(section.report)
