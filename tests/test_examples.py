"""Every example script runs in its fast mode (``--quick``), as a user would run it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = sorted((Path(__file__).resolve().parents[1] / "examples").glob("*.py"))


@pytest.mark.slow
@pytest.mark.parametrize("script", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_example_runs_quick(script, tmp_path):
    env = {**os.environ, "MPLBACKEND": "Agg"}
    out = subprocess.run([sys.executable, str(script), "--quick"], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-4000:]


def test_every_example_has_a_docstring_and_quick_flag():
    assert EXAMPLES, "no examples found"
    for script in EXAMPLES:
        text = script.read_text()
        assert text.lstrip().startswith('"""'), f"{script.name} lacks a module docstring"
        assert "--quick" in text, f"{script.name} has no --quick mode for the tests"
