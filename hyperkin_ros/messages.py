"""numpy ↔ ROS message objects (rclpy): the reference messages and the node's markers.

The node publishes its two outputs as CDR bytes from :mod:`hyperkin_ros.wire`; the message
objects here are what tests compare those bytes with, the RViz markers, and diagnostics.

* ``float64[]`` fields are filled from numpy with ``array.array('d')`` built
  from the array's bytes (one C copy), never element by element; incoming
  ``float64[]`` fields (``array.array``) are read with ``np.frombuffer``
  (zero copy).
* :class:`OutputBuilder` keeps one MotionFieldArray / JerkBoundArray /
  MarkerArray per link selection and refills them in place for every sample:
  rclpy serialises a message synchronously inside ``publish``, so reusing the
  Python objects is safe and saves re-constructing ~50 nested messages per
  sample.  Scalars are bulk-converted with ``ndarray.tolist()``.
"""

from __future__ import annotations

import array

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point
from std_msgs.msg import Header
from hyperkin_msgs.msg import (
    JerkBound,
    JerkBoundArray,
    JointJet,
    LinkMotionField,
    MotionFieldArray,
)
from visualization_msgs.msg import Marker, MarkerArray

from .wire import DBL_MAX

__all__ = [
    "f64",
    "as_array",
    "stamp_to_ns",
    "ns_to_stamp",
    "joint_jet",
    "OutputBuilder",
    "RawMarkerBuilder",
    "delete_all_markers",
    "diagnostic_array",
    "DBL_MAX",
]


def f64(a) -> array.array:
    """A numpy array (any shape) as a flat ``array.array('d')`` for a ``float64[]`` field."""
    out = array.array("d")
    out.frombytes(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return out


def as_array(field) -> np.ndarray:
    """A received ``float64[]`` field as a read-only float64 numpy view (no copy for
    array.array)."""
    if isinstance(field, array.array) and field.typecode == "d":
        return np.frombuffer(field, dtype=np.float64) if len(field) else np.zeros(0)
    return np.asarray(field, dtype=np.float64).reshape(-1)


def stamp_to_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nsec)


def joint_jet(names, stamp_ns: int, q, derivs, frame_id: str = "", seq: int = 0) -> JointJet:
    """A JointJet from q (dof,) and derivatives (n, dof) (rows q̇, q̈, q⃛, q⁽⁴⁾, …);
    ``seq``: 0 = not set."""
    q = np.asarray(q, dtype=float)
    d = np.asarray(derivs, dtype=float).reshape(-1, q.shape[0])
    msg = JointJet()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.name = list(names)
    msg.position = f64(q)
    n = d.shape[0]
    if n >= 1:
        msg.velocity = f64(d[0])
    if n >= 2:
        msg.acceleration = f64(d[1])
    if n >= 3:
        msg.jerk = f64(d[2])
    if n >= 4:
        msg.higher = f64(d[3:])
    msg.seq = int(seq)
    return msg


def _finite_or_max(x: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(x), x, np.where(x > 0, DBL_MAX, -DBL_MAX))


class OutputBuilder:
    """Reusable output messages for one link selection, refilled per sample.

    ``fill(out)`` takes the handler's :class:`hyperkin_ros.node.Output` and
    returns ``(MotionFieldArray, JerkBoundArray)``; ``markers(out, ...)`` the
    MarkerArray.  The messages are shared between calls: publish them before
    the next ``fill``.
    """

    def __init__(self, link_names, frame_id: str):
        self.link_names = tuple(link_names)
        self.frame_id = frame_id
        self.fields = MotionFieldArray()
        self.fields.header.frame_id = frame_id
        self.fields.links = [LinkMotionField(link=name) for name in self.link_names]
        self.bounds = JerkBoundArray()
        self.bounds.header.frame_id = frame_id
        self.bounds.links = [JerkBound(link=name) for name in self.link_names]
        self._markers: MarkerArray | None = None
        self._marker_key = None

    def matches(self, link_names, frame_id: str) -> bool:
        return self.link_names == tuple(link_names) and self.frame_id == frame_id

    def fill(self, out):
        stamp = Time(sec=out.stamp_sec, nanosec=out.stamp_nanosec)
        n = out.order
        fm = self.fields
        fm.header.stamp = stamp
        fm.order = n
        fm.estimated = bool(out.estimated)
        phi = out.phi.reshape(len(self.link_names), n * 9)
        a = out.a.reshape(len(self.link_names), n * 3)
        origin = np.zeros((len(self.link_names), 3, 3))
        k = min(n, 3)
        origin[:, :k] = out.origin[:, :k]
        ang = np.zeros((len(self.link_names), 2, 3))
        ang[:, 0] = out.angular_velocity
        if out.angular_acceleration is not None:
            ang[:, 1] = out.angular_acceleration
        origin_l, ang_l = origin.tolist(), ang.tolist()
        for i, lm in enumerate(fm.links):
            lm.phi = f64(phi[i])
            lm.a = f64(a[i])
            (vx, vy, vz), (ax, ay, az), (jx, jy, jz) = origin_l[i]
            v = lm.linear_velocity
            v.x, v.y, v.z = vx, vy, vz
            v = lm.linear_acceleration
            v.x, v.y, v.z = ax, ay, az
            v = lm.linear_jerk
            v.x, v.y, v.z = jx, jy, jz
            (wx, wy, wz), (bx, by, bz) = ang_l[i]
            v = lm.angular_velocity
            v.x, v.y, v.z = wx, wy, wz
            v = lm.angular_acceleration
            v.x, v.y, v.z = bx, by, bz
        bm = self.bounds
        bm.header.stamp = stamp
        bm.any_exceeded = bool(out.any_exceeded)
        cols = zip(
            out.max_jerk.tolist(),
            out.max_jerk_sigma.tolist(),
            out.point.tolist(),
            out.limit.tolist(),
            out.exceeded.tolist(),
            _finite_or_max(out.margin).tolist(),
            out.max_speed.tolist(),
            out.max_acceleration.tolist(),
        )
        for jb, (mj, sj, (px, py, pz), lim, exc, marg, ms, ma) in zip(bm.links, cols):
            jb.max_jerk = mj
            jb.max_jerk_sigma = sj
            p = jb.point
            p.x, p.y, p.z = px, py, pz
            jb.limit = lim
            jb.exceeded = exc
            jb.margin = marg
            jb.max_speed = ms
            jb.max_acceleration = ma
        return fm, bm

    def markers(
        self, out, time_scale: float = 0.1, ns: str = "hyperkin", lifetime: float = 0.0
    ) -> MarkerArray:
        """Arrows at each link origin for velocity (red), acceleration (green), jerk (blue).

        Arrow length = |d^j o/dt^j| · time_scale^j (m), j = 1, 2, 3 (only j ≤ order).
        ``lifetime`` (s, 0: forever): RViz drops arrows that are not refreshed within it (a node
        that died leaves nothing behind).
        """
        kinds = min(out.order, 3)
        if (
            self._markers is None
            or len(self._markers.markers) != kinds * len(self.link_names)
            or self._marker_key != (ns, lifetime)
        ):
            self._marker_key = (ns, lifetime)
            ma = MarkerArray()
            colors = ((1.0, 0.2, 0.2), (0.2, 0.9, 0.2), (0.2, 0.4, 1.0))
            for j in range(kinds):
                for i, name in enumerate(self.link_names):
                    m = Marker()
                    m.header.frame_id = self.frame_id
                    m.ns = f"{ns}/{('velocity', 'acceleration', 'jerk')[j]}"
                    m.id = i
                    m.type = Marker.ARROW
                    m.action = Marker.ADD
                    sec = int(lifetime)
                    m.lifetime.sec, m.lifetime.nanosec = sec, int(round((lifetime - sec) * 1e9))
                    m.pose.orientation.w = 1.0
                    m.scale.x, m.scale.y, m.scale.z = 0.01, 0.02, 0.03
                    m.color.r, m.color.g, m.color.b = colors[j]
                    m.color.a = 1.0
                    m.text = name
                    m.points = [Point(), Point()]
                    ma.markers.append(m)
            self._markers = ma
        stamp = Time(sec=out.stamp_sec, nanosec=out.stamp_nanosec)
        start = out.pose_origin  # (L, 3)
        scale = np.asarray([time_scale ** (j + 1) for j in range(kinds)])
        ends = start[None] + out.origin[:, :kinds].transpose(1, 0, 2) * scale[:, None, None]
        start_l, ends_l = start.tolist(), ends.reshape(-1, 3).tolist()
        nl = len(self.link_names)
        for k, m in enumerate(self._markers.markers):
            m.header.stamp = stamp
            p0, p1 = m.points
            p0.x, p0.y, p0.z = start_l[k % nl]
            p1.x, p1.y, p1.z = ends_l[k]
        return self._markers


def diagnostic_array(
    stamp, name: str, hardware_id: str, level: int, message: str, values: dict
) -> DiagnosticArray:
    status = DiagnosticStatus(
        level=bytes([level]),
        name=name,
        message=message,
        hardware_id=hardware_id,
        values=[KeyValue(key=str(k), value=str(v)) for k, v in values.items()],
    )
    return DiagnosticArray(header=Header(stamp=stamp), status=[status])


class RawMarkerBuilder:
    """Serialised (CDR) MarkerArray of :meth:`OutputBuilder.markers` straight from numpy.

    rclpy's Python → C conversion of the ~20-marker MarkerArray costs about a millisecond
    per publish (the largest single cost of the node at the default 30 Hz); for a fixed link
    selection, frame, order, namespace and marker count the CDR layout is fixed, so this
    uses a template: the array is built once by
    :class:`OutputBuilder`, its points are set to distinct sentinel doubles and its stamps to
    a sentinel time, it is serialised by rclpy, and the sentinels are located in the bytes.
    Per sample the stamps and the 2 points of every arrow (computed with the same numpy
    expression as :meth:`OutputBuilder.markers`) are written in place: the bytes deserialise
    to exactly the message ``OutputBuilder.markers(out, time_scale)`` returns (tested).
    ``ok`` is False if the layout could not be mapped (callers then fall back).
    """

    def __init__(
        self, link_names, frame_id: str, order: int, ns: str = "hyperkin", lifetime: float = 0.0
    ):
        from types import SimpleNamespace

        from rclpy.serialization import serialize_message

        self.link_names, self.frame_id, self.order, self.ns = (
            tuple(link_names),
            frame_id,
            int(order),
            ns,
        )
        self.lifetime = float(lifetime)
        nl, kinds = len(self.link_names), min(int(order), 3)
        self.kinds = kinds
        self.ok = False
        if nl == 0:
            return
        try:
            fake = SimpleNamespace(
                stamp_sec=0,
                stamp_nanosec=0,
                order=self.order,
                pose_origin=np.zeros((nl, 3)),
                origin=np.zeros((nl, self.order, 3)),
            )
            ma = OutputBuilder(self.link_names, frame_id).markers(fake, 0.1, ns, lifetime)
            nm = len(ma.markers)
            sentinels = (np.arange(nm * 6) + 1.0) * np.sqrt(2.0) * 1e-200
            sec, nsec = 0x12345678, 0x0ABCDEF0
            for k, m in enumerate(ma.markers):
                m.header.stamp = Time(sec=sec, nanosec=nsec)
                p0, p1 = m.points
                p0.x, p0.y, p0.z, p1.x, p1.y, p1.z = sentinels[6 * k : 6 * k + 6].tolist()
            raw = bytes(serialize_message(ma))
            if raw[:2] != b"\x00\x01":
                raise ValueError("not little-endian CDR")
            buf = bytearray(raw) + bytearray((-(len(raw) - 4)) % 8)
            view = np.frombuffer(buf, "<f8", offset=4)
            where = {float(v): i for i, v in enumerate(view.tolist())}
            slots = np.array([where[float(v)] for v in sentinels], dtype=np.intp).reshape(nm, 6)
            pattern = np.array([sec, nsec], "<u4").tobytes()
            at, o = [], raw.find(pattern)
            while o >= 0:
                at.append(o)
                o = raw.find(pattern, o + 1)
            if len(at) != nm or any((o - 4) % 4 for o in at):
                raise ValueError(f"{len(at)} marker stamps found for {nm} markers")
            self._u32 = np.frombuffer(buf, "<u4", offset=4, count=(len(buf) - 4) // 4)
            self._sec_at = (np.array(at, dtype=np.intp) - 4) // 4
            self._buf, self._view, self._slots, self._size = buf, view, slots, len(raw)
            self._nm = nm
            self.ok = True
        except (ValueError, KeyError):
            pass

    def matches(self, link_names, frame_id: str, order: int, lifetime: float = 0.0) -> bool:
        return (
            self.link_names == tuple(link_names)
            and self.frame_id == frame_id
            and self.order == order
            and self.lifetime == float(lifetime)
        )

    def markers(self, out, time_scale: float = 0.1) -> bytes:
        kinds = self.kinds
        start = out.pose_origin  # (L, 3), as OutputBuilder.markers
        scale = np.asarray([time_scale ** (j + 1) for j in range(kinds)])
        ends = start[None] + out.origin[:, :kinds].transpose(1, 0, 2) * scale[:, None, None]
        vals = np.concatenate([np.broadcast_to(start[None], ends.shape), ends], axis=2).reshape(
            self._nm, 6
        )
        self._view[self._slots] = vals
        u = self._u32
        u[self._sec_at] = out.stamp_sec & 0xFFFFFFFF
        u[self._sec_at + 1] = out.stamp_nanosec
        return bytes(self._buf[: self._size])


def delete_all_markers(frame_id: str, ns: str = "hyperkin") -> MarkerArray:
    """A MarkerArray that removes every marker of namespace ``ns`` and its sub-namespaces from RViz
    (a single DELETEALL; sent when the link selection changes, markers are switched off, or the
    node stops)."""
    m = Marker(action=Marker.DELETEALL)
    m.header.frame_id = frame_id
    return MarkerArray(markers=[m])
