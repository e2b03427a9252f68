"""Reduced models beside the paper's: one-step errors, Koopman reading and the size trade-off.

The paper (section "Selection of Koopman Modes") keeps the most powerful Koopman modes and
claims the reduced basis "decreases computational complexity without sacrificing predictive
power". :func:`run_reduction_spectrum` (step 4 of :mod:`koopmpc.reproduce`, after the paper's
own reductions) reduces the same full model by every other method of
:func:`koopmpc.spectral.reduce` to the same sizes, puts the best method's models into
``ctx.models`` under the keys ``f"{method}{n}"`` (e.g. ``"balanced16"``, beside the paper's
``"35"``, ``"16"``, ``"7"``) so that the pose and closed-loop studies run them too, and reports
the one-step errors, the eigenvalues and output-space modes beside the full model's, and the
paper's power ranking with and without a constant observable (``fit_hdmd(..., affine=True)``).
:func:`run_tradeoff` (after the closed loop) draws one-step and closed-loop error against model
size per method with the per-sample controller cost, and states which of the paper's claims
its own method reproduces and which need the better reduction.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, cast

import numpy as np

from koopmpc.datasets import paper_dataset
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.estimation.noise import noise_model
from koopmpc.experiments.closed_loop import arm_controller, run_open_loop_lqr, run_pose_controller
from koopmpc.experiments.context import ARM_SEED_OFFSET, ClosedLoopByModel, ReducedModels, StudyContext, StudySection
from koopmpc.experiments.observables_study import add_marker_noise
from koopmpc.experiments.pose_selection import choose_poses
from koopmpc.experiments.text import format_number as _fmt
from koopmpc.files import write_text_atomic
from koopmpc.fit import fit_hdmd
from koopmpc.observables import Delays
from koopmpc.plants.arm_spec import DEFAULT_DROPOUT, ArmSpec
from koopmpc.plotting.spectral import plot_output_modes, plot_reduced_eigenvalues, plot_tradeoff
from koopmpc.spectral import Spectrum, reduce, spectrum
from koopmpc.spectral.reduce import Method

__all__ = ["BEST_METHOD", "OTHER_METHODS", "model_key", "reduce_all", "run_reduction_spectrum", "run_tradeoff"]

#: The reduction the reproduction puts beside the paper's (docs/theory.md, "Model reduction").
BEST_METHOD = "balanced"
#: Further methods whose one-step errors are reported (not run in the control studies).
OTHER_METHODS = ("pod",)
#: Targets of the one-step RMSE relative to the full model, per reduced size.
ONE_STEP_TARGETS = {35: 2.0, 16: 5.0, 7: 15.0}


def model_key(method: str, n: int) -> str:
    """The ``ctx.models`` key of a reduced model: ``str(n)`` for the paper's, ``f"{method}{n}"`` otherwise."""
    return str(int(n)) if method == "modes" else f"{method}{int(n)}"


def _method_of(key: str) -> str:
    if key == "full":
        return "full"
    head = key.rstrip("0123456789")
    return head or "modes"


def _label(method: str) -> str:
    return {"modes": "modes (paper)", "pod": "POD Galerkin", "balanced": "balanced truncation"}.get(method, method)


def reduce_all(model: Any, train: Any, sizes: Sequence[int], methods: Sequence[str]) -> dict[str, Any]:
    """Every method of ``methods`` at every size: ``{model_key(method, n): reduced model}``."""
    out: dict[str, Any] = {}
    for method in methods:
        for n in sizes:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", NumericalWarning)
                # reduce checks the name (one of spectral.reduce.Method)
                out[model_key(method, n)] = reduce(model, int(n), train, method=cast(Method, method))
    return out


#: Frequencies (Hz) at which reduced models' input-output maps are compared with the full model's.
RESPONSE_FREQUENCIES_HZ = (0.05, 0.2, 0.5, 1.0, 2.0)


def frequency_response_error(full: Any, reduced: Any, freqs_hz: Sequence[float] = RESPONSE_FREQUENCIES_HZ) -> float:
    """Largest relative error ``||G_r - G||_2 / ||G||_2`` of the transfer matrix ``C (e^{iwT} I - A)^{-1} B``."""
    worst = 0.0
    for f in freqs_hz:
        z = np.exp(2j * np.pi * float(f) * float(full.dt))
        g = [np.asarray(m.C) @ np.linalg.solve(z * np.eye(m.n_lift) - np.asarray(m.A), np.asarray(m.B))
             for m in (full, reduced)]
        worst = max(worst, float(np.linalg.norm(g[1] - g[0], 2) / np.linalg.norm(g[0], 2)))
    return worst


def _affine_ranking(ctx: StudyContext, sizes: Sequence[int]) -> dict[str, Any]:
    """The paper's power ranking on the model fitted with a constant observable (one exact offset mode)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        affine = fit_hdmd(ctx.data["train"], Delays(ctx.config.n_delays_model), affine=True)
        spec = spectrum(affine, ctx.data["train"])
        errors = {"full": affine.one_step_errors(ctx.data["verify"]).rmse}
        for n in sizes:
            errors[str(n)] = reduce(affine, int(n), ctx.data["train"], spectrum=spec).one_step_errors(
                ctx.data["verify"]).rmse
    lam = spec.eigenvalues
    top = np.argsort(spec.power)[::-1][:5]
    return {"one_step_rmse_mm": errors, "eigenvalue_one": bool(np.any(lam == 1.0)),
            "second_magnitude": float(np.sort(np.abs(lam))[::-1][1]),
            "top_power_eigenvalues": [[float(z.real), float(z.imag)] for z in lam[top]]}


def run_reduction_spectrum(ctx: StudyContext, spec: Spectrum) -> tuple[StudySection, ReducedModels]:
    """Reduce ``ctx.models["full"]`` by every method; numbers, figures and the report's lines.

    Parameters
    ----------
    ctx : StudyContext
        ``ctx.models`` (``"full"`` and the paper's ``str(n)``), ``ctx.data["train"]`` /
        ``["verify"]``, ``ctx.config.mode_counts``, ``ctx.out``, ``ctx.figure``.
    spec : Spectrum
        The full model's spectrum with power (the paper's Fig. eig).

    Returns
    -------
    StudySection
        ``summary``: ``{"reduction": ...}``; the report's lines.
    ReducedModels
        Every reduced model (the paper's and the other methods'), the best method's models for
        the control studies (``control_models``) and the one-step errors for the trade-off.
    """
    t0 = time.perf_counter()
    c = ctx.config
    sizes = tuple(int(n) for n in c.mode_counts)
    full = ctx.models["full"]
    verify = ctx.data["verify"]
    others = reduce_all(full, ctx.data["train"], sizes, (BEST_METHOD, *OTHER_METHODS))
    control_models = {model_key(BEST_METHOD, n): others[model_key(BEST_METHOD, n)] for n in sizes}
    reduced_models = {**{str(n): ctx.models[str(n)] for n in sizes if str(n) in ctx.models}, **others}
    full_err = full.one_step_errors(verify)
    table: dict[str, dict[str, Any]] = {"full": {"method": "full", "n_lift": full.n_lift, **full_err.as_dict()}}
    for key, model in reduced_models.items():
        e = model.one_step_errors(verify)
        table[key] = {"method": _method_of(key), "n_lift": model.n_lift, **e.as_dict(),
                      "ratio_to_full": e.rmse / full_err.rmse,
                      "spectral_radius": model.spectral_radius,
                      "lift": model.fit_info.get("lift", "eigenfunctions")}
    for key, model in reduced_models.items():
        table[key]["frequency_response_error"] = frequency_response_error(full, model)
    affine = _affine_ranking(ctx, sizes)
    reduction = ReducedModels(models=reduced_models, control_models=control_models,
                              one_step_rmse_mm={k: v["rmse"] for k, v in table.items()},
                              n_lift={k: v["n_lift"] for k, v in table.items()})
    write_text_atomic(Path(ctx.out) / "reduction_one_step.json",
                      json.dumps({"models": table, "affine": affine}, indent=2, default=float))
    mid = sizes[len(sizes) // 2] if sizes else None
    figs = {}
    if mid is not None:
        shown = {_label(m): reduced_models[model_key(m, mid)] for m in ("modes", *OTHER_METHODS, BEST_METHOD)
                 if model_key(m, mid) in reduced_models}
        figs["eig"] = ctx.figure("reduced_eigenvalues", plot_reduced_eigenvalues(
            spec, shown, Path(ctx.out) / "reduced_eigenvalues.png",
            title=f"{mid}-state reductions of the {full.n_lift}-state model"))
        figs["modes"] = ctx.figure("output_modes", plot_output_modes(
            {"full": full, **shown}, Path(ctx.out) / "output_modes.png",
            title="Slowest modes in marker space (norm per marker)"))
    elapsed = time.perf_counter() - t0
    summary = {"one_step": table, "affine_power_ranking": affine, "best_method": BEST_METHOD, "runtime_s": elapsed}
    report = _spectrum_report(table, affine, sizes, figs, full_err.rmse, elapsed)
    return StudySection(report=report, summary={"reduction": summary}), reduction


def _spectrum_report(table: Mapping[str, Any], affine: Mapping[str, Any], sizes: Sequence[int],
                     figs: Mapping[str, str], full_rmse: float, elapsed: float) -> str:
    methods = ["modes", *OTHER_METHODS, BEST_METHOD]
    head = "| states | " + " | ".join(f"{_label(m)}: RMSE mm (x full)" for m in methods) + " | target |"
    lines = [head, "|---" * (len(methods) + 2) + "|"]
    for n in sizes:
        cells = []
        for m in methods:
            row = table.get(model_key(m, n))
            cells.append("n/a" if row is None else f"{row['rmse']:.3g} ({row['ratio_to_full']:.3g}x)")
        target = ONE_STEP_TARGETS.get(int(n))
        lines.append(f"| {n} | " + " | ".join(cells) + f" | {f'<= {target:g}x' if target else ''} |")
    aff = affine["one_step_rmse_mm"]
    aff_line = ("| power ranking | full | " + " | ".join(str(n) for n in sizes) + " |\n|---" * 1
                + "|---" * (len(sizes) + 1) + "|\n"
                + "| raw coordinates (paper) | " + _fmt(full_rmse) + " | "
                + " | ".join(_fmt(table.get(str(n), {}).get("rmse")) for n in sizes) + " |\n"
                + "| with a constant observable | " + _fmt(aff.get("full")) + " | "
                + " | ".join(_fmt(aff.get(str(n))) for n in sizes) + " |")
    best = {n: table.get(model_key(BEST_METHOD, n)) for n in sizes}
    met = [n for n, r in best.items() if r and ONE_STEP_TARGETS.get(int(n)) and
           r["ratio_to_full"] <= ONE_STEP_TARGETS[int(n)]]
    text = [
        "### Reductions beside the paper's\n",
        "The same full model reduced to the same sizes by two data-driven methods (docs/theory.md, \"Model "
        "reduction\"): a Galerkin projection onto the leading principal directions of the lifted training "
        "states (POD, the DMD way: z_r = U_r^T z), and balanced truncation with the marginal mode (the markers' "
        "offset, |lambda| >= 0.999) kept exactly, truncated about the steady state at the mean training input, "
        "whose lift is a least-squares state estimate from the measured history. One-step RMSE over marker "
        f"coordinates on the verification half (full model {full_rmse:.3g} mm):\n",
        "\n".join(lines) + "\n",
        f"Balanced truncation meets the size targets at {', '.join(map(str, met)) or 'none'} of "
        f"{', '.join(map(str, sizes))} states. Its models go to the pose and closed-loop studies as "
        f"\"{BEST_METHOD}N\" beside the paper's; POD is reported here only: its one-step errors are good, but it "
        "keeps the directions the data fill, not the inputs' effect on the outputs, which is what a controller "
        "uses. Largest relative error of the transfer matrix C (zI - A)^-1 B against the full model's over "
        f"{', '.join(f'{f:g}' for f in RESPONSE_FREQUENCIES_HZ)} Hz: "
        + "; ".join(f"{_label(m)} " + ", ".join(
            f"{n}: {_fmt(table.get(model_key(m, n), {}).get('frequency_response_error'), 2)}" for n in sizes)
            for m in methods)
        + " (docs/theory.md shows POD's 16-state model with the full model's MPC and filter driving the arm "
        "away).\n",
        "The paper's power ranking with and without a constant observable (fit_hdmd(..., affine=True): the "
        f"offset becomes one mode of eigenvalue exactly 1, the next |lambda| {affine['second_magnitude']:.4f}), "
        "one-step RMSE in mm:\n",
        aff_line + "\n",
        "The constant observable removes the offset's smearing over slow modes, but the power ranking stays "
        "poor: mean |phi| measures how much of the lifted state a mode carries, not how much of the outputs it "
        "explains or how strongly the inputs drive it; modes of large power cancel each other in the outputs.\n",
    ]
    if "eig" in figs:
        text.append(f"![reduced eigenvalues]({figs['eig']})\n\n![output modes]({figs['modes']})\n")
    text.append(f"Runtime {elapsed:.1f} s.\n")
    return "\n".join(text)


# ============================================================================ trade-off
def _closed_loop_number(entry: Any, field: str) -> float | None:
    """A number of ``closed_loop_by_model[key]``: a float, or the mean of a dict/list of floats."""
    if not isinstance(entry, Mapping) or entry.get(field) is None:
        return None
    v = entry[field]
    if isinstance(v, Mapping):
        v = list(v.values())
    if isinstance(v, (list, tuple)):
        vals = [float(x) for x in v if x is not None and np.isfinite(float(x))]
        return float(np.mean(vals)) if vals else None
    return float(v) if np.isfinite(float(v)) else None


def run_tradeoff(ctx: StudyContext, reduction: ReducedModels | None,
                 closed_loop_by_model: ClosedLoopByModel | None = None) -> StudySection:
    """The trade-off figure and the verdict on the paper's claims (after the closed-loop step).

    Parameters
    ----------
    ctx : StudyContext
        ``ctx.config.mode_counts``, ``ctx.out``, ``ctx.figure`` and ``ctx.summary["poses"]``
        (open-loop LQR).
    reduction : ReducedModels, optional
        From :func:`run_reduction_spectrum` (the one-step errors and sizes).
    closed_loop_by_model : ClosedLoopByModel, optional
        From the closed-loop study (``{key: {"n_lift", "steady_state_mm", "rms_mm", "step_us"}}``);
        None when it did not run.

    Returns
    -------
    StudySection
        ``summary``: ``{"reduction_tradeoff": rows}``; the report section.
    """
    one_step: Mapping[str, float] = reduction.one_step_rmse_mm if reduction is not None else {}
    sizes_by_key: Mapping[str, int] = reduction.n_lift if reduction is not None else {}
    cl = closed_loop_by_model or {}
    rows = []
    for key in sorted(set(one_step) | set(cl)):
        method = _method_of(key)
        entry = cl.get(key)
        n = sizes_by_key.get(key) or (entry or {}).get("n_lift")
        if n is None:
            continue
        rows.append({"key": key, "method": _label(method) if method != "full" else "full", "n_lift": int(n),
                     "one_step_mm": one_step.get(key),
                     "closed_loop_mm": _closed_loop_number(entry, "steady_state_mm"),
                     "closed_loop_rms_mm": _closed_loop_number(entry, "rms_mm"),
                     "step_us": _closed_loop_number(entry, "step_us")})
    path = plot_tradeoff(rows, Path(ctx.out) / "reduction_tradeoff.png",
                         title="Model size: one-step and closed-loop error, controller cost")
    fig = ctx.figure("reduction_tradeoff", path)
    write_text_atomic(Path(ctx.out) / "reduction_tradeoff.json", json.dumps(rows, indent=2, default=float))
    return StudySection(report=_tradeoff_report(rows, fig, bool(cl), ctx), summary={"reduction_tradeoff": rows})


def _tradeoff_report(rows: Sequence[Mapping[str, Any]], fig: str, have_cl: bool, ctx: StudyContext) -> str:
    by_key = {r["key"]: r for r in rows}
    full = by_key.get("full", {})
    sizes = [int(n) for n in ctx.config.mode_counts]
    lines = ["| states | " + " | ".join(f"{_label(m)}: one-step / closed-loop mm / us" for m in
                                         ("modes", BEST_METHOD)) + " |", "|---|---|---|"]
    for n in sizes:
        cells = []
        for m in ("modes", BEST_METHOD):
            r = by_key.get(model_key(m, n), {})
            cells.append(f"{_fmt(r.get('one_step_mm'))} / {_fmt(r.get('closed_loop_mm'))} / "
                         f"{_fmt(r.get('step_us'))}")
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    lines.append(f"| full ({full.get('n_lift', 'n/a')}) | {_fmt(full.get('one_step_mm'))} / "
                 f"{_fmt(full.get('closed_loop_mm'))} / {_fmt(full.get('step_us'))} | |")
    claims = _claims(by_key, sizes, ctx)
    note = "" if have_cl else ("\nThe closed loop did not run in this reproduction (or left no per-model numbers): "
                               "only the one-step errors are drawn.\n")
    return ("## 7. Model size trade-off and the paper's reduction claims\n\n"
            "One-step RMSE (verification half), closed-loop steady-state error (section 6, mean over its poses "
            "and arms) and estimator + controller time per sample, per reduction method and size:\n\n"
            + "\n".join(lines) + "\n" + note + "\n" + claims + f"\n\n![trade-off]({fig})\n")


def _claims(by_key: Mapping[str, Any], sizes: Sequence[int], ctx: StudyContext) -> str:
    full = by_key.get("full", {})
    f1 = full.get("one_step_mm")
    out = ["**Which of the paper's claims hold here:**\n"]
    if f1:
        paper = {n: by_key.get(str(n), {}).get("one_step_mm") for n in sizes}
        best = {n: by_key.get(model_key(BEST_METHOD, n), {}).get("one_step_mm") for n in sizes}
        def listing(values: Mapping[int, Any], what: str) -> str:
            return ", ".join(f"{n} {what} {_fmt(v)} mm ({_fmt(v / f1 if v else None)}x)" for n, v in values.items())

        paper_ok = all(v is not None and v <= ONE_STEP_TARGETS.get(n, np.inf) * f1 for n, v in paper.items())
        best_ok = all(v is not None and v <= ONE_STEP_TARGETS.get(n, np.inf) * f1 for n, v in best.items())
        verdict = {True: "**reproduced** (within 2x / 5x / 15x of the full model at 35 / 16 / 7)",
                   False: "**not reproduced**"}
        out.append(
            "- *\"Decreases computational complexity without sacrificing predictive power\"* (one-step "
            f"prediction, full model {_fmt(f1)} mm): with the paper's mode selection {verdict[paper_ok]}: "
            f"{listing(paper, 'modes')}; with balanced truncation {verdict[best_ok]}: {listing(best, 'states')}.")
    poses = ctx.summary.get("poses", {})
    for name, entry in poses.items():
        ol = entry.get("open_loop_lqr") or {}
        if "full" not in ol:
            continue
        f = ol["full"]
        paper = {n: ol[str(n)] for n in sizes if ol.get(str(n)) is not None}
        best = {n: ol[model_key(BEST_METHOD, n)] for n in sizes if ol.get(model_key(BEST_METHOD, n)) is not None}
        out.append(
            f"- *Reduced LQR models at or below the full model's error* ({name} pose, open loop, full "
            f"{f:.1f} mm): paper's modes {', '.join(f'{n}: {v:.1f}' for n, v in paper.items())} mm "
            f"({sum(v <= f for v in paper.values())} of {len(paper)} at or below); balanced "
            f"{', '.join(f'{n}: {v:.1f}' for n, v in best.items())} mm "
            f"({sum(v <= f for v in best.values())} of {len(best)}). Single open-loop runs differ by about as much "
            "between R and variants (section 5), so this claim is weakly tested either way.")
    cl = {k: r.get("closed_loop_mm") for k, r in by_key.items() if r.get("closed_loop_mm") is not None}
    if "full" in cl:
        cost = {k: r.get("step_us") for k, r in by_key.items() if r.get("step_us")}
        out.append(
            "- *Beyond the paper, closed loop with the controller's defaults (one rule for every model: the paper's "
            "mode truncations fail its model check and run as internal models, section 6):* steady-state "
            + ", ".join(f"{k}: {_fmt(v, 2)} mm" for k, v in cl.items())
            + (("; cost per sample " + ", ".join(f"{k}: {_fmt(v, 3)} us" for k, v in cost.items())) if cost else "")
            + ".")
    return "\n".join(out)


# ============================================================================ closed-loop check
def closed_loop_check(models: Mapping[str, Any], verify: Any, *, seed: int = 0, seconds: float = 30.0,
                      marker_noise_mm: float = 0.1, arm_seeds: Sequence[int] | None = None,
                      **controller_options: Any) -> list[dict[str, Any]]:
    """Every model in closed loop on both poses, nominal and mismatched arm, with the same controller settings.

    The arm's :func:`~koopmpc.experiments.closed_loop.arm_controller` (the library's
    :class:`~koopmpc.control.KoopmanController` defaults, identical for every model) on the
    closed-loop study's arms (each seed of ``arm_seeds``, default ``seed + 101`` as in the
    reproduction, marker noise, 10% lost readings), and the pose study's open-loop LQR plan of the
    same model on the same arms. Each model's noise model is estimated once for all arm seeds.

    Returns
    -------
    list of dict
        One row per (model, arm, pose): steady-state and RMS error (mm) closed and open loop,
        the controller's median time per sample (ms), the arm's seed.
    """
    seeds = [seed + ARM_SEED_OFFSET] if arm_seeds is None else [int(a) for a in arm_seeds]
    noises = {key: noise_model(model, verify) for key, model in models.items()}
    rows = []
    for arm_seed in seeds:
        nominal = ArmSpec(seed=arm_seed, marker_noise_mm=marker_noise_mm, dropout=DEFAULT_DROPOUT)
        mismatched = ArmSpec.mismatched(seed=arm_seed, marker_noise_mm=marker_noise_mm, dropout=DEFAULT_DROPOUT)
        rest_y = nominal.rest_markers_mm()
        poses = choose_poses(verify, seed=seed, rest_y=rest_y)
        for key, model in models.items():
            ctrl = arm_controller(model, noises[key], rest_output=rest_y, **controller_options)
            for arm in (nominal, mismatched):
                for name, pose in poses.items():
                    rows.append({"model": key, "n_lift": int(model.n_lift), "arm": arm.label, "arm_seed": arm_seed,
                                 "pose": name, **_closed_and_open(ctrl, model, arm, pose, seconds, rest_y, key)})
    return rows


def _closed_and_open(ctrl: Any, model: Any, arm: ArmSpec, pose: Any, seconds: float, rest_y: np.ndarray,
                     key: str) -> dict[str, Any]:
    """One closed-loop run and the model's open-loop LQR plan on the same arm and pose: errors (mm), step time (ms)."""
    closed = run_pose_controller(ctrl, arm, pose, seconds, model_label=key)
    open_ss: float | None
    open_rms: float | None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        try:
            opened = run_open_loop_lqr(model, arm, pose, seconds, rest_output=rest_y, model_label=key)
            open_ss, open_rms = opened.steady_state_error_mm, opened.rms_error_mm
        except KoopmpcError:  # an LQR that cannot be built is reported as missing
            open_ss = open_rms = None
    return {"steady_state_mm": closed.steady_state_error_mm, "rms_mm": closed.rms_error_mm,
            "step_ms": closed.step_time_ms.get("median"),
            "open_loop_steady_state_mm": open_ss, "open_loop_rms_mm": open_rms}


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m koopmpc.experiments.reduction_study``: one-step errors and the closed-loop check."""
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--duration", type=float, default=1800.0, help="seconds of simulated data (paper: 1800)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sizes", default="16", help="comma-separated reduced sizes")
    ap.add_argument("--methods", default="modes,pod,balanced")
    ap.add_argument("--cache", default=None, help="folder caching the simulated data")
    ap.add_argument("--no-closed-loop", action="store_true")
    ap.add_argument("--closed-loop-models", default=None, help="comma-separated keys to run in closed loop "
                    "(default: all)")
    ap.add_argument("--arm-seeds", default=None, help="comma-separated seeds of the closed-loop arms (default: "
                    "seed + 101, the reproduction's)")
    ap.add_argument("--out", default=None, help="JSON file for the rows")
    args = ap.parse_args(argv)
    clean = paper_dataset(args.duration, marker_noise_mm=0.0, seed=args.seed, cache_dir=args.cache, progress=False)
    tr, ve = clean.split(0.5, per_episode=True)
    train, verify = add_marker_noise(tr, 0.1, seed=args.seed + 1), add_marker_noise(ve, 0.1, seed=args.seed + 2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        full = fit_hdmd(train, Delays(10))
    sizes = [int(s) for s in args.sizes.split(",") if s]
    models = {"full": full, **reduce_all(full, train, sizes, [m for m in args.methods.split(",") if m])}
    f1 = full.one_step_errors(verify).rmse
    out: dict[str, Any] = {"one_step_rmse_mm": {}, "closed_loop": []}
    for key, model in models.items():
        e = model.one_step_errors(verify).rmse
        out["one_step_rmse_mm"][key] = e
        print(f"{key:>12} n={model.n_lift:>3} one-step RMSE {e:.4f} mm ({e / f1:.2f}x full), "
              f"transfer-matrix error {frequency_response_error(full, model):.3f}", flush=True)
    if not args.no_closed_loop:
        keys = args.closed_loop_models.split(",") if args.closed_loop_models else list(models)
        arm_seeds = [int(s) for s in args.arm_seeds.split(",") if s] if args.arm_seeds else None
        for row in closed_loop_check({k: models[k] for k in keys}, verify, seed=args.seed, arm_seeds=arm_seeds):
            out["closed_loop"].append(row)
            print(f"{row['model']:>12} {row['arm']:>10} {row['arm_seed']:>4} {row['pose']:>9}: closed "
                  f"{row['steady_state_mm']:.2f} / "
                  f"{row['rms_mm']:.2f} mm, open {_fmt(row['open_loop_steady_state_mm'])} / "
                  f"{_fmt(row['open_loop_rms_mm'])} mm, {_fmt(row['step_ms'])} ms", flush=True)
    if args.out:
        write_text_atomic(Path(args.out), json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":  # pragma: no cover - command line
    raise SystemExit(main())
