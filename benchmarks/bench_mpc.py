"""Per-step cost of the constrained MPC at the arm's sizes, every backend and formulation side by side.

Cases: the paper's 10-delay model size (n = 495 lifted states, p = 45 outputs, m = 3 valve
commands) at horizons 10, 30 and 100, and a reduced model (n = 35, p = 45, m = 3) at horizon 30;
plus the main case with a rate limit. The weights are the tuned ones of ``docs/plant.md`` (Q = 1 per
mm^2, R = 3e5 and S = 1e5 per duty^2) and the bounds the valves' [0.3, 0.85].

Methods, all solving the same problems (the states, references and previous inputs of one
closed-loop run recorded with the default controller are replayed to every method):

* ``koopmpc <formulation>/<backend>``: :class:`koopmpc.control.MPC` with each backend
  (``daqp`` is the default);
* ``user: OSQP direct``: what a user would write with OSQP on the condensed QP (matrices built
  once, ``update(q)`` per step, eps 1e-5, polishing, warm start);
* ``user: cvxpy condensed``: a DPP-parametrised condensed cvxpy problem (default cvxpy solver);
* ``user: cvxpy states``: the textbook problem with the states as cvxpy variables (a few steps);
* ``unconstrained gain``: the floor, a precomputed linear gain (ignores the bounds).

``max_du`` is the largest difference of a method's first move from a high-accuracy reference
(the condensed cvxpy problem solved by Clarabel to 1e-10) over sampled steps; ``ratio`` is a
method's median over the default's. The models are synthetic but shaped like the arm's: a
block-companion ``A`` with the delay-shift structure and ~50 mm per duty of gain, and a random
stable reduced model.

Run: ``PYTHONPATH=. python benchmarks/bench_mpc.py [--quick]``.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
import warnings
from types import SimpleNamespace

import numpy as np

from koopmpc.control import MPC, InputMap, SteadyStateSolver
from koopmpc.errors import NumericalWarning

WEIGHTS = {"Q": 1.0, "R": 3e5, "S": 1e5}
LOWER, UPPER = 0.3, 0.85


# ---------------------------------------------------------------------------- systems
def delay_model(p: int = 45, n_delays: int = 10, m: int = 3, seed: int = 0) -> SimpleNamespace:
    """Block-companion ``y+ = sum_j A_j y_(t-j) + B0 u`` with ``z = [y_t; ...; y_(t-d)]``.

    ``A_0 = 0.55 I + noise``, ``A_1 = 0.3 I``, small random couplings to older samples
    (spectral radius ~0.96), and ``B0`` scaled to ~50 mm per duty at steady state.
    """
    rng = np.random.default_rng(seed)
    n = p * (n_delays + 1)
    blocks = [0.55 * np.eye(p) + 0.05 * rng.normal(size=(p, p)) / np.sqrt(p), 0.3 * np.eye(p)]
    blocks += [0.02 * rng.normal(size=(p, p)) / np.sqrt(p) for _ in range(n_delays - 1)]
    A = np.zeros((n, n))
    A[:p] = np.hstack(blocks)
    A[p:, :-p] = np.eye(n - p)  # the delay shift
    B = np.zeros((n, m))
    B[:p] = 50.0 * 0.15 * rng.normal(size=(p, m))
    C = np.zeros((p, n))
    C[:, :p] = np.eye(p)
    rho = float(np.abs(np.linalg.eigvals(A)).max())
    assert rho < 1.0, rho
    return SimpleNamespace(A=A, B=B, C=C, dt=1 / 30)


def reduced_model(n: int = 35, p: int = 45, m: int = 3, seed: int = 1) -> SimpleNamespace:
    """Random stable ``A`` (spectral radius 0.98) seen through ``p`` outputs."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    A *= 0.98 / np.abs(np.linalg.eigvals(A)).max()
    B = rng.normal(size=(n, m))
    C = rng.normal(size=(p, n))
    gain = np.abs(C @ np.linalg.solve(np.eye(n) - A, B)).mean()
    return SimpleNamespace(A=A, B=B * 50.0 / gain, C=C, dt=1 / 30)


def record_trajectory(model, N: int, steps: int, du_max=None, seed: int = 0) -> dict:
    """A closed loop of the default MPC on the model (with process noise), switching targets."""
    rng = np.random.default_rng(seed)
    n = model.A.shape[0]
    im = InputMap.valves(3, LOWER, UPPER)
    targets = [np.array(u) for u in ((0.7, 0.45, 0.35), (0.85, 0.3, 0.6), (0.3, 0.85, 0.85))]
    y_refs = [model.C @ np.linalg.solve(np.eye(n) - model.A, model.B @ u) for u in targets]
    z = np.linalg.solve(np.eye(n) - model.A, model.B @ np.full(3, 0.5))
    mpc = MPC(model, N, input_map=im, du_max=du_max, **WEIGHTS)
    mpc.reset(u_prev=np.full(3, 0.5))
    Z, Y, U_prev, U = [], [], [], []
    noise = np.zeros(n)
    for t in range(steps):
        y_ref = y_refs[(t // 40) % len(y_refs)]
        Z.append(z.copy())
        Y.append(y_ref)
        U_prev.append(mpc.u_prev)
        u = mpc.step(z, y_ref)
        U.append(u)
        k = min(n, model.C.shape[0])  # the newest delay block (or every state of a reduced model)
        noise[:k] = 0.5 * rng.normal(size=k)  # mm
        z = model.A @ z + model.B @ u + noise
    return {"z": np.array(Z), "y_ref": np.array(Y), "u_prev": np.array(U_prev), "u": np.array(U)}


# ---------------------------------------------------------------------------- user baselines
def user_condensed(model, N: int, u_ref: np.ndarray):
    """The condensed QP as a user would write it: ``0.5 U'HU + (F z + G y + E u_prev + h)'U``."""
    A, B, C = model.A, model.B, model.C
    n, m, p = A.shape[0], B.shape[1], C.shape[0]
    Q, R, S = WEIGHTS["Q"] * np.eye(p), WEIGHTS["R"] * np.eye(m), WEIGHTS["S"] * np.eye(m)
    Phi = np.zeros((N * p, n))
    Gamma = np.zeros((N * p, N * m))
    CA = C.copy()
    AkB = [B]
    for _ in range(N - 1):
        AkB.append(A @ AkB[-1])
    for k in range(N):
        CA = CA @ A
        Phi[k * p : (k + 1) * p] = CA
        for j in range(k + 1):
            Gamma[k * p : (k + 1) * p, j * m : (j + 1) * m] = C @ AkB[k - j]
    Qb, Rb = np.kron(np.eye(N), Q), np.kron(np.eye(N), R)
    D = np.eye(N * m) - np.eye(N * m, k=-m)
    Sb = np.kron(np.eye(N), S)
    E1 = np.zeros((N * m, m))
    E1[:m] = np.eye(m)
    T = np.tile(np.eye(p), (N, 1))
    H = 2 * (Gamma.T @ Qb @ Gamma + Rb + D.T @ Sb @ D)
    F = 2 * Gamma.T @ Qb @ Phi
    G = -2 * Gamma.T @ Qb @ T
    E = -2 * D.T @ Sb @ E1
    h = -2 * Rb @ np.tile(u_ref, N)
    return dict(H=H, F=F, G=G, E=E, h=h, Phi=Phi, Gamma=Gamma, Q=Q, R=R, S=S, D=D, E1=E1, T=T)


class OSQPDirect:
    """OSQP on the condensed QP, set up once (eps 1e-5, polishing, warm start)."""

    def __init__(self, qp, N, m, du_max=None):
        import osqp
        import scipy.sparse as sp

        self.qp, self.N, self.m, self.du_max = qp, N, m, du_max
        rows = [sp.identity(N * m)]
        lo, hi = [np.full(N * m, LOWER)], [np.full(N * m, UPPER)]
        if du_max is not None:
            rows.append(sp.csc_matrix(qp["D"]))
            lo.append(np.full(N * m, -du_max))
            hi.append(np.full(N * m, du_max))
        self.l, self.u = np.concatenate(lo), np.concatenate(hi)
        self.solver = osqp.OSQP()
        self.solver.setup(sp.triu(sp.csc_matrix(qp["H"]), format="csc"), np.zeros(N * m),
                          sp.vstack(rows, format="csc"), self.l, self.u,
                          eps_abs=1e-5, eps_rel=1e-5, polishing=True, verbose=False)  # fmt: skip

    def step(self, z, y_ref, u_prev):
        qp = self.qp
        q = qp["F"] @ z + qp["G"] @ y_ref + qp["E"] @ u_prev + qp["h"]
        if self.du_max is None:
            self.solver.update(q=q)
        else:
            l, u = self.l.copy(), self.u.copy()
            l[self.N * self.m : self.N * self.m + self.m] += u_prev
            u[self.N * self.m : self.N * self.m + self.m] += u_prev
            self.solver.update(q=q, l=l, u=u)
        res = self.solver.solve(raise_error=False)
        return np.clip(res.x[: self.m], LOWER, UPPER)


class CvxpyCondensed:
    """A DPP-parametrised condensed cvxpy problem (what a cvxpy user would write)."""

    def __init__(self, qp, N, m, n, p, u_ref, du_max=None, cost_scale: float = 1.0):
        import cvxpy as cp

        self.cp = cp
        self.z, self.y, self.u_prev = cp.Parameter(n), cp.Parameter(p), cp.Parameter(m)
        self.U = cp.Variable(N * m)
        Y = qp["Phi"] @ self.z + qp["Gamma"] @ self.U - qp["T"] @ self.y
        cost = (WEIGHTS["Q"] * cp.sum_squares(Y) + WEIGHTS["R"] * cp.sum_squares(self.U - np.tile(u_ref, N))
                + WEIGHTS["S"] * cp.sum_squares(qp["D"] @ self.U - qp["E1"] @ self.u_prev))  # fmt: skip
        cons = [self.U >= LOWER, self.U <= UPPER]
        if du_max is not None:
            cons.append(cp.abs(qp["D"] @ self.U - qp["E1"] @ self.u_prev) <= du_max)
        self.problem = cp.Problem(cp.Minimize(cost_scale * cost), cons)
        self.m = m

    def step(self, z, y_ref, u_prev, **solve_kwargs):
        self.z.value, self.y.value, self.u_prev.value = z, y_ref, u_prev
        self.problem.solve(**solve_kwargs)
        return np.clip(self.U.value[: self.m], LOWER, UPPER)


class CvxpyStates:
    """The textbook MPC with the states as cvxpy variables (DPP parameters)."""

    def __init__(self, model, N, u_ref, du_max=None):
        import cvxpy as cp

        A, B, C = model.A, model.B, model.C
        n, m, p = A.shape[0], B.shape[1], C.shape[0]
        self.z0, self.y, self.u_prev = cp.Parameter(n), cp.Parameter(p), cp.Parameter(m)
        self.U, Z = cp.Variable((N, m)), cp.Variable((N + 1, n))
        cons, cost = [Z[0] == self.z0], 0
        for k in range(N):
            cons += [Z[k + 1] == A @ Z[k] + B @ self.U[k], self.U[k] >= LOWER, self.U[k] <= UPPER]
            prev = self.u_prev if k == 0 else self.U[k - 1]
            cost += WEIGHTS["Q"] * cp.sum_squares(C @ Z[k + 1] - self.y)
            cost += WEIGHTS["R"] * cp.sum_squares(self.U[k] - u_ref) + WEIGHTS["S"] * cp.sum_squares(self.U[k] - prev)
            if du_max is not None:
                cons.append(cp.abs(self.U[k] - prev) <= du_max)
        self.problem = cp.Problem(cp.Minimize(cost), cons)

    def step(self, z, y_ref, u_prev):
        self.z0.value, self.y.value, self.u_prev.value = z, y_ref, u_prev
        self.problem.solve()
        return np.clip(self.U.value[0], LOWER, UPPER)


@contextlib.contextmanager
def c_stdout_silenced():
    """OSQP 1.x prints "Polishing not needed" to the C-level stdout even with verbose=False."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(devnull)
        os.close(saved)


# ---------------------------------------------------------------------------- timing
def _replay(step, traj: dict, steps: int, setup_steps: int = 1, prepare=None) -> tuple[np.ndarray, np.ndarray]:
    """Run ``step(t)`` over the recorded problems; the first ``setup_steps`` and ``prepare(t)`` are not timed."""
    moves, times = [], []
    for t in range(steps):
        if prepare is not None:
            prepare(t)
        t0 = time.perf_counter()
        u = step(t)
        dt = time.perf_counter() - t0
        if t >= setup_steps:
            times.append(dt)
        moves.append(u)
    return np.array(moves), np.array(times) * 1e6


def run_case(case: str, model, N: int, steps: int, slow_steps: int, du_max=None, full: bool = True) -> list[dict]:
    n, m, p = model.A.shape[0], model.B.shape[1], model.C.shape[0]
    traj = record_trajectory(model, N, steps, du_max=du_max)
    im = InputMap.valves(3, LOWER, UPPER)
    y_ref0 = traj["y_ref"][0]
    u_refs = SteadyStateSolver(model, input_map=im)
    # u_ref depends on y_ref: the user baselines use one per target (the targets repeat)
    qps = {}

    def user_qp(y_ref):
        key = y_ref.tobytes()
        if key not in qps:
            qps[key] = user_condensed(model, N, u_refs.solve(y_ref, warn=False).u_ref)
        return qps[key]

    rows: list[dict] = []
    sample = np.linspace(1, steps - 1, min(10, steps - 1)).astype(int)

    # high-accuracy reference on sampled steps: the condensed cvxpy problem, Clarabel to 1e-10
    reference, ref_status = {}, []
    refs_by_target = {}
    for t in sample:
        y_ref = traj["y_ref"][t]
        key = y_ref.tobytes()
        if key not in refs_by_target:
            refs_by_target[key] = CvxpyCondensed(user_qp(y_ref), N, m, n, p, u_refs.solve(y_ref, warn=False).u_ref,
                                                 du_max, cost_scale=1.0 / WEIGHTS["R"])  # fmt: skip
        with warnings.catch_warnings():  # "may be inaccurate": the unscaled costs are ~1e7 (checked below)
            warnings.simplefilter("ignore", UserWarning)
            reference[t] = refs_by_target[key].step(traj["z"][t], y_ref, traj["u_prev"][t], solver="CLARABEL",
                                                    tol_gap_abs=1e-9, tol_gap_rel=1e-12, tol_feas=1e-10)  # fmt: skip
        ref_status.append(refs_by_target[key].problem.status)

    def add(name, moves, times, **extra):
        t_idx = [t for t in sample if t < len(moves)]
        max_du = max(float(np.abs(moves[t] - reference[t]).max()) for t in t_idx) if t_idx else np.nan
        rows.append({"benchmark": "mpc", "case": case, "method": name, "n": n, "N": N,
                     "median_us": float(np.median(times)), "p95_us": float(np.percentile(times, 95)),
                     "steps": int(times.size), "max_du": max_du, **extra})  # fmt: skip

    # the sparse formulation factors a KKT system with N n states: seconds per step at n = 495
    big_sparse = n > 100
    configs = [("condensed", s) for s in ("daqp", "osqp", "clarabel", "cvxpy")]
    if full or not big_sparse:
        configs += [("sparse", s) for s in ("osqp", "clarabel")]
    if not big_sparse:
        configs.append(("sparse", "cvxpy"))
    for formulation, solver in configs:
        if formulation == "sparse" and big_sparse:
            k = 3
        else:
            k = slow_steps if solver == "cvxpy" else steps
        t_build = time.perf_counter()
        mpc = MPC(model, N, input_map=im, du_max=du_max, solver=solver, formulation=formulation, **WEIGHTS)
        build_s = time.perf_counter() - t_build
        statuses = []

        def mpc_step(t, mpc=mpc, statuses=statuses):
            u = mpc.step(traj["z"][t], traj["y_ref"][t])
            statuses.append(mpc.status)
            return u

        def replay_u_prev(t, mpc=mpc):  # the recorded previous input (keeps the warm start)
            mpc.u_prev = traj["u_prev"][t]

        moves, times = _replay(mpc_step, traj, k, prepare=replay_u_prev)
        add(f"koopmpc {formulation}/{solver}", moves, times, build_s=build_s,
            iterations=float(np.mean([s.iterations for s in statuses])),
            fallbacks=int(sum(s.fallback is not None for s in statuses)))  # fmt: skip

    # user baselines
    osqp_by_target = {}

    def osqp_step(t):
        y_ref = traj["y_ref"][t]
        key = y_ref.tobytes()
        if key not in osqp_by_target:
            osqp_by_target[key] = OSQPDirect(user_qp(y_ref), N, m, du_max)
        return osqp_by_target[key].step(traj["z"][t], y_ref, traj["u_prev"][t])

    with c_stdout_silenced():
        for key in {traj["y_ref"][t].tobytes(): t for t in range(steps)}.values():  # set up outside the timing
            osqp_step(key)
        moves, times = _replay(osqp_step, traj, steps)
    add("user: OSQP direct (eps 1e-5, polish)", moves, times)

    cvx_by_target = {}

    def cvx_step(t):
        y_ref = traj["y_ref"][t]
        key = y_ref.tobytes()
        if key not in cvx_by_target:
            cvx_by_target[key] = CvxpyCondensed(user_qp(y_ref), N, m, n, p, u_refs.solve(y_ref, warn=False).u_ref,
                                                du_max)  # fmt: skip
        return cvx_by_target[key].step(traj["z"][t], y_ref, traj["u_prev"][t])

    for key in {traj["y_ref"][t].tobytes(): t for t in range(slow_steps)}.values():
        cvx_step(key)  # compile outside the timing
    moves, times = _replay(cvx_step, traj, slow_steps)
    used = {cvx.problem.solver_stats.solver_name for cvx in cvx_by_target.values() if cvx.problem.solver_stats}
    add("user: cvxpy condensed (DPP)", moves, times, solver=",".join(sorted(used)))

    if full and not quick_states_skip(n, N):
        t_build = time.perf_counter()
        states = CvxpyStates(model, N, u_refs.solve(y_ref0, warn=False).u_ref, du_max)
        states.step(traj["z"][0], y_ref0, traj["u_prev"][0])  # compile
        build_s = time.perf_counter() - t_build
        k = min(slow_steps, 4)
        moves, times = _replay(lambda t: states.step(traj["z"][t], y_ref0, traj["u_prev"][t]), traj, k, 0)
        rows.append({"benchmark": "mpc", "case": case, "method": "user: cvxpy states (hand-written)", "n": n,
                     "N": N, "median_us": float(np.median(times)), "p95_us": float(np.percentile(times, 95)),
                     "steps": int(times.size), "max_du": np.nan, "build_s": build_s})  # fmt: skip

    # the floor: the unconstrained first move as a precomputed linear gain
    qp0 = user_qp(y_ref0)
    Hinv = np.linalg.inv(qp0["H"])[:m]
    Kz, Ky, Ku, k0 = -Hinv @ qp0["F"], -Hinv @ qp0["G"], -Hinv @ qp0["E"], -Hinv @ qp0["h"]
    moves, times = _replay(
        lambda t: np.clip(Kz @ traj["z"][t] + Ky @ y_ref0 + Ku @ traj["u_prev"][t] + k0, LOWER, UPPER), traj, steps
    )
    rows.append({"benchmark": "mpc", "case": case, "method": "unconstrained gain (floor)", "n": n, "N": N,
                 "median_us": float(np.median(times)), "p95_us": float(np.percentile(times, 95)),
                 "steps": int(times.size), "max_du": np.nan})  # fmt: skip

    default = next(r for r in rows if r["method"] == "koopmpc condensed/daqp")["median_us"]
    for r in rows:
        r["size"], r["case"] = case, f"{case}: {r['method']}"  # one unique label per row
        r["ratio"] = r["median_us"] / default
        r["reference_status"] = ",".join(sorted(set(ref_status)))
    if case == "n=495 N=30":
        _mark_targets(rows)
    return rows


# the targets of docs/benchmarks.md at the paper's size, read off the same run: (method, target ratio)
_TARGETS = (
    ("user: cvxpy condensed (DPP)", 40.0),  # default at least 40x faster than condensed cvxpy
    ("user: OSQP direct (eps 1e-5, polish)", 3.0),  # and 3x faster than OSQP called directly
    ("unconstrained gain (floor)", 0.2),  # and within 5x of the unconstrained floor
)


def _mark_targets(rows: list[dict]) -> None:
    """Add ``target_ratio`` / ``meets_target`` to the rows the targets speak of."""
    for r in rows:
        for method, target in _TARGETS:
            if r["method"] == method:
                r["target_ratio"] = target
                # ratio = method time / default time: the floor must be at least 1/5 of it
                r["meets_target"] = bool(r["ratio"] >= target)


def quick_states_skip(n: int, N: int) -> bool:
    """The hand-written states problem is only measured up to N n = 15000 states (compile time)."""
    return n * N > 15000


def run(quick: bool = False) -> list[dict]:
    """Measure every case; ``quick`` runs the main case only, with fewer steps."""
    steps, slow = (60, 4) if quick else (240, 12)
    big = delay_model()
    rows = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        rows += run_case("n=495 N=30", big, 30, steps, slow, full=not quick)
        if not quick:
            rows += run_case("n=495 N=30 du_max=0.01", big, 30, steps, slow, du_max=0.01, full=False)
            rows += run_case("n=495 N=10", big, 10, steps, slow, full=False)
            rows += run_case("n=495 N=100", big, 100, steps, 4, full=False)
            rows += run_case("n=35 N=30", reduced_model(), 30, steps, slow)
    return rows


def _table(rows: list[dict]) -> str:
    head = "| case | method | median us | p95 us | ratio | max abs du | iters | steps |"
    lines = [head, "|" + "---|" * 8]
    for r in rows:
        lines.append(
            f"| {r['size']} | {r['method']} | {r['median_us']:.1f} | {r['p95_us']:.1f} | {r['ratio']:.2f} | "
            f"{r['max_du']:.1e} | {r.get('iterations', float('nan')):.1f} | {r['steps']} |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    print(_table(run(quick="--quick" in sys.argv)))
