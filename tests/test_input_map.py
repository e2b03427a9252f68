"""InputMap: bounds, projection, the valve coupling v = 1 - u, and maps to model inputs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from koopmpc.control import InputMap
from koopmpc.errors import KoopmpcError

finite = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False, allow_infinity=False)


def test_valves_plant_inputs_single_and_batched():
    im = InputMap.valves()
    assert im.n_variables == 3 and im.n_plant_inputs == 6
    np.testing.assert_array_equal(im.lower, [0.3] * 3)
    np.testing.assert_array_equal(im.upper, [0.85] * 3)
    u = np.array([0.5, 0.3, 0.85])
    np.testing.assert_allclose(im.plant_inputs(u), [0.5, 0.3, 0.85, 0.5, 0.7, 0.15])
    U = np.tile(u, (4, 1))
    out = im.plant_inputs(U)
    assert out.shape == (4, 6)
    np.testing.assert_allclose(out, np.tile(im.plant_inputs(u), (4, 1)))


@pytest.mark.parametrize(
    ("lower", "upper", "n_inputs", "expected_lower", "expected_upper"),
    [
        (0.0, 1.0, 2, [0.0, 0.0], [1.0, 1.0]),
        ([0.0, -1.0], 1.0, None, [0.0, -1.0], [1.0, 1.0]),
        (-2.0, [3.0, 4.0, 5.0], None, [-2.0] * 3, [3.0, 4.0, 5.0]),
        ([0.1], [0.2], 1, [0.1], [0.2]),
    ],
)
def test_box_broadcasting(lower, upper, n_inputs, expected_lower, expected_upper):
    im = InputMap.box(lower, upper, n_inputs=n_inputs)
    np.testing.assert_array_equal(im.lower, expected_lower)
    np.testing.assert_array_equal(im.upper, expected_upper)
    assert im.n_plant_inputs == im.n_variables
    u = np.linspace(-1, 1, im.n_variables)
    np.testing.assert_array_equal(im.plant_inputs(u), u)


def test_model_input_map_three_and_six():
    im = InputMap.valves()
    M, c = im.model_input_map(3)
    np.testing.assert_array_equal(M, np.eye(3))
    np.testing.assert_array_equal(c, np.zeros(3))
    M, c = im.model_input_map(6)
    np.testing.assert_array_equal(M, np.vstack([np.eye(3), -np.eye(3)]))
    np.testing.assert_array_equal(c, [0, 0, 0, 1, 1, 1])
    u = np.array([0.4, 0.6, 0.8])
    np.testing.assert_allclose(M @ u + c, im.plant_inputs(u))
    with pytest.raises(KoopmpcError, match="n_model_inputs"):
        im.model_input_map(4)


def test_project_and_contains():
    im = InputMap.valves()
    u = np.array([0.0, 0.5, 2.0])
    p = im.project(u)
    np.testing.assert_array_equal(p, [0.3, 0.5, 0.85])
    assert not im.contains(u)
    assert im.contains(p)
    assert im.contains(p + 1e-10)
    assert not im.contains(p + 1e-6)
    assert im.project(np.zeros((5, 3))).shape == (5, 3)


def test_bounds_are_read_only_copies():
    im = InputMap.box([0.0, 0.0], [1.0, 1.0])
    lo = im.lower
    lo[0] = 5.0
    assert im.lower[0] == 0.0


def test_repr_is_readable():
    assert repr(InputMap.valves()).startswith("InputMap.valves(n_variables=3")
    assert "n_variables=2" in repr(InputMap.box(0, 1, n_inputs=2))


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: InputMap.box([0.0, 1.0], [1.0, 0.5]), "lower must not exceed upper"),
        (lambda: InputMap.box(0.0, 1.0), "n_inputs"),
        (lambda: InputMap.box([0.0, np.nan], 1.0), "lower contains NaN"),
        (lambda: InputMap.box(0.0, [1.0, np.inf]), "upper contains infinite"),
        (lambda: InputMap.box([0.0, 0.0], [1.0, 1.0, 1.0]), r"upper must have shape \(2,\)"),
        (lambda: InputMap([0.0, 0.0], [1.0, 1.0, 1.0]), "lower and upper must have the same shape"),
        (lambda: InputMap.box([0.0, 0.0], [1.0, 1.0], n_inputs=3), r"lower must have shape \(3,\)"),
        (lambda: InputMap.valves(0), "n_muscles"),
        (lambda: InputMap.valves(lower=0.9, upper=0.2), "lower must not exceed upper"),
        (lambda: InputMap.valves().plant_inputs([0.5, 0.5]), "u must have 3 entries"),
        (lambda: InputMap.valves().project(np.zeros((2, 2))), "u must have 3 entries"),
        (lambda: InputMap([0.0], [1.0], plant_matrix=np.eye(2)), "plant_matrix"),
        (lambda: InputMap([0.0], [1.0], plant_offset=[0.0, 1.0]), "plant_offset"),
    ],
)
def test_bad_arguments_name_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call()


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(1, 6),
    data=st.data(),
)
def test_property_valve_coupling_and_projection(n, data):
    bounds = data.draw(arrays(float, (2, n), elements=st.floats(0.0, 1.0)))
    lower, upper = bounds.min(axis=0), bounds.max(axis=0)
    im = InputMap.valves(n, lower, upper)
    U = data.draw(arrays(float, (data.draw(st.integers(1, 5)), n), elements=finite))
    plant = im.plant_inputs(U)
    # inlet u and exhaust v are coupled exactly: u + v = 1
    np.testing.assert_allclose(plant[:, :n] + plant[:, n:], 1.0, atol=1e-12)
    np.testing.assert_array_equal(plant[:, :n], U)
    P = im.project(U)
    assert np.all(P >= lower) and np.all(P <= upper)
    assert im.contains(P, tol=0.0)
    # projection is idempotent and leaves points already inside untouched
    np.testing.assert_array_equal(im.project(P), P)
    inside = (U >= lower) & (U <= upper)
    np.testing.assert_array_equal(P[inside], U[inside])
