"""Files and the report section of the open-loop LQR pose study (:func:`koopmpc.experiments.poses.run_pose_study`):
CSV of the runs' numbers and error curves, and the markdown that sets them beside the paper's claims."""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from koopmpc.experiments.lqr_poses import (
    DEFAULT_Q_PER_MM2,
    DEFAULT_R_PER_DUTY2,
    LATE_AFTER_S,
    R_SENSITIVITY,
    STEADY_WINDOW_S,
    PoseRun,
)
from koopmpc.experiments.model_keys import model_display_name, model_label
from koopmpc.experiments.pose_selection import TargetPose
from koopmpc.files import atomic_open, write_text_atomic

__all__ = ["pose_report", "write_error_curves", "write_rows_csv"]


def write_rows_csv(path: Path, rows: list[dict[str, Any]]) -> Path:
    """One CSV row per dict, the union of their keys as columns (None and NaN as empty cells)."""
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with atomic_open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys)
        writer.writeheader()
        for r in rows:
            writer.writerow({k: _cell(r.get(k)) for k in keys})
    return path


def _cell(v: Any) -> Any:
    if isinstance(v, float):
        return "" if not np.isfinite(v) else repr(float(v))  # float(): numpy 2 reprs np.float64(...)
    if isinstance(v, (list, tuple)):
        return " ".join(f"{x:.6g}" if isinstance(x, float) else str(x) for x in v)
    return "" if v is None else v


def write_error_curves(path: Path, runs: Mapping[str, Mapping[str, Mapping[str, PoseRun]]]) -> Path:
    """One column of e(t) (mm) per run: ``{pose}_{model}_{variant}_mm``, rows by time."""
    columns: list[tuple[str, np.ndarray]] = []
    dt = 1.0
    for variant, per_pose in runs.items():
        for pose, per in per_pose.items():
            for key, r in per.items():
                columns.append((f"{pose}_{key}_{variant}_mm", r.error_mm))
                dt = r.dt
    if not columns:
        write_text_atomic(path, "")
        return path
    n = max(col.size for _, col in columns)
    with atomic_open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["t_s", *(name for name, _ in columns)])
        for i in range(n):
            writer.writerow([f"{i * dt:.6f}", *(repr(float(col[i])) if i < col.size else "" for _, col in columns)])
    return path


def _pct(r: PoseRun | None) -> str:
    return "n/a" if r is None else f"{r.steady_state_error_mm:.1f} ({100 * r.steady_state_ratio:.0f}%)"


def pose_report(
    poses: Mapping[str, TargetPose],
    runs: Mapping[str, Mapping[str, Mapping[str, PoseRun]]],
    keys: Sequence[str],
    failures: Mapping[str, str],
    figures: Mapping[str, str],
    seconds: float,
    elapsed: float,
    violations: int,
    arm_factory: Any,
    *,
    quick: bool,
) -> str:
    main = runs.get("deploy", {})
    late = seconds > LATE_AFTER_S + STEADY_WINDOW_S
    names = list(poses)
    lines = [
        "## 5. Open-loop LQR to two poses with mode trimming (Figs. introFig, staticLQRpose, transientLQRpose, "
        "3dHardPose)\n",
        "**Paper:** two poses the robot reached in the data; the LQR input sequence of eq. optControl "
        "\"determined in simulation\" with the full and with reduced models, and deployed to the robot open loop "
        "from rest. About 25% RMS error of the start error for the first pose; the full model does worse than the "
        "trimmed ones there (\"possibly due to noise\"), and for the second pose all but the 7-mode controller "
        "beat it at steady state (beyond 25 s).\n",
        f"**Here:** the realistic simulated arm ({arm_factory!r}: valve play, supply fluctuation, creep), started "
        "at rest and held at u = 0.3 to fill the delay window; z0 lifted from those noisy samples. The target "
        "z_ref is the paper's: the lifted state of the arm resting at the pose (the pose in every delay slot, "
        "projected onto the kept modes for a reduced model), u_ref the command that holds it best (least squares "
        "on the model's dynamics); the law u = u_ref - K (z - z_ref) is rolled out on the model for "
        f"{seconds:g} s without bounds, as the paper's input sequence was \"determined in simulation\", and the "
        "commands are clipped to the valves' active region [0.3, 0.85] when sent (exhausts 1 - u). Weights: Q = "
        f"{DEFAULT_Q_PER_MM2:g} per mm^2 on every marker coordinate, R = {DEFAULT_R_PER_DUTY2:g} per duty^2, "
        "chosen once (docs/plant.md, \"Controller weights\"; the table below shows what they reach "
        "with these weights), not tuned per model or pose. Error e(t) = RMS over the 15 markers of the distance "
        "to the target, on the arm's true (noise-free) markers; steady state = RMS of e over the last "
        f"{STEADY_WINDOW_S:g} s" + (f"; the paper's \"beyond {LATE_AFTER_S:g} s\" too" if late else "") + ". "
        + ("Quick run: the full model and one reduced model, main variant and literal law only. " if quick else "")
        + f"Runtime {elapsed:.1f} s.\n",
        "Poses (from the verification half):\n",
    ]
    for name, p in poses.items():
        lines.append(f"- **{name}**: {p.how}.")
    lines.append("")
    header = ["model"]
    for n in names:
        header += [f"{n}: steady mm", f"{n}: % of start"]
        if late:
            header.append(f"{n}: beyond {LATE_AFTER_S:g} s mm")
        header += [f"{n}: model's prediction mm", f"{n}: clipped steps"]
    lines += ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    for k in keys:
        cells = []
        r0 = next((per[k] for per in main.values() if k in per), None)
        if r0 is None:
            continue
        cells.append(model_display_name(k, r0.n_lift))
        for n in names:
            r = main.get(n, {}).get(k)
            if r is None:
                cells += ["n/a"] * (5 if late else 4)
                continue
            cells += [f"{r.steady_state_error_mm:.1f}", f"{100 * r.steady_state_ratio:.0f}%"]
            if late:
                cells.append("n/a" if r.late_error_mm is None else f"{r.late_error_mm:.1f}")
            cells += [f"{r.predicted_steady_state_mm:.1f}", f"{r.n_clipped} of {r.u.shape[0]}"]
        lines.append("| " + " | ".join(cells) + " |")
    starts = {n: next((r.start_error_mm for r in main.get(n, {}).values()), float("nan")) for n in names}
    lines.append("")
    lines.append("Start errors (at rest): " + ", ".join(f"{n} {v:.1f} mm" for n, v in starts.items()) + ". "
                 "\"Model's prediction\": the steady-state error the model itself expects of the commands sent; "
                 "the gap to the arm's is the model's error at the target.\n")
    # the other variants: bounded rollout, literal law, R sensitivity
    other = [v for v in ("least_squares_target", "rollout", "literal", *(f"R={R:g}" for R in R_SENSITIVITY))
             if v in runs]
    if other:
        titles = {"rollout": "bounds in the rollout", "literal": "paper's literal law u = -K (z - z_ref)",
                  "least_squares_target": "least-squares steady-state target"}
        header = ["model", *(f"{n}: {titles.get(v, v + ', clipped at deployment')}" for v in other for n in names)]
        lines += ["Other variants, steady-state error in mm (% of start error):\n",
                  "| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
        for k in keys:
            r0 = next((per[k] for per in main.values() if k in per), None)
            label = model_display_name(k, r0.n_lift) if r0 is not None else k
            cells = [label] + [_pct(runs[v].get(n, {}).get(k)) for v in other for n in names]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append(
            "\nThe least-squares target is koopmpc's default (`LQR(target=\"steady_state\")`): the (z_ref, u_ref) "
            "that best satisfy the model's fixed-point and output equations together; a reduced model cannot hold "
            "a measured pose exactly, and that compromise is not the state the arm has at the pose. \"Bounds in "
            "the rollout\" is `LQR.plan` with the input map: the model follows the clipped commands and the law "
            "reacts to them. The literal law u = -K (z - z_ref) has no u_ref: its closed loop settles where "
            "-K (z - z_ref) holds the model, which is not z_ref unless the model holds z_ref at zero input. The R "
            "columns show how sensitive the open-loop result is to the command weight; they were not used to "
            "choose R.\n"
        )
    for k, msg in failures.items():
        lines.append(f"Model {k}: {msg}.")
    lines.append(f"Commands or valve signals outside their bounds in all runs: {violations}.\n")
    lines.append(_findings(main))
    for name in names:
        if name in figures:
            lines.append(f"\n![{name} pose error]({figures[name]})")
    for name in names:
        if f"{name}_3d" in figures:
            lines.append(f"\n![{name} pose 3-D]({figures[name + '_3d']})")
    lines.append("")
    return "\n".join(lines)


def _findings(main: Mapping[str, Mapping[str, PoseRun]]) -> str:
    """Sentences comparing our numbers with the paper's two findings."""
    out = []
    for name, per in main.items():
        if "full" not in per or len(per) < 2:
            continue
        full = per["full"].steady_state_error_mm
        reduced = {k: r.steady_state_error_mm for k, r in per.items() if k != "full"}
        better = [k for k, v in reduced.items() if v <= full]
        worse = [k for k, v in reduced.items() if v > full]
        text = (f"**{name.capitalize()} pose:** full model {full:.1f} mm; "
                + ", ".join(f"{model_label(k)} {v:.1f} mm" for k, v in reduced.items()) + ". ")
        if better and not worse:
            text += "Every reduced model is at or below the full model's error, as in the paper."
        elif better:
            text += (f"At or below the full model's error: {', '.join(map(model_label, better))}; above it: "
                     f"{', '.join(map(model_label, worse))} (paper: the reduced models at or below the full model).")
        else:
            text += "No reduced model reaches the full model's error here, unlike the paper."
        out.append(text)
    static = main.get("static", {})
    if static:
        best_key = min(static, key=lambda k: static[k].steady_state_ratio)
        which = "the full model" if best_key == "full" else model_label(best_key)
        text = (f"**Static pose (the paper's first):** best run {100 * static[best_key].steady_state_ratio:.0f}% "
                f"of the start error ({which}); paper: about 25%.")
        out.append(text)
    misses = {k: r.info.get("target_output_error_mm") for k, r in static.items() if k.isdigit()}
    if misses and all(v is not None for v in misses.values()):
        out.append(
            "For the reduced models the model's own predicted error can exceed the arm's: their output map "
            "C V_N leaves out the dropped modes' share of the pose, so their output at the target z_ref already "
            "misses the static pose by " + ", ".join(f"{v:.1f} mm ({model_label(k)})" for k, v in misses.items())
            + ", while their coordinates, the kept eigenfunctions, still steer the arm."
        )
    other = {k: r.info.get("target_output_error_mm") for k, r in static.items() if k != "full" and not k.isdigit()}
    if other and all(v is not None for v in other.values()):
        out.append("The other reduction's output at the same target misses the static pose by "
                   + ", ".join(f"{v:.2f} mm ({model_label(k)})" for k, v in other.items()) + ".")
    out.append(
        "Differences to the paper come from the plant (a simulated arm with valve play, supply fluctuation and "
        "creep instead of the paper's physical arm), the pose choice (by the criteria above, not by hand), the law "
        "(the steady-state-corrected form; the literal one is in the second table) and the modes kept (ranked by "
        "mean |phi| over the training data as in the paper; an open-loop plan depends most on the model's steady "
        "state at the target, which the most powerful modes need not carry). An open-loop plan cannot correct "
        "what the model gets wrong, nor the hysteresis of valve play and creep, which no linear model holds; "
        "the spread between variants and weights in the second table is of the same size as the differences "
        "between mode counts, so single runs rank the models only roughly."
    )
    return "\n\n".join(out)
