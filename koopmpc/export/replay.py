"""Check and time an exported controller on the computer it is built for: the ``kmpc_replay`` program.

:func:`record_replay` runs the Python controller over recorded steps and writes them with its
commands (or :func:`write_replay_input` writes steps alone). ``kmpc_replay``, built from the
exported folder on the robot's computer (``make``) or here by :func:`build_replay` with a cross
compiler, runs the steps through the library, compares its commands with the Python controller's
by itself and writes them with each step's time; :func:`read_replay_output` reads that back
(``docs/embedded.md``, "Check the build there"). The file formats are in ``kmpc_replay.c``'s
header comment; both are little-endian, as are x86-64 and the Raspberry Pi's Arm cores.
"""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from koopmpc._validation import as_array, check_shape, positive_float, positive_int
from koopmpc.errors import KoopmpcError
from koopmpc.export._build import CompilerNotFoundError, find_compiler
from koopmpc.files import write_bytes_atomic

__all__ = ["PI4_TARGETS", "PROGRAM_CFLAGS", "ReplayOutput", "build_replay", "read_replay_output", "record_replay",
           "run_replay", "write_replay_input"]

#: Flags of the replay program: the exported Makefile's.
PROGRAM_CFLAGS = ("-std=c99", "-O3", "-ffp-contract=fast", "-Wall", "-Wextra")
#: Cross builds for a Raspberry Pi 4 (Cortex-A72) under its 64-bit and its 32-bit system: target ->
#: (compiler, QEMU user-mode emulator, target flags); add ``"-static"`` to run the program without the
#: target's libraries (Debian/Ubuntu packages gcc-aarch64-linux-gnu, gcc-arm-linux-gnueabihf, qemu-user).
PI4_TARGETS: dict[str, tuple[str, str, tuple[str, ...]]] = {
    "aarch64": ("aarch64-linux-gnu-gcc", "qemu-aarch64", ("-mcpu=cortex-a72",)),
    "armhf": ("arm-linux-gnueabihf-gcc", "qemu-arm", ("-mcpu=cortex-a72", "-mfpu=neon-fp-armv8", "-mfloat-abi=hard")),
}
_IN_MAGIC, _OUT_MAGIC = b"KMPCRIN1", b"KMPCROUT"
_LIBRARY_SOURCES = ("kmpc_replay.c", "kmpc_bench.c", "kmpc.c", "kqp.c", "kbox.c", "kmpc_data.c")


def _rows(value: Any, name: str, width: int | None, *, allow_nan: bool) -> np.ndarray:
    arr = as_array(value, name, ndim=(1, 2), allow_nan=allow_nan)
    arr = arr[None, :] if arr.ndim == 1 else arr
    check_shape(arr, (None, width), name)
    return np.ascontiguousarray(arr, dtype="<f8")


def write_replay_input(path: str | Path, y_history: Any, Y: Any, Y_ref: Any, *, u_history: Any = None,
                       u_held: Any = None, expected: Any = None, tolerance: float = 1e-6) -> Path:
    """Write the input of ``kmpc_replay``: a reset and the steps that follow it.

    Parameters
    ----------
    path : str or Path
        The file to write (replaced atomically).
    y_history : array_like of shape (rows, p)
        As :meth:`koopmpc.control.KoopmanController.reset`: outputs oldest first, NaN = lost.
    Y : array_like of shape (T, p)
        The measurement of each step (NaN = lost).
    Y_ref : array_like of shape (T, p) or (p,)
        The target of each step (one row: the same target throughout); finite.
    u_history : array_like of shape (k, m), optional
        Commands held before the samples of ``y_history``; ``None``: a start from rest.
    u_held : array_like of shape (m,), optional
        The command the plant holds until the first step (``None``: the last row of ``u_history``).
    expected : array_like of shape (T, m), optional
        The commands the library must give (the Python controller's: :func:`record_replay`); the
        program then compares its own with them and exits with status 4 beyond ``tolerance``.
    tolerance : float
        Largest absolute difference from ``expected`` accepted (duty).

    Returns
    -------
    Path
        ``path``.
    """
    yh = _rows(y_history, "y_history", None, allow_nan=True)
    p = yh.shape[1]
    Yv = _rows(Y, "Y", p, allow_nan=True)
    T = Yv.shape[0]
    if T < 1 or yh.shape[0] < 1:
        raise KoopmpcError(f"y_history and Y need at least one row each, got {yh.shape[0]} and {T}")
    R = _rows(Y_ref, "Y_ref", p, allow_nan=False)
    if R.shape[0] == 1 and T > 1:
        R = np.ascontiguousarray(np.repeat(R, T, axis=0))
    check_shape(R, (T, p), "Y_ref")
    uh = np.zeros((0, 0), dtype="<f8")
    m: int | None = None
    if u_history is not None:
        uh = _rows(u_history, "u_history", None, allow_nan=False)
        m = uh.shape[1]
    held = None
    if u_held is not None:
        held = np.ascontiguousarray(as_array(u_held, "u_held", ndim=1), dtype="<f8")
        if m is not None:
            check_shape(held, (m,), "u_held")
        m = held.shape[0]
    if m is None:
        raise KoopmpcError("the number of commands m is unknown: give u_history (k, m) or u_held (m,) "
                           "(for a start from rest, u_held = the lower bounds)")
    exp = None
    if expected is not None:
        exp = _rows(expected, "expected", m, allow_nan=False)
        check_shape(exp, (T, m), "expected")
    tol = positive_float(tolerance, "tolerance")
    header = np.array([p, m, yh.shape[0], uh.shape[0], T, int(held is not None), int(exp is not None)], dtype="<i4")
    parts = [_IN_MAGIC, header.tobytes(), np.array([tol], dtype="<f8").tobytes(), yh.tobytes(), uh.tobytes()]
    if held is not None:
        parts.append(held.tobytes())
    parts += [Yv.tobytes(), R.tobytes()]
    if exp is not None:
        parts.append(exp.tobytes())
    return write_bytes_atomic(path, b"".join(parts))


def record_replay(controller: Any, path: str | Path, y_history: Any, Y: Any, Y_ref: Any, *, u_history: Any = None,
                  u_held: Any = None, tolerance: float = 1e-6) -> np.ndarray:
    """Run a Python controller over recorded steps and write them, with its commands as the expected ones.

    ``kmpc_replay`` on the robot's computer then checks the library built there against the Python
    controller by itself (its exit status is 4 when a command differs by more than ``tolerance``).

    Parameters
    ----------
    controller : KoopmanController
        The controller that was exported (reset here).
    path, y_history, Y, Y_ref, u_history, u_held, tolerance
        As :func:`write_replay_input`; ``u_held=None`` without ``u_history`` is a start from rest
        (the lower bounds held).

    Returns
    -------
    numpy.ndarray of shape (T, m)
        The controller's commands.
    """
    yh = as_array(y_history, "y_history", ndim=(1, 2), allow_nan=True)
    Yv = as_array(Y, "Y", ndim=2, allow_nan=True)
    if Yv.shape[0] < 1:
        raise KoopmpcError(f"Y needs at least one row (a step), got shape {Yv.shape}")
    R = as_array(Y_ref, "Y_ref", ndim=(1, 2))
    if R.ndim == 1:
        R = np.tile(R, (Yv.shape[0], 1))
    check_shape(R, Yv.shape, "Y_ref")
    if u_held is None and u_history is None:
        u_held = controller.input_map.lower
    controller.reset(yh, u_history, u_held=u_held)
    U = np.array([controller.step(y, r) for y, r in zip(Yv, R)])
    write_replay_input(path, yh, Yv, R, u_history=u_history, u_held=u_held, expected=U, tolerance=tolerance)
    return U


@dataclass(frozen=True, slots=True)
class ReplayOutput:
    """What ``kmpc_replay`` wrote.

    Attributes
    ----------
    u : numpy.ndarray of shape (T, m)
        The commands of the first pass.
    codes : numpy.ndarray of shape (T,)
        ``kmpc_step``'s return codes (``kmpc.h``: 0 solved, 1-2 fallbacks, < 0 errors).
    step_time_s : numpy.ndarray of shape (T,)
        Each step's time, seconds: its minimum over the passes.
    passes : int
        Passes over the steps, each from the same reset.
    identical : bool
        Every pass gave the first pass's commands and codes bit for bit.
    real_bytes : int
        8 (double build) or 4 (float build).
    clock_ghz : float
        The core clock estimated right after the passes (``kmpc_clock_ghz``).
    """

    u: np.ndarray
    codes: np.ndarray
    step_time_s: np.ndarray
    passes: int
    identical: bool
    real_bytes: int
    clock_ghz: float


def read_replay_output(path: str | Path) -> ReplayOutput:
    """Read the output file of ``kmpc_replay``."""
    data = Path(path).read_bytes()
    if data[:8] != _OUT_MAGIC or len(data) < 36:
        raise KoopmpcError(f"{str(path)!r} is not a kmpc_replay output (it starts with {data[:8]!r})")
    T, m, passes, real_bytes, identical = (int(v) for v in np.frombuffer(data, "<i4", 5, 8))
    expected = 36 + 8 * T * m + 4 * T + 8 * T
    if len(data) != expected:
        raise KoopmpcError(f"{str(path)!r} holds {len(data)} bytes; {T} steps of {m} commands take {expected}")
    clock = float(np.frombuffer(data, "<f8", 1, 28)[0])
    u = np.frombuffer(data, "<f8", T * m, 36).reshape(T, m).copy()
    codes = np.frombuffer(data, "<i4", T, 36 + 8 * T * m).astype(int)
    ns = np.frombuffer(data, "<f8", T, 36 + 8 * T * m + 4 * T)
    return ReplayOutput(u=u, codes=codes, step_time_s=ns * 1e-9, passes=passes, identical=bool(identical),
                        real_bytes=real_bytes, clock_ghz=clock)


def build_replay(out_dir: str | Path, *, cc: str | None = None, cflags: Sequence[str] = PROGRAM_CFLAGS,
                 float_build: bool = False, program: str | Path | None = None) -> Path:
    """Compile ``kmpc_replay`` from a folder written by :func:`koopmpc.export.export_c`.

    Parameters
    ----------
    out_dir : str or Path
        The exported library's folder.
    cc : str, optional
        The compiler, e.g. ``"aarch64-linux-gnu-gcc"`` to build for a Raspberry Pi 4 running a 64-bit
        system (add ``"-static"`` to ``cflags`` to run the program without the target's libraries);
        ``None``: :func:`koopmpc.export.find_compiler`.
    cflags : sequence of str
        Compiler flags (default: the exported Makefile's).
    float_build : bool
        Single precision (``-DKOOPMPC_FLOAT``).
    program : str or Path, optional
        Where to write the program (default ``out_dir/build/kmpc_replay``, ``_float`` for a float build).

    Returns
    -------
    Path
        The program.

    Raises
    ------
    CompilerNotFoundError
        When ``cc`` (or, without it, every default compiler) is not on the PATH.
    KoopmpcError
        When the folder is not an exported library or the compiler fails (its output is in the message).
    """
    out_dir = Path(out_dir)
    missing = [f for f in _LIBRARY_SOURCES if not (out_dir / f).is_file()]
    if missing:
        raise KoopmpcError(f"out_dir {str(out_dir)!r} is not an exported library: {', '.join(missing)} missing "
                           "(write it with koopmpc.export.export_c)")
    if cc is None:
        compiler = find_compiler()
    else:
        found = shutil.which(cc)
        if found is None:
            raise CompilerNotFoundError(f"cc {cc!r} is not on the PATH")
        compiler = found
    exe = Path(program) if program is not None else out_dir / "build" / f"kmpc_replay{'_float' if float_build else ''}"
    exe.parent.mkdir(parents=True, exist_ok=True)
    cmd = [compiler, *cflags, *(["-DKOOPMPC_FLOAT"] if float_build else []), f"-I{out_dir}",
           *(str(out_dir / f) for f in _LIBRARY_SOURCES), "-o", str(exe), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise KoopmpcError(f"the C compiler failed ({' '.join(cmd)}):\n{proc.stdout}{proc.stderr}")
    return exe


def run_replay(program: str | Path, input_path: str | Path, output_path: str | Path, *, passes: int = 20,
               runner: Sequence[str] = ()) -> tuple[ReplayOutput, str]:
    """Run ``kmpc_replay`` and read its output.

    Parameters
    ----------
    program : str or Path
        Built by :func:`build_replay` (or ``make`` in the exported folder).
    input_path, output_path : str or Path
        The input (:func:`write_replay_input`) and the output file to write.
    passes : int
        Passes over the steps, each from the same reset (a step's time is its minimum over them).
    runner : sequence of str
        A command to run the program with, e.g. ``("qemu-aarch64",)`` for a cross-built program.

    Returns
    -------
    (ReplayOutput, str)
        The output and the program's one-line summary (median, 90th percentile and worst step time).

    Raises
    ------
    KoopmpcError
        When the program exits with an error (its message is included), or when its commands differ
        from the input's expected ones by more than its tolerance (the output is written).
    """
    passes = positive_int(passes, "passes")
    cmd = [*runner, str(program), str(input_path), str(output_path), str(passes)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise KoopmpcError(f"kmpc_replay exited with status {proc.returncode} ({' '.join(cmd)}): "
                           f"{proc.stderr.strip() or proc.stdout.strip()}")
    return read_replay_output(output_path), proc.stdout.strip()
