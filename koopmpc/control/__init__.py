"""Controllers for lifted models: the paper's LQR baseline and constrained MPC.

Both share an :class:`InputMap` (decision variables, their bounds, and the map to the plant's
valve signals, exhaust ``v = 1 - u``) and the steady-state target of a pose
(:func:`steady_state_target`). :class:`KoopmanController` puts the lifted Kalman filter, the MPC
and the input map together for a lab's loop. ``import koopmpc.control`` imports neither MuJoCo, matplotlib
nor dask.
"""

from koopmpc.control.controller import ControllerStatus, KoopmanController
from koopmpc.control.input_map import InputMap
from koopmpc.control.lqr import LQR, LQRPlan, LQRStatus
from koopmpc.control.model_check import ModelCheck, model_check
from koopmpc.control.mpc import MPC, MPCPlan, MPCStatus
from koopmpc.control.steady_state import (
    SteadyState,
    SteadyStateSolver,
    natural_z_ref,
    steady_state_target,
)

__all__ = [
    "LQR",
    "MPC",
    "ControllerStatus",
    "InputMap",
    "KoopmanController",
    "LQRPlan",
    "LQRStatus",
    "MPCPlan",
    "MPCStatus",
    "ModelCheck",
    "SteadyState",
    "SteadyStateSolver",
    "model_check",
    "natural_z_ref",
    "steady_state_target",
]
