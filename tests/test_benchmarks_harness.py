"""The benchmark harness on fake benchmark modules: discovery, records, JSON/Markdown/plots, report, CLI.

No wall time is asserted anywhere; the fake modules return fixed numbers.
"""

import argparse
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from benchmarks import harness, report  # noqa: E402
from koopmpc import KoopmpcError  # noqa: E402
from koopmpc.cli_bench import add_bench_parser, find_suite, run_bench  # noqa: E402

FAKE = '''
"""A fake benchmark for the harness tests.

Second paragraph, not part of the description.
"""
import numpy as np


def run(quick: bool = False) -> list[dict]:
    n = 2 if quick else 3
    rows = [{"benchmark": "fake", "case": f"size {i}", "median_us": np.float64(10.0 * (i + 1)),
             "p95_us": 12.5 * (i + 1), "ratio": float(i + 1), "ok": True} for i in range(n)]
    rows.append({"case": "odd | name", "median_us": float("nan"), "solver": "osqp",
                 "shape": np.array([2, 3])})
    return rows
'''

BROKEN = '''
"""A benchmark that fails."""


def run(quick: bool = False) -> list[dict]:
    raise RuntimeError("solver exploded")
'''

CUSTOM_PLOT = '''
"""Has its own plot function."""
from pathlib import Path


def run(quick: bool = False) -> list[dict]:
    return [{"benchmark": "custom", "case": "only", "median_s": 1.5}]


def plot(records, out_dir):
    path = Path(out_dir) / "custom_special.png"
    path.write_bytes(b"not really a png")
    return [path]
'''


@pytest.fixture
def suite(tmp_path):
    folder = tmp_path / "suite"
    folder.mkdir()
    (folder / "bench_fake.py").write_text(textwrap.dedent(FAKE))
    (folder / "bench_broken.py").write_text(textwrap.dedent(BROKEN))
    (folder / "bench_custom.py").write_text(textwrap.dedent(CUSTOM_PLOT))
    (folder / "helper.py").write_text("x = 1\n")  # not a benchmark
    return folder


def quiet(_line: str) -> None:
    pass


def test_discover_finds_bench_modules_only(suite):
    assert harness.discover(suite) == ["broken", "custom", "fake"]
    assert "fit" in harness.discover()  # the real suite has the fit benchmark


def test_run_suite_collects_records_and_reports_failures(suite):
    doc = harness.run_suite(quick=True, directory=suite, command="test-command", log=quiet)
    assert doc["command"] == "test-command" and doc["quick"] is True
    assert set(doc["benchmarks"]) == {"broken", "custom", "fake"}
    fake = doc["benchmarks"]["fake"]
    assert fake["error"] is None
    assert fake["description"] == "A fake benchmark for the harness tests."
    assert [r["case"] for r in fake["records"]] == ["size 0", "size 1", "odd | name"]  # quick: n = 2
    last = fake["records"][-1]
    assert last["benchmark"] == "fake"  # filled in
    assert last["median_us"] is None  # NaN is not valid JSON
    assert last["shape"] == [2, 3]
    assert isinstance(fake["records"][0]["median_us"], float)
    broken = doc["benchmarks"]["broken"]
    assert "solver exploded" in broken["error"] and broken["records"] == []
    machine = doc["machine"]
    for key in ("cpu_model", "logical_cores", "packages", "blas", "date_utc", "python"):
        assert key in machine
    assert machine["packages"]["numpy"]


def test_run_suite_only_and_unknown_names(suite):
    doc = harness.run_suite(["fake"], directory=suite, log=quiet)
    assert list(doc["benchmarks"]) == ["fake"]
    assert len(doc["benchmarks"]["fake"]["records"]) == 4  # full mode: n = 3
    with pytest.raises(ValueError, match="unknown benchmark"):
        harness.run_suite(["nope"], directory=suite, log=quiet)


def test_write_results_json_markdown_and_plots(suite, tmp_path):
    doc = harness.run_suite(quick=True, directory=suite, command="cmd --quick", log=quiet)
    out = tmp_path / "results"
    paths = harness.write_results(doc, out, directory=suite)
    loaded = json.loads(paths["json"].read_text())
    assert loaded["benchmarks"]["fake"]["records"][0]["case"] == "size 0"
    assert loaded["benchmarks"]["fake"]["figures"] == ["figures/fake.png"]
    assert (out / "figures" / "fake.png").read_bytes()[:4] == b"\x89PNG"  # generic bar chart
    assert loaded["benchmarks"]["custom"]["figures"] == ["figures/custom_special.png"]
    md = paths["markdown"].read_text()
    assert "Command: `cmd --quick`" in md
    # records with other keys get their own table, so no table has empty columns
    assert "| case | median_us | p95_us | ratio | ok |" in md
    assert "| case | median_us | solver | shape |" in md
    assert "| size 1 | 20 | 25 | 2 | yes |" in md
    assert "odd \\| name" in md  # pipes escaped in cells
    assert "solver exploded" in md  # the failure is shown, not hidden
    assert "![fake: fake](figures/fake.png)" in md


def test_report_regenerates_docs_page(suite, tmp_path):
    doc = harness.run_suite(["fake", "custom"], quick=True, directory=suite, command="python -m benchmarks --quick",
                            log=quiet)
    results = tmp_path / "run1"
    harness.write_results(doc, results, directory=suite)
    page, images = tmp_path / "docs" / "benchmarks.md", tmp_path / "docs" / "img" / "bench"
    assert report.main([str(results), "--output", str(page), "--images", str(images)]) == 0
    text = page.read_text()
    assert text.startswith("# Benchmarks")
    assert "`python -m benchmarks --quick`" in text
    assert doc["machine"]["cpu_model"] in text
    assert "pytest-benchmark" in text and "asv" in text
    assert "![fake: fake](img/bench/fake.png)" in text
    assert (images / "fake.png").is_file() and (images / "custom_special.png").is_file()
    assert report.main([str(tmp_path / "missing")]) == 2


def test_main_exit_status(suite, tmp_path, capsys):
    args = argparse.Namespace(quick=True, only=["fake"], out=tmp_path / "a", list=False)
    assert harness.run_from_args(args, command="x", directory=suite) == 0
    args = argparse.Namespace(quick=True, only=None, out=tmp_path / "b", list=False)
    assert harness.run_from_args(args, command="x", directory=suite) == 1  # broken failed
    args = argparse.Namespace(quick=True, only=["nope"], out=tmp_path / "c", list=False)
    assert harness.run_from_args(args, command="x", directory=suite) == 2
    capsys.readouterr()
    args = argparse.Namespace(quick=True, only=None, out=tmp_path / "d", list=True)
    assert harness.run_from_args(args, command="x", directory=suite) == 0
    assert capsys.readouterr().out.split() == ["broken", "custom", "fake"]
    assert not (tmp_path / "d").exists()  # listing writes nothing


def test_python_m_benchmarks_list():
    out = subprocess.run(
        [sys.executable, "-m", "benchmarks", "--list"], cwd=REPO, capture_output=True, text=True, check=True,
        env={"PYTHONPATH": str(REPO), "PATH": ""},
    )
    assert "fit" in out.stdout.split()


def test_cli_finds_the_suite_or_says_it_is_missing(tmp_path, monkeypatch):
    assert find_suite(REPO) == REPO
    monkeypatch.chdir(REPO / "koopmpc")
    assert find_suite() == REPO  # found from a sub-folder of the checkout
    with pytest.raises(KoopmpcError, match=r"not found in .*pass --repo"):
        find_suite(tmp_path)
    parser = argparse.ArgumentParser(prog="koopmpc")
    add_bench_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["bench", "--list", "--repo", str(REPO)])
    assert args.func is run_bench and args.list
    assert run_bench(args) == 0
    with pytest.raises(KoopmpcError, match="benchmark suite"):
        run_bench(parser.parse_args(["bench", "--repo", str(tmp_path)]))


def test_blas_threads_option_limits_blas_inside_run(tmp_path):
    pytest.importorskip("threadpoolctl")
    folder = tmp_path / "threads"
    folder.mkdir()
    (folder / "bench_threads.py").write_text(textwrap.dedent('''
        """Reports the BLAS threads it sees."""
        import numpy  # noqa: F401
        from threadpoolctl import threadpool_info


        def run(quick=False):
            n = [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]
            return [{"case": "threads", "blas_threads": max(n) if n else None}]
    '''))
    doc = harness.run_suite(directory=folder, blas_threads=1, log=quiet)
    assert doc["blas_threads"] == 1
    assert doc["benchmarks"]["threads"]["records"][0]["blas_threads"] in (1, None)
    assert "1 BLAS thread" in harness.results_markdown(doc)
