"""The exported C controller against the Python one and against exact QP solutions.

Every library here is compiled with the system C compiler (once per module). The reference
arithmetic is the Python :class:`~koopmpc.control.KoopmanController` with DAQP (its default) and
with the same solver as the C library (``solver="kqp"``); the QP solver itself is checked
against DAQP and against the KKT conditions of random box- and rate-constrained QPs.
"""

from __future__ import annotations

import shutil
import subprocess
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from koopmpc import Delays, KoopmanModel
from koopmpc.control import InputMap, KoopmanController
from koopmpc.errors import KoopmpcError, NumericalWarning
from koopmpc.export import DEFAULT_CFLAGS, CompilerNotFoundError, export_c, find_compiler, load_c

TOL = 1e-6


# ---------------------------------------------------------------------- a known linear system
def _linear_system():
    """``x+ = A0 x + B0 u``, ``y = x``: its Delays(1) model is exact (the delay block a pure shift)."""
    rng = np.random.default_rng(3)
    p, m = 3, 2
    A0 = np.array([[0.9, 0.1, 0.0], [0.0, 0.8, 0.05], [0.02, 0.0, 0.95]])
    B0 = 0.2 * rng.standard_normal((p, m))
    n = 2 * p
    A = np.zeros((n, n))
    A[:p, :p] = A0
    A[p:, :p] = np.eye(p)
    B = np.zeros((n, m))
    B[:p] = B0
    C = np.hstack([np.eye(p), np.zeros((p, p))])
    return A0, B0, KoopmanModel(A, B, C, dt=0.1, observables=Delays(1))


def _linear_controller(model, **kwargs):
    options = {"input_map": InputMap.box([-1.0, -0.5], [1.0, 0.8]), "horizon": 8, "process_noise": 1e-4,
               "R": 1e-2, "S": 1e-2, "marker_noise_mm": 0.05, "du_max": [0.3, np.inf]}  # fmt: skip
    options.update(kwargs)
    return KoopmanController(model, **options)


def _linear_run(A0, B0, controllers, steps=200, seed=0, hook=None):
    """Drive the true system with the first controller; every controller sees the same measurements."""
    rng = np.random.default_rng(seed)
    p = A0.shape[0]
    x = np.zeros(p)
    for c in controllers:
        c.reset(x[None, :], u_held=[0.0, 0.0])
    out = [[] for _ in controllers]
    for k in range(steps):
        if hook is not None:
            hook(k)
        y = x + 0.05 * rng.standard_normal(p)
        y[rng.random(p) < 0.2] = np.nan  # lost readings
        ref = np.array([1.5, -0.5, 0.3]) if (k // 50) % 2 == 0 else np.array([-2.0, 1.0, 0.0])
        for i, c in enumerate(controllers):
            out[i].append((c.step(y, ref), c.status))
        x = A0 @ x + B0 @ out[0][-1][0] + 0.01 * rng.standard_normal(p)
    return [(np.array([u for u, _ in o]), [s for _, s in o]) for o in out]


@pytest.fixture(scope="module")
def linear(tmp_path_factory):
    A0, B0, model = _linear_system()
    ctrl = _linear_controller(model)
    out = export_c(ctrl, tmp_path_factory.mktemp("linear"))
    return A0, B0, model, out, load_c(out)


def test_linear_system_commands_equal_the_python_controllers(linear):
    A0, B0, model, _, lib = linear
    py_daqp = _linear_controller(model)
    py_kqp = _linear_controller(model, solver="kqp", solver_options={"stage_vars": 2})  # the C solver's setting
    (u_daqp, st_daqp), (u_kqp, _), (u_c, st_c) = _linear_run(A0, B0, [py_daqp, py_kqp, lib])
    assert np.abs(u_c - u_kqp).max() < TOL
    assert np.abs(u_c - u_daqp).max() < TOL
    assert all(s.success for s in st_c) and all(s.success for s in st_daqp)
    # the bounds and the rate limit bind in this run, and hold exactly
    lo, hi = np.array([-1.0, -0.5]), np.array([1.0, 0.8])
    assert np.all(u_c >= lo) and np.all(u_c <= hi)
    assert np.isclose(u_c, lo).any() or np.isclose(u_c, hi).any()
    du = np.abs(np.diff(np.vstack([[0.0, 0.0], u_c]), axis=0))[:, 0]
    assert du.max() <= 0.3 + 1e-12 and du.max() > 0.3 - 1e-9
    assert max(s.iterations for s in st_c) > 0


def test_the_baseline_build_without_runtime_dispatch_gives_the_same_commands(linear):
    # on x86-64 with GCC and glibc the default build also holds an AVX2/FMA path, picked at load time
    A0, B0, _, out, lib = linear
    baseline = load_c(out, cflags=(*DEFAULT_CFLAGS, "-DKOOPMPC_NO_DISPATCH"))
    (u_c, _), (u_base, st_base) = _linear_run(A0, B0, [lib, baseline])
    assert np.abs(u_c - u_base).max() < 1e-9
    assert all(s.success for s in st_base)


def test_clock_probe_reads_a_plausible_clock_and_checks_its_argument(linear):
    *_, lib = linear
    assert 0.2 < lib.clock_ghz(2_000_000) < 10.0  # GHz: any core this runs on
    with pytest.raises(KoopmpcError, match="n must be a positive"):
        lib.clock_ghz(0)


def test_state_estimate_and_disturbance_equal_the_filters(linear):
    A0, B0, model, _, lib = linear
    py = _linear_controller(model)
    rng = np.random.default_rng(1)
    hist = rng.standard_normal((4, 3))
    hist[1, 2] = np.nan
    hist[:, 0] = np.nan  # a channel lost in the whole history: the model's steady state fills it
    for c in (py, lib):
        c.reset(hist, np.array([[0.1, 0.2], [0.0, 0.5]]))
    for _ in range(20):
        y = rng.standard_normal(3)
        y[rng.integers(3)] = np.nan
        u_py, u_c = py.step(y, np.ones(3)), lib.step(y, np.ones(3))
        np.testing.assert_allclose(lib.status.estimate, py.estimator.z, atol=1e-9)
        np.testing.assert_allclose(lib.status.disturbance, py.estimator.disturbance, atol=1e-9)
        np.testing.assert_allclose(u_c, u_py, atol=TOL)


def test_forced_solver_failure_gives_the_same_fallback(linear):
    """An iteration cap of 0 from step 60: the plan shifted for N - 1 steps, then the reference input."""
    A0, B0, model, _, lib = linear
    py = _linear_controller(model, solver="kqp")
    lib.set_max_iter(1000)

    def fail_from_60(k):
        if k == 60:
            py.mpc.backend.set_limits(max_iter=0, time_limit=None)
            lib.set_max_iter(0)

    (u_py, st_py), (u_c, st_c) = _linear_run(A0, B0, [py, lib], steps=90, hook=fail_from_60)
    lib.set_max_iter(1000)
    kinds_py = [s.fallback for s in st_py]
    kinds_c = [s.fallback for s in st_c]
    assert kinds_c == kinds_py
    assert kinds_c[59] is None and kinds_c[60:67] == ["shifted_plan"] * 7 and kinds_c[67] == "reference_input"
    np.testing.assert_allclose(u_c, u_py, atol=TOL)
    assert np.all(u_c >= [-1.0, -0.5]) and np.all(u_c <= [1.0, 0.8])


def test_reset_starts_afresh_bit_for_bit_and_keeps_the_iteration_budget(linear, tmp_path):
    """The same history and measurements after a second reset give the same commands to the last bit (the
    QP solver's warm start, factor and pause state are not carried over), with bounds only (the box-only
    method, whose factor outlives a solve) and with rate limits, in C and in the Python controller with the
    same solver; an iteration budget set before the reset still holds after it."""
    A0, B0, model, _, rate_lib = linear
    box_lib = load_c(export_c(_linear_controller(model, du_max=None, horizon=30), tmp_path / "box"))
    box_py = _linear_controller(model, du_max=None, horizon=30, solver="kqp", solver_options={"stage_vars": 2})
    rate_lib.set_max_iter(1000)
    for lib in (box_lib, rate_lib, box_py):
        (u1, st1), = _linear_run(A0, B0, [lib], steps=150, seed=4)
        (u2, st2), = _linear_run(A0, B0, [lib], steps=150, seed=4)
        assert max(s.iterations for s in st1) > 0  # the solver's state mattered: bounds were active
        assert np.array_equal(u1, u2)
        assert [s.iterations for s in st1] == [s.iterations for s in st2]
    rate_lib.set_max_iter(0)
    (u0, st0), = _linear_run(A0, B0, [rate_lib], steps=3, seed=4)
    rate_lib.set_max_iter(1000)
    assert all(s.fallback == "reference_input" for s in st0)  # no plan yet: the reference input
    assert np.all(u0 >= [-1.0, -0.5]) and np.all(u0 <= [1.0, 0.8])


def test_valve_play_compensation_and_a_new_export_into_the_same_folder(tmp_path):
    """The controller's play inverse in C; re-exporting into a folder loads the new library."""
    import inspect

    if "valve_play" not in inspect.signature(KoopmanController).parameters:
        pytest.skip("KoopmanController has no valve_play option")
    A0, B0, model = _linear_system()
    for play in (0.0, 0.05):
        kwargs = {"valve_play": play, "play_deadband": 0.01} if play else {}
        lib = load_c(export_c(_linear_controller(model, **kwargs), tmp_path / "same"))
        (u_py, _), (u_c, _) = _linear_run(A0, B0, [_linear_controller(model, **kwargs), lib], steps=80)
        assert np.abs(u_c - u_py).max() < TOL


def test_reference_preview_along_the_horizon(tmp_path):
    """A moving target, as a trajectory of the next rows and as a function of time (preview=True)."""
    A0, B0, model = _linear_system()
    py = _linear_controller(model)
    lib = load_c(export_c(py, tmp_path, preview=True))
    rng = np.random.default_rng(2)
    x = np.zeros(3)
    for c in (py, lib):
        c.reset(x[None, :], u_held=[0.0, 0.0])

    def ref(t):
        return np.array([np.sin(t), 0.5 * np.cos(0.5 * t), 0.02 * t])

    for k in range(60):
        y = x + 0.05 * rng.standard_normal(3)
        target = ref if k % 2 else np.array([ref((k + 1 + j) * model.dt) for j in range(5)])  # padded to N
        u_py, u_c = py.step(y, target), lib.step(y, target)
        np.testing.assert_allclose(u_c, u_py, atol=TOL)
        x = A0 @ x + B0 @ u_py


def test_input_delays_and_a_start_from_a_command_history(tmp_path):
    """A model with past inputs in its state (Korda-Mezic): the lift takes the commands held before."""
    from koopmpc.data import Dataset
    from koopmpc.fit import fit_hdmd

    rng = np.random.default_rng(4)
    A0, B0 = np.array([[0.9, 0.1], [0.0, 0.8]]), np.array([[0.3], [0.2]])
    u = rng.uniform(-1.0, 1.0, (1500, 1))
    x, Y = np.zeros(2), []
    for t in range(u.shape[0]):
        Y.append(x.copy())
        x = A0 @ x + B0 @ u[t] + 0.01 * rng.standard_normal(2)
    Y = np.array(Y)
    model = fit_hdmd(Dataset(Y, u, 0.1), Delays(1, input_delays=2))
    ctrl = KoopmanController(model, Dataset(Y, u, 0.1), input_map=InputMap.box([-1.0], [1.0]), horizon=10, R=1e-2,
                             S=1e-2, marker_noise_mm=0.01, du_max=0.2)  # fmt: skip
    lib = load_c(export_c(ctrl, tmp_path))
    for c in (ctrl, lib):
        c.reset(Y[:5], u[:5])
    x = Y[4]
    for k in range(60):
        y = x + 0.01 * rng.standard_normal(2)
        y[0] = np.nan if k % 5 == 0 else y[0]
        target = np.array([1.0, 0.5]) if k < 30 else np.array([-1.0, -0.5])
        u_py, u_c = ctrl.step(y, target), lib.step(y, target)
        np.testing.assert_allclose(u_c, u_py, atol=TOL)
        x = A0 @ x + B0 @ u_py


def test_library_builds_as_strict_c99_with_make_and_runs_its_example(linear):
    _, _, _, out, _ = linear
    cc = find_compiler()
    sources = ["kmpc.c", "kqp.c", "kbox.c", "kmpc_data.c", "example_loop.c"]
    for flags in ([], ["-DKOOPMPC_FLOAT"], ["-DKOOPMPC_NO_DISPATCH"]):
        res = subprocess.run([cc, "-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", *flags, *sources, "-lm",
                              "-o", "example"], cwd=out, capture_output=True, text=True)  # fmt: skip
        assert res.returncode == 0, res.stderr
        run = subprocess.run(["./example"], cwd=out, capture_output=True, text=True, timeout=30)
        assert run.returncode == 0 and "per step" in run.stdout
    replay = ["kmpc_replay.c", "kmpc_bench.c", "kmpc.c", "kqp.c", "kbox.c", "kmpc_data.c"]
    res = subprocess.run([cc, "-std=c99", "-pedantic", "-Wall", "-Wextra", "-Werror", "-DKOOPMPC_NO_DISPATCH",
                          *replay, "-lm", "-o", "replay"], cwd=out, capture_output=True, text=True)  # fmt: skip
    assert res.returncode == 0, res.stderr
    if shutil.which("make"):
        res = subprocess.run(["make", "-s", f"CC={cc}"], cwd=out, capture_output=True, text=True)
        assert res.returncode == 0, res.stderr
        assert (out / "libkmpc.a").is_file() and (out / "kmpc_replay").is_file()


def test_reset_and_step_check_their_arguments(linear):
    *_, lib = linear
    with pytest.raises(KoopmpcError, match="u_held"):
        lib.reset(np.zeros((1, 3)), u_held=[2.0, 0.0])
    lib.reset(np.zeros((1, 3)))
    with pytest.raises(KoopmpcError, match="y_ref"):
        lib.step(np.zeros(3), np.full(3, np.nan))
    with pytest.raises(KoopmpcError, match="preview"):
        lib.step(np.zeros(3), np.arange(6.0).reshape(2, 3))
    with pytest.raises(KoopmpcError, match="shape"):
        lib.step(np.zeros(4), np.zeros(3))


def test_no_compiler_fails_loudly(monkeypatch, linear):
    monkeypatch.setenv("CC", "no-such-compiler-koopmpc")
    with pytest.raises(CompilerNotFoundError, match="no C compiler found"):
        find_compiler()
    with pytest.raises(CompilerNotFoundError):
        load_c(linear[3])


def test_kqp_backend_runs_without_importing_export():
    """The "kqp" backend and its C source live under koopmpc.control (below export in the layers)."""
    import sys

    code = ("import sys, numpy as np\n"
            "from koopmpc.control.qp import make_solver\n"
            "s = make_solver('kqp'); s.setup(np.eye(2), None, -np.ones(2), np.ones(2))\n"
            "x, info = s.solve(np.array([-3.0, 0.5]))\n"
            "assert info.success and np.allclose(x, [1.0, -0.5]), (x, info)\n"
            "bad = [m for m in sys.modules if m.startswith('koopmpc.export')]\n"
            "assert not bad, bad\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_unsupported_controllers_are_refused(tmp_path):
    _, _, model = _linear_system()
    ctrl = _linear_controller(model)
    ctrl.estimator._mode = "time_varying"
    with pytest.raises(KoopmpcError, match="steady-state filter"):
        export_c(ctrl, tmp_path)
    with pytest.raises(KoopmpcError, match="controller must have"):
        export_c(object(), tmp_path)


# ---------------------------------------------------------------------- the QP solver alone
def _random_qp(rng, N, m, rate):
    nv = N * m
    G = rng.standard_normal((nv, nv))
    H = G @ G.T + 0.1 * np.eye(nv)
    rows = []
    if rate:
        for k in range(1, N):
            for j in range(m):
                r = np.zeros(nv)
                r[k * m + j], r[(k - 1) * m + j] = 1.0, -1.0
                rows.append(r)
    A = np.array(rows) if rows else None
    nr = len(rows)
    lo = np.concatenate([np.full(nv, -1.0), np.full(nr, -0.3)])
    hi = np.concatenate([np.full(nv, 1.0), np.full(nr, 0.3)])
    return H, A, lo, hi


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), N=st.integers(1, 10), m=st.integers(1, 3), rate=st.booleans())
def test_kqp_solves_box_and_rate_qps_exactly(seed, N, m, rate):
    """KKT conditions hold to 1e-9 and the solution equals DAQP's, over warm-started sequences."""
    import daqp

    from koopmpc.control.qp import make_solver

    rng = np.random.default_rng(seed)
    H, A, lo, hi = _random_qp(rng, N, m, rate)
    nv = H.shape[0]
    solver = make_solver("kqp")
    solver.setup(H, A, lo, hi)
    A_all = np.vstack([np.eye(nv)] + ([A] if A is not None else []))
    for rep in range(4):
        q = 5.0 * rng.standard_normal(nv)
        x, info = solver.solve(q, None, None, warm_start=None if rep == 0 else (None, None))
        assert info.success
        lam = info.dual
        ax = A_all @ x
        assert np.all(ax >= lo - 1e-9) and np.all(ax <= hi + 1e-9)  # primal feasible
        np.testing.assert_allclose(H @ x + q + A_all.T @ lam, 0.0, atol=1e-9)  # stationary
        assert np.all(np.abs(ax - hi)[lam > 1e-12] < 1e-9) and np.all(np.abs(ax - lo)[lam < -1e-12] < 1e-9)
        sense = np.zeros(lo.size, dtype=np.intc)
        x_ref, _, flag, _ = daqp.solve(H, q, np.zeros((0, nv)) if A is None else A, hi, lo, sense, primal_tol=1e-12)
        assert flag == 1
        np.testing.assert_allclose(x, x_ref, atol=1e-8)


# ---------------------------------------------------------------------- the simulated arm
@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    pytest.importorskip("mujoco")
    from koopmpc.datasets import paper_dataset
    from koopmpc.fit import fit_hdmd
    from koopmpc.plants import HelicalArm
    from koopmpc.spectral import reduce

    data = paper_dataset(60.0, marker_noise_mm=0.1, seed=5, progress=False)
    train, verify = data.split(0.5)
    full = fit_hdmd(train, Delays(2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        reduced = reduce(full, 16, train)
    rest = HelicalArm(seed=3).reset()
    return {"models": {"full": full, "reduced": reduced}, "verify": verify, "rest": rest,
            "tmp": tmp_path_factory.mktemp("arm")}  # fmt: skip


def _arm_loop(arm, which):
    """The default Python controller of one arm model in 300 closed-loop steps (0.1 mm noise, 10% lost
    markers), its exported library and the start the others reset from; computed once per model."""
    from koopmpc.loop import run_controller
    from koopmpc.plants import HelicalArm

    key = f"loop_{which}"
    if key not in arm:
        model, im = arm["models"][which], InputMap.valves()
        options = {"input_map": im, "rest_output": arm["rest"]}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", NumericalWarning)
            py = KoopmanController(model, arm["verify"], **options)
            py_kqp = KoopmanController(model, arm["verify"], solver="kqp", solver_options={"stage_vars": 3},
                                       **options)
        out = export_c(py, arm["tmp"] / which)
        y_ref = arm["rest"] + np.tile([15.0, 0.0, -5.0], 15)
        res = run_controller(HelicalArm(seed=4, dropout=0.1), py, y_ref, 300, warmup_steps=5)
        plant = HelicalArm(seed=4, dropout=0.1)  # the same start and measurements for the others
        history = [plant.reset()] + [plant.step(im.plant_inputs(im.lower)) for _ in range(5)]
        arm[key] = {"py_kqp": py_kqp, "out": out, "y_ref": y_ref, "res": res, "im": im,
                    "start": np.vstack(history[:-1])}  # fmt: skip
    return arm[key]


@pytest.mark.sim
@pytest.mark.parametrize("which", ["full", "reduced"])
def test_arm_closed_loop_commands_equal_the_python_controllers(arm, which, record_property):
    """300 closed-loop steps with 0.1 mm noise and 10% lost markers; float build's error reported."""
    loop = _arm_loop(arm, which)
    res, im, start, y_ref, out = loop["res"], loop["im"], loop["start"], loop["y_ref"], loop["out"]
    libs = {"double": load_c(out)}
    if which == "full":  # the float build's error, reported once (its build costs seconds)
        libs["float"] = load_c(out, float_build=True)
    assert np.isnan(res.y).mean() > 0.05  # markers were lost
    U = {}
    for name, c in {"kqp": loop["py_kqp"], **libs}.items():
        c.reset(start, np.tile(im.lower, (len(start), 1)), u_held=im.lower)
        U[name] = np.array([c.step(res.y[k], y_ref) for k in range(300)])
        assert np.all(U[name] >= im.lower - 1e-7) and np.all(U[name] <= im.upper + 1e-7)
    assert np.abs(U["double"] - U["kqp"]).max() < TOL
    assert np.abs(U["double"] - res.u).max() < TOL
    assert np.all(U["double"] >= im.lower) and np.all(U["double"] <= im.upper)  # exactly, in double
    if "float" in U:
        float_error = float(np.abs(U["float"] - res.u).max())
        record_property(f"float_build_max_abs_du_{which}", float_error)
        print(f"{which}: float build max |du| = {float_error:.2e}")
        assert np.isfinite(float_error)


@pytest.mark.sim
def test_arm_reduced_model_on_a_raspberry_pi_core(arm, tmp_path):
    """The reduced model's library cross-compiled for the Pi 4's 64-bit system (Cortex-A72) and run
    under QEMU as the kmpc_replay program: the Python controller's commands to 1e-6."""
    from koopmpc.export.replay import PI4_TARGETS, PROGRAM_CFLAGS, build_replay, run_replay, write_replay_input

    cc, emulator, flags = PI4_TARGETS["aarch64"]
    if shutil.which(cc) is None or shutil.which(emulator) is None:
        pytest.skip(f"{cc} and {emulator} are needed (Debian/Ubuntu: gcc-aarch64-linux-gnu, qemu-user)")
    loop = _arm_loop(arm, "reduced")
    res, im = loop["res"], loop["im"]
    inp = write_replay_input(tmp_path / "in.bin", loop["start"], res.y[:300], loop["y_ref"],
                             u_history=np.tile(im.lower, (len(loop["start"]), 1)), u_held=im.lower)
    exe = build_replay(loop["out"], cc=cc, cflags=(*PROGRAM_CFLAGS, "-static", *flags),
                       program=tmp_path / "kmpc_replay_aarch64")
    out, _ = run_replay(exe, inp, tmp_path / "out.bin", passes=1, runner=(emulator,))
    assert np.abs(out.u - res.u).max() < TOL
    assert np.all(out.u >= im.lower) and np.all(out.u <= im.upper)


@pytest.mark.sim
def test_cli_export_writes_the_library_and_refuses_to_overwrite(arm, tmp_path, capsys):
    from koopmpc.cli import main

    model_path, data_path = tmp_path / "model.npz", tmp_path / "verify.npz"
    arm["models"]["full"].save(model_path)
    arm["verify"].save(data_path)
    out = tmp_path / "c"
    args = ["export", str(model_path), "--data", str(data_path), "--out", str(out), "--horizon", "10", "--no-build"]
    assert main(args) == 0
    assert (out / "kmpc.h").is_file() and (out / "kmpc_data.c").is_file() and (out / "Makefile").is_file()
    assert "#define KMPC_HOR 10" in (out / "kmpc_data.h").read_text()
    head = (out / "replay_check.bin").read_bytes()[:36]  # recorded steps with the Python commands
    assert head[:8] == b"KMPCRIN1" and list(np.frombuffer(head, "<i4", 7, 8)[[0, 1, 4, 6]]) == [45, 3, 300, 1]
    assert main(args) == 2  # the files exist now: --force is needed
    assert "--force" in capsys.readouterr().err
    assert main([*args[:-1], "--force"]) == 0  # built here: the library, and the check run on this computer
    printed = capsys.readouterr().out
    assert "compiled and loaded" in printed and "commands against the expected ones" in printed
    assert printed.rstrip().endswith(": match")
