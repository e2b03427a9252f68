"""Observables: the lifting functions ``z = f(y history, u history)``.

Every observable maps one *episode* ``(y (T, p), u (T, m))`` to lifted states for the times
``t = offset .. T-1`` at which its window is complete (:meth:`Observable._transform`, the
one hook subclasses implement). The base class (:mod:`koopmpc.lifting`, re-exported here) does
everything episode-related once, for all observables: chunked lifting, snapshot pairs
``(z_t, z_{t+1}, u_t)`` that never straddle two episodes, dropping pairs touched by NaN (lost
markers), and online lifting of one state from a measurement history (:meth:`Observable.lift`).

Conventions (``docs/architecture.md``): delays ``z_t = [y_t; y_{t-1}; ...; y_{t-d}]`` optionally followed
by past inputs ``u_{t-1} ... u_{t-d_u}`` (Korda–Mezić); monomials ``z = [y; y**2; ...; y**k]``
element-wise (the paper's Fig. conv_mono); ``C`` selects ``y_t`` from ``z``
(:meth:`Observable.output_indices`).
"""

from __future__ import annotations

from math import comb
from typing import Any

import numpy as np

from koopmpc._validation import as_array, positive_int
from koopmpc.errors import KoopmpcError
from koopmpc.lifting import DEFAULT_CHUNK_ROWS, Observable, SnapshotChunk


class Identity(Observable):
    """``z = y``: the measured outputs themselves (the paper's 0 delays, monomial order 1)."""

    offset = 0

    def n_features(self, p: int, m: int) -> int:
        return p

    def _transform(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.array(y, dtype=float)

    def _input_window(self) -> int:
        return 0

    def to_config(self) -> dict[str, Any]:
        return {"type": "Identity"}


class Delays(Observable):
    """Time-delay (Hankel) observables ``z_t = [y_t; ...; y_{t-d}; u_{t-1}; ...; u_{t-d_u}]``.

    Parameters
    ----------
    n_delays : int
        ``d >= 0`` past output samples stacked below the current one (paper: 10).
    input_delays : int
        ``d_u >= 0`` past inputs appended (Korda–Mezić); 0 in the paper.

    Notes
    -----
    ``n = (d + 1) p + d_u m``. The delay blocks of ``z_{t+1}`` are copies of blocks of
    ``z_t`` (and the newest input slot is ``u_t``), so only the first ``p`` rows of
    ``[A B]`` are unknown; :meth:`shift_structure` tells :func:`fit_hdmd` so.
    """

    def __init__(self, n_delays: int, input_delays: int = 0) -> None:
        self.n_delays = positive_int(n_delays, "n_delays", minimum=0)
        self.input_delays = positive_int(input_delays, "input_delays", minimum=0)
        self.offset = max(self.n_delays, self.input_delays)

    def n_features(self, p: int, m: int) -> int:
        return (self.n_delays + 1) * p + self.input_delays * m

    def _input_window(self) -> int:
        return self.input_delays

    def _transform(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        T, p = y.shape
        off, d, du = self.offset, self.n_delays, self.input_delays
        rows = T - off
        parts = [y[off - k : T - k] for k in range(d + 1)]
        parts += [u[off - k : T - k] for k in range(1, du + 1)]
        if rows <= 0:
            return np.zeros((0, self.n_features(p, u.shape[1])))
        return np.concatenate(parts, axis=1) if len(parts) > 1 else np.array(parts[0], dtype=float)

    def shift_structure(self, p: int, m: int) -> np.ndarray:
        d, du = self.n_delays, self.input_delays
        n = self.n_features(p, m)
        s = np.full(n, -1, dtype=int)
        # y_{t+1-k} (block k of z_{t+1}) is block k-1 of z_t, for k = 1..d
        for k in range(1, d + 1):
            s[k * p : (k + 1) * p] = np.arange((k - 1) * p, k * p)
        base = (d + 1) * p
        if du:
            s[base : base + m] = n + np.arange(m)  # newest slot: u_t itself
            for k in range(2, du + 1):  # u_{t+1-k} is slot k-1 of z_t
                s[base + (k - 1) * m : base + k * m] = base + (k - 2) * m + np.arange(m)
        return s

    def to_config(self) -> dict[str, Any]:
        return {"type": "Delays", "n_delays": self.n_delays, "input_delays": self.input_delays}


class Monomials(Observable):
    """Element-wise powers ``z = [y; y**2; ...; y**k]`` (the paper's monomial observables).

    Parameters
    ----------
    order : int
        Highest power ``k >= 1`` (paper: 1..11). ``n = k p``.
    """

    offset = 0

    def __init__(self, order: int) -> None:
        self.order = positive_int(order, "order", minimum=1)

    def n_features(self, p: int, m: int) -> int:
        return self.order * p

    def _input_window(self) -> int:
        return 0

    def _transform(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.concatenate([y**k for k in range(1, self.order + 1)], axis=1)

    def to_config(self) -> dict[str, Any]:
        return {"type": "Monomials", "order": self.order}


class Polynomial(Observable):
    """All monomials of the inputs with cross terms, of degree 1 to ``order`` (no constant).

    Degree-1 terms come first, in input order, so ``C`` still selects ``y_t``. For ``q``
    inputs there are ``binom(q + order, order) - 1`` features; they are built degree by degree
    (each new column is one product of an existing column with one input), so memory is that
    of the output only.
    """

    offset = 0

    def __init__(self, order: int) -> None:
        self.order = positive_int(order, "order", minimum=1)
        self._plans: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}

    def _plan(self, q: int) -> list[tuple[np.ndarray, np.ndarray]]:
        # For degree k, parent[j] indexes a degree-(k-1) column, var[j] the variable it is
        # multiplied with (var >= the parent's last variable: each monomial once).
        if q not in self._plans:
            plans = []
            last = np.arange(q)
            for _ in range(2, self.order + 1):
                parents, variables = [], []
                for j, lv in enumerate(last):
                    for v in range(lv, q):
                        parents.append(j)
                        variables.append(v)
                plans.append((np.array(parents), np.array(variables)))
                last = np.array(variables)
            self._plans[q] = plans
        return self._plans[q]

    def n_features(self, p: int, m: int) -> int:
        return comb(p + self.order, self.order) - 1

    def _input_window(self) -> int:
        return 0

    def _transform(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        cols = [np.asarray(y, dtype=float)]
        prev = cols[0]
        for parents, variables in self._plan(y.shape[1]):
            prev = prev[:, parents] * y[:, variables]
            cols.append(prev)
        return np.concatenate(cols, axis=1)

    def to_config(self) -> dict[str, Any]:
        return {"type": "Polynomial", "order": self.order}


class Chain(Observable):
    """Observables applied in sequence: each stage lifts the features of the previous one.

    ``Chain(Delays(1, input_delays=1), Polynomial(2))`` forms quadratic features of the
    delay-embedded vector. Every stage after the first must keep its input features verbatim
    (all built-in ones do) so that ``C`` still selects ``y_t``.
    """

    def __init__(self, *observables: Observable) -> None:
        if not observables:
            raise KoopmpcError("Chain needs at least one observable, got none")
        for i, o in enumerate(observables):
            if not isinstance(o, Observable):
                raise KoopmpcError(f"observables[{i}] must be an Observable, got {type(o).__name__}")
        self.stages: tuple[Observable, ...] = tuple(observables)
        self.offset = sum(o.offset for o in observables)

    def n_features(self, p: int, m: int) -> int:
        n = p
        for o in self.stages:
            n = o.n_features(n, m)
        return n

    def _input_window(self) -> int:
        # a stage's input delays reach back further by the offsets of the stages after it,
        # which delay that stage's features again
        need = 0
        for i, o in enumerate(self.stages):
            if o._input_window():
                after = sum(s.offset for s in self.stages[i + 1 :])
                need = max(need, after + o._input_window())
        return need

    def _transform(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        z = y
        for o in self.stages:
            z = o._transform(z, u[u.shape[0] - z.shape[0] :])
        return z

    def output_indices(self, p: int, m: int) -> np.ndarray:
        idx, n = np.arange(p), p
        for o in self.stages:
            idx = o.output_indices(n, m)[idx]
            n = o.n_features(n, m)
        return idx

    def to_config(self) -> dict[str, Any]:
        return {"type": "Chain", "stages": [o.to_config() for o in self.stages]}

    def __repr__(self) -> str:
        return "Chain(" + ", ".join(map(repr, self.stages)) + ")"


class Projected(Observable):
    """A linear map of another observable: ``z = projection @ base(y history)``.

    Reduced Koopman models (:func:`koopmpc.spectral.reduce`) use it so that their ``lift``
    maps measurement histories straight to reduced coordinates.

    Parameters
    ----------
    base : Observable
        The full lifting.
    projection : array_like, shape (r, n)
        Real matrix from the base's ``n`` features to ``r`` coordinates.
    """

    def __init__(self, base: Observable, projection: np.ndarray) -> None:
        if not isinstance(base, Observable):
            raise KoopmpcError(f"base must be an Observable, got {type(base).__name__}")
        self.base = base
        self.projection = as_array(projection, "projection", ndim=2)
        self.offset = base.offset

    def n_features(self, p: int, m: int) -> int:
        n_base = self.base.n_features(p, m)
        if self.projection.shape[1] != n_base:
            raise KoopmpcError(
                f"projection has {self.projection.shape[1]} columns but {self.base!r} makes {n_base} features"
            )
        return self.projection.shape[0]

    def _input_window(self) -> int:
        return self.base._input_window()

    def _transform(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        return self.base._transform(y, u) @ self.projection.T

    def output_indices(self, p: int, m: int) -> np.ndarray:
        raise KoopmpcError("a Projected observable does not contain y_t verbatim; use the model's C")

    def to_config(self) -> dict[str, Any]:
        return {"type": "Projected", "base": self.base.to_config(), "projection": self.projection}

    def __repr__(self) -> str:
        return f"Projected({self.base!r}, projection of shape {self.projection.shape})"

    def __eq__(self, other: object) -> bool:
        # the repr prints only the shape: compare the base and every entry of the projection
        return (
            type(self) is type(other)
            and self.base == other.base
            and self.projection.shape == other.projection.shape
            and bool(np.array_equal(self.projection, other.projection))
        )

    def __hash__(self) -> int:
        return hash((type(self).__name__, hash(self.base), self.projection.shape, self.projection.tobytes()))


class Affine(Observable):
    """Another observable followed by the constant 1: ``z = [base(y history); 1]``.

    The constant feature makes the identified model affine, ``z+ = A z + B u + c``, with the
    offset ``c`` in the last column of ``A`` and the exact row ``[0 ... 0 1]`` for the constant
    (:meth:`shift_structure`), so the markers' offset from the origin is one Koopman mode of
    eigenvalue exactly 1 instead of being smeared over many slow modes (``fit_hdmd(...,
    affine=True)``).

    Parameters
    ----------
    base : Observable
        The lifting whose features come first (``C`` still selects ``y_t`` among them).
    """

    def __init__(self, base: Observable) -> None:
        if not isinstance(base, Observable):
            raise KoopmpcError(f"base must be an Observable, got {type(base).__name__}")
        if isinstance(base, Affine):
            raise KoopmpcError("base is already Affine: one constant feature is enough")
        self.base = base
        self.offset = base.offset

    def n_features(self, p: int, m: int) -> int:
        return self.base.n_features(p, m) + 1

    def constant_index(self, p: int, m: int) -> int:
        """Position of the constant feature in ``z`` (the last one)."""
        return self.base.n_features(p, m)

    def _input_window(self) -> int:
        return self.base._input_window()

    def _transform(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        z = self.base._transform(y, u)
        return np.concatenate([z, np.ones((z.shape[0], 1))], axis=1)

    def output_indices(self, p: int, m: int) -> np.ndarray:
        return self.base.output_indices(p, m)

    def shift_structure(self, p: int, m: int) -> np.ndarray:
        n_base = self.base.n_features(p, m)
        base = self.base.shift_structure(p, m)
        s = np.full(n_base + 1, -1, dtype=int)
        if base is not None:
            b = np.asarray(base, dtype=int)
            # the base's regressor index j >= n_base is an input: one place further here
            s[:n_base] = np.where(b >= n_base, b + 1, b)
        s[n_base] = n_base  # 1 -> 1
        return s

    def to_config(self) -> dict[str, Any]:
        return {"type": "Affine", "base": self.base.to_config()}

    def __repr__(self) -> str:
        return f"Affine({self.base!r})"


def constant_feature(observables: Observable | None, p: int, m: int) -> int | None:
    """Index of the constant feature of an :class:`Affine` lifting (None for other liftings)."""
    return observables.constant_index(p, m) if isinstance(observables, Affine) else None


_REGISTRY: dict[str, Any] = {
    "Identity": lambda c: Identity(),
    "Delays": lambda c: Delays(c["n_delays"], c.get("input_delays", 0)),
    "Monomials": lambda c: Monomials(c["order"]),
    "Polynomial": lambda c: Polynomial(c["order"]),
    "Chain": lambda c: Chain(*[observable_from_config(s) for s in c["stages"]]),
    "Projected": lambda c: Projected(observable_from_config(c["base"]), np.asarray(c["projection"])),
    "Affine": lambda c: Affine(observable_from_config(c["base"])),
}


def observable_from_config(config: dict[str, Any]) -> Observable:
    """Rebuild an observable from :meth:`Observable.to_config` output."""
    if not isinstance(config, dict) or config.get("type") not in _REGISTRY:
        raise KoopmpcError(f"config must describe one of {sorted(_REGISTRY)}, got {config!r:.200}")
    try:
        return _REGISTRY[config["type"]](config)
    except KeyError as exc:
        raise KoopmpcError(f"observable config {config!r:.200} lacks {exc}") from exc


__all__ = [
    "DEFAULT_CHUNK_ROWS",
    "Affine",
    "Chain",
    "Delays",
    "Identity",
    "Monomials",
    "Observable",
    "Polynomial",
    "Projected",
    "SnapshotChunk",
    "constant_feature",
    "observable_from_config",
]

