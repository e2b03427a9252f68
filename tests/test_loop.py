"""Closed- and open-loop runs on exact linear plants written here; offset-free control end to end."""

from __future__ import annotations

import csv
from dataclasses import dataclass

import numpy as np
import pytest
import scipy.linalg

from koopmpc import Delays, Identity, KoopmanModel
from koopmpc.control import LQR, MPC, InputMap
from koopmpc.errors import KoopmpcError
from koopmpc.estimation import LiftedKalmanFilter
from koopmpc.loop import LoopResult, run_closed_loop, run_open_loop

DT = 0.1


class LinearPlant:
    """``x+ = A x + B (u + input_bias)``, ``y = C x + output_bias + noise``, markers lost at random.

    Takes the first ``m`` entries of what it receives (so a valve map's ``[u, 1 - u]`` works) and
    records every input it was given.
    """

    def __init__(self, A, B, C, *, noise=0.0, dropout=0.0, output_bias=None, input_bias=None, seed=0):
        self.A, self.B, self.C = np.asarray(A, float), np.asarray(B, float), np.asarray(C, float)
        self.dt = DT
        self.noise, self.dropout = noise, dropout
        p, m = self.C.shape[0], self.B.shape[1]
        self.output_bias = np.zeros(p) if output_bias is None else np.asarray(output_bias, float)
        self.input_bias = np.zeros(m) if input_bias is None else np.asarray(input_bias, float)
        self.rng = np.random.default_rng(seed)
        self.received: list[np.ndarray] = []

    def reset(self):
        self.x = np.zeros(self.A.shape[0])
        self.received = []
        return self._measure()

    def step(self, u):
        u = np.asarray(u, float)
        self.received.append(u.copy())
        self.x = self.A @ self.x + self.B @ (u[: self.B.shape[1]] + self.input_bias)
        return self._measure()

    def true_output(self):
        return self.C @ self.x + self.output_bias

    def _measure(self):
        y = self.true_output() + self.noise * self.rng.standard_normal(self.C.shape[0])
        y[self.rng.random(y.shape[0]) < self.dropout] = np.nan
        return y


@dataclass
class Status:
    calls: int = 0


class TargetLQR:
    """A textbook tracking LQR: ``u = u_ref - K (z - z_ref)``, ``(z_ref, u_ref)`` the steady state of
    ``y_ref - d``; written here independently of :mod:`koopmpc.control`."""

    def __init__(self, model, q=1.0, r=0.01):
        A, B, C = model.A, model.B, model.C
        self.A, self.B, self.C = A, B, C
        n, m = B.shape
        P = scipy.linalg.solve_discrete_are(A, B, q * C.T @ C + 1e-9 * np.eye(n), r * np.eye(m))
        self.K = np.linalg.solve(r * np.eye(m) + B.T @ P @ B, B.T @ P @ A)
        self.status = Status()

    def step(self, z, y_ref, disturbance=None):
        target = y_ref if disturbance is None else y_ref - disturbance
        n, m = self.B.shape
        M = np.block([[np.eye(n) - self.A, -self.B], [self.C, np.zeros((self.C.shape[0], m))]])
        sol, *_ = np.linalg.lstsq(M, np.concatenate([np.zeros(n), target]), rcond=None)
        z_ref, u_ref = sol[:n], sol[n:]
        self.status = Status(self.status.calls + 1)
        return u_ref - self.K @ (z - z_ref)


@pytest.fixture
def square_system():
    """n = p = m = 2 with identity observables: z = y."""
    A = np.array([[0.8, 0.1], [-0.2, 0.7]])
    B = np.array([[1.0, 0.2], [0.1, 0.5]])
    C = np.eye(2)
    model = KoopmanModel(A, B, C, DT, observables=Identity())
    return model


def _filter(model, **kwargs):
    return LiftedKalmanFilter(model, 1e-6, 1e-4, mode="steady_state", **kwargs)


# ---------------------------------------------------------------------- open loop
def test_open_loop_plays_sequence_like_the_model(square_system):
    model = square_system
    plant = LinearPlant(model.A, model.B, model.C)
    U = np.random.default_rng(0).normal(size=(30, 2))
    res = run_open_loop(plant, U, estimator=_filter(model))
    np.testing.assert_allclose(res.y, model.simulate(np.zeros(2), U), atol=1e-12)
    np.testing.assert_allclose(res.z_hat, res.y, atol=1e-9)  # exact model, noise-free data
    np.testing.assert_allclose(res.u, U)
    np.testing.assert_allclose(res.t, np.arange(31) * DT)
    assert res.y_ref is None and res.status == [None] * 30
    res2 = run_open_loop(plant, U)
    assert res2.z_hat is None
    np.testing.assert_allclose(res2.y, res.y)


# ---------------------------------------------------------------------- closed loop bookkeeping
def test_closed_loop_records_everything(square_system):
    model = square_system
    plant = LinearPlant(model.A, model.B, model.C, noise=0.01, dropout=0.2, seed=1)
    # the valve coupling [u, 1 - u] on a box around 0 (InputMap.valves itself keeps duty cycles in [0, 1])
    im = InputMap([-0.5, -0.5], [0.5, 0.5], plant_matrix=np.vstack([np.eye(2), -np.eye(2)]), plant_offset=[0, 0, 1, 1])
    ctrl = TargetLQR(model)
    steps = 40
    res = run_closed_loop(plant, ctrl, _filter(model), np.array([0.3, -0.2]), steps, input_map=im)
    assert res.t.shape == (steps + 1,)
    assert res.y.shape == res.y_true.shape == res.y_ref.shape == (steps + 1, 2)
    assert res.u.shape == (steps, 2) and res.valves.shape == (steps, 4)
    assert res.z_hat.shape == (steps + 1, 2) and res.disturbance_hat is None
    assert res.step_time_s.shape == (steps,) and np.all(res.step_time_s > 0)
    np.testing.assert_allclose(res.step_time_s, res.controller_time_s + res.estimator_time_s)
    assert np.isnan(res.y).any() and np.isfinite(res.z_hat).all()  # lost markers, finite estimates
    # the plant got the valve signals [u, 1 - u] of the (clipped) commands
    assert im.contains(res.u)
    np.testing.assert_allclose(np.array(plant.received), res.valves)
    np.testing.assert_allclose(res.valves, im.plant_inputs(res.u))
    # statuses are per-step copies
    assert [s.calls for s in res.status] == list(range(1, steps + 1))


def test_controller_sees_only_estimates(square_system):
    model = square_system
    seen = []

    def controller(z, y_ref):
        seen.append(np.array(z))
        return np.zeros(2)

    plant = LinearPlant(model.A, model.B, model.C, noise=0.05, dropout=0.3, seed=2)
    res = run_closed_loop(plant, controller, _filter(model), np.zeros(2), 20)
    np.testing.assert_array_equal(np.array(seen), res.z_hat[:-1])
    assert not np.array_equal(res.z_hat, res.y_true)  # the estimate is not the plant's state


def test_delay_model_time_alignment():
    """A second-order ARX plant is exactly a Delays(1) lifted model: with exact initialisation and
    noise-free data the filter's estimate equals ``[y_t, y_(t-1)]`` only if ``u_t`` and ``y_(t+1)``
    are paired as the contract says."""
    a1, a2, b = 1.2, -0.5, 0.7
    A = np.array([[a1, a2], [1.0, 0.0]])
    B = np.array([[b], [0.0]])
    model = KoopmanModel(A, B, np.array([[1.0, 0.0]]), DT, observables=Delays(1))
    plant = LinearPlant(A, B, model.C)
    rng = np.random.default_rng(3)

    def controller(z, y_ref):
        return rng.normal(size=1)

    res = run_closed_loop(plant, controller, _filter(model), np.zeros(1), 50, warmup_steps=0)
    y = res.y[:, 0]
    np.testing.assert_allclose(res.z_hat[1:], np.column_stack([y[1:], y[:-1]]), atol=1e-10)


def test_warmup_steps_run_before_recording(square_system):
    model = square_system
    plant = LinearPlant(model.A, model.B, model.C)
    res = run_closed_loop(plant, TargetLQR(model), _filter(model), np.ones(2), 10, warmup_steps=5,
                          u0=np.array([0.1, 0.0]))
    assert len(plant.received) == 15
    np.testing.assert_allclose(np.array(plant.received[:5]), np.tile([0.1, 0.0], (5, 1)))
    assert res.y.shape == (11, 2)


# ---------------------------------------------------------------------- references
def test_reference_forms(square_system):
    model = square_system
    steps = 12

    def run(ref):
        return run_closed_loop(LinearPlant(model.A, model.B, model.C), TargetLQR(model), _filter(model), ref, steps)

    moving = run(lambda t: np.array([np.sin(t), t]))
    np.testing.assert_allclose(moving.y_ref, np.column_stack([np.sin(moving.t), moving.t]))
    traj = np.arange(2 * steps, dtype=float).reshape(steps, 2)
    res = run(traj)
    np.testing.assert_allclose(res.y_ref[:-1], traj)
    np.testing.assert_allclose(res.y_ref[-1], traj[-1])
    with pytest.raises(KoopmpcError, match="y_ref"):
        run(np.zeros((5, 2)))
    with pytest.raises(KoopmpcError, match="y_ref"):
        run(np.zeros(3))


# ---------------------------------------------------------------------- offset-free control
@pytest.mark.parametrize("style", ["keyword", "shifted_reference", "library_lqr"])
def test_output_disturbance_removes_constant_bias(square_system, style):
    model = square_system
    y_ref = np.array([0.5, -0.3])
    bias = np.array([0.2, 0.1])
    if style == "keyword":
        controller = TargetLQR(model)
    elif style == "shifted_reference":  # no disturbance argument: the loop passes y_ref - d
        lqr = TargetLQR(model)

        def controller(z, r):
            return lqr.step(z, r)
    else:
        controller = LQR(model, Q=1.0, R=0.01)

    def final_error(disturbance):
        plant = LinearPlant(model.A, model.B, model.C, output_bias=bias)
        res = run_closed_loop(plant, controller, _filter(model, disturbance=disturbance), y_ref, 300)
        return np.abs(res.y_true[-1] - y_ref).max(), res

    biased, _ = final_error(None)
    offset_free, res = final_error("output")
    assert biased > 0.05  # without the disturbance model the bias stays
    assert offset_free < 1e-6
    np.testing.assert_allclose(res.disturbance_hat[-1], bias, atol=1e-6)
    assert res.disturbance_hat.shape == (301, 2)


def test_mpc_in_the_loop_is_offset_free_within_bounds(square_system):
    model = square_system
    im = InputMap.box([-2.0, -2.0], [2.0, 2.0])
    mpc = MPC(model, 10, Q=1.0, R=0.01, input_map=im)
    plant = LinearPlant(model.A, model.B, model.C, output_bias=[0.2, 0.1])
    y_ref = np.array([0.5, -0.3])
    res = run_closed_loop(plant, mpc, _filter(model, disturbance="output"), y_ref, 200)
    assert im.contains(res.u)
    assert np.abs(res.y_true[-1] - y_ref).max() < 1e-5
    assert len(res.status) == 200 and all(type(s) is type(mpc.status) for s in res.status)
    assert res.status[0] is not res.status[1]


def test_input_disturbance_removes_actuator_bias(square_system):
    model = square_system
    y_ref = np.array([0.5, -0.3])
    input_bias = np.array([0.1, -0.05])

    def final_error(disturbance):
        plant = LinearPlant(model.A, model.B, model.C, input_bias=input_bias)
        res = run_closed_loop(plant, TargetLQR(model), _filter(model, disturbance=disturbance), y_ref, 300)
        return np.abs(res.y_true[-1] - y_ref).max(), res

    biased, _ = final_error(None)
    offset_free, res = final_error("input")
    assert biased > 0.01
    assert offset_free < 1e-6
    np.testing.assert_allclose(res.disturbance_hat[-1], input_bias, atol=1e-6)


def test_offset_free_with_noise_and_lost_markers(square_system):
    model = square_system
    y_ref = np.array([0.5, -0.3])
    plant = LinearPlant(model.A, model.B, model.C, output_bias=[0.2, 0.1], noise=0.01, dropout=0.1, seed=4)
    kf = LiftedKalmanFilter(model, 1e-4, 1e-4, disturbance="output", mode="time_varying")
    res = run_closed_loop(plant, TargetLQR(model), kf, y_ref, 400)
    assert res.rms_error_mm(last_s=10.0, coords_per_marker=1) < 0.01  # noise level, bias of 0.2 gone


# ---------------------------------------------------------------------- result helpers
def _result(steps=20, p=6, seed=0):
    rng = np.random.default_rng(seed)
    return LoopResult(
        t=np.arange(steps + 1) * DT,
        y=rng.normal(size=(steps + 1, p)),
        u=rng.normal(size=(steps, 2)),
        valves=rng.normal(size=(steps, 4)),
        dt=DT,
        z_hat=rng.normal(size=(steps + 1, 3)),
        y_ref=np.zeros((steps + 1, p)),
        y_true=rng.normal(size=(steps + 1, p)),
        status=[Status(k) for k in range(steps)],
        step_time_s=np.full(steps, 1e-3),
        controller_time_s=np.full(steps, 6e-4),
        estimator_time_s=np.full(steps, 4e-4),
    )


def test_rms_error_over_markers():
    res = _result()
    last = res.y_true[-10:]  # last_s = 1.0 s = 10 samples
    per_marker = (last**2).reshape(10, 2, 3).sum(axis=2)  # two xyz markers
    assert res.rms_error_mm(last_s=1.0) == pytest.approx(np.sqrt(per_marker.mean()))
    measured = (res.y[-10:] ** 2).sum(axis=1).mean()
    assert res.rms_error_mm(last_s=1.0, y_true=res.y, coords_per_marker=1) == pytest.approx(
        np.sqrt(measured / 6)
    )
    res.y_true = None
    res.y[-1, :3] = np.nan  # a lost marker is skipped
    err = res.marker_error_mm()
    assert err[-1] == pytest.approx(np.sqrt((res.y[-1, 3:] ** 2).sum()))


def test_npz_and_csv_round_trip(tmp_path):
    res = _result()
    back = LoopResult.from_npz(res.to_npz(tmp_path / "run.npz"))
    for name in ("t", "y", "u", "valves", "z_hat", "y_ref", "y_true", "step_time_s"):
        np.testing.assert_array_equal(getattr(back, name), getattr(res, name))
    assert back.disturbance_hat is None and back.dt == DT
    assert back.status == [str(s) for s in res.status]
    path = res.to_csv(tmp_path / "run.csv")
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    assert len(rows) == res.t.shape[0] + 1
    header = rows[0]
    assert header[0] == "t_s" and "y0" in header and "u1" in header and "valve3" in header
    assert header[-1] == "status"
    assert rows[-1][header.index("u0")] == ""  # no command after the last sample
    assert float(rows[1][header.index("y5")]) == res.y[0, 5]
