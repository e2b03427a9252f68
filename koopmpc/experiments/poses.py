"""The paper's open-loop LQR pose experiments with mode trimming (Figs. introFig, staticLQRpose,
transientLQRpose, 3dHardPose).

Paper, "Control with Reduced Dimension Model": two poses the robot reached in the data are chosen;
the LQR problem (eq. costFunc) is solved with the full model and with models reduced to the most
powerful Koopman modes; the input sequence of eq. optControl is computed on the model ("in
simulation") and deployed to the robot open loop, starting from rest. The paper reports the
RMS marker error over time; about 25% of the start error for the first pose, and reduced models
at or below the full model's error (for the second pose all but the 7-mode one, beyond 25 s).

Here:

* :func:`~koopmpc.experiments.pose_selection.choose_poses` picks the two poses from the
  *verification* half by noise-robust criteria (window means of the noisy markers): a quasi-static
  pose of the smooth Gaussian regime (slow, reached slowly, far from rest) and the settled pose
  after one of the largest steps of the random-step regime (reached through a large overshoot).
* :func:`~koopmpc.experiments.lqr_poses.run_lqr_pose` lifts ``z0`` from the arm's rest history,
  plans with :class:`~koopmpc.control.LQR`, plays the plan open loop on a fresh arm (same seed, so
  the same rest history) and measures the error ``e(t) = sqrt(mean_k ||marker_k(t) - target_k||^2)``
  (:func:`koopmpc.metrics.marker_error_mm`) on the arm's *true* (noise-free) markers. As in the
  paper, the target ``z_ref`` is the lifted state of the arm resting at the pose and the plan is
  rolled out on the model without bounds, its commands clipped to the valves' active region when
  sent (``clip="deploy"``); the variants of :data:`VARIANTS` change one of these.

Found on the simulated arm (see the reproduction report): with the weights of docs/plant.md (Q = 1 per
mm^2, R = 10 per duty^2) the unconstrained LQR commands leave [0.3, 0.85] by far (duty cycles of
-11 to 17 for the full model); clipping them *inside* the rollout turns the law into a chattering
bang-bang plan that misses by more than the start error, while the paper's procedure (clip when
deploying) ended at 7-29% of it for every model in the reproduction with seed 0.
* :func:`run_pose_study` (this module) runs every (pose, model) pair for :mod:`koopmpc.reproduce`,
  writes the figures, a CSV/JSON of the numbers and the report section
  (:mod:`koopmpc.experiments.poses_report`).

The names of those modules are re-exported here.
"""

from __future__ import annotations

import json
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from koopmpc._json import to_jsonable
from koopmpc.control.input_map import InputMap
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.experiments.context import ARM_SEED_OFFSET, LQRSettings, OpenLoopPoses, StudyContext, StudySection
from koopmpc.experiments.lqr_poses import (
    DEFAULT_Q_PER_MM2,
    DEFAULT_R_PER_DUTY2,
    LATE_AFTER_S,
    R_SENSITIVITY,
    STEADY_WINDOW_S,
    VARIANTS,
    PoseRun,
    count_bound_violations,
    history_length,
    make_lqr,
    pose_error_mm,
    rest_history,
    run_lqr_pose,
)
from koopmpc.experiments.model_keys import (
    model_display_name,
    model_label,
    model_size,
    pick_model_key,
    reduced_model_keys,
)
from koopmpc.experiments.pose_selection import TargetPose, choose_poses
from koopmpc.experiments.poses_report import pose_report, write_error_curves, write_rows_csv
from koopmpc.files import write_text_atomic
from koopmpc.model import KoopmanModel
from koopmpc.parallel import run_tasks
from koopmpc.plants.arm_spec import ArmSpec
from koopmpc.plotting.control import plot_control_run, plot_error_curves
from koopmpc.protocols import Plant

__all__ = [
    "ARM_SEED_OFFSET",
    "DEFAULT_Q_PER_MM2",
    "DEFAULT_R_PER_DUTY2",
    "LATE_AFTER_S",
    "R_SENSITIVITY",
    "STEADY_WINDOW_S",
    "VARIANTS",
    "PoseRun",
    "TargetPose",
    "choose_poses",
    "count_bound_violations",
    "make_lqr",
    "model_label",
    "model_size",
    "pose_error_mm",
    "reduced_model_keys",
    "rest_history",
    "run_lqr_pose",
    "run_pose_study",
    "write_rows_csv",
]


@dataclass(frozen=True)
class _Task:
    """One model and one R: its Riccati solve and every (pose, variant) run with it (picklable)."""

    label: str
    model: KoopmanModel
    poses: tuple[TargetPose, ...]
    arm_factory: Any
    seconds: float
    Q: float
    R: float
    variants: tuple[str, ...]

    def run(self) -> list[tuple[str, PoseRun]] | str:
        """``[(variant, run), ...]``, or a text saying why the LQR could not be built."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumericalWarning)
            try:
                lqr = make_lqr(self.model, Q=self.Q, R=self.R)
            except KoopmpcError as exc:
                return f"LQR failed: {exc}"
        im = lqr.input_map
        if im is None:  # pragma: no cover - make_lqr always gives one
            return "LQR failed: no input map"
        history = rest_history(self.arm_factory(), history_length(self.model), im.plant_inputs(im.lower))
        out = []
        for pose in self.poses:
            for name in self.variants:
                law, target, clip = VARIANTS.get(name, VARIANTS["deploy"])
                controller = lqr.with_options(law=law, target=target)
                run = run_lqr_pose(self.model, self.arm_factory, pose, seconds=self.seconds, controller=controller,
                                   clip=clip, model_label=self.label, history=history)
                out.append((name, run))
        return out



def _rest_markers(plant: Any) -> np.ndarray:
    """The plant's true markers after a reset (its measurement if it has no ``markers_mm``)."""
    y = np.asarray(plant.reset(), dtype=float)
    true = getattr(plant, "markers_mm", None)
    return y if true is None else np.asarray(true, dtype=float)


def run_pose_study(ctx: StudyContext, *, arm: Callable[[], Plant] | None = None) -> tuple[StudySection, OpenLoopPoses]:
    """The pose experiments of the reproduction (step 5 of :mod:`koopmpc.reproduce`).

    Uses ``ctx.config`` (``mode_counts``, ``control_seconds``, ``seed``, ``quick_mode``,
    ``marker_noise_mm``), ``ctx.data["verify"]``, ``ctx.models["full"]`` and the reduced models
    ``ctx.models[str(n)]``, ``ctx.out``, ``ctx.figure`` and ``ctx.executor``. Quick mode runs the
    full model and one reduced model (the middle mode count), in this process, in the main
    variant only (and the literal law with the full model). ``arm`` (a callable returning a fresh
    plant) replaces the default :class:`~koopmpc.plants.ArmSpec` (seed ``ctx.arm_seed``, the
    config's marker noise, no lost readings).

    Every (pose, model) pair runs in the variants of :data:`VARIANTS`: ``"deploy"`` (the paper's
    target and procedure, the main result), ``"least_squares_target"`` (koopmpc's default
    steady-state target), ``"rollout"`` (bounds inside the rollout) and, for the full model only,
    ``"literal"`` (the paper's literal law); in a full run also ``"deploy"`` with each R of
    :data:`R_SENSITIVITY`.

    Returns
    -------
    StudySection
        ``poses``: ``{pose: {"open_loop_lqr": {model: steady-state error mm}, ...}}``, the bound
        violations and the report section.
    OpenLoopPoses
        For the closed-loop study: the poses, the arm, the LQR settings, the plans and runs
        (main variant).
    """
    c = ctx.config
    out = Path(ctx.out)
    out.mkdir(parents=True, exist_ok=True)
    seconds = float(c.control_seconds)
    arm_factory = arm if arm is not None else ArmSpec(
        seed=int(c.seed) + ARM_SEED_OFFSET, marker_noise_mm=float(c.marker_noise_mm), dropout=0.0)
    poses = choose_poses(ctx.data["verify"], seed=int(c.seed), rest_y=_rest_markers(arm_factory()))

    keys = reduced_model_keys(ctx.models, c.mode_counts)
    if c.quick_mode and len(keys) > 2:
        # the full model, the paper's middle reduction and the other methods' model of that size
        paper = [k for k in keys[1:] if k.isdigit()]
        middle = paper[(len(paper) - 1) // 2] if paper else keys[1]
        keys = ["full", middle] + [k for k in keys[1:] if not k.isdigit() and model_size(k) == model_size(middle)]
    R0 = DEFAULT_R_PER_DUTY2
    tasks = []
    for k in keys:
        variants: tuple[str, ...] = ("deploy",) if c.quick_mode else ("deploy", "least_squares_target", "rollout")
        variants += ("literal",) if k == "full" else ()
        tasks.append(_Task(k, ctx.models[k], tuple(poses.values()), arm_factory, seconds, DEFAULT_Q_PER_MM2, R0,
                           variants))
    if not c.quick_mode:
        tasks += [_Task(k, ctx.models[k], tuple(poses.values()), arm_factory, seconds, DEFAULT_Q_PER_MM2, R,
                        (f"R={R:g}",)) for R in R_SENSITIVITY for k in keys]
    t0 = time.perf_counter()
    # quick: in this process (a pool's start-up would cost more than it saves), with one BLAS
    # thread like the pool's workers (same numbers); else the full model's tasks first: they take
    # longest (a Riccati solve of n = 495)
    order = sorted(range(len(tasks)), key=lambda i: -tasks[i].model.n_lift)
    done = run_tasks([tasks[i] for i in order], None if c.quick_mode else ctx.executor, desc="open-loop LQR poses")
    by_task = dict(zip(order, done))
    outcomes = [by_task[i] for i in range(len(tasks))]
    elapsed = time.perf_counter() - t0

    runs: dict[str, dict[str, dict[str, PoseRun]]] = {}  # variant -> pose -> model -> run
    failures: dict[str, str] = {}
    for task, outcome in zip(tasks, outcomes):
        if isinstance(outcome, str):
            failures[f"{task.label} (R = {task.R:g})"] = outcome
            continue
        for variant, r in outcome:
            runs.setdefault(variant, {}).setdefault(r.pose, {})[task.label] = r
    main = runs.get("deploy", {name: {} for name in poses})
    for name in poses:
        main.setdefault(name, {})

    # numbers next to the figures
    rows = [{"variant": v, **r.summary()} for v, per_pose in runs.items() for per in per_pose.values()
            for r in per.values()]
    write_rows_csv(out / "poses_lqr.csv", rows)
    write_error_curves(out / "poses_lqr_errors.csv", runs)
    write_text_atomic(out / "poses_lqr.json", json.dumps(to_jsonable({
        "poses": {k: p.as_dict() for k, p in poses.items()},
        "runs": rows, "failures": failures,
        "settings": {"Q_per_mm2": DEFAULT_Q_PER_MM2, "R_per_duty2": R0, "seconds": seconds,
                     "variants": {k: list(v) for k, v in VARIANTS.items()},
                     "arm": repr(arm_factory), "steady_window_s": STEADY_WINDOW_S,
                     "late_after_s": LATE_AFTER_S, "runtime_s": elapsed},
    }), indent=2))

    figures: dict[str, str] = {}
    fig_key = {"static": "staticLQRpose", "transient": "transientLQRpose"}
    for name in poses:
        curves = {model_display_name(k, r.n_lift): (r.t, r.error_mm) for k, r in main[name].items()}
        styles = {}
        for k, r in runs.get("literal", {}).get(name, {}).items():
            label = f"{model_display_name(k, r.n_lift)}, paper's literal law"
            curves[label] = (r.t, r.error_mm)
            styles[label] = {"color": "0.5", "ls": "--", "lw": 1.0}
        if curves:
            path = plot_error_curves(curves, out / f"lqr_pose_{name}.png",
                                     f"Open-loop LQR to the {name} pose (R = {R0:g}, clipped at deployment)",
                                     styles=styles, steady_window_s=STEADY_WINDOW_S)
            figures[name] = ctx.figure(fig_key.get(name, f"lqr_pose_{name}"), path)
    snapshots = {"transient": ("16", "3dHardPose"), "static": ("35", "introFig")}
    for name, (wanted, key) in snapshots.items():
        if not main.get(name):
            continue
        k = pick_model_key(list(main[name]), wanted)
        r = main[name][k]
        path = plot_control_run(r, out / f"lqr_pose_{name}_{k}_3d.png", r.y_ref, prediction=r.y_pred,
                                input_bounds=InputMap.valves(), title=f"{name} pose, {model_display_name(k, r.n_lift)}")
        figures[f"{name}_3d"] = ctx.figure(key, path)

    handoff = OpenLoopPoses(
        poses=poses, arm=arm_factory,
        lqr=LQRSettings(Q_per_mm2=DEFAULT_Q_PER_MM2, R_per_duty2=R0, seconds=seconds, clip="deploy",
                        law=VARIANTS["deploy"][0], target=VARIANTS["deploy"][1],
                        warmup_steps=history_length(ctx.models["full"]) - 1, u_rest=InputMap.valves().lower),
        runs=main)

    def per_model(variant: str, name: str, attr: str, scale: float = 1.0) -> dict[str, Any]:
        return {k: (None if getattr(r, attr) is None else scale * getattr(r, attr))
                for k, r in runs.get(variant, {}).get(name, {}).items()}

    summary = {
        name: {
            "open_loop_lqr": per_model("deploy", name, "steady_state_error_mm"),
            "open_loop_lqr_percent_of_start": per_model("deploy", name, "steady_state_ratio", 100.0),
            "open_loop_lqr_late_mm": per_model("deploy", name, "late_error_mm"),
            "open_loop_lqr_predicted_mm": per_model("deploy", name, "predicted_steady_state_mm"),
            "open_loop_lqr_bounded_rollout": per_model("rollout", name, "steady_state_error_mm"),
            "open_loop_lqr_least_squares_target": per_model("least_squares_target", name, "steady_state_error_mm"),
            "open_loop_lqr_paper_law": per_model("literal", name, "steady_state_error_mm"),
            "open_loop_lqr_R_sensitivity": {f"R={R:g}": per_model(f"R={R:g}", name, "steady_state_error_mm")
                                            for R in R_SENSITIVITY if f"R={R:g}" in runs},
            "start_error_mm": next((r.start_error_mm for r in main[name].values()), None),
            "pose": {k: v for k, v in poses[name].as_dict().items() if k != "y_ref_mm"},
        }
        for name in poses
    }
    violations = sum(r.bound_violations for per_pose in runs.values() for per in per_pose.values()
                     for r in per.values())
    report = pose_report(poses, runs, keys, failures, figures, seconds, elapsed, violations, arm_factory,
                         quick=bool(c.quick_mode))
    return StudySection(report=report, poses=summary, bounds_violations=violations), handoff

