"""Estimator + controller cost per sample of full and reduced models, the same settings for every size.

The arm's loop (docs/closed_loop.md): every sample a :class:`koopmpc.control.KoopmanController`
updates its steady-state lifted Kalman filter with the new markers (offset-free, output
disturbance) and solves the condensed MPC (horizon 30, DAQP) for the next command. Its weights
and filter settings are the same for every model (the controller's defaults); only the model
changes: the 10-delay model of 4 minutes of simulated arm data (n = 495, p = 45, m = 3) and its
reductions to 35, 16 and 7 states by balanced truncation (``reduce(..., method="balanced")``,
the reproduction's best method), by the paper's most powerful modes and by POD.

``ratio_to_full`` is the full model's median step time over the case's, measured side by side
in one run (timings on a shared machine are noisy; the ratio is steadier). The estimator and the
controller are also timed alone.

Run: ``PYTHONPATH=. python benchmarks/bench_reduction.py [--quick]``.
"""

from __future__ import annotations

import sys
import time
import warnings

import numpy as np


def _models(quick: bool):
    from koopmpc import Delays, NumericalWarning, fit_hdmd
    from koopmpc.datasets import paper_dataset
    from koopmpc.spectral import reduce

    data = paper_dataset(120.0 if quick else 240.0, marker_noise_mm=0.1, seed=0, progress=False)
    train, verify = data.split(0.5, per_episode=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        full = fit_hdmd(train, Delays(10))
        models = {"full": full}
        for method in ("balanced", "modes", "pod"):
            for n in ((16,) if quick else (35, 16, 7)):
                models[f"{method}{n}"] = reduce(full, n, train, method=method)
    return models, verify


def _timed(fn, reps: int) -> np.ndarray:
    out = np.empty(reps)
    for i in range(reps):
        t0 = time.perf_counter()
        fn(i)
        out[i] = time.perf_counter() - t0
    return out * 1e6


def _measure(model, verify, reps: int) -> dict:
    """Median times (us) of one model's controller step, filter update and MPC solve."""
    from koopmpc import NumericalWarning
    from koopmpc.control import InputMap, KoopmanController

    y_all, u_all = verify.episodes[-1].y, verify.episodes[-1].u
    y_ref = y_all[len(y_all) // 2]
    im = InputMap.valves()
    h = model.observables.history_length
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        ctrl = KoopmanController(model, verify, input_map=im, reconstruction_noise=False)
        ctrl.reset(y_all[:h], np.clip(u_all[: h - 1], im.lower, im.upper))
        for i in range(20):  # warm caches
            ctrl.step(y_all[h + i], y_ref)
        step = _timed(lambda i: ctrl.step(y_all[h + 20 + i % 2000], y_ref), reps)
        est = ctrl.estimator
        u = np.clip(u_all[0], im.lower, im.upper)
        update = _timed(lambda i: est.update(y_all[h + i % 2000], u), reps)
        z, d = est.z, getattr(est, "disturbance", None)
        mpc = _timed(lambda i: ctrl.mpc.step(z, y_ref, disturbance=d), reps)
    return {"median_us": float(np.median(step)), "p95_us": float(np.percentile(step, 95)),
            "filter_median_us": float(np.median(update)), "mpc_median_us": float(np.median(mpc))}


def run(quick: bool = False) -> list[dict]:
    """Median per-sample time (us) of step (filter + MPC), filter update and MPC solve, per model."""
    models, verify = _models(quick)
    reps = 200 if quick else 1500
    rows = [{"benchmark": "reduction", "case": key, "n": int(model.n_lift), **_measure(model, verify, reps),
             "reps": reps} for key, model in models.items()]
    full = next(r for r in rows if r["case"] == "full")["median_us"]
    for r in rows:
        r["ratio_to_full"] = full / r["median_us"]
    return rows


if __name__ == "__main__":  # pragma: no cover - manual use
    quick = "--quick" in sys.argv
    for row in run(quick):
        print(f"{row['case']:>12} n={row['n']:>3}  step {row['median_us']:8.1f} us (p95 {row['p95_us']:.1f})  "
              f"filter {row['filter_median_us']:7.1f}  mpc {row['mpc_median_us']:7.1f}  "
              f"full/this {row['ratio_to_full']:.2f}")
