"""Fit a Koopman model to your own robot's recordings in a CSV file.

The CSV needs a header row; name the output columns (e.g. marker coordinates in mm), the input
columns (e.g. valve duty cycles) and either the sample period or a time column::

    python examples/fit_from_csv.py recording.csv --outputs m0x m0y m0z --inputs u0 u1 u2 --dt 0.0333

Without a file (or with ``--quick``) the script writes a small demonstration CSV from a known
linear system first, so it runs anywhere.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from koopmpc import Dataset, Delays, fit_hdmd


def demo_csv(path: Path, samples: int, seed: int = 0) -> tuple[list[str], list[str]]:
    """Write a CSV of a lightly damped 2-output, 1-input system observed with noise."""
    rng = np.random.default_rng(seed)
    A = np.array([[0.99, 0.1, 0, 0], [-0.1, 0.99, 0, 0], [0, 0, 0.95, 0.2], [0, 0, -0.2, 0.95]])
    B = np.array([[0.0], [0.1], [0.0], [0.05]])
    u = np.repeat(rng.uniform(0.3, 0.85, size=(samples // 30 + 1, 1)), 30, axis=0)[:samples]
    x = np.zeros((samples, 4))
    for t in range(samples - 1):
        x[t + 1] = A @ x[t] + B @ u[t]
    y = x[:, [0, 2]] * 100 + rng.normal(scale=0.05, size=(samples, 2))
    Dataset(y, u, 1 / 30, output_names=["y0", "y1"], input_names=["u0"]).to_csv(path)
    return ["y0", "y1"], ["u0"]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("csv", nargs="?", type=Path, help="recording (default: a generated demo)")
    parser.add_argument("--outputs", nargs="+", help="output column names")
    parser.add_argument("--inputs", nargs="+", help="input column names")
    parser.add_argument("--dt", type=float, default=None, help="sample period in seconds")
    parser.add_argument("--time-column", default=None)
    parser.add_argument("--delays", type=int, default=10)
    parser.add_argument("--out", type=Path, default=Path("model.npz"))
    parser.add_argument("--quick", action="store_true", help="small generated demo")
    args = parser.parse_args(argv)

    if args.csv is None or args.quick:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        args.csv = Path(args.out).with_name("demo_recording.csv")
        args.outputs, args.inputs = demo_csv(args.csv, 1500 if args.quick else 9000)
        args.time_column = "t_s"
    data = Dataset.from_csv(args.csv, output_columns=args.outputs, input_columns=args.inputs,
                            dt=args.dt, time_column=args.time_column)
    print(data)
    train, test = data.split(0.5)
    model = fit_hdmd(train, Delays(args.delays))
    err = model.one_step_errors(test)
    print(f"{model}\none-step error on the held-out half: paper's e_RMS {err.rms:.3f}, "
          f"ratio of sums {err.aggregate:.3f}, RMSE {err.rmse:.3f} (output units)")
    print(f"saved {model.save(args.out)}")


if __name__ == "__main__":
    main()
