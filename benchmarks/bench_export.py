"""The exported C controller's step (filter + MPC) beside the Python controller's, at the arm's sizes.

Cases: the paper's 10-delay model size (n = 495 lifted states, p = 45 outputs, m = 3 valve
commands) and a reduced size (n = 35), both at horizon N = 30 with
:class:`koopmpc.control.KoopmanController`'s default weights (Q per mm^2, R and S per duty^2:
see its docstring), offset-free steady-state filter, valves in [0.3, 0.85]. The models are the synthetic
arm-shaped ones of ``bench_mpc.py``, used as their own plant with process noise, 0.1 mm marker
noise and 10% lost markers. Two target schedules, switched every 50 steps:

* ``near``: poses of nearby commands around mid-range, where the bounds rarely bind;
* ``far``: poses of commands far apart (each input from one end of its range to the other), so
  that several bounds bind along the horizon after each switch.

One closed loop is run with the default Python controller (DAQP); its measurements and targets
are replayed to the Python controller with the ``kqp`` backend and to the C library (each
``kmpc_step`` timed in C, ``CLOCK_MONOTONIC``), double and float builds. ``max_du_*`` are the
largest command differences from the default Python controller; ``memory_bytes`` the C
library's constant data plus its workspace struct (all of its memory).

Run: ``PYTHONPATH=. python benchmarks/bench_export.py [--quick]`` (or ``python -m benchmarks --only export``).
"""

from __future__ import annotations

import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from benchmarks.bench_mpc import delay_model, reduced_model
from koopmpc.control import InputMap, KoopmanController
from koopmpc.errors import NumericalWarning
from koopmpc.model import KoopmanModel
from koopmpc.observables import Delays, Projected

SWITCH_EVERY = 50
PY_DEFAULT = "Python KoopmanController (daqp)"
TARGETS = {
    "near": ((0.55, 0.5, 0.6), (0.6, 0.55, 0.5), (0.5, 0.6, 0.55)),
    "far": ((0.85, 0.3, 0.6), (0.3, 0.85, 0.85), (0.7, 0.45, 0.35), (0.3, 0.3, 0.85)),
}


def koopman_models() -> dict[str, KoopmanModel]:
    """The synthetic models of ``bench_mpc.py`` with their lifts (delay window; projection of ``y``)."""
    big = delay_model()
    small = reduced_model()
    return {
        "n=495 N=30": KoopmanModel(big.A, big.B, big.C, dt=big.dt, observables=Delays(10)),
        "n=35 N=30": KoopmanModel(small.A, small.B, small.C, dt=small.dt,
                                  observables=Projected(Delays(0), np.linalg.pinv(small.C))),
    }  # fmt: skip


def closed_loop(model: KoopmanModel, ctrl: KoopmanController, schedule: str, steps: int, seed: int = 0) -> dict:
    """The model as its own plant under ``ctrl``; returns measurements, targets, commands and Python times."""
    rng = np.random.default_rng(seed)
    A, B, C = model.A, model.B, model.C
    n, p = A.shape[0], C.shape[0]
    refs = [C @ np.linalg.solve(np.eye(n) - A, B @ np.array(u)) for u in TARGETS[schedule]]
    u0 = np.full(3, 0.5)
    z = np.linalg.solve(np.eye(n) - A, B @ u0)
    y0 = C @ z
    ctrl.reset(np.tile(y0, (3, 1)), np.tile(u0, (3, 1)))
    Y, R, U, times, bound, qps, iters = [], [], [], [], [], [], []
    backend = ctrl.mpc.backend
    solve = backend.solve

    def recording_solve(q, l=None, u=None, warm_start=None):
        qps.append((np.array(q), None if l is None else np.array(l), None if u is None else np.array(u),
                    warm_start is None))  # fmt: skip
        return solve(q, l, u, warm_start)

    backend.solve = recording_solve
    lower, upper = ctrl.input_map.lower, ctrl.input_map.upper
    k_noise = min(n, p)
    for t in range(steps):
        y = C @ z + 0.1 * rng.normal(size=p)
        y[rng.random(p) < 0.1] = np.nan
        ref = refs[(t // SWITCH_EVERY) % len(refs)]
        t0 = time.perf_counter()
        u = ctrl.step(y, ref)
        times.append(time.perf_counter() - t0)
        iters.append(ctrl.status.iterations)
        plan = ctrl.mpc._plan
        bound.append(int(np.sum((plan <= lower + 1e-9) | (plan >= upper - 1e-9))) if plan is not None else 0)
        Y.append(y)
        R.append(ref)
        U.append(u)
        w = np.zeros(n)
        w[:k_noise] = 0.3 * rng.normal(size=k_noise)
        z = A @ z + B @ u + w
    del backend.solve
    return {"y": np.array(Y), "y_ref": np.array(R), "u": np.array(U), "time_s": np.array(times),
            "bound": np.array(bound), "start": (np.tile(y0, (3, 1)), np.tile(u0, (3, 1))), "qps": qps,
            "iterations": np.array(iters)}  # fmt: skip


def qp_alone(mpc, qps: list, solver) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Replay the recorded QPs of one run to a fresh backend: times (s), iterations, solutions."""
    qp = mpc.qp
    solver.set_limits(max_iter=None, time_limit=None)
    solver.setup(qp.H, qp.A_ineq, qp.l_0, qp.u_0)
    times, iters, xs = [], [], []
    for q, lo, hi, cold in qps:
        t0 = time.perf_counter()
        x, info = solver.solve(q, lo, hi, None if cold else (None, None))
        times.append(time.perf_counter() - t0)
        iters.append(info.iterations)
        xs.append(x)
    return np.array(times), np.array(iters), np.array(xs)


def _replay_python(ctrl: KoopmanController, run: dict) -> tuple[np.ndarray, np.ndarray, list]:
    ctrl.reset(*run["start"])
    U, times, iters = [], [], []
    for y, ref in zip(run["y"], run["y_ref"], strict=True):
        t0 = time.perf_counter()
        U.append(ctrl.step(y, ref))
        times.append(time.perf_counter() - t0)
        iters.append(ctrl.status.iterations)
    return np.array(U), np.array(times), iters


def run(quick: bool = False) -> list[dict]:
    """Measure both sizes and both schedules; ``quick``: fewer steps."""
    from koopmpc.export import export_c, load_c

    steps = 100 if quick else 300
    rows: list[dict] = []
    tmp = Path(tempfile.mkdtemp(prefix="koopmpc-bench-export-"))
    im = InputMap.valves()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        for case, model in koopman_models().items():
            options = {"input_map": im, "horizon": 30, "process_noise": 0.09}
            py = KoopmanController(model, **options)
            py_kqp = KoopmanController(model, solver="kqp", solver_options={"stage_vars": 3}, **options)
            out = export_c(py, tmp / case.replace(" ", "_").replace("=", ""))
            lib = {"double": load_c(out), "float": load_c(out, float_build=True)}
            for schedule in TARGETS:
                loop = closed_loop(model, py, schedule, steps)
                U_kqp, t_kqp, it_kqp = _replay_python(py_kqp, loop)
                base = {"benchmark": "export", "case": f"{case} {schedule}", "n": model.n_lift, "N": 30,
                        "steps": steps, "bound_entries_mean": float(loop["bound"].mean()),
                        "steps_with_bounds": float(np.mean(loop["bound"] > 0))}  # fmt: skip
                rows.append({**base, "method": PY_DEFAULT,
                             "median_us": 1e6 * float(np.median(loop["time_s"][1:])),
                             "p95_us": 1e6 * float(np.percentile(loop["time_s"][1:], 95)),
                             "iterations": float(np.mean(loop["iterations"])), "max_du": 0.0})  # fmt: skip
                from koopmpc.control.qp import DAQPSolver
                from koopmpc.export.qp_backend import KQPSolver

                t_d, it_d, x_d = qp_alone(py.mpc, loop["qps"], DAQPSolver())
                for label, solver in (("QP alone: DAQP (Python interface)", None),
                                      ("QP alone: kqp (ctypes)", KQPSolver(stage_vars=3))):
                    t, it, x = (t_d, it_d, x_d) if solver is None else qp_alone(py.mpc, loop["qps"], solver)
                    rows.append({**base, "method": label, "median_us": 1e6 * float(np.median(t[1:])),
                                 "p95_us": 1e6 * float(np.percentile(t[1:], 95)), "iterations": float(np.mean(it)),
                                 "max_du": float(np.abs(x - x_d).max())})  # fmt: skip
                rows.append({**base, "method": "Python KoopmanController (kqp)",
                             "median_us": 1e6 * float(np.median(t_kqp[1:])),
                             "p95_us": 1e6 * float(np.percentile(t_kqp[1:], 95)),
                             "iterations": float(np.mean(it_kqp)),
                             "max_du": float(np.abs(U_kqp - loop["u"]).max())})  # fmt: skip
                for precision, c in lib.items():
                    c.reset(*loop["start"])
                    U_c, t_c, codes = c.replay(loop["y"], loop["y_ref"])
                    rows.append({**base, "method": f"C library ({precision})",
                                 "median_us": 1e6 * float(np.median(t_c[1:])),
                                 "p95_us": 1e6 * float(np.percentile(t_c[1:], 95)),
                                 "max_us": 1e6 * float(t_c[1:].max()),
                                 "fallbacks": int(np.sum(codes != 0)),
                                 "max_du": float(np.abs(U_c - loop["u"]).max()),
                                 "memory_bytes": c.static_memory_bytes, "data_bytes": c.data_bytes,
                                 "workspace_bytes": c.workspace_bytes})  # fmt: skip
    for r in rows:
        ref = next(x for x in rows if x["case"] == r["case"] and x["method"] == PY_DEFAULT)
        r["ratio"] = r["median_us"] / ref["median_us"]
        if r["method"] == "C library (double)":
            r["target_us"] = 20.0 if r["n"] == 495 else 5.0
            r["meets_target"] = bool(r["median_us"] <= r["target_us"])
    return rows


def _table(rows: list[dict]) -> str:
    head = ("| case | method | median us | p95 us | ratio | iterations | max abs du | memory bytes "
            "| bound entries/plan |")
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        mem = f"{r['memory_bytes']}" if "memory_bytes" in r else ""
        it = f"{r['iterations']:.1f}" if "iterations" in r else ""
        lines.append(f"| {r['case']} | {r['method']} | {r['median_us']:.1f} | {r['p95_us']:.1f} | {r['ratio']:.3f} | "
                     f"{it} | {r['max_du']:.1e} | {mem} | {r['bound_entries_mean']:.1f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(_table(run(quick="--quick" in sys.argv)))
