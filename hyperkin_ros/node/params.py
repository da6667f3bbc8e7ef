"""The node's parameters: declared, described and validated in one place.

:data:`PARAMETERS` lists every parameter with its default, type, description and check;
:func:`declare` declares them on a node (descriptors, ranges) and validates the start-up
values with the same checks that :func:`validate` applies to run-time changes, so a bad value
is refused with the same reason either way.  config/hyperkin.yaml mirrors this table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

__all__ = [
    "Param",
    "PARAMETERS",
    "declare",
    "declare_links",
    "declare_link_limits",
    "link_limits",
    "validate",
    "RELIABILITY",
]

RELIABILITY = ("reliable", "best_effort")


def _ge(lo: float, what: str) -> Callable:
    def check(v):
        if v is None or math.isnan(float(v)) or float(v) < lo:
            raise ValueError(f"{what} must be >= {lo:g}, got {v}")

    return check


def _gt(lo: float, what: str) -> Callable:
    def check(v):
        if v is None or math.isnan(float(v)) or not float(v) > lo:
            raise ValueError(f"{what} must be > {lo:g}, got {v}")

    return check


def _finite_ge(lo: float, what: str) -> Callable:
    def check(v):
        if v is None or not math.isfinite(float(v)) or float(v) < lo:
            raise ValueError(f"{what} must be finite and >= {lo:g}, got {v}")

    return check


def _finite_gt(lo: float, what: str) -> Callable:
    def check(v):
        if v is None or not math.isfinite(float(v)) or not float(v) > lo:
            raise ValueError(f"{what} must be finite and > {lo:g}, got {v}")

    return check


def _int_ge(lo: int, what: str) -> Callable:
    def check(v):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ValueError(f"{what} must be an integer >= {lo}, got {v!r}")

    return check


def _one_of(options, what: str) -> Callable:
    def check(v):
        if v not in options:
            raise ValueError(f"{what} must be one of {', '.join(options)}, got {v!r}")

    return check


@dataclass(frozen=True)
class Param:
    name: str
    default: Any
    description: str
    read_only: bool = True
    check: Callable | None = None
    integer_range: tuple[int, int] | None = None


PARAMETERS: tuple[Param, ...] = (
    Param(
        "robot_description",
        "",
        "URDF XML string (highest precedence); changing it at run time swaps the "
        "model (a URDF that does not parse is refused)",
        read_only=False,
    ),
    Param(
        "urdf_path",
        "",
        "path of a URDF file (used when robot_description is empty)",
        read_only=False,
    ),
    Param(
        "robot_description_topic",
        "robot_description",
        "std_msgs/String topic (transient local, reliable, depth 1; relative to the node's "
        "namespace) followed when robot_description, urdf_path and use_bundled_model are unset; "
        "a new URDF on it replaces the model between samples, a bad one is refused ('' disables)",
    ),
    Param(
        "use_bundled_model",
        False,
        "use the bundled iiwa 7 (config/urdf/iiwa7.urdf) and do not follow the topic "
        "(hyperkin_demo and make demo set it); ignored when robot_description or urdf_path is set",
    ),
    Param(
        "robot_description_timeout",
        2.0,
        "seconds to wait for a robot_description on the topic before falling back to the "
        "bundled iiwa 7 with a WARN (a description arriving later still replaces it); "
        "0: wait forever",
        check=_ge(0, "robot_description_timeout"),
    ),
    Param(
        "order",
        3,
        "derivative order n of the fields (1 velocity, 2 +acceleration, 3 +jerk, ...)",
        integer_range=(1, 32),
    ),
    Param(
        "joint_jet_topic",
        "joint_jet",
        "hyperkin_msgs/JointJet input, relative to the node's namespace ('' disables)",
    ),
    Param(
        "joint_states_topic",
        "joint_states",
        "sensor_msgs/JointState input (derivatives estimated), "
        "relative to the node's namespace ('' disables)",
    ),
    Param(
        "frame_prefix",
        "",
        "prefix of every published frame id (as robot_state_publisher's), e.g. 'robot1/'",
    ),
    Param(
        "time_jump_reset",
        1.0,
        "a stamp more than this many seconds before the last accepted one is a "
        "time jump (bag loop, simulation reset): the stream state restarts instead of rejecting",
        check=_gt(0, "time_jump_reset"),
    ),
    Param(
        "joint_states.max_age",
        0.1,
        "joints split over several JointState messages are merged: each sample uses every "
        "joint's latest value (extrapolated) if at most this many seconds old, else stale_joint",
        check=_gt(0, "joint_states.max_age"),
    ),
    Param(
        "jerk_limit",
        0.0,
        "global jerk limit of every link, m/s^3 (0 or inf: no limit)",
        read_only=False,
        check=_ge(0, "jerk_limit"),
    ),
    Param(
        "publish_markers",
        True,
        "publish ~/markers (visualization_msgs/MarkerArray arrows)",
        read_only=False,
    ),
    Param(
        "marker_max_rate",
        30.0,
        "maximum ~/markers rate in Hz (RViz needs no more; 0: one per sample)",
        read_only=False,
        check=_ge(0, "marker_max_rate"),
    ),
    Param(
        "marker_time_scale",
        0.1,
        "marker arrow length = |d^j o/dt^j| * scale^j (s)",
        read_only=False,
        check=_gt(0, "marker_time_scale"),
    ),
    Param(
        "qos.input_reliability",
        "reliable",
        "JointJet input: reliable | best_effort (JointState is "
        "best effort, which connects to reliable and best-effort publishers alike; override with "
        "qos_overrides.<topic>.subscription.reliability)",
        check=_one_of(RELIABILITY, "qos.input_reliability"),
    ),
    Param(
        "qos.input_depth",
        500,
        "inputs: keep-last depth (500: a 0.5 s stall of the node at 1 kHz loses nothing)",
        check=_ge(1, "qos.input_depth"),
    ),
    Param(
        "qos.output_reliability",
        "reliable",
        "outputs: reliable | best_effort",
        check=_one_of(RELIABILITY, "qos.output_reliability"),
    ),
    Param(
        "qos.output_depth",
        500,
        "outputs: keep-last depth (500: a reliable reader may fall 0.5 s behind at 1 kHz)",
        check=_ge(1, "qos.output_depth"),
    ),
    Param(
        "estimator.window",
        0,
        "JointState estimator: samples in a fixed causal polynomial fit; 0 (default): "
        "self-tuned per joint and derivative from the data's noise (window, degree and sigma)",
        read_only=False,
        check=_int_ge(0, "estimator.window"),
    ),
    Param(
        "estimator.degree",
        0,
        "JointState estimator: polynomial degree of a fixed window (0: same as order; "
        "the self-tuned fit picks its own)",
        read_only=False,
        check=_int_ge(0, "estimator.degree"),
    ),
    Param(
        "estimator.timeout",
        0.1,
        "JointState estimator: a gap longer than this (s) restarts the window; a pause this "
        "long answers the samples still held (estimator.delay) with the one-sided fit",
        read_only=False,
        check=_finite_gt(0, "estimator.timeout"),
    ),
    Param(
        "estimator.use_velocity",
        True,
        "JointState estimator: fit the message velocities too",
        read_only=False,
    ),
    Param(
        "estimator.delay",
        0.05,
        "JointState estimator (self-tuned): publish each sample's fields once samples this many "
        "seconds after it have arrived, fitted on both sides, stamped with its own stamp "
        "(0: causal at the newest sample; at most 2048 samples are held)",
        read_only=False,
        check=_finite_ge(0, "estimator.delay"),
    ),
    Param(
        "estimator.time_base",
        "auto",
        "JointState estimator: stamps (true sample times) | uniform (a periodic clock, stamps "
        "with host jitter) | auto (detected from the stamps)",
        read_only=False,
        check=_one_of(("auto", "stamps", "uniform"), "estimator.time_base"),
    ),
    Param(
        "limit_confidence",
        0.0,
        "jerk-limit test at this many sigma: a link counts as exceeded when "
        "max_jerk - limit_confidence * max_jerk_sigma > limit (0: max_jerk itself)",
        read_only=False,
        check=_finite_ge(0, "limit_confidence"),
    ),
    Param(
        "bounds.capsule_radius",
        0.05,
        "radius (m) of the fallback capsule of links without geometry but with child joints",
        check=_gt(0, "bounds.capsule_radius"),
    ),
    Param(
        "bounds.point_radius",
        0.0,
        "radius (m) of the ball bounding links with neither geometry nor child "
        "joints (tool/TCP frames; 0: their origin point)",
        check=_ge(0, "bounds.point_radius"),
    ),
    Param(
        "bounds.max_mesh_bytes",
        64 * 1024 * 1024,
        "largest mesh file read (bytes; a robot_description may name any readable file): a "
        "larger one refuses the model before reading it",
        check=_ge(1, "bounds.max_mesh_bytes"),
    ),
    Param(
        "bounds.max_mesh_vertices",
        4_000_000,
        "most vertices of one mesh (binary STL: checked from its header before reading): "
        "more refuses the model",
        check=_ge(1, "bounds.max_mesh_vertices"),
    ),
    Param(
        "max_batch",
        10,
        "JointJet samples already queued are taken and computed together, up to this "
        "many (1: one at a time; capped at qos.output_depth)",
        integer_range=(1, 1000),
    ),
    Param(
        "diagnostics_period", 1.0, "period of /diagnostics (s)", check=_gt(0, "diagnostics_period")
    ),
    Param(
        "diagnostics.warn_reject_ratio",
        0.05,
        "WARN when more than this share of the period's samples were rejected",
        read_only=False,
        check=_ge(0, "diagnostics.warn_reject_ratio"),
    ),
    Param(
        "diagnostics.stale_timeout",
        1.0,
        "WARN when input stopped for longer than this (s) after having arrived",
        read_only=False,
        check=_gt(0, "diagnostics.stale_timeout"),
    ),
    Param(
        "warn_throttle",
        1.0,
        "minimum seconds between two warnings of the same reason",
        read_only=False,
        check=_ge(0, "warn_throttle"),
    ),
    Param(
        "executor",
        "events",
        "events (rclpy.experimental.EventsExecutor) | single (SingleThreadedExecutor); "
        "read by main()",
        check=_one_of(("events", "single"), "executor"),
    ),
)
"""Every parameter but ``links`` and the per-link ``jerk_limits.<link>`` (declared by the node:
``links`` is a string array defaulting to [], the limits follow the loaded model)."""

_BY_NAME = {p.name: p for p in PARAMETERS}


def validate(name: str, value) -> None:
    """``ValueError`` with the reason if ``value`` is not acceptable for parameter ``name``."""
    if name.startswith("jerk_limits."):
        _ge(0, name)(value)
        return
    p = _BY_NAME.get(name)
    if p is not None and p.check is not None:
        p.check(value)


def declare(node) -> None:
    """Declare every parameter of :data:`PARAMETERS` on ``node`` and validate its value."""
    from rcl_interfaces.msg import IntegerRange, ParameterDescriptor
    from rclpy.parameter import Parameter

    for p in PARAMETERS:
        extra = {}
        if p.integer_range is not None:
            extra["integer_range"] = [
                IntegerRange(from_value=p.integer_range[0], to_value=p.integer_range[1], step=1)
            ]
        node.declare_parameter(
            p.name,
            p.default,
            ParameterDescriptor(
                name=p.name,
                type=Parameter.Type.from_parameter_value(p.default).value,
                description=p.description,
                read_only=p.read_only,
                **extra,
            ),
        )
        validate(p.name, node.get_parameter(p.name).value)


def declare_links(node) -> None:
    """``links`` as a STRING_ARRAY defaulting to [] (a bare [] would be typed BYTE_ARRAY)."""
    from rcl_interfaces.msg import ParameterDescriptor, ParameterType
    from rclpy.exceptions import InvalidParameterTypeException, ParameterUninitializedException
    from rclpy.parameter import Parameter

    desc = ParameterDescriptor(
        name="links",
        type=ParameterType.PARAMETER_STRING_ARRAY,
        description="links to publish (empty: every URDF link except the root)",
    )
    override = node._parameter_overrides.get("links")
    if (
        override is not None
        and override.type_ != Parameter.Type.STRING_ARRAY
        and not override.value
    ):
        # e.g. `links: []` in YAML: an empty list of any type
        del node._parameter_overrides["links"]
    try:
        node.declare_parameter("links", Parameter.Type.STRING_ARRAY, desc)
    except InvalidParameterTypeException as exc:
        raise ValueError(f"parameter links must be a list of link names: {exc}") from None
    try:
        node.get_parameter("links").value
    except ParameterUninitializedException:
        node.set_parameters([Parameter("links", Parameter.Type.STRING_ARRAY, [])])


def declare_link_limits(node, model) -> None:
    """``jerk_limits.<link>`` for every link of ``model`` not declared yet (0.0: the global)."""
    from rcl_interfaces.msg import ParameterDescriptor, ParameterType

    for link in model.link_names:
        name = f"jerk_limits.{link}"
        if not node.has_parameter(name):
            node.declare_parameter(
                name,
                0.0,
                ParameterDescriptor(
                    name=name,
                    type=ParameterType.PARAMETER_DOUBLE,
                    description=f"jerk limit of link {link}, m/s^3 "
                    "(0: use jerk_limit; inf: no limit)",
                ),
            )
            validate(name, node.get_parameter(name).value)


def link_limits(node, model, overrides=None) -> dict:
    """{link: limit} of the non-zero ``jerk_limits.<link>`` (``overrides``: pending changes)."""
    out = {}
    for link in model.link_names:
        name = f"jerk_limits.{link}"
        v = overrides[name] if overrides and name in overrides else node.get_parameter(name).value
        if float(v) != 0.0:
            out[link] = float(v)
    return out
