"""State estimation for lifted models: the lifted Kalman filter and its noise covariances.

:class:`LiftedKalmanFilter` estimates the lifted state ``z`` of ``z+ = A z + B u + w``,
``y = C z + v`` from noisy marker data with lost readings (NaN), optionally with a constant
output or input disturbance for offset-free control. :func:`estimate_process_noise` (a reduced
model: :func:`estimate_lifted_process_noise`; :func:`model_process_noise` picks the one a model
needs) and :func:`estimate_measurement_noise` estimate ``Q`` and ``R`` from recordings;
:func:`noise_model` gives both covariances a model's filter needs from its residuals.
"""

from koopmpc.estimation.kalman import LiftedKalmanFilter, fill_missing_history
from koopmpc.estimation.noise import (
    NoiseModel,
    estimate_lifted_process_noise,
    estimate_measurement_noise,
    estimate_process_noise,
    model_process_noise,
    noise_model,
)

__all__ = [
    "LiftedKalmanFilter",
    "NoiseModel",
    "estimate_lifted_process_noise",
    "estimate_measurement_noise",
    "estimate_process_noise",
    "fill_missing_history",
    "model_process_noise",
    "noise_model",
]
