"""Worst-case envelope of the motion fields under joint limits (numpy and numba only).

:mod:`.limits` (the joint limits and their YAML), :mod:`.search` (branch and bound,
rigorous upper bounds and witnesses), :mod:`.scaling` (the time scale that keeps a
Cartesian budget), :mod:`.cli` (``hyperkin envelope``).
"""

from .limits import JointLimits, read_joint_limits, write_joint_limits
from .scaling import budget_scale
from .search import Envelope, OrderEnvelope, envelope

__all__ = [
    "JointLimits",
    "budget_scale",
    "read_joint_limits",
    "write_joint_limits",
    "Envelope",
    "OrderEnvelope",
    "envelope",
]
