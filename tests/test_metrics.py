"""Tests of koopmpc.metrics.marker_error_mm (RMS over markers of the distance to a target).

Known truth: hand-computed distances (3-4-5 and 1-2-2 triangles), lost markers left out, and the
agreement with koopmpc.loop.LoopResult.marker_error_mm, the closed loop's copy of the same formula.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from koopmpc.errors import KoopmpcError
from koopmpc.loop import LoopResult
from koopmpc.metrics import marker_error_mm


def test_hand_computed_two_markers() -> None:
    # t = 0: marker 1 off by (3, 4, 0) -> 5 mm, marker 2 off by (1, 2, 2) -> 3 mm: sqrt((25 + 9) / 2)
    # t = 1: both on target -> 0
    target = np.array([10.0, 20.0, 30.0, -1.0, 0.0, 1.0])
    Y = np.array([target + np.array([3.0, 4.0, 0.0, 1.0, 2.0, 2.0]), target])
    e = marker_error_mm(Y, target)
    assert e.shape == (2,)
    assert e[0] == pytest.approx(np.sqrt(17.0), rel=1e-15)
    assert e[1] == 0.0


def test_lost_marker_is_left_out_and_none_seen_is_nan() -> None:
    target = np.zeros(6)
    Y = np.array([[3.0, 4.0, 0.0, np.nan, 0.0, 0.0],   # only marker 1 seen: 5 mm
                  [np.nan] * 6])                      # nothing seen
    e = marker_error_mm(Y, target)
    assert e[0] == pytest.approx(5.0, rel=1e-15)
    assert np.isnan(e[1])


def test_target_per_sample_and_coords_per_marker() -> None:
    Y = np.array([[1.0, 1.0], [0.0, 0.0]])
    ref = np.array([[0.0, 0.0], [3.0, 4.0]])
    # two scalar "markers": sqrt((1 + 1) / 2) = 1, then sqrt((9 + 16) / 2)
    np.testing.assert_allclose(marker_error_mm(Y, ref), [1.0, np.sqrt(12.5)], rtol=1e-15)
    # one 2-D marker: its Euclidean distance
    np.testing.assert_allclose(marker_error_mm(Y, ref, coords_per_marker=2), [np.sqrt(2.0), 5.0], rtol=1e-15)


def test_bad_arguments_name_the_argument() -> None:
    with pytest.raises(KoopmpcError, match="y_ref"):
        marker_error_mm(np.zeros((4, 6)), np.zeros(5))
    with pytest.raises(KoopmpcError, match="y_ref"):
        marker_error_mm(np.zeros((4, 6)), np.zeros((3, 6)))
    with pytest.raises(KoopmpcError, match="coords_per_marker"):
        marker_error_mm(np.zeros((4, 6)), np.zeros(6), coords_per_marker=4)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 6), st.integers(1, 5), st.integers(0, 2**32 - 1))
def test_equals_rms_of_euclidean_distances(n_markers: int, T: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    Y = rng.normal(size=(T, 3 * n_markers)) * 50.0
    target = rng.normal(size=3 * n_markers) * 50.0
    dist = np.linalg.norm((Y - target).reshape(T, n_markers, 3), axis=2)  # (T, markers), each a distance
    expected = np.sqrt(np.mean(dist**2, axis=1))
    np.testing.assert_allclose(marker_error_mm(Y, target), expected, rtol=1e-12)
    # the closed loop's method computes the same numbers
    result = LoopResult(t=np.arange(T) * 0.1, y=Y, u=np.zeros((T - 1, 1)), valves=np.zeros((T - 1, 1)), dt=0.1,
                        y_ref=np.broadcast_to(target, Y.shape))
    np.testing.assert_array_equal(result.marker_error_mm(Y), marker_error_mm(Y, target))
