"""Shared fixtures: exact linear systems whose Koopman models are known."""

from __future__ import annotations

import numpy as np
import pytest


def stable_matrix(rng: np.random.Generator, n: int, radius: float = 0.9) -> np.ndarray:
    """A random real matrix with spectral radius ``radius``."""
    A = rng.normal(size=(n, n))
    return A * (radius / np.max(np.abs(np.linalg.eigvals(A))))


def simulate_lti(A, B, u, x0=None):
    """States ``x (T, n)`` of ``x+ = A x + B u`` with ``x[0] = x0`` (zeros by default)."""
    T = u.shape[0]
    x = np.zeros((T, A.shape[0]))
    if x0 is not None:
        x[0] = x0
    for t in range(T - 1):
        x[t + 1] = A @ x[t] + B @ u[t]
    return x


def observed_lti_episodes(rng, n, p, m, lengths, noise, dt, radius):
    """Episodes of a random stable LTI system of order ``n`` seen through ``p`` outputs.

    Returns ``(Dataset, (A, B, C))``: white-noise inputs, a random initial state per episode,
    and Gaussian output noise of std ``noise``.
    """
    from koopmpc import Dataset

    A, B, C = stable_matrix(rng, n, radius), rng.normal(size=(n, m)), rng.normal(size=(p, n))
    eps = []
    for T in lengths:
        u = rng.normal(size=(T, m))
        y = simulate_lti(A, B, u, rng.normal(size=n)) @ C.T
        eps.append(Dataset(y + noise * rng.normal(size=y.shape), u, dt))
    return Dataset.concat(eps), (A, B, C)


@pytest.fixture
def lti_system():
    rng = np.random.default_rng(42)
    n, m = 4, 2
    A = stable_matrix(rng, n, 0.9)
    B = rng.normal(size=(n, m))
    u = rng.normal(size=(400, m))
    x = simulate_lti(A, B, u, rng.normal(size=n))
    return A, B, u, x
