"""The ``koopmpc`` command: simulate, fit, analyze, control, reproduce, export, bench.

User mistakes (a missing or damaged file, a bad option value, an unusable ``--out``, a size that
does not fit in memory) end with one clear line on stderr and exit status 2, not a traceback; a
crash that is a bug in koopmpc shows its traceback and says so (exit status 1). Every command
takes ``--seed``, ``--out`` and ``--force``: ``--out`` is created and checked before any work, and
a file that existed before the run is not overwritten without ``--force`` (an input never is).
See ``docs/files.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from koopmpc.cli_bench import add_bench_arguments, run_bench
from koopmpc.data import Dataset
from koopmpc.datasets import paper_dataset
from koopmpc.errors import KoopmpcError
from koopmpc.export.cli import run_export_command
from koopmpc.files import OutputFolder, write_json_atomic
from koopmpc.fit import fit_hdmd
from koopmpc.model import KoopmanModel
from koopmpc.observables import Delays, Identity, Monomials, Polynomial
from koopmpc.spectral import reduce, spectrum


class _Parser(argparse.ArgumentParser):
    """Option errors as one line on stderr with exit status 2, like every other user mistake."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def int_at_least(minimum: int):
    """argparse type: an integer >= ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {value}")
        return value

    return parse


def float_in(low: float, high: float = math.inf, *, open_low: bool = False, open_high: bool = False):
    """argparse type: a finite number in the interval from ``low`` to ``high``."""
    interval = f"{'(' if open_low else '['}{low:g}, {high:g}{')' if open_high or high == math.inf else ']'}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be a number in {interval}, got {text!r}") from None
        ok = math.isfinite(value) and (value > low if open_low else value >= low)
        ok = ok and (value < high if open_high else value <= high)
        if not ok:
            raise argparse.ArgumentTypeError(f"must be a finite number in {interval}, got {text}")
        return value

    return parse


def _add_common(p: argparse.ArgumentParser, *, out_default: str = "results") -> None:
    p.add_argument("--seed", type=int_at_least(0), default=0, help="random seed >= 0 (default: 0)")
    p.add_argument("--out", type=Path, default=Path(out_default), help=f"output folder (default: {out_default})")
    p.add_argument("--force", action="store_true", help="overwrite files in --out that existed before this run")


def _observables_from_args(args: argparse.Namespace):

    kind = args.observables
    if kind == "delays":
        return Delays(args.delays, input_delays=args.input_delays)
    if kind == "monomials":
        return Monomials(args.order)
    if kind == "polynomial":
        return Polynomial(args.order)
    return Identity()


def _load_data(path: Path):

    if not path.exists():
        raise KoopmpcError(f"data file {str(path)!r} does not exist")
    if path.suffix == ".npz":
        return Dataset.load(path)
    raise KoopmpcError(f"data file {str(path)!r}: expected an .npz written by `koopmpc simulate` or Dataset.save")


def cmd_simulate(args: argparse.Namespace) -> int:

    path = args.outputs.claim(f"arm_data.{args.format}")
    data = paper_dataset(
        duration_s=args.duration, marker_noise_mm=args.noise_mm, seed=args.seed, progress=True
    )
    if args.format == "csv":
        data.to_csv(path)
    else:
        data.save(path)
    print(f"wrote {path}: {data}")
    return 0


def cmd_fit(args: argparse.Namespace) -> int:

    if args.select:
        from koopmpc.experiments.selection_study import run_select_command

        return run_select_command(args, _load_data(args.data))
    path = args.outputs.claim("model.npz")
    data = _load_data(args.data)
    train, test = data.split(args.train_fraction, per_episode=data.n_episodes > 1)
    model = fit_hdmd(train, _observables_from_args(args), ridge=args.ridge, progress=True)
    err = model.one_step_errors(test)
    path = model.save(path)
    print(f"wrote {path}: {model}")
    print(json.dumps({"one_step_error_verification": err.as_dict()}, indent=2))
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from koopmpc.plotting.spectral import plot_eigenvalues

    args.outputs.check_all(["eigenvalues.png", "analysis.json"])
    model = KoopmanModel.load(args.model)
    data = _load_data(args.data)
    spec = spectrum(model, data)
    order = spec.power.argsort()[::-1]
    png = plot_eigenvalues(spec, args.outputs.claim("eigenvalues.png"), kept=order[: args.modes])
    summary: dict[str, Any] = {"n_lift": model.n_lift, "spectral_radius": model.spectral_radius, "one_step_error": {}}
    summary["one_step_error"]["full"] = model.one_step_errors(data).as_dict()
    for n_modes in args.reduce:
        red = reduce(model, n_modes, data)
        summary["one_step_error"][str(n_modes)] = red.one_step_errors(data).as_dict()
    write_json_atomic(args.outputs.claim("analysis.json"), summary)
    print(f"wrote {png} and {args.out / 'analysis.json'}")
    return 0


def cmd_control(args: argparse.Namespace) -> int:
    from koopmpc.experiments.cli_control import run_control_command

    args.outputs.check_all([f"control_{args.controller}.png", f"control_{args.controller}.json"])
    return run_control_command(args)


def cmd_reproduce(args: argparse.Namespace) -> int:
    from koopmpc.reproduce import ReproduceConfig, export_report, run_reproduction  # needs the sim extra

    args.outputs.require_empty()  # a run writes dozens of figures and tables: a new folder per run
    args.outputs.check_all(["report.md", "summary.json"])
    config = ReproduceConfig.quick(seed=args.seed) if args.quick else ReproduceConfig.full(seed=args.seed)
    if args.noise_mm is not None:
        config.marker_noise_mm = args.noise_mm
    if args.workers is not None:
        config.workers = args.workers
    summary = run_reproduction(config, args.out, executor=args.executor, scheduler=args.scheduler)
    print(f"wrote {args.out / 'report.md'} and {args.out / 'summary.json'} in {summary['runtime_s']:.0f} s")
    if args.export_docs is not None:
        command = "koopmpc reproduce" + (" --quick" if args.quick else "") + f" --seed {args.seed} --out {args.out}"
        command += (" --force" if args.force else "") + f" --export-docs {args.export_docs}"
        print(f"wrote {export_report(args.out, args.export_docs, command=command)}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    return run_export_command(args)


def cmd_bench(args: argparse.Namespace) -> int:
    return run_bench(args)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``koopmpc`` command."""
    parser = _Parser(
        prog="koopmpc",
        description="Koopman (HDMD) modelling and MPC of soft robots; reproduces Haggerty et al. on a simulated arm.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("simulate", help="generate training/verification data from the simulated arm")
    p.add_argument("--duration", type=float_in(0, open_low=True), default=1800.0,
                   help="seconds of data, both regimes (default 1800)")
    p.add_argument("--noise-mm", type=float_in(0), default=0.1, help="marker noise std in mm (default 0.1)")
    p.add_argument("--format", choices=["npz", "csv"], default="npz")
    _add_common(p)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("fit", help="fit an HDMD model to a dataset (NPZ) and save it")
    p.add_argument("data", type=Path, help="dataset file (.npz)")
    p.add_argument("--observables", choices=["delays", "monomials", "polynomial", "identity"], default="delays")
    p.add_argument("--delays", type=int_at_least(0), default=10,
                   help="number of output delays (default 10, the paper's)")
    p.add_argument("--input-delays", type=int_at_least(0), default=0)
    p.add_argument("--order", type=int_at_least(1), default=2, help="monomial/polynomial order")
    p.add_argument("--ridge", type=float_in(0), default=0.0)
    p.add_argument("--train-fraction", type=float_in(0, 1, open_low=True, open_high=True), default=0.5)
    p.add_argument("--select", action="store_true",
                   help="choose observables and regularisation by multi-step prediction on held-out episodes "
                   "(koopmpc.selection.select, default search space; --observables/--delays/--ridge are ignored)")
    p.add_argument("--horizon", type=int_at_least(1), default=30,
                   help="with --select: prediction horizon of the score in samples (default 30)")
    p.add_argument("--folds", type=int_at_least(2), default=5, help="with --select: cross-validation folds (default 5)")
    p.add_argument("--executor", choices=["process", "sequential", "dask"], default="process",
                   help="with --select: where the candidates run (default process)")
    _add_common(p)
    p.set_defaults(func=cmd_fit, inputs=("data",))

    p = sub.add_parser("analyze", help="spectrum, mode power, reduced-model errors and figures for a model")
    p.add_argument("model", type=Path, help="model file (.npz) from `koopmpc fit`")
    p.add_argument("data", type=Path, help="dataset (.npz) to evaluate mode power and errors on")
    p.add_argument("--modes", type=int_at_least(1), default=35, help="modes to highlight (default 35)")
    p.add_argument("--reduce", type=int_at_least(1), nargs="*", default=[35, 16, 7], help="reduced sizes to evaluate")
    _add_common(p)
    p.set_defaults(func=cmd_analyze, inputs=("model", "data"))

    p = sub.add_parser("control", help="drive the simulated arm to a pose: open-loop LQR or closed-loop MPC")
    p.add_argument("model", type=Path, help="model file (.npz)")
    p.add_argument("--controller", choices=["lqr", "mpc"], default="mpc")
    p.add_argument("--target-u", type=float, nargs=3, default=[0.7, 0.45, 0.35],
                   help="target pose given as the steady state of these inlet duty cycles")
    p.add_argument("--seconds", type=float_in(0, open_low=True), default=20.0)
    p.add_argument("--modes", type=int_at_least(1), default=None,
                   help="reduce the model to this many modes first (needs --data)")
    p.add_argument("--data", type=Path, default=None,
                   help="training data (.npz): mode power for --modes, noise levels for the Kalman filter")
    _add_common(p)
    p.set_defaults(func=cmd_control, inputs=("model", "data"))

    p = sub.add_parser("reproduce", help="reproduce the whole paper and its closed-loop extension")
    p.add_argument("--quick", action="store_true", help="small run for CI and a first look (well under a minute)")
    p.add_argument("--noise-mm", type=float_in(0), default=None, help="marker noise std in mm (default 0.1)")
    p.add_argument("--workers", type=int_at_least(1), default=None,
                   help="processes for the sweeps (default: all cores)")
    p.add_argument("--executor", choices=["process", "sequential", "dask"], default="process")
    p.add_argument("--export-docs", type=Path, default=None, metavar="DOCS_DIR",
                   help="also copy the report and figures into DOCS_DIR/reproduction.md (the docs page)")
    p.add_argument("--scheduler", default=None,
                   help="Dask scheduler address, e.g. tcp://host:8786 (without one, --executor dask "
                   "starts a local cluster)")
    _add_common(p)
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("export", help="export a model's closed-loop controller as a C99 library (docs/embedded.md)")
    p.add_argument("model", type=Path, help="model file (.npz) from `koopmpc fit`")
    p.add_argument("--data", type=Path, required=True,
                   help="a recording (.npz) the model was not fitted on: the filter's noise levels")
    p.add_argument("--horizon", type=int_at_least(1), default=30, help="MPC horizon in samples (default 30)")
    p.add_argument("--du-max", type=float_in(0, open_low=True), default=None, help="rate limit per sample (duty)")
    p.add_argument("--no-build", action="store_true", help="only write the sources (do not compile and check them)")
    _add_common(p, out_default="controller_c")
    p.set_defaults(func=cmd_export, inputs=("model", "data"))

    p = sub.add_parser("bench", help="run the benchmark suite (solvers, fit, plant, filter)")
    add_bench_arguments(p)
    p.set_defaults(func=cmd_bench)
    return parser


def _prepare_outputs(args: argparse.Namespace) -> None:
    """``args.outputs``: the checked ``--out`` folder (see :class:`koopmpc.files.OutputFolder`)."""
    if getattr(args, "out", None) is None or getattr(args, "list", False):
        return
    inputs: list[Any] = [getattr(args, name, None) for name in getattr(args, "inputs", ())]
    args.outputs = OutputFolder(args.out, force=getattr(args, "force", False), inputs=inputs).prepare()


def _one_line(exc: BaseException) -> str:
    """The message of a user-facing failure on one line."""
    if isinstance(exc, OSError) and not isinstance(exc, KoopmpcError) and exc.strerror:
        text = exc.strerror + (f": {str(exc.filename)!r}" if exc.filename else "")
    elif isinstance(exc, MemoryError) and not isinstance(exc, KoopmpcError):
        text = f"not enough memory ({exc or 'allocation failed'}); ask for smaller sizes"
    else:
        text = str(exc) or type(exc).__name__
    return " ".join(text.split())


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``koopmpc`` console script; returns the exit status.

    0 on success, 2 for user mistakes (one line on stderr), 1 for a bug in koopmpc (traceback
    and a line saying so), 130 when interrupted.
    """
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, or an option error already printed on one line
        return exc.code if isinstance(exc.code, int) else 2
    try:
        _prepare_outputs(args)
        return int(args.func(args) or 0)
    except (KoopmpcError, OSError, MemoryError) as exc:
        if getattr(args, "outputs", None) is not None:
            args.outputs.discard_if_empty()
        print(f"koopmpc {args.command}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # pragma: no cover
        print("koopmpc: interrupted", file=sys.stderr)
        return 130
    except Exception:
        traceback.print_exc()
        print(f"koopmpc {args.command}: internal error: this is a bug in koopmpc, please report it with "
              "the traceback above and the command line", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
