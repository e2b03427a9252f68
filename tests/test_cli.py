"""The command line end to end on a small problem: simulate -> fit -> analyze -> control."""

from __future__ import annotations

import json

import pytest

from koopmpc.cli import main

pytestmark = [pytest.mark.sim, pytest.mark.slow]


def test_simulate_fit_analyze_control(tmp_path, capsys):
    assert main(["simulate", "--duration", "120", "--out", str(tmp_path)]) == 0
    data = tmp_path / "arm_data.npz"
    assert data.is_file()
    assert main(["fit", str(data), "--delays", "3", "--out", str(tmp_path)]) == 0
    model = tmp_path / "model.npz"
    assert main(["analyze", str(model), str(data), "--reduce", "8", "--out", str(tmp_path)]) == 0
    analysis = json.loads((tmp_path / "analysis.json").read_text())
    assert set(analysis["one_step_error"]) >= {"full", "8"}
    for controller in ("lqr", "mpc"):
        assert main(["control", str(model), "--controller", controller, "--seconds", "3",
                     "--data", str(data), "--out", str(tmp_path)]) == 0
        summary = json.loads((tmp_path / f"control_{controller}.json").read_text())
        assert summary["bound_violations"] == 0
        assert (tmp_path / f"control_{controller}.png").is_file()


def test_user_mistakes_exit_2_with_one_line(tmp_path, capsys):
    (tmp_path / "junk.npz").write_bytes(b"junk")
    assert main(["fit", str(tmp_path / "junk.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("koopmpc fit: error:")
    assert main(["control", str(tmp_path / "junk.npz")]) == 2
