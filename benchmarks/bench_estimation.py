"""Cost per sample of the lifted Kalman filter, and of its Riccati solve, at the arm's sizes.

Cases, side by side in one run, for the paper's 10-delay model size (n = 495, p = 45, m = 3) and
a reduced model (n = 35, p = 45, m = 3):

* ``update time_varying``: filterpy's predict + Joseph-form correction, ``O(n^3)`` per sample;
* ``update steady_state``: fixed gain, ``O(n^2)`` per sample;
* ``update steady_state, lost marker (cached)``: one marker (3 coordinates) lost, same pattern
  every sample, so its one-off gain comes from the cache;
* ``update steady_state, lost marker (new pattern)``: a pattern never seen before every sample
  (the cache is cleared), the worst case: the one-off gain is computed each time;
* ``update time_varying, output disturbance`` / ``steady_state, output disturbance``: the
  offset-free filter (state ``n + p``);
* ``riccati doubling`` / ``riccati scipy``: the steady-state covariance by
  :func:`koopmpc.estimation.kalman.solve_dare` (structure-preserving doubling) and by
  :func:`scipy.linalg.solve_discrete_are`, with their relative difference.

``ratio`` is a case's median over the steady-state update's (for updates) or over doubling's
(for Riccati solves). The systems are synthetic but shaped like the arm's models: a block
companion ``A`` of 10 delays of 45 outputs whose spectrum mimics a lightly damped 2 Hz bend at
30 Hz, process noise on the newest block only (as HDMD residuals give), 0.1 mm marker noise;
the reduced model is a random stable ``A`` (spectral radius 0.98) seen through 45 outputs.

Wall times on a shared machine swing with its load; the CPU column (process time, summed over
BLAS threads) is steadier.

Run: ``PYTHONPATH=. python benchmarks/bench_estimation.py [--quick]``.
"""

from __future__ import annotations

import sys
import time

import numpy as np


def delay_system(p: int = 45, n_delays: int = 10, m: int = 3, seed: int = 0):
    """Block-companion model ``y+ = sum_j M_j y_(t-j) + B0 u``, ``M_j = c_j I`` plus a small output coupling."""
    rng = np.random.default_rng(seed)
    d1 = n_delays + 1
    # scalar AR polynomial: a 2 Hz pair at 30 Hz with damping ~0.09, other poles at 0.3-0.6
    theta = 2 * np.pi * 2.0 / 30.0
    radius = np.exp(-0.09 * theta)
    poles = [radius * np.exp(1j * theta), radius * np.exp(-1j * theta), *np.linspace(0.3, 0.6, d1 - 2)]
    c = -np.real(np.poly(poles))[1:]  # y+ = c_0 y_t + c_1 y_(t-1) + ...
    n = p * d1
    A = np.zeros((n, n))
    A[p:, :-p] = np.eye(n - p)
    coupling = rng.normal(size=(p, p)) / np.sqrt(p)
    eps = 0.05
    while True:  # couple the outputs as strongly as stability allows (spectral radius < 0.99)
        for j in range(d1):
            A[:p, j * p : (j + 1) * p] = c[j] * (np.eye(p) + (eps if j == 0 else 0.0) * coupling)
        if np.max(np.abs(np.linalg.eigvals(A))) < 0.99:
            break
        eps /= 2
    B = np.zeros((n, m))
    B[:p] = rng.normal(size=(p, m))
    C = np.zeros((p, n))
    C[:, :p] = np.eye(p)
    Q = np.zeros((n, n))
    Q[:p, :p] = 0.06 * np.eye(p)  # mm^2, like the arm's one-step residuals
    return A, B, C, Q


def reduced_system(n: int = 35, p: int = 45, m: int = 3, seed: int = 1):
    """Random stable ``A`` (spectral radius 0.98) seen through ``p`` outputs."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= 0.98 / np.max(np.abs(np.linalg.eigvals(A)))
    return A, rng.normal(size=(n, m)), rng.normal(size=(p, n)), 0.06 * np.eye(n)


def _timed(fn, reps: int) -> tuple[np.ndarray, np.ndarray]:
    """Wall and process-CPU time per call (us); CPU time is less disturbed by other work on a shared
    machine but sums the BLAS threads."""
    wall, cpu = np.empty(reps), np.empty(reps)
    for i in range(reps):
        c0, t0 = time.process_time(), time.perf_counter()
        fn(i)
        wall[i], cpu[i] = time.perf_counter() - t0, time.process_time() - c0
    return wall * 1e6, cpu * 1e6


def _row(case: str, n: int, p: int, times: tuple[np.ndarray, np.ndarray], **extra) -> dict:
    wall, cpu = times
    return {"benchmark": "estimation", "case": case, "n": n, "p": p,
            "median_us": float(np.median(wall)), "p95_us": float(np.percentile(wall, 95)),
            "cpu_median_us": float(np.median(cpu)), "reps": int(wall.size), **extra}


def _update_cases(model, Q, R, disturbance, Y, U, reps_tv: int, reps_ss: int, rng) -> list[dict]:
    """Per-sample update cost of both modes (and, without disturbance, with lost markers)."""
    from koopmpc.estimation import LiftedKalmanFilter

    n, p = model.n_lift, model.n_outputs
    tag = "" if disturbance is None else ", output disturbance"
    rows = []
    tv = LiftedKalmanFilter(model, Q, R, disturbance=disturbance)
    tv.reset(np.zeros(n), P0=1.0)
    tv.update(Y[0], U[0])  # warm caches
    rows.append(_row(f"update time_varying{tag}", n, p, _timed(lambda i: tv.update(Y[i], U[i]), reps_tv)))
    t0 = time.perf_counter()
    ss = LiftedKalmanFilter(model, Q, R, disturbance=disturbance, mode="steady_state")
    setup_s = time.perf_counter() - t0
    ss.reset(np.zeros(n))
    ss.update(Y[0], U[0])
    rows.append(_row(f"update steady_state{tag}", n, p, _timed(lambda i: ss.update(Y[i], U[i]), reps_ss),
                     setup_s=setup_s))
    if disturbance is not None:
        return rows
    lost = Y.copy()
    lost[:, :3] = np.nan  # marker 0 lost in every sample: one cached pattern
    rows.append(_row("update steady_state, lost marker (cached)", n, p,
                     _timed(lambda i: ss.update(lost[i], U[i]), reps_ss)))
    fresh = Y.copy()
    for i in range(fresh.shape[0]):  # a different pattern each sample
        fresh[i, rng.choice(p, size=3 + i % 7, replace=False)] = np.nan

    def new_pattern(i: int) -> None:
        ss.clear_gain_cache()  # force the one-off gain to be computed
        ss.update(fresh[i], U[i])

    rows.append(_row("update steady_state, lost marker (new pattern)", n, p, _timed(new_pattern, reps_ss // 3)))
    return rows


def run(quick: bool = False) -> list[dict]:
    """Measure every case for both model sizes; one dict per case."""
    import scipy.linalg

    from koopmpc import KoopmanModel
    from koopmpc.riccati import dare_residual, solve_dare

    results: list[dict] = []
    R = 0.01  # mm^2: 0.1 mm marker noise
    systems = {"n=495 (10 delays)": delay_system(), "n=35 (reduced)": reduced_system()}
    for label, (A, B, C, Q) in systems.items():
        n, p = A.shape[0], C.shape[0]
        big = n > 100
        model = KoopmanModel(A, B, C, dt=1 / 30)
        rng = np.random.default_rng(2)
        reps_tv = (10 if quick else 60) if big else (200 if quick else 1000)
        reps_ss = 300 if quick else 3000
        Y = rng.normal(size=(max(reps_tv, reps_ss), p))
        U = rng.normal(size=(max(reps_tv, reps_ss), B.shape[1]))
        rows: list[dict] = []

        for disturbance in (None, "output"):
            rows += _update_cases(model, Q, R, disturbance, Y, U, reps_tv, reps_ss, rng)
        base = next(r["median_us"] for r in rows if r["case"] == "update steady_state")
        for r in rows:
            r["ratio"] = r["median_us"] / base
            r["system"] = label
        results += rows

        # Riccati: prior covariance of the filter = DARE of the dual system (A', C')
        Rm = R * np.eye(p)
        t0 = time.perf_counter()
        X_dbl, _ = solve_dare(A.T, C.T, Q, Rm, method="doubling")
        t_dbl = time.perf_counter() - t0
        riccati = [{"benchmark": "estimation", "case": "riccati doubling", "system": label, "n": n, "p": p,
                    "median_us": t_dbl * 1e6, "p95_us": t_dbl * 1e6, "reps": 1, "ratio": 1.0,
                    "residual": dare_residual(A.T, C.T, Q, Rm, X_dbl)}]
        if not (quick and big):  # scipy takes tens of seconds at n = 495
            t0 = time.perf_counter()
            X_sp = scipy.linalg.solve_discrete_are(A.T, C.T, Q, Rm)
            t_sp = time.perf_counter() - t0
            riccati.append({"benchmark": "estimation", "case": "riccati scipy", "system": label, "n": n, "p": p,
                            "median_us": t_sp * 1e6, "p95_us": t_sp * 1e6, "reps": 1, "ratio": t_sp / t_dbl,
                            "residual": dare_residual(A.T, C.T, Q, Rm, X_sp),
                            "rel_diff": float(np.abs(X_dbl - X_sp).max() / np.abs(X_sp).max())})
        results += riccati
    return results


def _table(results: list[dict]) -> str:
    lines = ["| system | case | median (ms) | p95 (ms) | CPU median (ms) | ratio | notes |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        notes = []
        if "setup_s" in r:
            notes.append(f"setup {r['setup_s']:.2f} s")
        if "residual" in r:
            notes.append(f"residual {r['residual']:.1e}")
        if "rel_diff" in r:
            notes.append(f"max rel. diff to doubling {r['rel_diff']:.1e}")
        cpu = f"{r['cpu_median_us'] / 1e3:.3f}" if "cpu_median_us" in r else ""
        lines.append(f"| {r['system']} | {r['case']} | {r['median_us'] / 1e3:.3f} | {r['p95_us'] / 1e3:.3f} | "
                     f"{cpu} | {r['ratio']:.3g} | {', '.join(notes)} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(_table(run(quick="--quick" in sys.argv)))
