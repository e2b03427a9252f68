"""The exported QP solver's two methods on the same recorded MPC QP sequences: kqp's dual active-set method
against its box-only primal active-set method (kbox), per solve, in C.

The QPs are those of ``bench_export.py``'s closed loops (the default Python controller, DAQP; 300
steps; targets switched every 50 steps): the arm's 10-delay model (n = 495) and its 35-state
balanced truncation, and the two synthetic stress models, each at the ``far`` schedule (several
bounds bind after every switch) and the ``near`` one (bounds rarely bind). Horizon N = 30, 3 valve
commands: 90 variables with bounds [0.3, 0.85] and no general rows. Each sequence is replayed to
the C solver (``koopmpc/control/csrc/kqp.c`` built with the library's portable flags, the replay
loop ``benchmarks/kqp_replay.c`` timing every solve with ``CLOCK_MONOTONIC``) with ``use_box`` off
(the dual method, its shifted warm start after more than 8 iterations, as in the C library) and on
(kbox, its warm start shifted one stage; the dual method takes over when it fails and pauses it
for 50 solves after three dear ones, as in the C library), the two
interleaved over ``repeats`` passes; a solve's time is its minimum over the passes (the machine is
shared), and the rows give the median, mean and 95th percentile of those over the sequence
(without its first, cold solve). ``max_dx_daqp`` is the largest difference from DAQP run with
``primal_tol=1e-12`` (relative to max(1, |x|)); ``max_bound_violation`` the largest (kbox's
solutions lie within their bounds exactly, the dual method's within its tolerance 1e-11); ``kkt``
the largest KKT residual of the solutions (stationarity on the free variables, multiplier signs,
in units of ``H x``); ``fallbacks`` the
solves the dual method did with kbox on (its failures and pauses). Results: ``docs/benchmarks.md``
(export section).

Run: ``PYTHONPATH=. python benchmarks/bench_kbox.py [--quick]`` (or ``python -m benchmarks --only kbox``).
"""

from __future__ import annotations

import ctypes
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

from benchmarks.bench_export import HORIZON, arm_cases, closed_loop, stress_cases
from koopmpc.control import InputMap
from koopmpc.errors import NumericalWarning

METHODS = {0: "kqp, dual method only (use_box = 0)", 1: "kqp, kbox first (the default)"}


def _library():
    from koopmpc.control._ccompile import CSRC, DEFAULT_CFLAGS, build_shared

    src = [Path(__file__).resolve().parent / "kqp_replay.c", CSRC / "kqp.c", CSRC / "kbox.c"]
    out = Path(tempfile.mkdtemp(prefix="koopmpc-bench-kbox-")) / "kqp_replay"
    lib = ctypes.CDLL(str(build_shared(src, out, cflags=(*DEFAULT_CFLAGS, f"-I{CSRC}"))))
    ptr = ctypes.c_void_p
    lib.kqp_replay.argtypes = [ctypes.c_int] * 3 + [ptr] * 5 + [ctypes.c_int] * 2 + [ptr] * 5
    lib.kqp_replay.restype = ctypes.c_int
    return lib


def record(case, schedule: str, steps: int) -> dict:
    """The QP sequence of one closed loop of ``bench_export.py``: ``H`` and per solve ``q``, bounds, cold flag."""
    ctrl = case.controller(input_map=InputMap.valves(), horizon=HORIZON)
    loop = closed_loop(case, ctrl, schedule, steps)
    qp = ctrl.mpc.qp
    if qp.A_ineq is not None:
        raise ValueError(f"{case.name}: the controller's QP has general rows; kbox is for box-only QPs")
    nv = qp.n_variables
    H = np.asarray(qp.H.toarray() if hasattr(qp.H, "toarray") else qp.H, float)
    lo = np.array([np.asarray(qp.l_0 if l is None else l, float)[:nv] for _, l, _, _ in loop["qps"]])
    hi = np.array([np.asarray(qp.u_0 if u is None else u, float)[:nv] for _, _, u, _ in loop["qps"]])
    return {"H": H, "q": np.array([q for q, *_ in loop["qps"]]), "l": lo, "u": hi,
            "cold": np.array([c for *_, c in loop["qps"]], dtype=np.uint8)}  # fmt: skip


def _kkt(H: np.ndarray, q: np.ndarray, x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Largest KKT residual of ``x``: entries within 1e-12 of a bound count as at it (bounds met: see the caller)."""
    g = H @ x + q
    at_lo, at_hi = x <= lo + 1e-12, x >= hi - 1e-12
    free = ~(at_lo | at_hi)
    return float(max(np.abs(g[free]).max(initial=0.0), (-g[at_lo]).max(initial=0.0), g[at_hi].max(initial=0.0)))


def replay(lib, seq: dict, repeats: int) -> dict[int, dict]:
    """Both methods on one sequence, interleaved ``repeats`` times: per solve min time, iterations, methods, x."""
    from koopmpc.control.kqp import inverse_cholesky

    H, Q, LB, UB, cold = seq["H"], seq["q"], seq["l"], seq["u"], seq["cold"]
    nqp, nv = Q.shape
    J0 = np.asfortranarray(inverse_cholesky(H))
    XU = np.ascontiguousarray(-np.linalg.solve(H, Q.T).T)
    LB, UB = np.ascontiguousarray(LB), np.ascontiguousarray(UB)
    out = {k: {"time_s": np.full(nqp, np.inf)} for k in METHODS}
    for _ in range(repeats):
        for use_box in METHODS:
            t, it, stt, meth = (np.zeros(nqp), np.zeros(nqp, np.intc), np.zeros(nqp, np.intc), np.zeros(nqp, np.intc))
            X = np.zeros((nqp, nv))
            rc = lib.kqp_replay(use_box, nv, nqp, J0.ctypes.data, XU.ctypes.data, LB.ctypes.data, UB.ctypes.data,
                                cold.ctypes.data, 3, 8, t.ctypes.data, it.ctypes.data, stt.ctypes.data,
                                meth.ctypes.data, X.ctypes.data)  # fmt: skip
            if rc != 0:
                raise MemoryError("kqp_replay could not allocate its workspace")
            r = out[use_box]
            r["time_s"] = np.minimum(r["time_s"], t)
            r.update(iterations=it, status=stt, method=meth, x=X)
    return out


def run(quick: bool = False) -> list[dict]:
    """Record the QP sequences (arm and stress models, far and near) and compare the methods on each."""
    import daqp

    steps, repeats = (100, 5) if quick else (300, 30)
    lib = _library()
    rows: list[dict] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        cases = [*arm_cases(240.0 if quick else 1800.0), *stress_cases()]
    for case in cases:
        for schedule in ("far", "near"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", NumericalWarning)
                seq = record(case, schedule, steps)
            H, Q, LB, UB = seq["H"], seq["q"], seq["l"], seq["u"]
            nv = H.shape[1]
            ref = np.array([daqp.solve(H, q, np.zeros((0, nv)), u, l, np.zeros(nv, np.intc), primal_tol=1e-12)[0]
                            for q, l, u in zip(Q, LB, UB, strict=True)])  # fmt: skip
            res = replay(lib, seq, repeats)
            base = {"benchmark": "kbox", "case": f"{case.name} {schedule}", "model": case.name, "schedule": schedule,
                    "nv": nv, "solves": len(Q), "repeats": repeats,
                    "bound_entries_mean": float(np.mean(np.sum((ref <= LB + 1e-9) | (ref >= UB - 1e-9), axis=1)))}
            for use_box, label in METHODS.items():
                r = res[use_box]
                t = r["time_s"][1:]
                x = r["x"]
                rows.append({
                    **base, "method": label, "median_us": 1e6 * float(np.median(t)), "mean_us": 1e6 * float(t.mean()),
                    "p95_us": 1e6 * float(np.percentile(t, 95)), "max_us": 1e6 * float(t.max()),
                    "iterations_mean": float(r["iterations"].mean()),
                    "iterations_median": float(np.median(r["iterations"])),
                    "iterations_max": int(r["iterations"].max()), "failures": int(np.sum(r["status"] != 1)),
                    "fallbacks": int(np.sum(r["method"] == 2)) if use_box else 0,
                    "max_bound_violation": float(max(np.max(LB - x), np.max(x - UB), 0.0)),
                    "max_dx_daqp": float(np.max(np.abs(x - ref)) / max(1.0, float(np.abs(ref).max()))),
                    "kkt": max(_kkt(H, q, xi, lo, hi) for q, xi, lo, hi in zip(Q, x, LB, UB, strict=True)),
                })  # fmt: skip
    for r in rows:
        dual = next(x for x in rows if x["case"] == r["case"] and x["method"] == METHODS[0])
        r["ratio_median"] = r["median_us"] / dual["median_us"]
        r["ratio_mean"] = r["mean_us"] / dual["mean_us"]
    return rows


def _table(rows: list[dict]) -> str:
    lines = ["| case | method | median us | mean us | p95 us | ratio (median / mean) | iterations mean / median / max "
             "| dual-method solves | max dx vs DAQP | bound violation | KKT |", "|" + "---|" * 11]
    for r in rows:
        lines.append(f"| {r['case']} | {r['method']} | {r['median_us']:.2f} | {r['mean_us']:.2f} | {r['p95_us']:.2f} | "
                     f"{r['ratio_median']:.2f} / {r['ratio_mean']:.2f} | {r['iterations_mean']:.2f} / "
                     f"{r['iterations_median']:.0f} / {r['iterations_max']} | {r['fallbacks']} | "
                     f"{r['max_dx_daqp']:.1e} | {r['max_bound_violation']:.0e} | {r['kkt']:.1e} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(_table(run(quick="--quick" in sys.argv)))
