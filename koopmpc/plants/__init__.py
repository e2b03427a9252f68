"""Plants: the simulated helical inertial soft arm (``docs/plant.md``), needing the ``sim`` extra.

:class:`ArmSpec` is the picklable recipe experiments pass around (seed, sensing, mismatch, a
:class:`Push` on the tip). Importing this package does not import MuJoCo; constructing a
:class:`HelicalArm` does.
"""

from koopmpc.plants.arm_spec import ArmSpec, Push, PushedArm, side_load
from koopmpc.plants.helical_arm import HelicalArm, SimulationError
from koopmpc.plants.mjcf import arm_mjcf, marker_layout
from koopmpc.plants.parameters import PLANT_VERSION, ArmParameters

__all__ = [
    "PLANT_VERSION",
    "ArmParameters",
    "ArmSpec",
    "HelicalArm",
    "Push",
    "PushedArm",
    "SimulationError",
    "arm_mjcf",
    "marker_layout",
    "side_load",
]
