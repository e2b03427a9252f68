"""Koopman spectral analysis and mode reduction (paper, "Selection of Koopman Modes").

:func:`spectrum` gives the eigenvalues, modes, left modes, eigenfunctions and mode power of a
lifted model; :func:`reduce` projects the model onto its most powerful modes and returns a
smaller, real :class:`~koopmpc.model.KoopmanModel` whose ``lift`` maps measurements straight to
the reduced coordinates. Figures are in :mod:`koopmpc.plotting.spectral`.
"""

from koopmpc.spectral.reduce import reduce
from koopmpc.spectral.spectrum import Spectrum, spectrum

__all__ = ["Spectrum", "reduce", "spectrum"]
