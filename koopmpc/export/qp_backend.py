"""The exported controller's QP solver as an MPC backend: moved to :mod:`koopmpc.control.kqp` (re-exported here)."""

from koopmpc.control.kqp import KQP_STATUS, KQPSolver, csr_rows, inverse_cholesky

__all__ = ["KQP_STATUS", "KQPSolver", "csr_rows", "inverse_cholesky"]
