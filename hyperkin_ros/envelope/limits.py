"""Joint limits of the envelope: positions, velocities, accelerations and jerks per joint.

The contract shared by the reader (``read_joint_limits``: ros2_control / MoveIt
``joint_limits.yaml``), the search (:mod:`.search`) and the time-scaling inverse.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["JointLimits"]


@dataclass(frozen=True, eq=False)
class JointLimits:
    """Limits per joint, in ``joint_names`` order (the model's q layout).

    ``lower``/``upper``: position range (rad or m, finite, lower <= upper);
    ``velocity``, ``acceleration``, ``jerk``: bounds of |q̇|, |q̈|, |q⃛|
    (rad/s, rad/s², rad/s³ or m/s…; finite, > 0).
    """

    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray

    def derivative_bound(self, order: int) -> np.ndarray:
        """Bound of |q^(order)| per joint, order 1 (velocity) .. 3 (jerk)."""
        table = {1: self.velocity, 2: self.acceleration, 3: self.jerk}
        if order not in table:
            raise ValueError(f"joint limits give derivative orders 1..3, not {order}")
        return table[order]

    def scaled(self, s: float) -> "JointLimits":
        """Time scaled by s: (s·v, s²·a, s³·j), positions unchanged (derivative k scales s^k)."""
        return JointLimits(
            self.joint_names,
            self.lower,
            self.upper,
            self.velocity * s,
            self.acceleration * s**2,
            self.jerk * s**3,
        )
