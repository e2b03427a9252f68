"""The typed seams (koopmpc.protocols): the loop tells controllers apart by their members, never their signatures.

Stand-ins written here (a dead-beat law on an exact LTI plant, an estimator that delegates to the
library's filter) check that the loop calls each kind as its protocol says, with known results.
"""

from __future__ import annotations

import numpy as np
import pytest

from koopmpc import Identity, KoopmanModel
from koopmpc.control import LQR, MPC, InputMap, KoopmanController
from koopmpc.errors import KoopmpcError
from koopmpc.estimation import LiftedKalmanFilter
from koopmpc.loop import run_closed_loop
from koopmpc.protocols import RateAwareController, StateFeedback

DT = 0.1
A = np.array([[0.5]])
B = np.array([[1.0]])
C = np.array([[1.0]])


class ScalarPlant:
    """``x+ = 0.5 x + u``, ``y = x + bias`` (exact, noise-free)."""

    dt = DT

    def __init__(self, bias=0.0):
        self.bias = bias

    def reset(self):
        self.x = np.zeros(1)
        return self.x + self.bias

    def step(self, u):
        self.x = A @ self.x + B @ np.asarray(u, float)
        return self.x + self.bias

    def true_output(self):
        return self.x + self.bias


def _model():
    return KoopmanModel(A, B, C, DT, observables=Identity())


def _filter(**kwargs):
    return LiftedKalmanFilter(_model(), 1e-9, 1e-6, mode="steady_state", **kwargs)


def _offset_free():
    return _filter(disturbance="output", disturbance_noise=1e-6)  # a fast random walk: settles in a few samples


class DeadBeat:
    """``u = y_t - 0.5 z`` puts ``z+`` on the tracked output ``y_t = y_ref - d`` in one step."""

    def __init__(self):
        self.calls = []

    def step(self, z, y_ref, disturbance=None):
        self.calls.append(disturbance)
        target = y_ref if disturbance is None else y_ref - disturbance
        return target - 0.5 * z


class RateAware(DeadBeat):
    """A dead-beat law that records ``reset(u_prev=)``, as a rate-penalised MPC needs it."""

    def __init__(self):
        super().__init__()
        self.u_prev = None
        self.resets = []

    def reset(self, u_prev=None):
        self.resets.append(None if u_prev is None else np.array(u_prev))
        self.u_prev = u_prev


def test_library_classes_satisfy_the_runtime_protocols():
    model = _model()
    im = InputMap.box([-1.0], [1.0])
    mpc = MPC(model, 3, Q=1.0, R=0.01, input_map=im)
    lqr = LQR(model, Q=1.0, R=0.01)
    assert isinstance(mpc, StateFeedback) and isinstance(mpc, RateAwareController)
    assert isinstance(lqr, StateFeedback) and not isinstance(lqr, RateAwareController)
    assert not isinstance(lambda z, y_ref: z, StateFeedback)
    kc = KoopmanController(model, horizon=3, input_map=im, process_noise=1e-6, measurement_noise=1e-4)
    assert not isinstance(kc, RateAwareController)  # an output feedback: run_controller's kind


def test_state_feedback_gets_the_disturbance_as_keyword_and_removes_the_bias():
    ctrl = DeadBeat()
    res = run_closed_loop(ScalarPlant(bias=0.3), ctrl, _offset_free(), np.array([1.0]), 60)
    assert ctrl.calls[0] is not None and all(d is not None for d in ctrl.calls)
    np.testing.assert_allclose(res.y_true[-1], [1.0], atol=1e-6)  # y = x + 0.3 on target: offset-free
    np.testing.assert_allclose(res.disturbance_hat[-1], [0.3], atol=1e-6)


def test_plain_law_gets_the_shifted_reference():
    seen = []

    def law(z, y_ref):
        seen.append(np.array(y_ref))
        return y_ref - 0.5 * z

    res = run_closed_loop(ScalarPlant(bias=0.3), law, _offset_free(), np.array([1.0]), 60)
    np.testing.assert_allclose(seen[-1], [1.0 - 0.3], atol=1e-6)  # y_ref - d
    np.testing.assert_allclose(res.y_true[-1], [1.0], atol=1e-6)


def test_rate_aware_controller_is_told_the_held_input_once_before_the_first_step():
    ctrl = RateAware()
    run_closed_loop(ScalarPlant(), ctrl, _filter(), np.array([1.0]), 5, u0=np.array([0.25]))
    assert len(ctrl.resets) == 1
    np.testing.assert_array_equal(ctrl.resets[0], [0.25])
    plain = DeadBeat()
    run_closed_loop(ScalarPlant(), plain, _filter(), np.array([1.0]), 5)  # no reset member: not called
    assert len(plain.calls) == 5


class DelegatingEstimator:
    """An estimator that is not a LiftedKalmanFilter: delegates and records ``warn``."""

    def __init__(self, kf):
        self.kf = kf
        self.warns = []

    model = property(lambda self: self.kf.model)
    history_length = property(lambda self: self.kf.history_length)
    input_history_length = property(lambda self: self.kf.input_history_length)
    z = property(lambda self: self.kf.z)
    disturbance = property(lambda self: self.kf.disturbance)
    disturbance_model = property(lambda self: self.kf.disturbance_model)

    def initialize_from_history(self, y_history, u_history=None, *, warn=True):
        self.warns.append(warn)
        return self.kf.initialize_from_history(y_history, u_history, warn=warn)

    def update(self, y, u=None):
        return self.kf.update(y, u)


def test_any_estimator_gets_warn_false_for_a_start_from_rest_and_true_with_a_history():
    est = DelegatingEstimator(_filter())
    res = run_closed_loop(ScalarPlant(), DeadBeat(), est, np.array([1.0]), 10)
    np.testing.assert_allclose(res.y[-1], [1.0], atol=1e-6)
    run_closed_loop(ScalarPlant(), DeadBeat(), est, np.array([1.0]), 3, y0_history=np.zeros((2, 1)))
    assert est.warns == [False, True]


def test_neither_a_state_feedback_nor_a_function_is_refused():
    with pytest.raises(KoopmpcError, match="controller must have a step"):
        run_closed_loop(ScalarPlant(), object(), _filter(), np.array([1.0]), 3)
