"""Inputs that used to be accepted silently: valve bounds outside [0, 1], u_ref outside the bounds,
unknown DAQP settings, a complex MPC state."""

from __future__ import annotations

import numpy as np
import pytest

from koopmpc import KoopmanModel, KoopmpcError
from koopmpc.control import MPC, InputMap


def _model():
    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    return KoopmanModel(A, np.array([[0.0], [1.0]]), np.eye(2), 0.1)


@pytest.mark.parametrize("lower, upper", [(-0.1, 0.85), (0.3, 1.2), ([0.3, -1.0], [0.85, 0.5])])
def test_valve_bounds_must_be_duty_cycles(lower, upper):
    n = np.size(lower)
    with pytest.raises(KoopmpcError, match=r"valve duty-cycle bounds must lie in \[0, 1\]"):
        InputMap.valves(n, lower, upper)
    assert InputMap.valves(2, 0.0, 1.0).plant_inputs([0.0, 1.0]).tolist() == [0.0, 1.0, 1.0, 0.0]


def test_u_ref_outside_the_bounds_is_refused():
    im = InputMap.box(0.0, 1.0, n_inputs=1)
    with pytest.raises(KoopmpcError, match=r"u_ref must lie within the input bounds: entry 0 is outside \[0, 1\]"):
        MPC(_model(), 5, 1.0, 0.1, input_map=im, u_ref=[1.5])
    assert MPC(_model(), 5, 1.0, 0.1, input_map=im, u_ref=[1.0]).horizon == 5


def test_unknown_daqp_settings_are_refused():
    pytest.importorskip("daqp")
    im = InputMap.box(0.0, 1.0, n_inputs=1)
    with pytest.raises(KoopmpcError, match=r"unknown DAQP settings \['primal_tolerance'\]"):
        MPC(_model(), 5, 1.0, 0.1, input_map=im, solver="daqp", solver_options={"primal_tolerance": 1e-9})
    MPC(_model(), 5, 1.0, 0.1, input_map=im, solver="daqp", solver_options={"dual_tol": 1e-10})


def test_complex_mpc_state_is_refused():
    mpc = MPC(_model(), 5, 1.0, 0.1, input_map=InputMap.box(0.0, 1.0, n_inputs=1))
    with pytest.raises(KoopmpcError, match="z must be real"):
        mpc.step(np.array([0.1 + 0.5j, 0.0]), np.zeros(2))
    u = mpc.step(np.array([0.1, 0.0]), np.zeros(2))
    assert u.shape == (1,) and 0.0 <= u[0] <= 1.0
