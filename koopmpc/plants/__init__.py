"""Plants: the simulated helical inertial soft arm (``docs/plant.md``), needing the ``sim`` extra.

Importing this package does not import MuJoCo; constructing a :class:`HelicalArm` does.
"""

from koopmpc.plants.helical_arm import HelicalArm, SimulationError
from koopmpc.plants.mjcf import arm_mjcf, marker_layout
from koopmpc.plants.parameters import PLANT_VERSION, ArmParameters

__all__ = ["PLANT_VERSION", "ArmParameters", "HelicalArm", "SimulationError", "arm_mjcf", "marker_layout"]
