"""Project-level checks: lint, documentation build, import hygiene, command line."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _tool(name: str) -> str:
    exe = Path(sys.executable).with_name(name)
    found = str(exe) if exe.exists() else shutil.which(name)
    if found is None:
        pytest.fail(f"{name} is not installed; it is part of the 'test' extra")
    return found


def test_ruff_clean():
    out = subprocess.run([_tool("ruff"), "check", "koopmpc", "tests", "benchmarks", "examples"],
                         cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


@pytest.mark.slow
def test_docs_build_without_warnings(tmp_path):
    out = subprocess.run([_tool("mkdocs"), "build", "--strict", "--site-dir", str(tmp_path / "site")],
                         cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    assert (tmp_path / "site" / "index.html").exists()


def test_core_imports_no_optional_stack():
    code = (
        "import sys, koopmpc, koopmpc.control, koopmpc.estimation, koopmpc.spectral, koopmpc.loop\n"
        "bad = [m for m in ('mujoco', 'matplotlib', 'dask', 'distributed') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


def test_cli_help_and_user_errors_are_one_line(tmp_path):
    ok = subprocess.run([sys.executable, "-m", "koopmpc.cli", "--help"], capture_output=True, text=True)
    assert ok.returncode == 0
    for cmd in ("simulate", "fit", "analyze", "control", "reproduce", "bench"):
        assert cmd in ok.stdout
    bad = subprocess.run([sys.executable, "-m", "koopmpc.cli", "fit", str(tmp_path / "missing.npz")],
                         capture_output=True, text=True)
    assert bad.returncode == 2
    assert "Traceback" not in bad.stderr and "does not exist" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1
