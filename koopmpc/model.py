"""The lifted linear model ``z+ = A z + B u``, ``y = C z`` (paper, eq. liftedSystem)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np

from koopmpc._json import loads_bounded
from koopmpc._loaders import field_array, field_float, field_int, field_str, read_npz, where
from koopmpc._validation import as_array, check_shape, positive_float
from koopmpc.data import Dataset
from koopmpc.errors import KoopmpcError, ModelFileError, require
from koopmpc.files import savez_atomic
from koopmpc.metrics import OneStepError, one_step_error
from koopmpc.observables import Observable, Projected, observable_from_config
from koopmpc.prediction import prediction_errors

MODEL_FORMAT_VERSION = 1


class KoopmanModel:
    """A discrete-time lifted linear model identified by HDMD.

    Parameters
    ----------
    A : array_like, shape (n, n)
        Lifted state transition.
    B : array_like, shape (n, m)
        Input matrix.
    C : array_like, shape (p, n)
        Output matrix (for delay observables it selects ``y_t`` from ``z``).
    dt : float
        Sample period in seconds.
    observables : Observable, optional
        The lifting that produced ``z``; needed by :meth:`lift` and the error metrics.

    Examples
    --------
    >>> import numpy as np
    >>> m = KoopmanModel(np.eye(2) * 0.5, np.ones((2, 1)), np.eye(2), dt=0.1)
    >>> m.simulate(np.zeros(2), np.ones((3, 1)))[-1].tolist()
    [1.75, 1.75]
    """

    def __init__(
        self,
        A: np.ndarray,
        B: np.ndarray,
        C: np.ndarray,
        dt: float,
        observables: Observable | None = None,
    ) -> None:
        A = as_array(A, "A", ndim=2)
        n = A.shape[0]
        check_shape(A, (n, n), "A")
        B = as_array(B, "B", ndim=(1, 2))
        if B.ndim == 1:
            B = B[:, None]
        check_shape(B, (n, None), "B")
        C = as_array(C, "C", ndim=(1, 2))
        if C.ndim == 1:
            C = C[None, :]
        check_shape(C, (None, n), "C")
        if observables is not None and not isinstance(observables, Observable):
            raise KoopmpcError(f"observables must be an Observable or None, got {type(observables).__name__}")
        self._A, self._B, self._C = A, B, C
        for arr in (A, B, C):
            arr.setflags(write=False)
        self._dt = positive_float(dt, "dt")
        self._observables = observables
        if observables is not None:
            n_obs = observables.n_features(C.shape[0], B.shape[1]) if not _is_projected(observables) else (
                observables.projection.shape[0]
            )
            if n_obs != n:
                raise KoopmpcError(f"observables {observables!r} make {n_obs} features but A is {n} x {n}")
        self.fit_info: dict[str, Any] = {}

    # ------------------------------------------------------------------ properties
    @property
    def A(self) -> np.ndarray:
        """State matrix, shape ``(n, n)`` (read-only)."""
        return self._A

    @property
    def B(self) -> np.ndarray:
        """Input matrix, shape ``(n, m)`` (read-only)."""
        return self._B

    @property
    def C(self) -> np.ndarray:
        """Output matrix, shape ``(p, n)`` (read-only)."""
        return self._C

    @property
    def dt(self) -> float:
        """Sample period in seconds."""
        return self._dt

    @property
    def observables(self) -> Observable | None:
        """The lifting, or None for a model given by matrices only."""
        return self._observables

    @property
    def n_lift(self) -> int:
        """Lifted dimension ``n``."""
        return self._A.shape[0]

    @property
    def n_inputs(self) -> int:
        """Number of inputs ``m``."""
        return self._B.shape[1]

    @property
    def n_outputs(self) -> int:
        """Number of outputs ``p``."""
        return self._C.shape[0]

    @property
    def spectral_radius(self) -> float:
        """Largest eigenvalue magnitude of ``A`` (> 1: the model is unstable)."""
        return float(np.max(np.abs(np.linalg.eigvals(self._A)))) if self.n_lift else 0.0

    def __repr__(self) -> str:
        obs = f", observables={self._observables!r}" if self._observables is not None else ""
        return (
            f"KoopmanModel(n_lift={self.n_lift}, n_inputs={self.n_inputs}, n_outputs={self.n_outputs}, "
            f"dt={self._dt:g} s{obs})"
        )

    # ------------------------------------------------------------------ use
    def lift(self, y_history: np.ndarray, u_history: np.ndarray | None = None) -> np.ndarray:
        """Lifted state from a measurement history (see :meth:`Observable.lift`).

        Parameters
        ----------
        y_history : array_like, shape (h, p)
            Measurements, oldest first, the last row the current sample.
        u_history : array_like, shape (k, m), optional
            Inputs before the current sample, oldest first.

        Returns
        -------
        ndarray, shape (n,)
        """
        if self._observables is None:
            raise KoopmpcError("model has no observables; construct it with observables= to lift data")
        y = as_array(y_history, "y_history", ndim=(1, 2), allow_nan=True)
        if y.shape[-1] != self.n_outputs:
            raise KoopmpcError(f"y_history must have {self.n_outputs} columns, got shape {y.shape}")
        return self._observables.lift(y, u_history)

    def step(self, z: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One step ``A z + B u``; ``z`` shape ``(n,)``, ``u`` shape ``(m,)``."""
        z = as_array(z, "z", ndim=1)
        u = as_array(u, "u", ndim=(0, 1)).reshape(-1)
        check_shape(z, (self.n_lift,), "z")
        check_shape(u, (self.n_inputs,), "u")
        return self._A @ z + self._B @ u

    def simulate_states(self, z0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Lifted trajectory ``(len(U) + 1, n)`` from ``z0`` under inputs ``U (T, m)``."""
        z = as_array(z0, "z0", ndim=1)
        check_shape(z, (self.n_lift,), "z0")
        U = as_array(U, "U", ndim=(1, 2))
        if U.ndim == 1:
            U = U[:, None] if self.n_inputs == 1 else U[None, :]
        check_shape(U, (None, self.n_inputs), "U")
        Z = np.empty((U.shape[0] + 1, self.n_lift))
        Z[0] = z
        BU = U @ self._B.T
        for t in range(U.shape[0]):
            Z[t + 1] = self._A @ Z[t] + BU[t]
        return Z

    def simulate(self, z0: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Predicted outputs ``(len(U) + 1, p)``; the first row is ``C z0``."""
        return self.simulate_states(z0, U) @ self._C.T

    def one_step_error(self, data: Dataset) -> float:
        """The paper's one-step e_RMS on ``data`` (see :func:`koopmpc.metrics.one_step_error`)."""
        return one_step_error(self, data).rms

    def one_step_errors(self, data: Dataset) -> OneStepError:
        """The paper's e_RMS with its robust companions (aggregate ratio, median, RMSE)."""
        return one_step_error(self, data)

    def prediction_errors(self, data: Dataset, horizons: Any = 30, *, stride: int = 1, output_range: Any = None) -> Any:
        """Open-loop multi-step prediction error per horizon, in output units and normalised by the
        outputs' range (see :func:`koopmpc.prediction.prediction_errors`; returns its
        :class:`~koopmpc.prediction.PredictionErrors`)."""
        return prediction_errors(self, data, horizons, stride=stride, output_range=output_range)

    def to_statespace(self) -> Any:
        """A python-control discrete-time ``StateSpace`` (needs python-control: ``pip install control``,
        also part of the ``all`` extra)."""
        control = require("control", "all", "KoopmanModel.to_statespace")
        return control.ss(self._A, self._B, self._C, np.zeros((self.n_outputs, self.n_inputs)), self._dt)

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> Path:
        """Write the model (matrices, dt, observables, fit info) to NPZ, without pickle.

        A SHA-256 checksum of the content is stored and verified by :meth:`load`; it catches
        accidental damage, not deliberate edits (it is unkeyed). The file is written atomically:
        a failed save leaves a previous file at ``path`` intact.
        """
        path = Path(path)
        arrays: dict[str, np.ndarray] = {}
        obs_json = json.dumps(_encode(self._observables.to_config(), arrays)) if self._observables else "null"
        content: dict[str, Any] = {
            "A": self._A,
            "B": self._B,
            "C": self._C,
            "dt": np.array(self._dt),
            "observables": np.array(obs_json),
            "fit_info": np.array(json.dumps(self.fit_info, default=float)),
            **arrays,
        }
        content["checksum"] = np.array(_checksum(content))
        content["format"] = np.array("koopmpc.KoopmanModel")
        content["format_version"] = np.array(MODEL_FORMAT_VERSION)
        return savez_atomic(path, **content)

    @classmethod
    def load(cls, path: str | Path) -> KoopmanModel:
        """Read a model written by :meth:`save`.

        Raises
        ------
        ModelFileError
            Missing, truncated or unreadable file, not a koopmpc model, other format version,
            checksum mismatch (the file was damaged or altered), or a field of the wrong type,
            shape or value (the message names the file and the field). The checksum is unkeyed,
            so every field is checked even when it matches (see ``docs/files.md``).
        """
        path = Path(path)
        files = read_npz(path, "koopmpc model")
        if field_str(files, "format", path, default="") != "koopmpc.KoopmanModel":
            raise ModelFileError(f"{where(path)} is not a koopmpc model file (no format 'koopmpc.KoopmanModel')")
        version = field_int(files, "format_version", path)
        if version != MODEL_FORMAT_VERSION:
            raise ModelFileError(
                f"{where(path)} has model format version {version}; this koopmpc reads {MODEL_FORMAT_VERSION}"
            )
        files.pop("format"), files.pop("format_version")
        stored = field_str(files, "checksum", path)
        files.pop("checksum")
        if stored != _checksum(files):
            raise ModelFileError(f"{where(path)} failed its checksum: the file was altered or is corrupt")
        # the checksum is unkeyed: a rewritten file passes it, so every field is checked as untrusted
        try:
            matrices = [field_array(files, key, path, ndim=2) for key in ("A", "B", "C")]
            dt = field_float(files, "dt", path, positive=True)
            config = loads_bounded(field_str(files, "observables", path))
            obs = observable_from_config(_decode(config, files)) if config is not None else None
            A, B, C = matrices
            model = cls(A, B, C, dt, observables=obs)
            fit_info = loads_bounded(field_str(files, "fit_info", path))
            if not isinstance(fit_info, dict):
                raise ModelFileError(f"{where(path, 'fit_info')} must be a JSON object, got {type(fit_info).__name__}")
            model.fit_info = fit_info
        except ModelFileError:
            raise
        except (KeyError, ValueError, TypeError, AttributeError, IndexError, ArithmeticError, RecursionError) as exc:
            raise ModelFileError(f"{where(path)} holds an invalid model: {type(exc).__name__}: {exc}") from exc
        return model


def _is_projected(obs: Observable) -> TypeGuard[Projected]:
    return isinstance(obs, Projected)


def _checksum(content: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(content):
        arr = np.asarray(content[key])
        h.update(key.encode())
        h.update(str(arr.dtype).encode() + str(arr.shape).encode())
        h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()


def _encode(config: Any, arrays: dict[str, np.ndarray]) -> Any:
    """Replace arrays in a config by references to NPZ entries."""
    if isinstance(config, np.ndarray):
        key = f"observables_array_{len(arrays)}"
        arrays[key] = config
        return {"__array__": key}
    if isinstance(config, dict):
        return {k: _encode(v, arrays) for k, v in config.items()}
    if isinstance(config, (list, tuple)):
        return [_encode(v, arrays) for v in config]
    return config


def _decode(config: Any, files: dict[str, np.ndarray]) -> Any:
    if isinstance(config, dict):
        if set(config) == {"__array__"}:
            return files[config["__array__"]]
        return {k: _decode(v, files) for k, v in config.items()}
    if isinstance(config, list):
        return [_decode(v, files) for v in config]
    return config
