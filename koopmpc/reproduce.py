"""``koopmpc reproduce``: the whole paper on the simulated arm, and its closed-loop extension.

Steps (each writes figures and adds its numbers to ``summary.json`` and ``report.md``):

1. data: 30 minutes of both input regimes (150 Gaussians; random steps), halves for training
   and verification (paper, Sec. Setup and Training);
2. observables study: one-step e_RMS vs training samples for monomials 1..11 and 0..10 delays
   (Figs. conv_mono, conv_delay), with robust companions and a marker-noise sweep;
3. 20-second reconstruction from a step with known inputs (Fig. predResults);
4. Koopman spectrum and mode power with the 35 kept modes (Fig. eig), reduced-model errors;
5. open-loop LQR poses with mode trimming (Figs. introFig, staticLQRpose, transientLQRpose,
   3dHardPose);
6. beyond the paper: closed-loop MPC + Kalman filter on the same poses, nominal and
   mismatched arm, and a moving target.

The steps share one :class:`~koopmpc.experiments.context.StudyContext`; what a step hands to a
later one is a typed field of it, set here from the study's return value: the reductions
(``ctx.reduction``, step 4) for the trade-off, the open-loop poses, arm and plans
(``ctx.open_loop``, step 5) for the closed loop, and the closed loop per model
(``ctx.closed_loop_by_model``, step 6) for the trade-off.
"""

from __future__ import annotations

import json
import re
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
from threadpoolctl import threadpool_limits

from koopmpc._json import to_jsonable
from koopmpc.datasets import paper_dataset
from koopmpc.errors import NumericalWarning
from koopmpc.experiments.closed_loop_study import run_closed_loop_study
from koopmpc.experiments.context import StudyContext
from koopmpc.experiments.observables_study import add_marker_noise, run_observables_study
from koopmpc.experiments.poses import run_pose_study
from koopmpc.experiments.reconstruction import run_reconstruction
from koopmpc.experiments.reduction_study import run_reduction_spectrum, run_tradeoff
from koopmpc.experiments.selection_study import run_selection_study
from koopmpc.experiments.text import format_number as _fmt
from koopmpc.files import write_bytes_atomic, write_text_atomic
from koopmpc.fit import fit_hdmd
from koopmpc.observables import Delays
from koopmpc.parallel import ExecutorKind, get_executor
from koopmpc.plants import ArmParameters
from koopmpc.plotting.plant import plot_plant_behaviour
from koopmpc.plotting.spectral import plot_eigenvalues
from koopmpc.plotting.study import plot_convergence, plot_noise_sweep, plot_reconstruction
from koopmpc.spectral import reduce, spectrum


@dataclass
class ReproduceConfig:
    """Settings of a reproduction run (``full()`` is the paper's scale, ``quick()`` for CI).

    Attributes
    ----------
    duration_s : float
        Seconds of recorded data over both regimes (paper: 1800).
    marker_noise_mm : float
        Marker noise std for the main results (an assumption; the paper gives none).
    noise_sweep_mm : tuple of float
        Noise levels of the sensitivity sweep.
    delays, monomial_orders : tuple of int
        The observables studied.
    sample_counts : tuple of int
        Training sizes of the convergence study.
    n_delays_model : int
        Delays of the model used from step 3 on (paper: 10).
    mode_counts : tuple of int
        Reduced sizes for the LQR and closed-loop studies (paper: 35, 16, 7).
    n_modes_kept : int
        Modes highlighted in the eigenvalue figure (paper: 35).
    control_seconds : float
        Length of each pose experiment on the arm.
    seed : int
        Seed of the data, the plant and every random choice.
    workers : int or None
        Processes for the sweeps (None: all cores).
    """

    duration_s: float = 1800.0
    marker_noise_mm: float = 0.1
    noise_sweep_mm: tuple[float, ...] = (0.0, 0.01, 0.1, 0.5)
    delays: tuple[int, ...] = tuple(range(11))
    monomial_orders: tuple[int, ...] = tuple(range(1, 12))
    sample_counts: tuple[int, ...] = (1000, 2000, 4000, 8000, 16000, 27000)
    sweep_delays: tuple[int, ...] = (0, 1, 2, 4, 10)
    sweep_monomials: tuple[int, ...] = (2, 3, 4)
    n_delays_model: int = 10
    mode_counts: tuple[int, ...] = (35, 16, 7)
    n_modes_kept: int = 35
    control_seconds: float = 30.0
    closed_loop: bool = True
    seed: int = 0
    workers: int | None = None
    quick_mode: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def full(cls, seed: int = 0) -> ReproduceConfig:
        """The paper's scale: 30 minutes of data, every observable, every training size."""
        return cls(seed=seed)

    @classmethod
    def quick(cls, seed: int = 0) -> ReproduceConfig:
        """A small run for CI and a first look: 3 minutes of data, fewer sizes, short control runs."""
        return cls(
            duration_s=240.0,
            sample_counts=(1200, 2400),
            noise_sweep_mm=(0.0, 0.1),
            sweep_delays=(0, 10),
            sweep_monomials=(2,),
            control_seconds=8.0,
            seed=seed,
            quick_mode=True,
        )


def _config(ctx: StudyContext) -> ReproduceConfig:
    """The reproduction's own settings (the studies read only the :class:`StudyConfig` part)."""
    assert isinstance(ctx.config, ReproduceConfig)  # (run_reproduction builds the context)
    return ctx.config


def _step_data(ctx: StudyContext) -> None:
    c = _config(ctx)
    clean = paper_dataset(duration_s=c.duration_s, marker_noise_mm=0.0, seed=c.seed, progress=True)
    train_clean, verify_clean = clean.split(0.5, per_episode=True)
    ctx.data.update(train_clean=train_clean, verify_clean=verify_clean)
    ctx.data["train"] = add_marker_noise(train_clean, c.marker_noise_mm, seed=c.seed + 1)
    ctx.data["verify"] = add_marker_noise(verify_clean, c.marker_noise_mm, seed=c.seed + 2)
    ctx.summary["data"] = {
        "duration_s": clean.duration_s,
        "dt_s": clean.dt,
        "n_samples": clean.n_samples,
        "episodes": [ep.n_samples for ep in clean.episodes],
        "train_samples": train_clean.n_samples,
        "verify_samples": verify_clean.n_samples,
    }
    ctx.summary["marker_noise_mm"] = c.marker_noise_mm
    ctx.report.append(
        "## 1. Data\n\n"
        f"{clean.duration_s / 60:.1f} minutes at {1 / clean.dt:.0f} Hz from the simulated arm (imperfections on): "
        f"half smooth superimposed Gaussians (150), half random steps, each within the valves' active "
        f"region [0.3, 0.85]. Each regime is split in time: the first half trains "
        f"({train_clean.n_samples} samples), the second verifies ({verify_clean.n_samples}). Marker noise "
        f"{c.marker_noise_mm} mm (an assumption: the paper gives none) is added for the main results.\n"
    )


def _step_plant_figure(ctx: StudyContext) -> None:
    path = plot_plant_behaviour(ctx.out / "plant_behaviour.png", seed=ctx.config.seed)
    ctx.report.append(f"### The simulated arm\n\n![plant]({ctx.figure('plant', path)})\n")


def _step_study(ctx: StudyContext) -> None:
    c = _config(ctx)
    study = run_observables_study(
        ctx.data["train"], ctx.data["verify"], delays=c.delays, monomial_orders=c.monomial_orders,
        sample_counts=c.sample_counts, executor=ctx.executor,
    )
    study.to_csv(ctx.out / "observables_study.csv")
    ctx.summary["one_step_error"] = {"delays": study.final("delays"), "monomials": study.final("monomials")}
    ctx.summary["one_step_error_robust"] = {
        "delays": study.final("delays", "aggregate"), "monomials": study.final("monomials", "aggregate")
    }
    ctx.summary["one_step_error_median"] = {
        "delays": study.final("delays", "median"), "monomials": study.final("monomials", "median")
    }
    f_delay = plot_convergence(study.rows, "delays", ctx.out / "conv_delay.png")
    f_mono = plot_convergence(study.rows, "monomials", ctx.out / "conv_mono.png")

    # noise sweep at the largest training size (and the arm without imperfections beside)
    rows: list[dict[str, Any]] = []
    largest = (max(c.sample_counts),)
    for i, nz in enumerate(c.noise_sweep_mm):
        tr = add_marker_noise(ctx.data["train_clean"], nz, seed=c.seed + 10 + i)
        ve = add_marker_noise(ctx.data["verify_clean"], nz, seed=c.seed + 20 + i)
        part = run_observables_study(tr, ve, delays=c.sweep_delays, monomial_orders=c.sweep_monomials,
                                     sample_counts=largest, executor=ctx.executor, label=str(nz))
        rows.extend(part.rows)
    f_noise = plot_noise_sweep(rows, ctx.out / "noise_sweep.png")
    # the arm without imperfections (no valve play, constant supply, no creep), noise-free markers
    clean_arm = paper_dataset(duration_s=c.duration_s, marker_noise_mm=0.0, seed=c.seed,
                              params=ArmParameters.clean(), progress=True)
    tr_clean, ve_clean = clean_arm.split(0.5, per_episode=True)
    clean_rows = run_observables_study(tr_clean, ve_clean, delays=c.sweep_delays, monomial_orders=c.sweep_monomials,
                                       sample_counts=largest, executor=ctx.executor, label="clean arm").rows
    sweep: dict[str, Any] = {}
    for r in rows:
        sweep.setdefault(r["label"], {})[f"{r['family']}_{r['size']}"] = {"rms": r["rms"], "aggregate": r["aggregate"]}
    ctx.summary["noise_sweep"] = sweep
    ctx.summary["clean_arm_noise_free"] = {
        f"{r['family']}_{r['size']}": {"rms": r["rms"], "aggregate": r["aggregate"]} for r in clean_rows
    }

    d, m = ctx.summary["one_step_error"]["delays"], ctx.summary["one_step_error"]["monomials"]
    dr, mr = ctx.summary["one_step_error_robust"]["delays"], ctx.summary["one_step_error_robust"]["monomials"]
    table = ["| observable | paper's e_RMS | ratio of sums | ", "|---|---|---|"]
    table += [f"| {k} delays | {_fmt(d[k])} | {_fmt(dr[k])} |" for k in d]
    table += [f"| monomials order {k} | {_fmt(m[k])} | {_fmt(mr[k])} |" for k in m]
    sweep_lines = ["| noise (mm) | " + " | ".join(f"{f} {s}" for f, s in _sweep_cases(rows)) + " |",
                   "|---" * (1 + len(_sweep_cases(rows))) + "|"]
    for noise_label in sweep:
        sweep_lines.append(f"| {noise_label} | " + " | ".join(
            f"{_fmt(sweep[noise_label][f'{f}_{s}']['rms'])} / {_fmt(sweep[noise_label][f'{f}_{s}']['aggregate'])}"
            for f, s in _sweep_cases(rows)) + " |")
    clean = ctx.summary["clean_arm_noise_free"]
    sweep_lines.append("| 0.0, arm without imperfections | " + " | ".join(
        f"{_fmt(clean[f'{f}_{s}']['rms'])} / {_fmt(clean[f'{f}_{s}']['aggregate'])}"
        for f, s in _sweep_cases(rows)) + " |")
    ctx.report.append(
        "## 2. Choice of observables (Figs. conv_mono, conv_delay)\n\n"
        "**Paper:** monomials get worse as their order grows (1..11); time delays get better up to 10; "
        "about 15% one-step error with 10 delays.\n\n"
        f"**Here** (marker noise {c.marker_noise_mm} mm, largest training size {max(c.sample_counts)} samples, "
        f"verification {ctx.data['verify'].n_samples} samples):\n\n" + "\n".join(table) + "\n\n"
        f"![delays]({ctx.figure('conv_delay', f_delay)})\n\n![monomials]({ctx.figure('conv_mono', f_mono)})\n\n"
        "The paper's metric divides each sample's prediction error by that sample's motion, so samples "
        "where the arm barely moves, and marker noise, dominate it; the ratio of sums does not. "
        "Sweep over marker noise (paper's e_RMS / ratio of sums; the last row is the arm without valve play, "
        "supply fluctuation and creep, noise-free):\n\n" + "\n".join(sweep_lines) + "\n\n"
        + _paper_match_sentence(ctx.summary) + "\n\n"
        f"![noise]({ctx.figure('noise_sweep', f_noise)})\n"
    )


def _paper_match_sentence(summary: dict[str, Any]) -> str:
    """Where the paper's ~15% one-step error with 10 delays is (or is not) matched here."""
    hits = [nz for nz, cases in summary["noise_sweep"].items()
            if (cases.get("delays_10", {}).get("rms") or np.inf) <= 0.2]
    clean = summary["clean_arm_noise_free"].get("delays_10", {})
    robust = summary["one_step_error_robust"]["delays"].get("10")
    parts = ["**Paper's ~15% with 10 delays:** "]
    if hits:
        parts.append(f"the paper's metric reaches <= 0.2 on the realistic arm at marker noise {', '.join(hits)} mm. ")
    else:
        parts.append("the paper's metric does not reach it on the realistic arm at any noise level swept "
                     "(the valve play makes near-stationary samples dominate it). ")
    if clean.get("rms") is not None:
        parts.append(f"On the arm without imperfections and noise-free markers it is {_fmt(clean['rms'])}. ")
    parts.append(f"The ratio of sums with 10 delays at the main noise level is {_fmt(robust)}.")
    return "".join(parts)


def _sweep_cases(rows: list[dict[str, Any]]) -> list[tuple[str, int]]:
    return sorted({(r["family"], r["size"]) for r in rows})


def _step_model(ctx: StudyContext) -> None:
    c = ctx.config
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        model = fit_hdmd(ctx.data["train"], Delays(c.n_delays_model))
    ctx.models["full"] = model
    model.save(ctx.out / "model_delays10.npz")
    err = model.one_step_errors(ctx.data["verify"])
    ctx.summary["model"] = {"n_lift": model.n_lift, "spectral_radius": model.spectral_radius,
                            "one_step_error": err.as_dict(), "fit_info": model.fit_info}


def _step_reconstruction(ctx: StudyContext) -> None:
    steps_episode = ctx.data["verify"].episodes[-1]  # the random-steps regime
    rec = run_reconstruction(ctx.models["full"], steps_episode, duration_s=20.0)
    path = plot_reconstruction(rec, ctx.out / "reconstruction.png")
    ctx.summary["reconstruction_rms_mm"] = rec.rms_mm
    ctx.summary["reconstruction_bounded"] = rec.bounded
    motion = float(np.sqrt(np.nanmean((rec.y_true - rec.y_true.mean(axis=0)) ** 2)))
    ctx.report.append(
        "## 3. Twenty-second reconstruction (Fig. predResults)\n\n"
        "**Paper:** tracks the general behaviour, misses the fast ringing, and the error stays bounded "
        "instead of compounding over hundreds of steps.\n\n"
        f"**Here:** {len(rec.t_s)} samples from a step onset in the verification steps regime, known inputs "
        f"only: RMS error {rec.rms_mm:.1f} mm over all markers (the motion itself has an RMS of "
        f"{motion:.1f} mm about its mean); error bounded: {rec.bounded}.\n\n"
        f"![reconstruction]({ctx.figure('reconstruction', path)})\n"
    )


def _step_spectrum(ctx: StudyContext) -> None:
    c = _config(ctx)
    model = ctx.models["full"]
    spec = spectrum(model, ctx.data["train"])
    kept = np.argsort(spec.power)[::-1][: c.n_modes_kept]
    path = plot_eigenvalues(spec, ctx.out / "eigenvalues.png", kept=kept)
    errors = {"full": model.one_step_errors(ctx.data["verify"]).as_dict()}
    for n_modes in c.mode_counts:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumericalWarning)
            red = reduce(model, n_modes, ctx.data["train"])
        ctx.models[str(n_modes)] = red
        errors[str(n_modes)] = red.one_step_errors(ctx.data["verify"]).as_dict()
    ctx.summary["n_modes_kept"] = c.n_modes_kept
    ctx.summary["reduced_one_step_error"] = errors
    n_unstable = int(np.sum(np.abs(spec.eigenvalues) > 1 + 1e-9))
    ctx.summary["spectrum"] = {"n_unstable": n_unstable, "max_abs_eigenvalue": float(np.abs(spec.eigenvalues).max())}
    lines = ["| model | paper's e_RMS | ratio of sums | RMSE (mm) |", "|---|---|---|---|"]
    lines += [f"| {k} | {_fmt(v['rms'])} | {_fmt(v['aggregate'])} | {_fmt(v['rmse'])} |" for k, v in errors.items()]
    others, ctx.reduction = run_reduction_spectrum(ctx, spec)
    ctx.models.update(ctx.reduction.control_models)  # the best method's models join the control studies
    ctx.summary.update(others.summary)
    ctx.report.append(
        "## 4. Koopman spectrum and mode selection (Fig. eig)\n\n"
        "**Paper:** eigenvalues with bubble size by mode power; the 35 most powerful modes (green) are kept "
        "and the model is projected onto them.\n\n"
        f"**Here:** {model.n_lift} eigenvalues of the 10-delay model, {n_unstable} outside the unit circle; "
        f"the {c.n_modes_kept} most powerful highlighted. One-step errors of the reduced models on the "
        "verification half:\n\n" + "\n".join(lines) + f"\n\n![eig]({ctx.figure('eig', path)})\n\n"
        + others.report
    )


def _step_poses(ctx: StudyContext) -> None:
    section, ctx.open_loop = run_pose_study(ctx)
    ctx.add(section)


def _step_closed_loop(ctx: StudyContext) -> None:
    section, ctx.closed_loop_by_model = run_closed_loop_study(ctx, open_loop=ctx.open_loop)
    ctx.add(section)


def _step_selection(ctx: StudyContext) -> None:
    ctx.add(run_selection_study(ctx))


def _step_reduction_tradeoff(ctx: StudyContext) -> None:
    ctx.add(run_tradeoff(ctx, ctx.reduction, ctx.closed_loop_by_model))


STEPS = (
    ("data", _step_data),
    ("plant figure", _step_plant_figure),
    ("observables study", _step_study),
    ("10-delay model", _step_model),
    ("reconstruction", _step_reconstruction),
    ("spectrum", _step_spectrum),
    ("open-loop LQR poses", _step_poses),
    ("closed-loop MPC", _step_closed_loop),
    ("reduction trade-off", _step_reduction_tradeoff),
    ("model selection", _step_selection),
)


def run_reproduction(
    config: ReproduceConfig, out: str | Path, *, executor: str = "process", scheduler: str | None = None
) -> dict[str, Any]:
    """Run every step, write figures, ``summary.json`` and ``report.md`` into ``out``.

    Parameters
    ----------
    config : ReproduceConfig
    out : path
        Output folder (created).
    executor : {"process", "sequential", "dask"}
        How the sweeps run; ``"dask"`` needs ``scheduler``.
    scheduler : str, optional
        Dask scheduler address.

    Returns
    -------
    dict
        The summary written to ``summary.json``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    # one BLAS thread in this process as in the workers: results are then bit-identical
    # whichever executor runs the sweeps, and two processes do not oversubscribe two cores
    with threadpool_limits(limits=1, user_api="blas"), get_executor(
        cast(ExecutorKind, executor), max_workers=config.workers, scheduler=scheduler
    ) as ex:
        ctx = StudyContext(config=config, out=out, executor=ex)
        ctx.summary["bounds_violations"] = 0
        for name, step in STEPS:
            if name == "closed-loop MPC" and not config.closed_loop:
                continue
            ts = time.perf_counter()
            print(f"[koopmpc reproduce] {name} ...", flush=True)
            step(ctx)
            timings[name] = round(time.perf_counter() - ts, 2)
            print(f"[koopmpc reproduce] {name} done in {timings[name]:.1f} s", flush=True)
    ctx.summary["runtime_s"] = time.perf_counter() - t0
    ctx.summary["step_runtime_s"] = timings
    ctx.summary["config"] = to_jsonable(asdict(config))
    ctx.summary["figures"] = ctx.figures
    write_text_atomic(out / "summary.json", json.dumps(to_jsonable(ctx.summary), indent=2))
    header = (
        "# koopmpc reproduction of Haggerty et al., *Modeling, Reduction, and Control of a Helically "
        "Actuated Inertial Soft Robotic Arm via the Koopman Operator*\n\n"
        f"Simulated arm (MuJoCo), seed {config.seed}, {'quick' if config.quick_mode else 'full'} run, "
        f"{ctx.summary['runtime_s']:.0f} s on this machine. Every number below was measured in this run; "
        "`summary.json` holds them in machine-readable form.\n"
    )
    write_text_atomic(out / "report.md", header + "\n" + "\n".join(ctx.report))
    return ctx.summary


def export_report(out: str | Path, docs_dir: str | Path, *, command: str) -> Path:
    """Copy a run's ``report.md`` and figures into the documentation as ``reproduction.md``.

    Images go to ``docs_dir/img/reproduction/`` and the links are rewritten; the page starts
    with the command that produced it.
    """
    out, docs_dir = Path(out), Path(docs_dir)
    img = docs_dir / "img" / "reproduction"
    img.mkdir(parents=True, exist_ok=True)
    figures = sorted(out.glob("*.png")) + sorted(out.glob("*.gif"))  # figures and animations
    for figure in figures:
        write_bytes_atomic(img / figure.name, figure.read_bytes())
    text = (out / "report.md").read_text()
    text = re.sub(r"\]\(([^)/]+\.(?:png|gif))\)", r"](img/reproduction/\1)", text)
    lines = text.splitlines()
    lines.insert(1, f"\nThis page was written by `{command}` (the run's own `report.md`, figures copied "
                    "beside it); run the same command to regenerate it.\n")
    page = docs_dir / "reproduction.md"
    write_text_atomic(page, "\n".join(lines) + "\n")
    return page
