"""``koopmpc control``: drive the simulated arm to a pose with a saved model.

The target is the steady pose of the noise-free arm under a chosen inlet command (the
controller trials of ``docs/plant.md`` use ``u = (0.7, 0.45, 0.35)``). ``--controller lqr`` plays the
paper's open-loop LQR plan; ``--controller mpc`` closes the loop with the
:class:`~koopmpc.control.KoopmanController` (lifted Kalman filter + MPC; noisy markers, 10% of
readings lost).
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

from koopmpc._json import to_jsonable
from koopmpc.data import Dataset
from koopmpc.datasets import settled_pose
from koopmpc.errors import KoopmpcError
from koopmpc.experiments.closed_loop import ClosedLoopRun, arm_controller, run_pose_controller
from koopmpc.experiments.lqr_poses import PoseRun, run_lqr_pose
from koopmpc.files import write_json_atomic
from koopmpc.model import KoopmanModel
from koopmpc.plants import ArmSpec, HelicalArm
from koopmpc.plotting.control import plot_control_run
from koopmpc.spectral import reduce


def target_pose(u: Any, *, seed: int = 0, settle_s: float = 10.0) -> np.ndarray:
    """Marker vector (45,) in mm of the noise-free arm settled under inlet command ``u`` (3,)."""
    u = np.asarray(u, dtype=float)
    if u.shape != (3,) or not np.all((u >= 0.3) & (u <= 0.85)):
        raise KoopmpcError(f"target-u must be three duty cycles in [0.3, 0.85], got {u.tolist()}")
    return settled_pose(HelicalArm(seed=seed, marker_noise_mm=0.0), u, settle_s=settle_s).markers_mm.reshape(-1)


def run_control_command(args: argparse.Namespace) -> int:
    """Run the ``control`` subcommand (see :func:`koopmpc.cli.build_parser`)."""
    model = KoopmanModel.load(args.model)
    if args.modes is not None:
        if args.data is None:
            raise KoopmpcError("--modes needs --data (the training data that weighs the modes' power)")
        model = reduce(model, args.modes, Dataset.load(args.data))
    y_ref = target_pose(args.target_u, seed=args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    run: PoseRun | ClosedLoopRun
    if args.controller == "lqr":
        run = run_lqr_pose(model, ArmSpec(seed=args.seed, marker_noise_mm=0.1, dropout=0.0), y_ref,
                           seconds=args.seconds)
        summary = {"controller": "open-loop LQR", "steady_state_error_mm": run.steady_state_error_mm,
                   "start_error_mm": run.start_error_mm, "clipped_steps": run.n_clipped,
                   "bound_violations": run.bound_violations}
    else:
        if args.data is None:
            raise KoopmpcError("--controller mpc needs --data (a recording the model was not fitted on, for the "
                               "filter's noise)")
        arm = ArmSpec(seed=args.seed)
        ctrl = arm_controller(model, Dataset.load(args.data), rest_output=arm.rest_markers_mm())
        run = run_pose_controller(ctrl, arm, y_ref, args.seconds)
        summary = {"controller": "closed loop: KoopmanController (lifted Kalman filter + MPC)",
                   "steady_state_error_mm": run.steady_state_error_mm, "rms_error_mm": run.rms_error_mm,
                   "start_error_mm": run.start_error_mm, "bound_violations": run.bound_violations,
                   "solver_fallbacks": run.n_fallbacks}
    summary.update(model=str(model), target_u=list(args.target_u), seconds=args.seconds)
    outputs = getattr(args, "outputs", None)  # koopmpc.cli's checked --out (refuses old files)
    png, js = (f"control_{args.controller}.{ext}" for ext in ("png", "json"))
    fig = plot_control_run(run, outputs.claim(png) if outputs else args.out / png, y_ref)
    write_json_atomic(outputs.claim(js) if outputs else args.out / js, summary)
    print(json.dumps(to_jsonable(summary), indent=2))
    print(f"wrote {fig}")
    return 0
