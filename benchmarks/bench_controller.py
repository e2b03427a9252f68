"""Cost per sample of the KoopmanController (filter update + MPC step) at the arm's sizes.

Cases, side by side in one run, for a model shaped like the paper's 10-delay model (n = 495,
p = 45, m = 3, horizon 30, the controller's defaults) and a 2-delay one (n = 135):

* ``hand-assembled filter + MPC``: ``LiftedKalmanFilter.update`` then ``MPC.step`` (the pieces
  the controller wraps), the reference;
* ``KoopmanController.step``: the same through the object (ratio to the reference = its overhead);
* ``... with preview``: a ``(30, 45)`` target trajectory (one larger matrix-vector product);
* ``... 10% lost markers``: NaN in 10% of the readings (one-off gains from the cache after warm-up);
* ``... play model``: the valves' play inverted (``valve_play = 0.04``).

The measurement follows a closed loop on the model itself (the plant is the model plus an input
offset and 0.1 mm marker noise, so the QP's active set changes as a real loop's does). The target:
median <= 1 ms per sample at n = 495 (``target_ratio`` is the median in ms for that row).

Run: ``PYTHONPATH=. python benchmarks/bench_controller.py [--quick]``.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from benchmarks.bench_estimation import delay_system

TARGET_MS = 1.0


def _loop(step, A, B, C, y_ref, steps: int, lost: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Run ``steps`` samples of ``u = step(y, y_ref)`` on ``z+ = A z + B (u + offset)``; time per call (us)."""
    rng = np.random.default_rng(seed)
    z = np.zeros(A.shape[0])
    u = np.full(B.shape[1], 0.3)
    wall, cpu = np.empty(steps), np.empty(steps)
    offset = np.full(B.shape[1], 0.02)
    for k in range(steps):
        z = A @ z + B @ (u + offset)
        y = C @ z + 0.1 * rng.standard_normal(C.shape[0])
        if lost:
            y[rng.random(y.size) < lost] = np.nan
        c0, t0 = time.process_time(), time.perf_counter()
        u = step(y, y_ref)
        wall[k], cpu[k] = time.perf_counter() - t0, time.process_time() - c0
    return wall * 1e6, cpu * 1e6


def run(quick: bool = False) -> list[dict]:
    """Measure every case for both model sizes; one dict per case."""
    from koopmpc import KoopmanModel
    from koopmpc.control import MPC, InputMap, KoopmanController
    from koopmpc.estimation import LiftedKalmanFilter
    from koopmpc.observables import Delays

    results: list[dict] = []
    steps = 200 if quick else 1500
    im = InputMap.valves()
    for label, n_delays in (("n=495 (10 delays)", 10), ("n=135 (2 delays)", 2)):
        A, B, C, Qw = delay_system(n_delays=n_delays)
        model = KoopmanModel(A, B, C, dt=1 / 30, observables=Delays(n_delays))
        n, p, m = A.shape[0], C.shape[0], B.shape[1]
        # a reachable target: the model's steady state for a mid-range command
        z_ss = np.linalg.solve(np.eye(n) - A, B @ np.full(m, 0.55))
        y_ref = C @ z_ss
        traj = np.tile(y_ref, (30, 1)) + np.linspace(0, 1, 30)[:, None] * 0.5
        t0 = time.perf_counter()
        kw = dict(input_map=im, process_noise=Qw, marker_noise_mm=0.1)
        plain = KoopmanController(model, **kw)
        ctrls = {"KoopmanController.step": plain, "KoopmanController.step, 10% lost markers": plain,
                 "KoopmanController.step, with preview (30, 45)": plain,
                 "KoopmanController.step, play model": KoopmanController(model, valve_play=0.04, **kw)}
        setup_s = time.perf_counter() - t0
        kf = LiftedKalmanFilter(model, Qw, np.full(p, 0.01), disturbance="output", disturbance_noise=0.1,
                                mode="steady_state")
        mpc = MPC(model, 30, 1.0, 1e5, input_map=im, S=1e6)
        Mi, ci = im.model_input_map(m)
        state = {"u": np.full(m, 0.3)}

        def hand(y, ref, kf=kf, mpc=mpc, Mi=Mi, ci=ci, state=state):
            z = kf.update(y, Mi @ state["u"] + ci)
            state["u"] = mpc.step(z, ref, disturbance=kf.disturbance)
            return state["u"]

        kf.reset(np.zeros(n))
        mpc.reset(u_prev=np.full(m, 0.3))
        rows = []
        wall, cpu = _loop(hand, A, B, C, y_ref, steps, 0.0, 0)
        rows.append(("hand-assembled filter + MPC", wall, cpu))
        for case, ctrl in ctrls.items():
            ctrl.reset(np.zeros((1, p)), u_held=np.full(m, 0.3))
            lost = 0.1 if "lost" in case else 0.0
            ref = traj if "preview" in case else y_ref
            wall, cpu = _loop(ctrl.step, A, B, C, ref, steps, lost, 1)
            rows.append((case, wall, cpu))
        warm = steps // 10  # the first samples warm the caches (DAQP's working set)
        base = float(np.median(rows[0][1][warm:]))
        for case, wall, cpu in rows:
            med = float(np.median(wall[warm:]))
            rec = {"benchmark": "controller", "case": f"{label}: {case}", "n": n, "p": p,
                   "median_us": med, "p95_us": float(np.percentile(wall[warm:], 95)),
                   "max_us": float(np.max(wall[warm:])), "cpu_median_us": float(np.median(cpu[warm:])),
                   "ratio": med / base, "reps": int(wall.size - warm)}
            if case == "KoopmanController.step" and n > 100:
                rec.update(setup_s=setup_s, target_ratio=TARGET_MS, meets_target=bool(med / 1e3 <= TARGET_MS))
                rec["ratio"] = med / 1e3  # compared with the target in ms
            results.append(rec)
    return results


def _table(results: list[dict]) -> str:
    lines = ["| case | median (ms) | p95 (ms) | max (ms) | CPU median (ms) | ratio |", "|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['case']} | {r['median_us'] / 1e3:.3f} | {r['p95_us'] / 1e3:.3f} | "
                     f"{r['max_us'] / 1e3:.3f} | {r['cpu_median_us'] / 1e3:.3f} | {r['ratio']:.3g} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(_table(run(quick="--quick" in sys.argv)))
