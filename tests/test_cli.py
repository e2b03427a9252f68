"""The command line: end to end on a small problem, and every user mistake as one line with exit status 2."""

from __future__ import annotations

import errno
import json

import numpy as np
import pytest

import koopmpc.cli
import koopmpc.files
from koopmpc import Dataset
from koopmpc.cli import main


@pytest.mark.sim
@pytest.mark.slow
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


def _error_line(capsys, command):
    """The one stderr line of a failed command (progress bars, which redraw with \\r, aside)."""
    err = capsys.readouterr().err
    lines = [line for line in err.split("\n") if line.strip() and "\r" not in line]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"koopmpc {command}: error: "), err
    return lines[0]


@pytest.fixture
def data_file(tmp_path):
    rng = np.random.default_rng(0)
    return Dataset(rng.normal(size=(200, 3)), rng.uniform(0.3, 0.8, size=(200, 2)), 0.1).save(tmp_path / "d.npz")


def test_user_mistakes_exit_2_with_one_line(tmp_path, capsys):
    (tmp_path / "junk.npz").write_bytes(b"junk")
    assert main(["fit", str(tmp_path / "junk.npz"), "--out", str(tmp_path / "o")]) == 2
    assert "junk.npz" in _error_line(capsys, "fit")
    assert main(["control", str(tmp_path / "junk.npz"), "--out", str(tmp_path / "o")]) == 2
    _error_line(capsys, "control")
    assert not (tmp_path / "o").exists()  # a failed run leaves no empty output folder behind


@pytest.mark.parametrize("argv, words", [
    (["simulate", "--seed", "-1"], "argument --seed: must be an integer >= 0, got -1"),
    (["reproduce", "--quick", "--seed", "-1"], "argument --seed: must be an integer >= 0"),
    (["fit", "DATA", "--seed", "1.5"], "argument --seed: must be an integer >= 0, got '1.5'"),
    (["analyze", "MODEL", "DATA", "--modes", "-1"], "argument --modes: must be an integer >= 1, got -1"),
    (["analyze", "MODEL", "DATA", "--reduce", "0"], "argument --reduce: must be an integer >= 1"),
    (["simulate", "--duration", "nan"], "argument --duration: must be a finite number"),
    (["simulate", "--duration", "-5"], "argument --duration: must be a finite number in (0, inf)"),
    (["fit", "DATA", "--train-fraction", "1"], "argument --train-fraction: must be a finite number in (0, 1)"),
    (["fit", "DATA", "--ridge", "-1"], "argument --ridge"),
    (["control", "MODEL", "--seconds", "0"], "argument --seconds"),
    (["fit", "DATA", "--delays", "-3"], "argument --delays"),
])
def test_bad_option_values(tmp_path, capsys, argv, words, data_file):
    argv = [str(data_file) if a in ("DATA", "MODEL") else a for a in argv] + ["--out", str(tmp_path / "o")]
    assert main(argv) == 2
    assert words in _error_line(capsys, argv[0])
    assert not (tmp_path / "o").exists()


def test_out_must_be_a_writable_folder(tmp_path, capsys, monkeypatch, data_file):
    (tmp_path / "file").write_text("x")
    for out in (tmp_path / "file", tmp_path / "file" / "under"):
        assert main(["simulate", "--duration", "2", "--out", str(out)]) == 2
        assert "is a file, not a folder" in _error_line(capsys, "simulate")

    def read_only(path):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(koopmpc.files, "_temp_path", read_only)
    assert main(["fit", str(data_file), "--out", str(tmp_path / "ro")]) == 2
    assert "not a writable folder: Read-only file system" in _error_line(capsys, "fit")


def test_sizes_that_cannot_be_allocated_are_refused_before_any_work(tmp_path, capsys, monkeypatch):
    pytest.importorskip("mujoco")
    import koopmpc.datasets

    def never(*args, **kwargs):
        raise AssertionError("simulated although the size was refused")

    monkeypatch.setattr(koopmpc.datasets, "gaussian_sum", never)
    for duration in ("1e12", "1e308"):
        assert main(["simulate", "--duration", duration, "--out", str(tmp_path)]) == 2
        assert "needs" in _error_line(capsys, "simulate") and not list(tmp_path.iterdir())


def test_fit_window_and_memory_checks(tmp_path, capsys):
    rng = np.random.default_rng(0)
    short = Dataset(rng.normal(size=(20, 45)), rng.normal(size=(20, 3)), 1 / 30).save(tmp_path / "short.npz")
    for delays in ("100000", "1000000000"):
        assert main(["fit", str(short), "--delays", delays, "--out", str(tmp_path / "o")]) == 2
        assert "no usable snapshot pairs" in _error_line(capsys, "fit")
    long = Dataset(rng.normal(size=(5100, 45)), rng.normal(size=(5100, 3)), 1 / 30).save(tmp_path / "long.npz")
    assert main(["fit", str(long), "--delays", "5000", "--train-fraction", "0.999", "--out", str(tmp_path / "o")]) == 2
    line = _error_line(capsys, "fit")
    assert "225,048 regressors" in line and "GiB of memory" in line


def test_outputs_are_not_overwritten_without_force_and_never_the_input(tmp_path, capsys, data_file):
    out = tmp_path / "m"
    assert main(["fit", str(data_file), "--delays", "1", "--out", str(out)]) == 0
    capsys.readouterr()
    first = (out / "model.npz").read_bytes()
    assert main(["fit", str(data_file), "--delays", "2", "--out", str(out)]) == 2
    assert "already exists; pass --force" in _error_line(capsys, "fit")
    assert (out / "model.npz").read_bytes() == first
    assert main(["fit", str(data_file), "--delays", "2", "--out", str(out), "--force"]) == 0
    capsys.readouterr()
    assert (out / "model.npz").read_bytes() != first
    # the command's own input is never written over, --force or not
    own = tmp_path / "own"
    own.mkdir()
    (own / "model.npz").write_bytes(data_file.read_bytes())
    assert main(["fit", str(own / "model.npz"), "--out", str(own), "--force"]) == 2
    assert "also an input" in _error_line(capsys, "fit")
    assert (own / "model.npz").read_bytes() == data_file.read_bytes()


def test_os_and_memory_errors_midway_are_one_line(tmp_path, capsys, monkeypatch, data_file):
    out = tmp_path / "m"
    assert main(["fit", str(data_file), "--delays", "1", "--out", str(out)]) == 0
    capsys.readouterr()
    before = (out / "model.npz").read_bytes()

    def full_disk(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(koopmpc.files.os, "fsync", full_disk)
    assert main(["fit", str(data_file), "--delays", "2", "--out", str(out), "--force"]) == 2
    assert _error_line(capsys, "fit").endswith("error: No space left on device")
    assert (out / "model.npz").read_bytes() == before  # the previous model survived
    monkeypatch.undo()

    def no_memory(*args, **kwargs):
        raise MemoryError("Unable to allocate 298. GiB for an array with shape (200000, 200000)")

    monkeypatch.setattr("koopmpc.cli.fit_hdmd", no_memory)  # the fit the command calls
    assert main(["fit", str(data_file), "--out", str(tmp_path / "x")]) == 2
    assert "not enough memory (Unable to allocate 298. GiB" in _error_line(capsys, "fit")


def test_a_bug_shows_its_traceback_and_says_so(tmp_path, capsys, monkeypatch, data_file):
    def broken(args):
        raise ZeroDivisionError("oops")

    monkeypatch.setattr(koopmpc.cli, "cmd_fit", broken)
    assert main(["fit", str(data_file), "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "Traceback" in err and "ZeroDivisionError: oops" in err
    assert err.strip().splitlines()[-1].startswith("koopmpc fit: internal error: this is a bug in koopmpc")


def test_reproduce_refuses_a_folder_with_earlier_results(tmp_path, capsys):
    (tmp_path / "report.md").write_text("an earlier run")
    assert main(["reproduce", "--quick", "--out", str(tmp_path)]) == 2
    assert "already holds files (report.md)" in _error_line(capsys, "reproduce")
    assert (tmp_path / "report.md").read_text() == "an earlier run"
