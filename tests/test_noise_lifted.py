"""The process noise a reduced model inherits from its lifting, and the filter's measurement noise, against known truth.

A known linear system with full-state output ``y_{t+1} = A y_t + B u_t + w_t`` lifted by
``Identity`` is exact in its lifting: the least-squares one-step predictor of the lifting
recovers ``A, B`` and leaves ``w``. A "reduced" model reads ``x = L y`` (``Projected``) with
dynamics of its own (deliberately wrong); read through its lift (``consistency=None``) its
process noise must be ``L Sigma L^T`` with ``Sigma`` the sample covariance of ``w``, whatever
its dynamics, and zero for noise-free data, while its own one-step residual holds the
truncation's error. An exact reduction (one block of a block-diagonal system, the other block
alone driven by noise) given a wrong lift: the reading its dynamics explain best is the kept
block itself, so its process noise is zero.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from koopmpc import KoopmanModel
from koopmpc.control import InputMap, KoopmanController
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError
from koopmpc.estimation import NoiseModel, estimate_lifted_process_noise, estimate_process_noise, noise_model
from koopmpc.observables import Identity, Projected

A = np.array([[0.9, 0.2, 0.0, 0.0], [-0.2, 0.9, 0.0, 0.0], [0.0, 0.0, 0.5, 0.1], [0.0, 0.0, 0.0, 0.3]])
B = np.array([[0.1, 0.0], [0.0, 0.2], [0.3, 0.1], [0.0, 0.4]])
L = np.array([[1.0, 0.5, 0.0, -0.2], [0.0, 1.0, 0.3, 0.0]])


def simulate(steps: int, noise_std: np.ndarray | float, seed: int = 0) -> tuple[Dataset, np.ndarray]:
    """Data of the known system and the process noise that drove it (``w_t`` for the pairs ``t, t+1``)."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(-1.0, 1.0, (steps, 2))
    w = rng.standard_normal((steps, 4)) * noise_std
    y = np.zeros((steps, 4))
    for t in range(steps - 1):
        y[t + 1] = A @ y[t] + B @ u[t] + w[t]
    return Dataset(y, u, 0.1), w[: steps - 1]


def reduced(L_: np.ndarray = L, A_r: np.ndarray | None = None) -> KoopmanModel:
    r = L_.shape[0]
    A_r = 0.7 * np.eye(r) if A_r is None else A_r
    return KoopmanModel(A_r, L_ @ B, np.linalg.pinv(L_), dt=0.1, observables=Projected(Identity(), L_))


def test_noise_free_data_give_zero_lifted_process_noise_but_a_nonzero_own_residual():
    data, _ = simulate(400, 0.0)
    model = reduced()
    assert np.trace(estimate_process_noise(model, data)) > 1e-3  # its own (wrong) dynamics leave a residual
    np.testing.assert_allclose(estimate_lifted_process_noise(model, data), 0.0, atol=1e-12)
    np.testing.assert_allclose(noise_model(model, data).process_noise, 0.0, atol=1e-12)


def test_the_filter_from_data_uses_the_same_process_noise_rule():
    """``LiftedKalmanFilter.from_data`` of a reduced model takes what its lifting cannot predict (zero for
    noise-free data), of a full model its own residual: the rule ``noise_model`` applies."""
    from koopmpc.estimation import LiftedKalmanFilter, model_process_noise

    data, _ = simulate(400, 0.0)
    model = reduced()
    kf = LiftedKalmanFilter.from_data(model, data, mode="steady_state")
    np.testing.assert_allclose(kf.steady_state_gain, 0.0, atol=1e-9)  # no process noise: the model is trusted
    own = LiftedKalmanFilter(model, estimate_process_noise(model, data), 1e-2, mode="steady_state")
    assert np.abs(own.steady_state_gain).max() > 1e-2  # (with its own residual as process noise it is not)
    np.testing.assert_array_equal(model_process_noise(model, data), noise_model(model, data).process_noise)
    full = KoopmanModel(A, B, np.eye(4), dt=0.1, observables=Identity())
    noisy, _ = simulate(400, 0.1, seed=3)
    np.testing.assert_array_equal(model_process_noise(full, noisy), estimate_process_noise(full, noisy))


def test_lifted_process_noise_is_the_projected_noise_covariance():
    std = np.array([0.3, 0.1, 0.2, 0.05])
    data, w = simulate(20000, std)
    model = reduced()
    Q = estimate_lifted_process_noise(model, data, consistency=None)
    # the least-squares residual is w minus its projection on the 6 regressors: relative bias ~6/K
    np.testing.assert_allclose(Q, L @ (w.T @ w / w.shape[0]) @ L.T, rtol=2e-3, atol=1e-5)
    # and exactly the reference least-squares residual (numpy's solver on the stacked matrices)
    y, u = data.episodes[0].y, data.episodes[0].u
    R = np.hstack([y[:-1], u[:-1]])
    W = np.linalg.lstsq(R, y[1:], rcond=None)[0]
    E = (y[1:] - R @ W) @ L.T
    np.testing.assert_allclose(Q, E.T @ E / E.shape[0], rtol=1e-9, atol=1e-14)
    # the full model's own residual is unchanged (its lifting is its state)
    full = KoopmanModel(A, B, np.eye(4), dt=0.1, observables=Identity())
    np.testing.assert_allclose(noise_model(full, data).process_noise, w.T @ w / w.shape[0], rtol=1e-12)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 4))
def test_lifted_process_noise_does_not_depend_on_the_reduced_dynamics(seed, r):
    data, _ = simulate(300, 0.1, seed=seed % 1000)
    rng = np.random.default_rng(seed)
    L_ = rng.standard_normal((r, 4))
    Q1 = estimate_lifted_process_noise(reduced(L_, 0.5 * np.eye(r)), data, consistency=None)
    Q2 = estimate_lifted_process_noise(reduced(L_, rng.uniform(-0.9, 0.9, (r, r))), data, consistency=None)
    np.testing.assert_allclose(Q1, Q2, rtol=1e-12, atol=1e-15)
    assert Q1.shape == (r, r) and np.all(np.linalg.eigvalsh(Q1) >= -1e-12)


def test_lost_readings_drop_their_pairs():
    data, _ = simulate(2000, 0.1, seed=3)
    y = data.episodes[0].y.copy()
    y[500, 2] = np.nan
    lost = Dataset(y, data.episodes[0].u, 0.1)
    Q = estimate_lifted_process_noise(reduced(), lost, consistency=None)
    keep = np.ones(y.shape[0] - 1, bool)
    keep[[499, 500]] = False  # the pairs that touch sample 500
    R = np.hstack([y[:-1], data.episodes[0].u[:-1]])[keep]
    Yn = y[1:][keep]
    E = (Yn - R @ np.linalg.lstsq(R, Yn, rcond=None)[0]) @ L.T
    np.testing.assert_allclose(Q, E.T @ E / E.shape[0], rtol=1e-9)


def test_the_consistent_reading_of_an_exact_reduction_carries_none_of_the_dropped_states_noise():
    A2 = np.array([[0.6, 0.0, 0.0, 0.0], [0.1, 0.7, 0.0, 0.0], [0.0, 0.0, 0.5, 0.2], [0.0, 0.0, -0.2, 0.4]])
    B2 = np.array([[0.5, 0.1], [0.2, 0.4], [0.3, 0.0], [0.0, 0.3]])  # the kept block's B (rows 0-1) has rank 2
    rng = np.random.default_rng(4)
    u = rng.uniform(-1.0, 1.0, (3000, 2))
    y = np.zeros((3000, 4))
    for t in range(2999):  # only the dropped block (states 2-3) is driven by noise
        y[t + 1] = A2 @ y[t] + B2 @ u[t] + np.r_[0.0, 0.0, 0.2 * rng.standard_normal(2)]
    data = Dataset(y, u, 0.1)
    wrong = np.array([[1.0, 0.0, 0.3, 0.1], [0.0, 1.0, -0.2, 0.4]])  # reads the noisy block too
    model = KoopmanModel(A2[:2, :2], B2[:2], np.eye(4)[:, :2], dt=0.1, observables=Projected(Identity(), wrong))
    through_lift = estimate_lifted_process_noise(model, data, consistency=None)
    assert np.trace(through_lift) > 1e-3
    np.testing.assert_allclose(estimate_lifted_process_noise(model, data), 0.0, atol=1e-9)
    np.testing.assert_allclose(noise_model(model, data).process_noise, 0.0, atol=1e-9)


def test_lifted_process_noise_rejects_what_it_cannot_use():
    data, _ = simulate(50, 0.1)
    full = KoopmanModel(A, B, np.eye(4), dt=0.1, observables=Identity())
    with pytest.raises(KoopmpcError, match="Projected"):
        estimate_lifted_process_noise(full, data)
    with pytest.raises(KoopmpcError, match="Dataset"):
        estimate_lifted_process_noise(reduced(), data.episodes[0].y)
    with pytest.raises(KoopmpcError, match="inputs"):
        estimate_lifted_process_noise(reduced(), Dataset(data.episodes[0].y, data.episodes[0].u[:, :1], 0.1))


def test_reconstruction_variance_enters_the_measurement_noise_only_in_the_internal_model():
    model = KoopmanModel(0.9 * np.eye(2), np.full((2, 1), 0.1), np.eye(2), dt=0.1, observables=Identity())
    # output_variance 0: nothing judged, the filter; y_var 1 and 4 mm^2 unreconstructed: the internal model
    passes = NoiseModel(process_noise=1e-6 * np.eye(2), reconstruction_variance=np.array([0.0, 4.0]))
    fails = NoiseModel(process_noise=1e-6 * np.eye(2), reconstruction_variance=np.array([0.0, 4.0]),
                       reconstruction_rms_mm=float(np.sqrt(2.0)), output_variance=1.0)
    box = InputMap.box([0.0], [1.0])
    ctrl = KoopmanController(model, noise=passes, input_map=box, horizon=5)
    assert ctrl.check.estimation == "filter"
    np.testing.assert_allclose(np.diag(ctrl.estimator._R), [0.01, 0.01])
    forced = KoopmanController(model, noise=passes, input_map=box, horizon=5, reconstruction_noise=True)
    np.testing.assert_allclose(np.diag(forced.estimator._R), [0.01, 4.01])
    with pytest.warns(Warning, match="unreconstructed"):
        internal = KoopmanController(model, noise=fails, input_map=box, horizon=5)
    assert internal.check.estimation == "internal_model"
    np.testing.assert_allclose(np.diag(internal.estimator._R), [0.01, 4.01])
    with pytest.warns(Warning, match="unreconstructed"):
        off = KoopmanController(model, noise=fails, input_map=box, horizon=5, reconstruction_noise=False)
    np.testing.assert_allclose(np.diag(off.estimator._R), [0.01, 0.01])
