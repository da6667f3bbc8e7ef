"""ROS 2 node ``hyperkin``: live per-link motion fields and jerk bounds.

* :mod:`.handler` — validation, joint matching, estimation, the outputs of the one pipeline
  (:mod:`hyperkin_ros.pipeline`), :data:`REASONS`; no rclpy (unit tests, fuzzers).
* :mod:`.loss` — samples lost before the node saw them.
* :mod:`.params` — every parameter, declared and validated in one place.
* :mod:`.jet_input` — JointJet CDR bytes in (decoder; the steady-stream reader).
* :mod:`.outputs` — the two outputs as CDR bytes (:mod:`hyperkin_ros.wire`).
* :mod:`.node` — the rclpy plumbing; :mod:`.diagnostics`; :mod:`.main` — ``hyperkin_node``.

See ``config/hyperkin.yaml`` for every parameter.
"""

from .handler import MAX_JOINT_NAMES, REASONS, HandlerConfig, InputHandler, Output, Rejection
from .main import main, make_executor, spin_until

__all__ = [
    "HandlerConfig",
    "InputHandler",
    "Output",
    "Rejection",
    "REASONS",
    "MAX_JOINT_NAMES",
    "HyperkinNode",
    "main",
    "make_executor",
    "spin_until",
]


def __getattr__(name):  # HyperkinNode needs rclpy: imported on first use only
    if name == "HyperkinNode":
        from .node import HyperkinNode

        return HyperkinNode
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
