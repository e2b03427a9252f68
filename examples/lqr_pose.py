"""Open-loop LQR to poses of the simulated arm with trimmed Koopman models (paper, Figs. staticLQRpose, 3dHardPose).

Fit a delay model on half the data, reduce it to its most powerful modes, choose a static and a
transient pose from the other half, plan the paper's LQR input sequence on each model and play it
open loop on the arm from rest; print the errors.

    python examples/lqr_pose.py            # 10 minutes of data, 10 delays, 30 s plans (a minute or two)
    python examples/lqr_pose.py --quick    # 2 minutes of data, 4 delays, 5 s plans (a few seconds)
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

from threadpoolctl import threadpool_limits

from koopmpc import Delays, NumericalWarning, fit_hdmd
from koopmpc.datasets import paper_dataset
from koopmpc.experiments.poses import choose_poses, make_lqr, run_lqr_pose
from koopmpc.plants import ArmSpec
from koopmpc.spectral import reduce, spectrum


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small data, short plans: a few seconds")
    parser.add_argument("--modes", type=int, nargs="+", default=None, help="reduced sizes (default 35 16 7)")
    parser.add_argument("--seconds", type=float, default=None, help="length of each plan (s)")
    parser.add_argument("--R", type=float, default=10.0, help="command weight per duty^2 (Q = 1 per mm^2)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache-dir", type=Path, default=None, help="reuse simulated data from here")
    parser.add_argument("--figure", type=Path, default=None, help="write a 3-D/inputs/error PNG of the last run")
    args = parser.parse_args(argv)
    # one BLAS thread: the matrices are small, and OpenBLAS threads spin badly on a busy machine
    with threadpool_limits(limits=1, user_api="blas"):
        run(args)


def run(args: argparse.Namespace) -> None:
    """Fit, reduce, choose the poses, plan and play; print the errors."""
    modes = args.modes or ([8] if args.quick else [35, 16, 7])
    seconds = args.seconds or (5.0 if args.quick else 30.0)

    data = paper_dataset(duration_s=120.0 if args.quick else 600.0, marker_noise_mm=0.1, seed=args.seed,
                         cache_dir=args.cache_dir, progress=False)
    train, verify = data.split(0.5, per_episode=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # near-unit eigenvalues and conjugate pairs are reported, not needed here
        full = fit_hdmd(train, Delays(4 if args.quick else 10))
        spec = spectrum(full, train)
        models = {"full": full} | {str(n): reduce(full, n, train, spectrum=spec) for n in modes}

    arm_factory = ArmSpec(seed=args.seed + 101, marker_noise_mm=0.1, dropout=0.0)
    poses = choose_poses(verify, seed=args.seed, rest_y=arm_factory.rest_markers_mm())
    for name, pose in poses.items():
        print(f"{name} pose: {pose.how}\n")

    print(f"{'model':>8} {'n':>4} {'pose':>10} {'start (mm)':>11} {'steady-state error (mm)':>24} "
          f"{'% of start':>10} {'clipped':>8}")
    violations = 0
    run = None
    for key, model in models.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumericalWarning)
            lqr = make_lqr(model, R=args.R)  # one Riccati solve per model, for every pose
            for name, pose in poses.items():
                run = run_lqr_pose(model, arm_factory, pose, seconds=seconds, controller=lqr, model_label=key)
                violations += run.bound_violations
                print(f"{key:>8} {model.n_lift:>4} {name:>10} {run.start_error_mm:>11.1f} "
                      f"{run.steady_state_error_mm:>24.2f} {100 * run.steady_state_ratio:>9.0f}% "
                      f"{run.n_clipped:>8}")
    print(f"\nbound violations: {violations}")
    if args.figure is not None and run is not None:
        from koopmpc.control import InputMap
        from koopmpc.plotting.control import plot_control_run

        path = plot_control_run(run, args.figure, run.y_ref, prediction=run.y_pred, input_bounds=InputMap.valves(),
                                title=f"{run.pose} pose, model {run.model}")
        print("figure:", path)


if __name__ == "__main__":
    main()
