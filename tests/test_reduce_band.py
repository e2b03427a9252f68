"""Frequency-limited balanced truncation (reduce(..., method="balanced", band_hz=...)) against known truth."""

import warnings

import numpy as np
import pytest
from conftest import stable_matrix
from test_reduce import DT, N_TRUE, _one_step, make_delay_system, sorted_eigs

from koopmpc import KoopmanModel, KoopmpcError, NumericalWarning
from koopmpc.spectral import reduce
from koopmpc.spectral.balanced import band_gramians


def _quadrature_gramians(A, B, C, omega, n_pieces=40, n_nodes=40):
    """The band's Gramians by Gauss-Legendre quadrature of their defining integral (reference)."""
    x, w = np.polynomial.legendre.leggauss(n_nodes)
    edges = np.linspace(-omega, omega, n_pieces + 1)
    n = A.shape[0]
    Wc, Wo = np.zeros((n, n)), np.zeros((n, n))
    for a, b in zip(edges[:-1], edges[1:]):
        for xi, wi in zip(x, w):
            th = 0.5 * (b - a) * xi + 0.5 * (a + b)
            F = np.linalg.inv(np.exp(1j * th) * np.eye(n) - A)
            scale = 0.5 * (b - a) * wi / (2 * np.pi)
            Wc += scale * (F @ B @ B.T @ F.conj().T).real
            Wo += scale * (F.conj().T @ C.T @ C @ F).real
    return Wc, Wo


def test_band_gramians_match_their_integral_and_the_lyapunov_solution_at_nyquist():
    rng = np.random.default_rng(11)
    A = stable_matrix(rng, 6, 0.9)
    A[:, 0] = 0.0  # a zero eigenvalue, as the input slots of a delay model have
    A *= 0.9 / np.abs(np.linalg.eigvals(A)).max()
    B, C = rng.normal(size=(6, 2)), rng.normal(size=(3, 6))
    for omega in (0.05, 0.4, 2.0):
        got, ref = band_gramians(A, B, C, omega), _quadrature_gramians(A, B, C, omega)
        for g, r in zip(got, ref):
            np.testing.assert_allclose(g, r, atol=1e-10 * np.abs(r).max())
    # weight w outside the band: the integral of the whole circle with weight 1 inside, w outside
    w, omega = 0.2, 0.4
    inside, outside = _quadrature_gramians(A, B, C, omega), [
        a - b for a, b in zip(_quadrature_gramians(A, B, C, np.pi), _quadrature_gramians(A, B, C, omega))]
    for g, a, b in zip(band_gramians(A, B, C, omega, w), inside, outside):
        np.testing.assert_allclose(g, (1 - w) * a + w * (a + b), atol=1e-9 * np.abs(a + b).max())
        np.testing.assert_allclose(g, a + w * b, atol=1e-9 * np.abs(a + b).max())
    full = band_gramians(A, B, C, None)
    for g, r, q in zip(band_gramians(A, B, C, np.pi - 1e-12), full, _quadrature_gramians(A, B, C, np.pi)):
        np.testing.assert_allclose(g, r, atol=1e-9 * np.abs(r).max())
        np.testing.assert_allclose(q, r, atol=1e-9 * np.abs(r).max())  # Parseval: the Lyapunov Gramians


def test_band_limited_reduces_to_the_true_order_and_keeps_every_state():
    A, _, _, data, model = make_delay_system(1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NumericalWarning)
        reduced = reduce(model, N_TRUE, data, method="balanced", band_hz=1.0)
    np.testing.assert_allclose(sorted_eigs(reduced.A), sorted_eigs(A), atol=1e-8)
    pred, y_next = _one_step(reduced, data)
    np.testing.assert_allclose(pred, y_next, atol=1e-8 * np.abs(y_next).max())
    assert reduced.fit_info["band_hz"] == 1.0 and reduced.fit_info["error_bound"] is None
    # every state of a generic model: the same input-output map
    rng = np.random.default_rng(8)
    full = KoopmanModel(stable_matrix(rng, 5, 0.9), rng.normal(size=(5, 2)), rng.normal(size=(3, 5)), DT)
    same = reduce(full, 5, method="balanced", band_hz=0.5)
    for k in range(6):
        np.testing.assert_allclose(same.C @ np.linalg.matrix_power(same.A, k) @ same.B,
                                   full.C @ np.linalg.matrix_power(full.A, k) @ full.B, atol=1e-9)


def _tf(model, f_hz):
    z = np.exp(2j * np.pi * f_hz * model.dt)
    return model.C @ np.linalg.solve(z * np.eye(model.n_lift) - model.A, model.B)


def test_band_limited_truncation_is_better_inside_its_band():
    """A slow real mode (0.9) and a strong resonance at 3 Hz (0.97): truncated to one state, ordinary
    balancing mixes them; balancing over 0-0.5 Hz keeps the slow mode, whose transfer function it then
    matches several times better below 0.5 Hz. One state more (Hankel value ~1e-2 of the first) comes out
    unstable, a known trait of frequency-limited truncation: it is reported."""
    th = 2 * np.pi * 3.0 * DT
    A = np.zeros((3, 3))
    A[0, 0] = 0.9
    A[1:, 1:] = 0.97 * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    B, C = np.array([[1.0], [1.0], [0.0]]), np.array([[1.0, 1.0, 0.0]])
    full = KoopmanModel(A, B, C, DT)
    ordinary = reduce(full, 1, method="balanced")
    band = reduce(full, 1, method="balanced", band_hz=0.5)
    freqs = np.linspace(0.0, 0.5, 11)
    err = {k: max(abs(_tf(m, f) - _tf(full, f)).max() / abs(_tf(full, f)).max() for f in freqs)
           for k, m in (("ordinary", ordinary), ("band", band))}
    assert err["band"] < 0.25 * err["ordinary"], err  # 0.15 against 0.90: the resonance's tail remains
    assert abs(band.A[0, 0] - 0.9) < 0.01 < abs(ordinary.A[0, 0] - 0.9)
    with pytest.warns(NumericalWarning, match="unstable"):
        two = reduce(full, 2, method="balanced", band_hz=0.5)
    assert np.abs(np.linalg.eigvals(two.A)).max() > 1.0


def test_band_hz_arguments_are_checked():
    rng = np.random.default_rng(1)
    full = KoopmanModel(stable_matrix(rng, 3, 0.8), np.ones((3, 1)), np.ones((1, 3)), DT)
    for bad in (0.0, -1.0, 5.01, float("nan")):
        with pytest.raises(KoopmpcError, match="band_hz"):
            reduce(full, 2, method="balanced", band_hz=bad)
    with pytest.raises(KoopmpcError, match="band_hz"):
        reduce(full, 2, method="modes", by="magnitude", band_hz=1.0)
    for bad in (-0.1, 1.5):
        with pytest.raises(KoopmpcError, match="out_of_band_weight"):
            reduce(full, 2, method="balanced", band_hz=1.0, out_of_band_weight=bad)
    with pytest.raises(KoopmpcError, match="needs band_hz"):
        reduce(full, 2, method="balanced", out_of_band_weight=0.5)


def test_out_of_band_weight_one_is_ordinary_balancing():
    rng = np.random.default_rng(4)
    full = KoopmanModel(stable_matrix(rng, 6, 0.9), rng.normal(size=(6, 2)), rng.normal(size=(3, 6)), DT)
    ordinary = reduce(full, 3, method="balanced")
    weighted = reduce(full, 3, method="balanced", band_hz=0.5, out_of_band_weight=1.0)
    for f in (0.0, 0.3, 2.0):
        np.testing.assert_allclose(_tf(weighted, f), _tf(ordinary, f), atol=1e-9 * abs(_tf(ordinary, f)).max())
