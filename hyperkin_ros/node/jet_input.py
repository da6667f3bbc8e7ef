"""JointJet CDR bytes (the node's raw subscription) in: decoded, or read straight into the jet.

A stream repeats one layout (frame id, joint names, array lengths: :func:`hyperkin_ros.wire.
joint_layout`).  :class:`JointJetDecoder` turns bytes into a :class:`DecodedJointJet` for the
handler's validation (the layout is parsed once, checked against rclpy's deserialisation, and
reused while the bytes that define it stay the same).  :class:`SteadyJetReader` is the
handler's validation of one layout done once: for each later message of that layout it only
checks the stamp and that every value is finite, and gathers the jet into model order.
"""

from __future__ import annotations

import struct

import numpy as np

from .._jit import AVAILABLE, njit
from ..wire import JOINT_ARRAYS, JointLayout, joint_layout

__all__ = [
    "DecodedJointJet",
    "JointJetDecoder",
    "DecodedJointState",
    "JointStateDecoder",
    "SteadyJetReader",
]

_STAMP = struct.Struct("<iI")
_SEQ = struct.Struct("<Q")
_ARRAYS = JOINT_ARRAYS["JointJet"]


class _Stamp:
    __slots__ = ("sec", "nanosec")


class _Header:
    __slots__ = ("stamp", "frame_id")


class DecodedJointJet:
    """A JointJet decoded from CDR: the message's attributes, with the ``float64[]`` fields as
    read-only numpy views into the received bytes (no copy); ``layout`` the wire layout."""

    __slots__ = (
        "header",
        "name",
        "position",
        "velocity",
        "acceleration",
        "jerk",
        "higher",
        "seq",
        "layout",
    )


class _LayoutDecoder:
    """CDR bytes of one joint message type → its decoded object, read through the layout of the
    last message that rclpy's deserialisation confirmed (``layout``; reused while the bytes that
    define it stay the same); rclpy's message where the layout parser disagrees with rclpy,
    ``None`` for bytes that are not such a message.  Subclasses name the message (``KIND``,
    ``_rclpy_type``) and fill the decoded object (``_make``)."""

    KIND = ""

    def __init__(self):
        self.layout: JointLayout | None = None
        self.cached = 0  # messages decoded through the cached layout
        self.parsed = 0  # messages parsed field by field

    def decode(self, raw):
        lay = self.layout
        if lay is not None and lay.matches(raw):
            self.cached += 1
            return self._make(raw, lay)
        return self._parse(raw)

    @staticmethod
    def _make(raw, lay: JointLayout):
        raise NotImplementedError

    @staticmethod
    def _rclpy_type():
        raise NotImplementedError

    @staticmethod
    def _same_extra(m, ref) -> bool:
        """Fields besides header, names and the float64 arrays that must agree with rclpy's."""
        return True

    def _parse(self, raw):
        from rclpy.serialization import deserialize_message

        self.parsed += 1
        try:
            ref = deserialize_message(raw, self._rclpy_type())
        except Exception:
            return None
        try:
            lay = joint_layout(bytes(raw), self.KIND)
        except (ValueError, struct.error, UnicodeDecodeError):
            return ref
        m = self._make(raw, lay)
        same = (
            m.name == tuple(ref.name)
            and m.header.frame_id == ref.header.frame_id
            and self._same_extra(m, ref)
            and (m.header.stamp.sec, m.header.stamp.nanosec)
            == (ref.header.stamp.sec, ref.header.stamp.nanosec)
            and all(
                np.array_equal(getattr(m, f), np.asarray(getattr(ref, f), float), equal_nan=True)
                for f in JOINT_ARRAYS[self.KIND]
            )
        )
        if not same:
            return ref
        self.layout = lay
        return m


def _fill(m, raw, lay: JointLayout):
    """``m``'s header (stamp, frame id), names, layout and float64 array views from ``raw``."""
    h = m.header = _Header()
    st = h.stamp = _Stamp()
    st.sec, st.nanosec = _STAMP.unpack_from(raw, 4)
    h.frame_id, m.name, m.layout = lay.frame_id, lay.names, lay
    d = lay.doubles(raw)
    for name in JOINT_ARRAYS[lay.kind]:
        first, count = lay.arrays[name]
        setattr(m, name, d[first : first + count])
    return m


class JointJetDecoder(_LayoutDecoder):
    """CDR bytes of a ``hyperkin_msgs/JointJet`` → :class:`DecodedJointJet` (see
    :class:`_LayoutDecoder`)."""

    KIND = "JointJet"

    @staticmethod
    def _rclpy_type():
        from hyperkin_msgs.msg import JointJet

        return JointJet

    @staticmethod
    def _make(raw, lay: JointLayout) -> DecodedJointJet:
        m = _fill(DecodedJointJet(), raw, lay)
        m.seq = _SEQ.unpack_from(raw, lay.seq_at)[0]
        return m

    @staticmethod
    def _same_extra(m, ref) -> bool:
        return m.seq == ref.seq


class DecodedJointState:
    """A JointState decoded from CDR: ``header``, ``name`` (the layout's tuple: one object per
    layout), ``position``/``velocity``/``effort`` read-only float64 views into the bytes."""

    __slots__ = ("header", "name", "position", "velocity", "effort", "layout")


class JointStateDecoder(_LayoutDecoder):
    """CDR bytes of a ``sensor_msgs/JointState`` → :class:`DecodedJointState` (see
    :class:`_LayoutDecoder`): the node's raw JointState subscription (rclpy's deserialisation
    costs ~3x the cached layout's reading)."""

    KIND = "JointState"

    @staticmethod
    def _rclpy_type():
        from sensor_msgs.msg import JointState

        return JointState

    @staticmethod
    def _make(raw, lay: JointLayout) -> DecodedJointState:
        return _fill(DecodedJointState(), raw, lay)


def _read_jet(u8, idx, vals, d, rows, gather, q, dq, i):
    """The bytes u8[idx] equal vals (the layout), every double d[rows] finite: then the jet
    d[gather] ((n + 1) x dof, model order) is copied into q[i], dq[i] and True returned."""
    for k in range(idx.shape[0]):
        if u8[idx[k]] != vals[k]:
            return False
    acc = 0.0
    for r in range(rows.shape[0]):
        for c in range(rows.shape[1]):
            acc += d[rows[r, c]]
    if not np.isfinite(acc):  # a sum is finite iff every term is (or it overflowed: checked below)
        for r in range(rows.shape[0]):
            for c in range(rows.shape[1]):
                if not np.isfinite(d[rows[r, c]]):
                    return False
    dof = q.shape[1]
    for c in range(dof):
        q[i, c] = d[gather[0, c]]
    for j in range(dq.shape[1]):
        for c in range(dof):
            dq[i, j, c] = d[gather[j + 1, c]]
    return True


if AVAILABLE:  # pragma: no cover - depends on the environment
    _read_jet = njit(_read_jet)


class SteadyJetReader:
    """The handler's checks of one JointJet layout, done once for a model state and order:
    every model joint present (columns), array lengths complete for the order, unknown names.
    :meth:`read` then takes a message of that layout into row ``i`` of its ``q`` (B, dof) and
    ``jet`` (B, n, dof) arrays and returns (stamp, seq), or None when it must take the handler's
    general path (other layout, bad or backwards stamp, a non-finite value anywhere in the jet
    rows, unknown joints' columns included)."""

    def __init__(self, layout: JointLayout, cols, unknown, order: int, state):
        self.layout, self.unknown, self.state, self.order = (
            layout,
            tuple(unknown),
            state,
            int(order),
        )
        k = len(layout.names)
        first = [layout.arrays[a][0] for a in _ARRAYS[:4]] + [
            layout.arrays["higher"][0] + j * k for j in range(max(self.order - 3, 0))
        ]
        rows = np.array(first[: self.order + 1], dtype=np.intp)[:, None]
        self._gather = rows + np.asarray(cols, dtype=np.intp)[None, :]  # (n + 1, dof), model order
        self._rows = rows + np.arange(k)[None, :]  # every joint of the message (unknown ones too)
        self._idx = np.ascontiguousarray(layout.idx, dtype=np.int64)
        self._vals = np.ascontiguousarray(layout.vals, dtype=np.uint8)
        self._g64, self._r64 = (
            np.ascontiguousarray(x, dtype=np.int64) for x in (self._gather, self._rows)
        )
        self.q, self.jet = np.empty((0, len(cols))), np.empty((0, self.order, len(cols)))
        self.step = None  # the node's node.steady.SteadyStep of this reader (built on first use)

    def reserve(self, batch: int) -> None:
        """Room for ``batch`` samples in ``q`` and ``jet``."""
        if self.q.shape[0] < batch:
            self.q, self.jet = (
                np.empty((batch, self.q.shape[1])),
                np.empty((batch,) + self.jet.shape[1:]),
            )

    def read(self, raw, last, i: int = 0):
        lay = self.layout
        if len(raw) != lay.size:
            return None
        stamp = _STAMP.unpack_from(raw, 4)
        if stamp[1] >= 1_000_000_000 or (last is not None and stamp < last):
            return None
        d = lay.doubles(raw)
        if AVAILABLE:
            if not _read_jet(
                np.frombuffer(raw, np.uint8),
                self._idx,
                self._vals,
                d,
                self._r64,
                self._g64,
                self.q,
                self.jet,
                i,
            ):
                return None
        else:
            if not lay.matches(raw) or not np.isfinite(d[self._rows]).all():
                return None
            jet = d[self._gather]
            self.q[i], self.jet[i] = jet[0], jet[1:]
        return stamp, _SEQ.unpack_from(raw, lay.seq_at)[0]

    @staticmethod
    def for_message(handler, msg) -> "SteadyJetReader | None":
        """A reader for the layout of ``msg``, a DecodedJointJet the handler has just accepted."""
        st = handler._state
        lay = getattr(msg, "layout", None)
        if lay is None or st is None:
            return None
        match = st.match_cache.get(lay.names)
        if match is None or isinstance(match[0], str):
            return None
        k, n = len(lay.names), handler.config.order
        sizes = [lay.arrays[a][1] for a in _ARRAYS]
        if (
            sizes[0] != k
            or any(s != k for s in sizes[1 : min(n, 3) + 1])
            or sizes[4] < k * max(n - 3, 0)
        ):
            return None
        return SteadyJetReader(lay, match[0], match[1], n, st)
