"""Closed-loop runs of the KoopmanController (koopmpc.experiments.closed_loop).

Against known truth: exact linear plants (the model is the plant up to an output bias), where
offset-free closed loop must reach the target exactly and open loop must keep the bias; the
estimators' start-up and lost-reading rules; and, marked ``sim``, a few seconds on the arm.
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from koopmpc.control import LQR, InputMap, KoopmanController
from koopmpc.data import Dataset
from koopmpc.estimation import LiftedKalmanFilter, NoiseModel, noise_model
from koopmpc.experiments.closed_loop import arm_controller, run_pose_controller
from koopmpc.loop import run_open_loop
from koopmpc.model import KoopmanModel
from koopmpc.observables import Delays, Identity, Projected
from koopmpc.plants import ArmSpec, Push

A = np.array([[0.8, 0.1], [0.0, 0.7]])
B = np.array([[0.5, 0.0], [0.1, 0.4]])
BOUNDS = InputMap.box([0.0, 0.0], [1.0, 1.0])


class LinearPlant:
    """``x+ = A x + B u``, measured ``y = x + bias``; starts at ``x = 0`` (rest)."""

    dt = 1.0 / 30.0

    def __init__(self, bias=(0.0, 0.0), noise: float = 0.0, dropout: float = 0.0, seed: int = 0) -> None:
        self.bias = np.asarray(bias, dtype=float)
        self.noise, self.dropout = noise, dropout
        self.rng = np.random.default_rng(seed)
        self.x = np.zeros(2)

    @property
    def markers_mm(self) -> np.ndarray:
        return self.x + self.bias

    def _measure(self) -> np.ndarray:
        y = self.markers_mm + self.noise * self.rng.standard_normal(2)
        y[self.rng.random(2) < self.dropout] = np.nan
        return y

    def reset(self) -> np.ndarray:
        self.x = np.zeros(2)
        return self._measure()

    def step(self, u) -> np.ndarray:
        self.x = A @ self.x + B @ np.asarray(u, dtype=float)
        return self._measure()


def linear_model() -> KoopmanModel:
    return KoopmanModel(A, B, np.eye(2), dt=1.0 / 30.0, observables=Identity())


TARGET = np.array([1.5, 1.0])  # reachable: u_ss = B^-1 (I - A) y = (0.6, 0.6) inside [0, 1]


def controller(offset_free: bool = True, **kw) -> KoopmanController:
    return KoopmanController(linear_model(), input_map=BOUNDS, horizon=15, R=1e-3, S=1e-3, process_noise=1e-6,
                             marker_noise_mm=0.01, disturbance_noise=1e-3, offset_free=offset_free, **kw)


def closed_loop(bias, seconds=6.0, offset_free=True, **plant_kw):
    return run_pose_controller(controller(offset_free), lambda: LinearPlant(bias, **plant_kw), TARGET, seconds)


def test_offset_free_closed_loop_removes_the_bias_that_open_loop_keeps():
    bias = np.array([0.3, -0.2])
    model = linear_model()
    # open loop: the LQR plan computed on the model from rest, played on the biased plant
    lqr = LQR(model, 1.0, 1e-3, input_map=BOUNDS)
    U = lqr.plan(np.zeros(2), TARGET, 180)
    ol = run_open_loop(LinearPlant(bias), U, input_map=BOUNDS)
    ol_error = np.abs(ol.y_true[-1] - TARGET)
    np.testing.assert_allclose(ol_error, np.abs(bias), atol=1e-3)  # the model reaches y_ref - bias exactly
    cl = closed_loop(bias)
    np.testing.assert_allclose(cl.y_true[-1], TARGET, atol=1e-4)
    assert cl.steady_state_error_mm < 1e-3
    assert cl.bound_violations == 0
    # the disturbance estimate converged to the bias
    np.testing.assert_allclose(cl.disturbance[-1], bias, atol=1e-4)


def test_without_offset_free_estimation_the_bias_stays():
    cl = closed_loop(np.array([0.3, -0.2]), offset_free=False)
    assert cl.steady_state_error_mm > 0.05


def test_offset_free_with_noise_and_lost_readings():
    cl = closed_loop(np.array([0.3, -0.2]), seconds=10.0, noise=0.01, dropout=0.2, seed=3)
    assert cl.steady_state_error_mm < 0.02
    assert cl.bound_violations == 0


@settings(max_examples=15, deadline=None)
@given(st.floats(-3.0, 6.0), st.floats(-3.0, 6.0))
def test_commands_stay_within_bounds_for_any_target(a, b):
    ctrl = KoopmanController(linear_model(), input_map=BOUNDS, horizon=10, R=1e-4, S=1e-4, process_noise=1e-6,
                             marker_noise_mm=0.01)
    run = run_pose_controller(ctrl, lambda: LinearPlant((0.5, 0.5)), np.array([a, b]), 1.0)
    assert run.bound_violations == 0
    assert np.all(run.u >= 0.0) and np.all(run.u <= 1.0)


def test_the_filter_starts_from_rest_and_d_at_the_reconstruction_error():
    P = np.array([[1.0, 1.0]]) / np.sqrt(2.0)  # a one-mode "reduction" of the 2-output Identity model
    model = KoopmanModel([[0.9]], [[0.1, 0.1]], P.T, dt=1.0, observables=Projected(Identity(), P))
    rest = np.array([2.0, -1.0])
    f = LiftedKalmanFilter(model, 1e-4, 0.01, rest_output=rest, disturbance="output", mode="steady_state")
    hist = np.array([[np.nan, 5.0], [np.nan, 3.0]])  # channel 0 never seen
    z = f.initialize_from_history(hist, np.zeros((1, 2)))
    y_filled = np.array([2.0, 3.0])
    np.testing.assert_allclose(z, P @ y_filled)
    np.testing.assert_allclose(f.disturbance, y_filled - model.C @ z)  # d0: what C z misses of y


def test_noise_model_of_an_exact_model():
    rng = np.random.default_rng(1)
    u = rng.uniform(0, 1, (300, 2))
    x = np.zeros((300, 2))
    for t in range(299):
        x[t + 1] = A @ x[t] + B @ u[t]
    nm = noise_model(linear_model(), Dataset(x, u, 1.0 / 30.0))
    np.testing.assert_allclose(nm.process_noise, 0.0, atol=1e-20)
    np.testing.assert_allclose(nm.reconstruction_variance, 0.0, atol=1e-20)
    # a one-mode projection cannot reconstruct both outputs: positive reconstruction variance
    P = np.array([[1.0, 0.0]])
    red = KoopmanModel([[0.8]], B[:1], P.T, dt=1.0 / 30.0, observables=Projected(Identity(), P))
    nm_red = noise_model(red, Dataset(x, u, 1.0 / 30.0))
    assert nm_red.reconstruction_variance[1] == pytest.approx(np.var(x[:-1, 1]), rel=1e-9)
    assert nm_red.reconstruction_variance[0] == pytest.approx(0.0, abs=1e-20)


@pytest.mark.parametrize("moving", [False, True])
def test_an_input_delay_lift_controls_a_plant_with_dead_time(moving):
    """``y+ = 0.9 y + 0.1 u_{t-1}`` (one sample of dead time) is exact in ``Delays(1, input_delays=2)``:
    the controller with the default weights reaches a constant target exactly and follows a
    sinusoid with preview to within 1e-4 (amplitude 0.3)."""
    import warnings

    from koopmpc import fit_hdmd
    from koopmpc.errors import NumericalWarning

    rng = np.random.default_rng(0)
    U = rng.uniform(-1.0, 1.0, (400, 1))
    Y = np.zeros((400, 1))
    for t in range(2, 400):
        Y[t] = 0.9 * Y[t - 1] + 0.1 * U[t - 2]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)  # y_t is exactly 0.9 y_{t-1} + 0.1 u_{t-2}: rank deficient
        model = fit_hdmd(Dataset(Y, U, 0.1), Delays(1, input_delays=2))
    ctrl = KoopmanController(model, input_map=InputMap.box([-5.0], [5.0]), horizon=15, S=1e-4, process_noise=1e-8,
                             marker_noise_mm=1e-3)
    ref = (lambda t: np.array([0.5 + 0.3 * np.sin(t)])) if moving else (lambda t: np.array([0.7]))
    ctrl.reset(np.zeros((2, 1)), np.zeros((2, 1)), u_held=[0.0])
    y, held = 0.0, [0.0, 0.0]
    errors = []
    for k in range(1, 200):
        y = 0.9 * y + 0.1 * held[-2]
        held.append(float(ctrl.step(np.array([y]), ref)[0]))
        errors.append(abs(y - ref(k * 0.1)[0]))
    assert max(errors[100:]) < (1e-4 if moving else 1e-9)


def test_arm_controller_uses_the_noise_model_and_the_valves_play():
    model = KoopmanModel(0.9 * np.eye(2), np.full((2, 3), 0.1), np.eye(2), dt=1.0 / 30.0, observables=Identity())
    nm = NoiseModel(process_noise=1e-6 * np.eye(2), reconstruction_variance=np.array([0.0, 4.0]))
    ctrl = arm_controller(model, nm)
    assert ctrl.valve_play == pytest.approx(0.04)
    np.testing.assert_allclose(np.diag(ctrl.estimator._R), [0.01, 0.01])  # the filter: marker noise only
    np.testing.assert_allclose(np.diag(arm_controller(model, nm, reconstruction_noise=True).estimator._R), [0.01, 4.01])
    assert arm_controller(model, nm, valve_play=0.0).valve_play == 0.0


def test_arm_spec_is_picklable_and_describes_the_arm():
    spec = ArmSpec.mismatched(seed=3, push=Push((0.1, 0.0, 0.0), 1.0, 0.5), overrides=(("valve_play", 0.0),))
    again = pickle.loads(pickle.dumps(spec))
    assert again == spec and again.label == "mismatched+push"
    params = spec.parameters()
    assert params.tip_mass_kg == pytest.approx(0.05) and params.muscle_gain_factor == pytest.approx(0.85)
    assert params.valve_play == 0.0
    assert ArmSpec().label == "nominal"
    assert Push(start_s=1.0, duration_s=0.5).active(1.2) and not Push(start_s=1.0, duration_s=0.5).active(1.6)


# ---------------------------------------------------------------------- on the simulated arm
@pytest.fixture(scope="module")
def arm_model():
    from koopmpc.datasets import paper_dataset
    from koopmpc.fit import fit_hdmd

    data = paper_dataset(60.0, marker_noise_mm=0.1, seed=5, progress=False)
    return fit_hdmd(data, Delays(2)), data


@pytest.mark.sim
def test_a_few_seconds_on_the_arm_stay_in_bounds_and_are_timed(arm_model):
    model, data = arm_model
    spec = ArmSpec(seed=2)
    rest = spec()
    rest.reset()
    y_ref = rest.markers_mm + np.tile([5.0, 0.0, 0.0], 15)
    run = run_pose_controller(arm_controller(model, data, rest_output=rest.markers_mm), spec, y_ref, 2.0)
    assert run.bound_violations == 0
    assert np.all(run.u >= 0.3) and np.all(run.u <= 0.85)
    assert np.all(np.isfinite(run.error_mm))
    assert run.step_time_ms["median"] > 0.0
    assert run.n_fallbacks == 0


@pytest.mark.sim
def test_a_push_moves_the_tip():
    from koopmpc.experiments.closed_loop import replay_open_loop

    U = np.full((30, 3), 0.3)
    still = replay_open_loop(U, ArmSpec(seed=1, dropout=0.0), np.zeros(45), warmup_steps=0)
    pushed = replay_open_loop(U, ArmSpec(seed=1, dropout=0.0, push=Push((0.2, 0.0, 0.0), 0.0)), np.zeros(45),
                              warmup_steps=0)
    np.testing.assert_allclose(still.y_true[0], pushed.y_true[0])
    assert pushed.y_true[-1, -3] - still.y_true[-1, -3] > 5.0  # the tip went along +x (mm)


def test_animation_writes_a_small_gif(tmp_path):
    from types import SimpleNamespace

    from koopmpc.plotting.animation import animate_runs

    t = np.arange(5) / 30.0
    y = np.tile(np.linspace(-500.0, -100.0, 45), (5, 1)) + t[:, None]
    run = SimpleNamespace(t=t, y_true=y, error_mm=np.linspace(5.0, 1.0, 5))
    path = animate_runs({"a": run, "b": run}, tmp_path / "x.gif", target=y[-1], frames=3)
    from PIL import Image

    with Image.open(path) as im:
        assert im.format == "GIF" and im.n_frames == 3
