"""`koopmpc reproduce --quick` end to end: the summary's structure and basic physics."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.sim]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    proc = subprocess.run([sys.executable, "-m", "koopmpc.cli", "reproduce", "--quick", "--out", str(out)],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    return out, json.loads((out / "summary.json").read_text())


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def test_summary_has_the_contract_structure(quick_run):
    _, s = quick_run
    for key in ("one_step_error", "one_step_error_robust"):
        assert set(s[key]["delays"]) == {str(d) for d in range(11)}
        assert set(s[key]["monomials"]) == {str(k) for k in range(1, 12)}
    assert s["n_modes_kept"] == 35
    assert _finite(s["marker_noise_mm"]) and _finite(s["reconstruction_rms_mm"]) and _finite(s["runtime_s"])
    assert s["bounds_violations"] == 0
    assert len(s["poses"]) == 2
    for pose in s["poses"].values():
        for entry in ("open_loop_lqr", "closed_loop_mpc", "mismatch_open_loop_lqr", "mismatch_closed_loop_mpc"):
            assert pose[entry], entry
            assert all(_finite(v) for v in pose[entry].values()), (entry, pose[entry])


def test_basic_physics_of_the_results(quick_run):
    _, s = quick_run
    d = s["one_step_error_robust"]["delays"]
    assert all(_finite(v) for v in d.values())
    assert d["10"] < d["0"]  # delays help (the paper's finding), on the robust metric too
    m = s["one_step_error"]["monomials"]
    assert m["11"] > m["1"]  # high-order monomials hurt
    assert s["reconstruction_rms_mm"] < 200  # bounded, millimetres


def test_report_embeds_existing_figures(quick_run):
    out, s = quick_run
    report = (out / "report.md").read_text()
    for rel in s["figures"].values():
        assert (out / rel).is_file(), rel
        assert rel in report
