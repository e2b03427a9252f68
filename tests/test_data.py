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
