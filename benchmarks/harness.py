"""Discover the ``bench_*.py`` modules, run them, and write JSON, Markdown tables and plots.

A benchmark module ``benchmarks/bench_<name>.py`` exposes ``run(quick: bool = False) ->
list[dict]`` (one dict per measured case, with ``"benchmark"``, ``"case"`` and metrics) and,
optionally, ``plot(records, out_dir) -> list[Path]`` for its own figures. The first line of
its docstring describes it in the tables. A module that raises is reported (with its
traceback) and the others still run; the exit status is then 1.

Results folder layout::

    results.json      every record + command, date, machine, per-module wall time
    results.md        one table per benchmark
    figures/*.png     plots
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import importlib
import importlib.util
import json
import math
import os
import platform
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

BENCH_DIR = Path(__file__).resolve().parent
PREFIX = "bench_"
SCHEMA_VERSION = 1
DEFAULT_OUT = Path("results") / "benchmarks"
#: metrics the generic plot looks for, in order of preference (first found is plotted)
TIME_METRICS = ("median_us", "median_ms", "median_s", "time_s", "wall_s")
#: packages whose versions go into the machine record (read from metadata, never imported)
PACKAGES = (
    "numpy", "scipy", "cvxpy", "osqp", "clarabel", "daqp", "filterpy", "mujoco", "pykoop",
    "dask", "distributed", "threadpoolctl", "matplotlib",
)


# ---------------------------------------------------------------------- discovery
def discover(directory: str | Path = BENCH_DIR) -> list[str]:
    """Names ``<name>`` of the modules ``bench_<name>.py`` in ``directory``, sorted."""
    directory = Path(directory)
    return sorted(p.stem[len(PREFIX) :] for p in directory.glob(f"{PREFIX}*.py") if p.is_file())


def load_benchmark(name: str, directory: str | Path = BENCH_DIR) -> ModuleType:
    """Import ``bench_<name>`` (as ``benchmarks.bench_<name>`` from the suite's own folder)."""
    directory = Path(directory).resolve()
    if directory == BENCH_DIR:
        module = importlib.import_module(f"benchmarks.{PREFIX}{name}")
    else:
        path = directory / f"{PREFIX}{name}.py"
        spec = importlib.util.spec_from_file_location(f"_koopmpc_bench_{name}", path)
        if spec is None or spec.loader is None:
            raise ImportError(f"cannot load {path}")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    if not callable(getattr(module, "run", None)):
        raise TypeError(f"{PREFIX}{name}.py has no function run(quick: bool = False) -> list[dict]")
    return module


# ---------------------------------------------------------------------- machine
def machine_info() -> dict[str, Any]:
    """CPU model, cores, memory, OS, Python, package versions, BLAS (threadpoolctl), date, load."""
    from importlib import metadata

    info: dict[str, Any] = {
        "date_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "cpu_model": _cpu_model(),
        "logical_cores": os.cpu_count(),
        "physical_cores": _physical_cores(),
        "usable_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "memory_gib": _memory_gib(),
        "os": platform.platform(),
        "python": f"{platform.python_implementation()} {platform.python_version()}",
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    }
    versions: dict[str, str | None] = {}
    for pkg in PACKAGES:
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            versions[pkg] = None
    try:
        import koopmpc

        versions["koopmpc"] = koopmpc.__version__
    except ImportError:  # pragma: no cover - the suite needs koopmpc anyway
        versions["koopmpc"] = None
    info["packages"] = versions
    info["blas"] = _blas_info()
    info["git_commit"] = _git(["rev-parse", "--short", "HEAD"])
    status = _git(["status", "--porcelain", "--untracked-files=no"])
    info["git_dirty"] = None if status is None else bool(status)
    return info


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _physical_cores() -> int | None:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None
    cores, phys = set(), None
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "physical id":
            phys = value.strip()
        elif key == "core id":
            cores.add((phys, value.strip()))
    return len(cores) or None


def _memory_gib() -> float | None:
    try:
        return round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not POSIX
        return None


def _blas_info() -> list[dict[str, Any]]:
    try:
        from threadpoolctl import threadpool_info
    except ImportError:  # pragma: no cover - threadpoolctl is in the bench environment
        return []
    import numpy  # noqa: F401  - load the BLAS that NumPy uses before asking
    import scipy.linalg  # noqa: F401

    keys = ("user_api", "internal_api", "version", "num_threads", "threading_layer", "architecture")
    return [{k: lib.get(k) for k in keys} | {"file": Path(lib.get("filepath", "")).name} for lib in threadpool_info()]


def _git(args: list[str]) -> str | None:
    try:
        out = subprocess.run(
            ["git", *args], cwd=BENCH_DIR.parent, capture_output=True, text=True, timeout=10, check=True
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


# ---------------------------------------------------------------------- running
def _jsonable(value: Any) -> Any:
    """Plain JSON types: NumPy scalars/arrays to Python, NaN/inf to None, paths to str."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        return _jsonable(value.tolist())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (str, int, bool)) or value is None:
        return value
    return str(value)


def _clean_records(name: str, records: Any) -> list[dict[str, Any]]:
    if not isinstance(records, list) or not all(isinstance(r, dict) for r in records):
        raise TypeError(f"{PREFIX}{name}.run() must return a list of dicts, got {type(records).__name__}")
    out = []
    for i, rec in enumerate(records):
        rec = _jsonable(rec)
        rec.setdefault("benchmark", name)
        rec.setdefault("case", f"case {i}")
        out.append(rec)
    return out


@contextlib.contextmanager
def _blas_limit(threads: int | None) -> Iterator[None]:
    if threads is None:
        yield
        return
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=threads, user_api="blas"):
        yield


def run_suite(
    names: Sequence[str] | None = None,
    *,
    quick: bool = False,
    directory: str | Path = BENCH_DIR,
    command: str | None = None,
    blas_threads: int | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run benchmark modules and return the results document (see ``results.json``).

    Parameters
    ----------
    names : sequence of str, optional
        Benchmarks to run (``fit`` for ``bench_fit.py``); default: all discovered.
    quick : bool
        Pass ``quick=True`` to every ``run`` (small sizes, few repeats).
    directory : path
        Folder holding the ``bench_*.py`` modules.
    command : str, optional
        The command line to record (default: this process's ``sys.argv``).
    blas_threads : int, optional
        Run every module with this many BLAS threads (threadpoolctl). On a shared or busy
        machine ``1`` keeps timings meaningful: multi-threaded OpenBLAS slows down by 10-100x
        when its threads compete with other processes for the cores. Default: leave BLAS alone.
    log : callable, optional
        Receives one progress line per module (default: print to stderr).

    Returns
    -------
    dict
        ``{"schema", "command", "quick", "started_utc", "finished_utc", "machine",
        "benchmarks": {name: {"description", "seconds", "load_average_1min", "error",
        "records"}}}``.

    Raises
    ------
    ValueError
        If a requested name is not among the discovered modules.
    """
    if log is None:
        def log(line: str) -> None:
            print(line, file=sys.stderr, flush=True)
    available = discover(directory)
    selected = list(available) if not names else list(dict.fromkeys(names))
    unknown = [n for n in selected if n not in available]
    if unknown:
        raise ValueError(f"unknown benchmark(s) {unknown}; available in {directory}: {available}")
    doc: dict[str, Any] = {
        "schema": SCHEMA_VERSION,
        "command": command if command is not None else " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "quick": bool(quick),
        "blas_threads": blas_threads,
        "started_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "machine": machine_info(),
        "benchmarks": {},
    }
    for name in selected:
        entry: dict[str, Any] = {
            "description": "",
            "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
            "error": None,
            "records": [],
        }
        log(f"[benchmarks] {name}{' (quick)' if quick else ''} ...")
        t0 = time.perf_counter()
        try:
            module = load_benchmark(name, directory)
            entry["description"] = (module.__doc__ or "").strip().split("\n\n")[0].replace("\n", " ")
            with _blas_limit(blas_threads):
                records = module.run(quick=quick)
            entry["records"] = _clean_records(name, records)
        except Exception:  # one failing benchmark must not hide the others
            entry["error"] = traceback.format_exc(limit=8)
        entry["seconds"] = round(time.perf_counter() - t0, 3)
        status = "FAILED" if entry["error"] else f"{len(entry['records'])} cases"
        log(f"[benchmarks] {name}: {status} in {entry['seconds']:.1f} s")
        doc["benchmarks"][name] = entry
    doc["finished_utc"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    return doc


# ---------------------------------------------------------------------- writing
def format_value(value: Any) -> str:
    """A table cell: 4 significant digits for floats, yes/no for booleans, blank for None."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, dict)):
        value = json.dumps(value)
    return str(value).replace("|", "\\|").replace("\n", " ")


#: a record joins the table above it when they share this fraction of their keys (Jaccard)
SAME_TABLE_OVERLAP = 0.7


def record_groups(records: Sequence[dict[str, Any]]) -> list[list[dict[str, Any]]]:
    """Consecutive records with (nearly) the same keys, so that no table is mostly blank cells."""
    groups: list[list[dict[str, Any]]] = []
    union: set[str] = set()
    for rec in records:
        keys = set(rec)
        if groups and len(keys & union) / len(keys | union) >= SAME_TABLE_OVERLAP:
            groups[-1].append(rec)
            union |= keys
        else:
            groups.append([rec])
            union = keys
    return groups


def records_table(records: Sequence[dict[str, Any]]) -> str:
    """Markdown table: ``case`` first, then every other key in first-seen order."""
    keys: list[str] = ["case"]
    for rec in records:
        for k in rec:
            if k not in keys and k != "benchmark":
                keys.append(k)
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for rec in records:
        lines.append("| " + " | ".join(format_value(rec.get(k)) for k in keys) + " |")
    return "\n".join(lines)


def machine_markdown(machine: dict[str, Any]) -> str:
    """The machine record as a short bullet list."""
    blas = "; ".join(
        f"{b.get('internal_api')} {b.get('version')} ({b.get('num_threads')} threads, {b.get('architecture')})"
        for b in machine.get("blas", [])
        if b.get("user_api") == "blas"
    )
    pk = machine.get("packages", {})
    versions = ", ".join(f"{k} {v}" for k, v in pk.items() if v)
    return "\n".join([
        f"- CPU: {machine.get('cpu_model')}, {machine.get('physical_cores')} physical / "
        f"{machine.get('logical_cores')} logical cores ({machine.get('usable_cores')} usable), "
        f"{machine.get('memory_gib')} GiB",
        f"- OS: {machine.get('os')}; {machine.get('python')}",
        f"- BLAS: {blas or 'unknown'}",
        f"- packages: {versions}",
        f"- date (UTC): {machine.get('date_utc')}; load average (1 min) at start: "
        f"{format_value(machine.get('load_average_1min'))}; git commit: {machine.get('git_commit') or 'none'}"
        f"{' (uncommitted changes)' if machine.get('git_dirty') else ''}",
    ])


def results_markdown(
    doc: dict[str, Any], *, figure_dir: str = "figures", heading_level: int = 1, full_errors: bool = True
) -> str:
    """The whole results document as Markdown (tables and figure links).

    ``full_errors=False`` shows only the last line of a failed benchmark's traceback.
    """
    h = "#" * heading_level
    parts = [
        f"{h} Benchmark results{' (quick mode)' if doc.get('quick') else ''}",
        "",
        f"Command: `{doc.get('command')}`"
        + (f" (every benchmark ran with {doc['blas_threads']} BLAS thread(s))" if doc.get("blas_threads") else ""),
        "",
        machine_markdown(doc.get("machine", {})),
        "",
    ]
    for name, entry in doc.get("benchmarks", {}).items():
        parts += [f"{h}# {name}", ""]
        if entry.get("description"):
            parts += [entry["description"], ""]
        parts.append(
            f"{len(entry.get('records', []))} cases in {format_value(entry.get('seconds'))} s "
            f"(load average at start {format_value(entry.get('load_average_1min'))})."
        )
        parts.append("")
        if entry.get("error"):
            error = entry["error"].rstrip() if full_errors else entry["error"].rstrip().splitlines()[-1]
            parts += ["**Failed:**", "", "```", error, "```", ""]
        for group in record_groups(entry.get("records", [])):
            parts += [records_table(group), ""]
        for fig in entry.get("figures", []):
            parts += [f"![{name}: {Path(fig).stem}]({figure_dir}/{Path(fig).name})", ""]
        if entry.get("plot_error"):
            parts += [f"(plotting failed: {entry['plot_error'].strip().splitlines()[-1]})", ""]
    return "\n".join(parts).rstrip() + "\n"


def _generic_plot(name: str, records: list[dict[str, Any]], out_dir: Path) -> list[Path]:
    """Bar chart of the first time metric found (and of ``ratio``) per case."""
    metric = next((m for m in TIME_METRICS if any(isinstance(r.get(m), (int, float)) for r in records)), None)
    if metric is None:
        return []
    from koopmpc.plotting._common import pyplot, save_figure

    plt = pyplot()
    rows = [r for r in records if isinstance(r.get(metric), (int, float))]
    ratios = [r for r in rows if isinstance(r.get("ratio"), (int, float))]
    panels = [(metric, rows)] + ([("ratio", ratios)] if ratios else [])
    height = 0.9 + 0.28 * len(rows)
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), height), squeeze=False)
    for ax, (key, sel) in zip(axes[0], panels):
        labels = [str(r["case"])[:60] for r in sel]
        values = [float(r[key]) for r in sel]
        ax.barh(range(len(sel)), values)
        ax.set_yticks(range(len(sel)), labels if ax is axes[0][0] else [""] * len(sel), fontsize=8)
        positive = [v for v in values if v > 0]
        if positive and max(positive) / min(positive) > 100:
            ax.set_xscale("log")
        ax.invert_yaxis()
        ax.set_xlabel(key)
        ax.grid(True, axis="x", alpha=0.3)
    fig.suptitle(name)
    return [save_figure(fig, out_dir / f"{name}.png")]


def write_results(doc: dict[str, Any], out_dir: str | Path, *, directory: str | Path = BENCH_DIR) -> dict[str, Path]:
    """Write ``results.json``, ``results.md`` and ``figures/*.png`` into ``out_dir``.

    Plots come from each module's ``plot(records, out_dir)`` when it has one, else from a
    generic bar chart; a plotting failure is recorded, not raised. Returns the paths written.
    """
    out_dir = Path(out_dir)
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    for name, entry in doc["benchmarks"].items():
        entry["figures"] = []
        if not entry.get("records"):
            continue
        try:
            module = load_benchmark(name, directory)
            custom = getattr(module, "plot", None)
            paths = custom(entry["records"], fig_dir) if callable(custom) else _generic_plot(
                name, entry["records"], fig_dir
            )
            entry["figures"] = [os.path.relpath(p, out_dir) for p in paths or []]
        except Exception:  # tables matter more than pictures
            entry["plot_error"] = traceback.format_exc(limit=4)
    from koopmpc.files import write_text_atomic

    json_path = write_text_atomic(out_dir / "results.json", json.dumps(_jsonable(doc), indent=2) + "\n")
    md_path = write_text_atomic(out_dir / "results.md", results_markdown(doc))
    return {"json": json_path, "markdown": md_path, "figures": fig_dir}


# ---------------------------------------------------------------------- command line
def build_parser(prog: str = "python -m benchmarks") -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description="Run koopmpc's benchmark suite.")
    add_arguments(parser)
    return parser


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The suite's options, shared by ``python -m benchmarks`` and ``koopmpc bench``."""
    parser.add_argument("--quick", action="store_true", help="small sizes and few repeats (about a minute)")
    parser.add_argument("--only", nargs="+", metavar="NAME", default=None,
                        help="run only these benchmarks (e.g. fit mpc for bench_fit.py, bench_mpc.py)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT,
                        help=f"results folder (default: {DEFAULT_OUT})")
    parser.add_argument("--blas-threads", type=int, default=None, metavar="N",
                        help="run every benchmark with N BLAS threads (1 on a shared or busy machine)")
    parser.add_argument("--list", action="store_true", help="list the available benchmarks and exit")


def run_from_args(args: argparse.Namespace, *, command: str, directory: str | Path = BENCH_DIR) -> int:
    """Run the suite for parsed arguments; 0 if every benchmark ran, 1 if one failed, 2 on bad names."""
    if getattr(args, "list", False):
        for name in discover(directory):
            print(name)
        return 0
    try:
        doc = run_suite(args.only, quick=args.quick, directory=directory, command=command,
                        blas_threads=getattr(args, "blas_threads", None))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    paths = write_results(doc, args.out, directory=directory)
    print(f"wrote {paths['json']}, {paths['markdown']} and {paths['figures']}/")
    failed = [n for n, e in doc["benchmarks"].items() if e["error"]]
    if failed:
        print(f"failed: {', '.join(failed)} (tracebacks in {paths['markdown']})", file=sys.stderr)
        return 1
    return 0


def main(argv: Sequence[str] | None = None, *, prog: str = "python -m benchmarks") -> int:
    """Entry point of ``python -m benchmarks``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(prog).parse_args(argv)
    return run_from_args(args, command=" ".join([prog, *argv]))
