"""Choosing the lifting on the simulated arm by multi-step prediction, beside the paper's 10 delays.

The paper fixes 10 output delays and no regularisation. :func:`run_selection_study` lets
:func:`koopmpc.selection.select` choose delays, input delays and regularisation on the training
half by leave-episodes-out cross-validation at the MPC's horizon (30 samples, 1 s), refits the
choice on the whole training half, and compares it with the paper's model on the verification
half, which neither has seen: the open-loop error 1..30 steps ahead (mm and normalised by the
markers' range) and the paper's one-step e_RMS. :func:`run_select_command` is ``koopmpc fit
--select``.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from typing import Any

from koopmpc.data import Dataset
from koopmpc.errors import NumericalWarning
from koopmpc.experiments.context import StudyContext, StudySection
from koopmpc.experiments.text import format_number
from koopmpc.observables import Delays
from koopmpc.plotting.selection import plot_prediction_errors, plot_selection
from koopmpc.prediction import range_of_outputs
from koopmpc.selection import SelectionResult, candidate_grid, ridge_reference, select

#: the reproduction's search (a subset of the default space, cheap enough for the full run)
STUDY_DELAYS = (0, 1, 2, 4, 6, 8, 10, 12, 15)
STUDY_RELATIVE_RIDGE = (0.0, 1e-8, 1e-6)
STUDY_RCOND = (1e-5,)
QUICK_DELAYS = (0, 2, 5, 10)
QUICK_RELATIVE_RIDGE = (0.0, 1e-8)
#: the MPC's horizon in samples (1 s at 30 Hz)
MPC_HORIZON = 30
#: every this many samples a start for the verification errors (the score uses stride = horizon)
VERIFY_STRIDE = 5


def study_candidates(train: Dataset, *, quick: bool = False) -> list[Any]:
    """Delays (with and without as many input delays) x ridge relative to the data's scale, plus a cut-off."""
    delays = QUICK_DELAYS if quick else STUDY_DELAYS
    liftings = [Delays(d, input_delays=du) for d in delays for du in sorted({0, d})]
    ref = ridge_reference(train)
    ridge = [r * ref for r in (QUICK_RELATIVE_RIDGE if quick else STUDY_RELATIVE_RIDGE)]
    return candidate_grid(liftings, ridge, (None, *STUDY_RCOND))


def run_selection_study(ctx: StudyContext) -> StudySection:
    """The reproduction step: select on ``ctx.data["train"]``, compare with ``ctx.models["full"]`` on verify.

    Returns
    -------
    StudySection
        ``summary``: ``{"selection": {...}}``; the report section. Writes ``selection.json``, ``selection.csv``,
        ``selected_model.npz``, ``selection_scores.png`` and ``prediction_vs_horizon.png``.
    """
    train, verify = ctx.data["train"], ctx.data["verify"]
    paper = ctx.models["full"]
    quick = bool(ctx.config.quick_mode)
    cands = study_candidates(train, quick=quick)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        result = select(train, cands, horizon=MPC_HORIZON, folds=3, executor=ctx.executor)
    search_s = time.perf_counter() - t0
    paths = result.save(ctx.out)
    rng = range_of_outputs(verify)
    errors = {}
    for label, model in (("selected", result.model), ("paper: 10 delays", paper)):
        errors[label] = model.prediction_errors(verify, MPC_HORIZON, stride=VERIFY_STRIDE, output_range=rng)
    fig = plot_prediction_errors(errors, ctx.out / "prediction_vs_horizon.png",
                                 title="open-loop prediction on the verification half")
    sel_err, pap_err = errors["selected"], errors["paper: 10 delays"]
    paper_row = next((r for r in result.table if r["observables"] == Delays(10).to_config() and r["ridge"] == 0
                      and r["rcond"] is None), None)
    summary = {
        "candidates": len(cands),
        "delays": list(QUICK_DELAYS if quick else STUDY_DELAYS),
        "search_s": search_s,
        "chosen": result.best["description"],
        "chosen_n_lift": result.model.n_lift,
        "chosen_cv_score": result.best["score"],
        "paper_cv_score": paper_row["score"] if paper_row else None,
        "verify_rmse_mm_at_30": {"selected": sel_err.at(MPC_HORIZON)["rmse"], "paper": pap_err.at(MPC_HORIZON)["rmse"]},
        "verify_nrmse_at_30": {"selected": sel_err.at(MPC_HORIZON)["nrmse"], "paper": pap_err.at(MPC_HORIZON)["nrmse"]},
        "verify_score_1_to_30": {"selected": sel_err.score(), "paper": pap_err.score()},
        "verify_one_step_rms": {"selected": result.model.one_step_errors(verify).rms,
                                "paper": paper.one_step_errors(verify).rms},
        "files": {k: str(v.name) for k, v in paths.items()},
    }
    return StudySection(report=_report(ctx, summary, result, paths, fig), summary={"selection": summary})


def _report(ctx: StudyContext, s: dict[str, Any], result: SelectionResult, paths: dict[str, Any], fig: Any) -> str:
    f = format_number
    rows = [
        "| model | lifted states | CV score (train) | RMSE at 1 s (mm) | RMSE at 1 s / range | "
        "error over 1..30 steps / range | paper's one-step e_RMS |",
        "|---|---|---|---|---|---|---|",
        f"| selected: {s['chosen']} | {s['chosen_n_lift']} | {f(s['chosen_cv_score'])} | "
        f"{f(s['verify_rmse_mm_at_30']['selected'])} | {f(s['verify_nrmse_at_30']['selected'])} | "
        f"{f(s['verify_score_1_to_30']['selected'])} | {f(s['verify_one_step_rms']['selected'])} |",
        f"| paper: 10 delays, no regularisation | {ctx.models['full'].n_lift} | {f(s['paper_cv_score'])} | "
        f"{f(s['verify_rmse_mm_at_30']['paper'])} | {f(s['verify_nrmse_at_30']['paper'])} | "
        f"{f(s['verify_score_1_to_30']['paper'])} | {f(s['verify_one_step_rms']['paper'])} |",
    ]
    return (
        "## Choosing the lifting by multi-step prediction (beyond the paper)\n\n"
        "**Paper:** 10 output delays, chosen by one-step error; no regularisation.\n\n"
        f"**Here:** `koopmpc.selection.select` searched {s['candidates']} candidates (delays "
        f"{', '.join(map(str, s['delays']))} with and without as many input delays, ridge relative to the "
        "data's scale, a rank cut-off) by 3-fold "
        "leave-episodes-out cross-validation on the training half, scoring the open-loop error 1..30 steps "
        f"(1 s, the MPC's horizon) ahead, in {s['search_s']:.1f} s. The choice, refitted on the training half, "
        "against the paper's model on the verification half (neither has seen it):\n\n"
        + "\n".join(rows)
        + f"\n\n![selection]({ctx.figure('selection_scores', paths['figure'])})\n\n"
        f"![prediction vs horizon]({ctx.figure('prediction_vs_horizon', fig)})\n\n"
        f"The full table is `{paths['csv'].name}` / `{paths['json'].name}`; the chosen model is "
        f"`{paths['model'].name}`. See the selection page of the documentation.\n"
    )


def run_select_command(args: argparse.Namespace, data: Dataset) -> int:
    """``koopmpc fit DATA --select``: the default search on the training part, scores on the rest."""
    names = ["model.npz", "selection.json", "selection.csv", "selection_scores.png"]
    args.outputs.check_all(names)
    train, test = data.split(args.train_fraction, per_episode=data.n_episodes > 1)
    result = select(train, None, horizon=args.horizon, folds=args.folds, executor=args.executor)
    model_path = result.model.save(args.outputs.claim("model.npz"))
    result.to_json(args.outputs.claim("selection.json"))
    result.to_csv(args.outputs.claim("selection.csv"))
    plot_selection(result.table, args.outputs.claim("selection_scores.png"), horizon=args.horizon, dt=data.dt)
    test_err = result.model.prediction_errors(test, args.horizon, stride=1)
    print(f"wrote {model_path}: {result.model} (selected from {len(result.table)} candidates)")
    print(json.dumps({
        "selected": result.best["description"],
        "cv_score": result.best["score"],
        "verification": {f"rmse_at_{args.horizon}": test_err.at(args.horizon)["rmse"],
                         f"nrmse_at_{args.horizon}": test_err.at(args.horizon)["nrmse"],
                         "one_step_error": result.model.one_step_errors(test).as_dict()},
    }, indent=2, default=float))
    return 0
