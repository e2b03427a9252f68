"""`koopmpc reproduce --quick` end to end: the summary's structure and basic physics."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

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


# --- frozen key numbers: a change to the code that moves a reported result fails here ---------------
# The reference is `koopmpc reproduce --quick` (seed 0) of this repository, written by
# `python tests/test_reproduce.py --update PATH/summary.json`. A change that is meant to move a
# number updates the reference in the same commit and says why in its message.
REFERENCE = Path(__file__).with_name("data") / "reproduce_quick_reference.json"

#: (path in summary.json, relative tolerance, absolute tolerance). Identification numbers are
#: deterministic up to floating-point summation order across BLAS builds; closed-loop numbers go
#: through a QP solver's active set and a 30 Hz loop, so they get a wider band.
KEY_NUMBERS = (
    [(f"one_step_error/delays/{d}", 0.02, 0.0) for d in (0, 1, 2, 4, 10)]
    + [(f"one_step_error/monomials/{k}", 0.02, 0.0) for k in (1, 2, 3, 4)]
    + [("reconstruction_rms_mm", 0.02, 0.05)]
    + [(f"reduction/one_step/{key}/rmse", 0.05, 0.01)
       for key in ("full", "35", "16", "7", "balanced35", "balanced16", "balanced7", "pod35", "pod16", "pod7")]
    + [(f"poses/{pose}/{entry}/full", 0.15, 0.3) for pose in ("static", "transient")
       for entry in ("open_loop_lqr", "closed_loop_mpc", "mismatch_open_loop_lqr", "mismatch_closed_loop_mpc")]
    + [("selection/verify_rmse_mm_at_30/selected", 0.05, 0.05), ("selection/verify_rmse_mm_at_30/paper", 0.05, 0.05)]
)


def _lookup(summary: dict, path: str):
    node = summary
    for part in path.split("/"):
        node = node[part]
    return node


def key_numbers(summary: dict) -> dict[str, float]:
    """The frozen numbers of a quick run's summary, by path."""
    return {path: float(_lookup(summary, path)) for path, _, _ in KEY_NUMBERS}


def test_key_numbers_match_the_frozen_reference(quick_run):
    _, s = quick_run
    reference = json.loads(REFERENCE.read_text())
    got = key_numbers(s)
    moved = []
    for path, rtol, atol in KEY_NUMBERS:
        ref = reference[path]
        if not math.isclose(got[path], ref, rel_tol=rtol, abs_tol=atol):
            moved.append(f"{path}: {got[path]:.6g} (reference {ref:.6g}, rtol {rtol}, atol {atol})")
    assert not moved, "reported numbers moved:\n" + "\n".join(moved)
    assert s["bounds_violations"] == 0
    assert s["selection"]["chosen_n_lift"] == reference["selection/chosen_n_lift"]


if __name__ == "__main__":  # python tests/test_reproduce.py --update results/summary.json
    import argparse

    parser = argparse.ArgumentParser(description="rewrite the frozen reference from a quick run's summary.json")
    parser.add_argument("--update", required=True, metavar="SUMMARY_JSON")
    args = parser.parse_args()
    summary = json.loads(Path(args.update).read_text())
    if not summary["config"]["quick_mode"]:
        raise SystemExit("the reference is a --quick run's summary")
    numbers = key_numbers(summary)
    numbers["selection/chosen_n_lift"] = summary["selection"]["chosen_n_lift"]
    REFERENCE.write_text(json.dumps(numbers, indent=1, sort_keys=True) + "\n")
    print(f"wrote {REFERENCE}")
