"""Embed the KoopmanController (lifted Kalman filter + MPC) in your own 30 Hz loop.

What a lab's control computer runs every sample (33.3 ms)::

    y = hardware.read_markers()                        # 45 marker coordinates, mm (NaN = lost)
    u = ctrl.step(y, y_ref)                            # filter update + constrained MPC
    hardware.send_valves(ctrl.input_map.plant_inputs(u))  # inlets u, exhausts 1 - u

Only the core install is needed for this loop (numpy, scipy, the QP solvers): the simulated arm
below stands in for the hardware and is the only part that needs MuJoCo. Replace
:class:`SimulatedHardware` with your I/O, and ``--model``/``--data`` with your own fitted
model (``KoopmanModel.save``) and a recording it was not fitted on (``Dataset.save``).

    python examples/embed_controller.py                # fit on simulated data, 15 s paced at 30 Hz
    python examples/embed_controller.py --quick        # small model, 2 s, not paced (a smoke test)
    python examples/embed_controller.py --model m.npz --data verify.npz
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from koopmpc.control import InputMap, KoopmanController
from koopmpc.data import Dataset
from koopmpc.errors import NumericalWarning
from koopmpc.model import KoopmanModel
from koopmpc.plants import ArmSpec

SAMPLE_S = 1.0 / 30.0


class SimulatedHardware:
    """Stand-in for the lab's I/O: the simulated arm with marker noise and 10% lost markers."""

    def __init__(self, seed: int = 0) -> None:
        self.arm = ArmSpec(seed=seed)()
        self._y = self.arm.reset()

    def read_markers(self) -> np.ndarray:
        """The latest marker frame (45 values, mm; NaN for lost markers)."""
        return self._y

    def send_valves(self, valves: np.ndarray) -> None:
        """Hold the six valve duty cycles (inlets, exhausts) until the next call."""
        self._y = self.arm.step(valves)


def teach_pose(u: np.ndarray, seed: int, hold_s: float = 8.0) -> np.ndarray:
    """A reachable target, taught as a lab would: hold a command, average the markers of the last second."""
    hw = SimulatedHardware(seed=seed)
    valves = InputMap.valves().plant_inputs(u)
    frames = []
    for k in range(round(hold_s / SAMPLE_S)):
        hw.send_valves(valves)
        if k >= round((hold_s - 1.0) / SAMPLE_S):
            frames.append(hw.read_markers())
    return np.nanmean(np.vstack(frames), axis=0)


def fit_demo_model(quick: bool, seed: int) -> tuple[KoopmanModel, Dataset]:
    """A model fitted on simulated data (and the verification half), as the paper does."""
    from koopmpc.datasets import paper_dataset
    from koopmpc.fit import fit_hdmd
    from koopmpc.observables import Delays

    data = paper_dataset(60.0 if quick else 600.0, marker_noise_mm=0.1, seed=seed, progress=False)
    train, verify = data.split(0.5, per_episode=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        return fit_hdmd(train, Delays(2 if quick else 10)), verify


def run(model: KoopmanModel, verify: Dataset, hardware: SimulatedHardware, y_ref: np.ndarray, seconds: float,
        *, paced: bool) -> dict[str, float]:
    """The 30 Hz loop; returns timing and the final error."""
    # start at rest: hold the lowest command while the delay window fills with real samples
    input_map = InputMap.valves()
    u = input_map.lower
    history = [hardware.read_markers()]
    for _ in range(model.observables.history_length - 1):
        hardware.send_valves(input_map.plant_inputs(u))
        history.append(hardware.read_markers())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a marker lost in every rest frame stays NaN
        rest = np.nanmean(np.vstack(history), axis=0)
    # the valves' play (0.04 duty) is a property of the hardware, measured once
    ctrl = KoopmanController(model, verify, input_map=input_map, rest_output=rest, valve_play=0.04)
    ctrl.reset(np.vstack(history[:-1]), u_held=u)  # the samples seen so far; the newest goes to step()

    compute_ms, late = [], 0
    next_tick = time.perf_counter()
    for _ in range(round(seconds / SAMPLE_S)):
        t0 = time.perf_counter()
        y = hardware.read_markers()
        u = ctrl.step(y, y_ref)                              # within [0.3, 0.85] always
        compute_ms.append(1e3 * (time.perf_counter() - t0))  # filter + MPC (the simulated plant excluded)
        hardware.send_valves(ctrl.input_map.plant_inputs(u))  # [u, 1 - u]
        if paced:
            next_tick += SAMPLE_S
            wait = next_tick - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            else:
                late += 1
                next_tick = time.perf_counter()
    err = np.sqrt(np.nanmean(np.sum((hardware.arm.markers_mm - y_ref).reshape(15, 3) ** 2, axis=1)))
    return {"median_ms": float(np.median(compute_ms)), "max_ms": float(np.max(compute_ms)), "late_samples": late,
            "final_error_mm": float(err)}


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small model, 2 s, not paced")
    parser.add_argument("--model", help="a saved KoopmanModel (.npz)")
    parser.add_argument("--data", help="a saved Dataset the model was not fitted on (.npz), for the noise")
    parser.add_argument("--seconds", type=float, default=None)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.model:
        if not args.data:
            parser.error("--model needs --data (a recording to estimate the filter's noise from)")
        model, verify = KoopmanModel.load(args.model), Dataset.load(args.data)
    else:
        model, verify = fit_demo_model(args.quick, args.seed)
    y_ref = teach_pose(np.array([0.6, 0.45, 0.4]), seed=args.seed + 2)
    hardware = SimulatedHardware(seed=args.seed + 1)
    seconds = args.seconds or (2.0 if args.quick else 15.0)
    stats = run(model, verify, hardware, y_ref, seconds, paced=not args.quick)
    print(f"n_lift = {model.n_lift}: compute per sample median {stats['median_ms']:.2f} ms, max "
          f"{stats['max_ms']:.2f} ms (budget 33.3 ms), late samples {stats['late_samples']}, final error "
          f"{stats['final_error_mm']:.2f} mm")
    return stats


if __name__ == "__main__":
    main()
