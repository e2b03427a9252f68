"""The search space of :func:`koopmpc.selection.select`: candidates, grids and the defaults for marker data.

A :class:`Candidate` is a lifting with its regularisation (ridge, rank cut-off) as
:func:`koopmpc.fit_hdmd` takes them. :func:`default_candidates` is the documented default
search for marker data (``docs/selection.md``): delays 0..15 with and without as many input
delays, quadratic chains of a few delays, each with ridge on a log grid relative to the data's
scale and a rank cut-off.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError
from koopmpc.fit import fit_hdmd
from koopmpc.model import KoopmanModel
from koopmpc.observables import Chain, Delays, Monomials, Observable, Polynomial

#: delay counts of the default search (0..15), each with and without as many input delays
DEFAULT_DELAYS = tuple(range(16))
#: ridge of the default search relative to :func:`ridge_reference` (0 = the paper's pseudo-inverse)
DEFAULT_RELATIVE_RIDGE = (0.0, 1e-9, 1e-8, 1e-7, 1e-6, 1e-5, 1e-4)
#: rank cut-offs of the default search (singular values of the scaled ``[Z; U]``, with ridge 0)
DEFAULT_RCOND = (1e-5,)
#: delay counts of the default quadratic chains ``Chain(Delays(d, d_u), Monomials(2) or Polynomial(2))``
DEFAULT_POLYNOMIAL_DELAYS = (0, 2, 4)
#: largest number of delay-embedded features that gets all quadratic cross terms (Polynomial(2));
#: above it the chain uses the element-wise squares (Monomials(2)) so the lifted size stays ~2x
MAX_CROSS_TERM_FEATURES = 30


@dataclass(frozen=True)
class Candidate:
    """One point of the search: a lifting and its regularisation.

    Parameters
    ----------
    observables : Observable
        The lifting.
    ridge : float
        Absolute Tikhonov weight ``>= 0`` of :func:`koopmpc.fit_hdmd`.
    rcond : float, optional
        Singular-value cut-off of :func:`koopmpc.fit_hdmd` (None: its default).
    """

    observables: Observable
    ridge: float = 0.0
    rcond: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.observables, Observable):
            raise KoopmpcError(f"observables must be a koopmpc Observable, got {type(self.observables).__name__}")
        if not (isinstance(self.ridge, (int, float)) and math.isfinite(self.ridge) and self.ridge >= 0):
            raise KoopmpcError(f"ridge must be a finite number >= 0, got {self.ridge!r}")
        if self.rcond is not None and not (
            isinstance(self.rcond, (int, float)) and math.isfinite(self.rcond) and self.rcond >= 0
        ):
            raise KoopmpcError(f"rcond must be None or a finite number >= 0, got {self.rcond!r}")

    def describe(self) -> str:
        """Readable one-line description, e.g. ``Delays(n_delays=10, input_delays=0), ridge=0``."""
        text = f"{self.observables!r}, ridge={self.ridge:.3g}"
        return text + (f", rcond={self.rcond:.3g}" if self.rcond is not None else "")

    def fit(self, data: Dataset, **kwargs: Any) -> KoopmanModel:
        """``fit_hdmd(data, observables, ridge=..., rcond=...)``."""
        return fit_hdmd(data, self.observables, ridge=self.ridge, rcond=self.rcond, **kwargs)


def candidate_grid(
    observables: Sequence[Observable], ridge: Sequence[float] = (0.0,), rcond: Sequence[float | None] = (None,)
) -> list[Candidate]:
    """Every combination of the liftings with the ridge values and the cut-offs.

    A cut-off is combined only with ``ridge=0`` (both regularise; one at a time is easier to
    read); ``rcond=None`` goes with every ridge.
    """
    out = []
    for obs in observables:
        for r in ridge:
            for c in rcond:
                if c is not None and r != 0:
                    continue
                out.append(Candidate(obs, float(r), c))
    if not out:
        raise KoopmpcError("candidate_grid made no candidates: observables, ridge or rcond is empty")
    return out


def ridge_reference(data: Dataset) -> float:
    """Mean over outputs of ``sum_t y_t^2``: the typical Gram diagonal an absolute ridge is compared with."""
    total, count = 0.0, 0
    for y, _ in data.iter_arrays():
        total += float(np.nansum(y**2))
        count += 1
    return total / data.n_outputs


def default_candidates(
    data: Dataset,
    *,
    delays: Sequence[int] = DEFAULT_DELAYS,
    relative_ridge: Sequence[float] = DEFAULT_RELATIVE_RIDGE,
    polynomial_delays: Sequence[int] = DEFAULT_POLYNOMIAL_DELAYS,
    rcond: Sequence[float] = DEFAULT_RCOND,
) -> list[Candidate]:
    """The default search for marker data (see ``docs/selection.md``).

    * ``Delays(d)`` and ``Delays(d, input_delays=d)`` for ``d`` in ``delays`` (default 0..15);
    * quadratic chains ``Chain(Delays(d, d_u), Polynomial(2))`` for ``d`` in
      ``polynomial_delays`` (0, 2, 4) and ``d_u`` in ``{0, d}``, with the element-wise squares
      ``Monomials(2)`` instead when the delay embedding has more than
      :data:`MAX_CROSS_TERM_FEATURES` features (45 marker coordinates: all cross terms would
      be over 1,000 features);
    * every lifting with ``ridge = r * ridge_reference(data)`` for ``r`` in ``relative_ridge``
      (0 and 1e-9 .. 1e-4 by decades) and, with ``ridge=0``, the cut-offs ``rcond`` (1e-5).

    With the defaults that is 36 liftings (31 delay embeddings, 5 chains) and 288 candidates.
    """
    p, m = data.n_outputs, data.n_inputs
    liftings: list[Observable] = []
    for d in delays:
        for du in sorted({0, int(d)}):
            liftings.append(Delays(int(d), input_delays=du))
    for d in polynomial_delays:
        for du in sorted({0, int(d)}):
            base = Delays(int(d), input_delays=du)
            square = Polynomial(2) if base.n_features(p, m) <= MAX_CROSS_TERM_FEATURES else Monomials(2)
            liftings.append(Chain(base, square))
    ref = ridge_reference(data)
    return candidate_grid(liftings, [r * ref for r in relative_ridge], (None, *rcond))


def as_candidates(candidates: Any, data: Dataset) -> list[Candidate]:
    """The candidates of :func:`koopmpc.selection.select`'s ``candidates`` argument (None: the defaults)."""
    if candidates is None:
        return default_candidates(data)
    if isinstance(candidates, dict):
        unknown = set(candidates) - {"observables", "ridge", "rcond"}
        if unknown or "observables" not in candidates:
            raise KoopmpcError(
                f"candidates as a grid must be a dict with 'observables' and optionally 'ridge' and 'rcond', "
                f"got keys {sorted(candidates)}"
            )
        return candidate_grid(candidates["observables"], candidates.get("ridge", (0.0,)),
                              candidates.get("rcond", (None,)))
    if isinstance(candidates, (Observable, Candidate)) or not isinstance(candidates, Sequence):
        raise KoopmpcError(
            "candidates must be None, a sequence of Candidate/Observable, or a grid dict "
            f"{{'observables': [...], 'ridge': [...], 'rcond': [...]}}; got {type(candidates).__name__}"
        )
    out = []
    for i, c in enumerate(candidates):
        if isinstance(c, Observable):
            c = Candidate(c)
        if not isinstance(c, Candidate):
            raise KoopmpcError(f"candidates[{i}] must be a Candidate or an Observable, got {type(c).__name__}")
        out.append(c)
    if not out:
        raise KoopmpcError("candidates must hold at least one candidate, got none")
    return out


__all__ = [
    "DEFAULT_DELAYS",
    "DEFAULT_POLYNOMIAL_DELAYS",
    "DEFAULT_RCOND",
    "DEFAULT_RELATIVE_RIDGE",
    "Candidate",
    "as_candidates",
    "candidate_grid",
    "default_candidates",
    "ridge_reference",
]
