"""KoopmanController (koopmpc.control.controller) against known truth.

Exact linear systems: the controller equals the filter + MPC it wraps, step for step; with a
reference preview it tracks a reachable trajectory exactly; a plant with valve play is driven
to its target exactly when the play is modelled; the saved configuration round-trips; bounds
and rate limits hold for any targets, noise and lost readings (hypothesis).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from koopmpc import KoopmanModel
from koopmpc.control import MPC, InputMap, KoopmanController
from koopmpc.errors import KoopmpcError, ModelFileError
from koopmpc.estimation import LiftedKalmanFilter
from koopmpc.observables import Delays, Identity

A = np.array([[0.9, 0.1], [0.0, 0.8]])
B = np.array([[0.5, 0.0], [0.1, 0.4]])
BOX = InputMap.box([-5.0, -5.0], [5.0, 5.0])


def model() -> KoopmanModel:
    return KoopmanModel(A, B, np.eye(2), dt=0.1, observables=Identity())


def make(**kw) -> KoopmanController:
    options = {"input_map": BOX, "horizon": 12, "R": 1e-2, "S": 1e-2, "process_noise": 1e-4, "marker_noise_mm": 0.1,
               "disturbance_noise": 1e-3}
    options.update(kw)
    return KoopmanController(model(), **options)


def test_equals_the_hand_assembled_filter_and_mpc_step_for_step():
    rng = np.random.default_rng(0)
    ctrl = make(du_max=0.5)
    kf = LiftedKalmanFilter(model(), 1e-4 * np.eye(2), np.full(2, 0.01), disturbance="output",
                            disturbance_noise=1e-3, mode="steady_state")
    mpc = MPC(model(), 12, 1.0, 1e-2, input_map=BOX, S=1e-2, du_max=0.5)
    x, u = np.array([0.2, -0.1]), np.zeros(2)
    hist = x[None, :]
    ctrl.reset(hist, u_held=u)
    kf.initialize_from_history(hist, u[None, :])
    mpc.reset(u_prev=u)
    y_ref = np.array([1.5, -0.5])
    for k in range(60):
        x = A @ x + B @ u + np.array([0.05, -0.02])  # an unmodelled input offset
        y = x + 0.05 * rng.standard_normal(2)
        if k % 7 == 3:
            y[rng.integers(2)] = np.nan  # a lost reading
        z = kf.update(y, u)
        u_hand = mpc.step(z, y_ref, disturbance=kf.disturbance)
        u = ctrl.step(y, y_ref)
        np.testing.assert_allclose(u, u_hand, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ctrl.status.estimate, z, atol=1e-12)
        np.testing.assert_allclose(ctrl.status.disturbance, kf.disturbance, atol=1e-12)
    assert ctrl.status.success and ctrl.status.fallback is None


def reference(t: float) -> np.ndarray:
    return np.array([1.0 + 0.5 * np.sin(t), 1.0 + 0.5 * np.cos(0.7 * t)])


@pytest.mark.parametrize("kind", ["callable", "array", "short array"])
def test_preview_tracks_a_reachable_trajectory_exactly(kind):
    ctrl = make(horizon=20, process_noise=1e-8, R=0.0, S=1e-7, marker_noise_mm=1e-3)
    x = np.zeros(2)
    ctrl.reset(x[None, :], u_held=[0.0, 0.0])
    x = A @ x  # the first sample after the reset, zero input held
    errors = []
    for k in range(1, 200):
        if kind == "callable":
            y_ref = reference
        else:
            rows = 20 if kind == "array" else 8  # fewer rows are extended with the last
            y_ref = np.array([reference((k + j) * 0.1) for j in range(1, rows + 1)])
        u = ctrl.step(x, y_ref)
        x = A @ x + B @ u
        errors.append(np.abs(x - reference((k + 1) * 0.1)).max())
    tol = 1e-6 if kind != "short array" else 5e-2
    assert max(errors[80:]) < tol


def test_default_command_weight_leaves_a_ramp_on_an_integrator_unbiased():
    """``x+ = x + 0.1 u``: the only steady-state input is 0, the ramp ``y = 0.5 t`` needs ``u = 0.5``.

    A command weight pulls the plan toward the model's steady-state input and leaves a lag; the
    default (R = 0, the rate weight alone) follows the ramp exactly after the transient.
    """
    im = InputMap.box([-5.0], [5.0])
    integrator = KoopmanModel(np.ones((1, 1)), np.full((1, 1), 0.1), np.eye(1), dt=0.1, observables=Identity())

    def run(**kw) -> tuple[float, float]:
        ctrl = KoopmanController(integrator, input_map=im, horizon=20, S=1e-4, process_noise=1e-8,
                                 marker_noise_mm=1e-3, **kw)
        x = np.zeros(1)
        ctrl.reset(x[None, :], u_held=[0.0])
        errors = []
        for k in range(1, 150):
            u = ctrl.step(x, lambda t: np.array([0.5 * t]))
            x = x + 0.1 * u
            errors.append(abs(x[0] - 0.5 * (k + 1) * 0.1))
        return max(errors[80:]), float(u[0])

    err, u = run()
    assert err < 1e-8 and u == pytest.approx(0.5, abs=1e-8)
    err_weighted, _ = run(R=1.0)
    assert err_weighted > 0.05  # the steady-state input 0 it is pulled toward is not the ramp's 0.5


class PlayPlant:
    """``x+ = A x + B e`` where the effective input ``e`` follows the command through a play of +-w."""

    def __init__(self, w: float) -> None:
        self.w, self.x, self.e = w, np.zeros(2), np.zeros(2)

    def step(self, u: np.ndarray) -> np.ndarray:
        self.e = np.minimum(np.maximum(self.e, u - self.w), u + self.w)
        self.x = A @ self.x + B @ self.e
        return self.x.copy()


@pytest.mark.parametrize("play_model", [True, False])
def test_valve_play_inverted_in_the_command(play_model):
    plant, target = PlayPlant(0.3), np.array([1.5, 1.0])
    ctrl = make(process_noise=1e-8, marker_noise_mm=1e-3, R=0.0, S=1e-1, offset_free=False,
                valve_play=0.3 if play_model else 0.0)
    ctrl.reset(np.zeros((1, 2)), u_held=[0.0, 0.0])
    y = plant.step(np.zeros(2))
    for _ in range(300):
        u = ctrl.step(y, target)
        y = plant.step(u)
        if play_model:  # the controller's play model follows the plant's exactly
            np.testing.assert_allclose(ctrl._e, plant.e, atol=1e-12)
    err = np.abs(y - target).max()
    assert (err < 1e-6) if play_model else (err > 1e-3)


def test_saved_configuration_round_trips(tmp_path):
    rng = np.random.default_rng(3)
    ctrl = make(du_max=[0.3, 0.4], valve_play=0.05, rest_output=[0.0, np.nan], terminal_cost="lqr")
    path = ctrl.save(tmp_path / "ctrl.npz")
    assert (tmp_path / "ctrl.model.npz").is_file()
    again = KoopmanController.load(path)
    np.testing.assert_array_equal(again.mpc.Q, ctrl.mpc.Q)
    np.testing.assert_array_equal(again.mpc.S, ctrl.mpc.S)
    np.testing.assert_array_equal(again.mpc.du_max, ctrl.mpc.du_max)
    np.testing.assert_array_equal(again.estimator.steady_state_gain, ctrl.estimator.steady_state_gain)
    np.testing.assert_array_equal(again.estimator.rest_output, ctrl.estimator.rest_output)
    assert again.valve_play == ctrl.valve_play and again.horizon == ctrl.horizon
    for c in (ctrl, again):
        c.reset(np.array([[0.1, np.nan]]), u_held=[0.0, 0.0])
    for _ in range(20):
        y, y_ref = rng.normal(size=2), rng.normal(size=2)
        np.testing.assert_array_equal(again.step(y, y_ref), ctrl.step(y, y_ref))
    (tmp_path / "junk.npz").write_bytes(b"not a file")
    with pytest.raises(ModelFileError):
        KoopmanController.load(tmp_path / "junk.npz")


@settings(max_examples=25, deadline=None)
@given(
    targets=st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=1, max_size=4),
    noise=st.floats(0.0, 2.0),
    lost=st.floats(0.0, 1.0),
    play=st.sampled_from([0.0, 0.05]),
    seed=st.integers(0, 1000),
)
def test_bounds_and_rate_limits_hold_for_any_target_noise_and_lost_markers(targets, noise, lost, play, seed):
    rng = np.random.default_rng(seed)
    im = InputMap.box([0.0, 0.0], [1.0, 1.0])
    du = np.array([0.05, 0.2])
    ctrl = KoopmanController(model(), input_map=im, horizon=8, R=1e-3, S=0.0, du_max=du, process_noise=1e-3,
                             valve_play=play)
    ctrl.reset(np.zeros((1, 2)), u_held=[0.5, 0.5])
    u_prev, x = ctrl.u, np.zeros(2)
    for k in range(40):
        y = x + noise * rng.standard_normal(2)
        y[rng.random(2) < lost] = np.nan
        u = ctrl.step(y, np.array(targets[k % len(targets)]))
        assert np.all(u >= 0.0) and np.all(u <= 1.0)
        if not play:  # with a play model the limits bind the effective duty, not the command
            assert np.all(np.abs(u - u_prev) <= du + 1e-12)
        u_prev, x = u, A @ x + B @ u


def test_delay_model_history_is_padded_and_lost_channels_take_the_rest_pose():
    m = KoopmanModel(0.5 * np.eye(6), np.full((6, 1), 0.1), np.hstack([np.eye(2), np.zeros((2, 4))]), dt=1.0,
                     observables=Delays(2))
    ctrl = KoopmanController(m, input_map=InputMap.box([0.0], [1.0]), horizon=3, process_noise=1e-6,
                             rest_output=[9.0, 8.0])
    ctrl.reset(np.array([[1.0, np.nan], [2.0, np.nan]]))  # 2 of 3 rows; channel 1 never seen
    np.testing.assert_allclose(ctrl.estimator.z, [2.0, 8.0, 1.0, 8.0, 1.0, 8.0])
    np.testing.assert_allclose(ctrl.u, [0.0])


def test_errors_name_the_argument():
    with pytest.raises(KoopmpcError, match="data"):
        KoopmanController(model(), input_map=BOX)
    with pytest.raises(KoopmpcError, match="input_map"):
        KoopmanController(model(), input_map=None, process_noise=1e-3)  # type: ignore[arg-type]
    ctrl = make()
    with pytest.raises(KoopmpcError, match="reset"):
        ctrl.step(np.zeros(2), np.zeros(2))
    ctrl.reset(np.zeros(2))
    with pytest.raises(KoopmpcError, match="y_ref"):
        ctrl.step(np.zeros(2), np.zeros((3, 5)))
    with pytest.raises(KoopmpcError, match="u_held"):
        ctrl.reset(np.zeros(2), u_held=[9.0, 0.0])
