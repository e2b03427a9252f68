"""Koopman spectral analysis and model reduction (paper, "Selection of Koopman Modes").

:func:`spectrum` gives the eigenvalues, modes, left modes, eigenfunctions and mode power of a
lifted model; :func:`reduce` returns a smaller, real :class:`~koopmpc.model.KoopmanModel` whose
``lift`` maps measurements straight to the reduced coordinates: by the paper's most powerful
modes (``method="modes"``), by a Galerkin projection onto the lifted data's principal directions
(``method="pod"``, :mod:`koopmpc.spectral.pod`) or by balanced truncation with the marginal modes
kept (``method="balanced"``, :mod:`koopmpc.spectral.balanced`). :func:`reduced_modes` reads any
model's eigenvalues and modes in output space. Figures are in :mod:`koopmpc.plotting.spectral`;
the methods are compared in ``docs/theory.md``.
"""

from koopmpc.spectral.reduce import METHODS, reduce, reduced_modes
from koopmpc.spectral.spectrum import Spectrum, spectrum

__all__ = ["METHODS", "Spectrum", "reduce", "reduced_modes", "spectrum"]
