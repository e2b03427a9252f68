"""Step 6 of :mod:`koopmpc.reproduce`: the closed loop on the simulated arm (beyond the paper).

Every model of the reproduction (full and reduced, every method) runs with the same
:class:`~koopmpc.control.KoopmanController` defaults (:func:`~koopmpc.experiments.closed_loop.arm_controller`)
beside the paper's open-loop LQR plans; an ablation shows what each ingredient contributes, a
second table what bounds the remaining error (the same runs with one imperfection of the arm
switched off at a time, and the best any constant command reaches); a moving target with and
without reference preview; a side load. Why these settings: ``docs/closed_loop.md``.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import minimize

from koopmpc.control.model_check import model_check
from koopmpc.datasets import settled_pose
from koopmpc.errors import NumericalWarning
from koopmpc.estimation.noise import NoiseModel, noise_model
from koopmpc.experiments.closed_loop import (
    ARM_VALVE_PLAY,
    ClosedLoopRun,
    arm_controller,
    replay_open_loop,
    rotating_trajectory,
    run_open_loop_lqr,
    run_pose_controller,
    run_tracking_open_loop,
)
from koopmpc.experiments.closed_loop_report import summarize_and_report
from koopmpc.experiments.context import ClosedLoopByModel, OpenLoopPoses, StudyContext, StudySection
from koopmpc.experiments.lqr_poses import DEFAULT_R_PER_DUTY2, history_length, make_lqr, pose_error_mm
from koopmpc.experiments.model_keys import reduced_model_keys
from koopmpc.experiments.pose_selection import TargetPose, choose_poses
from koopmpc.fit import fit_hdmd
from koopmpc.model import KoopmanModel
from koopmpc.observables import Delays
from koopmpc.parallel import Task, run_tasks
from koopmpc.plants.arm_spec import DEFAULT_DROPOUT, ArmSpec, Push, side_load
from koopmpc.plants.helical_arm import HelicalArm

__all__ = ["run_closed_loop_study"]

#: Command weights (per duty^2) at which the open loop is also run, besides the pose study's.
OPEN_LOOP_R_SENSITIVITY = (1e3, 1e5)
#: A constant side load on the tip (N): a quarter of the tip's weight.
SIDE_LOAD_MAGNITUDE_N = 0.1
#: The previous recipe (before the play model and the rate-weighted form), for the ablation.
PREVIOUS_WEIGHTS = {"R": 3e5, "S": 1e5, "valve_play": 0.0}
#: The moving target also runs with the lifting :func:`koopmpc.selection.select` chooses on the
#: training half (section 9: 8 output and 8 input delays): the recent commands in the lifted state
#: predict the response to moving commands (1 s ahead on the verification half: 4.4 mm against
#: the 10-delay model's 8.3 mm), fitted here on the same training half.
TRACKING_MODEL_KEY = "input_delays"
TRACKING_DELAYS = (8, 8)
#: The command weight of the previous defaults (per duty^2): the ablation's and the tracking's comparison.
PREVIOUS_R = 1e5


@dataclass(frozen=True)
class _Case:
    """One closed-loop configuration: controller keywords that differ from the defaults."""

    name: str
    model_key: str
    options: tuple[tuple[str, Any], ...] = ()
    arm_overrides: tuple[tuple[str, float], ...] = ()
    perfect_markers: bool = False


@dataclass(frozen=True)
class _PoseTask:
    """A case on every (arm, pose), plus the open-loop plans replayed on the same arms (picklable)."""

    case: _Case
    model: KoopmanModel
    noise: NoiseModel
    rest_y: np.ndarray
    poses: tuple[TargetPose, ...]
    arms: tuple[ArmSpec, ...]
    seconds: float
    plans: tuple[tuple[str, np.ndarray], ...] = ()
    lqr_R: float = 10.0
    open_loop: bool = False
    extra_R: tuple[float, ...] = ()
    light: bool = False

    def run(self) -> list[ClosedLoopRun]:
        """Run the task (in a worker process)."""
        return _run_pose_task(self)


def _light(run: ClosedLoopRun) -> ClosedLoopRun:
    """Drop the marker arrays (ablation runs only report numbers)."""
    empty = np.zeros((0, run.y.shape[1] if run.y.ndim == 2 else 0))
    return dataclasses.replace(run, y=empty, y_true=empty, disturbance=None,
                               y_ref=run.y_ref if run.y_ref.ndim == 1 else run.y_ref[-1])


def _arms_for(case: _Case, arms: Sequence[ArmSpec]) -> list[ArmSpec]:
    out = []
    for a in arms:
        a = dataclasses.replace(a, overrides=a.overrides + case.arm_overrides)
        if case.perfect_markers:
            a = dataclasses.replace(a, marker_noise_mm=0.0, dropout=0.0)
        out.append(a)
    return out


def _run_pose_task(task: _PoseTask) -> list[ClosedLoopRun]:
    """Every (arm, pose) of one case with one controller (worker function)."""
    case, model = task.case, task.model
    ctrl = arm_controller(model, task.noise, rest_output=task.rest_y, **dict(case.options))
    runs = []
    for arm in _arms_for(case, task.arms):
        for pose in task.poses:
            run = run_pose_controller(ctrl, arm, pose, task.seconds, name=case.name, model_label=case.model_key)
            run.info["seed"] = arm.seed
            runs.append(_light(run) if task.light else run)
    h = history_length(model)
    if task.open_loop:
        plans, lqr = dict(task.plans), None
        for arm in task.arms:
            for pose in task.poses:
                if pose.name in plans:
                    run = replay_open_loop(plans[pose.name], arm, pose, warmup_steps=h - 1,
                                           model_label=case.model_key, n_lift=int(np.asarray(model.A).shape[0]))
                else:
                    lqr = lqr or make_lqr(model, R=task.lqr_R)
                    run = run_open_loop_lqr(model, arm, pose, task.seconds, controller=lqr, rest_output=task.rest_y,
                                            model_label=case.model_key)
                run.info["seed"] = arm.seed
                runs.append(run)
    for R in task.extra_R:  # the open loop's sensitivity to its command weight
        lqr = make_lqr(model, R=R)
        for arm in task.arms:
            for pose in task.poses:
                run = run_open_loop_lqr(model, arm, pose, task.seconds, controller=lqr, rest_output=task.rest_y,
                                        model_label=case.model_key)
                run.name = f"open_loop_lqr_R={R:g}"
                runs.append(run)
    return runs


@dataclass(frozen=True)
class _TrackingTask:
    """The moving-target experiment (picklable)."""

    models: tuple[tuple[str, KoopmanModel, NoiseModel], ...]
    rest_y: np.ndarray
    arms: tuple[ArmSpec, ...]
    seconds: float
    period_s: float
    lqr_R: float
    extra_R: tuple[float, ...] = ()

    def run(self) -> dict[str, Any]:
        """Run the task (in a worker process)."""
        return _run_tracking_task(self)


def _run_tracking_task(task: _TrackingTask) -> dict[str, Any]:
    traj, u_ff = rotating_trajectory(task.seconds, period_s=task.period_s)
    seconds = (traj.shape[0] - 1) / 30.0
    runs: list[ClosedLoopRun] = []
    for key, model, noise in task.models:
        ctrl = arm_controller(model, noise, rest_output=task.rest_y)
        ctrl_R = arm_controller(model, noise, rest_output=task.rest_y, R=PREVIOUS_R)
        for arm in task.arms:
            for preview, name, c in ((True, "closed_loop_mpc", ctrl), (False, "closed_loop_mpc_no_preview", ctrl),
                                     (True, f"closed_loop_mpc_R={PREVIOUS_R:g}", ctrl_R)):
                run = run_pose_controller(c, arm, traj, seconds, preview=preview, name=name, model_label=key)
                run.pose, run.info["preview"] = "trajectory", preview
                runs.append(run)
            if key == task.models[0][0]:
                for R in (task.lqr_R, *task.extra_R):
                    run = run_tracking_open_loop(model, arm, traj, R=R, rest_output=task.rest_y, model_label=key)
                    run.name = "open_loop_lqr" if R == task.lqr_R else f"open_loop_lqr_R={R:g}"
                    runs.append(run)
                runs.append(run_tracking_open_loop(model, arm, traj, U=u_ff, name="feed_forward", model_label=key))
    for r in runs:
        r.error_mm = pose_error_mm(r.y_true, traj)
    return {"trajectory": traj, "runs": runs}


@dataclass(frozen=True)
class _PushTask:
    """The side-load experiment (picklable)."""

    model: KoopmanModel
    noise: NoiseModel
    rest_y: np.ndarray
    pose: TargetPose
    arm: ArmSpec
    seconds: float
    plan: np.ndarray | None
    lqr_R: float

    def run(self) -> list[ClosedLoopRun]:
        """Run the task (in a worker process)."""
        return _run_push_task(self)


def _run_push_task(task: _PushTask) -> list[ClosedLoopRun]:
    model = task.model
    runs = []
    for name, options in (("closed_loop_mpc", {}), ("closed_loop_mpc_no_offset_free", {"offset_free": False})):
        ctrl = arm_controller(model, task.noise, rest_output=task.rest_y, **options)
        runs.append(run_pose_controller(ctrl, task.arm, task.pose, task.seconds, name=name))
    h = history_length(model)
    if task.plan is not None:
        runs.append(replay_open_loop(task.plan, task.arm, task.pose, warmup_steps=h - 1))
    else:
        runs.append(run_open_loop_lqr(model, task.arm, task.pose, task.seconds, R=task.lqr_R, rest_output=task.rest_y))
    for r in runs:
        r.info["force_N"] = list(task.arm.push.force_N) if task.arm.push else []
    return runs


@dataclass(frozen=True)
class _FloorTask:
    """The best a constant command reaches on the clean arm (reachability of the pose)."""

    pose: TargetPose
    arm: ArmSpec
    max_evaluations: int = 60

    def run(self) -> dict[str, Any]:
        """Run the task (in a worker process)."""
        return _run_floor_task(self)


def _run_floor_task(task: _FloorTask) -> dict[str, Any]:
    params = task.arm.parameters().replace(valve_play=0.0, supply_std_kpa=0.0, creep=0.0)

    def error(u: np.ndarray) -> float:
        arm = HelicalArm(seed=task.arm.seed, marker_noise_mm=0.0, params=params)
        y = settled_pose(arm, np.clip(u, 0.3, 0.85), settle_s=8.0).markers_mm.reshape(1, -1)
        return float(pose_error_mm(y, task.pose.y_ref)[0])

    u_pose = getattr(task.pose, "u", None)
    u0 = np.clip(np.asarray([0.5, 0.5, 0.5] if u_pose is None else u_pose, dtype=float), 0.3, 0.85)
    res = minimize(error, u0, method="Nelder-Mead",
                   options={"xatol": 1e-4, "fatol": 1e-3, "maxfev": task.max_evaluations})
    return {"pose": task.pose.name, "arm": task.arm.label, "floor_mm": float(res.fun),
            "u": [float(v) for v in np.clip(res.x, 0.3, 0.85)]}


def _ablation_cases() -> list[_Case]:
    """What each ingredient contributes (full model), one change at a time from the final recipe."""
    return [
        _Case("previous recipe (R = 3e5, S = 1e5, no play model)", "full", tuple(PREVIOUS_WEIGHTS.items())),
        _Case("previous weights + play inverse", "full", (("R", 3e5), ("S", 1e5))),
        _Case("final without the play inverse", "full", (("valve_play", 0.0),)),
        _Case("final without offset-free estimation", "full", (("offset_free", False),)),
        _Case("final with a slow disturbance (1e-3 mm^2/sample)", "full", (("disturbance_noise", 1e-3),)),
        _Case(f"final with the previous command weight R = {PREVIOUS_R:g}", "full", (("R", PREVIOUS_R),)),
        _Case("final (defaults + the valves' play)", "full"),
    ]


def _bound_cases() -> list[_Case]:
    """The final recipe on the arm with one imperfection switched off at a time (the ablation's last row: all on)."""
    clean = (("valve_play", 0.0), ("supply_std_kpa", 0.0), ("creep", 0.0))
    no_play = (("valve_play", 0.0),)  # valves without play: the controller is told so (nothing to invert)
    return [
        _Case("valve play off", "full", no_play, arm_overrides=no_play),
        _Case("steady supply", "full", arm_overrides=(("supply_std_kpa", 0.0),)),
        _Case("no creep", "full", arm_overrides=(("creep", 0.0),)),
        _Case("noise-free markers, none lost", "full", perfect_markers=True),
        _Case("clean arm and perfect markers", "full", no_play, arm_overrides=clean, perfect_markers=True),
    ]


def _seeded_arms(nominal: ArmSpec, mismatched: ArmSpec, seeds: Sequence[int]) -> tuple[ArmSpec, ...]:
    return tuple(spec for s in seeds for spec in (dataclasses.replace(nominal, seed=s),
                                                   dataclasses.replace(mismatched, seed=s)))


def run_closed_loop_study(
    ctx: StudyContext, open_loop: OpenLoopPoses | None = None
) -> tuple[StudySection, ClosedLoopByModel]:
    """Step 6 of :mod:`koopmpc.reproduce`: the :class:`~koopmpc.control.KoopmanController` on the simulated arm.

    Uses ``ctx.config`` (``seed``, ``control_seconds``, ``quick_mode``, ``marker_noise_mm``),
    ``ctx.data["verify"]`` (the controller's noise model) and ``["train"]``, every model of
    ``ctx.models`` (the same controller defaults for all), ``ctx.out``, ``ctx.figure`` and
    ``ctx.executor``.

    Parameters
    ----------
    ctx : StudyContext
    open_loop : OpenLoopPoses, optional
        From the open-loop pose study: its poses, command weight and plans are replayed on the
        same arms; without it the poses are chosen here and the plans computed.

    Quick mode: the full model only, short runs, no ablation, no bounds table, no animation.

    Returns
    -------
    StudySection
        ``poses`` (closed and open loop per pose), the bound violations, the report section,
        ``summary`` (``"tracking"``, ``"disturbance"``, ``"tuning"``).
    ClosedLoopByModel
        ``{key: {"n_lift", "steady_state_mm", "rms_mm", "step_us", ...}}`` (means over poses and
        arms; median cost per sample), for the trade-off.
    """
    t_start = time.perf_counter()
    c = ctx.config
    quick = bool(c.quick_mode)
    out = Path(ctx.out)
    out.mkdir(parents=True, exist_ok=True)
    seconds = float(c.control_seconds)
    noise_mm = float(c.marker_noise_mm)
    arm_seed = ctx.arm_seed
    nominal = ArmSpec(seed=arm_seed, marker_noise_mm=noise_mm)
    mismatched = ArmSpec.mismatched(seed=arm_seed, marker_noise_mm=noise_mm)
    rest_y = nominal.rest_markers_mm()

    if open_loop is not None:
        poses, lqr_R, plans_all = open_loop.poses, float(open_loop.lqr.R_per_duty2), open_loop.plans
    else:
        poses = choose_poses(ctx.data["verify"], seed=int(c.seed), rest_y=rest_y)
        lqr_R, plans_all = DEFAULT_R_PER_DUTY2, {}
    keys = reduced_model_keys(ctx.models, c.mode_counts)
    keys = ["full"] if quick else keys
    verify = ctx.data["verify"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        noises = {k: noise_model(ctx.models[k], verify) for k in keys}
    pose_list = tuple(poses.values())
    arms = (nominal, mismatched)

    tasks: list[Task[Any]] = []
    for k in keys:
        plans = tuple((p, np.asarray(plans_all[p][k])) for p in poses if p in plans_all and k in plans_all[p]
                      and np.asarray(plans_all[p][k]).shape[0] == round(seconds * 30))
        tasks.append(_PoseTask(_Case("closed_loop_mpc", k), ctx.models[k], noises[k], rest_y, pose_list, arms,
                               seconds, plans=plans, lqr_R=lqr_R, open_loop=True,
                               extra_R=() if quick or k != "full" else
                               tuple(R for R in OPEN_LOOP_R_SENSITIVITY if R != lqr_R)))
    n_main = len(tasks)
    seeds = (arm_seed, arm_seed + 1)  # the ablation's and the bounds table's arm seeds
    ablation = [] if quick else _ablation_cases()
    bounds = [] if quick else _bound_cases()
    for case in ablation + bounds:
        tasks.append(_PoseTask(case, ctx.models[case.model_key], noises[case.model_key], rest_y, pose_list,
                               _seeded_arms(nominal, mismatched, seeds), seconds, light=True))
    track_models = [("full", ctx.models["full"], noises["full"])]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        tracker = fit_hdmd(ctx.data["train"], Delays(TRACKING_DELAYS[0], input_delays=TRACKING_DELAYS[1]))
        track_models.append((TRACKING_MODEL_KEY, tracker, noise_model(tracker, verify)))
    tasks.append(_TrackingTask(tuple(track_models), rest_y,
                               (nominal,) if quick else arms, seconds if quick else max(24.0, seconds), 12.0,
                               lqr_R, extra_R=() if quick else tuple(R for R in OPEN_LOOP_R_SENSITIVITY if R != lqr_R)))
    push_pose = poses.get("static", pose_list[0])
    push_start = 3.0 if quick else 10.0
    push_plan = plans_all.get(push_pose.name, {}).get("full")
    load = side_load(rest_y, push_pose.y_ref, SIDE_LOAD_MAGNITUDE_N)
    tasks.append(_PushTask(ctx.models["full"], noises["full"], rest_y, push_pose,
                           dataclasses.replace(nominal, push=Push(load, push_start)), seconds,
                           None if push_plan is None else np.asarray(push_plan), lqr_R))
    tasks += [] if quick else [_FloorTask(p, a) for a in arms for p in pose_list]

    outcomes = run_tasks(tasks, None if quick else ctx.executor, desc="closed-loop MPC")
    i = n_main
    main_runs = [r for o in outcomes[:n_main] for r in o]
    ablation_runs = {case.name: o for case, o in zip(ablation, outcomes[i:i + len(ablation)])}
    i += len(ablation)
    bound_runs = {case.name: o for case, o in zip(bounds, outcomes[i:i + len(bounds)])}
    i += len(bounds)
    tracking, push_runs = outcomes[i], outcomes[i + 1]
    floor_rows = outcomes[i + 2:]
    settings = {
        "arm_seed": arm_seed, "seconds": seconds, "marker_noise_mm": noise_mm, "dropout": DEFAULT_DROPOUT,
        "open_loop_R_per_duty2": lqr_R, "valve_play": ARM_VALVE_PLAY, "seeds": list(seeds),
        "reconstruction_rms_mm": {k: n.reconstruction_rms_mm for k, n in noises.items()},
        "model_check": {k: {"unexplained_pct": 100 * n.unexplained_fraction, "estimation": model_check(n).estimation}
                        for k, n in noises.items()},
        "runtime_s": time.perf_counter() - t_start,
    }
    return summarize_and_report(ctx, out, poses, keys, main_runs, ablation_runs, bound_runs, tracking, push_runs,
                                push_start, load, floor_rows, settings, quick)
