"""Worst-case envelope of the motion fields under joint limits (numpy and numba only).

:mod:`.limits` (the joint limits and their YAML), :mod:`.search` (branch and bound,
rigorous upper bounds and witnesses), :mod:`.cli` (``hyperkin envelope``).
"""

from .limits import JointLimits

__all__ = ["JointLimits"]
