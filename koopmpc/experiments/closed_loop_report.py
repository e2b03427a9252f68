"""Summaries, figures and the report section of the closed-loop study
(:func:`koopmpc.experiments.closed_loop_study.run_closed_loop_study`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from koopmpc.control.controller import (
    DEFAULT_DISTURBANCE_NOISE_MM2,
    DEFAULT_HORIZON,
    DEFAULT_Q_PER_MM2,
    DEFAULT_R_PER_DUTY2,
    DEFAULT_S_PER_DUTY2,
)
from koopmpc.control.input_map import InputMap
from koopmpc.control.model_check import LIFT_UNEXPLAINED_MAX
from koopmpc.experiments.closed_loop import ClosedLoopRun
from koopmpc.experiments.context import ClosedLoopByModel, StudyContext, StudySection
from koopmpc.experiments.lqr_poses import STEADY_WINDOW_S
from koopmpc.experiments.model_keys import model_display_name
from koopmpc.experiments.poses_report import write_rows_csv
from koopmpc.experiments.text import format_number
from koopmpc.files import write_json_atomic
from koopmpc.plotting._common import pyplot, save_figure
from koopmpc.plotting.animation import animate_runs
from koopmpc.plotting.control import plot_control_run, plot_error_curves

#: The targets of the closed loop (mm, ms) the report checks.
TARGET_STEADY_STATE_MM = 1.0
TARGET_TRACKING_MM = 3.5
#: Model key of the moving target's judged runs (the study's input-delay lifting), else ``"full"``.
TRACKING_MODEL = "input_delays"
TARGET_SIDE_LOAD_MM = 1.5
TARGET_STEP_MS = 1.0
#: The reduced model judged against the full one (16 balanced states), and its steady-state ratio target.
REDUCED_MODEL = "balanced16"
TARGET_REDUCED_RATIO = 1.5


def _fmt(x: Any, digits: int = 1) -> str:
    return format_number(x, digits, fixed=True)


def _pick(runs: Sequence[ClosedLoopRun], name: str, arm: str, pose: str, key: str) -> ClosedLoopRun | None:
    return next((r for r in runs if (r.name, r.arm, r.pose, r.model) == (name, arm, pose, key)), None)


def _pose_summary(poses: Mapping[str, Any], keys: Sequence[str], runs: Sequence[ClosedLoopRun]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for p in poses:
        entry: dict[str, Any] = {}
        for label, name, arm in (("closed_loop_mpc", "closed_loop_mpc", "nominal"),
                                 ("open_loop_lqr_replayed", "open_loop_lqr", "nominal"),
                                 ("mismatch_open_loop_lqr", "open_loop_lqr", "mismatched"),
                                 ("mismatch_closed_loop_mpc", "closed_loop_mpc", "mismatched")):
            found = {k: _pick(runs, name, arm, p, k) for k in keys}
            entry[label] = {k: r.steady_state_error_mm for k, r in found.items() if r is not None}
            entry[label + "_rms"] = {k: r.rms_error_mm for k, r in found.items() if r is not None}
        sens = sorted({r.name for r in runs if r.name.startswith("open_loop_lqr_R=")})
        for arm, label in (("nominal", "nominal_open_loop_lqr_R_sensitivity"),
                           ("mismatched", "mismatch_open_loop_lqr_R_sensitivity")):
            entry[label] = {n.split("_R=")[1]: {k: r.steady_state_error_mm for k in keys
                                                 if (r := _pick(runs, n, arm, p, k)) is not None} for n in sens}
        out[p] = entry
    return out


def _cells(runs: Sequence[ClosedLoopRun], poses: Mapping[str, Any]) -> dict[str, Any]:
    """Mean and spread over seeds per (arm, pose) of a light task's runs."""
    cells = {}
    for arm in ("nominal", "mismatched"):
        for p in poses:
            v = np.array([r.steady_state_error_mm for r in runs if r.arm == arm and r.pose == p])
            w = np.array([r.rms_error_mm for r in runs if r.arm == arm and r.pose == p])
            if v.size:
                cells[f"{arm}/{p}"] = {"ss_mean_mm": float(np.mean(v)), "ss_std_mm": float(np.std(v)),
                                       "rms_mean_mm": float(np.mean(w))}
    ss = [r.steady_state_error_mm for r in runs]
    return {"cells": cells, "ss_mean_mm": float(np.mean(ss)), "ss_max_mm": float(np.max(ss)),
            "mean_abs_du": float(np.mean([r.mean_abs_du for r in runs]))}


def _by_model(keys: Sequence[str], runs: Sequence[ClosedLoopRun]) -> dict[str, Any]:
    out = {}
    for k in keys:
        cl = [r for r in runs if r.model == k and r.name == "closed_loop_mpc"]
        if cl:
            out[k] = {"n_lift": int(cl[0].n_lift),
                      "steady_state_mm": float(np.mean([r.steady_state_error_mm for r in cl])),
                      "rms_mm": float(np.mean([r.rms_error_mm for r in cl])),
                      "step_us": float(1e3 * np.median([r.step_time_ms["median"] for r in cl])),
                      "step_p95_us": float(1e3 * np.max([r.step_time_ms["p95"] for r in cl])),
                      "step_max_us": float(1e3 * np.max([r.step_time_ms["max"] for r in cl])),
                      "fallbacks": int(sum(r.n_fallbacks for r in cl))}
    return out


def _targets(summary: Mapping[str, Any], keys: Sequence[str], tracking: Mapping[str, Any],
             push: Mapping[str, Any], by_model: Mapping[str, Any], violations: int) -> dict[str, Any]:
    """The closed loop's targets: full-model steady state, RMS against open loop, tracking, load, cost."""
    full_ss = {f"{arm}/{p}": e[label].get("full") for p, e in summary.items()
               for arm, label in (("nominal", "closed_loop_mpc"), ("mismatched", "mismatch_closed_loop_mpc"))}
    rms_cases = {}
    for p, e in summary.items():
        for k in keys:
            for arm, cl, ol in (("nominal", "closed_loop_mpc_rms", "open_loop_lqr_replayed_rms"),
                                ("mismatched", "mismatch_closed_loop_mpc_rms", "mismatch_open_loop_lqr_rms")):
                a, b = e[cl].get(k), e[ol].get(k)
                if a is not None and b is not None:
                    rms_cases[f"{p}/{k}/{arm}"] = {"closed_mm": a, "open_mm": b, "met": bool(a <= b)}
    # the target is judged with the lifting the selection chooses (input delays) when the study ran it
    runs = tracking.get("runs", {})
    track_model = TRACKING_MODEL if any(k.startswith(f"closed_loop_mpc/{TRACKING_MODEL}/") for k in runs) else "full"
    track = {key: v["rms_after_mm"] for key, v in runs.items() if key.startswith(f"closed_loop_mpc/{track_model}/")}
    load = push.get("runs", {}).get("closed_loop_mpc", {}).get("steady_state_mm")
    step_ms = by_model.get("full", {}).get("step_us", float("nan")) / 1e3
    finite_ss = [v for v in full_ss.values() if v is not None]
    # the reduced model's steady state against the full model's, per arm and pose (same settings)
    reduced = {f"{arm}/{p}": (e[label].get(REDUCED_MODEL), e[label].get("full")) for p, e in summary.items()
               for arm, label in (("nominal", "closed_loop_mpc"), ("mismatched", "mismatch_closed_loop_mpc"))}
    ratios = {k: a / b for k, (a, b) in reduced.items() if a is not None and b}
    return {
        "reduced_model": REDUCED_MODEL, "reduced_ratio": ratios,
        "reduced_ratio_met": bool(ratios) and all(v <= TARGET_REDUCED_RATIO for v in ratios.values()),
        "full_steady_state_mm": full_ss,
        "full_steady_state_met": bool(finite_ss) and all(v <= TARGET_STEADY_STATE_MM for v in finite_ss),
        "rms_cases": rms_cases, "rms_met": all(v["met"] for v in rms_cases.values()),
        "rms_failed": [k for k, v in rms_cases.items() if not v["met"]],
        "tracking_model": track_model, "tracking_mm": track,
        "tracking_met": bool(track) and all(v <= TARGET_TRACKING_MM for v in track.values()),
        "side_load_mm": load, "side_load_met": load is not None and load <= TARGET_SIDE_LOAD_MM,
        "violations": violations, "step_ms_full": step_ms, "step_met": bool(step_ms <= TARGET_STEP_MS),
    }


def _tracking_summary(tracking: Mapping[str, Any]) -> dict[str, Any]:
    runs: list[ClosedLoopRun] = tracking["runs"]
    traj = tracking["trajectory"]
    after = min(6.0, 0.25 * float(runs[0].t[-1])) if runs else 0.0
    tip = traj[:, -3:]
    out: dict[str, Any] = {
        "seconds": float(runs[0].t[-1]) if runs else 0.0, "error_from_s": after,
        "tip_path_extent_mm": [float(v) for v in np.ptp(tip, axis=0)],
        "target_distance_from_start_mm": float(runs[0].start_error_mm) if runs else None, "runs": {},
    }
    for r in runs:
        out["runs"][f"{r.name}/{r.model}/{r.arm}"] = {
            "rms_mm": r.rms_error_mm, "rms_after_mm": r.error_after(after),
            "tip_rms_after_mm": float(np.sqrt(np.nanmean(np.sum((r.y_true[r.t >= after, -3:] - tip[r.t >= after]) ** 2,
                                                               axis=1)))),
            "mean_abs_du": r.mean_abs_du, "bound_violations": r.bound_violations,
            "preview": r.info.get("preview"),
        }
    return out


def _push_summary(runs: Sequence[ClosedLoopRun], start_s: float, force_N: Sequence[float]) -> dict[str, Any]:
    out: dict[str, Any] = {"force_N": [float(f) for f in force_N], "start_s": start_s, "runs": {}}
    for r in runs:
        before = r.error_mm[(r.t >= start_s - 2.0) & (r.t < start_s)]
        out["runs"][r.name] = {
            "before_push_mm": float(np.sqrt(np.mean(before**2))) if before.size else None,
            "peak_after_push_mm": float(np.nanmax(after)) if (after := r.error_mm[r.t >= start_s]).size else None,
            "steady_state_mm": r.steady_state_error_mm,
        }
    return out


def _figures(ctx: StudyContext, out: Path, poses: Mapping[str, Any], keys: Sequence[str],
             runs: Sequence[ClosedLoopRun], tracking: Mapping[str, Any], push_runs: Sequence[ClosedLoopRun],
             push_start: float, quick: bool) -> dict[str, str]:
    """Error vs time (open vs closed loop), inputs with bounds + 3-D snapshots, tracking, side load."""
    figures: dict[str, str] = {}
    styles = {"open loop, nominal": {"color": "tab:blue", "ls": "--"},
              "open loop, mismatched": {"color": "tab:red", "ls": "--"},
              "closed loop, nominal": {"color": "tab:blue"}, "closed loop, mismatched": {"color": "tab:red"}}
    for p in poses:
        curves: dict[str, Any] = {}
        sty: dict[str, dict[str, Any]] = {}
        for name, label in (("open_loop_lqr", "open loop"), ("closed_loop_mpc", "closed loop")):
            for arm in ("nominal", "mismatched"):
                r = next((x for x in runs if (x.name, x.arm, x.pose, x.model) == (name, arm, p, "full")), None)
                if r is not None:
                    curves[f"{label}, {arm}"] = (r.t, r.error_mm)
                    sty[f"{label}, {arm}"] = styles[f"{label}, {arm}"]
        for k in keys[1:]:
            r = next((x for x in runs if x.name == "closed_loop_mpc" and x.arm == "mismatched" and x.pose == p
                      and x.model == k), None)
            if r is not None:
                curves[f"closed loop, mismatched, {k} modes"] = (r.t, r.error_mm)
                sty[f"closed loop, mismatched, {k} modes"] = {"lw": 0.8}
        if curves:
            path = plot_error_curves(curves, out / f"closed_loop_error_{p}.png",
                                     f"{p} pose: open-loop LQR vs closed-loop MPC + Kalman filter (full model)",
                                     styles=sty, steady_window_s=STEADY_WINDOW_S, logy=True)
            figures[f"error_{p}"] = ctx.figure(f"closed_loop_error_{p}", path)
    reduced = "16" if "16" in keys else (keys[-1] if len(keys) > 1 else "full")
    snaps = [("static", "full", "mismatched")] + ([] if quick else [("transient", reduced, "mismatched")])
    for p, k, arm in snaps:
        r = next((x for x in runs if (x.name, x.arm, x.pose, x.model) == ("closed_loop_mpc", arm, p, k)), None)
        if r is not None:
            path = plot_control_run(r, out / f"closed_loop_{p}_{k}_{arm}_3d.png", r.y_ref,
                                    title=f"closed-loop MPC + Kalman filter, {p} pose, "
                                          f"{model_display_name(k, r.n_lift)}, "
                                          f"{arm} arm", input_bounds=InputMap.valves())
            figures[f"run_{p}"] = ctx.figure(f"closed_loop_run_{p}", path)
    trun = tracking["runs"]
    if trun:
        curves = {f"{r.name.replace('_', ' ')}, {r.model}, {r.arm}": (r.t, r.error_mm) for r in trun}
        path = plot_error_curves(curves, out / "closed_loop_tracking_error.png", "moving target: error vs time")
        figures["tracking_error"] = ctx.figure("closed_loop_tracking_error", path)
        figures["tracking_path"] = ctx.figure("closed_loop_tracking_path",
                                              _plot_tip_paths(tracking, out / "closed_loop_tracking_path.png"))
    if push_runs:
        curves = {r.name.replace("_", " "): (r.t, r.error_mm) for r in push_runs}
        force = np.asarray(push_runs[0].info.get("force_N", [0.1]), dtype=float)
        path = plot_error_curves(curves, out / "closed_loop_side_load.png",
                                 f"constant side load {np.linalg.norm(force):g} N on the tip from t = {push_start:g} s")
        figures["side_load"] = ctx.figure("closed_loop_side_load", path)
    return figures


def _plot_tip_paths(tracking: Mapping[str, Any], path: Path) -> Path:
    """Tip paths seen from below (x-y plane): target, closed loops, feed-forward and the best open-loop LQR."""
    plt = pyplot()
    traj = tracking["trajectory"]
    runs = list(tracking["runs"])
    arms = [a for a in ("nominal", "mismatched") if any(r.arm == a for r in runs)]
    fig, axes = plt.subplots(1, len(arms), figsize=(5.2 * len(arms), 5.0), squeeze=False)
    for ax, arm in zip(axes[0], arms):
        ax.plot(traj[:, -3], traj[:, -2], color="k", lw=2.0, label="target")
        mine = [r for r in runs if r.arm == arm]
        open_loop = [r for r in mine if r.name.startswith("open_loop_lqr")]
        shown = [r for r in mine if not r.name.startswith("open_loop_lqr") and "_R=" not in r.name]
        if open_loop:  # the best open-loop LQR only (the others leave the picture)
            shown.append(min(open_loop, key=lambda r: r.error_after(float(r.t[-1]) / 4)))
        for i, r in enumerate(shown):
            ax.plot(r.y_true[:, -3], r.y_true[:, -2], lw=1.0, color=f"C{i}",
                    label=f"{r.name.replace('_', ' ')} ({r.model})")
        ax.set_aspect("equal")
        ax.set_xlabel("tip x (mm)")
        ax.set_ylabel("tip y (mm)")
        ax.set_title(f"{arm} arm")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    return save_figure(fig, path)


def summarize_and_report(
    ctx: StudyContext, out: Path, poses: Mapping[str, Any], keys: Sequence[str], main_runs: Sequence[ClosedLoopRun],
    ablation_runs: Mapping[str, Sequence[ClosedLoopRun]], bound_runs: Mapping[str, Sequence[ClosedLoopRun]],
    tracking: Mapping[str, Any], push_runs: Sequence[ClosedLoopRun], push_start: float, load: Sequence[float],
    floor_rows: Sequence[Mapping[str, Any]], settings: dict[str, Any], quick: bool,
) -> tuple[StudySection, ClosedLoopByModel]:
    """Tables, files, figures and the report section of the study; the closed loop per model for the trade-off."""

    summary_poses = _pose_summary(poses, keys, main_runs)
    all_runs = (list(main_runs) + [r for o in ablation_runs.values() for r in o]
                + [r for o in bound_runs.values() for r in o] + list(tracking["runs"]) + list(push_runs))
    violations = int(sum(r.bound_violations for r in all_runs))
    by_model = _by_model(keys, main_runs)
    ablation = {name: _cells(runs, poses) for name, runs in ablation_runs.items()}
    bounds = {name: _cells(runs, poses) for name, runs in bound_runs.items()}
    track_summary = _tracking_summary(tracking)
    push_summary = _push_summary(push_runs, push_start, load)
    for name in ("closed_loop_mpc", "open_loop_lqr"):
        r = _pick(main_runs, name, "nominal", next(iter(poses)) if "static" not in poses else "static", "full")
        if r is not None and name in push_summary["runs"]:
            push_summary["runs"][name]["steady_state_without_load_mm"] = r.steady_state_error_mm
    targets = _targets(summary_poses, keys, track_summary, push_summary, by_model, violations)
    write_rows_csv(out / "closed_loop_runs.csv", [r.summary() for r in all_runs])
    figures = _figures(ctx, out, poses, keys, main_runs, tracking, push_runs, push_start, quick)
    if not quick:
        figures.update(_animations(ctx, out, main_runs, tracking))
    write_json_atomic(out / "closed_loop.json", {
        "poses": summary_poses, "targets": targets, "by_model": by_model, "ablation": ablation, "bounds": bounds,
        "floors": list(floor_rows), "tracking": track_summary, "disturbance": push_summary, "settings": settings,
        "figures": figures})
    report = _report(poses, keys, summary_poses, targets, ablation, bounds, floor_rows, track_summary,
                     push_summary, by_model, settings, figures, quick)
    section = StudySection(report=report, poses=summary_poses, bounds_violations=violations, summary={
        "tracking": track_summary, "disturbance": push_summary,
        "tuning": {"settings": settings, "ablation": ablation, "bounds": bounds, "floors": list(floor_rows),
                   "by_model": by_model, "targets": targets}})
    return section, by_model


def _animations(ctx: StudyContext, out: Path, runs: Sequence[ClosedLoopRun],
                tracking: Mapping[str, Any]) -> dict[str, str]:
    """GIFs: open-loop LQR beside the closed loop reaching the static pose (mismatched arm); the moving target."""
    figs: dict[str, str] = {}
    ol = _pick(runs, "open_loop_lqr", "mismatched", "static", "full")
    cl = _pick(runs, "closed_loop_mpc", "mismatched", "static", "full")
    if ol is not None and cl is not None:
        path = animate_runs({"open-loop LQR (paper)": ol, "closed loop (KoopmanController)": cl},
                            out / "closed_loop_pose.gif", target=cl.y_ref,
                            title="static pose, mismatched arm (tip 50 g, muscles 15% weaker)")
        figs["animation_pose"] = ctx.figure("closed_loop_animation_pose", path)
    tr = [r for r in tracking.get("runs", []) if r.arm == "nominal" and (
        (r.model == "full" and r.name in ("closed_loop_mpc", "feed_forward"))
        or (r.model == TRACKING_MODEL and r.name == "closed_loop_mpc"))]
    if tr:
        path = animate_runs({f"{r.name.replace('_', ' ')} ({r.model.replace('_', ' ')})": r for r in tr},
                            out / "closed_loop_tracking.gif",
                            target=tracking["trajectory"], title="moving target, nominal arm")
        figs["animation_tracking"] = ctx.figure("closed_loop_animation_tracking", path)
    return figs


def _table_rows(table: Mapping[str, Any]) -> list[str]:
    cols = list(next(iter(table.values()))["cells"])
    lines = ["| configuration | " + " | ".join(cols) + " | mean | mean abs. command change |",
             "|---|" + "---|" * (len(cols) + 2)]
    for name, a in table.items():
        cells = " | ".join(f"{v['ss_mean_mm']:.2f} ± {v['ss_std_mm']:.2f} ({v['rms_mean_mm']:.1f})"
                           for v in a["cells"].values())
        lines.append(f"| {name} | {cells} | {a['ss_mean_mm']:.2f} | {a['mean_abs_du']:.4f} |")
    return lines


def _yes(flag: Any) -> str:
    return "yes" if flag else "**no**"


def _report(
    poses: Mapping[str, Any], keys: Sequence[str], summary: Mapping[str, Any], targets: Mapping[str, Any],
    ablation: Mapping[str, Any], bounds: Mapping[str, Any], floors: Sequence[Mapping[str, Any]],
    tracking: Mapping[str, Any], push: Mapping[str, Any], by_model: Mapping[str, Any], settings: Mapping[str, Any],
    figures: Mapping[str, str], quick: bool,
) -> str:
    n_lift = {k: v["n_lift"] for k, v in by_model.items()}
    lines = [
        "## 6. Closed loop: KoopmanController (lifted Kalman filter + MPC) (beyond the paper)\n",
        "**Question:** the paper's LQR plan runs open loop. Does feedback through a Kalman filter on the same "
        "Koopman models remove what open loop cannot (model error, a different arm, a load), with noisy and "
        "missing markers and within the valves' bounds?\n",
        f"**Setup:** the arm of the pose study (seed {settings['arm_seed']}, marker noise "
        f"{settings['marker_noise_mm']} mm) with {100 * settings['dropout']:.0f}% of marker readings lost, and the "
        "same arm mismatched (tip mass 50 g instead of 40 g, muscles 15% weaker than in training). "
        f"{settings['seconds']:g} s from rest per run; error = RMS over the 15 markers of the true markers' distance "
        f"to the target; steady state = RMS over the last {STEADY_WINDOW_S:g} s. Open loop: the pose study's LQR "
        f"plans (R = {settings['open_loop_R_per_duty2']:g} per duty^2) replayed on the same arms. Closed loop: "
        "`KoopmanController(model, verify, input_map=InputMap.valves(), valve_play=0.04)` with its defaults, the "
        f"same for every model: MPC horizon {DEFAULT_HORIZON}, Q = {DEFAULT_Q_PER_MM2:g} per mm^2, R = "
        f"{DEFAULT_R_PER_DUTY2:g}, S = {DEFAULT_S_PER_DUTY2:g} per duty^2; steady-state lifted Kalman filter with "
        "process noise from the model's one-step residuals on the verification half (a reduced model: what its base "
        "lifting cannot predict there, read as its reduced dynamics see it; `docs/reduction.md`), measurement noise "
        "(0.1 mm)^2 "
        "(in the internal-model estimation plus the model's reconstruction error of the markers on that half: "
        + ", ".join(f"{k} {_fmt(v, 2)} mm" for k, v in settings["reconstruction_rms_mm"].items())
        + f" RMS), output disturbance (random walk {DEFAULT_DISTURBANCE_NOISE_MM2:g} mm^2 per sample); the valves' "
        f"play ({settings['valve_play']:g} duty, measured once for the hardware) inverted in the command. "
        "The controller's model check (share of the markers' variance its lift leaves unreconstructed on the "
        f"verification half; above {100 * LIFT_UNEXPLAINED_MAX:g}% the state follows the model and only the output "
        "disturbance is estimated, with the rate weight x10 and the disturbance walk x3: `docs/closed_loop.md`, "
        "\"Reduced models\"): "
        + ", ".join(f"{model_display_name(k, n_lift.get(k, 0))} {_fmt(v['unexplained_pct'], 2)}% "
                    f"({v['estimation'].replace('_', ' ')})" for k, v in settings.get("model_check", {}).items())
        + ". "
        + ("Quick run: the full model only, short runs, no ablation. " if quick else "")
        + f"Runtime {settings['runtime_s']:.1f} s.\n",
        "### Targets\n",
        "| target | measured | met |", "|---|---|---|",
        "| full model, steady state <= 1.0 mm on both poses, nominal and mismatched | "
        + ", ".join(f"{k} {_fmt(v, 2)}" for k, v in targets["full_steady_state_mm"].items())
        + f" mm | {_yes(targets['full_steady_state_met'])} |",
        f"| closed-loop RMS over the run <= open loop's, every pose x model x arm | "
        f"{sum(v['met'] for v in targets['rms_cases'].values())} of {len(targets['rms_cases'])} cases"
        + (f" (not: {', '.join(targets['rms_failed'])})" if targets["rms_failed"] else "")
        + f" | {_yes(targets['rms_met'])} |",
        f"| moving target with preview <= 3.5 mm RMS ({targets['tracking_model'].replace('_', ' ')} model) | "
        + ", ".join(f"{k.split('/')[-1]} {_fmt(v, 1)}" for k, v in targets["tracking_mm"].items())
        + f" mm | {_yes(targets['tracking_met'])} |",
        f"| 0.1 N side load rejected to <= 1.5 mm | {_fmt(targets['side_load_mm'], 2)} mm | "
        f"{_yes(targets['side_load_met'])} |",
        *([f"| {model_display_name(targets['reduced_model'], n_lift.get(targets['reduced_model'], 0))}, steady state "
           f"<= {TARGET_REDUCED_RATIO:g}x the full model's, same settings, both poses and arms | "
           + ", ".join(f"{k} {_fmt(v, 2)}x" for k, v in targets["reduced_ratio"].items())
           + f" | {_yes(targets['reduced_ratio_met'])} |"] if targets.get("reduced_ratio") else []),
        f"| bound violations = 0 | {targets['violations']} | {_yes(targets['violations'] == 0)} |",
        f"| estimator + controller <= 1 ms median per sample at n = 495 | {_fmt(targets['step_ms_full'], 3)} ms | "
        f"{_yes(targets['step_met'])} |",
        "",
        "### Poses: open-loop LQR (the paper's method) vs closed loop\n",
        "| pose | model | nominal: open loop steady / RMS (mm) | nominal: closed loop steady / RMS (mm) | "
        "mismatched: open loop steady / RMS (mm) | mismatched: closed loop steady / RMS (mm) |",
        "|---|---|---|---|---|---|",
    ]
    for p in poses:
        e = summary[p]
        for k in keys:
            def cell(label: str, k: str = k, e: Mapping[str, Any] = e) -> str:
                return f"{_fmt(e[label].get(k))} / {_fmt(e[label + '_rms'].get(k))}"

            lines.append(f"| {p} | {model_display_name(k, n_lift.get(k, 0))} | {cell('open_loop_lqr_replayed')} | "
                         f"{cell('closed_loop_mpc')} | {cell('mismatch_open_loop_lqr')} | "
                         f"{cell('mismatch_closed_loop_mpc')} |")
    lines.append("")
    for key in [f"error_{p}" for p in poses] + [f"run_{p}" for p in poses] + ["animation_pose"]:
        if key in figures:
            lines.append(f"![{key}]({figures[key]})\n")
    if ablation:
        lines += [f"### What each ingredient contributes (full model; mean ± std over arm seeds "
                  f"{', '.join(str(x) for x in settings['seeds'])})\n",
                  "Steady-state error (mm), RMS over the run in brackets; one change at a time from the final "
                  "recipe.\n", *_table_rows(ablation), ""]
    if bounds:
        lines += ["### What bounds the remaining error (final recipe, full model, the same arm seeds)\n",
                  "The final row above with one imperfection of the arm switched off at a time (the arm's "
                  "parameters), and with noise-free markers:\n", *_table_rows(bounds), ""]
    if floors:
        lines += ["The best any constant command reaches on the clean arm (Nelder-Mead over the three duty "
                  "cycles, 8 s settles): the pose itself is not the limit.\n",
                  "| pose | arm | best constant command (mm) | command |", "|---|---|---|---|"]
        lines += [f"| {f['pose']} | {f['arm']} | {f['floor_mm']:.2f} | {', '.join(f'{u:.3f}' for u in f['u'])} |"
                  for f in floors]
        lines.append("")
    if tracking.get("runs"):
        lines += [
            "### Moving target\n",
            f"The ideal arm's markers under a rotating muscle activation (period 12 s): the tip sweeps a closed loop "
            f"of {tracking['tip_path_extent_mm'][0]:.0f} x {tracking['tip_path_extent_mm'][1]:.0f} mm. Closed loop "
            "with reference preview (the next 30 samples of the target), and without (the current target held over "
            "the horizon); open loop: the LQR law rolled out on the model along the target, and the activation that "
            f"drew the target (feed-forward). Models: the paper's 10 delays (full) and the lifting the selection "
            "chooses (8 output and 8 input delays, fitted on the same training half: input delays); "
            "closed loop mpc R=...: the previous command weight, which pulls the plan toward the model's "
            f"identified steady-state inputs. Errors from t = {tracking['error_from_s']:g} s on:\n",
            "| run | model | arm | RMS marker error (mm) | RMS tip error (mm) |", "|---|---|---|---|---|",
        ]
        for key, v in tracking["runs"].items():
            name, model, arm = key.split("/")
            lines.append(f"| {name.replace('_', ' ')} | {model} | {arm} | {v['rms_after_mm']:.1f} | "
                         f"{v['tip_rms_after_mm']:.1f} |")
        for key in ("tracking_error", "tracking_path", "animation_tracking"):
            if key in figures:
                lines.append(f"\n![{key}]({figures[key]})")
        lines.append("")
    if push.get("runs"):
        lines += [
            "### Constant side load on the tip\n",
            f"A horizontal force of {np.linalg.norm(push['force_N']):g} N on the last segment, at right angles to "
            f"the target's tip displacement, from t = {push['start_s']:g} s to the end; static pose, full model, "
            "nominal arm:\n",
            "| run | error before the load (mm) | peak after (mm) | steady state with the load (mm) | "
            "same run without load (mm) |", "|---|---|---|---|---|",
        ]
        for name, v in push["runs"].items():
            lines.append(f"| {name.replace('_', ' ')} | {_fmt(v['before_push_mm'])} | {_fmt(v['peak_after_push_mm'])} "
                         f"| {_fmt(v['steady_state_mm'], 2)} | {_fmt(v.get('steady_state_without_load_mm'), 2)} |")
        if "side_load" in figures:
            lines.append(f"\n![side load]({figures['side_load']})")
        lines.append("")
    lines += ["### Cost per sample (filter update + MPC step; the sample is 33.3 ms)\n",
              "| model | median (us) | worst p95 (us) | max (us) | solver fallbacks |", "|---|---|---|---|---|"]
    for k, v in by_model.items():
        lines.append(f"| {model_display_name(k, v['n_lift'])} | {v['step_us']:.0f} | {v['step_p95_us']:.0f} | "
                     f"{v['step_max_us']:.0f} | {v['fallbacks']} |")
    lines.append("")
    return "\n".join(lines)
