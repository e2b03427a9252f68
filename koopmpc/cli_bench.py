"""``koopmpc bench``: run the benchmark suite of a source checkout.

The suite (``benchmarks/``) lives at the top of the repository and is not installed with the
package, so the command looks for it: in ``--repo`` if given, else in the current directory
and its parents, else next to the imported ``koopmpc`` package (an editable install). If none
has ``benchmarks/harness.py`` it says so and how to get it, with exit status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from koopmpc.errors import KoopmpcError

HARNESS = Path("benchmarks") / "harness.py"


def find_suite(repo: str | Path | None = None) -> Path:
    """The repository folder that holds ``benchmarks/harness.py``.

    Parameters
    ----------
    repo : path, optional
        Look only here. Default: the current directory and its parents, then the folder
        above the imported ``koopmpc`` package.

    Raises
    ------
    KoopmpcError
        If no candidate holds the suite.
    """
    if repo is not None:
        candidates = [Path(repo).resolve()]
    else:
        cwd = Path.cwd().resolve()
        candidates = [cwd, *cwd.parents, Path(__file__).resolve().parent.parent]
    for folder in candidates:
        if (folder / HARNESS).is_file():
            return folder
    where = str(candidates[0]) if repo is not None else f"{candidates[0]} (and its parents) or {candidates[-1]}"
    raise KoopmpcError(
        f"the benchmark suite ({HARNESS}) was not found in {where}; it ships with the koopmpc "
        "source repository, not with the installed package: run `koopmpc bench` inside a checkout "
        "or pass --repo PATH_TO_CHECKOUT"
    )


def add_bench_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``koopmpc bench`` to ``parser``."""
    parser.add_argument("--quick", action="store_true", help="small sizes and few repeats (about a minute)")
    parser.add_argument("--only", nargs="+", metavar="NAME", default=None,
                        help="run only these benchmarks, e.g. fit mpc (bench_fit.py, bench_mpc.py)")
    parser.add_argument("--out", type=Path, default=Path("results") / "benchmarks",
                        help="results folder (default: results/benchmarks)")
    parser.add_argument("--repo", type=Path, default=None,
                        help="source checkout holding benchmarks/ (default: search from the current directory)")
    parser.add_argument("--blas-threads", type=int, default=None, metavar="N",
                        help="run every benchmark with N BLAS threads (1 on a shared or busy machine)")
    parser.add_argument("--list", action="store_true", help="list the available benchmarks and exit")
    parser.add_argument("--force", action="store_true",
                        help="overwrite results.json and results.md that exist in --out from an earlier run")


def add_bench_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Create the ``bench`` sub-command on an ``argparse`` subparsers object."""
    parser = subparsers.add_parser("bench", help="run the benchmark suite (solvers, fit, plant, filter)")
    add_bench_arguments(parser)
    parser.set_defaults(func=run_bench)
    return parser


def run_bench(args: argparse.Namespace) -> int:
    """Run the suite for ``koopmpc bench`` arguments; returns the exit status.

    Raises
    ------
    KoopmpcError
        If the suite is not found, or ``--out`` holds results of an earlier run and ``--force``
        is not given (the CLI prints it and exits with status 2).
    """
    root = find_suite(getattr(args, "repo", None))
    outputs = getattr(args, "outputs", None)  # the checked --out of `koopmpc bench` (koopmpc.cli)
    if outputs is not None:
        outputs.check_all(["results.json", "results.md"])
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    from benchmarks import harness

    if Path(harness.__file__).resolve().parent.parent != root:
        raise KoopmpcError(
            f"another module named 'benchmarks' ({harness.__file__}) shadows the suite in {root}"
        )
    argv = ["--quick"] if args.quick else []
    if args.only:
        argv += ["--only", *args.only]
    if getattr(args, "blas_threads", None) is not None:
        argv += ["--blas-threads", str(args.blas_threads)]
    argv += ["--out", str(args.out)]
    return harness.run_from_args(args, command=" ".join(["koopmpc bench", *argv]))


__all__ = ["add_bench_arguments", "add_bench_parser", "find_suite", "run_bench"]
