"""Joint limits of the envelope: positions, velocities, accelerations and jerks per joint.

The contract shared by the reader (:func:`read_joint_limits`: ros2_control / MoveIt
``joint_limits.yaml``), the search (:mod:`.search`) and the time-scaling inverse
(:mod:`.scaling`).

The file format, as ros2_control's ``joint_limits`` package and MoveIt spell it::

    joint_limits:
      <joint>:
        has_position_limits: true      # min_position, max_position  [rad or m]
        min_position: -2.96
        max_position: 2.96
        has_velocity_limits: true      # max_velocity                [rad/s or m/s]
        max_velocity: 1.71
        has_acceleration_limits: true  # max_acceleration            [rad/s² or m/s²]
        max_acceleration: 8.57
        has_jerk_limits: true          # max_jerk                    [rad/s³ or m/s³]
        max_jerk: 85.7

Rules (MoveIt's ``RobotModelLoader``; ros2_control agrees on every file it reads): a
``has_*_limits`` flag, when given, decides; without it a ``max_*`` value switches the limit
on. ``max_deceleration`` (ros2_control), when on, widens the acceleration bound to
max(acceleration, deceleration): the envelope bounds |q̈| whichever way it points.
Position and velocity default to the URDF's. A joint without a position range (a
``continuous`` joint, or a revolute URDF joint without limits) spans the full circle (−π,
π]: its fields depend on q only through sin q, cos q, so that range is every configuration,
not an assumption — unless a mimic follows it with a multiplier that is not a whole number,
or a prismatic mimic does (then the file must give the range). A position range wider than
the URDF's by more than :data:`POSITION_SLACK` is an error (the robot cannot go there, so a
witness there would be no motion of the robot); a velocity above the URDF's is accepted (a
time-scaled file with s > 1 has one). Top-level keys other than ``joint_limits`` (MoveIt's
``default_velocity_scaling_factor``, …) are ignored, as are entries for URDF joints that are
not columns of q (fixed or mimic joints); ``<node>: ros__parameters: joint_limits:`` and
``robot_description_planning: joint_limits:`` are accepted too.
"""

from __future__ import annotations

import json
import math
import os
import re
import reprlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["POSITION_SLACK", "JointLimits", "read_joint_limits", "write_joint_limits"]

POSITION_SLACK = 1e-6
"""How far (rad or m) a file's position range may pass the URDF's: files round the URDF's
numbers (e.g. radians(175) = 3.0543261909900767 against the URDF's 3.054326)."""

_YAML12_FLOAT = re.compile(r"^[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?$")
_PLAIN_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_./-]*$")

MAX_LIMITS_BYTES = 1024 * 1024
"""Largest limits file read (bytes): a real one is a few kB."""

_KNOWN_KEYS = frozenset(
    [
        "has_position_limits",
        "min_position",
        "max_position",
        "has_velocity_limits",
        "max_velocity",
        "has_acceleration_limits",
        "max_acceleration",
        "has_deceleration_limits",
        "max_deceleration",
        "has_jerk_limits",
        "max_jerk",
        "has_effort_limits",
        "max_effort",
        "angle_wraparound",
        "has_soft_limits",
        "k_position",
        "k_velocity",
        "soft_lower_limit",
        "soft_upper_limit",
    ]
)


@dataclass(frozen=True, eq=False)
class JointLimits:
    """Limits per joint, in ``joint_names`` order (the model's q layout).

    ``lower``/``upper``: position range (rad or m, finite, lower <= upper);
    ``velocity``, ``acceleration``, ``jerk``: bounds of |q̇|, |q̈|, |q⃛|
    (rad/s, rad/s², rad/s³ or m/s…; finite, > 0).
    ``full_circle``: per joint, True when the range is (−π, π] only because the joint has no
    position limits (written back as ``has_position_limits: false``); default all False.
    """

    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    jerk: np.ndarray
    full_circle: tuple[bool, ...] = field(default=())

    def __post_init__(self):
        circle = tuple(bool(c) for c in self.full_circle) or (False,) * len(self.joint_names)
        if len(circle) != len(self.joint_names):
            raise ValueError(
                f"full_circle has {len(circle)} entries for {len(self.joint_names)} joints"
            )
        object.__setattr__(self, "full_circle", circle)

    def derivative_bound(self, order: int) -> np.ndarray:
        """Bound of |q^(order)| per joint, order 1 (velocity) .. 3 (jerk)."""
        table = {1: self.velocity, 2: self.acceleration, 3: self.jerk}
        if order not in table:
            raise ValueError(f"joint limits give derivative orders 1..3, not {order}")
        return table[order]

    def scaled(self, s: float) -> "JointLimits":
        """Time scaled by s: (s·v, s²·a, s³·j), positions unchanged (derivative k scales s^k)."""
        if not (isinstance(s, (int, float, np.floating)) and math.isfinite(s) and s > 0):
            raise ValueError(f"time scale s must be a finite number > 0, got {s!r}")
        return JointLimits(
            self.joint_names,
            self.lower,
            self.upper,
            self.velocity * s,
            self.acceleration * s**2,
            self.jerk * s**3,
            self.full_circle,
        )


# ----------------------------------------------------------------------------- reading


def _load_yaml(path_or_text):
    """(data, where): a Path or a one-line str is a file, a str with a newline is YAML text."""
    import yaml

    if isinstance(path_or_text, str) and "\n" in path_or_text:
        text, where = path_or_text, "<string>"
    elif isinstance(path_or_text, (str, os.PathLike)):
        path = os.fspath(path_or_text)
        if os.path.isdir(path):
            raise ValueError(f"limits path {path!r} is a directory, not a joint_limits.yaml")
        if not os.path.isfile(path):
            raise ValueError(f"limits file not found: {path!r}")
        if os.path.getsize(path) > MAX_LIMITS_BYTES:
            raise ValueError(f"limits file {path!r} is larger than {MAX_LIMITS_BYTES} bytes")
        try:
            text = Path(path).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ValueError(f"cannot read limits file {path!r}: {exc}") from None
        where = repr(path)
    else:
        raise ValueError(f"limits must be a path or YAML text, got {type(path_or_text).__name__}")
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        problem = getattr(exc, "problem", None) or " ".join(str(exc).split())
        mark = getattr(exc, "problem_mark", None)
        at = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        raise ValueError(f"limits {where} is not YAML: {problem}{at}") from None
    return data, where


def _joint_limits_mapping(data, where: str) -> dict:
    """The ``joint_limits`` mapping: top level, ``<ns>: joint_limits`` or
    ``<node>: ros__parameters: joint_limits``."""
    if data is None:
        raise ValueError(f"limits {where} is empty (expected a 'joint_limits:' mapping)")
    if not isinstance(data, dict):
        raise ValueError(
            f"limits {where} is a YAML {type(data).__name__}, not a mapping with 'joint_limits:'"
        )
    if "joint_limits" in data:
        found = [data["joint_limits"]]
    else:
        found = []
        for value in data.values():
            if isinstance(value, dict) and isinstance(value.get("ros__parameters"), dict):
                value = value["ros__parameters"]
            if isinstance(value, dict) and "joint_limits" in value:
                found.append(value["joint_limits"])
        if len(found) > 1:
            raise ValueError(f"limits {where} has {len(found)} 'joint_limits' mappings, not one")
    if not found:
        raise ValueError(f"limits {where} has no 'joint_limits' mapping")
    mapping = found[0]
    if not isinstance(mapping, dict) or not mapping:
        raise ValueError(
            f"limits {where}: 'joint_limits' must map joint names to their limits, "
            f"got {type(mapping).__name__ if mapping else 'nothing'}"
        )
    return mapping


def _short(value) -> str:
    """repr of a YAML value, cut short (an alias bomb's full repr would not end)."""
    short = reprlib.Repr()  # Python 3.11: no keyword arguments
    short.maxlevel, short.maxlist, short.maxdict = 2, 4, 4
    short.maxstring = short.maxother = 40
    return short.repr(value)


def _flag(entry: dict, key: str, joint: str):
    """A ``has_*`` flag: True, False or None (absent)."""
    value = entry.get(key)
    if value is None or isinstance(value, bool):
        return value
    raise ValueError(f"joint {joint!r}: {key} must be true or false, got {_short(value)}")


def _number(entry: dict, key: str, joint: str):
    """A limit value as float (None when absent); YAML ints count, bools and strings do not."""
    if key not in entry:
        return None
    value = entry[key]
    if isinstance(value, str) and _YAML12_FLOAT.match(value.strip()):
        value = float(value)  # 1e3: a float in YAML 1.2 (ros2 params), a str to PyYAML
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"joint {joint!r}: {key} must be a number, got {_short(value)}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"joint {joint!r}: {key} must be finite, got {value!r}")
    return value


def _limit_on(entry: dict, kind: str, joint: str):
    """The ``max_<kind>`` value when the limit is on, else None (the flag decides if given)."""
    flag = _flag(entry, f"has_{kind}_limits", joint)
    value = _number(entry, f"max_{kind}", joint)
    if flag is False:
        return None
    if flag is True and value is None:
        raise ValueError(f"joint {joint!r}: has_{kind}_limits is true but max_{kind} is missing")
    if value is not None and value <= 0:
        raise ValueError(f"joint {joint!r}: max_{kind} must be > 0, got {value!r}")
    return value


def _joint_kinds(model) -> list[str]:
    """'revolute' (also continuous) or 'prismatic' per column of q."""
    from ..kinematics import PRISMATIC

    kinds = []
    for name in model.joint_names:
        link = model.link_joint_names.index(name)
        kinds.append("prismatic" if model.kind[link] == PRISMATIC else "revolute")
    return kinds


def _position_range(entry, joint, urdf_lo, urdf_hi, kind):
    """(lower, upper, full_circle) of one joint: the file's range, else the URDF's, else
    (−π, π] for a revolute joint without limits."""
    flag = _flag(entry, "has_position_limits", joint)
    lo = _number(entry, "min_position", joint)
    hi = _number(entry, "max_position", joint)
    if flag is False or (flag is None and lo is None and hi is None):
        lo = hi = None
    elif flag is True and lo is None and hi is None:
        raise ValueError(
            f"joint {joint!r}: has_position_limits is true but min_position and max_position "
            "are missing"
        )
    lo = urdf_lo if lo is None else lo
    hi = urdf_hi if hi is None else hi
    if math.isinf(lo) and math.isinf(hi) and kind == "revolute":
        return -math.pi, math.pi, True
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(
            f"joint {joint!r} ({kind}) has no position limits in the file nor the URDF "
            "(the envelope would be infinite)"
        )
    if lo > hi:
        raise ValueError(f"joint {joint!r}: min_position {lo!r} > max_position {hi!r}")
    if lo < urdf_lo - POSITION_SLACK or hi > urdf_hi + POSITION_SLACK:
        raise ValueError(
            f"joint {joint!r}: position range [{lo!r}, {hi!r}] is outside the URDF's "
            f"[{urdf_lo!r}, {urdf_hi!r}]"
        )
    return lo, hi, False


def _joint_row(entry, joint, model, column, kind):
    """(lower, upper, velocity, acceleration, jerk, full_circle) of one joint."""
    unknown = [key for key in entry if key not in _KNOWN_KEYS]
    if unknown:
        raise ValueError(f"joint {joint!r}: unknown key {_short(unknown[0])} in joint_limits")
    lo, hi, circle = _position_range(
        entry, joint, float(model.lower[column]), float(model.upper[column]), kind
    )
    velocity = _limit_on(entry, "velocity", joint)
    if velocity is None:
        velocity = float(model.velocity_limit[column])
        if not math.isfinite(velocity):
            raise ValueError(
                f"joint {joint!r} has no velocity limit in the file nor the URDF "
                "(the envelope would be infinite)"
            )
    acceleration = _limit_on(entry, "acceleration", joint)
    deceleration = _limit_on(entry, "deceleration", joint)
    if acceleration is None:
        raise ValueError(
            f"joint {joint!r} has no acceleration limit (max_acceleration; the envelope "
            "would be infinite)"
        )
    if deceleration is not None:
        acceleration = max(acceleration, deceleration)
    jerk = _limit_on(entry, "jerk", joint)
    if jerk is None:
        raise ValueError(
            f"joint {joint!r} has no jerk limit (max_jerk; the envelope would be infinite)"
        )
    return lo, hi, velocity, acceleration, jerk, circle


def _check_full_circle_followers(model, circle) -> None:
    """(−π, π] covers every configuration of a full-circle joint only if every joint it
    drives (itself and its mimics) turns by a whole multiple of it: a mimic with multiplier
    0.5, or a prismatic mimic, reaches new poses on the next turn — refused, naming both."""
    from ..kinematics import FIXED, REVOLUTE

    names = model.link_joint_names
    for link in np.flatnonzero(np.asarray(model.kind) != FIXED):
        column = int(model.q_index[link])
        if not circle[column]:
            continue
        m = float(model.multiplier[link])
        if model.kind[link] == REVOLUTE and m == round(m):
            continue
        raise ValueError(
            f"joint {model.joint_names[column]!r} has no position limits (the full circle is "
            f"assumed), but joint {names[link]!r} follows it with multiplier {m!r}"
            f"{'' if model.kind[link] == REVOLUTE else ' (prismatic)'}, so (−π, π] is not "
            "every configuration: give min_position and max_position"
        )


def read_joint_limits(path_or_text, model) -> JointLimits:
    """JointLimits of ``model`` (a :class:`~hyperkin_ros.kinematics.KinematicModel`) from a
    ros2_control / MoveIt ``joint_limits.yaml`` (a path, or YAML text containing a newline).

    Raises ``ValueError`` with one line naming the problem (see the module docstring).
    """
    data, where = _load_yaml(path_or_text)
    mapping = _joint_limits_mapping(data, where)
    urdf_joints = {j.name for j in model.urdf.robot.joints} if model.urdf is not None else set()
    columns = {name: c for c, name in enumerate(model.joint_names)}
    for name, entry in mapping.items():
        if name not in columns and name not in urdf_joints:
            raise ValueError(
                f"limits {where}: joint {name!r} is not in the URDF "
                f"(its joints: {', '.join(model.joint_names)})"
            )
        if not isinstance(entry, dict):
            raise ValueError(f"limits {where}: joint {name!r} must map keys to values")
    missing = [name for name in model.joint_names if name not in mapping]
    if missing:
        raise ValueError(
            f"limits {where} has no entry for joint {missing[0]!r} (every joint needs "
            "max_acceleration and max_jerk)"
        )
    kinds = _joint_kinds(model)
    rows = [
        _joint_row(mapping[name], name, model, c, kinds[c])
        for c, name in enumerate(model.joint_names)
    ]
    lo, hi, vel, acc, jerk, circle = zip(*rows)
    _check_full_circle_followers(model, circle)
    return JointLimits(
        tuple(model.joint_names),
        np.array(lo, dtype=float),
        np.array(hi, dtype=float),
        np.array(vel, dtype=float),
        np.array(acc, dtype=float),
        np.array(jerk, dtype=float),
        tuple(bool(c) for c in circle),
    )


# ----------------------------------------------------------------------------- writing


def _yaml_float(x) -> str:
    """repr of a float, with a '.' before any exponent (PyYAML reads 1e-05 as a string)."""
    text = repr(float(x))
    mantissa, e, exponent = text.partition("e")
    if e and "." not in mantissa:
        text = f"{mantissa}.0e{exponent}"
    return text


def _yaml_key(name: str) -> str:
    """A joint name as a YAML key: plain when safe, else double-quoted (JSON is YAML)."""
    return name if _PLAIN_KEY.match(name) else json.dumps(name)


def _joint_lines(limits: JointLimits, i: int) -> list[str]:
    """The YAML lines of joint i (floats as repr, so reading them back is exact)."""
    circle = limits.full_circle[i]
    lines = [f"  {_yaml_key(limits.joint_names[i])}:"]
    if circle:
        lines.append("    has_position_limits: false  # continuous: the full circle")
    else:
        lines += [
            "    has_position_limits: true",
            f"    min_position: {_yaml_float(limits.lower[i])}",
            f"    max_position: {_yaml_float(limits.upper[i])}",
        ]
    for kind, values in (
        ("velocity", limits.velocity),
        ("acceleration", limits.acceleration),
        ("jerk", limits.jerk),
    ):
        lines += [f"    has_{kind}_limits: true", f"    max_{kind}: {_yaml_float(values[i])}"]
    return lines


def write_joint_limits(limits: JointLimits, path, *, comment: str | None = None) -> None:
    """Write ``limits`` as a ros2_control / MoveIt ``joint_limits.yaml``; ``comment`` lines
    go first as ``#`` lines. :func:`read_joint_limits` of the file gives ``limits`` back
    exactly."""
    lower, upper = np.asarray(limits.lower, float), np.asarray(limits.upper, float)
    if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper)) and np.all(lower <= upper)):
        raise ValueError("cannot write limits: positions must be finite with lower <= upper")
    for name, values in (
        ("velocity", limits.velocity),
        ("acceleration", limits.acceleration),
        ("jerk", limits.jerk),
    ):
        values = np.asarray(values, dtype=float)
        if not (np.all(np.isfinite(values)) and np.all(values > 0)):
            raise ValueError(f"cannot write limits: {name} must be finite and > 0")
    lines = [f"# {line}".rstrip() for line in (comment or "").splitlines()]
    lines.append("joint_limits:")
    for i in range(len(limits.joint_names)):
        lines += _joint_lines(limits, i)
    try:
        Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"cannot write limits file {os.fspath(path)!r}: {exc}") from None
