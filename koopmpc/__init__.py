"""koopmpc: Koopman-operator modelling and model predictive control of soft robots.

The data flow (``docs/architecture.md``): a plant or a lab's recordings give a :class:`Dataset`;
observables (:class:`Delays`, :class:`Monomials`, :class:`Identity`, ...) lift it into snapshot
matrices; :func:`fit_hdmd` identifies a :class:`KoopmanModel` ``z+ = A z + B u, y = C z``;
:mod:`koopmpc.spectral` analyses and reduces it; :mod:`koopmpc.control` (LQR, MPC) and
:mod:`koopmpc.estimation` (lifted Kalman filter) close the loop.

``import koopmpc`` imports neither MuJoCo nor matplotlib nor dask.
"""

from koopmpc.control.controller import KoopmanController
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError, MissingExtraError, ModelFileError, NumericalWarning
from koopmpc.fit import fit_hdmd
from koopmpc.model import KoopmanModel
from koopmpc.observables import Chain, Delays, Identity, Monomials, Observable, Polynomial

__version__ = "0.1.0"

__all__ = [
    "Chain",
    "Dataset",
    "Delays",
    "Identity",
    "KoopmanController",
    "KoopmanModel",
    "KoopmpcError",
    "MissingExtraError",
    "ModelFileError",
    "Monomials",
    "NumericalWarning",
    "Observable",
    "Polynomial",
    "__version__",
    "fit_hdmd",
]
