"""Message types of the bag tools: topic and type names, the ``rosbags`` typestore, CDR of joint
messages.

The ``hyperkin_msgs`` types are registered in the ``rosbags`` typestore from the
package's ``.msg`` files (share directory when installed, else the source
checkout): one source of truth.
"""

from __future__ import annotations

import dataclasses
from functools import lru_cache
from pathlib import Path

import numpy as np

JOINT_STATE = "sensor_msgs/msg/JointState"
JOINT_JET = "hyperkin_msgs/msg/JointJet"
JOINT_TYPES = (JOINT_STATE, JOINT_JET)
TRAJECTORY_TYPE = "trajectory_msgs/msg/JointTrajectory"
FIELDS_TYPE = "hyperkin_msgs/msg/MotionFieldArray"
BOUNDS_TYPE = "hyperkin_msgs/msg/JerkBoundArray"
FIELDS_TOPIC = "/hyperkin/motion_fields"
BOUNDS_TOPIC = "/hyperkin/jerk_bounds"
_SOURCE_ROOT = Path(__file__).resolve().parent.parent.parent


def msg_dir() -> Path:
    """Directory with the ``hyperkin_msgs`` ``.msg`` files: share dir when installed, else the
    checkout."""
    tried = []
    try:
        from ament_index_python.packages import get_package_share_directory

        d = Path(get_package_share_directory("hyperkin_msgs")) / "msg"
        tried.append(str(d))
        if any(d.glob("*.msg")):
            return d
    except Exception:  # not installed / no ament index
        pass
    d = _SOURCE_ROOT / "hyperkin_msgs" / "msg"
    tried.append(str(d))
    if any(d.glob("*.msg")):
        return d
    raise FileNotFoundError(f"hyperkin_msgs .msg files not found (tried {', '.join(tried)})")


@lru_cache(maxsize=1)
def typestore():
    """A ROS 2 Jazzy ``rosbags`` typestore with the ``hyperkin_msgs`` types registered from their
    .msg files."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for f in sorted(msg_dir().glob("*.msg")):
        types.update(get_types_from_msg(f.read_text(), f"hyperkin_msgs/msg/{f.stem}"))
    ts.register(types)
    return ts


def header(ts, sec: int, nsec: int, frame: str):
    """A ``std_msgs/Header`` of the typestore ``ts``."""
    return ts.types["std_msgs/msg/Header"](
        stamp=ts.types["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=int(nsec)),
        frame_id=frame,
    )


def encode_joint_state(
    stamp_ns: int, names, position, velocity=(), effort=(), frame_id: str = ""
) -> bytes:
    """CDR bytes of a sensor_msgs/JointState (for tests, benchmarks and tools); stamp in ns."""
    ts = typestore()
    msg = ts.types[JOINT_STATE](
        header=header(ts, stamp_ns // 10**9, stamp_ns % 10**9, frame_id),
        name=list(names),
        position=np.asarray(position, float),
        velocity=np.asarray(velocity, float),
        effort=np.asarray(effort, float),
    )
    return bytes(ts.serialize_cdr(msg, JOINT_STATE))


def encode_joint_jet(
    stamp_ns: int, names, position, derivs, frame_id: str = "", seq: int = 0
) -> bytes:
    """CDR bytes of a hyperkin_msgs/JointJet from q (dof,) and derivatives (n, dof) (``seq``:
    0 = not set)."""
    ts = typestore()
    d = np.asarray(derivs, float).reshape(-1, len(names))
    rows = [d[j] if j < len(d) else np.zeros(0) for j in range(3)]
    higher = d[3:].reshape(-1) if len(d) > 3 else np.zeros(0)
    msg = ts.types[JOINT_JET](
        header=header(ts, stamp_ns // 10**9, stamp_ns % 10**9, frame_id),
        name=list(names),
        position=np.asarray(position, float),
        velocity=rows[0],
        acceleration=rows[1],
        jerk=rows[2],
        higher=higher,
        **(
            {"seq": int(seq)}
            if "seq" in {f.name for f in dataclasses.fields(ts.types[JOINT_JET])}
            else {}
        ),
    )
    return bytes(ts.serialize_cdr(msg, JOINT_JET))
