"""numpy ↔ ROS message conversion for the node (the ROS-only adapter).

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
import struct
import sys

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point
from std_msgs.msg import Header
from hyperkin_msgs.msg import (JerkBound, JerkBoundArray, JointJet, LinkMotionField,
                               MotionFieldArray)
from visualization_msgs.msg import Marker, MarkerArray

__all__ = ["f64", "as_array", "stamp_to_ns", "ns_to_stamp", "joint_jet", "OutputBuilder",
           "RawOutputBuilder", "RawMarkerBuilder", "RawJointJet", "JointJetDecoder", "diagnostic_array", "DBL_MAX"]

_SEQ_SENTINEL = 0x0F1E2D3C4B5A6978  # located in the CDR template (never a real sequence number by chance)

DBL_MAX = sys.float_info.max
"""Published instead of +inf (e.g. ``JerkBound.margin`` without a limit), so outputs stay finite."""


def f64(a) -> array.array:
    """A numpy array (any shape) as a flat ``array.array('d')`` for a ``float64[]`` field."""
    out = array.array("d")
    out.frombytes(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return out


def as_array(field) -> np.ndarray:
    """A received ``float64[]`` field as a read-only float64 numpy view (no copy for array.array)."""
    if isinstance(field, array.array) and field.typecode == "d":
        return np.frombuffer(field, dtype=np.float64) if len(field) else np.zeros(0)
    return np.asarray(field, dtype=np.float64).reshape(-1)


def stamp_to_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nsec)


def joint_jet(names, stamp_ns: int, q, derivs, frame_id: str = "", seq: int = 0) -> JointJet:
    """A JointJet from q (dof,) and derivatives (n, dof) (rows q̇, q̈, q⃛, q⁽⁴⁾, …); ``seq``: 0 = not set."""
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
        cols = zip(out.max_jerk.tolist(), out.point.tolist(), out.limit.tolist(),
                   out.exceeded.tolist(), _finite_or_max(out.margin).tolist(),
                   out.max_speed.tolist(), out.max_acceleration.tolist())
        for jb, (mj, (px, py, pz), lim, exc, marg, ms, ma) in zip(bm.links, cols):
            jb.max_jerk = mj
            p = jb.point
            p.x, p.y, p.z = px, py, pz
            jb.limit = lim
            jb.exceeded = exc
            jb.margin = marg
            jb.max_speed = ms
            jb.max_acceleration = ma
        return fm, bm

    def markers(self, out, time_scale: float = 0.1, ns: str = "hyperkin") -> MarkerArray:
        """Arrows at each link origin for velocity (red), acceleration (green), jerk (blue).

        Arrow length = |d^j o/dt^j| · time_scale^j (m), j = 1, 2, 3 (only j ≤ order).
        """
        kinds = min(out.order, 3)
        if self._markers is None or len(self._markers.markers) != kinds * len(self.link_names):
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


def diagnostic_array(stamp, name: str, hardware_id: str, level: int, message: str,
                     values: dict) -> DiagnosticArray:
    status = DiagnosticStatus(level=bytes([level]), name=name, message=message,
                              hardware_id=hardware_id,
                              values=[KeyValue(key=str(k), value=str(v)) for k, v in values.items()])
    return DiagnosticArray(header=Header(stamp=stamp), status=[status])


class RawOutputBuilder:
    """Serialised (CDR) MotionFieldArray / JerkBoundArray straight from numpy, for ``publish(bytes)``.

    For a fixed link selection and order the CDR layout is fixed, so the bytes
    are a template with every float64 at a known 8-byte slot.  The template and
    the slots are not hand-coded: a message is filled through
    :class:`OutputBuilder` with distinct sentinel doubles, serialised by rclpy,
    and the sentinels are located in the bytes.  Bool offsets follow from the
    fixed CDR structure and are cross-checked by serialising False and True.
    Per sample, one fancy-indexed numpy assignment writes all doubles; the result equals
    ``serialize_message(OutputBuilder.fill(out))`` (tested through deserialisation;
    bytes agree except in uninitialised CDR padding), at a fraction of
    the cost of rclpy's Python → C message conversion.
    ``ok`` is False if the layout could not be mapped (callers then fall back).
    """

    def __init__(self, link_names, frame_id: str, order: int):
        from rclpy.serialization import serialize_message

        self.link_names, self.frame_id, self.order = tuple(link_names), frame_id, int(order)
        nl, n = len(self.link_names), self.order
        self.ok = False
        try:
            self._fields = self._map(serialize_message, nl, n, "fields")
            self._bounds = self._map(serialize_message, nl, n, "bounds")
            self._groups()
            self.ok = True
        except (ValueError, KeyError):
            pass

    def _groups(self):
        """Per-call constants: the slots of each output array (so that every array is written by
        one fancy assignment, no concatenation), a bytes view of each template."""
        n = self.order
        t = self._fields
        sl = t["slots"]
        o = 12 * n
        t["groups"] = (sl[:, :9 * n], sl[:, 9 * n:o], sl[:, o:o + 3 * min(n, 3)], sl[:, o + 9:o + 12],
                       sl[:, o + 12:o + 15])
        t["view"][t["groups"][4]] = 0.0  # angular acceleration when there is none (n < 2)
        b = self._bounds
        sl = b["slots"]
        b["groups"] = (sl[:, 0], sl[:, 1:4], sl[:, 4], sl[:, 5], sl[:, 6], sl[:, 7])
        for d in (t, b):
            d["mv"] = memoryview(d["buf"])[:d["size"]]
            d["u8"] = np.frombuffer(d["buf"], np.uint8)

    def matches(self, link_names, frame_id: str, order: int) -> bool:
        return self.link_names == tuple(link_names) and self.frame_id == frame_id and self.order == order

    @staticmethod
    def _fake(nl, n, doubles, flags):
        """A stand-in Output whose doubles are ``doubles`` (in field order) and bools ``flags``."""
        from types import SimpleNamespace

        k = iter(doubles)
        take = lambda shape: np.array([next(k) for _ in range(int(np.prod(shape)))]).reshape(shape)  # noqa: E731
        phi, a, lin, ang = [], [], [], []
        for _ in range(nl):  # LinkMotionField field order: phi, a, lin v/a/j, ang v/a
            phi.append(take((n, 3, 3)))
            a.append(take((n, 3)))
            lin.append(take((3, 3)))
            ang.append(take((2, 3)))
        mj, pt, lim, mg, ms, ma = [], [], [], [], [], []
        for _ in range(nl):  # JerkBound field order: max_jerk, point, limit, (exceeded), margin, speed, acc
            mj.append(take(()))
            pt.append(take((3,)))
            lim.append(take(()))
            mg.append(take(()))
            ms.append(take(()))
            ma.append(take(()))
        lin = np.array(lin)
        origin = np.zeros((nl, n, 3))
        origin[:, :min(n, 3)] = lin[:, :min(n, 3)]
        ang = np.array(ang)
        return SimpleNamespace(stamp_sec=0x12345678, stamp_nanosec=0x0ABCDEF0, order=n, estimated=flags,
                               phi=np.array(phi), a=np.array(a), origin=origin, angular_velocity=ang[:, 0],
                               angular_acceleration=ang[:, 1], max_jerk=np.array(mj), point=np.array(pt),
                               limit=np.array(lim), exceeded=np.full(nl, flags), margin=np.array(mg),
                               max_speed=np.array(ms), max_acceleration=np.array(ma), any_exceeded=flags), lin

    def _map(self, serialize, nl, n, which):
        per_field = 9 * n + 3 * n + 15
        count = nl * per_field + nl * 8
        sentinels = (np.arange(count) + 1.0) * np.pi * 1e-200  # distinct, never produced by chance
        fake, lin = self._fake(nl, n, sentinels, False)
        builder = OutputBuilder(self.link_names, self.frame_id)
        fm, bm = builder.fill(fake)
        msg0 = fm if which == "fields" else bm
        raw0 = bytes(serialize(msg0))
        fake1, _ = self._fake(nl, n, sentinels, True)
        fm1, bm1 = OutputBuilder(self.link_names, self.frame_id).fill(fake1)
        msg1 = fm1 if which == "fields" else bm1
        # The bool offsets follow from the (fixed) CDR structure; serialised False / True copies
        # only cross-check them.  (Searching the copies for bytes that are 0 / 1 is not reliable:
        # CDR padding is not initialised by the serialiser and can happen to look like a bool.)
        c0 = np.array([np.frombuffer(bytes(serialize(msg0)), np.uint8) for _ in range(3)])
        c1 = np.array([np.frombuffer(bytes(serialize(msg1)), np.uint8) for _ in range(3)])
        if c0.shape != c1.shape or raw0[4:12] != np.array([0x12345678, 0x0ABCDEF0], "<u4").tobytes():
            raise ValueError("unexpected CDR layout")
        buf = bytearray(raw0) + bytearray((-(len(raw0) - 4)) % 8)
        view = np.frombuffer(buf, "<f8", offset=4)
        where = {float(v): i for i, v in enumerate(view.tolist())}
        if which == "fields":
            want = sentinels[:nl * per_field].reshape(nl, per_field).copy()
            keep = np.ones(per_field, bool)
            # linear acc/jerk slots beyond the order are written as zero by fill(): not sentinels
            lin_start = 12 * n
            for j in range(min(n, 3), 3):
                keep[lin_start + 3 * j:lin_start + 3 * j + 3] = False
            if n < 2:
                keep[lin_start + 12:lin_start + 15] = True  # angular acceleration still written
            slots = np.full((nl, per_field), -1, dtype=np.intp)
            for i in range(nl):
                for c in np.flatnonzero(keep):
                    slots[i, c] = where[float(want[i, c])]
            # header: 4-byte encapsulation, stamp (2 x uint32), frame_id (uint32 length incl. NUL,
            # bytes), then uint8 order, bool estimated
            (flen,) = struct.unpack_from("<I", raw0, 12)
            order_at = 16 + flen
            if order_at + 1 >= len(raw0) or raw0[order_at] != n:
                raise ValueError("unexpected CDR layout: order byte")
            flags = np.array([order_at + 1], dtype=np.intp)  # estimated
        else:
            want = sentinels[nl * per_field:].reshape(nl, 8)
            slots = np.array([[where[float(v)] for v in row] for row in want], dtype=np.intp).reshape(nl, 8)
            keep = None
            # JerkBound: bool exceeded directly follows float64 limit (slot column 4);
            # JerkBoundArray: bool any_exceeded is the last field, i.e. the last byte
            flags = np.array([4 + 8 * int(k) + 8 for k in slots[:, 4]] + [len(raw0) - 1], dtype=np.intp)
        if (flags.min() < 0 or flags.max() >= len(raw0) or not np.all(c0[:, flags] == 0)
                or not np.all(c1[:, flags] == 1)):
            raise ValueError(f"bool slots not confirmed: {flags.tolist()}")
        return {"buf": buf, "view": view, "slots": slots, "keep": keep, "flags": flags,
                "size": len(raw0)}

    def _stamp(self, t, out):
        _STAMP_U.pack_into(t["buf"], 4, out.stamp_sec & 0xFFFFFFFF, out.stamp_nanosec)

    def fields(self, out) -> bytes:
        t = self._fields
        nl, n = len(self.link_names), self.order
        self._stamp(t, out)
        view = t["view"]
        g_phi, g_a, g_lin, g_w, g_dw = t["groups"]
        view[g_phi] = out.phi.reshape(nl, -1)
        view[g_a] = out.a.reshape(nl, -1)
        view[g_lin] = out.origin[:, :min(n, 3)].reshape(nl, -1)
        view[g_w] = out.angular_velocity
        if out.angular_acceleration is not None:
            view[g_dw] = out.angular_acceleration
        t["buf"][t["flags"][0]] = 1 if out.estimated else 0
        return bytes(t["mv"])

    def bounds(self, out) -> bytes:
        t = self._bounds
        self._stamp(t, out)
        view = t["view"]
        g_mj, g_pt, g_lim, g_mg, g_ms, g_ma = t["groups"]
        view[g_mj] = out.max_jerk
        view[g_pt] = out.point
        view[g_lim] = out.limit
        margin = out.margin
        view[g_mg] = margin if np.isfinite(np.add.reduce(margin, None)) else _finite_or_max(margin)
        view[g_ms] = out.max_speed
        view[g_ma] = out.max_acceleration
        fl = t["flags"]
        t["u8"][fl[:-1]] = out.exceeded
        t["buf"][fl[-1]] = 1 if out.any_exceeded else 0
        return bytes(t["mv"])


class RawMarkerBuilder:
    """Serialised (CDR) MarkerArray of :meth:`OutputBuilder.markers` straight from numpy.

    rclpy's Python → C conversion of the ~20-marker MarkerArray costs about a millisecond
    per publish (the largest single cost of the node at the default 30 Hz); for a fixed link
    selection, frame, order, namespace and marker count the CDR layout is fixed, so this
    uses the template technique of :class:`RawOutputBuilder`: the array is built once by
    :class:`OutputBuilder`, its points are set to distinct sentinel doubles and its stamps to
    a sentinel time, it is serialised by rclpy, and the sentinels are located in the bytes.
    Per sample the stamps and the 2 points of every arrow (computed with the same numpy
    expression as :meth:`OutputBuilder.markers`) are written in place: the bytes deserialise
    to exactly the message ``OutputBuilder.markers(out, time_scale)`` returns (tested).
    ``ok`` is False if the layout could not be mapped (callers then fall back).
    """

    def __init__(self, link_names, frame_id: str, order: int, ns: str = "hyperkin"):
        from types import SimpleNamespace

        from rclpy.serialization import serialize_message

        self.link_names, self.frame_id, self.order, self.ns = tuple(link_names), frame_id, int(order), ns
        nl, kinds = len(self.link_names), min(int(order), 3)
        self.kinds = kinds
        self.ok = False
        if nl == 0:
            return
        try:
            fake = SimpleNamespace(stamp_sec=0, stamp_nanosec=0, order=self.order,
                                   pose_origin=np.zeros((nl, 3)), origin=np.zeros((nl, self.order, 3)))
            ma = OutputBuilder(self.link_names, frame_id).markers(fake, 0.1, ns)
            nm = len(ma.markers)
            sentinels = (np.arange(nm * 6) + 1.0) * np.sqrt(2.0) * 1e-200
            sec, nsec = 0x12345678, 0x0ABCDEF0
            for k, m in enumerate(ma.markers):
                m.header.stamp = Time(sec=sec, nanosec=nsec)
                p0, p1 = m.points
                p0.x, p0.y, p0.z, p1.x, p1.y, p1.z = sentinels[6 * k:6 * k + 6].tolist()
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

    def matches(self, link_names, frame_id: str, order: int) -> bool:
        return self.link_names == tuple(link_names) and self.frame_id == frame_id and self.order == order

    def markers(self, out, time_scale: float = 0.1) -> bytes:
        kinds = self.kinds
        start = out.pose_origin  # (L, 3), as OutputBuilder.markers
        scale = np.asarray([time_scale ** (j + 1) for j in range(kinds)])
        ends = start[None] + out.origin[:, :kinds].transpose(1, 0, 2) * scale[:, None, None]
        vals = np.concatenate([np.broadcast_to(start[None], ends.shape), ends], axis=2).reshape(self._nm, 6)
        self._view[self._slots] = vals
        u = self._u32
        u[self._sec_at] = out.stamp_sec & 0xFFFFFFFF
        u[self._sec_at + 1] = out.stamp_nanosec
        return bytes(self._buf[:self._size])


class RawJointJet:
    """CDR bytes of a JointJet for fixed joint names and order, from numpy (for fast publishers).

    Same template technique as :class:`RawOutputBuilder`; ``encode(stamp_ns, q, derivs)``
    returns bytes for ``Publisher.publish``.
    """

    def __init__(self, names, order: int):
        from rclpy.serialization import serialize_message

        k, n = len(names), int(order)
        count = k * (n + 1)
        sentinels = (np.arange(count) + 1.0) * np.e * 1e-200
        msg = joint_jet(names, 0x12345678 * 10**9, sentinels[:k], sentinels[k:].reshape(n, k),
                        seq=_SEQ_SENTINEL)
        raw = bytes(serialize_message(msg))
        self._seq_at = raw.find(struct.pack("<Q", _SEQ_SENTINEL))
        if self._seq_at < 0 or (self._seq_at - 4) % 8:
            raise ValueError("JointJet.seq not found in the CDR template")
        self._buf = bytearray(raw) + bytearray((-(len(raw) - 4)) % 8)
        self._size = len(raw)
        self._view = np.frombuffer(self._buf, "<f8", offset=4)
        where = {float(v): i for i, v in enumerate(self._view.tolist())}
        self._slots = np.array([where[float(v)] for v in sentinels], dtype=np.intp)
        self.shape = (n, k)

    def encode(self, stamp_ns: int, q, derivs, seq: int = 0) -> bytes:
        """CDR bytes; ``seq``: the sample's sequence number (1, 2, ...; 0 = not set)."""
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        self._buf[4:12] = np.array([sec & 0xFFFFFFFF, nsec], "<u4").tobytes()
        struct.pack_into("<Q", self._buf, self._seq_at, int(seq))
        self._view[self._slots] = np.concatenate([np.ravel(q), np.ravel(derivs)])
        return bytes(self._buf[:self._size])


# ---------------------------------------------------------------------------- raw JointJet input
class _Stamp:
    __slots__ = ("sec", "nanosec")


class _Header:
    __slots__ = ("stamp", "frame_id")


class DecodedJointJet:
    """A JointJet decoded from CDR by :class:`JointJetDecoder`: the message's attributes, with
    ``float64[]`` fields as read-only numpy views into the received bytes (no copy)."""

    __slots__ = ("header", "name", "position", "velocity", "acceleration", "jerk", "higher", "seq")


_STAMP = struct.Struct("<iI")
_STAMP_U = struct.Struct("<II")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_ARRAYS = ("position", "velocity", "acceleration", "jerk", "higher")


class _Layout:
    __slots__ = ("size", "idx", "vals", "names", "frame_id", "doff", "nd", "slices", "seq_at")


class JointJetDecoder:
    """CDR bytes of a ``hyperkin_msgs/JointJet`` (from a ``raw=True`` subscription) → message object.

    A stream repeats one layout (same joint names and array lengths), so the first
    message of a layout is parsed field by field and checked against rclpy's own
    deserialisation; after that a message of the same size whose meaningful bytes
    outside the stamp, the doubles and ``seq`` (frame_id, names, array lengths —
    never the CDR padding, which the serialiser leaves uninitialised) equal the
    cached layout's is read with one ``np.frombuffer``.  ``decode`` returns a
    :class:`DecodedJointJet` (or rclpy's message if the field parser disagreed
    with it), or ``None`` when the bytes are not a valid JointJet.
    """

    def __init__(self):
        self._layout: _Layout | None = None
        self.fast = 0  # messages decoded through the cached layout
        self.slow = 0  # messages parsed field by field

    def decode(self, raw: bytes):
        lay = self._layout
        if lay is not None and len(raw) == lay.size:
            b = np.frombuffer(raw, np.uint8)
            if (b[lay.idx] == lay.vals).all():
                self.fast += 1
                return self._make(raw, lay)
        return self._slow(raw)

    @staticmethod
    def _make(raw, lay):
        m = DecodedJointJet()
        h = m.header = _Header()
        st = h.stamp = _Stamp()
        st.sec, st.nanosec = _STAMP.unpack_from(raw, 4)
        h.frame_id = lay.frame_id
        m.name = lay.names
        d = np.frombuffer(raw, "<f8", count=lay.nd, offset=lay.doff) if lay.nd else np.zeros(0)
        (a0, b0), (a1, b1), (a2, b2), (a3, b3), (a4, b4) = lay.slices
        m.position, m.velocity, m.acceleration, m.jerk, m.higher = d[a0:b0], d[a1:b1], d[a2:b2], d[a3:b3], d[a4:b4]
        m.seq = _U64.unpack_from(raw, lay.seq_at)[0]
        return m

    def _slow(self, raw):
        from rclpy.serialization import deserialize_message

        self.slow += 1
        try:
            ref = deserialize_message(raw, JointJet)
        except Exception:
            return None
        try:
            lay = self._parse(raw)
        except (ValueError, struct.error, UnicodeDecodeError):
            return ref
        m = self._make(raw, lay)
        same = (m.name == tuple(ref.name) and m.header.frame_id == ref.header.frame_id and m.seq == ref.seq
                and (m.header.stamp.sec, m.header.stamp.nanosec) == (ref.header.stamp.sec, ref.header.stamp.nanosec)
                and all(np.array_equal(getattr(m, f), np.asarray(getattr(ref, f), float), equal_nan=True)
                        for f in _ARRAYS))
        if not same:
            return ref
        self._layout = lay
        return m

    @staticmethod
    def _parse(raw):
        """The layout of one JointJet's CDR (little-endian XCDR1), with its meaningful static bytes."""
        if len(raw) < 12 or raw[0] != 0 or raw[1] != 1:
            raise ValueError("not little-endian CDR")
        keep = []  # (start, end) byte ranges that define the layout
        o = 12

        def u32(o):
            o += (-(o - 4)) % 4
            if o + 4 > len(raw):
                raise ValueError("truncated")
            keep.append((o, o + 4))
            return _U32.unpack_from(raw, o)[0], o + 4

        def string(o):
            n, o = u32(o)
            if n == 0 or o + n > len(raw):
                raise ValueError("bad string")
            keep.append((o, o + n))
            return raw[o:o + n - 1].decode("utf-8"), o + n

        frame_id, o = string(o)
        count, o = u32(o)
        if count > 100_000:
            raise ValueError("implausible name count")
        names = []
        for _ in range(count):
            s, o = string(o)
            names.append(s)
        arrays = []
        for _ in _ARRAYS:
            n, o = u32(o)
            if n:
                o += (-(o - 4)) % 8
            arrays.append((o, n))
            o += 8 * n
            if o > len(raw):
                raise ValueError("array runs past the end")
        o += (-(o - 4)) % 8
        if o + 8 > len(raw):
            raise ValueError("no seq")
        lay = _Layout()
        lay.size, lay.seq_at = len(raw), o
        lay.names, lay.frame_id = tuple(names), frame_id
        idx = np.concatenate([np.arange(a, b) for a, b in keep])
        lay.idx, lay.vals = idx, np.frombuffer(raw, np.uint8)[idx].copy()
        full = [(off, n) for off, n in arrays if n]
        lay.doff = full[0][0] if full else 4
        lay.nd = ((full[-1][0] + 8 * full[-1][1]) - lay.doff) // 8 if full else 0
        lay.slices = tuple(((off - lay.doff) // 8, (off - lay.doff) // 8 + n) if n else (0, 0)
                           for off, n in arrays)
        return lay
