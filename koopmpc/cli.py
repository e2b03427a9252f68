"""The ``koopmpc`` command: simulate, fit, analyze, control, reproduce, bench.

User mistakes (a missing file, a bad option value) end with one clear line on stderr and exit
status 2, not a traceback. Every command takes ``--seed`` and ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from koopmpc.errors import KoopmpcError


def _add_common(p: argparse.ArgumentParser, *, out_default: str = "results") -> None:
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.add_argument("--out", type=Path, default=Path(out_default), help=f"output folder (default: {out_default})")


def _observables_from_args(args: argparse.Namespace):
    from koopmpc.observables import Delays, Identity, Monomials, Polynomial

    kind = args.observables
    if kind == "delays":
        return Delays(args.delays, input_delays=args.input_delays)
    if kind == "monomials":
        return Monomials(args.order)
    if kind == "polynomial":
        return Polynomial(args.order)
    return Identity()


def _load_data(path: Path):
    from koopmpc.data import Dataset

    if not path.exists():
        raise KoopmpcError(f"data file {str(path)!r} does not exist")
    if path.suffix == ".npz":
        return Dataset.load(path)
    raise KoopmpcError(f"data file {str(path)!r}: expected an .npz written by `koopmpc simulate` or Dataset.save")


def cmd_simulate(args: argparse.Namespace) -> int:
    from koopmpc.datasets import paper_dataset

    data = paper_dataset(
        duration_s=args.duration, marker_noise_mm=args.noise_mm, seed=args.seed, progress=True
    )
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"arm_data.{args.format}"
    if args.format == "csv":
        data.to_csv(path)
    else:
        data.save(path)
    print(f"wrote {path}: {data}")
    return 0


def cmd_fit(args: argparse.Namespace) -> int:
    from koopmpc.fit import fit_hdmd

    data = _load_data(args.data)
    train, test = data.split(args.train_fraction, per_episode=data.n_episodes > 1)
    model = fit_hdmd(train, _observables_from_args(args), ridge=args.ridge, progress=True)
    err = model.one_step_errors(test)
    args.out.mkdir(parents=True, exist_ok=True)
    path = model.save(args.out / "model.npz")
    print(f"wrote {path}: {model}")
    print(json.dumps({"one_step_error_verification": err.as_dict()}, indent=2))
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from koopmpc.model import KoopmanModel
    from koopmpc.plotting.spectral import plot_eigenvalues
    from koopmpc.spectral import reduce, spectrum

    model = KoopmanModel.load(args.model)
    data = _load_data(args.data)
    spec = spectrum(model, data)
    args.out.mkdir(parents=True, exist_ok=True)
    order = spec.power.argsort()[::-1]
    png = plot_eigenvalues(spec, args.out / "eigenvalues.png", kept=order[: args.modes])
    summary = {"n_lift": model.n_lift, "spectral_radius": model.spectral_radius, "one_step_error": {}}
    summary["one_step_error"]["full"] = model.one_step_errors(data).as_dict()
    for n_modes in args.reduce:
        red = reduce(model, n_modes, data)
        summary["one_step_error"][str(n_modes)] = red.one_step_errors(data).as_dict()
    (args.out / "analysis.json").write_text(json.dumps(summary, indent=2))
    print(f"wrote {png} and {args.out / 'analysis.json'}")
    return 0


def cmd_control(args: argparse.Namespace) -> int:
    from koopmpc.experiments.cli_control import run_control_command

    return run_control_command(args)


def cmd_reproduce(args: argparse.Namespace) -> int:
    from koopmpc.reproduce import ReproduceConfig, run_reproduction

    config = ReproduceConfig.quick(seed=args.seed) if args.quick else ReproduceConfig.full(seed=args.seed)
    if args.noise_mm is not None:
        config.marker_noise_mm = args.noise_mm
    if args.workers is not None:
        config.workers = args.workers
    summary = run_reproduction(config, args.out, executor=args.executor, scheduler=args.scheduler)
    print(f"wrote {args.out / 'report.md'} and {args.out / 'summary.json'} in {summary['runtime_s']:.0f} s")
    if args.export_docs is not None:
        from koopmpc.reproduce import export_report

        command = "koopmpc reproduce" + (" --quick" if args.quick else "") + f" --seed {args.seed} --out {args.out}"
        command += f" --export-docs {args.export_docs}"
        print(f"wrote {export_report(args.out, args.export_docs, command=command)}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from koopmpc.cli_bench import run_bench

    return run_bench(args)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``koopmpc`` command."""
    parser = argparse.ArgumentParser(
        prog="koopmpc",
        description="Koopman (HDMD) modelling and MPC of soft robots; reproduces Haggerty et al. on a simulated arm.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("simulate", help="generate training/verification data from the simulated arm")
    p.add_argument("--duration", type=float, default=1800.0, help="seconds of data, both regimes (default 1800)")
    p.add_argument("--noise-mm", type=float, default=0.1, help="marker noise std in mm (default 0.1)")
    p.add_argument("--format", choices=["npz", "csv"], default="npz")
    _add_common(p)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("fit", help="fit an HDMD model to a dataset (NPZ) and save it")
    p.add_argument("data", type=Path, help="dataset file (.npz)")
    p.add_argument("--observables", choices=["delays", "monomials", "polynomial", "identity"], default="delays")
    p.add_argument("--delays", type=int, default=10, help="number of output delays (default 10, the paper's)")
    p.add_argument("--input-delays", type=int, default=0)
    p.add_argument("--order", type=int, default=2, help="monomial/polynomial order")
    p.add_argument("--ridge", type=float, default=0.0)
    p.add_argument("--train-fraction", type=float, default=0.5)
    _add_common(p)
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser("analyze", help="spectrum, mode power, reduced-model errors and figures for a model")
    p.add_argument("model", type=Path, help="model file (.npz) from `koopmpc fit`")
    p.add_argument("data", type=Path, help="dataset (.npz) to evaluate mode power and errors on")
    p.add_argument("--modes", type=int, default=35, help="modes to highlight (default 35)")
    p.add_argument("--reduce", type=int, nargs="*", default=[35, 16, 7], help="reduced sizes to evaluate")
    _add_common(p)
    p.set_defaults(func=cmd_analyze)

    p = sub.add_parser("control", help="drive the simulated arm to a pose: open-loop LQR or closed-loop MPC")
    p.add_argument("model", type=Path, help="model file (.npz)")
    p.add_argument("--controller", choices=["lqr", "mpc"], default="mpc")
    p.add_argument("--target-u", type=float, nargs=3, default=[0.7, 0.45, 0.35],
                   help="target pose given as the steady state of these inlet duty cycles")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--modes", type=int, default=None, help="reduce the model to this many modes first (needs --data)")
    p.add_argument("--data", type=Path, default=None,
                   help="training data (.npz): mode power for --modes, noise levels for the Kalman filter")
    _add_common(p)
    p.set_defaults(func=cmd_control)

    p = sub.add_parser("reproduce", help="reproduce the whole paper and its closed-loop extension")
    p.add_argument("--quick", action="store_true", help="small run for CI and a first look (well under a minute)")
    p.add_argument("--noise-mm", type=float, default=None, help="marker noise std in mm (default 0.1)")
    p.add_argument("--workers", type=int, default=None, help="processes for the sweeps (default: all cores)")
    p.add_argument("--executor", choices=["process", "sequential", "dask"], default="process")
    p.add_argument("--export-docs", type=Path, default=None, metavar="DOCS_DIR",
                   help="also copy the report and figures into DOCS_DIR/reproduction.md (the docs page)")
    p.add_argument("--scheduler", default=None,
                   help="Dask scheduler address, e.g. tcp://host:8786 (without one, --executor dask "
                   "starts a local cluster)")
    _add_common(p)
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("bench", help="run the benchmark suite (solvers, fit, plant, filter)")
    try:
        from koopmpc.cli_bench import add_bench_arguments

        add_bench_arguments(p)
    except ImportError:  # pragma: no cover - benchmark CLI module missing
        pass
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``koopmpc`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (KoopmpcError, FileNotFoundError, PermissionError) as exc:
        print(f"koopmpc {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # pragma: no cover
        print("koopmpc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
