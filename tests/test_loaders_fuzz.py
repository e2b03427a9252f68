"""Every loader maps every malformed file to ModelFileError: truncations, deleted fields, wrong types.

Small valid files of each kind (Dataset NPZ, KoopmanModel NPZ, LoopResult NPZ, CSV, MAT) are cut
at every byte offset and mutated field by field (for the model with its checksum recomputed, so
the mutation reaches the field checks behind it). A loader may accept a mutated file only if it
still describes a valid object; any exception other than ModelFileError is a failure.
"""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import scipy.io
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from koopmpc import Dataset, Delays, KoopmanModel, ModelFileError
from koopmpc.loop import LoopResult
from koopmpc.model import _checksum

FUZZ = settings(max_examples=60, deadline=10_000, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _dataset() -> Dataset:
    rng = np.random.default_rng(0)
    y = rng.normal(size=(5, 2))
    y[1, 0] = np.nan
    return Dataset.concat([
        Dataset(y, rng.normal(size=(5, 1)), 0.1, output_names=["a", "b"], input_names=["u"]),
        Dataset(rng.normal(size=(4, 2)), rng.normal(size=(4, 1)), 0.1),
    ])


def _model() -> KoopmanModel:
    model = KoopmanModel(np.array([[0.5, 0.1], [1.0, 0.0]]), np.array([[1.0], [0.0]]), np.array([[1.0, 0.0]]), 0.1,
                         observables=Delays(1))
    model.fit_info = {"n_pairs": 10, "cond": 3.5}
    return model


def _loop() -> LoopResult:
    return LoopResult(t=np.arange(4) * 0.1, y=np.ones((4, 2)), u=np.zeros((3, 1)), valves=np.zeros((3, 2)), dt=0.1,
                      z_hat=np.ones((4, 2)), step_time_s=np.full(3, 1e-4), status=["ok", "ok", "fallback"])


def _load_csv(path):
    return Dataset.from_csv(path, output_columns=["a", "b"], input_columns=["u"], time_column="t_s",
                            episode_column="episode")


LOADERS = {
    "dataset": (lambda p: _dataset().save(p), Dataset.load, Dataset),
    "model": (lambda p: _model().save(p), KoopmanModel.load, KoopmanModel),
    "loop": (lambda p: _loop().to_npz(p), LoopResult.from_npz, LoopResult),
    "csv": (lambda p: _dataset().to_csv(p), _load_csv, Dataset),
    "mat": (lambda p: scipy.io.savemat(p, {"y": np.ones((4, 2)), "u": np.zeros((4, 1)), "dt": 0.1}), Dataset.from_mat,
            Dataset),
}


def _loads_or_refuses(load, path, kind):
    """The loader returns a ``kind`` or raises ModelFileError; anything else propagates (test failure)."""
    try:
        out = load(path)
    except ModelFileError as exc:
        assert str(path) in str(exc)  # the message names the file
        assert "allow_pickle" not in str(exc)
        return None
    assert isinstance(out, kind)
    return out


@pytest.mark.parametrize("name", list(LOADERS))
def test_truncation_at_every_byte_is_refused(tmp_path, name):
    write, load, kind = LOADERS[name]
    good = tmp_path / f"good.{name}"
    write(good)
    blob = good.read_bytes()
    assert isinstance(load(good), kind)
    accepted = []
    for k in range(len(blob)):
        cut = tmp_path / f"cut{k}.{name}"  # a new file each time: truncating one in place is slow on ext4
        cut.write_bytes(blob[:k])
        if _loads_or_refuses(load, cut, kind) is not None:
            accepted.append(k)
        cut.unlink()
    if name == "csv":  # a table cut inside its data rows can still be a valid, shorter (or rounded) table
        assert min(accepted) > blob.index(b"\n", blob.index(b"\n") + 1)
    else:
        assert accepted == []  # an archive (zip, or MAT) without its end is never read


def _npz_entries(path):
    with np.load(path) as npz:
        return {k: npz[k] for k in npz.files}


MUTANTS = [
    None,  # delete the field
    np.array("text"), np.array(b"bytes"), np.array(7), np.array(-1), np.array(0), np.array(2.5), np.array(True),
    np.array(np.nan), np.array(1e300), np.array(2**62), np.array([1.0, 2.0]), np.zeros((2, 2, 2)), np.zeros((0, 3)),
    np.ones((2, 2)) * (1 + 1j), np.array(["a", "b"]), np.array("[" * 5000 + "]" * 5000),
    np.array('{"type": "Delays", "n_delays": "x"}'), np.array('{"__array__": ["A"]}'), np.array("null"),
    np.array('[1, 2'), np.array(json.dumps({"type": "Projected", "base": None})),
]


@pytest.mark.parametrize("name", ["dataset", "model", "loop"])
@FUZZ
@given(data=st.data())
def test_field_deletions_and_type_changes_are_refused(tmp_path, name, data):
    write, load, kind = LOADERS[name]
    good = tmp_path / "good.npz"
    write(good)
    entries = _npz_entries(good)
    for _ in range(data.draw(st.integers(1, 2))):
        key = data.draw(st.sampled_from(sorted(entries)))
        mutant = data.draw(st.sampled_from(range(len(MUTANTS))))
        if MUTANTS[mutant] is None:
            entries.pop(key, None)
        else:
            entries[key] = MUTANTS[mutant]
    if name == "model" and data.draw(st.booleans()):  # a well-formed checksum reaches the field checks
        content = {k: v for k, v in entries.items() if k not in ("format", "format_version", "checksum")}
        entries["checksum"] = np.array(_checksum(content))
    bad = tmp_path / "bad.npz"
    np.savez(bad, **entries)
    _loads_or_refuses(load, bad, kind)


@FUZZ
@given(cells=st.lists(st.sampled_from(["", "nan", "inf", "x", "1e400", "0.1", "-3", "1+2j", "\x00", '"', "\u00e9"]),
                      min_size=1, max_size=12),
       raw=st.binary(max_size=40))
def test_csv_with_hostile_cells_and_bytes_is_refused(tmp_path, cells, raw):
    path = tmp_path / "d.csv"
    _dataset().to_csv(path)
    lines = path.read_bytes().splitlines(keepends=True)
    row = ",".join(cells).encode() + b"\n"
    path.write_bytes(b"".join(lines[:3]) + row + raw + b"".join(lines[3:]))
    _loads_or_refuses(_load_csv, path, Dataset)


# ------------------------------------------------------------------ the reported cases, by name
def _rewrite(src, dst, **changes):
    entries = _npz_entries(src)
    entries.update(changes)
    np.savez(dst, **entries)
    return dst


@pytest.mark.parametrize("field, value, words", [
    ("n_episodes", np.array(0), "field 'n_episodes' must lie in"),
    ("format_version", np.array("1"), "field 'format_version' must be an integer"),
    ("format_version", np.array(1.5), "field 'format_version' must be an integer"),
    ("dt", np.array("0.1"), "field 'dt' must be a real scalar"),
    ("dt", np.array([0.1, 0.2]), "field 'dt' must be a real scalar"),
    ("y_0", np.ones((5, 2)) * 1j, "field 'y_0' must be a real"),
    ("output_names", np.array([1.0, 2.0]), "field 'output_names' must be a 1-D text array"),
])
def test_dataset_fields_named_in_the_message(tmp_path, field, value, words):
    good = _dataset().save(tmp_path / "d.npz")
    with pytest.raises(ModelFileError, match=words):
        Dataset.load(_rewrite(good, tmp_path / "bad.npz", **{field: value}))


@pytest.mark.parametrize("field, value, words", [
    ("A", np.array([["0.5", "0"], ["1", "0"]]), "field 'A' must be a real"),
    ("A", np.eye(2) * 1j, "field 'A' must be a real"),
    ("dt", np.array("fast"), "field 'dt' must be a real scalar"),
    ("observables", np.array("[" * 100_000 + "]" * 100_000), "nested deeper"),
    ("fit_info", np.array("[1, 2]"), "field 'fit_info' must be a JSON object"),
    ("observables", np.array(7), "field 'observables' must be a text scalar"),
])
def test_model_with_valid_checksum_but_wrong_fields(tmp_path, field, value, words):
    good = _model().save(tmp_path / "m.npz")
    entries = _npz_entries(good)
    entries[field] = value
    content = {k: v for k, v in entries.items() if k not in ("format", "format_version", "checksum")}
    entries["checksum"] = np.array(_checksum(content))
    np.savez(tmp_path / "bad.npz", **entries)
    with pytest.raises(ModelFileError, match=words):
        KoopmanModel.load(tmp_path / "bad.npz")


def test_loop_result_truncated_and_with_unknown_fields(tmp_path):
    good = _loop().to_npz(tmp_path / "r.npz")
    back = LoopResult.from_npz(good)
    assert back.status == ["ok", "ok", "fallback"] and back.z_hat.shape == (4, 2)
    (tmp_path / "cut.npz").write_bytes(good.read_bytes()[:-30])
    with pytest.raises(ModelFileError, match="corrupt or truncated") as info:
        LoopResult.from_npz(tmp_path / "cut.npz")
    assert "pickle" not in str(info.value)
    with pytest.raises(ModelFileError, match="unknown fields"):
        LoopResult.from_npz(_rewrite(good, tmp_path / "x.npz", evil=np.zeros(2)))
    with pytest.raises(ModelFileError, match="field 'valves' must have 3 rows"):
        LoopResult.from_npz(_rewrite(good, tmp_path / "y.npz", valves=np.zeros((5, 2))))
    buf = io.BytesIO()
    np.save(buf, np.array([{"x": 1}], dtype=object), allow_pickle=True)
    (tmp_path / "obj.npz").write_bytes(buf.getvalue())
    with pytest.raises(ModelFileError, match="not a koopmpc loop result file") as info:
        LoopResult.from_npz(tmp_path / "obj.npz")
    assert "allow_pickle" not in str(info.value)


@pytest.mark.parametrize("variables, words", [
    ({"y": np.zeros((0, 2)), "u": np.zeros((0, 1)), "dt": 0.1}, "at least one sample"),
    ({"y": "text", "u": np.zeros((3, 1)), "dt": 0.1}, "field 'y' must be a real numeric matrix"),
    ({"y": np.ones((3, 2)), "u": np.zeros((3, 1)), "dt": "fast"}, "field 'dt' must be a real"),
    ({"y": np.ones((3, 2)), "u": np.zeros((3, 1)), "dt": np.zeros(0)}, "field 'dt' must be one number"),
    ({"y": np.ones((3, 2)) * 1j, "u": np.zeros((3, 1)), "dt": 0.1}, "field 'y' must be a real"),
    ({"y": np.ones((3, 2)), "u": np.zeros((3, 1)), "dt": -1.0}, "dt"),
])
def test_mat_empty_text_and_complex_fields(tmp_path, variables, words):
    scipy.io.savemat(tmp_path / "r.mat", variables)
    with pytest.raises(ModelFileError, match=words):
        Dataset.from_mat(tmp_path / "r.mat")


def test_archive_larger_than_memory_once_decompressed_is_refused(tmp_path, monkeypatch):
    import koopmpc._memory

    bomb = tmp_path / "bomb.npz"
    np.savez_compressed(bomb, y_0=np.zeros(2**20))  # 8 MiB of zeros in a few KiB
    assert bomb.stat().st_size < 2**15
    monkeypatch.setattr(koopmpc._memory, "available_bytes", lambda: 2**20)  # a machine with 1 MiB free
    with pytest.raises(ModelFileError, match="declares 8 MiB of content, more than the memory available"):
        Dataset.load(bomb)
