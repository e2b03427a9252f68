"""Dataset generation from the arm: the paper's two regimes, caching, splits, helpers."""

from __future__ import annotations

import numpy as np
import pytest

from koopmpc import Dataset, KoopmpcError
from koopmpc.datasets import (
    paper_dataset,
    settled_pose,
    single_muscle_poses,
    step_response,
    train_verify_split,
)
from koopmpc.plants import ArmParameters, HelicalArm
from koopmpc.signals import gaussian_sum, random_steps

pytestmark = pytest.mark.sim
pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def small():
    return paper_dataset(20.0, seed=0, progress=False)


def test_paper_dataset_layout(small):
    assert isinstance(small, Dataset)
    assert small.n_episodes == 2 and small.n_samples == 600
    assert small.n_outputs == 45 and small.n_inputs == 3 and small.dt == pytest.approx(1 / 30)
    smooth, steps = (ep.u for ep in small.episodes)
    assert smooth.min() >= 0.3 and smooth.max() <= 0.85 and steps.min() >= 0.3 and steps.max() <= 0.85
    # first episode: the smooth Gaussian sum; second: piecewise-constant random steps
    assert np.abs(np.diff(smooth, axis=0)).max() < 0.05
    assert (np.diff(steps, axis=0) == 0).mean() > 0.9
    # both episodes start at rest (the arm is reset between them)
    y0, y1 = (ep.y[0] for ep in small.episodes)
    assert np.abs(y0 - y1).max() < 2.0  # marker noise 0.1 mm and a stationary supply draw


def test_paper_dataset_is_deterministic_and_reproduces_the_arm(small):
    again = paper_dataset(20.0, seed=0, progress=False)
    np.testing.assert_array_equal(again.y, small.y)
    other = paper_dataset(20.0, seed=1, progress=False)
    assert not np.array_equal(other.u, small.u)


def test_paper_dataset_cache(tmp_path, small):
    first = paper_dataset(20.0, seed=0, progress=False, cache_dir=tmp_path)
    files = list(tmp_path.glob("paper_dataset_*.npz"))
    assert len(files) == 1
    np.testing.assert_array_equal(first.y, small.y)
    # a second call reads the file (same arrays) instead of simulating
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("koopmpc.datasets.HelicalArm", None)  # simulating now would fail
        cached = paper_dataset(20.0, seed=0, progress=False, cache_dir=tmp_path)
    np.testing.assert_array_equal(cached.y, first.y)
    assert cached.n_episodes == 2
    # another parameter set is another file
    paper_dataset(20.0, seed=0, progress=False, cache_dir=tmp_path, params=ArmParameters.clean())
    paper_dataset(20.0, seed=0, progress=False, cache_dir=tmp_path, marker_noise_mm=0.0)
    assert len(list(tmp_path.glob("paper_dataset_*.npz"))) == 3
    # a corrupt cache file is replaced
    files[0].write_bytes(b"not an npz")
    repaired = paper_dataset(20.0, seed=0, progress=False, cache_dir=tmp_path)
    np.testing.assert_array_equal(repaired.y, first.y)


def test_train_verify_split_per_regime(small):
    train, verify = train_verify_split(small)
    assert train.n_episodes == 2 and verify.n_episodes == 2
    assert train.n_samples == verify.n_samples == 300
    for whole, a, b in zip(small.episodes, train.episodes, verify.episodes):
        np.testing.assert_array_equal(np.vstack([a.y, b.y]), whole.y)


def test_paper_dataset_rejects_bad_duration():
    with pytest.raises(KoopmpcError, match="duration_s"):
        paper_dataset(-1.0, progress=False)
    with pytest.raises(KoopmpcError, match="duration_s"):
        paper_dataset(0.05, progress=False)


def test_regime_signals_are_used():
    """The episodes' inputs are the signals module's, with seeds derived from the dataset seed."""
    from koopmpc.datasets import _derived_seeds

    data = paper_dataset(20.0, seed=4, progress=False, marker_noise_mm=0.0)
    smooth, steps = (ep.u for ep in data.episodes)
    g_seed, s_seed, _ = _derived_seeds(4, 3)
    np.testing.assert_array_equal(smooth, gaussian_sum(300, 3, seed=g_seed))
    np.testing.assert_array_equal(steps, random_steps(300, 3, seed=s_seed))


def test_step_response_helper():
    arm = HelicalArm(seed=0, marker_noise_mm=0.0, params=ArmParameters.clean())
    resp = step_response(arm, 0, after_s=4.0)
    assert resp.t_s.shape == (135,) and resp.tip_position_mm.shape == (135, 3)
    assert resp.y.shape == (135, 45) and resp.pressures_kpa.shape == (135, 3)
    assert resp.step_index == 15
    np.testing.assert_array_equal(resp.u[:15, 0], 0.3)
    np.testing.assert_array_equal(resp.u[15:, 0], 0.85)
    assert resp.pressures_kpa[-1, 0] == pytest.approx(200, abs=2)
    assert resp.overshoot > 0.3
    # release: hold the muscle at full first, then let go
    release = step_response(arm, 0, start=0.85, end=0.3, settle_s=5.0, after_s=4.0)
    assert release.overshoot > 0.3 and 1.5 < release.ringing_hz < 2.5
    with pytest.raises(KoopmpcError, match="muscle"):
        step_response(arm, 3)


def test_pose_helpers():
    arm = HelicalArm(seed=0, marker_noise_mm=0.0, params=ArmParameters.clean())
    poses = single_muscle_poses(arm, settle_s=4.0, include_all=False)
    assert list(poses) == ["rest", "muscle 0", "muscle 1", "muscle 2"]
    assert poses["rest"].markers_mm.shape == (45,)
    assert poses["rest"].tip_bend_deg < 2.0 and 40 < poses["muscle 1"].tip_bend_deg < 60
    pose = settled_pose(arm, [0.85, 0.3, 0.3], settle_s=4.0)
    np.testing.assert_allclose(pose.tip_position_mm, poses["muscle 0"].tip_position_mm, atol=1e-6)
