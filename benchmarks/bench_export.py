"""The exported C controller's step (filter + MPC) beside the Python controller's, on the arm's own models.

Primary cases, the arm's models (``docs/embedded.md``): the paper's 10-delay Hankel DMD model
(n = 495 lifted states, p = 45 outputs, m = 3 valve commands) fitted on the reproduction's
training half of the simulated 30 minutes (``paper_dataset(1800, seed=0)``, 0.1 mm marker noise
added, as in ``koopmpc.reproduce``), and its 35-state balanced truncation
(``reduce(model, 35, train, method="balanced")``, the reproduction's best reduction). Each
controller is :class:`koopmpc.control.KoopmanController` with the library's defaults and the
noise model estimated on the verification half (``KoopmanController(model, verify, ...)``),
horizon N = 30, valves in [0.3, 0.85]; the plant is the model itself, driven by process noise
drawn from that noise model's covariance, with 0.1 mm marker noise and 10% lost markers. The
data set is read from ``$KOOPMPC_DATA_CACHE`` (default ``cache/``) and simulated once if missing
(``--quick``: 4 minutes of data instead of 30, fewer steps).

Stress cases (``stress n=...``): the synthetic models of ``bench_mpc.py``. Their reduced-size
model is a random normal ``A`` scaled to spectral radius 0.98: its eigenvalues fill the disc,
some near -0.98 with large gain (a mode that flips sign every sample), so its MPC plan alternates
between the bounds and ~20 constraints enter or leave the active set between solves. No model
of the arm looks like that (the arm's are slow, eigenvalues near +1): it is a worst case for the
active-set solver, not the arm's reduced size.

Two target schedules, switched every 50 steps:

* ``near``: poses of nearby commands around mid-range, where the bounds rarely bind;
* ``far``: poses of commands far apart (each input from one end of its range to the other), so
  that several bounds bind along the horizon after each switch.

The arm models' poses are where the model settles from the arm's rest history with the command
held for 30 s (their ``(I - A)^-1 B u`` is ill-conditioned: an eigenvalue within 1e-6 of 1); the
stress models' are their steady states.

One closed loop is run with the default Python controller (DAQP); its measurements and targets
are replayed to the Python controller with the ``kqp`` backend and to the C library (each
``kmpc_step`` timed in C, ``CLOCK_MONOTONIC``; the C replay is repeated ``passes`` times from
the same reset, 20 (``--quick``: 3), and a step's time is its minimum over the passes, which
filters out the machine's other jobs; ``median_us_one_pass`` is the first pass's median): double
with the shipped Makefile's flags (``-O3``, portable; on x86-64 with GCC and glibc it also holds an
AVX2/FMA path that the loader picks on CPUs that have it), the same built for the x86-64 baseline
alone (``-DKOOPMPC_NO_DISPATCH``: SSE2), double with ``-march=native`` and float (portable).
``max_du_*`` are the largest command differences from the default Python controller;
``memory_bytes`` the C library's constant data plus its workspace struct (all of its memory);
``ratio`` a method's median over the default Python controller's in the same run; ``clock_ghz``
the core clock estimated before each C pass (``CController.clock_ghz``): this machine's moves
(2.3-3.05 GHz seen in one session), and every time with it. The C builds take turns pass by pass.

Run: ``PYTHONPATH=. python benchmarks/bench_export.py [--quick]`` (or ``python -m benchmarks --only export``).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.bench_mpc import delay_model, reduced_model
from koopmpc.control import InputMap, KoopmanController
from koopmpc.errors import NumericalWarning
from koopmpc.model import KoopmanModel
from koopmpc.observables import Delays, Projected

SWITCH_EVERY = 50
HORIZON = 30
HOLD_S = 30.0
PY_DEFAULT = "Python KoopmanController (daqp)"
#: commands whose poses are the targets
TARGETS = {
    "near": ((0.55, 0.5, 0.6), (0.6, 0.55, 0.5), (0.5, 0.6, 0.55)),
    "far": ((0.85, 0.3, 0.6), (0.3, 0.85, 0.85), (0.7, 0.45, 0.35), (0.3, 0.3, 0.85)),
}
U_START = (0.5, 0.5, 0.5)
#: the C builds measured: label -> (float build, compiler flags or None for load_c's default)
C_BUILDS = {
    "C library (double)": (False, None),
    "C library (double, baseline x86-64 only)": (False, "baseline"),
    "C library (double, -march=native)": (False, "native"),
    "C library (float)": (True, None),
}


@dataclass
class Case:
    """One model, its controller's construction, its start, its poses and its plant noise."""

    name: str
    model: KoopmanModel
    controller: Callable[..., KoopmanController]
    z0: np.ndarray  # start state (settled at U_START)
    y_history: np.ndarray  # (h, p) the outputs leading to z0
    poses: dict[str, list[np.ndarray]]  # schedule -> target outputs
    noise: Callable[[np.random.Generator], np.ndarray]  # process noise of one step, (n,)


def _factor(cov: np.ndarray) -> np.ndarray:
    """``L`` with ``L L' = cov`` (negative eigenvalues of a rounded PSD matrix dropped)."""
    w, V = np.linalg.eigh(0.5 * (cov + cov.T))
    return V * np.sqrt(np.clip(w, 0.0, None))


def _held(model: KoopmanModel, z: np.ndarray, u: Any, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """State after holding ``u`` for ``steps`` samples from ``z``, and the last outputs (history)."""
    Z = model.simulate_states(z, np.tile(np.asarray(u, float), (steps, 1)))
    h = max(1, model.observables.history_length)
    return Z[-1], Z[-h:] @ model.C.T


def arm_cases(duration_s: float = 1800.0) -> list[Case]:
    """The arm's 10-delay model and its 35-state balanced truncation (see the module docstring), fitted on
    the training half of ``duration_s`` seconds of simulated data (the paper's 1800)."""
    from koopmpc.datasets import paper_dataset
    from koopmpc.estimation import noise_model
    from koopmpc.experiments.observables_study import add_marker_noise
    from koopmpc.fit import fit_hdmd
    from koopmpc.spectral import reduce

    cache = os.environ.get("KOOPMPC_DATA_CACHE", "cache")
    data = paper_dataset(duration_s, marker_noise_mm=0.0, seed=0, cache_dir=cache, progress=True)
    tr, ve = data.split(0.5, per_episode=True)
    train, verify = add_marker_noise(tr, 0.1, seed=1), add_marker_noise(ve, 0.1, seed=2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        full = fit_hdmd(train, Delays(10))
        models = {"arm n=495": full, "arm n=35": reduce(full, 35, train, method="balanced")}
    rest = train.episodes[0].y[: full.observables.history_length]
    hold = round(HOLD_S / full.dt)
    cases = []
    for name, model in models.items():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumericalWarning)
            noise = noise_model(model, verify)
        z_rest = model.lift(rest)
        poses = {s: [model.C @ _held(model, z_rest, u, hold)[0] for u in us] for s, us in TARGETS.items()}
        z0, y_hist = _held(model, z_rest, U_START, hold)
        L = _factor(noise.process_noise)

        def controller(model=model, noise=noise, **options) -> KoopmanController:
            # the controller's defaults for this noise model (as KoopmanController(model, verify))
            return KoopmanController(model, noise=noise, **options)

        cases.append(Case(name, model, controller, z0, y_hist, poses,
                          lambda rng, L=L: L @ rng.normal(size=L.shape[1])))
    return cases


def stress_cases() -> list[Case]:
    """The synthetic models of ``bench_mpc.py`` with their lifts (delay window; projection of ``y``)."""
    big, small = delay_model(), reduced_model()
    models = {
        "stress n=495": KoopmanModel(big.A, big.B, big.C, dt=big.dt, observables=Delays(10)),
        "stress n=35": KoopmanModel(small.A, small.B, small.C, dt=small.dt,
                                    observables=Projected(Delays(0), np.linalg.pinv(small.C))),
    }  # fmt: skip
    cases = []
    for name, model in models.items():
        A, B, C = model.A, model.B, model.C
        n, p = A.shape[0], C.shape[0]
        ss = [np.linalg.solve(np.eye(n) - A, B @ np.array(u)) for u in (U_START,)]
        poses = {s: [C @ np.linalg.solve(np.eye(n) - A, B @ np.array(u)) for u in us] for s, us in TARGETS.items()}
        k = min(n, p)

        def noise(rng, n=n, k=k) -> np.ndarray:
            w = np.zeros(n)
            w[:k] = 0.3 * rng.normal(size=k)
            return w

        def controller(model=model, **options) -> KoopmanController:
            return KoopmanController(model, process_noise=0.09, **options)

        cases.append(Case(name, model, controller, ss[0], np.tile(C @ ss[0], (3, 1)), poses, noise))
    return cases


def closed_loop(case: Case, ctrl: KoopmanController, schedule: str, steps: int, seed: int = 0) -> dict:
    """The model as its own plant under ``ctrl``; returns measurements, targets, commands and Python times."""
    rng = np.random.default_rng(seed)
    model = case.model
    A, B, C = model.A, model.B, model.C
    p = C.shape[0]
    refs = case.poses[schedule]
    u0 = np.asarray(U_START, float)
    z = case.z0.copy()
    start = (case.y_history, np.tile(u0, (len(case.y_history), 1)))
    ctrl.reset(*start)
    Y, R, U, times, bound, qps, iters = [], [], [], [], [], [], []
    backend = ctrl.mpc.backend
    solve = backend.solve

    def recording_solve(q, l=None, u=None, warm_start=None):
        qps.append((np.array(q), None if l is None else np.array(l), None if u is None else np.array(u),
                    warm_start is None))  # fmt: skip
        return solve(q, l, u, warm_start)

    backend.solve = recording_solve
    lower, upper = ctrl.input_map.lower, ctrl.input_map.upper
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
        z = A @ z + B @ u + case.noise(rng)
    del backend.solve
    return {"y": np.array(Y), "y_ref": np.array(R), "u": np.array(U), "time_s": np.array(times),
            "bound": np.array(bound), "start": start, "qps": qps, "iterations": np.array(iters)}  # fmt: skip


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


def _stats(t: np.ndarray) -> dict:
    return {"median_us": 1e6 * float(np.median(t[1:])), "p95_us": 1e6 * float(np.percentile(t[1:], 95))}


def c_replays(libs: dict[str, Any], loop: dict, passes: int) -> dict[str, tuple]:
    """The closed loop's measurements replayed ``passes`` times to each C library of ``libs``, each pass from the
    same reset, the libraries taking turns pass by pass (so that a slow spell of this shared machine, which can
    last longer than one library's passes, falls on all of them alike). Per library: commands and codes
    (identical in every pass: checked), each step's minimum time over the passes (the step's cost with the
    machine's other jobs filtered out), the first pass's times and the core clock (GHz, the mean of its
    estimates before each pass)."""
    out: dict[str, list] = {}
    for k in range(passes):
        for label, c in libs.items():
            ghz = c.clock_ghz(2_000_000)
            c.reset(*loop["start"])
            U_k, t_k, codes_k = c.replay(loop["y"], loop["y_ref"])
            if label not in out:
                out[label] = [U_k, t_k, codes_k, t_k, [ghz]]
                continue
            U, best, codes, one, clocks = out[label]
            if not (np.array_equal(U_k, U) and np.array_equal(codes_k, codes)):
                raise RuntimeError(f"{label}: pass {k} differs from the first: the step is not deterministic")
            out[label] = [U, np.minimum(best, t_k), codes, one, [*clocks, ghz]]
    return {label: (U, best, codes, one, float(np.mean(clocks)))
            for label, (U, best, codes, one, clocks) in out.items()}


def run(quick: bool = False) -> list[dict]:
    """Measure the arm's and the stress models at both schedules; ``quick``: fewer steps, and the arm's
    models fitted on 4 minutes of simulated data instead of 30 (a smoke test: other models)."""
    from koopmpc.control.kqp import KQPSolver
    from koopmpc.control.qp import DAQPSolver
    from koopmpc.export import DEFAULT_CFLAGS, NATIVE_CFLAGS, export_c, load_c

    steps = 100 if quick else 300
    passes = 3 if quick else 20
    rows: list[dict] = []
    tmp = Path(tempfile.mkdtemp(prefix="koopmpc-bench-export-"))
    im = InputMap.valves()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        for case in [*arm_cases(240.0 if quick else 1800.0), *stress_cases()]:
            model = case.model
            options = {"input_map": im, "horizon": HORIZON}
            py = case.controller(**options)
            py_kqp = case.controller(solver="kqp", solver_options={"stage_vars": 3}, **options)
            out = export_c(py, tmp / case.name.replace(" ", "_").replace("=", ""))
            flags = {"native": NATIVE_CFLAGS, "baseline": (*DEFAULT_CFLAGS, "-DKOOPMPC_NO_DISPATCH"), None: None}
            libs = {label: load_c(out, float_build=fb, cflags=flags[fl]) for label, (fb, fl) in C_BUILDS.items()}
            for schedule in TARGETS:
                loop = closed_loop(case, py, schedule, steps)
                U_kqp, t_kqp, it_kqp = _replay_python(py_kqp, loop)
                base = {"benchmark": "export", "case": f"{case.name} {schedule}", "model": case.name,
                        "schedule": schedule, "n": model.n_lift, "N": HORIZON, "steps": steps,
                        "bound_entries_mean": float(loop["bound"].mean()),
                        "steps_with_bounds": float(np.mean(loop["bound"] > 0))}  # fmt: skip
                rows.append({**base, "method": PY_DEFAULT, **_stats(loop["time_s"]),
                             "iterations": float(np.mean(loop["iterations"])), "max_du": 0.0})
                t_d, it_d, x_d = qp_alone(py.mpc, loop["qps"], DAQPSolver())
                for label, solver in (("QP alone: DAQP (Python interface)", None),
                                      ("QP alone: kqp (ctypes)", KQPSolver(stage_vars=3))):
                    t, it, x = (t_d, it_d, x_d) if solver is None else qp_alone(py.mpc, loop["qps"], solver)
                    rows.append({**base, "method": label, **_stats(t), "iterations": float(np.mean(it)),
                                 "max_du": float(np.abs(x - x_d).max())})
                rows.append({**base, "method": "Python KoopmanController (kqp)", **_stats(t_kqp),
                             "iterations": float(np.mean(it_kqp)), "max_du": float(np.abs(U_kqp - loop["u"]).max())})
                for label, (U_c, t_c, codes, t_one, ghz) in c_replays(libs, loop, passes).items():
                    c = libs[label]
                    rows.append({**base, "method": label, **_stats(t_c), "max_us": 1e6 * float(t_c[1:].max()),
                                 "clock_ghz": ghz,
                                 "median_us_one_pass": 1e6 * float(np.median(t_one[1:])), "passes": passes,
                                 "fallbacks": int(np.sum(codes != 0)), "max_du": float(np.abs(U_c - loop["u"]).max()),
                                 "memory_bytes": c.static_memory_bytes, "data_bytes": c.data_bytes,
                                 "workspace_bytes": c.workspace_bytes})  # fmt: skip
    for r in rows:
        ref = next(x for x in rows if x["case"] == r["case"] and x["method"] == PY_DEFAULT)
        r["ratio"] = r["median_us"] / ref["median_us"]
        if r["method"].startswith("C library (double"):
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
