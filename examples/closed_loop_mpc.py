"""Closed-loop Koopman MPC + lifted Kalman filter on the simulated arm, start to finish.

Simulates the paper's training data (cached), fits the 10-delay HDMD model and its reductions
(the paper's modes and balanced truncation), then runs the closed-loop study of
``docs/closed_loop.md`` with the :class:`~koopmpc.control.KoopmanController`: both poses, every
model, nominal and mismatched arm, open-loop LQR beside, an ablation, what bounds the remaining
error, a moving target with reference preview and a side load. Writes ``report.md``,
``closed_loop.json``, ``closed_loop_runs.csv``, the figures and GIFs into ``--out``.

    python examples/closed_loop_mpc.py                 # the full study (a few minutes)
    python examples/closed_loop_mpc.py --quick         # 4 minutes of data, one pose, short runs

The same step runs inside ``koopmpc reproduce`` (step 6).
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

from koopmpc.datasets import paper_dataset
from koopmpc.errors import NumericalWarning
from koopmpc.experiments.closed_loop_study import run_closed_loop_study
from koopmpc.experiments.context import StudyContext
from koopmpc.experiments.observables_study import add_marker_noise
from koopmpc.files import write_json_atomic, write_text_atomic
from koopmpc.fit import fit_hdmd
from koopmpc.observables import Delays
from koopmpc.reproduce import ReproduceConfig
from koopmpc.spectral import reduce, spectrum


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small data, one pose, short runs (a CI smoke test)")
    parser.add_argument("--out", default="closed_loop_results", help="output folder")
    parser.add_argument("--cache", default=None, help="folder caching the simulated training data (NPZ)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores)")
    args = parser.parse_args(argv)

    config = ReproduceConfig.quick(seed=args.seed) if args.quick else ReproduceConfig.full(seed=args.seed)
    out = Path(args.out)
    t0 = time.perf_counter()
    clean = paper_dataset(config.duration_s, marker_noise_mm=0.0, seed=config.seed, cache_dir=args.cache,
                          progress=not args.quick)
    train_clean, verify_clean = clean.split(0.5, per_episode=True)
    train = add_marker_noise(train_clean, config.marker_noise_mm, seed=config.seed + 1)
    verify = add_marker_noise(verify_clean, config.marker_noise_mm, seed=config.seed + 2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        models = {"full": fit_hdmd(train, Delays(config.n_delays_model))}
        spec = spectrum(models["full"], train)
        counts = () if args.quick else config.mode_counts
        for n_modes in counts:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                models[str(n_modes)] = reduce(models["full"], n_modes, train, spectrum=spec)
                models[f"balanced{n_modes}"] = reduce(models["full"], n_modes, train, method="balanced")
    print(f"data and models ready in {time.perf_counter() - t0:.1f} s", flush=True)

    executor = None
    if not args.quick:
        from koopmpc.parallel import get_executor

        executor = get_executor("process", max_workers=args.workers)
    ctx = StudyContext(config=config, out=out, executor=executor, data={"train": train, "verify": verify},
                       models=models)
    try:
        section, _by_model = run_closed_loop_study(ctx)
    finally:
        if executor is not None:
            executor.close()
    out.mkdir(parents=True, exist_ok=True)
    result = {"poses": section.poses, "bounds_violations": section.bounds_violations, **section.summary}
    write_text_atomic(out / "report.md", section.report)
    write_json_atomic(out / "summary.json", result)
    print(section.report)
    print(f"total {time.perf_counter() - t0:.1f} s; results in {out}/")
    return result


if __name__ == "__main__":
    main()
