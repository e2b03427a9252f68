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

Side by side with another checkout of koopmpc (e.g. an older commit in a ``git worktree``):
``PYTHONPATH=. python benchmarks/bench_reduction.py --against /tmp/perf-old [--rounds 4]``
fits the models once, saves them, and times ``KoopmanController.step`` of the balanced-truncation
models and the full one in alternating subprocesses (this checkout, then the other, then the
other way round); it prints each side's median of the per-round medians, their ratio, the ratio
full / reduced per side, and the largest difference of the commands of the two checkouts along
the same samples.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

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
        span = len(y_all) - h - 20  # samples of the episode left after the warm-up
        step = _timed(lambda i: ctrl.step(y_all[h + 20 + i % span], y_ref), reps)
        est = ctrl.estimator
        u = np.clip(u_all[0], im.lower, im.upper)
        update = _timed(lambda i: est.update(y_all[h + i % span], u), reps)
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


def _worker(folder: str, reps: int) -> None:  # pragma: no cover - subprocess of compare()
    """Time the saved models' controller step with whichever koopmpc is importable; JSON to stdout."""
    import pickle

    from koopmpc import KoopmanModel, NumericalWarning
    from koopmpc.control import InputMap, KoopmanController

    folder_path = Path(folder)
    with open(folder_path / "verify.pkl", "rb") as fh:
        verify = pickle.load(fh)  # written by compare() in the same run
    y_all, u_all = verify.episodes[-1].y, verify.episodes[-1].u
    y_ref = y_all[len(y_all) // 2]
    im = InputMap.valves()
    out = {}
    for path in sorted(folder_path.glob("*.npz")):
        model = KoopmanModel.load(path)
        h = model.observables.history_length
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumericalWarning)
            ctrl = KoopmanController(model, verify, input_map=im, reconstruction_noise=False)
            ctrl.reset(y_all[:h], np.clip(u_all[: h - 1], im.lower, im.upper))
            span = len(y_all) - h
            commands = [ctrl.step(y_all[h + i % span], y_ref) for i in range(200)]
        out[path.stem] = {"n": int(model.n_lift), **_measure(model, verify, reps), "u": np.asarray(commands).tolist()}
    import koopmpc

    out["_koopmpc"] = koopmpc.__file__
    print(json.dumps(out))


def compare(other: str, rounds: int = 4, reps: int = 1500) -> list[dict]:  # pragma: no cover - manual use
    """This checkout's controller step against another checkout's, in alternating subprocesses."""
    import pickle

    models, verify = _models(False)
    here = str(Path(__file__).resolve().parents[1])
    keep = ("full", "balanced35", "balanced16", "balanced7")
    med: dict[str, dict[str, list[float]]] = {"this": {}, "other": {}}
    cmds: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as folder:
        for key in keep:
            models[key].save(Path(folder) / f"{key}.npz")
        with open(Path(folder) / "verify.pkl", "wb") as fh:
            pickle.dump(verify, fh)
        env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
        for r in range(rounds):
            order = [("this", here), ("other", other)]
            for side, root in order if r % 2 == 0 else order[::-1]:
                res = subprocess.run([sys.executable, __file__, "--worker", folder, str(reps)],
                                     env=dict(env, PYTHONPATH=root), capture_output=True, text=True, check=True)
                data = json.loads(res.stdout.strip().splitlines()[-1])
                if not str(Path(data.pop("_koopmpc")).resolve()).startswith(str(Path(root).resolve())):
                    raise RuntimeError(f"the subprocess did not import koopmpc from {root}")
                for key, rec in data.items():
                    for part in ("median_us", "filter_median_us", "mpc_median_us"):
                        med[side].setdefault(f"{key}.{part}", []).append(rec[part])
                cmds[side] = data
    rows = []
    for key in keep:
        m = {f"{side}_{part}": float(np.median(med[side][f"{key}.{part}"])) for side in ("this", "other")
             for part in ("median_us", "filter_median_us", "mpc_median_us")}
        this, that = m["this_median_us"], m["other_median_us"]
        du = float(np.max(np.abs(np.array(cmds["this"][key]["u"]) - np.array(cmds["other"][key]["u"]))))
        rows.append({"case": key, "n": cmds["this"][key]["n"], "this_us": this, "other_us": that,
                     "other_over_this": that / this, "max_abs_du": du, **m})
    for r in rows:
        r["full_over_this"] = rows[0]["this_us"] / r["this_us"]
        r["full_over_other"] = rows[0]["other_us"] / r["other_us"]
    return rows


if __name__ == "__main__":  # pragma: no cover - manual use
    if "--worker" in sys.argv:
        i = sys.argv.index("--worker")
        _worker(sys.argv[i + 1], int(sys.argv[i + 2]))
        sys.exit(0)
    if "--against" in sys.argv:
        other = sys.argv[sys.argv.index("--against") + 1]
        rounds = int(sys.argv[sys.argv.index("--rounds") + 1]) if "--rounds" in sys.argv else 4
        print("| model | n | step, other (us) | step, this (us) | other / this | full / model, other | "
              "full / model, this | max abs du | filter update other / this (us) | MPC step other / this (us) |\n"
              "|---|---|---|---|---|---|---|---|---|---|")
        for r in compare(other, rounds):
            print(f"| {r['case']} | {r['n']} | {r['other_us']:.1f} | {r['this_us']:.1f} | {r['other_over_this']:.2f} | "
                  f"{r['full_over_other']:.2f} | {r['full_over_this']:.2f} | {r['max_abs_du']:.1e} | "
                  f"{r['other_filter_median_us']:.1f} / {r['this_filter_median_us']:.1f} | "
                  f"{r['other_mpc_median_us']:.1f} / {r['this_mpc_median_us']:.1f} |")
        sys.exit(0)
    quick = "--quick" in sys.argv
    for row in run(quick):
        print(f"{row['case']:>12} n={row['n']:>3}  step {row['median_us']:8.1f} us (p95 {row['p95_us']:.1f})  "
              f"filter {row['filter_median_us']:7.1f}  mpc {row['mpc_median_us']:7.1f}  "
              f"full/this {row['ratio_to_full']:.2f}")
