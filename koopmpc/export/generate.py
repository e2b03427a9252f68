"""Generate the C99 library of one fitted controller: data file, header and build files.

The library (``templates/kmpc.c``, the QP solver ``koopmpc/control/csrc/kqp.c``, ``kbox.c``) is generic; all
that belongs to one controller is precomputed here and written to ``kmpc_data.h`` (sizes) and ``kmpc_data.c``
(``static const`` arrays):

* the lift: the delay window (``Delays`` / ``Identity``), then the reduced model's projection;
  the rest output and the model's steady-state output map for channels never seen;
* the filter: ``x+ = F x + G u`` split into exact copies (the delay shift and the constant
  disturbance, no arithmetic: runs of consecutive entries, one ``memcpy`` each) and dense rows
  (the ``p`` identified rows of a delay model), the measurement map ``H = [C, I]`` as additions
  for its unit columns (the disturbance; all of a delay model's ``C = [I 0]``) and dense on its
  other nonzero columns, the full gain ``K = P H' S^-1`` and ``S^-1 = (H P H' + R)^-1``, from which
  the exact gain of any pattern of lost markers follows with a Cholesky factorisation of the
  lost entries' block of ``S^-1`` (``kmpc.c``);
* the MPC: the unconstrained minimiser of the condensed QP, ``-H^-1 q``, as one matrix
  ``W = -H^-1 [q_z q_y q_u]`` and vector ``w0 = -H^-1 q_0`` (so the linear term and the first
  solve of the QP are one matrix-vector product), the solver's factor ``L^-T`` of ``H = L L'``,
  the rate rows, the bounds, and the steady-state input map ``u_ref = u_ref0 + K_u y_t`` of the
  reference-input fallback;
* the input maps (commands to model inputs and to plant signals).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg as sla

from koopmpc.control.kqp import csr_rows, inverse_cholesky
from koopmpc.errors import KoopmpcError
from koopmpc.estimation.augmented import steady_state_gain
from koopmpc.export._build import CSRC, TEMPLATES
from koopmpc.files import write_bytes_atomic, write_text_atomic

__all__ = ["controller_data", "write_library"]

_BIG = 1e30
SOURCES = ("kqp.h", "kqp.c", "kbox.h", "kbox.c", "kmpc.h", "kmpc.c", "Makefile", "CMakeLists.txt", "example_loop.c",
           "kmpc_bench.h", "kmpc_bench.c", "kmpc_replay.c")
#: Every file :func:`koopmpc.export.export_c` writes (``build/`` holds what :func:`load_c` compiles).
OUTPUT_FILES = (*SOURCES, "kmpc_data.h", "kmpc_data.c", "kmpc_meta.json")


def _runs(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Runs over which the paired index lists ``a`` and ``b`` both step by one: ``(start, length)``, the
    start an index into ``a`` and ``b``."""
    breaks = np.flatnonzero((np.diff(a) != 1) | (np.diff(b) != 1)) + 1
    start = np.concatenate([[0], breaks]).astype(int) if a.size else np.zeros(0, int)
    return start, np.diff(np.concatenate([start, [a.size]])).astype(int)


def _lift_structure(model: Any) -> dict[str, Any]:
    from koopmpc.observables import Delays, Identity, Projected

    obs = model.observables
    projection = None
    if isinstance(obs, Projected):
        projection = np.asarray(obs.projection, dtype=float)
        obs = obs.base
    if isinstance(obs, Identity):
        d, du = 0, 0
    elif isinstance(obs, Delays):
        d, du = obs.n_delays, obs.input_delays
    else:
        raise KoopmpcError(
            f"export_c supports models lifted by Delays or Identity (or their projection, a reduced model), "
            f"got observables {model.observables!r}"
        )
    return {"n_delays": d, "input_delays": du, "projection": projection}


#: Default of the exported solver: after a solve of more than this many iterations the next one
#: starts from its active set shifted by one stage (``bench_export.py``).
SHIFT_AFTER = 8


def _shift_after(mpc: Any) -> int:
    """The shifted-warm-start threshold: the Python backend's when it is ``kqp``, else the default."""
    backend = getattr(mpc, "backend", None)
    if getattr(backend, "name", None) == "kqp":
        assert backend is not None  # (it has a name)
        return int(backend.shift_after) if backend.stage_vars > 0 else 1 << 30
    return SHIFT_AFTER


def _qp_box(mpc: Any) -> tuple[int, int]:
    """Box-only QPs to the primal method first, and its pause (``KQPSolver``'s ``box``, ``box_pause``): the Python
    backend's when it is ``kqp``, else the defaults."""
    backend = getattr(mpc, "backend", None)
    if getattr(backend, "name", None) == "kqp":
        return int(getattr(backend, "box", True)), int(getattr(backend, "box_pause", 50))
    return 1, 50


def controller_data(controller: Any, *, preview: bool = False) -> dict[str, Any]:
    """Everything the C library needs from ``controller`` (sizes and arrays), checked.

    Parameters
    ----------
    controller : KoopmanController
        Or any object with ``model``, ``estimator`` (a steady-state :class:`LiftedKalmanFilter`),
        ``mpc`` (a condensed :class:`MPC` without soft output bounds) and ``input_map``.

    Returns
    -------
    dict
        ``"sizes"`` (name -> int) and ``"arrays"`` (name -> (C type, numpy array)).

    Raises
    ------
    KoopmpcError
        For a configuration the C library does not implement.
    """
    for attr in ("model", "estimator", "mpc", "input_map"):
        if not hasattr(controller, attr):
            raise KoopmpcError(f"controller must have a {attr!r} attribute (a KoopmanController), "
                               f"got {type(controller).__name__}")
    model, est, mpc, im = controller.model, controller.estimator, controller.mpc, controller.input_map
    if getattr(est, "mode", None) != "steady_state":
        raise KoopmpcError(f"export_c needs the steady-state filter (mode='steady_state'), got mode {est.mode!r}")
    kind = est.disturbance_model
    if kind not in (None, "output"):
        raise KoopmpcError(f"export_c supports disturbance None or 'output', got {kind!r}")
    qp = mpc.qp
    if qp.formulation != "condensed":
        raise KoopmpcError(f"export_c needs the condensed MPC, got formulation {qp.formulation!r}")
    N, m = mpc.horizon, mpc.n_inputs
    nv = N * m
    if qp.n_variables != nv or qp.z_matrix is not None or qp.d_rows.size:
        raise KoopmpcError("export_c does not implement soft output bounds (output_bounds=); export without them")
    if getattr(mpc, "_fixed_u_ref", None) is not None and mpc._K_u.any():  # pragma: no cover - defensive
        raise KoopmpcError("inconsistent fixed u_ref")

    lift = _lift_structure(model)
    play = float(getattr(controller, "valve_play", 0.0) or 0.0)
    deadband = float(getattr(controller, "play_deadband", 0.0) or 0.0)
    A, B, C = (np.asarray(model.A, float), np.asarray(model.B, float), np.asarray(model.C, float))
    n, mb, p = A.shape[0], B.shape[1], C.shape[0]
    F, G, H = np.asarray(est._F), np.asarray(est._G), np.asarray(est._H)
    est._steady_state_prior()
    K, PHt, S = np.asarray(est._gain_full), np.asarray(est._PHt), np.asarray(est._S)
    na = F.shape[0]
    Sinv = sla.cho_solve(sla.cho_factor(S, lower=True), np.eye(p))
    Sinv = 0.5 * (Sinv + Sinv.T)
    del PHt  # K = P H' S^-1 and S^-1 give every pattern's gain (kmpc.c, filter_correct)

    # prediction: rows that copy one entry (delay shift, constant disturbance), the rest dense
    nnz = (F != 0).sum(axis=1)
    copy = (nnz == 1) & (F.max(axis=1) == 1.0) & (F.min(axis=1) >= 0.0) & ~G.any(axis=1)
    copy_dst = np.flatnonzero(copy)
    copy_src = F[copy_dst].argmax(axis=1)
    dense = np.flatnonzero(~copy)
    # measurement: columns of H that add one state to one output (the disturbance's identity; a delay
    # model's C = [I 0]) exactly, as additions; the other nonzero columns dense
    h_unit = ((H != 0).sum(axis=0) == 1) & (H.max(axis=0) == 1.0) & (H.min(axis=0) == 0.0)
    h_unit_cols = np.flatnonzero(h_unit)
    h_unit_rows = H[:, h_unit_cols].argmax(axis=0) if h_unit_cols.size else np.zeros(0, int)
    h_cols = np.flatnonzero(H.any(axis=0) & ~h_unit)
    f_cols = np.flatnonzero(F[dense].any(axis=0))
    # the copies as runs of consecutive entries (the delay shift is a few blocks: one memmove each)
    run_start, run_len = _runs(copy_dst, copy_src)
    f_contiguous = bool(f_cols.size) and bool(np.all(np.diff(f_cols) == 1))
    h_contiguous = bool(h_cols.size) and bool(np.all(np.diff(h_cols) == 1))
    # the unit columns as runs of consecutive rows and columns (one vectorised addition each)
    h_run_start, h_run_len = _runs(h_unit_rows, h_unit_cols)

    # the model's steady-state output for a held input (channels never seen at reset)
    steady = steady_state_gain(A, B, C)
    rest = getattr(est, "rest_output", None)
    rest = np.full(p, np.nan) if rest is None else np.asarray(rest, float)

    # MPC: W = -H^-1 [q_z q_y q_u], w0 = -H^-1 q_0
    Hq = np.asarray(qp.H, float)
    J0 = inverse_cholesky(Hq)
    q_u = np.zeros((nv, m)) if qp.q_u is None else np.asarray(qp.q_u, float)
    stacked = np.hstack([np.asarray(qp.q_z, float), np.asarray(qp.q_y, float), q_u])
    cho = sla.cho_factor(Hq, lower=True)
    W = -sla.cho_solve(cho, stacked)
    w0 = -sla.cho_solve(cho, np.asarray(qp.q_0, float))
    r_ptr, r_idx, r_val = csr_rows(qp.A_ineq, nv)
    rl = np.clip(qp.l_0[nv:], -_BIG, _BIG)
    ru = np.clip(qp.u_0[nv:], -_BIG, _BIG)
    du = np.full(m, _BIG) if mpc.du_max is None else np.minimum(np.asarray(mpc.du_max, float), _BIG)
    Mu, cu = im.model_input_map(mb)

    sizes = {
        "N": n, "ND": na - n, "NA": na, "P": p, "M": m, "MB": mb, "NPLANT": im.n_plant_inputs, "HOR": N,
        "NV": nv, "NR": int(r_ptr.size - 1), "NQP": 1, "HISTORY": int(model.observables.history_length),
        "NDELAYS": lift["n_delays"], "INPUT_DELAYS": lift["input_delays"],
        "NBASE": (lift["n_delays"] + 1) * p + lift["input_delays"] * mb,
        "PROJECTED": int(lift["projection"] is not None), "NDENSE": int(dense.size),
        "NCOPY": int(copy_dst.size), "NCOPYRUNS": int(run_start.size), "NHCOLS": int(h_cols.size),
        "H_CONTIGUOUS": int(h_contiguous),
        "NHUNITRUNS": int(h_run_start.size),
        "NFCOLS": int(f_cols.size), "F_CONTIGUOUS": int(f_contiguous),
        "DIST": 1 if kind == "output" else 0, "SHIFT_AFTER": _shift_after(mpc), "QP_BOX": _qp_box(mpc)[0],
        "QP_BOX_PAUSE": _qp_box(mpc)[1],
        "PLAY": int(play > 0), "PREVIEW": int(bool(preview)),
    }  # fmt: skip
    real, integer = "kqp_real", "int"
    arrays: dict[str, tuple[str, np.ndarray]] = {
        "copy_dst": (integer, copy_dst[run_start]), "copy_src": (integer, copy_src[run_start]),
        "copy_len": (integer, run_len), "F_rows": (integer, dense),
        "F_cols": (integer, f_cols), "F_dense": (real, F[np.ix_(dense, f_cols)].T), "G_dense": (real, G[dense].T),
        "H_cols": (integer, h_cols), "H_dense": (real, H[:, h_cols].T),
        "H_run_row": (integer, h_unit_rows[h_run_start]), "H_run_col": (integer, h_unit_cols[h_run_start]),
        "H_run_len": (integer, h_run_len),
        "K": (real, K.T), "Sinv": (real, Sinv),
        "steady_gain": (real, steady), "rest_output": (real, np.nan_to_num(rest, nan=0.0)),
        "rest_known": (integer, np.isfinite(rest).astype(int)),
        "projection": (real, lift["projection"] if lift["projection"] is not None else np.zeros(1)),
        "qp0_J0": (real, np.asfortranarray(J0).ravel(order="F")), "qp0_W": (real, W.T), "qp0_w0": (real, w0),
        "rate_ptr": (integer, r_ptr), "rate_idx": (integer, r_idx if r_idx.size else np.zeros(1, int)),
        "rate_val": (real, r_val if r_val.size else np.zeros(1)),
        "rate_lo": (real, rl if rl.size else np.zeros(1)), "rate_hi": (real, ru if ru.size else np.zeros(1)),
        "lower": (real, np.asarray(im.lower, float)), "upper": (real, np.asarray(im.upper, float)),
        "du_max": (real, du), "u_ref0": (real, np.asarray(mpc._u_ref0, float)),
        "K_u": (real, np.asarray(mpc._K_u, float)),
        "model_matrix": (real, Mu), "model_offset": (real, cu),
        "plant_matrix": (real, im.plant_matrix), "plant_offset": (real, im.plant_offset),
    }  # fmt: skip
    for name, (_, arr) in arrays.items():
        if not np.all(np.isfinite(arr)):
            raise KoopmpcError(f"the controller's {name} holds non-finite values; it cannot be exported")
    if preview:
        arrays["qp0_WY"] = (real, (-sla.cho_solve(cho, np.asarray(qp.q_Y, float))).T)
    reals = {"PLAY_WIDTH": play, "PLAY_DEADBAND": deadband}
    return {"sizes": sizes, "arrays": arrays, "reals": reals}


def _c_array(ctype: str, name: str, arr: np.ndarray) -> str:
    flat = np.asarray(arr).ravel()
    if flat.size == 0:
        flat = np.zeros(1, dtype=flat.dtype)
    items = [str(int(v)) for v in flat] if ctype == "int" else [repr(float(v)) for v in flat]
    lines = [", ".join(items[i : i + 6]) for i in range(0, len(items), 6)]
    return f"const {ctype} kmpc_{name}[{flat.size}] = {{\n    " + ",\n    ".join(lines) + "\n};\n"


def write_library(controller: Any, out_dir: str | Path, *, preview: bool = False) -> tuple[Path, str]:
    """Write the C library of ``controller`` to ``out_dir`` (created); returns the folder and a description.

    See :func:`koopmpc.export.export_c`.
    """
    data = controller_data(controller, preview=preview)
    s = data["sizes"]
    description = f"n = {s['N']}, p = {s['P']}, horizon {s['HOR']}, {s['M']} commands"
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sizes, arrays = data["sizes"], data["arrays"]
    header = [
        "/* Generated by koopmpc.export.export_c: sizes of one exported controller. */",
        f"/* {description} */" if description else "",
        "#ifndef KMPC_DATA_H", "#define KMPC_DATA_H", "", '#include <stddef.h>', '#include "kqp.h"', "",
    ]  # fmt: skip
    header += [f"#define KMPC_{k} {v}" for k, v in sizes.items()]
    header += [f"#define KMPC_{k} ({float(v)!r})" for k, v in data["reals"].items()]
    header.append("")
    for name, (ctype, arr) in arrays.items():
        header.append(f"extern const {ctype} kmpc_{name}[{max(1, np.asarray(arr).size)}];")
    header += [
        "extern const kqp_real *const kmpc_qp_J0[KMPC_NQP];",
        "extern const kqp_real *const kmpc_qp_W[KMPC_NQP];",
        "extern const kqp_real *const kmpc_qp_w0[KMPC_NQP];",
        "", "#endif", "",
    ]  # fmt: skip
    write_text_atomic(out / "kmpc_data.h", "\n".join(header))
    body = ["/* Generated by koopmpc.export.export_c: the matrices of one exported controller. */",
            '#include "kmpc_data.h"', ""]
    total = []
    for name, (ctype, arr) in arrays.items():
        body.append(_c_array(ctype, name, arr))
        total.append(f"sizeof(kmpc_{name})")
    body += [
        "const kqp_real *const kmpc_qp_J0[KMPC_NQP] = {kmpc_qp0_J0};",
        "const kqp_real *const kmpc_qp_W[KMPC_NQP] = {kmpc_qp0_W};",
        "const kqp_real *const kmpc_qp_w0[KMPC_NQP] = {kmpc_qp0_w0};",
        "",
        "size_t kmpc_data_bytes(void)",
        "{",
        "    return " + "\n        + ".join(total) + ";",
        "}",
        "",
    ]
    write_text_atomic(out / "kmpc_data.c", "\n".join(body))
    for name in SOURCES:
        write_bytes_atomic(out / name, ((CSRC if name.startswith(("kqp", "kbox")) else TEMPLATES) / name).read_bytes())
    return out, description
