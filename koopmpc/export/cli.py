"""``koopmpc export MODEL --data DATA --out DIR``: the C library of a saved model's controller."""

from __future__ import annotations

import argparse
import warnings

import numpy as np

from koopmpc.control import InputMap, KoopmanController
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError
from koopmpc.export import export_c, load_c
from koopmpc.export.generate import OUTPUT_FILES
from koopmpc.export.replay import build_replay, record_replay, run_replay
from koopmpc.model import KoopmanModel

__all__ = ["run_export_command"]

#: The recorded steps the command writes for ``kmpc_replay`` (docs/embedded.md, "Check the build there").
CHECK_FILE = "replay_check.bin"


def _rest_output(data) -> np.ndarray:
    """The first finite sample of every channel in the first episode (the recordings start at rest)."""
    y = np.asarray(data.episodes[0].y, dtype=float)
    finite = np.isfinite(y)
    first = np.argmax(finite, axis=0)
    rest = y[first, np.arange(y.shape[1])]
    rest[~finite.any(axis=0)] = np.nan
    return rest


def _check_steps(data, history: int, steps: int = 300) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(y_history, Y, Y_ref)`` from the first episode: its first ``history`` samples, the next ``steps``
    (fewer in a short recording) as measurements, and targets that switch every 50 steps between
    the recording's start pose and the pose farthest from it (both reached by the arm: reachable)."""
    y = np.asarray(data.episodes[0].y, dtype=float)
    if y.shape[0] < history + 2:
        raise KoopmpcError(f"data's first episode has {y.shape[0]} samples; the check needs more than {history + 1}")
    n = min(steps, y.shape[0] - history)
    with warnings.catch_warnings():  # (all-NaN slices: channels lost throughout, filled below)
        warnings.simplefilter("ignore", RuntimeWarning)
        start = np.nanmedian(y[: max(history, 10)], axis=0)
        start = np.where(np.isfinite(start), start, np.nanmedian(y, axis=0))
        start = np.where(np.isfinite(start), start, 0.0)
        dist = np.nanmean((y - start) ** 2, axis=1)
        far_k = int(np.nanargmax(dist)) if np.isfinite(dist).any() else 0
        far = np.nanmedian(y[max(0, far_k - 15) : far_k + 16], axis=0)
    far = np.where(np.isfinite(far), far, start)
    Y_ref = np.array([start if (k // 50) % 2 == 0 else far for k in range(n)])
    return y[:history], y[history : history + n], Y_ref


def run_export_command(args: argparse.Namespace) -> int:
    """Build the arm's :class:`~koopmpc.control.KoopmanController` for the model, export it and (unless
    ``--no-build``) compile it once with the system compiler; writes recorded steps with the Python
    controller's commands for ``kmpc_replay`` (and, unless ``--no-build``, runs that check here);
    prints sizes and where it went."""
    args.outputs.check_all((*OUTPUT_FILES, CHECK_FILE))
    model = KoopmanModel.load(args.model)
    if not args.data.exists():
        raise KoopmpcError(f"data file {str(args.data)!r} does not exist")
    data = Dataset.load(args.data)
    im = InputMap.valves()  # the arm's: 3 inlet commands in [0.3, 0.85], exhausts 1 - u
    if model.n_inputs not in (im.n_variables, im.n_plant_inputs):
        raise KoopmpcError(f"model has {model.n_inputs} inputs; the arm's valve map needs 3 (inlets) or 6 (all valves)")
    ctrl = KoopmanController(model, data, input_map=im, horizon=args.horizon, du_max=args.du_max,
                             rest_output=_rest_output(data))
    out = export_c(ctrl, args.out)
    print(f"wrote the C library of {model!r} (horizon {args.horizon}) to {out}")
    history = model.observables.history_length if model.observables is not None else 1  # (export_c refused others)
    y_history, Y, Y_ref = _check_steps(data, int(history))
    record_replay(ctrl, out / CHECK_FILE, y_history, Y, Y_ref)
    print(f"wrote {CHECK_FILE}: {len(Y)} steps of the data with the Python controller's commands; on the robot: "
          f"make && ./kmpc_replay {CHECK_FILE} replay_out.bin (it compares its commands with them)")
    if not args.no_build:
        lib = load_c(out)
        print(f"compiled and loaded: {lib.data_bytes} bytes of constant data + {lib.workspace_bytes} bytes of "
              f"workspace; build it for the robot with `make` or CMake in {out} (docs/embedded.md)")
        _, summary = run_replay(build_replay(out), out / CHECK_FILE, out / "build" / "replay_out.bin", passes=3)
        print("here: " + summary.replace("\n", "\nhere: "))
    return 0
