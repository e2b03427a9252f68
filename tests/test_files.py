"""Safe writing (koopmpc.files): whole file or previous file, never a torn one; the CLI's output policy."""

from __future__ import annotations

import errno
import os

import numpy as np
import pytest

import koopmpc.files as files
from koopmpc import Dataset, KoopmanModel, KoopmpcError
from koopmpc.files import (
    OutputExistsError,
    OutputFolder,
    atomic_open,
    save_figure_atomic,
    savez_atomic,
    write_bytes_atomic,
    write_json_atomic,
    write_text_atomic,
)
from koopmpc.loop import LoopResult


def _no_temp_files(folder):
    return [p.name for p in folder.iterdir() if p.name.endswith(".tmp")] == []


def _full_disk(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


def test_writers_write_exactly_and_leave_no_temp(tmp_path):
    assert write_bytes_atomic(tmp_path / "b", b"\x00\x01").read_bytes() == b"\x00\x01"
    assert write_text_atomic(tmp_path / "t", "a\r\nb\n").read_bytes() == b"a\r\nb\n"  # newlines as given
    write_json_atomic(tmp_path / "j.json", {"x": np.float64(1.5), "nan": float("nan"), "a": np.arange(2)})
    assert (tmp_path / "j.json").read_text() == '{\n  "x": 1.5,\n  "nan": null,\n  "a": [\n    0,\n    1\n  ]\n}\n'
    path = savez_atomic(tmp_path / "a.data", x=np.arange(3))  # exact name, no ".npz" appended
    assert path.name == "a.data"
    with np.load(path) as npz:
        np.testing.assert_array_equal(npz["x"], [0, 1, 2])
    assert _no_temp_files(tmp_path)


def test_permissions_follow_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        path = write_text_atomic(tmp_path / "x", "1")
    finally:
        os.umask(old)
    assert oct(path.stat().st_mode & 0o777) == oct(0o640)


def test_error_inside_the_block_keeps_the_previous_file(tmp_path):
    target = write_bytes_atomic(tmp_path / "f", b"previous")
    with pytest.raises(OSError, match="No space"):
        with atomic_open(target, "wb") as fh:
            fh.write(b"x" * 100_000)
            fh.flush()
            _full_disk()  # the disk fills up halfway through the content
    assert target.read_bytes() == b"previous"
    assert _no_temp_files(tmp_path)
    with pytest.raises(KeyboardInterrupt), atomic_open(target, "w") as fh:
        fh.write("half")
        raise KeyboardInterrupt
    assert target.read_bytes() == b"previous"
    assert _no_temp_files(tmp_path)


def _savers(tmp_path):
    rng = np.random.default_rng(0)
    data = Dataset(rng.normal(size=(6, 2)), rng.normal(size=(6, 1)), 0.1)
    model = KoopmanModel(np.eye(2) * 0.5, np.ones((2, 1)), np.eye(2), 0.1)
    run = LoopResult(t=np.arange(3) * 0.1, y=np.zeros((3, 1)), u=np.zeros((2, 1)), valves=np.zeros((2, 1)), dt=0.1,
                     step_time_s=np.zeros(2))
    return {
        "dataset.npz": data.save,
        "dataset.csv": data.to_csv,
        "model.npz": model.save,
        "loop.npz": run.to_npz,
        "loop.csv": run.to_csv,
    }


@pytest.mark.parametrize("name", ["dataset.npz", "dataset.csv", "model.npz", "loop.npz", "loop.csv"])
def test_failed_save_on_a_full_disk_keeps_the_previous_file(tmp_path, monkeypatch, name):
    save = _savers(tmp_path)[name]
    target = tmp_path / name
    save(target)
    before = target.read_bytes()
    monkeypatch.setattr(files.os, "fsync", _full_disk)
    with pytest.raises(OSError, match="No space left"):
        save(target)
    assert target.read_bytes() == before
    assert _no_temp_files(tmp_path)


def test_figure_saved_atomically(tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    from koopmpc.plotting._common import pyplot, save_figure

    plt = pyplot()
    fig = plt.figure()
    path = save_figure_atomic(fig, tmp_path / "f.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    before = path.read_bytes()
    monkeypatch.setattr(files.os, "fsync", _full_disk)
    with pytest.raises(OSError):
        save_figure(plt.figure(), path)  # closes the figure even when saving fails
    assert path.read_bytes() == before and _no_temp_files(tmp_path)


def test_savez_refuses_object_arrays(tmp_path):
    with pytest.raises(KoopmpcError, match="object array"):
        savez_atomic(tmp_path / "x.npz", bad=np.array([{}, 1], dtype=object))
    assert not (tmp_path / "x.npz").exists()


# ------------------------------------------------------------------ OutputFolder
def test_output_folder_refuses_files_from_before_the_run(tmp_path):
    (tmp_path / "old.txt").write_text("keep")
    out = OutputFolder(tmp_path).prepare()
    with pytest.raises(OutputExistsError, match="--force"):
        out.claim("old.txt")
    path = out.claim("new.txt")
    write_text_atomic(path, "1")
    assert out.claim("new.txt") == path  # written in this run: may be rewritten
    forced = OutputFolder(tmp_path, force=True).prepare()
    assert forced.claim("old.txt") == tmp_path / "old.txt"
    (tmp_path / "sub").mkdir()
    with pytest.raises(OutputExistsError, match="folder"):
        forced.claim("sub")


def test_output_folder_never_overwrites_an_input(tmp_path):
    src = tmp_path / "m" / "model.npz"
    src.parent.mkdir()
    src.write_bytes(b"input")
    (tmp_path / "link").symlink_to(tmp_path / "m")
    for root in (tmp_path / "m", tmp_path / "link", tmp_path / "m" / ".." / "m"):
        out = OutputFolder(root, force=True, inputs=[src]).prepare()
        with pytest.raises(OutputExistsError, match="also an input"):
            out.claim("model.npz")
    hard = tmp_path / "hard.npz"
    os.link(src, hard)
    with pytest.raises(OutputExistsError, match="also an input"):
        OutputFolder(tmp_path, force=True, inputs=[hard]).prepare().claim("m/model.npz")
    assert src.read_bytes() == b"input"


def test_output_folder_checks_the_folder_first(tmp_path, monkeypatch):
    (tmp_path / "file").write_text("x")
    for bad in (tmp_path / "file", tmp_path / "file" / "sub" / "deeper"):
        with pytest.raises(KoopmpcError, match="is a file, not a folder"):
            OutputFolder(bad).prepare()

    def read_only(path):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(files, "_temp_path", read_only)  # the test may run as root, where chmod does not bite
    out = OutputFolder(tmp_path / "new" / "run")
    with pytest.raises(KoopmpcError, match="not a writable folder: Permission denied"):
        out.prepare()
    monkeypatch.undo()
    out = OutputFolder(tmp_path / "new" / "run").prepare()
    out.discard_if_empty()  # a failed run leaves no empty folders it created
    assert not (tmp_path / "new").exists()


def test_whole_folder_commands_want_an_empty_folder(tmp_path):
    OutputFolder(tmp_path / "new").prepare().require_empty()
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "fig.png").write_bytes(b"x")
    with pytest.raises(OutputExistsError, match=r"already holds files \(fig.png\)"):
        OutputFolder(tmp_path / "old").prepare().require_empty()
    OutputFolder(tmp_path / "old", force=True).prepare().require_empty()
