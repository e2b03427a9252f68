"""The paper's two input regimes: bounds, determinism, smoothness, hold times."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from koopmpc import KoopmpcError
from koopmpc.signals import gaussian_sum, random_steps

DT = 1 / 30


def test_gaussian_sum_shape_bounds_and_range():
    U = gaussian_sum(27000, 3, seed=0)
    assert U.shape == (27000, 3)
    # scaled so that every channel spans exactly the bounds
    np.testing.assert_allclose(U.min(axis=0), 0.3, atol=1e-12)
    np.testing.assert_allclose(U.max(axis=0), 0.85, atol=1e-12)
    # channels are different signals
    assert np.corrcoef(U.T)[0, 1] < 0.9


def test_gaussian_sum_is_smooth_and_slow():
    U = gaussian_sum(27000, 3, seed=1)
    # bumps of >= 1 s width: the input moves by well under 2% of its range per sample,
    # slowly compared with the arm's ~0.5 s ringing period
    assert np.abs(np.diff(U, axis=0)).max() < 0.02 * 0.55
    # and it is not nearly constant either
    assert U.std(axis=0).min() > 0.05


def test_random_steps_shape_bounds_and_holds():
    U = random_steps(9000, 3, hold_s=(2.0, 6.0), seed=0)
    assert U.shape == (9000, 3)
    assert U.min() >= 0.3 and U.max() <= 0.85
    for j in range(3):
        change = np.flatnonzero(np.diff(U[:, j]) != 0) + 1
        holds = np.diff(change) * DT
        assert holds.size > 10
        assert holds.min() >= 2.0 - DT and holds.max() <= 6.0 + DT
    # independent switching by default
    assert not np.array_equal(np.diff(U[:, 0]) != 0, np.diff(U[:, 1]) != 0)


def test_random_steps_synchronous():
    U = random_steps(3000, 3, seed=3, synchronous=True)
    moves = np.diff(U, axis=0) != 0
    np.testing.assert_array_equal(moves[:, 0], moves[:, 1])
    np.testing.assert_array_equal(moves[:, 0], moves[:, 2])


@pytest.mark.parametrize("make", [gaussian_sum, random_steps])
def test_determinism_per_seed(make):
    a, b, c = make(600, 3, seed=5), make(600, 3, seed=5), make(600, 3, seed=6)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


@pytest.mark.parametrize(
    ("call", "word"),
    [
        (lambda: gaussian_sum(0, 3), "T"),
        (lambda: gaussian_sum(100, 0), "m"),
        (lambda: gaussian_sum(100, 3, bounds=(0.8, 0.3)), "bounds"),
        (lambda: gaussian_sum(100, 3, width_s=(0.0, 1.0)), "width_s"),
        (lambda: gaussian_sum(100, 3, n_gaussians=0), "n_gaussians"),
        (lambda: random_steps(100, 3, hold_s=(3.0, 1.0)), "hold_s"),
        (lambda: random_steps(100, 3, bounds=(0.3, np.nan)), "bounds"),
        (lambda: random_steps(100, 3, seed=-1), "seed"),
        (lambda: random_steps(100, 3, dt=0.0), "dt"),
    ],
)
def test_bad_arguments(call, word):
    with pytest.raises(KoopmpcError, match=word):
        call()


bounds_strategy = st.tuples(
    st.floats(-10, 10, allow_nan=False), st.floats(1e-3, 10, allow_nan=False)
).map(lambda t: (t[0], t[0] + t[1]))


@settings(max_examples=40, deadline=None)
@given(T=st.integers(2, 1500), m=st.integers(1, 4), bounds=bounds_strategy, seed=st.integers(0, 2**32 - 1),
       n=st.integers(1, 200))
def test_gaussian_sum_respects_bounds(T, m, bounds, seed, n):
    U = gaussian_sum(T, m, n_gaussians=n, bounds=bounds, seed=seed)
    assert U.shape == (T, m) and np.isfinite(U).all()
    assert U.min() >= bounds[0] and U.max() <= bounds[1]


@settings(max_examples=40, deadline=None)
@given(T=st.integers(1, 1500), m=st.integers(1, 4), bounds=bounds_strategy, seed=st.integers(0, 2**32 - 1),
       lo=st.floats(0.01, 5.0), extra=st.floats(0.0, 5.0), sync=st.booleans())
def test_random_steps_respect_bounds(T, m, bounds, seed, lo, extra, sync):
    U = random_steps(T, m, bounds=bounds, hold_s=(lo, lo + extra), seed=seed, synchronous=sync)
    assert U.shape == (T, m) and np.isfinite(U).all()
    assert U.min() >= bounds[0] and U.max() <= bounds[1]
