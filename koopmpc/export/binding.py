"""Build an exported controller library with the system compiler and drive it from Python (ctypes)."""

from __future__ import annotations

import ctypes
import hashlib
import json
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from koopmpc._validation import as_array, check_shape
from koopmpc.control.controller import ControllerStatus
from koopmpc.control.input_map import InputMap
from koopmpc.errors import KoopmpcError
from koopmpc.export._build import DEFAULT_CFLAGS, build_shared

__all__ = ["CController", "CControllerStatus"]

CODES = {0: "solved", 1: "shifted_plan", 2: "reference_input", -1: "not reset", -2: "bad argument",
         -3: "filter state not finite"}
QP_STATUS = {0: "not run", 1: "solved", -1: "primal infeasible", -4: "iteration limit reached", -8: "non-finite data"}


class _Status(ctypes.Structure):
    _fields_ = [("code", ctypes.c_int), ("qp_status", ctypes.c_int), ("iterations", ctypes.c_int),
                ("n_seen", ctypes.c_int), ("n_fallbacks", ctypes.c_long)]


@dataclass(frozen=True, slots=True)
class CControllerStatus(ControllerStatus):
    """What the C library's last step did: :class:`koopmpc.control.ControllerStatus` and the C codes.

    Attributes
    ----------
    solver : str
    success : bool
        The QP was solved (else ``fallback`` says what was used).
    fallback : {None, "shifted_plan", "reference_input"}
    iterations : int
        Active-set changes of the solve.
    step_time_s, estimator_time_s, mpc_time_s : float
        Wall time of the C call seen from Python (the filter and the MPC are one call: its time is
        in ``mpc_time_s``).
    estimate : numpy.ndarray of shape (n,)
    disturbance : numpy.ndarray of shape (p,) or None
    n_lost : int
    code : int
        The C return code (``kmpc.h``).
    qp_status : str
    """

    code: int
    qp_status: str


def read_sizes(out_dir: Path) -> dict[str, int]:
    """The ``KMPC_*`` sizes of an exported library (from ``kmpc_data.h``)."""
    text = (Path(out_dir) / "kmpc_data.h").read_text()
    return {k: int(v) for k, v in re.findall(r"#define KMPC_(\w+) (-?\d+)", text)}


class CController:
    """An exported controller, compiled and bound (see :func:`koopmpc.export.load_c`).

    Parameters
    ----------
    out_dir : str or Path
        A folder written by :func:`koopmpc.export.export_c`.
    float_build : bool
        Compile with ``-DKOOPMPC_FLOAT`` (single precision).
    cflags : tuple of str
        Compiler flags.

    Attributes
    ----------
    input_map : InputMap
    horizon : int
    dt : float
    n_lift : int
    status : CControllerStatus or None
    data_bytes, workspace_bytes : int
        The library's constant data and its one workspace struct (its whole static memory).
    """

    def __init__(self, out_dir: str | Path, *, float_build: bool = False, cflags: tuple[str, ...] = DEFAULT_CFLAGS):
        self.out_dir = Path(out_dir)
        meta_path = self.out_dir / "kmpc_meta.json"
        if not meta_path.is_file():
            raise KoopmpcError(f"out_dir {str(self.out_dir)!r} holds no exported controller (kmpc_meta.json missing)")
        meta = json.loads(meta_path.read_text())
        self.sizes = read_sizes(self.out_dir)
        self.float_build = bool(float_build)
        self._real = ctypes.c_float if float_build else ctypes.c_double
        self._dtype = np.float32 if float_build else np.float64
        src = [self.out_dir / f for f in ("kmpc.c", "kqp.c", "kbox.c", "kmpc_data.c", "kmpc_bench.c")]
        # one file per source version: a process cannot load two libraries from one path (dlopen caches it)
        parts = [*src, *(self.out_dir / f for f in ("kmpc.h", "kqp.h", "kbox.h", "kmpc_data.h", "kmpc_bench.h"))]
        digest = hashlib.sha256(b"".join(p.read_bytes() for p in parts) + " ".join(cflags).encode()).hexdigest()[:12]
        lib_path = self.out_dir / "build" / f"libkmpc{'_float' if float_build else ''}-{digest}"
        self._lib = ctypes.CDLL(str(build_shared(src, lib_path, defines=("KOOPMPC_FLOAT",) if float_build else (),
                                                 cflags=cflags)))
        lib, ptr = self._lib, ctypes.c_void_p
        lib.kmpc_workspace_bytes.restype = lib.kmpc_data_bytes.restype = ctypes.c_size_t
        lib.kmpc_init.argtypes = [ptr]
        lib.kmpc_reset.argtypes = [ptr, ptr, ctypes.c_int, ptr, ctypes.c_int, ptr]
        lib.kmpc_step.argtypes = [ptr, ptr, ptr, ptr]
        lib.kmpc_step_preview.argtypes = [ptr, ptr, ptr, ptr]
        lib.kmpc_set_max_iter.argtypes = [ptr, ctypes.c_int]
        lib.kmpc_set_max_iter.restype = None
        lib.kmpc_get_status.argtypes = [ptr]
        lib.kmpc_get_status.restype = ptr
        lib.kmpc_state.argtypes = [ptr]
        lib.kmpc_state.restype = ptr
        lib.kmpc_replay.argtypes = [ptr, ptr, ptr, ctypes.c_int, ptr, ptr, ptr]
        lib.kmpc_clock_ghz.argtypes = [ctypes.c_long]
        lib.kmpc_clock_ghz.restype = ctypes.c_double
        self.workspace_bytes = int(lib.kmpc_workspace_bytes())
        self.data_bytes = int(lib.kmpc_data_bytes())
        self._ws = np.zeros(self.workspace_bytes // 8 + 8)  # 8-byte aligned
        self._c = self._ws.ctypes.data
        lib.kmpc_init(self._c)
        s = self.sizes
        self.n_lift, self.horizon, self._p, self._m = s["N"], s["HOR"], s["P"], s["M"]
        self.input_map = InputMap(meta["lower"], meta["upper"], plant_matrix=meta["plant_matrix"],
                                  plant_offset=meta["plant_offset"])
        self.dt = float(meta["dt"])
        self.status: CControllerStatus | None = None
        self._u = np.zeros(self._m, dtype=self._dtype)
        self._state = np.ctypeslib.as_array((self._real * s["NA"]).from_address(lib.kmpc_state(self._c)))
        self._started = False
        self._k = 0

    def _vec(self, value: Any, shape: tuple[int, ...], name: str, allow_nan: bool = False) -> np.ndarray:
        arr = as_array(value, name, ndim=len(shape), allow_nan=allow_nan)
        check_shape(arr, shape, name)
        return np.ascontiguousarray(arr, dtype=self._dtype)

    def _raw_status(self) -> _Status:
        return _Status.from_address(self._lib.kmpc_get_status(self._c))

    def reset(self, y_history: Any, u_history: Any = None, *, u_held: Any = None) -> None:
        """As :meth:`koopmpc.control.KoopmanController.reset`."""
        y = as_array(y_history, "y_history", ndim=(1, 2), allow_nan=True)
        y = np.ascontiguousarray(y[None, :] if y.ndim == 1 else y, dtype=self._dtype)
        check_shape(y, (None, self._p), "y_history")
        u_ptr, k = None, 0
        if u_history is not None:
            u = as_array(u_history, "u_history", ndim=(1, 2))
            u = np.ascontiguousarray(u[None, :] if u.ndim == 1 else u, dtype=self._dtype)
            check_shape(u, (None, self._m), "u_history")
            self._u_hist, u_ptr, k = u, u.ctypes.data, u.shape[0]
        held_ptr = None
        if u_held is not None:
            self._held = self._vec(u_held, (self._m,), "u_held")
            held_ptr = self._held.ctypes.data
        code = self._lib.kmpc_reset(self._c, y.ctypes.data, y.shape[0], u_ptr, k, held_ptr)
        if code != 0:
            raise KoopmpcError(f"kmpc_reset returned {code} ({CODES.get(code, '?')}): u_held must lie within the "
                               f"bounds [{self.input_map.lower}, {self.input_map.upper}] and u_history be finite")
        self._started = True
        self._k = 0
        self.status = None

    def set_max_iter(self, max_iter: int) -> None:
        """QP iteration budget per step (0: every solve fails, the fallback is used)."""
        self._lib.kmpc_set_max_iter(self._c, int(max_iter))

    def _target(self, y_ref: Any) -> tuple[np.ndarray, bool]:
        """``(target, preview)``: a constant ``(p,)`` target, or ``(N, p)`` rows along the horizon."""
        N, p = self.horizon, self._p
        if callable(y_ref):
            t = (self._k + np.arange(1, N + 1)) * self.dt
            arr = np.array([as_array(y_ref(float(tj)), f"y_ref({tj:g})", ndim=1) for tj in t])
        else:
            arr = np.asarray(y_ref, dtype=float)
        if arr.ndim == 2:
            if arr.shape[1] != p or arr.shape[0] == 0:
                raise KoopmpcError(f"y_ref must have shape ({p},), (k, {p}) or be callable, got {arr.shape}")
            arr = arr[:N] if arr.shape[0] >= N else np.vstack([arr, np.tile(arr[-1:], (N - arr.shape[0], 1))])
            if np.all(arr == arr[:1]):
                arr = arr[0]  # a trajectory that stays put: the constant target (the same q)
            elif not self.sizes.get("PREVIEW", 0):
                raise KoopmpcError("this library was exported without reference preview: export it with "
                                   "export_c(..., preview=True), or pass one target row per step "
                                   "(koopmpc.loop.run_controller(..., preview=False))")
            else:
                return np.ascontiguousarray(as_array(arr, "y_ref"), dtype=self._dtype), True
        return self._vec(arr, (p,), "y_ref"), False

    def step(self, y: Any, y_ref: Any) -> np.ndarray:
        """As :meth:`koopmpc.control.KoopmanController.step`: ``y_ref`` constant ``(p,)``, or with a
        library exported with ``preview=True`` a trajectory ``(k, p)`` or a callable of time."""
        if not self._started:
            raise KoopmpcError("the controller has no history yet: call reset(y_history, u_history) first")
        yy = self._vec(y, (self._p,), "y", allow_nan=True)
        self._k += 1
        ref, preview = self._target(y_ref)
        u = np.empty(self._m, dtype=self._dtype)
        fn = self._lib.kmpc_step_preview if preview else self._lib.kmpc_step
        t0 = time.perf_counter()
        code = fn(self._c, yy.ctypes.data, ref.ctypes.data, u.ctypes.data)
        elapsed = time.perf_counter() - t0
        raw = self._raw_status()
        if code < 0:
            raise KoopmpcError(f"kmpc_step returned {code} ({CODES.get(code, '?')})")
        n, nd = self.sizes["N"], self.sizes["ND"]
        self.status = CControllerStatus(
            solver="kqp (C)", success=code == 0, fallback=None if code == 0 else CODES[code],
            iterations=int(raw.iterations), step_time_s=elapsed, estimator_time_s=0.0, mpc_time_s=elapsed,
            estimate=self._state[:n].astype(float), disturbance=self._state[n:].astype(float) if nd else None,
            n_lost=int(self._p - raw.n_seen), code=int(code),
            qp_status=QP_STATUS.get(raw.qp_status, str(raw.qp_status)),
        )  # fmt: skip
        return u.astype(float)

    def replay(self, Y: Any, Y_ref: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Run the steps of ``Y (T, p)`` (NaN = lost) with targets ``Y_ref (T, p)`` inside C, timing each.

        Returns
        -------
        U : numpy.ndarray of shape (T, m)
        step_time_s : numpy.ndarray of shape (T,)
            Each ``kmpc_step`` call timed in C (``CLOCK_MONOTONIC``), seconds.
        codes : numpy.ndarray of shape (T,)
        """
        Y = np.ascontiguousarray(Y, dtype=self._dtype)
        R = np.ascontiguousarray(Y_ref, dtype=self._dtype)
        T = Y.shape[0]
        U = np.empty((T, self._m), dtype=self._dtype)
        ns = np.empty(T)
        codes = np.empty(T, dtype=np.intc)
        self._lib.kmpc_replay(self._c, Y.ctypes.data, R.ctypes.data, T, U.ctypes.data, ns.ctypes.data,
                              codes.ctypes.data)
        return U.astype(float), ns * 1e-9, codes

    def clock_ghz(self, n: int = 10_000_000) -> float:
        """The core clock now, GHz: ``n`` dependent 64-bit integer multiplies timed in C (3 cycles each on
        current x86-64 and Arm cores; about 10 ms at the default ``n``), for reading step times taken on a
        machine whose clock moves."""
        if int(n) < 1:
            raise KoopmpcError(f"n must be a positive number of multiplies, got {n!r}")
        return float(self._lib.kmpc_clock_ghz(int(n)))

    @property
    def static_memory_bytes(self) -> int:
        """Constant data plus the workspace struct: all the memory the controller uses."""
        return self.data_bytes + self.workspace_bytes

    def __repr__(self) -> str:
        return (f"CController(n_lift={self.n_lift}, horizon={self.horizon}, "
                f"{'float' if self.float_build else 'double'}, {self.static_memory_bytes} bytes)")
