"""``kmpc_replay``: the exported library run as a program on recorded steps, here and on Arm cores.

The reference is the default Python :class:`~koopmpc.control.KoopmanController` (DAQP, the QP's
exact solution). The program is built with the system C compiler, and with the cross compilers of
a Raspberry Pi 4's two systems (64-bit ``aarch64``, 32-bit ``armhf``) run under QEMU's user-mode
emulator where those tools are installed (``.ci/run`` installs them when it can).
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from koopmpc import Delays, KoopmanModel
from koopmpc.control import InputMap, KoopmanController
from koopmpc.errors import KoopmpcError
from koopmpc.export import export_c
from koopmpc.export.replay import (
    PI4_TARGETS,
    PROGRAM_CFLAGS,
    build_replay,
    read_replay_output,
    record_replay,
    run_replay,
    write_replay_input,
)

TOL = 1e-6
ELF_MACHINE = {"aarch64": 183, "armhf": 40}  # e_machine of an ELF header: EM_AARCH64, EM_ARM


def _model():
    """``x+ = A0 x + B0 u``, ``y = x`` as an exact ``Delays(1)`` model (the delay block a pure shift)."""
    A0 = np.array([[0.92, 0.1, 0.0], [0.0, 0.85, 0.05], [0.03, 0.0, 0.9]])
    B0 = np.array([[0.3, -0.1], [0.05, 0.25], [-0.2, 0.1]])
    p = 3
    A = np.zeros((2 * p, 2 * p))
    A[:p, :p], A[p:, :p] = A0, np.eye(p)
    B = np.vstack([B0, np.zeros((p, 2))])
    C = np.hstack([np.eye(p), np.zeros((p, p))])
    return A0, B0, KoopmanModel(A, B, C, dt=0.1, observables=Delays(1))


def _closed_loop(A0, B0, ctrl, steps=150, seed=1):
    """The Python controller on the true system: its start, measurements (20% lost), targets, commands."""
    rng = np.random.default_rng(seed)
    x = np.zeros(3)
    start = x[None, :].copy()
    ctrl.reset(start, u_held=[0.0, 0.0])
    Y, R, U = [], [], []
    for k in range(steps):
        y = x + 0.03 * rng.standard_normal(3)
        y[rng.random(3) < 0.2] = np.nan
        ref = np.array([2.0, -1.5, 0.5]) if (k // 40) % 2 == 0 else np.array([-2.5, 2.0, -0.5])  # bounds bind
        u = ctrl.step(y, ref)
        Y.append(y), R.append(ref), U.append(u)
        x = A0 @ x + B0 @ u + 0.01 * rng.standard_normal(3)
    return start, np.array(Y), np.array(R), np.array(U)


@pytest.fixture(scope="module", params=["box", "rate"])
def recorded(request, tmp_path_factory):
    """An exported controller (bounds only: the primal method; with a rate limit: the dual one) and a
    recorded closed loop of its Python original."""
    A0, B0, model = _model()
    du_max = [np.inf, np.inf] if request.param == "box" else [0.2, np.inf]
    ctrl = KoopmanController(model, input_map=InputMap.box([-1.0, -0.6], [1.0, 0.9]), horizon=10,
                             process_noise=1e-4, R=1e-2, S=1e-2, marker_noise_mm=0.03, du_max=du_max)
    tmp = tmp_path_factory.mktemp(f"replay_{request.param}")
    out = export_c(ctrl, tmp / "lib")
    exe = build_replay(out)  # (the default build: the one the exported Makefile makes)
    start, Y, R, U = _closed_loop(A0, B0, ctrl)
    inp = write_replay_input(tmp / "in.bin", start, Y, R, u_held=[0.0, 0.0])
    lower, upper = np.array([-1.0, -0.6]), np.array([1.0, 0.9])
    assert np.mean(np.isclose(U, lower) | np.isclose(U, upper)) > 0.1  # the bounds bind
    return {"ctrl": ctrl, "out": out, "exe": exe, "input": inp, "U": U, "tmp": tmp, "lower": lower, "upper": upper}


def test_replay_program_gives_the_python_controllers_commands(recorded):
    res, line = run_replay(recorded["exe"], recorded["input"], recorded["tmp"] / "out.bin", passes=3)
    assert res.u.shape == recorded["U"].shape and res.real_bytes == 8 and res.passes == 3
    assert np.abs(res.u - recorded["U"]).max() < TOL
    assert np.all(res.codes == 0) and res.identical
    assert np.all(res.u >= recorded["lower"]) and np.all(res.u <= recorded["upper"])
    assert np.all(res.step_time_s > 0) and "step median" in line and "passes identical" in line


def test_the_program_checks_its_commands_against_the_python_controllers(recorded, tmp_path):
    """record_replay stores the Python commands; the program compares by itself (status 4 beyond the tolerance)."""
    A0, B0, _ = _model()
    ctrl = recorded["ctrl"]
    start, Y, R, U = _closed_loop(A0, B0, ctrl, steps=60, seed=2)
    U_rec = record_replay(ctrl, tmp_path / "check.bin", start, Y, R, u_held=[0.0, 0.0])
    np.testing.assert_array_equal(U_rec, U)  # the same controller from the same reset: the same commands
    res, line = run_replay(recorded["exe"], tmp_path / "check.bin", tmp_path / "o.bin", passes=1)
    assert "against the expected ones" in line and line.endswith(": match")
    bad = U.copy()
    bad[30, 1] += 1e-3
    write_replay_input(tmp_path / "bad.bin", start, Y, R, u_held=[0.0, 0.0], expected=bad, tolerance=1e-6)
    with pytest.raises(KoopmpcError, match=r"(?s)status 4 .*max \|du\| = 0.001 \(tolerance 1e-06\): DIFFER"):
        run_replay(recorded["exe"], tmp_path / "bad.bin", tmp_path / "o2.bin", passes=1)
    assert np.abs(read_replay_output(tmp_path / "o2.bin").u - U).max() < TOL  # the output is still written


def test_float_build_of_the_program_reports_single_precision(recorded):
    # (the baseline copy alone: it compiles in a quarter of the time of the default build's two copies)
    exe = build_replay(recorded["out"], float_build=True, cflags=(*PROGRAM_CFLAGS, "-DKOOPMPC_NO_DISPATCH"))
    res, _ = run_replay(exe, recorded["input"], recorded["tmp"] / "out_f.bin", passes=1)
    assert res.real_bytes == 4
    assert np.abs(res.u - recorded["U"]).max() < 1e-3  # single precision: ~1e-6 relative per operation


@pytest.mark.parametrize("target", sorted(PI4_TARGETS))
def test_raspberry_pi_builds_give_the_same_commands(recorded, target):
    """Cross-compiled for the Pi 4's Cortex-A72 and run under QEMU: equal to the Python commands."""
    cc, emulator, flags = PI4_TARGETS[target]
    if shutil.which(cc) is None or shutil.which(emulator) is None:
        pytest.skip(f"{cc} and {emulator} are needed (Debian/Ubuntu: gcc-{cc.removesuffix('-gcc')}, qemu-user)")
    exe = build_replay(recorded["out"], cc=cc, cflags=(*PROGRAM_CFLAGS, "-static", *flags),
                       program=recorded["tmp"] / f"kmpc_replay_{target}")
    head = exe.read_bytes()[:20]
    assert head[:4] == b"\x7fELF" and int.from_bytes(head[18:20], "little") == ELF_MACHINE[target]
    res, _ = run_replay(exe, recorded["input"], recorded["tmp"] / f"out_{target}.bin", passes=1, runner=(emulator,))
    assert np.abs(res.u - recorded["U"]).max() < TOL
    assert np.all(res.codes == 0)
    assert np.all(res.u >= recorded["lower"]) and np.all(res.u <= recorded["upper"])


def test_replay_program_refuses_another_librarys_input(recorded, tmp_path):
    exe = recorded["exe"]
    other = write_replay_input(tmp_path / "other.bin", np.zeros((1, 4)), np.zeros((5, 4)), np.zeros(4), u_held=[0, 0])
    with pytest.raises(KoopmpcError, match="has 4 outputs and 2 commands; this library has 3 and 2"):
        run_replay(exe, other, tmp_path / "o.bin")
    (tmp_path / "short.bin").write_bytes(recorded["input"].read_bytes()[:-8])
    with pytest.raises(KoopmpcError, match="shorter than its sizes"):
        run_replay(exe, tmp_path / "short.bin", tmp_path / "o.bin")
    held_outside = write_replay_input(tmp_path / "held.bin", np.zeros((1, 3)), np.zeros((5, 3)), np.zeros(3),
                                      u_held=[5.0, 0.0])
    with pytest.raises(KoopmpcError, match="kmpc_reset returned -2"):
        run_replay(exe, held_outside, tmp_path / "o.bin")


def test_replay_files_check_their_arguments(tmp_path):
    with pytest.raises(KoopmpcError, match=r"Y must have shape \(any, 3\)"):
        write_replay_input(tmp_path / "a.bin", np.zeros((2, 3)), np.zeros((5, 2)), np.zeros(3), u_held=[0.0])
    with pytest.raises(KoopmpcError, match="at least one row each, got 2 and 0"):
        write_replay_input(tmp_path / "a.bin", np.zeros((2, 3)), np.zeros((0, 3)), np.zeros(3), u_held=[0.0])
    with pytest.raises(KoopmpcError, match="Y_ref contains NaN"):
        write_replay_input(tmp_path / "a.bin", np.zeros((2, 3)), np.zeros((5, 3)), [np.nan, 0, 0], u_held=[0.0])
    with pytest.raises(KoopmpcError, match="number of commands m is unknown"):
        write_replay_input(tmp_path / "a.bin", np.zeros((2, 3)), np.zeros((5, 3)), np.zeros(3))
    with pytest.raises(KoopmpcError, match=r"u_held must have shape \(2\), got \(1,\)"):
        write_replay_input(tmp_path / "a.bin", np.zeros((2, 3)), np.zeros((5, 3)), np.zeros(3),
                           u_history=np.zeros((4, 2)), u_held=[0.0])
    (tmp_path / "bad.bin").write_bytes(b"not a replay output at all, longer than 36 bytes ...")
    with pytest.raises(KoopmpcError, match="is not a kmpc_replay output"):
        read_replay_output(tmp_path / "bad.bin")
    with pytest.raises(KoopmpcError, match=r"expected must have shape \(5, 1\), got \(4, 1\)"):
        write_replay_input(tmp_path / "a.bin", np.zeros((2, 3)), np.zeros((5, 3)), np.zeros(3), u_held=[0.0],
                           expected=np.zeros((4, 1)))
    with pytest.raises(KoopmpcError, match="tolerance must be"):
        write_replay_input(tmp_path / "a.bin", np.zeros((2, 3)), np.zeros((5, 3)), np.zeros(3), u_held=[0.0],
                           expected=np.zeros((5, 1)), tolerance=-1.0)
    with pytest.raises(KoopmpcError, match="is not an exported library"):
        build_replay(tmp_path)


def test_export_commands_check_steps_switch_between_recorded_poses():
    """koopmpc export's check: the recording's start pose and its farthest pose, switched every 50 steps; a
    channel lost throughout gets a finite target (0 here, the only value it can take)."""
    from types import SimpleNamespace

    from koopmpc.export.cli import _check_steps

    y = np.zeros((400, 3))
    y[:, 0] = 1.0
    y[200:240, 1] = 5.0  # the excursion: the farthest pose
    y[:, 2] = np.nan
    y_history, Y, Y_ref = _check_steps(SimpleNamespace(episodes=[SimpleNamespace(y=y)]), history=11)
    assert y_history.shape == (11, 3) and Y.shape == (300, 3) and np.isfinite(Y_ref).all()
    np.testing.assert_array_equal(Y_ref[:50], np.tile([1.0, 0.0, 0.0], (50, 1)))
    np.testing.assert_array_equal(Y_ref[50:100], np.tile([1.0, 5.0, 0.0], (50, 1)))
    np.testing.assert_array_equal(Y_ref[100:150], Y_ref[:50])
    with pytest.raises(KoopmpcError, match="first episode has 12 samples; the check needs more than 12"):
        _check_steps(SimpleNamespace(episodes=[SimpleNamespace(y=y[:12])]), history=11)
