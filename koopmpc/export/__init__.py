"""Export a fitted closed-loop controller as a self-contained C99 library (``docs/embedded.md``).

:func:`export_c` writes the library of one :class:`~koopmpc.control.KoopmanController`: the
lift, the steady-state lifted Kalman filter (disturbance estimate, lost markers), the condensed
MPC's QP solved by a dual active-set method, the first-move projection, the fallback and the
valve map; no allocation, no file I/O, ``double`` or ``float``. :func:`load_c` builds it with
the system C compiler and returns an object with the controller's ``reset`` / ``step``, so the
C controller runs in :func:`koopmpc.loop.run_controller` like the Python one.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from koopmpc.export._build import DEFAULT_CFLAGS, NATIVE_CFLAGS, CompilerNotFoundError, find_compiler
from koopmpc.export.binding import CController
from koopmpc.export.generate import write_library
from koopmpc.files import write_text_atomic

__all__ = ["DEFAULT_CFLAGS", "NATIVE_CFLAGS", "CompilerNotFoundError", "export_c", "find_compiler", "load_c"]


def export_c(controller: Any, out_dir: str | Path, *, preview: bool = False) -> Path:
    """Write the C library of ``controller`` to ``out_dir``.

    Parameters
    ----------
    controller : KoopmanController
        Steady-state filter (offset-free or not), condensed MPC with box bounds and optional
        rate limits; a model lifted by ``Delays``/``Identity`` or a reduced model of one.
    out_dir : str or Path
        Created if missing; existing library files are overwritten.
    preview : bool
        Also export reference preview (``step`` with a target trajectory along the horizon,
        ``kmpc_step_preview``): one more ``(N m, N p)`` matrix, 0.97 MB in double at the arm's
        ``N = 30``, ``p = 45``.

    Returns
    -------
    Path
        ``out_dir``, holding ``kmpc.h`` (the API), ``kmpc.c``, ``kqp.h``/``kqp.c`` and
        ``kbox.h``/``kbox.c`` (the QP solver), the generated ``kmpc_data.h``/``kmpc_data.c``,
        ``Makefile``, ``CMakeLists.txt``, ``example_loop.c`` and ``kmpc_meta.json`` (sizes and the
        input map, for :func:`load_c`).

    Raises
    ------
    KoopmpcError
        For a configuration the library does not implement (time-varying filter, soft output
        bounds, the sparse formulation, other observables).
    """
    out, desc = write_library(controller, out_dir, preview=preview)
    model, im = controller.model, controller.input_map
    meta = {
        "format": "koopmpc.export", "version": 1, "description": desc,
        "dt": float(getattr(controller, "dt", getattr(model, "dt", 1.0))),
        "lower": im.lower.tolist(), "upper": im.upper.tolist(),
        "plant_matrix": im.plant_matrix.tolist(), "plant_offset": im.plant_offset.tolist(),
    }  # fmt: skip
    write_text_atomic(out / "kmpc_meta.json", json.dumps(meta, indent=1))
    return out


def load_c(out_dir: str | Path, *, float_build: bool = False, cflags: tuple[str, ...] | None = None) -> Any:
    """Build the library in ``out_dir`` with the system C compiler and bind it (ctypes).

    Parameters
    ----------
    out_dir : str or Path
        Written by :func:`export_c`.
    float_build : bool
        Single precision (``-DKOOPMPC_FLOAT``).
    cflags : tuple of str, optional
        Compiler flags; default :data:`DEFAULT_CFLAGS` (portable, the Makefile's ``-O3``).
        :data:`NATIVE_CFLAGS` adds ``-march=native`` (measured in ``docs/benchmarks.md``).

    Returns
    -------
    CController
        ``.reset(y_history, u_history=None, *, u_held=None)``, ``.step(y, y_ref) -> u``,
        ``.input_map``, ``.horizon``, ``.status``, ``.replay(Y, Y_ref)`` (steps timed in C),
        ``.static_memory_bytes``.

    Raises
    ------
    CompilerNotFoundError
        When no C compiler is found (``$CC``, ``cc``, ``gcc``, ``clang``).
    """
    find_compiler()
    return CController(out_dir, float_build=float_build, cflags=DEFAULT_CFLAGS if cflags is None else tuple(cflags))
