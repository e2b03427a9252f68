"""KoopmanController's model check and internal-model estimation, against known truth.

A known linear plant ``x+ = A x + B u``, ``y = x`` with two decoupled modes; a "reduced" model
that keeps only the first coordinate (its lift reads ``y_1``, its output map misses ``y_2``
entirely) and whose gain is 1.5 times too small in its one direction. Its unexplained share of
the outputs' variance is computed independently here; the controller must detect it, say so
(warning, :attr:`KoopmanController.check`), and still drive the plant to a reachable target
without offset. A model of the whole state is not flagged and keeps the filter.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from koopmpc import KoopmanModel
from koopmpc.control import InputMap, KoopmanController
from koopmpc.control.model_check import LIFT_UNEXPLAINED_MAX, ModelCheck
from koopmpc.data import Dataset
from koopmpc.errors import NumericalWarning
from koopmpc.estimation.noise import noise_model
from koopmpc.observables import Identity, Projected

A = np.diag([0.9, 0.5])
B = np.array([[0.1], [0.3]])  # steady-state gains 1.0 and 0.6
GAIN_ERROR = 1.5  # the reduced model's gain is this much too small
BOUNDS = InputMap.box([0.0], [1.0])


def recording(seed: int = 0, steps: int = 3000, noise: float = 0.01) -> Dataset:
    rng = np.random.default_rng(seed)
    u = np.repeat(rng.uniform(0.0, 1.0, (steps // 20, 1)), 20, axis=0)
    x, Y = np.zeros(2), []
    for t in range(u.shape[0]):
        Y.append(x + noise * rng.standard_normal(2))
        x = A @ x + B @ u[t]
    return Dataset(np.array(Y), u, 0.1)


def reduced_model() -> KoopmanModel:
    obs = Projected(Identity(), np.array([[1.0, 0.0]]))
    return KoopmanModel([[0.9]], [[0.1 / GAIN_ERROR]], [[1.0], [0.0]], dt=0.1, observables=obs)


def full_model() -> KoopmanModel:
    return KoopmanModel(A, B, np.eye(2), dt=0.1, observables=Identity())


def test_unexplained_fraction_is_the_share_of_output_variance_the_lift_misses():
    data = recording()
    Y = data.episodes[0].y
    nm = noise_model(reduced_model(), data)
    # independently: the lift is y_1 and C z = [y_1, 0], so the whole of y_2 is unreconstructed
    expected = np.mean(Y[:, 1] ** 2) / 2 / np.mean(np.var(Y, axis=0))
    assert nm.unexplained_fraction == pytest.approx(expected, rel=2e-3)  # (the last sample pairs no snapshot)
    assert noise_model(full_model(), data).unexplained_fraction == pytest.approx(0.0, abs=1e-12)


def test_inconsistent_lift_is_detected_and_the_loop_reaches_a_reachable_target():
    data = recording()
    with pytest.warns(NumericalWarning, match="unreconstructed"):
        ctrl = KoopmanController(reduced_model(), data, input_map=BOUNDS, horizon=10, S=1e-2,
                                 marker_noise_mm=0.01)
    assert ctrl.check.estimation == "internal_model"
    assert ctrl.check.unexplained_fraction is not None and ctrl.check.unexplained_fraction > LIFT_UNEXPLAINED_MAX
    u_star = 0.55
    y_ref = np.linalg.solve(np.eye(2) - A, B[:, 0] * u_star)  # reachable by the constant command u*
    x = np.zeros(2)
    ctrl.reset(x[None, :], u_held=[0.0])
    errors = []
    for _ in range(600):
        u = ctrl.step(x, y_ref)
        assert BOUNDS.contains(u, tol=0.0)
        x = A @ x + B @ u
        errors.append(np.abs(x - y_ref).max())
    assert max(errors) < 2.0  # bounded throughout
    assert errors[-1] < 1e-4  # offset-free despite the 1.5x gain error and the missing output
    assert u == pytest.approx([u_star], abs=1e-4)


def test_consistent_model_keeps_the_filter_and_explicit_choices_are_kept():
    data = recording()
    with warnings.catch_warnings():
        warnings.simplefilter("error", NumericalWarning)  # no warning for a consistent model
        ctrl = KoopmanController(full_model(), data, input_map=BOUNDS, horizon=10, marker_noise_mm=0.01)
    assert ctrl.check == ModelCheck(ctrl.check.unexplained_fraction, "filter")
    forced = KoopmanController(full_model(), data, input_map=BOUNDS, horizon=10, estimation="internal_model")
    assert forced.check.estimation == "internal_model"
    # the internal model: process noise scaled to ~0 (the state follows the model), rate weight x10,
    # disturbance walk x3
    np.testing.assert_allclose(forced._arrays["process_noise"], ctrl._arrays["process_noise"] * 1e-8)
    np.testing.assert_allclose(forced.mpc.S, 10 * ctrl.mpc.S)
    assert forced._config["disturbance_noise"] == pytest.approx(3 * ctrl._config["disturbance_noise"])
    kept = KoopmanController(reduced_model(), data, input_map=BOUNDS, horizon=10, estimation="filter")
    assert kept.check.estimation == "filter"
    with pytest.raises(ValueError, match="estimation"):
        KoopmanController(full_model(), data, input_map=BOUNDS, estimation="guess")  # type: ignore[arg-type]


def test_internal_model_choice_survives_save_and_load(tmp_path):
    data = recording()
    with pytest.warns(NumericalWarning):
        ctrl = KoopmanController(reduced_model(), data, input_map=BOUNDS, horizon=10)
    back = KoopmanController.load(ctrl.save(tmp_path / "ctrl.npz"))
    assert back.check.estimation == "internal_model"
    np.testing.assert_array_equal(back.estimator.steady_state_gain, ctrl.estimator.steady_state_gain)
    np.testing.assert_array_equal(back.mpc.S, ctrl.mpc.S)
