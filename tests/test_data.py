import numpy as np
import pytest
import scipy.io

from koopmpc import Dataset, KoopmpcError, ModelFileError


def make(T=20, p=3, m=2, seed=0):
    rng = np.random.default_rng(seed)
    return Dataset(rng.normal(size=(T, p)), rng.normal(size=(T, m)), dt=0.05)


def test_shapes_and_properties():
    d = make()
    assert (d.n_samples, d.n_outputs, d.n_inputs, d.n_episodes) == (20, 3, 2, 1)
    assert d.duration_s == pytest.approx(1.0)


def test_data_are_copied_and_read_only():
    y = np.zeros((5, 2))
    d = Dataset(y, np.zeros((5, 1)), 0.1)
    y[0, 0] = 7.0
    assert d.y[0, 0] == 0.0
    arr = next(d.iter_arrays())[0]
    with pytest.raises(ValueError):
        arr[0, 0] = 1.0


@pytest.mark.parametrize(
    "kwargs, word",
    [
        (dict(y=np.zeros((5, 2)), u=np.zeros((4, 1)), dt=0.1), "same number of samples"),
        (dict(y=np.zeros((5, 2)), u=np.zeros((5, 1)), dt=0.0), "dt"),
        (dict(y=np.zeros((5, 2)), u=np.zeros((5, 1)), dt=-1), "dt"),
        (dict(y=np.full((5, 2), np.inf), u=np.zeros((5, 1)), dt=0.1), "y contains infinite"),
        (dict(y=np.zeros((5, 2)), u=np.full((5, 1), np.nan), dt=0.1), "u contains NaN"),
        (dict(y=np.zeros((5, 2, 1)), u=np.zeros((5, 1)), dt=0.1), "y must have"),
        (dict(y=np.zeros((0, 2)), u=np.zeros((0, 1)), dt=0.1), "at least one sample"),
    ],
)
def test_bad_input_names_argument(kwargs, word):
    with pytest.raises(KoopmpcError, match=word):
        Dataset(**kwargs)


def test_nan_in_y_allowed():
    y = np.zeros((5, 2))
    y[2, 1] = np.nan
    d = Dataset(y, np.zeros((5, 1)), 0.1)
    assert d.missing_fraction == pytest.approx(0.1)


def test_concat_and_split_in_time_order():
    a, b = make(10, seed=1), make(30, seed=2)
    d = Dataset.concat([a, b])
    assert d.n_episodes == 2 and d.n_samples == 40
    first, rest = d.split(0.5)
    assert first.n_samples == 20 and rest.n_samples == 20
    np.testing.assert_array_equal(first.y, d.y[:20])
    np.testing.assert_array_equal(rest.y, d.y[20:])
    assert first.n_episodes == 2 and rest.n_episodes == 1  # the cut falls inside episode 2
    f2, r2 = d.split(0.5, per_episode=True)
    assert [e.n_samples for e in f2.episodes] == [5, 15]
    assert [e.n_samples for e in r2.episodes] == [5, 15]


def test_concat_rejects_mismatch():
    with pytest.raises(KoopmpcError, match="dt"):
        Dataset.concat([make(), Dataset(np.zeros((3, 3)), np.zeros((3, 2)), 0.1)])
    with pytest.raises(KoopmpcError, match="outputs"):
        Dataset.concat([make(), Dataset(np.zeros((3, 4)), np.zeros((3, 2)), 0.05)])


@pytest.mark.parametrize("fraction", [0.0, 1.0, -0.5, 2.0])
def test_split_rejects_bad_fraction(fraction):
    with pytest.raises(KoopmpcError, match="fraction"):
        make().split(fraction)


def test_npz_round_trip(tmp_path):
    d = Dataset.concat([make(seed=3), make(7, seed=4)])
    y = d.y
    path = d.save(tmp_path / "d.npz")
    back = Dataset.load(path)
    assert back.n_episodes == 2 and back.dt == d.dt
    np.testing.assert_array_equal(back.y, y)
    np.testing.assert_array_equal(back.u, d.u)


def test_load_rejects_garbage(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ModelFileError):
        Dataset.load(bad)
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(ModelFileError, match="not a koopmpc Dataset"):
        Dataset.load(other)
    with pytest.raises(ModelFileError, match="not a file"):
        Dataset.load(tmp_path / "missing.npz")


def test_csv_round_trip_with_episodes_and_nan(tmp_path):
    y = np.arange(12.0).reshape(6, 2)
    y[1, 0] = np.nan
    d = Dataset.concat([Dataset(y[:3], np.ones((3, 1)), 0.1), Dataset(y[3:], np.zeros((3, 1)), 0.1)])
    path = d.to_csv(tmp_path / "d.csv")
    back = Dataset.from_csv(
        path, output_columns=["y0", "y1"], input_columns=["u0"], time_column="t_s", episode_column="episode"
    )
    assert back.n_episodes == 2 and back.dt == pytest.approx(0.1)
    np.testing.assert_array_equal(back.y, d.y)
    with pytest.raises(KoopmpcError, match="not found"):
        Dataset.from_csv(path, output_columns=["nope"], input_columns=["u0"], dt=0.1)


def test_mat_cell_array_of_episodes(tmp_path):
    ys = np.empty((2,), dtype=object)
    us = np.empty((2,), dtype=object)
    ys[0], ys[1] = np.ones((4, 3)), np.zeros((6, 3))
    us[0], us[1] = np.ones((4, 1)), np.zeros((6, 1))
    path = tmp_path / "rec.mat"
    scipy.io.savemat(path, {"y": ys, "u": us, "dt": 1 / 30})
    d = Dataset.from_mat(path)
    assert d.n_episodes == 2 and d.n_samples == 10 and d.dt == pytest.approx(1 / 30)
    scipy.io.savemat(tmp_path / "one.mat", {"y": np.ones((5, 2)), "u": np.ones((5, 1))})
    with pytest.raises(KoopmpcError, match="dt"):
        Dataset.from_mat(tmp_path / "one.mat")
    assert Dataset.from_mat(tmp_path / "one.mat", dt=0.1).n_samples == 5


def test_csv_round_trip_is_exact_at_the_paper_rate(tmp_path):
    rng = np.random.default_rng(5)
    d = Dataset.concat([Dataset(rng.normal(size=(400, 2)) * 1e3, rng.uniform(size=(400, 1)), 1 / 30),
                        Dataset(rng.normal(size=(300, 2)), rng.uniform(size=(300, 1)), 1 / 30)])
    back = Dataset.from_csv(d.to_csv(tmp_path / "d.csv"), output_columns=["y0", "y1"], input_columns=["u0"],
                            time_column="t_s", episode_column="episode")
    assert back.dt == 1 / 30  # exactly, not 0.033333
    np.testing.assert_array_equal(back.y, d.y)
    np.testing.assert_array_equal(back.u, d.u)
    assert Dataset.concat([d, back]).n_episodes == 4
    # a hand-written time column (decimal steps) still gives its median step
    (tmp_path / "h.csv").write_text("t,y,u\n0.0,1,0\n0.1,2,0\n0.2,3,0\n0.3,4,0\n")
    assert Dataset.from_csv(tmp_path / "h.csv", output_columns=["y"], input_columns=["u"],
                            time_column="t").dt == pytest.approx(0.1)


def test_csv_duplicate_headers_and_bad_bytes_are_refused(tmp_path):
    (tmp_path / "dup.csv").write_text("y,y,u\n1,2,0\n3,4,0\n")
    with pytest.raises(ModelFileError, match=r"columns \['y'\] more than once"):
        Dataset.from_csv(tmp_path / "dup.csv", output_columns=["y"], input_columns=["u"], dt=0.1)
    (tmp_path / "latin1.csv").write_bytes("y,u\n1,0\n2,0\n# caf\u00e9\n".encode("latin-1"))
    with pytest.raises(ModelFileError, match="is not UTF-8 text"):
        Dataset.from_csv(tmp_path / "latin1.csv", output_columns=["y"], input_columns=["u"], dt=0.1)
    (tmp_path / "bom.csv").write_bytes(b"\xef\xbb\xbfy,u\n1,0\n2,0\n")  # a byte-order mark is fine
    assert Dataset.from_csv(tmp_path / "bom.csv", output_columns=["y"], input_columns=["u"], dt=0.1).n_samples == 2
    (tmp_path / "short.csv").write_text("y,u\n1,0\n2\n")
    with pytest.raises(ModelFileError, match="field 'u': row 3 is missing"):
        Dataset.from_csv(tmp_path / "short.csv", output_columns=["y"], input_columns=["u"], dt=0.1)
    with pytest.raises(KoopmpcError, match="unique"):
        Dataset(np.zeros((3, 2)), np.zeros((3, 1)), 0.1, output_names=["a", "a"]).to_csv(tmp_path / "x.csv")


def test_complex_input_is_refused_not_truncated():
    from koopmpc import KoopmanModel

    with pytest.raises(KoopmpcError, match="y must be real"):
        Dataset(np.ones((5, 2)) * (1 + 1j), np.zeros((5, 1)), 0.1)
    with pytest.raises(KoopmpcError, match="A must be real"):
        KoopmanModel(np.eye(2) * 0.5j, np.ones((2, 1)), np.eye(2), 0.1)
