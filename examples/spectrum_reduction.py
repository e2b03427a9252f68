"""Koopman spectrum, mode power and reduced models of the simulated arm (paper, Fig. eig).

    python examples/spectrum_reduction.py            # 10 minutes of arm data
    python examples/spectrum_reduction.py --quick    # 2 minutes, for a first look
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import numpy as np

from koopmpc import Delays, NumericalWarning, fit_hdmd
from koopmpc.datasets import paper_dataset
from koopmpc.plotting.spectral import plot_eigenvalues
from koopmpc.spectral import reduce, spectrum


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--modes", type=int, nargs="+", default=[35, 16, 7])
    parser.add_argument("--out", type=Path, default=Path("spectrum_out"))
    args = parser.parse_args(argv)

    data = paper_dataset(duration_s=120.0 if args.quick else 600.0, marker_noise_mm=0.1, seed=0, progress=False)
    train, verify = data.split(0.5, per_episode=True)
    delays = 4 if args.quick else 10
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        model = fit_hdmd(train, Delays(delays))
        spec = spectrum(model, train)
    print(f"{model}: spectral radius {model.spectral_radius:.5f}, cond(V) {spec.condition_number:.3g}")
    top = np.argsort(spec.power)[::-1][:5]
    for i in top:
        print(f"  mode {i}: lambda = {spec.eigenvalues[i]:.4f}, {spec.frequencies_hz[i]:.2f} Hz, "
              f"damping {spec.damping_ratios[i]:.3f}, power {spec.power[i]:.3g}")
    args.out.mkdir(parents=True, exist_ok=True)
    print("figure:", plot_eigenvalues(spec, args.out / "eigenvalues.png", kept=top))
    print(f"one-step error (paper's e_RMS / ratio of sums) of the full model: "
          f"{model.one_step_errors(verify).rms:.3f} / {model.one_step_errors(verify).aggregate:.3f}")
    for n in args.modes:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            red = reduce(model, n, train, spectrum=spec)
        e = red.one_step_errors(verify)
        print(f"  {red.n_lift:3d} modes: {e.rms:.3f} / {e.aggregate:.3f}")


if __name__ == "__main__":
    main()
