"""The model check of :class:`~koopmpc.control.KoopmanController`: can the state be estimated from the outputs?

A lifted model whose lift leaves a share of the outputs' variance unreconstructed (the paper's
mode-power truncation: its coordinates are a few Koopman eigenfunctions of the delay window) has
a state the measurements cannot tell: a filter fed its residual covariances pushes what the
markers hold beyond ``C z`` into the state, and the closed loop runs away on the arm. Such a
model is run as an internal model instead: the state follows the model from its lifted start and
only the output disturbance takes up the measurements (``docs/closed_loop.md``, "Reduced models").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["LIFT_UNEXPLAINED_MAX", "ModelCheck", "model_check"]

#: Largest share of the outputs' variance on ``data`` the lift may leave unreconstructed before the state
#: is no longer estimated from the measurements (``estimation="auto"``). The arm's full and balanced
#: models: 0-0.5%; the paper's mode-power truncation: 10-42% (``docs/closed_loop.md``, "Reduced models").
LIFT_UNEXPLAINED_MAX = 0.01
INTERNAL_MODEL_PROCESS_SCALE = 1e-8  # on the process noise in the internal-model estimation
#: Factors on the default rate weight and disturbance walk in the internal-model estimation (the arm's
#: mode truncations run away with S x1 and 1 mm^2, settle with x10 and 0.1-1 mm^2; x3 chosen on seeds 102-103).
INTERNAL_MODEL_RATE_FACTOR = 10.0
INTERNAL_MODEL_DISTURBANCE_FACTOR = 3.0


@dataclass(frozen=True, slots=True)
class ModelCheck:
    """How the model was judged at construction, and the estimation chosen from it.

    Attributes
    ----------
    unexplained_fraction : float or None
        Share of the outputs' variance on ``data`` that ``model.lift`` cannot reconstruct
        (:attr:`NoiseModel.unexplained_fraction`); None without ``data``/``noise``.
    estimation : {"filter", "internal_model"}
        ``"filter"``: the lifted state is estimated from the measurements (the model's residual
        covariances). ``"internal_model"``: the state follows the model from its lifted start and
        only the output disturbance takes up the measurements (internal model control).
    message : str
        Why (empty for the filter chosen on a consistent model).
    """

    unexplained_fraction: float | None
    estimation: str
    message: str = ""


def model_check(noise: Any, estimation: str = "auto") -> ModelCheck:
    """The :class:`ModelCheck` of a model from its noise model, as :class:`KoopmanController` makes it.

    Parameters
    ----------
    noise : NoiseModel or None
        The model's :func:`~koopmpc.estimation.noise_model` on data it was not fitted on (None:
        covariances given by hand, nothing to judge).
    estimation : {"auto", "filter", "internal_model"}
        The controller's ``estimation`` keyword.

    Returns
    -------
    ModelCheck
    """
    frac = None if noise is None else float(noise.unexplained_fraction)
    if estimation == "filter":
        return ModelCheck(frac, "filter")
    if estimation == "internal_model":
        return ModelCheck(frac, "internal_model", "internal-model estimation requested")
    if frac is not None and frac > LIFT_UNEXPLAINED_MAX:
        return ModelCheck(frac, "internal_model", (
            f"the model's lift leaves {100 * frac:.1f}% of the outputs' variance on data unreconstructed "
            f"(> {100 * LIFT_UNEXPLAINED_MAX:g}%): its state cannot be estimated from the measurements, so it "
            "follows the model's prediction and only the output disturbance is estimated (internal model "
            "control, rate weight x10, disturbance walk x3; docs/closed_loop.md)"))
    return ModelCheck(frac, "filter")
