"""``koopmpc export MODEL --data DATA --out DIR``: the C library of a saved model's controller."""

from __future__ import annotations

import argparse

import numpy as np

from koopmpc.control import InputMap, KoopmanController
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError
from koopmpc.export import export_c, load_c
from koopmpc.export.generate import OUTPUT_FILES
from koopmpc.model import KoopmanModel

__all__ = ["run_export_command"]


def _rest_output(data) -> np.ndarray:
    """The first finite sample of every channel in the first episode (the recordings start at rest)."""
    y = np.asarray(data.episodes[0].y, dtype=float)
    finite = np.isfinite(y)
    first = np.argmax(finite, axis=0)
    rest = y[first, np.arange(y.shape[1])]
    rest[~finite.any(axis=0)] = np.nan
    return rest


def run_export_command(args: argparse.Namespace) -> int:
    """Build the arm's :class:`~koopmpc.control.KoopmanController` for the model, export it and (unless
    ``--no-build``) compile it once with the system compiler; prints sizes and where it went."""
    args.outputs.check_all(OUTPUT_FILES)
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
    if not args.no_build:
        lib = load_c(out)
        print(f"compiled and loaded: {lib.data_bytes} bytes of constant data + {lib.workspace_bytes} bytes of "
              f"workspace; build it for the robot with `make` or CMake in {out} (docs/embedded.md)")
    return 0
