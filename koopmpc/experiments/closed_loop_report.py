"""Summaries, figures and the report section of the closed-loop study
(:func:`koopmpc.experiments.closed_loop.run_closed_loop_study`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from koopmpc.control.input_map import InputMap
from koopmpc.experiments.closed_loop import (
    SIDE_LOAD_MAGNITUDE_N,
    ClosedLoopRun,
    _fmt,
    _model_name,
)
from koopmpc.experiments.poses import STEADY_WINDOW_S


def _targets(summary: Mapping[str, Any], keys: Sequence[str]) -> dict[str, Any]:
    """The study's targets per pose and model: mismatched CL <= OL / 5; nominal CL <= OL + 1 mm."""
    out: dict[str, Any] = {}
    for p, e in summary.items():
        for k in keys:
            ol_m, cl_m = e["mismatch_open_loop_lqr"].get(k), e["mismatch_closed_loop_mpc"].get(k)
            ol_n, cl_n = e["open_loop_lqr_replayed"].get(k), e["closed_loop_mpc"].get(k)
            out[f"{p}/{k}"] = {
                "mismatch_ratio": None if ol_m is None or cl_m is None else cl_m / ol_m,
                "mismatch_met": None if ol_m is None or cl_m is None else bool(cl_m <= ol_m / 5),
                "nominal_margin_mm": None if ol_n is None or cl_n is None else cl_n - ol_n,
                "nominal_met": None if ol_n is None or cl_n is None else bool(cl_n <= ol_n + 1.0),
            }
    return out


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
            "lookahead_s": r.info.get("lookahead_s"),
        }
    return out


def _push_summary(runs: Sequence[ClosedLoopRun], start_s: float, force_N: Sequence[float]) -> dict[str, Any]:
    out: dict[str, Any] = {"force_N": [float(f) for f in force_N], "start_s": start_s, "runs": {}}
    for r in runs:
        before = r.error_mm[(r.t >= start_s - 2.0) & (r.t < start_s)]
        out["runs"][r.name] = {
            "before_push_mm": float(np.sqrt(np.mean(before**2))) if before.size else None,
            "peak_after_push_mm": float(np.nanmax(r.error_mm[r.t >= start_s])),
            "steady_state_mm": r.steady_state_error_mm,
        }
    return out


def _figures(ctx: Any, out: Path, poses: Mapping[str, Any], keys: Sequence[str], runs: Sequence[ClosedLoopRun],
             tracking: Mapping[str, Any], push_runs: Sequence[ClosedLoopRun], push_start: float,
             quick: bool) -> dict[str, str]:
    """Error vs time (open vs closed loop), inputs with bounds + 3-D snapshots, tracking, side load."""
    from koopmpc.plotting.control import plot_control_run, plot_error_curves

    figures: dict[str, str] = {}
    styles = {"open loop, nominal": {"color": "tab:blue", "ls": "--"},
              "open loop, mismatched": {"color": "tab:red", "ls": "--"},
              "closed loop, nominal": {"color": "tab:blue"}, "closed loop, mismatched": {"color": "tab:red"}}
    for p in poses:
        curves, sty = {}, {}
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
                                    title=f"closed-loop MPC + Kalman filter, {p} pose, {_model_name(k, r.n_lift)}, "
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
        force = np.asarray(push_runs[0].info.get("force_N", [SIDE_LOAD_MAGNITUDE_N]), dtype=float)
        path = plot_error_curves(curves, out / "closed_loop_side_load.png",
                                 f"constant side load {np.linalg.norm(force):g} N on the tip from t = {push_start:g} s")
        figures["side_load"] = ctx.figure("closed_loop_side_load", path)
    return figures


def _plot_tip_paths(tracking: Mapping[str, Any], path: Path) -> Path:
    """Tip paths seen from below (x-y plane): target, closed loops, feed-forward and the best open-loop LQR."""
    from koopmpc.plotting._common import pyplot, save_figure

    plt = pyplot()
    traj = tracking["trajectory"]
    runs = list(tracking["runs"])
    arms = [a for a in ("nominal", "mismatched") if any(r.arm == a for r in runs)]
    fig, axes = plt.subplots(1, len(arms), figsize=(5.2 * len(arms), 5.0), squeeze=False)
    for ax, arm in zip(axes[0], arms):
        ax.plot(traj[:, -3], traj[:, -2], color="k", lw=2.0, label="target")
        mine = [r for r in runs if r.arm == arm]
        open_loop = [r for r in mine if r.name.startswith("open_loop_lqr")]
        shown = [r for r in mine if not r.name.startswith("open_loop_lqr")]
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


def _report(
    poses: Mapping[str, Any], keys: Sequence[str], models: Mapping[str, Any], summary: Mapping[str, Any],
    targets: Mapping[str, Any], ablation: Mapping[str, Any], tracking: Mapping[str, Any], push: Mapping[str, Any],
    timing: Mapping[str, Any], settings: Mapping[str, Any], figures: Mapping[str, str], violations: int, quick: bool,
) -> str:
    n_lift = {k: int(np.asarray(models[k].A).shape[0]) for k in keys}
    lines = [
        "## 6. Closed loop: MPC with a lifted Kalman filter (beyond the paper)\n",
        "**Question:** the paper's LQR plan runs open loop. Does feedback through a Kalman filter on the same "
        "Koopman models remove what open loop cannot (model error, a different arm, a load), with noisy and "
        "missing markers and within the valves' bounds?\n",
        f"**Setup:** the arm of the pose study (seed {settings['arm_seed']}, marker noise "
        f"{settings['marker_noise_mm']} mm) with {100 * settings['dropout']:.0f}% of marker readings lost, and the "
        "same arm mismatched (tip mass 50 g instead of 40 g, muscles 15% weaker than in training). "
        f"{settings['seconds']:g} s from rest per run; error = RMS over the 15 markers of the true markers' distance "
        f"to the target; steady state = RMS over the last {STEADY_WINDOW_S:g} s. Open loop: the pose study's LQR "
        f"plans (R = {settings['open_loop_R_per_duty2']:g} per duty^2) replayed on the same arms. Closed loop: "
        f"MPC (horizon {settings['horizon']}, Q = {settings['Q_per_mm2']:g} per mm^2; R, S = "
        f"{settings['full_model_R_S_per_duty2'][0]:g}, {settings['full_model_R_S_per_duty2'][1]:g} per duty^2 for "
        f"the full model, {settings['reduced_model_R_S_per_duty2'][0]:g}, "
        f"{settings['reduced_model_R_S_per_duty2'][1]:g} for reduced ones) on a steady-state lifted Kalman filter "
        "with an output disturbance (process noise from the model's one-step lifted residuals on the verification "
        f"half; measurement noise (0.1 mm)^2 plus the model's reconstruction error of the markers: "
        + ", ".join(f"{k} {_fmt(v, 2)} mm" for k, v in settings["reconstruction_rms_mm"].items())
        + f" RMS; disturbance random walk {settings['disturbance_noise_mm2']:g} mm^2 per sample). "
        + ("Quick run: the full model only, short runs, no ablation. " if quick else "")
        + f"Runtime {settings['runtime_s']:.1f} s.\n",
        "### Poses: open-loop LQR (the paper's method) vs closed-loop MPC + Kalman filter\n",
        "| pose | model | nominal: open loop steady / RMS (mm) | nominal: closed loop steady / RMS (mm) | "
        "mismatched: open loop steady / RMS (mm) | mismatched: closed loop steady / RMS (mm) | "
        "mismatched: closed / open | targets met |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for p in poses:
        e = summary[p]
        for k in keys:
            t = targets[f"{p}/{k}"]

            def cell(label: str, k: str = k, e: Mapping[str, Any] = e) -> str:
                return f"{_fmt(e[label].get(k))} / {_fmt(e[label + '_rms'].get(k))}"

            met = []
            if t["mismatch_met"] is not None:
                met.append(("yes" if t["mismatch_met"] else "**no**") + " (<= 1/5)")
            if t["nominal_met"] is not None:
                met.append(("yes" if t["nominal_met"] else "**no**") + " (<= +1 mm)")
            lines.append(f"| {p} | {_model_name(k, n_lift[k])} | {cell('open_loop_lqr_replayed')} | "
                         f"{cell('closed_loop_mpc')} | {cell('mismatch_open_loop_lqr')} | "
                         f"{cell('mismatch_closed_loop_mpc')} | {_fmt(t['mismatch_ratio'], 2)} | {', '.join(met)} |")
    sens = {p: summary[p].get("mismatch_open_loop_lqr_R_sensitivity", {}) for p in poses}
    if any(sens.values()):
        Rs = list(next(v for v in sens.values() if v))
        lines += ["", f"The open loop depends on its command weight (the pose study's R = "
                  f"{settings['open_loop_R_per_duty2']:g} above). Steady-state error (mm) of the open loop at other R, "
                  "nominal / mismatched arm, beside the closed loop:\n",
                  "| pose | model | " + " | ".join(f"open loop R = {R}" for R in Rs) + " | closed loop |",
                  "|---|---|" + "---|" * (len(Rs) + 1)]
        for p in poses:
            e = summary[p]
            for k in keys:
                cells = [f"{_fmt(e['nominal_open_loop_lqr_R_sensitivity'].get(R, {}).get(k))} / "
                         f"{_fmt(e['mismatch_open_loop_lqr_R_sensitivity'].get(R, {}).get(k))}" for R in Rs]
                lines.append(f"| {p} | {_model_name(k, n_lift[k])} | " + " | ".join(cells) + f" | "
                             f"{_fmt(e['closed_loop_mpc'].get(k))} / {_fmt(e['mismatch_closed_loop_mpc'].get(k))} |")
    lines.append(f"\nCommands or valve signals outside their bounds in all runs of this step: {violations}.\n")
    for key in [f"error_{p}" for p in poses] + [f"run_{p}" for p in poses]:
        if key in figures:
            lines.append(f"![{key}]({figures[key]})\n")
    if ablation:
        lines += [
            "### What each ingredient contributes (mean ± std over three arm seeds)\n",
            "Steady-state error (mm); RMS over the run in brackets.\n",
            "| model | configuration | " + " | ".join(f"{c}" for c in next(iter(ablation.values()))["cells"])
            + " | mean | mean abs. command change per sample |",
            "|---|---|" + "---|" * (len(next(iter(ablation.values()))["cells"]) + 2),
        ]
        for name, a in ablation.items():
            cells = " | ".join(f"{v['ss_mean_mm']:.2f} ± {v['ss_std_mm']:.2f} ({v['rms_mean_mm']:.1f})"
                               for v in a["cells"].values())
            lines.append(f"| {a['model']} | {name.split(' | ')[0]}: {a['settings']} | {cells} | "
                         f"{a['ss_mean_mm']:.2f} | {a['mean_abs_du']:.4f} |")
        lines.append("")
    if tracking.get("runs"):
        lines += [
            "### Moving target\n",
            f"The ideal arm's markers under a rotating muscle activation (period 12 s): the tip sweeps a closed loop "
            f"of {tracking['tip_path_extent_mm'][0]:.0f} x {tracking['tip_path_extent_mm'][1]:.0f} mm. Closed loop "
            "gets the target 0.3 s ahead (the MPC holds its target constant over the horizon); open loop: the LQR "
            "law rolled out on the model along the target, and the activation that drew the target (feed-forward). "
            f"Errors from t = {tracking['error_from_s']:g} s on:\n",
            "| run | model | arm | RMS marker error (mm) | RMS tip error (mm) |",
            "|---|---|---|---|---|",
        ]
        for key, v in tracking["runs"].items():
            name, model, arm = key.split("/")
            lines.append(f"| {name.replace('_', ' ')} | {model} | {arm} | {v['rms_after_mm']:.1f} | "
                         f"{v['tip_rms_after_mm']:.1f} |")
        for key in ("tracking_error", "tracking_path"):
            if key in figures:
                lines.append(f"\n![{key}]({figures[key]})")
        lines.append("")
    if push.get("runs"):
        lines += [
            "### Constant side load on the tip\n",
            f"A horizontal force of {np.linalg.norm(push['force_N']):g} N (direction "
            f"({', '.join(f'{f:.2f}' for f in np.asarray(push['force_N']) / np.linalg.norm(push['force_N']))}), at "
            "right angles to the target's tip displacement) on the last segment from "
            f"t = {push['start_s']:g} s to the end; static pose, full model, nominal arm:\n",
            "| run | error before the load (mm) | peak after (mm) | steady state with the load (mm) | "
            "steady state of the same run without load (mm) |",
            "|---|---|---|---|---|",
        ]
        for name, v in push["runs"].items():
            lines.append(f"| {name.replace('_', ' ')} | {_fmt(v['before_push_mm'])} | {_fmt(v['peak_after_push_mm'])} "
                         f"| {_fmt(v['steady_state_mm'])} | {_fmt(v.get('steady_state_without_load_mm'))} |")
        if "side_load" in figures:
            lines.append(f"\n![side load]({figures['side_load']})")
        lines.append("")
    if timing:
        lines += ["### Cost per sample (estimator + controller; the sample is 33.3 ms)\n",
                  "| model | median (ms) | worst p95 (ms) | max (ms) | solver fallbacks |", "|---|---|---|---|---|"]
        for k, v in timing.items():
            lines.append(f"| {_model_name(k, v['n_lift'])} | {v['median_ms']:.2f} | {v['p95_ms']:.2f} | "
                         f"{v['max_ms']:.2f} | {v['fallbacks']} |")
        lines.append("")
    return "\n".join(lines)
