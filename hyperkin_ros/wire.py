"""CDR bytes of the package's messages, from numpy and back, without ROS (the one wire module).

The node publishes raw bytes and the bag tools write them into bags; both take them from
here, so there is one place for the byte layout and for the order of the published doubles.
The layouts are computed from the message definitions (hyperkin_msgs/msg/*.msg) by the rules
of little-endian classic CDR as ROS 2 serialises it: a 4-byte encapsulation header, then
every primitive aligned to its size counted from the end of that header; a string is a uint32
length (with the NUL) and its bytes; a sequence a uint32 count and its elements (no alignment
when empty).  test/test_wire.py checks every layout byte for byte against rclpy's and rosbags'
serialisers.

* :class:`MotionFieldArrayLayout` / :class:`JerkBoundArrayLayout`: per link selection, order
  and frame a template; :meth:`encode` writes a batch of
  :class:`~hyperkin_ros.pipeline.LinkOutputs` as rows of message bytes (numpy fancy
  assignments, no per-message Python).
* :func:`joint_layout`: the layout of one received ``sensor_msgs/JointState`` or
  ``hyperkin_msgs/JointJet`` (names, frame id, the float64 arrays' offsets), so that a stream
  of messages of that layout is read with one ``np.frombuffer`` each.
* :class:`JointJetLayout`: JointJet bytes from numpy (test publishers, the demo, replay).
"""

from __future__ import annotations

import struct
import sys
from dataclasses import dataclass

import numpy as np

from ._jit import AVAILABLE, njit

__all__ = [
    "DBL_MAX",
    "MotionFieldArrayLayout",
    "JerkBoundArrayLayout",
    "JointJetLayout",
    "JointLayout",
    "joint_layout",
    "fields_per_link",
    "BOUNDS_PER_LINK",
]

DBL_MAX = sys.float_info.max
"""Published instead of ±inf (``JerkBound.margin`` without a limit), so outputs stay finite."""

BOUNDS_PER_LINK = (
    "max_jerk",
    "max_jerk_sigma",
    "point.x",
    "point.y",
    "point.z",
    "limit",
    "margin",
    "max_speed",
    "max_acceleration",
)
"""The float64 fields of one ``JerkBound``, in message order (``exceeded`` is a bool)."""


def fields_per_link(order: int) -> int:
    """float64 values of one ``LinkMotionField`` of order n: Φ (9n), a (3n), the linear velocity,
    acceleration and jerk of the origin (9), ω (3), ω̇ (3) — in this, the message's, order."""
    return 12 * int(order) + 15


class _Writer:
    """Builds a template: static bytes written, float64 slots and bool offsets recorded."""

    def __init__(self):
        self.buf = bytearray(b"\x00\x01\x00\x00")  # CDR little-endian encapsulation
        self.doubles: list[int] = []  # float64 index (offset (4 + 8 k)) of each slot, in order
        self.bools: list[int] = []
        self.padding: list[int] = []  # offsets of alignment bytes (left uninitialised by rclpy)

    def _align(self, n: int) -> None:
        pad = (-(len(self.buf) - 4)) % n
        self.padding.extend(range(len(self.buf), len(self.buf) + pad))
        self.buf += bytes(pad)

    def u32(self, v: int) -> None:
        self._align(4)
        self.buf += struct.pack("<I", v)

    def u8(self, v: int) -> None:
        self.buf += bytes([v])

    def string(self, s: str) -> None:
        data = s.encode("utf-8") + b"\x00"
        self.u32(len(data))
        self.buf += data

    def f64(self, count: int = 1) -> None:
        """``count`` float64 slots (a sequence's elements or fixed fields)."""
        if count:
            self._align(8)
            for _ in range(count):
                self.doubles.append((len(self.buf) - 4) // 8)
                self.buf += bytes(8)

    def f64_seq(self, count: int) -> None:
        self.u32(count)
        self.f64(count)

    def bool(self) -> None:
        self.bools.append(len(self.buf))
        self.buf += b"\x00"

    def header(self, frame_id: str) -> None:
        self.buf += bytes(8)  # builtin_interfaces/Time: int32 sec, uint32 nanosec (offset 4)
        self.string(frame_id)


class _Template:
    """Rows of message bytes: a template, the float64 slots (S, per link) and the bool offsets."""

    def __init__(self, w: _Writer, per_link: int, nl: int):
        self.size = len(w.buf)
        self._width = 4 + 8 * ((self.size - 4 + 7) // 8)  # room for whole float64 views
        self.template = np.frombuffer(bytes(w.buf) + bytes(self._width - self.size), np.uint8)
        self.slots = (
            np.array(w.doubles, dtype=np.intp).reshape(nl, per_link)
            if nl
            else np.zeros((0, per_link), np.intp)
        )
        self.bool_at = np.array(w.bools, dtype=np.intp)
        self.padding = np.array(w.padding, dtype=np.intp)

    def rows(self, batch: int, rows: np.ndarray | None = None) -> np.ndarray:
        """(batch, width) uint8 rows holding the template (``rows``, if given, is reused: the
        static bytes are never written by :meth:`encode`, so a reused buffer keeps them)."""
        if rows is None or rows.shape[0] < batch or rows.shape[1] != self._width:
            rows = np.empty((batch, self._width), np.uint8)
            rows[:] = self.template
        return rows if rows.shape[0] == batch else rows[:batch]

    def _f64(self, rows: np.ndarray) -> np.ndarray:
        """The float64 view of rows (offset 4), cached for reused rows."""
        hit = getattr(self, "_f64_cache", None)
        if hit is not None and hit[0] is rows:
            return hit[1]
        view = rows[:, 4:].view("<f8")
        self._f64_cache = (rows, view)
        return view

    def _stamps(self, rows: np.ndarray, stamps_ns) -> None:
        ns = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        sec, nsec = np.divmod(ns, 1_000_000_000)
        st = rows[:, 4:12].view("<u4")
        st[:, 0] = (sec & 0xFFFFFFFF).astype(np.uint32)
        st[:, 1] = nsec.astype(np.uint32)

    def messages(self, rows: np.ndarray) -> list[bytes]:
        """Each row as the bytes of one message."""
        return [r[: self.size].tobytes() for r in rows]


def _put_stamp(u8, b, ns):
    sec = ns // 1_000_000_000
    nsec = ns - sec * 1_000_000_000
    sec &= 0xFFFFFFFF
    for k in range(4):
        u8[b, 4 + k] = (sec >> (8 * k)) & 0xFF
        u8[b, 8 + k] = (nsec >> (8 * k)) & 0xFF


_put_stamp = njit(_put_stamp, inline=True)


def _fill_fields(u8, f64, slots, est_at, phi, a, origin, angular, stamps, est):
    """The compiled :meth:`MotionFieldArrayLayout.encode`: per sample the stamp, ``estimated`` and
    every double of every link in message order (Φ 9n, a 3n, origin v/a/j (0 above n), ω, ω̇)."""
    batch, ns, n = phi.shape[0], phi.shape[1], phi.shape[2]
    for b in range(batch):
        _put_stamp(u8, b, stamps[b])
        u8[b, est_at] = est[b]
        for i in range(ns):
            row = slots[i]
            c = 0
            for j in range(n):
                for r in range(3):
                    for k in range(3):
                        f64[b, row[c]] = phi[b, i, j, r, k]
                        c += 1
            for j in range(n):
                for r in range(3):
                    f64[b, row[c]] = a[b, i, j, r]
                    c += 1
            for j in range(3):
                for r in range(3):
                    f64[b, row[c]] = origin[b, i, j, r] if j < n else 0.0
                    c += 1
            for j in range(2):
                for r in range(3):
                    f64[b, row[c]] = angular[b, i, j, r]
                    c += 1


def _fill_bounds(
    u8,
    f64,
    slots,
    bool_at,
    bound,
    sigma,
    point,
    position,
    limit,
    exceeded,
    margin,
    stamps,
    dbl_max,
):
    """The compiled :meth:`JerkBoundArrayLayout.encode`: per sample the stamp, per link the nine
    doubles of BOUNDS_PER_LINK (``sigma`` (B, S): max_jerk_sigma, m/s³) and ``exceeded``, then
    ``any_exceeded``."""
    batch, ns, m = bound.shape[0], bound.shape[1], bound.shape[2]
    for b in range(batch):
        _put_stamp(u8, b, stamps[b])
        anyx = False
        for i in range(ns):
            row = slots[i]
            if m >= 3:
                f64[b, row[0]] = bound[b, i, 2]
                f64[b, row[1]] = sigma[b, i]
                f64[b, row[2]] = point[b, i, 2, 0]
                f64[b, row[3]] = point[b, i, 2, 1]
                f64[b, row[4]] = point[b, i, 2, 2]
            else:
                f64[b, row[0]] = 0.0
                f64[b, row[1]] = 0.0
                f64[b, row[2]] = position[b, i, 0]
                f64[b, row[3]] = position[b, i, 1]
                f64[b, row[4]] = position[b, i, 2]
            f64[b, row[5]] = limit[i] if np.isfinite(limit[i]) else 0.0
            mg = margin[b, i]
            f64[b, row[6]] = mg if np.isfinite(mg) else (dbl_max if mg > 0 else -dbl_max)
            f64[b, row[7]] = bound[b, i, 0]
            f64[b, row[8]] = bound[b, i, 1] if m >= 2 else 0.0
            x = exceeded[b, i]
            u8[b, bool_at[i]] = 1 if x else 0
            anyx = anyx or x
        u8[b, bool_at[ns]] = 1 if anyx else 0


if AVAILABLE:  # pragma: no cover - depends on the environment
    _fill_fields, _fill_bounds = njit(_fill_fields), njit(_fill_bounds)


def _stamps_array(stamps_ns) -> np.ndarray:
    return np.asarray(stamps_ns, dtype=np.int64).reshape(-1)


class MotionFieldArrayLayout(_Template):
    """``hyperkin_msgs/MotionFieldArray`` of the links ``link_names``, order n, frame
    ``frame_id``."""

    def __init__(self, link_names, order: int, frame_id: str):
        self.link_names, self.order, self.frame_id = tuple(link_names), int(order), frame_id
        n, w = self.order, _Writer()
        w.header(frame_id)
        w.u8(n)
        w.bool()  # estimated
        w.u32(len(self.link_names))
        for name in self.link_names:
            w.string(name)
            w.f64_seq(9 * n)
            w.f64_seq(3 * n)
            w.f64(15)  # linear velocity, acceleration, jerk; angular velocity, acceleration
        super().__init__(w, fields_per_link(n), len(self.link_names))
        self.estimated_at = int(self.bool_at[0])
        self._lin = min(n, 3)

    def values(self, out) -> np.ndarray:
        """(B, S, fields_per_link(n)) float64 of a LinkOutputs, in message order."""
        b, s, n = out.phi.shape[0], len(self.link_names), self.order
        v = np.zeros((b, s, fields_per_link(n)))
        v[:, :, : 9 * n] = out.phi.reshape(b, s, 9 * n)
        v[:, :, 9 * n : 12 * n] = out.a.reshape(b, s, 3 * n)
        v[:, :, 12 * n : 12 * n + 3 * self._lin] = out.origin[:, :, : self._lin].reshape(
            b, s, 3 * self._lin
        )
        v[:, :, 12 * n + 9 :] = out.angular.reshape(b, s, 6)
        return v

    def encode(self, out, stamps_ns, estimated, rows: np.ndarray | None = None) -> np.ndarray:
        """Rows (B, ≥ size) uint8 of the messages of a LinkOutputs batch (``rows[:, :size]``)."""
        r = self.rows(out.phi.shape[0], rows)
        if AVAILABLE:
            est = np.asarray(estimated, dtype=np.uint8).reshape(-1)
            if est.shape[0] != r.shape[0]:
                est = np.full(r.shape[0], est[0], np.uint8)
            _fill_fields(
                r,
                self._f64(r),
                self.slots,
                self.estimated_at,
                out.phi,
                out.a,
                out.origin,
                out.angular,
                _stamps_array(stamps_ns),
                est,
            )
            return r
        self._stamps(r, stamps_ns)
        r[:, 4:].view("<f8")[:, self.slots.ravel()] = self.values(out).reshape(r.shape[0], -1)
        r[:, self.estimated_at] = np.asarray(estimated, dtype=np.uint8)
        return r


class JerkBoundArrayLayout(_Template):
    """``hyperkin_msgs/JerkBoundArray`` of the links ``link_names`` in frame ``frame_id``."""

    def __init__(self, link_names, frame_id: str):
        self.link_names, self.frame_id = tuple(link_names), frame_id
        w = _Writer()
        w.header(frame_id)
        w.u32(len(self.link_names))
        for name in self.link_names:
            w.string(name)
            w.f64(6)  # max_jerk, max_jerk_sigma, point x y z, limit
            w.bool()  # exceeded
            w.f64(3)  # margin, max_speed, max_acceleration
        w.bool()  # any_exceeded
        super().__init__(w, len(BOUNDS_PER_LINK), len(self.link_names))

    @staticmethod
    def values(out) -> np.ndarray:
        """(B, S, 9) float64 of a LinkOutputs in message order (limit 0 and margin ±DBL_MAX where
        there is no limit, so that what is published stays finite; max_jerk_sigma 0 for n < 3)."""
        b, s = out.exceeded.shape
        v = np.empty((b, s, len(BOUNDS_PER_LINK)))
        v[:, :, 0] = out.max_jerk
        v[:, :, 1] = out.max_jerk_sigma if out.order >= 3 else 0.0
        v[:, :, 2:5] = out.jerk_point
        v[:, :, 5] = np.where(np.isfinite(out.limit), out.limit, 0.0)
        v[:, :, 6] = np.clip(out.margin, -DBL_MAX, DBL_MAX)
        v[:, :, 7] = out.max_speed
        v[:, :, 8] = out.max_acceleration
        return v

    def encode(self, out, stamps_ns, rows: np.ndarray | None = None) -> np.ndarray:
        """Rows (B, ≥ size) uint8 of the messages of a LinkOutputs batch (``rows[:, :size]``)."""
        r = self.rows(out.exceeded.shape[0], rows)
        if AVAILABLE:
            _fill_bounds(
                r,
                self._f64(r),
                self.slots,
                self.bool_at,
                out.bound,
                out.max_jerk_sigma,
                out.point,
                out.position,
                out.limit,
                out.exceeded,
                out.margin,
                _stamps_array(stamps_ns),
                DBL_MAX,
            )
            return r
        self._stamps(r, stamps_ns)
        r[:, 4:].view("<f8")[:, self.slots.ravel()] = self.values(out).reshape(r.shape[0], -1)
        r[:, self.bool_at[:-1]] = out.exceeded
        r[:, self.bool_at[-1]] = out.exceeded.any(axis=1)
        return r


# ---------------------------------------------------------------------------- joint messages in
JOINT_ARRAYS = {
    "JointState": ("position", "velocity", "effort"),
    "JointJet": ("position", "velocity", "acceleration", "jerk", "higher"),
}
"""The float64[] fields of the joint messages, in message order."""


@dataclass(frozen=True, eq=False)
class JointLayout:
    """The CDR layout of one JointState / JointJet message.

    ``arrays[name] = (first, count)``: the float64 index of the array's first value in the
    message's doubles ``np.frombuffer(raw, '<f8', count=nd, offset=doff)`` and its length;
    ``seq_at``: byte offset of JointJet.seq (−1 for JointState); ``idx``/``vals``: the bytes that
    define the layout (frame id, names, array lengths; never padding or values), so that
    ``matches(raw)`` tells whether another message has the same layout.
    """

    kind: str
    size: int
    frame_id: str
    names: tuple[str, ...]
    doff: int
    nd: int
    arrays: dict
    seq_at: int
    idx: np.ndarray
    vals: np.ndarray

    def matches(self, raw) -> bool:
        b = np.frombuffer(raw, np.uint8)
        return len(b) == self.size and bool((b[self.idx] == self.vals).all())

    def doubles(self, raw) -> np.ndarray:
        return (
            np.frombuffer(raw, "<f8", count=self.nd, offset=self.doff) if self.nd else np.zeros(0)
        )

    def stamp(self, raw) -> tuple[int, int]:
        return struct.unpack_from("<iI", raw, 4)


def joint_layout(raw: bytes, kind: str) -> JointLayout:
    """The layout of one ``JointState`` or ``JointJet`` message's CDR bytes (``ValueError`` when
    they are not one: truncated, big-endian, implausible counts, bad strings)."""
    if kind not in JOINT_ARRAYS:
        raise ValueError(f"unknown joint message kind {kind!r}")
    if len(raw) < 12 or raw[0] != 0 or raw[1] != 1:
        raise ValueError("not little-endian CDR")
    keep: list[tuple[int, int]] = []

    def u32(o):
        o += (-(o - 4)) % 4
        if o + 4 > len(raw):
            raise ValueError("truncated")
        keep.append((o, o + 4))
        return struct.unpack_from("<I", raw, o)[0], o + 4

    def string(o):
        n, o = u32(o)
        if n == 0 or o + n > len(raw) or raw[o + n - 1] != 0:
            raise ValueError("bad string")
        keep.append((o, o + n))
        return raw[o : o + n - 1].decode("utf-8"), o + n

    frame_id, o = string(12)
    count, o = u32(o)
    if count > 100_000:
        raise ValueError("implausible name count")
    names = []
    for _ in range(count):
        s, o = string(o)
        names.append(s)
    spans = []
    for _ in JOINT_ARRAYS[kind]:
        n, o = u32(o)
        if n:
            o += (-(o - 4)) % 8
        spans.append((o, n))
        o += 8 * n
        if o > len(raw):
            raise ValueError("array runs past the end")
    seq_at = -1
    if kind == "JointJet":
        o += (-(o - 4)) % 8
        if o + 8 > len(raw):
            raise ValueError("no seq")
        seq_at, o = o, o + 8
    full = [(off, n) for off, n in spans if n]
    doff = full[0][0] if full else 4
    nd = (full[-1][0] + 8 * full[-1][1] - doff) // 8 if full else 0
    arrays = {
        name: ((off - doff) // 8, n) if n else (0, 0)
        for name, (off, n) in zip(JOINT_ARRAYS[kind], spans)
    }
    idx = np.concatenate([np.arange(a, b) for a, b in keep])
    return JointLayout(
        kind,
        len(raw),
        frame_id,
        tuple(names),
        doff,
        nd,
        arrays,
        seq_at,
        idx,
        np.frombuffer(raw, np.uint8)[idx].copy(),
    )


class JointJetLayout(_Template):
    """``hyperkin_msgs/JointJet`` bytes for fixed joint names and order n (publishers, replay)."""

    def __init__(self, names, order: int, frame_id: str = ""):
        self.names, self.order = tuple(names), int(order)
        k, n, w = len(self.names), self.order, _Writer()
        w.header(frame_id)
        w.u32(k)
        for name in self.names:
            w.string(name)
        for j in range(4):  # position, velocity, acceleration, jerk
            w.f64_seq(k if j <= n else 0)
        w.f64_seq(k * max(n - 3, 0))  # higher
        w._align(8)
        self.seq_at = len(w.buf)
        w.buf += bytes(8)
        super().__init__(w, k * (n + 1), 1)

    def encode(self, stamp_ns: int, q, derivs, seq: int = 0) -> bytes:
        """One message: q (dof,), derivs (n, dof) rows q̇, q̈, …; ``seq`` 1, 2, … (0: not set)."""
        r = self.rows(1, getattr(self, "_row", None))
        self._row = r
        self._stamps(r, [stamp_ns])
        r[0, 4:].view("<f8")[self.slots[0]] = np.concatenate([np.ravel(q), np.ravel(derivs)])
        r[0, self.seq_at : self.seq_at + 8] = np.frombuffer(struct.pack("<Q", int(seq)), np.uint8)
        return r[0, : self.size].tobytes()
