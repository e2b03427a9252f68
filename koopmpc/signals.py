"""Training input signals: the paper's two regimes, within the valves' duty-cycle bounds.

* :func:`gaussian_sum` — "150 randomly generated Gaussians were superimposed to create a smoothly
  varying signal that was sufficiently random to guarantee that the robot would explore the
  entire state space slowly and without overshoot" (paper, Sec. "Training").
* :func:`random_steps` — "step inputs of random height were commanded to produce massive
  overshoot and settling to multiple input-modified equilibria".

Both return arrays of shape ``(T, m)`` (one column per muscle command), lie inside
``bounds`` (the paper's ``u in [0.3, 0.85]``) and are deterministic for a given seed.
"""

from __future__ import annotations

import math

import numpy as np

from koopmpc._validation import positive_float, positive_int
from koopmpc.errors import KoopmpcError

__all__ = ["gaussian_sum", "random_steps"]

#: Default duty-cycle bounds: the valves' active region (paper).
DUTY_BOUNDS = (0.3, 0.85)


def _bounds(bounds: tuple[float, float]) -> tuple[float, float]:
    try:
        lo, hi = (float(b) for b in bounds)
    except (TypeError, ValueError) as exc:
        raise KoopmpcError(f"bounds must be a pair (lower, upper), got {bounds!r}") from exc
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo >= hi:
        raise KoopmpcError(f"bounds must be finite with lower < upper, got {bounds!r}")
    return lo, hi


def _range_s(value: tuple[float, float], name: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise KoopmpcError(f"{name} must be a pair (shortest, longest) in seconds, got {value!r}") from exc
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo <= 0 or hi < lo:
        raise KoopmpcError(f"{name} must satisfy 0 < shortest <= longest (seconds), got {value!r}")
    return lo, hi


def gaussian_sum(
    T: int,
    m: int,
    n_gaussians: int = 150,
    bounds: tuple[float, float] = DUTY_BOUNDS,
    seed: int = 0,
    *,
    width_s: tuple[float, float] = (1.0, 5.0),
    dt: float = 1.0 / 30.0,
) -> np.ndarray:
    """Smooth random inputs: a superposition of randomly placed and sized Gaussians per channel.

    For every channel, ``n_gaussians`` bumps ``a_i exp(-(t - c_i)^2 / (2 w_i^2))`` are summed
    with centres ``c_i`` uniform over the record (extended by the widest bump at both ends, so
    the edges are as lively as the middle), widths ``w_i`` log-uniform in ``width_s`` and
    amplitudes ``a_i`` uniform in [-1, 1]. The sum is then scaled affinely so that its minimum
    and maximum are exactly the bounds: the input sweeps the whole range, slowly compared with
    the arm's ~0.5 s ringing period, so the arm explores without overshoot.

    Parameters
    ----------
    T : int
        Number of samples (>= 2).
    m : int
        Number of channels (muscle commands).
    n_gaussians : int
        Gaussians per channel (paper: 150).
    bounds : (float, float)
        Lower and upper value, reached exactly in every channel.
    seed : int
        Seed; the same seed gives the same signal.
    width_s : (float, float)
        Range of the Gaussians' standard deviations, seconds.
    dt : float
        Sample period, seconds.

    Returns
    -------
    numpy.ndarray of shape (T, m)
        Inputs within ``bounds``.

    Examples
    --------
    >>> U = gaussian_sum(900, 3, seed=1)
    >>> U.shape, bool(U.min() >= 0.3), bool(U.max() <= 0.85)
    ((900, 3), True, True)
    """
    T = positive_int(T, "T", minimum=2)
    m = positive_int(m, "m")
    n_gaussians = positive_int(n_gaussians, "n_gaussians")
    lo, hi = _bounds(bounds)
    w_lo, w_hi = _range_s(width_s, "width_s")
    dt = positive_float(dt, "dt")
    rng = np.random.default_rng(positive_int(seed, "seed", minimum=0))
    t = np.arange(T) * dt
    duration = T * dt
    out = np.empty((T, m))
    for j in range(m):
        centres = rng.uniform(-w_hi, duration + w_hi, n_gaussians)
        widths = np.exp(rng.uniform(math.log(w_lo), math.log(w_hi), n_gaussians))
        amplitudes = rng.uniform(-1.0, 1.0, n_gaussians)
        signal = np.zeros(T)
        for c, w, a in zip(centres, widths, amplitudes):
            # each bump only where it matters (6 widths each side), to stay O(T) per bump
            i0 = max(0, int((c - 6 * w) / dt))
            i1 = min(T, int((c + 6 * w) / dt) + 2)
            if i1 > i0:
                signal[i0:i1] += a * np.exp(-0.5 * ((t[i0:i1] - c) / w) ** 2)
        span = signal.max() - signal.min()
        if span <= 1e-12 * max(1.0, float(np.abs(signal).max())):
            # no bump reached the record: a constant input in the middle of the bounds
            out[:, j] = 0.5 * (lo + hi)
        else:
            out[:, j] = lo + (hi - lo) * (signal - signal.min()) / span
    return np.clip(out, lo, hi)


def random_steps(
    T: int,
    m: int,
    bounds: tuple[float, float] = DUTY_BOUNDS,
    hold_s: tuple[float, float] = (2.0, 6.0),
    dt: float = 1.0 / 30.0,
    seed: int = 0,
    *,
    synchronous: bool = False,
) -> np.ndarray:
    """Piecewise-constant random inputs: steps of random height held for random times.

    Every channel holds a level drawn uniformly from ``bounds`` for a time drawn uniformly
    from ``hold_s`` (at least one sample), then jumps to a new level. Holds of a few seconds
    let the arm overshoot strongly and settle at the input's equilibrium before the next step.

    Parameters
    ----------
    T : int
        Number of samples (>= 1).
    m : int
        Number of channels.
    bounds : (float, float)
        Range of the step heights.
    hold_s : (float, float)
        Shortest and longest hold time, seconds.
    dt : float
        Sample period, seconds.
    seed : int
        Seed; the same seed gives the same signal.
    synchronous : bool
        If True, all channels switch at the same instants (new heights each); by default
        every channel has its own switching times.

    Returns
    -------
    numpy.ndarray of shape (T, m)
        Inputs within ``bounds``.

    Examples
    --------
    >>> U = random_steps(600, 3, seed=2)
    >>> U.shape, bool(U.min() >= 0.3), bool(U.max() <= 0.85)
    ((600, 3), True, True)
    """
    T = positive_int(T, "T")
    m = positive_int(m, "m")
    lo, hi = _bounds(bounds)
    h_lo, h_hi = _range_s(hold_s, "hold_s")
    dt = positive_float(dt, "dt")
    rng = np.random.default_rng(positive_int(seed, "seed", minimum=0))
    out = np.empty((T, m))

    def switch_times() -> np.ndarray:
        # enough holds to cover T for sure (each lasts >= 1 sample), then cut
        n = T // max(1, round(h_lo / dt)) + 2
        holds = np.maximum(1, np.round(rng.uniform(h_lo, h_hi, n) / dt).astype(int))
        return np.concatenate([[0], np.cumsum(holds)])

    if synchronous:
        edges = switch_times()
        levels = rng.uniform(lo, hi, (edges.size - 1, m))
        index = np.searchsorted(edges, np.arange(T), side="right") - 1
        out[:] = levels[index]
    else:
        for j in range(m):
            edges = switch_times()
            levels = rng.uniform(lo, hi, edges.size - 1)
            out[:, j] = levels[np.searchsorted(edges, np.arange(T), side="right") - 1]
    return out
