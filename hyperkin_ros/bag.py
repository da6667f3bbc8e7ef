"""Recorded robot runs: motion fields and jerk bounds from ROS 2 bags, without a ROS install.

Reads ``sensor_msgs/msg/JointState`` or ``hyperkin_msgs/msg/JointJet`` from a
rosbag2 bag (MCAP or sqlite3 storage) with the pure-Python ``rosbags`` library,
estimates the missing joint derivatives (offline centred fit by default, or the
node's causal estimator), evaluates the motion fields and per-link bounds in
vectorised chunks (memory stays bounded however long the bag is) and writes

* a rosbag2 bag (MCAP by default) with ``MotionFieldArray`` and
  ``JerkBoundArray`` topics, stamped like the input (header stamp copied,
  bag time = the input message's bag time);
* optionally a CSV (one row per sample and link) and a PNG plot;
* a summary (:class:`AnalysisSummary`, printed by the CLI).

The ``hyperkin_msgs`` types are registered in the ``rosbags`` typestore from
the package's ``.msg`` files (share directory when installed, else the source
checkout): one source of truth.

Speed: CDR decoding and encoding are vectorised.  All messages of one byte
layout (same joint names, array lengths, frame id — the normal case in a bag)
are decoded with numpy views into one stacked buffer; output messages are built
from a template serialised once by ``rosbags`` (self-checked against a full
``rosbags`` serialisation of the first message of every chunk) with the values
scattered into place by numpy.  Messages with an unusual layout take a
per-message path.  Nothing here imports rclpy.
"""

from __future__ import annotations

import math
import os
import struct
import sys
import time
from dataclasses import dataclass, field
from functools import lru_cache
from io import BytesIO
from pathlib import Path
from typing import Iterator

import numpy as np

__all__ = ["JOINT_STATE", "JOINT_JET", "FIELDS_TOPIC", "BOUNDS_TOPIC", "typestore", "msg_dir",
           "open_reader", "joint_connection", "read_joint_samples", "analyze_bag", "AnalysisSummary",
           "AnalyzeOptions", "JointChunk", "encode_joint_jet", "encode_joint_state"]

JOINT_STATE = "sensor_msgs/msg/JointState"
JOINT_JET = "hyperkin_msgs/msg/JointJet"
JOINT_TYPES = (JOINT_STATE, JOINT_JET)
FIELDS_TYPE = "hyperkin_msgs/msg/MotionFieldArray"
BOUNDS_TYPE = "hyperkin_msgs/msg/JerkBoundArray"
FIELDS_TOPIC = "/hyperkin/motion_fields"
BOUNDS_TOPIC = "/hyperkin/jerk_bounds"
_SOURCE_ROOT = Path(__file__).resolve().parent.parent
DBL_MAX = sys.float_info.max  # published instead of +inf (JerkBound.margin without a limit), as the node


# ------------------------------------------------------------------------------ types
def msg_dir() -> Path:
    """Directory with the ``hyperkin_msgs`` ``.msg`` files: share dir when installed, else the checkout."""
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
    """A ROS 2 Jazzy ``rosbags`` typestore with the ``hyperkin_msgs`` types registered from their .msg files."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for f in sorted(msg_dir().glob("*.msg")):
        types.update(get_types_from_msg(f.read_text(), f"hyperkin_msgs/msg/{f.stem}"))
    ts.register(types)
    return ts


# ------------------------------------------------------------------------------ reading
def _bag_error(path, exc) -> ValueError:
    text = str(exc).strip() or type(exc).__name__
    return ValueError(f"cannot read bag {str(path)!r}: {text}")


def open_reader(path):
    """An opened ``rosbags.rosbag2.Reader`` (caller closes); clear ``ValueError`` for non-bags."""
    from rosbags.rosbag2 import Reader

    p = Path(path)
    if not p.exists():
        raise ValueError(f"bag {str(path)!r} does not exist")
    if p.is_file():
        if (p.parent / "metadata.yaml").is_file():
            p = p.parent
        else:
            raise ValueError(f"{str(path)!r} is a file, not a rosbag2 bag directory (no metadata.yaml next to it)")
    if not (p / "metadata.yaml").is_file():
        raise ValueError(f"{str(path)!r} is not a rosbag2 bag directory (no metadata.yaml)")
    try:
        reader = Reader(p)
        reader.open()
    except Exception as exc:  # rosbags raises several types for broken bags
        raise _bag_error(path, exc) from None
    return reader


def joint_connection(reader, topic: str | None = None, types=JOINT_TYPES):
    """The connections of the joint topic (``topic`` or the single/first topic of a joint type)."""
    conns = list(reader.connections)
    listing = ", ".join(sorted({f"{c.topic} [{c.msgtype}]" for c in conns})) or "none"
    if topic is not None:
        sel = [c for c in conns if c.topic == topic]
        if not sel:
            raise ValueError(f"topic {topic!r} is not in the bag; topics: {listing}")
        bad = sorted({c.msgtype for c in sel if c.msgtype not in types})
        if bad:
            raise ValueError(f"topic {topic!r} has type {bad[0]}, expected one of {', '.join(types)}")
        if len({c.msgtype for c in sel}) > 1:
            raise ValueError(f"topic {topic!r} mixes message types {sorted({c.msgtype for c in sel})}")
        return sel
    cands = sorted({c.topic for c in conns if c.msgtype in types})
    if not cands:
        raise ValueError(f"the bag has no {' or '.join(types)} topic; topics: {listing}")
    for pref in ("/joint_states", "/joint_jet"):
        if pref in cands:
            return [c for c in conns if c.topic == pref]
    if len(cands) > 1:
        raise ValueError(f"the bag has several joint topics ({', '.join(cands)}); choose one with --topic")
    return [c for c in conns if c.topic == cands[0]]


def _iter_raw(reader, conns, path) -> Iterator[tuple[int, bytes]]:
    it = reader.messages(connections=conns)
    while True:
        try:
            conn, t, raw = next(it)
        except StopIteration:
            return
        except Exception as exc:  # truncated / corrupt storage
            raise _bag_error(path, exc) from None
        yield t, raw


# --- fast MCAP path: whole chunks, message indexes, one stacked buffer per chunk
class _FastReadUnsupported(Exception):
    pass


def _storage_connmap(storage, conns):
    """storage connection id -> the reader's connection (the matching of rosbags' DirectoryReader.messages)."""
    out = {}
    for x in storage.connections:
        for y in conns:
            if y.topic == x.topic and y.msgtype == x.msgtype and y.ext == x.ext \
                    and (not x.digest or not y.digest or y.digest == x.digest):
                out[x.id] = y
                break
    return out


def _mcap_plan(reader, conns):
    """[(storage, channel ids, chunks in the order rosbags yields them)] or raise _FastReadUnsupported.

    Only bags whose message order rosbags defines as the plain concatenation of
    the chunks (chunks of one file do not overlap in time) take this path.
    """
    if os.environ.get("HYPERKIN_BAG_FAST_READ", "1") == "0":
        raise _FastReadUnsupported("disabled")
    try:
        from rosbags.rosbag2.reader import DirectoryReader
        from rosbags.rosbag2.storage_mcap import McapReader
    except ImportError as exc:  # pragma: no cover
        raise _FastReadUnsupported(str(exc)) from None
    st = getattr(reader, "storage", None)
    if not isinstance(st, DirectoryReader) or st.metadata.compression_mode == "message":
        raise _FastReadUnsupported("not a plain rosbag2 directory")
    plan = []
    for storage in st.storages:
        if not isinstance(storage, McapReader) or storage.bio is None:
            raise _FastReadUnsupported("not MCAP storage")
        cmap = _storage_connmap(storage, conns)
        if not cmap:
            continue
        if not storage.chunks:
            raise _FastReadUnsupported("unchunked MCAP")
        ids = set(cmap)
        chunks = [c for c in storage.chunks if any(c.channel_count.get(i, 0) for i in ids)]
        chunks.sort(key=lambda c: (c.message_start_time, c.chunk_start_offset))
        for a, b in zip(chunks, chunks[1:]):
            if not (a.message_end_time < b.message_start_time
                    or (a.message_end_time == b.message_start_time and a.chunk_start_offset < b.chunk_start_offset)):
                raise _FastReadUnsupported("chunks overlap in time")
        plan.append((storage, sorted(ids), chunks))
    return plan


def _read_at(bio, off: int, n: int) -> bytes:
    bio.seek(off)
    b = bio.read(n)
    if len(b) != n:
        raise ValueError("unexpected end of file")
    return b


def _mcap_chunk_messages(storage, ids, chunk):
    """(log_times (k,), stacked (k, size) uint8 or None, raws list or None) of one chunk, rosbags' order."""
    from rosbags.rosbag2.storage_mcap import decompress

    bio = storage.bio
    head = _read_at(bio, chunk.chunk_start_offset, 9 + 40 + len(chunk.compression))
    if head[0] != 0x06:
        raise ValueError("chunk index points at no chunk")
    crc = struct.unpack_from("<I", head, 9 + 24)[0]
    data = decompress(_read_at(bio, chunk.chunk_start_offset + 9 + 40 + len(chunk.compression),
                               chunk.compressed_size), chunk.compression, chunk.uncompressed_size, crc)
    recs = np.frombuffer(data, np.uint8)
    offs, lts = [], []
    for cid in ids:
        if not chunk.channel_count.get(cid, 0):
            continue
        io = chunk.message_index_offsets.get(cid)
        if io is None:
            raise _FastReadUnsupported("no message index")
        h = _read_at(bio, io, 15)
        op, ln, ch, alen = struct.unpack("<BQHI", h)
        if op != 0x07 or ch != cid or alen % 16 or ln != 6 + alen:
            raise _FastReadUnsupported("unexpected message index record")
        pairs = np.frombuffer(_read_at(bio, io + 15, alen), "<u8").reshape(-1, 2)
        lts.append(pairs[:, 0].astype(np.int64))
        offs.append(pairs[:, 1].astype(np.int64))
    if not offs:
        return np.zeros(0, np.int64), None, []
    off = np.concatenate(offs)
    lt = np.concatenate(lts)
    o = np.argsort(off, kind="stable")  # file order, then by log time (stable), as rosbags sorts a chunk
    off, lt = off[o], lt[o]
    n = len(recs)
    if len(off) and (off.min() < 0 or off.max() + 31 > n):
        raise _FastReadUnsupported("message index offsets outside the chunk")
    # validate the records the index points at: opcode, channel, log time, length
    step = int(off[1] - off[0]) if len(off) > 1 else 0
    if len(off) > 1 and step > 0 and np.all(np.diff(off) == step):  # evenly spaced records: a strided view
        hdr = np.lib.stride_tricks.as_strided(recs[int(off[0]):], (len(off), 31), (step, 1))
    else:
        hdr = recs[off[:, None] + np.arange(31)]
    reclen = hdr[:, 1:9].copy().view("<u8")[:, 0].astype(np.int64)
    chan = hdr[:, 9:11].copy().view("<u2")[:, 0]
    rlt = hdr[:, 15:23].copy().view("<u8")[:, 0].astype(np.int64)
    chan_ok = np.all(chan == ids[0]) if len(ids) == 1 else np.all(np.isin(chan, ids))
    if np.any(hdr[:, 0] != 0x05) or not chan_ok or np.any(rlt != lt) \
            or np.any(reclen < 22) or np.any(off + 9 + reclen > n):
        raise _FastReadUnsupported("message index disagrees with the chunk records")
    if len(off) > 1 and np.any(np.diff(off) < 9 + reclen[:-1]):
        raise _FastReadUnsupported("overlapping message records")
    keep = (lt >= chunk.message_start_time) & (lt <= chunk.message_end_time)  # rosbags' start/stop filter
    if not keep.all():
        off, lt, reclen = off[keep], lt[keep], reclen[keep]
    o = np.argsort(lt, kind="stable")
    off, lt, reclen = off[o], lt[o], reclen[o]
    size = reclen - 22
    k = len(off)
    if k and np.all(size == size[0]):
        sz = int(size[0])
        start = off + 31
        if k > 1 and np.all(np.diff(start) == start[1] - start[0]) and start[1] > start[0]:
            view = np.lib.stride_tricks.as_strided(recs[int(start[0]):], (k, sz), (int(start[1] - start[0]), 1))
            stacked = view.copy()
        else:
            stacked = np.empty((k, sz), np.uint8)
            for s in range(0, k, 2048):
                e = min(k, s + 2048)
                stacked[s:e] = recs[start[s:e, None] + np.arange(sz)]
        return lt, stacked, None
    return lt, None, [data[int(a) + 31:int(a) + 9 + int(b)] for a, b in zip(off.tolist(), reclen.tolist())]


def _scan_chunk(storage, ids, chunk):
    """One chunk read record by record (rosbags' ``msgsrc``): (log_times, None, raws)."""
    from rosbags.rosbag2.storage_mcap import decompress

    bio = storage.bio
    head = _read_at(bio, chunk.chunk_start_offset, 9 + 40 + len(chunk.compression))
    crc = struct.unpack_from("<I", head, 9 + 24)[0]
    data = decompress(_read_at(bio, chunk.chunk_start_offset + 9 + 40 + len(chunk.compression),
                               chunk.compressed_size), chunk.compression, chunk.uncompressed_size, crc)
    msgs = []
    p, n = 0, len(data)
    while p < n:
        op = data[p]
        if p + 9 > n:
            raise ValueError("truncated record in chunk")
        ln = struct.unpack_from("<Q", data, p + 1)[0]
        if p + 9 + ln > n:
            raise ValueError("truncated record in chunk")
        if op == 0x05:
            cid, _, lt, _ = struct.unpack_from("<HIQQ", data, p + 9)
            if chunk.message_start_time <= lt <= chunk.message_end_time and cid in ids:
                msgs.append((lt, data[p + 31:p + 9 + ln]))
        p += 9 + ln
    msgs.sort(key=lambda x: x[0])
    return np.array([m[0] for m in msgs], dtype=np.int64), None, [m[1] for m in msgs]


def _iter_fast(reader, conns, path):
    """(log_times, stacked uint8 (k, size) or None, raws or None) per MCAP chunk, or None if unsupported."""
    try:
        plan = _mcap_plan(reader, conns)
    except _FastReadUnsupported:
        return None

    def gen():
        for storage, ids, chunks in plan:
            for ch in chunks:
                try:
                    try:
                        yield _mcap_chunk_messages(storage, ids, ch)
                    except _FastReadUnsupported:  # this chunk record by record, as rosbags reads it
                        yield _scan_chunk(storage, ids, ch)
                except Exception as exc:  # truncated / corrupt storage
                    raise _bag_error(path, exc) from None

    return gen()


# --- CDR (little endian, XCDR1 plain) layout of JointState / JointJet
class _Cursor:
    __slots__ = ("b", "o")

    def __init__(self, b: bytes):
        self.b, self.o = b, 4

    def align(self, n: int) -> None:
        self.o += (-(self.o - 4)) % n

    def u32(self) -> int:
        self.align(4)
        v = struct.unpack_from("<I", self.b, self.o)[0]
        self.o += 4
        return v

    def i32(self) -> int:
        self.align(4)
        v = struct.unpack_from("<i", self.b, self.o)[0]
        self.o += 4
        return v

    def string(self) -> str:
        n = self.u32()
        if n == 0 or self.o + n > len(self.b):
            raise ValueError("bad CDR string")
        s = self.b[self.o:self.o + n - 1].decode("utf-8", "replace")
        self.o += n
        return s

    def f64_array(self) -> tuple[int, int]:
        n = self.u32()
        if n:
            self.align(8)
        off = self.o
        self.o += 8 * n
        if self.o > len(self.b):
            raise ValueError("CDR array runs past the message end")
        return off, n


def _parse_layout(raw: bytes, n_arrays: int):
    """(sec, nsec, names, [(offset, count)] * n_arrays) of a JointState (3 arrays) / JointJet (5)."""
    if len(raw) < 12 or raw[0] != 0 or raw[1] != 1:
        raise ValueError("not little-endian CDR")
    c = _Cursor(raw)
    sec, nsec = c.i32(), c.u32()
    c.string()  # frame_id
    n = c.u32()
    if n > 100000:
        raise ValueError("implausible name count")
    names = tuple(c.string() for _ in range(n))
    arrays = [c.f64_array() for _ in range(n_arrays)]
    return sec, nsec, names, arrays


@dataclass
class _Layout:
    names: tuple[str, ...]
    arrays: list  # [(offset, count)]
    static: np.ndarray  # byte positions that must equal the template's
    template: np.ndarray  # the template message's bytes


def _make_layout(raw: bytes, n_arrays: int) -> _Layout:
    _, _, names, arrays = _parse_layout(raw, n_arrays)
    mask = np.ones(len(raw), dtype=bool)
    mask[4:12] = False
    for off, cnt in arrays:
        mask[off:off + 8 * cnt] = False
    if n_arrays == 5 and arrays:  # JointJet: its uint64 seq (and any tail bytes) after the arrays vary
        mask[arrays[-1][0] + 8 * arrays[-1][1]:] = False
    return _Layout(names, arrays, np.flatnonzero(mask), np.frombuffer(raw, np.uint8))


# sample status codes; the names are the node's rejection reasons (hyperkin_ros.node.REASONS)
S_OK, S_MISSING, S_DUPLICATE, S_LENGTH, S_MISSING_DERIVS, S_MALFORMED, S_EMPTY, S_BAD_STAMP = range(8)
STATUS_REASON = {S_MISSING: "missing_joint", S_DUPLICATE: "duplicate_joint", S_LENGTH: "length_mismatch",
                 S_MISSING_DERIVS: "missing_derivatives", S_MALFORMED: "malformed", S_EMPTY: "empty",
                 S_BAD_STAMP: "bad_stamp"}
REASON_TEXT = {
    "empty": "message has no joint names",
    "malformed": "message bytes could not be decoded",
    "missing_joint": "a URDF joint is missing from the message",
    "duplicate_joint": "a joint name appears more than once",
    "length_mismatch": "array lengths do not match the joint names",
    "missing_derivatives": "the JointJet carries fewer derivatives than the order",
    "non_finite": "NaN or infinite value in the input",
    "bad_stamp": "header stamp is invalid (nanosec >= 1e9)",
    "stamp_backwards": "header stamp goes backwards (or does not increase, for JointState)",
    "estimator_warmup": "causal estimator window not filled yet",
    "segment_too_short": "too few samples between stamp gaps for the centred fit",
    "non_finite_output": "the fields or bounds overflowed",
}


@dataclass
class JointChunk:
    """Decoded joint samples of one chunk, columns in the model's joint order.

    ``q`` (M, dof); ``velocity`` (M, dof) (NaN rows where the message had none);
    ``derivs`` (M, n, dof) for JointJet (rows of missing derivatives are zero,
    ``given_order`` (M,) the order each message carried); ``ok`` (M,) False
    where model joints were missing from the message or it was malformed.
    """

    stamps: np.ndarray
    log_times: np.ndarray
    q: np.ndarray
    velocity: np.ndarray | None
    derivs: np.ndarray | None
    has_velocity: np.ndarray | None  # (M,) bool, JointState: the message carried velocities
    status: np.ndarray  # int8: S_OK or a rejection code (STATUS_REASON)
    unknown_names: dict  # name -> messages of this chunk that carried it

    @property
    def ok(self) -> np.ndarray:
        return self.status == S_OK


class _Decoder:
    """Vectorised JointState / JointJet decoding into the model's joint order."""

    def __init__(self, msgtype: str, joint_names, order: int):
        self.jet = msgtype == JOINT_JET
        self.n_arrays = 5 if self.jet else 3
        self.joints = tuple(joint_names)
        self.dof = len(self.joints)
        self.order = order
        self.layouts: dict[int, list[_Layout]] = {}
        self._plans: dict[tuple, tuple] = {}

    def plan(self, names):
        """(message column of every model joint, unknown names) or (status, ()) as the node matches."""
        p = self._plans.get(names)
        if p is None:
            pos = {n: i for i, n in enumerate(names)}
            if len(pos) != len(names):
                p = (S_DUPLICATE, ())
            elif any(j not in pos for j in self.joints):
                p = (S_MISSING, ())
            else:
                known = set(self.joints)
                p = (np.array([pos[j] for j in self.joints], dtype=np.intp),
                     tuple(n for n in names if n not in known))
            if len(self._plans) > 256:
                self._plans.clear()
            self._plans[names] = p
        return p

    def _fill(self, rows, names, arrays, get, out_q, out_v, out_d, ok, unknown, out_hv):
        """Fill output rows from arrays [(offset,count)] read through get(offset, count) -> (k, count).

        Checks as the node's InputHandler: duplicate / missing joints, array lengths,
        JointJet derivatives filled in order and at least ``order`` of them.
        """
        idx, unk = self.plan(names)
        n = len(names)
        if n == 0:
            ok[rows] = S_EMPTY
            return
        if isinstance(idx, int):  # a status: duplicate / missing joints
            ok[rows] = idx
            return
        if arrays[0][1] != n:
            ok[rows] = S_LENGTH
            return
        sel = idx
        if not self.jet:
            off, cnt = arrays[1]
            if cnt not in (0, n):
                ok[rows] = S_LENGTH
                return
            for name in unk:
                unknown[name] = unknown.get(name, 0) + len(rows)
            out_q[rows] = get(*arrays[0])[:, sel]
            if cnt == n:
                out_v[rows] = get(off, cnt)[:, sel]
                out_hv[rows] = True
            return
        # JointJet: velocity, acceleration, jerk, higher (orders 4..), filled in order without gaps
        given = 0
        for j in range(1, 4):
            cnt = arrays[j][1]
            if cnt == 0:
                break
            if cnt != n:
                ok[rows] = S_LENGTH
                return
            given += 1
        off, cnt = arrays[4]
        if any(arrays[j][1] for j in range(given + 1, 4)) or (cnt and given < 3) or cnt % n:
            ok[rows] = S_LENGTH
            return
        given += cnt // n
        for name in unk:
            unknown[name] = unknown.get(name, 0) + len(rows)
        if given < self.order:
            ok[rows] = S_MISSING_DERIVS
            return
        out_q[rows] = get(*arrays[0])[:, sel]
        for j in range(1, min(3, self.order) + 1):
            off_j, cnt_j = arrays[j]
            out_d[rows, j - 1] = get(off_j, cnt_j)[:, sel]
        extra = max(self.order - 3, 0)
        if extra:
            h = get(off, extra * n)
            out_d[rows, 3:3 + extra] = h.reshape(h.shape[0], extra, n)[:, :, sel]

    def decode(self, log_times, raws, stacked=None) -> JointChunk:
        """Decode messages given as ``raws`` (bytes each) or ``stacked`` (M, size) uint8 (all one size)."""
        m = len(raws) if stacked is None else len(stacked)
        dof = self.dof
        out_q = np.full((m, dof), np.nan)
        out_v = None if self.jet else np.full((m, dof), np.nan)
        out_d = np.zeros((m, self.order, dof)) if self.jet else None
        ok = np.zeros(m, dtype=np.int8)  # status: S_OK or a rejection code
        out_hv = np.zeros(m, dtype=bool)
        sec = np.zeros(m, dtype=np.int64)
        nsec = np.zeros(m, dtype=np.int64)
        unknown: dict = {}
        if stacked is not None:
            groups = [(stacked.shape[1], np.arange(m), stacked)] if m else []
        else:
            lens = np.fromiter(map(len, raws), dtype=np.int64, count=m)
            groups = []
            for size in np.unique(lens):
                rows = np.flatnonzero(lens == size)
                groups.append((size, rows, np.frombuffer(b"".join([raws[i] for i in rows]),
                                                         np.uint8).reshape(len(rows), int(size))))
        for size, rows, buf in groups:
            pending = np.ones(len(rows), dtype=bool)
            for _ in range(4):  # a few layouts per size are tried in bulk, the rest one by one
                if not pending.any():
                    break
                first = int(np.flatnonzero(pending)[0])
                try:
                    lay = _make_layout(buf[first].tobytes(), self.n_arrays)
                except (ValueError, struct.error, UnicodeError):
                    ok[rows[first]] = S_MALFORMED
                    pending[first] = False
                    continue
                sub = np.flatnonzero(pending)
                whole = len(sub) == len(buf)
                cand = buf if whole else buf[sub]
                smask = np.zeros(cand.shape[1], np.uint8)
                smask[lay.static] = 0xFF
                # static bytes equal the template's: (x ^ template) & mask == 0 (elementwise, no gather)
                match = ~np.any(np.bitwise_and(np.bitwise_xor(cand, lay.template), smask), axis=1)
                if match.all():
                    block = cand
                else:
                    sub = sub[match]
                    block = cand[match]
                pending[sub] = False
                r = rows[sub]
                sec[r] = block[:, 4:8].copy().view("<i4")[:, 0]
                nsec[r] = block[:, 8:12].copy().view("<u4")[:, 0]

                def get(off, cnt, block=block):
                    return block[:, off:off + 8 * cnt].copy().view("<f8")

                self._fill(r, lay.names, lay.arrays, get, out_q, out_v, out_d, ok, unknown, out_hv)
            for k in np.flatnonzero(pending):  # leftovers: one by one
                i = int(rows[k])
                raw = buf[k].tobytes()
                try:
                    s, ns, names, arrays = _parse_layout(raw, self.n_arrays)
                except (ValueError, struct.error, UnicodeError):
                    ok[i] = S_MALFORMED
                    continue
                sec[i], nsec[i] = s, ns

                def get(off, cnt, raw=raw):
                    return np.frombuffer(raw, "<f8", count=cnt, offset=off)[None]

                self._fill(np.array([i]), names, arrays, get, out_q, out_v, out_d, ok, unknown, out_hv)
        ok[(ok == S_OK) & ((nsec < 0) | (nsec >= 1_000_000_000))] = S_BAD_STAMP
        stamps = sec * 1_000_000_000 + nsec
        return JointChunk(stamps, np.asarray(log_times, dtype=np.int64), out_q, out_v, out_d,
                          None if self.jet else out_hv, ok, unknown)


def read_joint_samples(reader, conns, joint_names, *, order: int = 3, chunk: int = 20000,
                       path="bag") -> Iterator[JointChunk]:
    """Decoded chunks of the joint topic in bag order."""
    dec = _Decoder(conns[0].msgtype, joint_names, order)
    fast = _iter_fast(reader, conns, path)
    if fast is not None:
        yield from _read_fast(dec, fast, chunk)
        return
    times: list[int] = []
    raws: list[bytes] = []
    for t, raw in _iter_raw(reader, conns, path):
        times.append(t)
        raws.append(raw)
        if len(raws) >= chunk:
            yield dec.decode(times, raws)
            times, raws = [], []
    if raws:
        yield dec.decode(times, raws)


def _read_fast(dec, pieces, chunk: int) -> Iterator[JointChunk]:
    """Regroup per-MCAP-chunk pieces (log times, stacked or raws) into decoded chunks of ``chunk`` samples."""
    buf: list = []  # [(lt, stacked, raws)]
    have = 0

    def emit(parts):
        lt = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0, np.int64)
        if all(p[1] is not None for p in parts) and len({p[1].shape[1] for p in parts}) == 1:
            st = parts[0][1] if len(parts) == 1 else np.concatenate([p[1] for p in parts])
            return dec.decode(lt, None, stacked=st)
        raws = []
        for _, st, rw in parts:
            raws.extend([r.tobytes() for r in st] if st is not None else rw)
        return dec.decode(lt, raws)

    for piece in pieces:
        if not len(piece[0]):
            continue
        buf.append(piece)
        have += len(piece[0])
        while have >= chunk:
            take, parts, rest = chunk, [], []
            for lt, st, rw in buf:
                k = len(lt)
                if take >= k:
                    parts.append((lt, st, rw))
                    take -= k
                elif take > 0:
                    parts.append((lt[:take], None if st is None else st[:take], None if rw is None else rw[:take]))
                    rest.append((lt[take:], None if st is None else st[take:], None if rw is None else rw[take:]))
                    take = 0
                else:
                    rest.append((lt, st, rw))
            buf, have = rest, have - chunk
            yield emit(parts)
    if have:
        yield emit(buf)


# ------------------------------------------------------------------------------ encoding
class _Template:
    """Batch CDR encoder: a message serialised once by rosbags, doubles/bools located, then scattered."""

    def __init__(self, build, n_f64: int, n_bool: int, msgtype: str):
        ts = typestore()
        self.build, self.msgtype = build, msgtype
        rng = np.random.default_rng(12345)
        sentinel = rng.uniform(1.0, 2.0, n_f64) * 1e-200
        base = ts.serialize_cdr(build(1, 2, sentinel, np.zeros(n_bool, bool)), msgtype)
        self.size = len(base)
        raw = bytes(base)
        offs = np.empty(n_f64, dtype=np.intp)
        for k, v in enumerate(sentinel):
            pos = raw.find(struct.pack("<d", v))
            if pos < 0 or (pos - 4) % 8 or raw.find(struct.pack("<d", v), pos + 1) >= 0:
                raise RuntimeError(f"template for {msgtype}: cannot locate double {k}")
            offs[k] = pos
        boffs = np.empty(n_bool, dtype=np.intp)
        for k in range(n_bool):
            flags = np.zeros(n_bool, bool)
            flags[k] = True
            other = bytes(ts.serialize_cdr(build(1, 2, sentinel, flags), msgtype))
            diff = [i for i in range(len(raw)) if raw[i] != other[i]]
            if len(other) != len(raw) or len(diff) != 1:
                raise RuntimeError(f"template for {msgtype}: cannot locate bool {k}")
            boffs[k] = diff[0]
        # rows of R bytes, the message at column 4, so CDR-aligned doubles are 8-aligned in the row
        self.row = -(-(self.size + 4) // 8) * 8
        self.f64_cols = (offs + 4) // 8
        self.bool_cols = boffs + 4
        self._jcols = np.ascontiguousarray((offs - 4) // 8, dtype=np.int64)  # double index after the CDR header
        self._bpos = np.ascontiguousarray(boffs, dtype=np.int64)
        self._raw_bytes = np.frombuffer(raw, np.uint8).copy()
        # the bytes no value lands on (CDR header, strings, lengths, padding): (start, length) runs
        fixed = np.ones(self.size, bool)
        fixed[4:12] = False  # stamp
        for o in offs:
            fixed[o:o + 8] = False
        fixed[boffs] = False
        d = np.diff(np.r_[0, fixed.astype(np.int8), 0])
        st, en = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
        self._static_runs = np.ascontiguousarray(np.stack([st, en - st], axis=1), dtype=np.int64)
        self.template = np.zeros(self.row, np.uint8)
        self.template[4:4 + self.size] = np.frombuffer(raw, np.uint8)

    def encode(self, stamps_ns, values, flags) -> tuple[np.ndarray, list]:
        """Messages for stamps (M,), doubles (M, n_f64), bools (M, n_bool): (buffer, [memoryview per message])."""
        m = len(stamps_ns)
        buf = np.empty((m, self.row), np.uint8)
        buf[:] = self.template
        sec = (stamps_ns // 1_000_000_000).astype("<i4")
        nsec = (stamps_ns % 1_000_000_000).astype("<u4")
        buf[:, 8:12] = sec.view(np.uint8).reshape(m, 4)
        buf[:, 12:16] = nsec.view(np.uint8).reshape(m, 4)
        buf.view("<f8")[:, self.f64_cols] = values
        if len(self.bool_cols):
            buf[:, self.bool_cols] = flags.astype(np.uint8)
        flat = memoryview(buf.reshape(-1))
        start = 4
        views = [flat[start + i * self.row: start + i * self.row + self.size] for i in range(m)]
        return buf, views

    def jcols(self) -> np.ndarray:
        """Double index (from message byte 4) of every value, template order."""
        return self._jcols

    def bpos(self) -> np.ndarray:
        """Message byte of every bool, template order."""
        return self._bpos

    def runs_raw(self) -> np.ndarray:
        """The template message bytes."""
        return self._raw_bytes

    def static_runs(self) -> np.ndarray:
        """(start, length) of the message bytes that no double, bool or the stamp covers."""
        return self._static_runs

    def runs(self):
        """Contiguous runs (message double index, value column, length) of the doubles (cached)."""
        r = getattr(self, "_runs", None)
        if r is None:
            d = (self.f64_cols * 8 - 8) // 8  # double index j <-> raw message byte 4 + 8 j
            r = []
            s = 0
            for k in range(1, len(d) + 1):
                if k == len(d) or d[k] != d[k - 1] + 1:
                    r.append((int(d[s]), s, k - s))
                    s = k
            self._runs = r = tuple(r)
            self._raw = self.template[4:4 + self.size].copy()
            self._boffs = self.bool_cols - 4
        return r

    def fill(self, buf: np.ndarray, start: int, row: int, stamps_ns, values, flags) -> None:
        """Write k messages into the flat uint8 ``buf``: message i at byte ``start + i * row`` (any alignment)."""
        runs = self.runs()
        k = len(stamps_ns)
        rows = np.ndarray((k, self.size), np.uint8, buffer=buf, offset=start, strides=(row, 1))
        rows[:] = self._raw
        rows[:, 4:8] = (stamps_ns // 1_000_000_000).astype("<i4").view(np.uint8).reshape(k, 4)
        rows[:, 8:12] = (stamps_ns % 1_000_000_000).astype("<u4").view(np.uint8).reshape(k, 4)
        nd = (self.size - 4) // 8
        dv = np.ndarray((k, nd), "<f8", buffer=buf, offset=start + 4, strides=(row, 8))
        for j, c, n in runs:
            dv[:, j:j + n] = values[:, c:c + n]
        if len(self._boffs):
            rows[:, self._boffs] = flags.astype(np.uint8)

    def check(self, stamp_ns, values, flags, encoded) -> None:
        """Compare one encoded message with a full rosbags serialisation (guards the template)."""
        ref = typestore().serialize_cdr(self.build(int(stamp_ns) // 1_000_000_000, int(stamp_ns) % 1_000_000_000,
                                                   values, flags), self.msgtype)
        if bytes(ref) != bytes(encoded):
            raise RuntimeError(f"batch encoder of {self.msgtype} disagrees with rosbags")


_MSG_HDR = 31  # MCAP Message record: opcode, length, channel id, sequence, log time, publish time
_CHUNK_HDR = 49  # MCAP Chunk record: opcode, length, start, end, uncompressed size, crc, compression "", size
_BLOCK = 4096  # O_DIRECT alignment (file offset, length, memory)


class _BulkUnsupported(Exception):
    pass


def _aligned_empty(n: int) -> np.ndarray:
    a = np.empty(n + _BLOCK, np.uint8)
    o = (-a.ctypes.data) % _BLOCK
    return a[o:o + n]


class _McapBulk:
    """Whole MCAP chunks of fixed-size, pre-serialised messages, written into a ``rosbags`` MCAP writer.

    ``rosbags`` writes the header, schemas, channels, summary, footer and
    metadata.yaml as usual (so ``ros2 bag info`` / the rosbags Reader read the
    bag); the message data is laid out here with numpy — one row per sample
    holding one Message record per part (fields, bounds), message indexes and
    chunk indexes as rosbags writes them, no chunk compression — instead of
    ~10 µs of Python per message.  The file is appended with ``O_DIRECT``
    (page-aligned blocks, on a writer thread) where the file system allows it:
    on this class of VM buffered writes cost ~2.7 s of kernel CPU per GB,
    direct ones ~0.1 s.  Anything unexpected in the rosbags internals raises
    :class:`_BulkUnsupported` at set-up (the caller then writes per message).
    """

    CHUNK_BYTES = 4 << 20

    def __init__(self, writer, parts):
        st = getattr(writer, "storage", None)
        need_st = ("bio", "chunks", "chunk", "channel_stats", "message_start_time", "message_end_time",
                   "compression", "path")
        if st is None or not all(hasattr(st, a) for a in need_st) or st.compression != "" \
                or not all(hasattr(writer, a) for a in ("counts", "min_timestamp", "max_timestamp")) \
                or not hasattr(st.chunk, "bio") or getattr(st.chunk, "msgs", None):
            raise _BulkUnsupported("rosbags MCAP writer internals differ")
        self.w, self.st = writer, st
        self.parts = list(parts)  # [(connection, _Template)]
        self.cols, col = [], 0
        self.static = []
        for conn, tmpl in self.parts:
            self.cols.append(col)
            self.static.append(np.frombuffer(struct.pack("<BQHI", 0x05, 22 + tmpl.size, conn.id, 0), np.uint8))
            col += _MSG_HDR + tmpl.size
        self.row = col
        self.rows_per_chunk = max(1, self.CHUNK_BYTES // self.row)
        self.prefix = np.frombuffer(st.chunk.bio.getvalue(), np.uint8)  # schema + channel records
        st.chunk.bio = BytesIO()
        st.bio.flush()
        end = st.bio.tell()
        path = str(st.path)
        self.fd_plain = os.open(path, os.O_WRONLY)
        self.fd_direct = None
        if hasattr(os, "O_DIRECT") and os.environ.get("HYPERKIN_BAG_DIRECT", "1") != "0":
            try:
                self.fd_direct = os.open(path, os.O_WRONLY | os.O_DIRECT)
            except OSError:
                self.fd_direct = None
        self.tail_off = end - end % _BLOCK
        with open(path, "rb") as f:
            f.seek(self.tail_off)
            self.tail = np.frombuffer(f.read(end - self.tail_off), np.uint8)
        from concurrent.futures import ThreadPoolExecutor

        self.pool = ThreadPoolExecutor(1, thread_name_prefix="hyperkin-bag-write")
        self.pending = []  # [(future, buffer)]
        self.free = []  # recycled page-aligned buffers
        self.buf_bytes = _CHUNK_HDR + self.rows_per_chunk * (self.row + 32) + 2 * _BLOCK + len(self.prefix) + 4096
        self.error = None

    def _pwrite(self, buf, n, off):
        mv = memoryview(buf)[:n]
        done = 0
        if self.fd_direct is not None:
            try:
                while done < n:
                    k = os.pwrite(self.fd_direct, mv[done:], off + done)
                    if k <= 0 or k % _BLOCK:
                        done += max(k, 0)
                        break
                    done += k
            except OSError:  # e.g. EINVAL: the file system refuses direct I/O; buffered from now on
                self.fd_direct = None
        while done < n:
            done += os.pwrite(self.fd_plain, mv[done:], off + done)

    def _alloc(self, n: int) -> np.ndarray:
        """A page-aligned buffer of n bytes, recycled from finished writes (fresh pages cost a fault and a
        zeroing each: ~0.4 s of kernel time per GB)."""
        free = self.free
        for i in range(len(free) - 1, -1, -1):
            if len(free[i]) >= n:
                base = free.pop(i)
                return base, base[:n]
        base = _aligned_empty(max(n, self.buf_bytes))
        return base, base[:n]

    def _reap(self, block: bool) -> None:
        while self.pending and (block or self.pending[0][0].done()):
            fut, base = self.pending.pop(0)
            fut.result()
            if len(base) >= self.buf_bytes and len(self.free) < 64:
                self.free.append(base)

    def _submit(self, buf, n, off, base):
        self._reap(False)
        while len(self.pending) >= 8:  # bounded queue: wait for the oldest write
            fut, done_base = self.pending.pop(0)
            fut.result()
            if len(done_base) >= self.buf_bytes and len(self.free) < 64:
                self.free.append(done_base)
        self.pending.append((self.pool.submit(self._pwrite, buf, n, off), base))

    def write(self, log_times, stamps, payloads=None, fill=None) -> None:
        """m samples: log times (m,), header stamps (m,), and either per part (values (m, n_f64), flags (m, n_bool))
        in ``payloads`` or a ``fill(segments)`` callback that writes the Message records of output rows
        [s, e) into ``rows`` (uint8 (e - s, row), part p at column ``cols[p]``) for every
        (buf, offset of rows in buf, rows, s, e) of ``segments`` (payloads: the record headers are written here)."""
        m = len(log_times)
        if not m:
            return
        logt = np.asarray(log_times, dtype=np.int64)
        nparts = len(self.parts)
        segs, chunks = [], []
        r = len(self.tail)
        for s in range(0, m, self.rows_per_chunk):
            e = min(m, s + self.rows_per_chunk)
            k = e - s
            pre = self.prefix
            self.prefix = self.prefix[:0]
            rec_len = len(pre) + k * self.row
            idx_len = nparts * (15 + 16 * k)
            total = _CHUNK_HDR + rec_len + idx_len
            base, buf = self._alloc(r + total)
            lt = logt[s:e]
            t0, t1 = int(lt.min()), int(lt.max())
            buf[r:r + _CHUNK_HDR] = np.frombuffer(struct.pack("<BQQQQIIQ", 0x06, 40 + rec_len, t0, t1, rec_len, 0, 0,
                                                              rec_len), np.uint8)
            p0 = r + _CHUNK_HDR
            buf[p0:p0 + len(pre)] = pre
            r0 = p0 + len(pre)
            rows = buf[r0:r0 + k * self.row].reshape(k, self.row)
            segs.append((buf, r0, rows, s, e))
            chunk_off = self.tail_off + r  # file offset of the Chunk record
            q = p0 + rec_len
            index_offsets = []
            for (conn, tmpl), col in zip(self.parts, self.cols):
                index_offsets.append((conn.id, chunk_off + (q - r)))
                buf[q:q + 15] = np.frombuffer(struct.pack("<BQHI", 0x07, 6 + 16 * k, conn.id, 16 * k), np.uint8)
                pairs = np.empty((k, 2), "<u8")
                pairs[:, 0] = lt
                pairs[:, 1] = len(pre) + col + np.arange(k, dtype=np.int64) * self.row
                buf[q + 15:q + 15 + 16 * k] = pairs.view(np.uint8).reshape(-1)
                q += 15 + 16 * k
            rec = BytesIO()
            rec.write(struct.pack("<QQQQI", t0, t1, chunk_off, _CHUNK_HDR + rec_len, 10 * nparts))
            for cid, off in index_offsets:
                rec.write(struct.pack("<HQ", cid, off))
            rec.write(struct.pack("<QIQQ", idx_len, 0, rec_len, rec_len))
            self.st.chunks.append(rec)
            end = r + total
            n_al = end - end % _BLOCK
            chunks.append((buf, r, end, n_al, self.tail_off, base))
            self.tail_off += n_al
            r = end - n_al
        if fill is not None:
            fill(segs)
        else:
            for buf, r0, rows, s, e in segs:
                ltb = logt[s:e].astype("<u8").view(np.uint8).reshape(e - s, 8)
                for (conn, tmpl), col, stat, (vals, flags) in zip(self.parts, self.cols, self.static, payloads):
                    rows[:, col:col + 15] = stat
                    rows[:, col + 15:col + 23] = ltb
                    rows[:, col + 23:col + 31] = ltb
                    tmpl.fill(buf, r0 + col + _MSG_HDR, self.row, stamps[s:e], vals[s:e], flags[s:e])
        # each buffer starts with the unaligned tail of the one before; then the aligned blocks go out
        for buf, r, end, n_al, off, base in chunks:
            buf[:r] = self.tail
            self.tail = buf[n_al:end].copy()
            if n_al:
                self._submit(buf, n_al, off, base)
            elif len(base) >= self.buf_bytes:
                self.free.append(base)
        t0, t1 = int(logt.min()), int(logt.max())
        st, w = self.st, self.w
        st.message_start_time = min(st.message_start_time, t0)
        st.message_end_time = max(st.message_end_time, t1)
        w.min_timestamp = min(w.min_timestamp, t0)
        w.max_timestamp = max(w.max_timestamp, t1)
        for conn, _ in self.parts:
            st.channel_stats[conn.id] += m
            w.counts[conn.id] += m

    def finish(self) -> None:
        """Wait for the writes, write the unaligned tail; rosbags then appends the summary at the end."""
        if self.pool is None:
            return
        try:
            for f, _ in self.pending:
                f.result()
        finally:
            self.pending = []
            self.pool.shutdown(wait=True)
            self.pool = None
            try:
                if len(self.prefix):  # nothing was written: the schema/channel records go back to rosbags
                    self.st.chunk.bio.write(self.prefix.tobytes())
                if len(self.tail):
                    tail = self.tail.tobytes()
                    done = 0
                    while done < len(tail):
                        done += os.pwrite(self.fd_plain, tail[done:], self.tail_off + done)
            finally:
                for fd in (self.fd_plain, self.fd_direct):
                    if fd is not None:
                        os.close(fd)
                self.st.bio.seek(self.tail_off + len(self.tail))


def _vec(ts, xyz):
    return ts.types["geometry_msgs/msg/Vector3"](x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))


def _header(ts, sec, nsec, frame):
    return ts.types["std_msgs/msg/Header"](stamp=ts.types["builtin_interfaces/msg/Time"](sec=int(sec),
                                                                                         nanosec=int(nsec)),
                                           frame_id=frame)


def fields_values(fields_phi, fields_a, origin, n: int) -> np.ndarray:
    """Doubles of MotionFieldArray in template order: per link phi (9n), a (3n), 5 Vector3 → (M, L·(12n+15))."""
    m, nl = fields_a.shape[:2]
    zero = np.zeros((m, nl, 3))
    lin = [origin[:, :, j] if j < n else zero for j in range(3)]
    w = np.stack([fields_phi[:, :, 0, 2, 1], fields_phi[:, :, 0, 0, 2], fields_phi[:, :, 0, 1, 0]], axis=-1)
    if n >= 2:
        wd = np.stack([fields_phi[:, :, 1, 2, 1] - fields_phi[:, :, 1, 1, 2],
                       fields_phi[:, :, 1, 0, 2] - fields_phi[:, :, 1, 2, 0],
                       fields_phi[:, :, 1, 1, 0] - fields_phi[:, :, 1, 0, 1]], axis=-1) * 0.5
    else:
        wd = zero
    parts = [fields_phi.reshape(m, nl, 9 * n), fields_a.reshape(m, nl, 3 * n)] + lin + [w, wd]
    return np.concatenate(parts, axis=-1).reshape(m, -1)


def _fields_template(link_names, n: int, frame: str, estimated: bool) -> _Template:
    ts = typestore()
    per = 12 * n + 15
    nl = len(link_names)

    def build(sec, nsec, v, flags):
        v = np.asarray(v).reshape(nl, per)
        links = []
        for i, name in enumerate(link_names):
            r = v[i]
            o = 12 * n
            links.append(ts.types["hyperkin_msgs/msg/LinkMotionField"](
                link=name, phi=r[:9 * n].copy(), a=r[9 * n:12 * n].copy(),
                linear_velocity=_vec(ts, r[o:o + 3]), linear_acceleration=_vec(ts, r[o + 3:o + 6]),
                linear_jerk=_vec(ts, r[o + 6:o + 9]), angular_velocity=_vec(ts, r[o + 9:o + 12]),
                angular_acceleration=_vec(ts, r[o + 12:o + 15])))
        return ts.types[FIELDS_TYPE](header=_header(ts, sec, nsec, frame), order=n, estimated=estimated, links=links)

    return _Template(build, nl * per, 0, FIELDS_TYPE)


def _bounds_template(link_names, frame: str) -> _Template:
    ts = typestore()
    nl = len(link_names)

    def build(sec, nsec, v, flags):
        v = np.asarray(v).reshape(nl, 8)
        links = [ts.types["hyperkin_msgs/msg/JerkBound"](
            link=name, max_jerk=float(r[0]),
            point=ts.types["geometry_msgs/msg/Point"](x=float(r[1]), y=float(r[2]), z=float(r[3])),
            limit=float(r[4]), exceeded=bool(flags[i]), margin=float(r[5]), max_speed=float(r[6]),
            max_acceleration=float(r[7])) for i, (name, r) in enumerate(zip(link_names, v))]
        return ts.types[BOUNDS_TYPE](header=_header(ts, sec, nsec, frame), links=links,
                                     any_exceeded=bool(flags[nl]))

    return _Template(build, nl * 8, nl + 1, BOUNDS_TYPE)


def encode_joint_state(stamp_ns: int, names, position, velocity=(), effort=(), frame_id: str = "") -> bytes:
    """CDR bytes of a sensor_msgs/JointState (for tests, benchmarks and tools)."""
    ts = typestore()
    msg = ts.types[JOINT_STATE](header=_header(ts, stamp_ns // 10**9, stamp_ns % 10**9, frame_id), name=list(names),
                                position=np.asarray(position, float), velocity=np.asarray(velocity, float),
                                effort=np.asarray(effort, float))
    return bytes(ts.serialize_cdr(msg, JOINT_STATE))


def encode_joint_jet(stamp_ns: int, names, position, derivs, frame_id: str = "", seq: int = 0) -> bytes:
    """CDR bytes of a hyperkin_msgs/JointJet from q (dof,) and derivatives (n, dof) (``seq``: 0 = not set)."""
    ts = typestore()
    d = np.asarray(derivs, float).reshape(-1, len(names))
    rows = [d[j] if j < len(d) else np.zeros(0) for j in range(3)]
    higher = d[3:].reshape(-1) if len(d) > 3 else np.zeros(0)
    msg = ts.types[JOINT_JET](header=_header(ts, stamp_ns // 10**9, stamp_ns % 10**9, frame_id), name=list(names),
                              position=np.asarray(position, float), velocity=rows[0], acceleration=rows[1],
                              jerk=rows[2], higher=higher,
                              **({"seq": int(seq)} if "seq" in ts.types[JOINT_JET].__dataclass_fields__ else {}))
    return bytes(ts.serialize_cdr(msg, JOINT_JET))


# ------------------------------------------------------------------------------ analysis
@dataclass
class AnalyzeOptions:
    topic: str | None = None
    order: int = 3
    urdf: str | None = None
    out: str | None = None
    storage: str = "mcap"
    csv: str | None = None
    plot: str | None = None
    causal: bool = False
    window: int = 15
    degree: int | None = None
    timeout: float = 0.1
    use_velocity: bool = True
    jerk_limit: float = math.inf
    link_jerk: dict = field(default_factory=dict)
    write_fields: bool = True
    links: tuple = ()  # () = every link except the root (the node's default)
    capsule_radius: float = 0.05
    chunk: int = 20000
    progress: bool | None = None  # None: when stderr is a terminal and the bag is long
    overwrite: bool = False
    fast_bounds: bool = True  # the numba bounds kernel (hyperkin_ros._fast_bounds) when available


@dataclass
class LinkStats:
    max_speed: float = 0.0
    t_speed: int | None = None  # stamp (ns) of the maximum; None while all values are 0
    max_acceleration: float = 0.0
    t_acceleration: int | None = None
    max_jerk: float = 0.0
    t_jerk: int | None = None
    geometry: bool = True
    violations: list = field(default_factory=list)  # [(start_ns, end_ns, samples, peak)]
    open: list | None = None
    exceeded_samples: int = 0


@dataclass
class AnalysisSummary:
    """What :func:`analyze_bag` did: counts, per-link maxima and violation ranges, stage timings."""

    topic: str = ""
    msgtype: str = ""
    order: int = 3
    estimator: str = ""
    messages: int = 0
    analysed: int = 0
    skipped: dict = field(default_factory=dict)  # reason -> count
    unknown_joints: dict = field(default_factory=dict)  # name -> messages that carried it
    links: dict = field(default_factory=dict)  # link -> LinkStats
    limits: dict = field(default_factory=dict)  # link -> jerk limit (inf: none)
    first_stamp: int | None = None
    last_stamp: int | None = None
    timings: dict = field(default_factory=dict)
    outputs: dict = field(default_factory=dict)

    def skip(self, reason: str, count: int) -> None:
        if count:
            self.skipped[reason] = self.skipped.get(reason, 0) + int(count)

    @property
    def violations(self) -> dict:
        return {k: v.violations for k, v in self.links.items() if v.violations}

    def table(self) -> str:
        """The human summary printed by ``hyperkin analyze``."""
        t0 = self.first_stamp or 0

        def rel(t):
            return (t - t0) * 1e-9

        def at(t):
            return f"{'-':>9}" if t is None else f"{rel(t):9.3f}"

        def stamp(t):
            return f"{t // 10**9}.{t % 10**9:09d}"

        lines = [f"topic {self.topic} [{self.msgtype}], order {self.order}, derivatives: {self.estimator}",
                 f"messages {self.messages}, analysed {self.analysed}, skipped "
                 + (", ".join(f"{k}: {v}" for k, v in sorted(self.skipped.items())) or "0")]
        if self.unknown_joints:
            lines.append("ignored joints not in the URDF: "
                         + ", ".join(f"{k} ({v} msgs)" for k, v in sorted(self.unknown_joints.items())))
        if self.first_stamp is not None:
            lines.append(f"stamps {stamp(self.first_stamp)} .. {stamp(self.last_stamp)} s "
                         f"(times below relative to the first, s)")
        head = f"{'link':<22}{'max speed':>11}{'@t':>9}{'max acc':>11}{'@t':>9}{'max jerk':>12}{'@t':>9}" \
               f"{'limit':>10}  violations"
        lines += [head, "-" * len(head)]
        for name, s in self.links.items():
            lim = self.limits.get(name, math.inf)
            viol = "-" if not s.violations else f"{len(s.violations)} ranges, {s.exceeded_samples} samples"
            if not s.geometry:
                viol = "(no geometry: bounds are 0)"
            lines.append(f"{name:<22}{s.max_speed:11.4g}{at(s.t_speed)}{s.max_acceleration:11.4g}"
                         f"{at(s.t_acceleration)}{s.max_jerk:12.4g}{at(s.t_jerk)}"
                         f"{(f'{lim:.4g}' if math.isfinite(lim) else 'none'):>10}  {viol}")
        for name, s in self.links.items():
            for a, b, k, peak in s.violations[:20]:
                lines.append(f"  {name}: jerk over {self.limits[name]:.4g} m/s^3 from {rel(a):.4f} to {rel(b):.4f} s"
                             f" ({k} samples, peak {peak:.4g})")
            if len(s.violations) > 20:
                lines.append(f"  {name}: ... {len(s.violations) - 20} more ranges")
        if self.timings:
            total = sum(self.timings.values())
            lines.append("time: " + ", ".join(f"{k} {v:.2f} s" for k, v in self.timings.items())
                         + f" (total {total:.2f} s, {self.analysed / max(total, 1e-9):,.0f} samples/s)")
        return "\n".join(lines)


class _Progress:
    def __init__(self, total: int, enabled: bool):
        self.total, self.enabled, self.last = max(total, 1), enabled, 0.0

    def update(self, done: int, force=False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self.last < 0.2:
            return
        self.last = now
        frac = min(done / self.total, 1.0)
        bar = "#" * int(30 * frac)
        sys.stderr.write(f"\ranalyze [{bar:<30}] {100 * frac:5.1f}% {done}/{self.total}")
        sys.stderr.flush()

    def close(self, done: int) -> None:
        if self.enabled:
            self.update(done, force=True)
            sys.stderr.write("\n")
            sys.stderr.flush()


class _Timer:
    def __init__(self, timings: dict):
        self.t = timings

    def __call__(self, name):
        timer = self

        class _C:
            def __enter__(self):
                self.s = time.perf_counter()

            def __exit__(self, *a):
                timer.t[name] = timer.t.get(name, 0.0) + time.perf_counter() - self.s

        return _C()


class _Centred:
    """Streams :func:`centered_derivatives` over chunks with a context of ``window`` samples on each side.

    Results equal a single call over the whole recording: the centred window of
    a sample (and its segment clipping) only sees ``window // 2`` neighbours, and
    segments split at gaps are local.
    """

    def __init__(self, order, window, degree, timeout):
        self.order, self.window, self.degree, self.timeout = order, window, degree, timeout
        self.ctx = None  # (t, q, v) of the last `window` emitted samples
        self.pend = []  # list of (t, q, v, extra) arrays

    def _estimate(self, t, q, v):
        from .estimator import centered_derivatives

        use_v = v is not None and np.all(np.isfinite(v))
        return centered_derivatives(t, q, self.order, window=self.window, degree=self.degree,
                                    timeout=self.timeout, dq=v if use_v else None)

    def push(self, t, q, v, extra, final=False):
        """Add samples; returns a list of (t, derivs, valid, extra) ready to emit."""
        if len(t):
            self.pend.append((t, q, v, extra))
        total = sum(len(p[0]) for p in self.pend)
        w = self.window
        if not final and total <= 2 * w:
            return []
        cat = [np.concatenate([p[i] for p in self.pend]) for i in range(3)]
        ex = {k: np.concatenate([p[3][k] for p in self.pend]) for k in self.pend[0][3]} if self.pend else {}
        n_emit = total if final else total - w
        if n_emit <= 0:
            return []
        if self.ctx is not None:
            c = len(self.ctx[0])
            full = [np.concatenate([self.ctx[i], cat[i]]) for i in range(3)]
        else:
            c, full = 0, cat
        d, valid = self._estimate(full[0], full[1], full[2])
        out = (cat[0][:n_emit], d[c:c + n_emit], valid[c:c + n_emit], cat[1][:n_emit],
               {k: v[:n_emit] for k, v in ex.items()})
        keep_from = max(0, c + n_emit - w)
        self.ctx = tuple(full[i][keep_from:c + n_emit] for i in range(3))
        rest = [x[n_emit:] for x in cat]
        self.pend = [(rest[0], rest[1], rest[2], {k: v[n_emit:] for k, v in ex.items()})] if len(rest[0]) else []
        return [out]


def _limits_vector(link_names, opts: "AnalyzeOptions") -> np.ndarray:
    """Jerk limit per selected link as the node reads its parameters: global ``jerk_limit``
    (0 or inf: none), per-link ``link_jerk`` (0: use the global one, inf: none).  inf = no limit."""
    def num(v, what):
        try:
            v = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"{what} must be a number, got {v!r}") from None
        if math.isnan(v) or v < 0:
            raise ValueError(f"{what} must be >= 0 (0 or inf: no limit), got {v}")
        return v

    g = num(opts.jerk_limit, "jerk limit")
    g = math.inf if g <= 0 else g
    out = []
    for n in link_names:
        v = num(opts.link_jerk[n], f"jerk limit of link {n!r}") if n in opts.link_jerk else 0.0
        out.append(g if v == 0 else v)
    return np.array(out, dtype=float)


class _Plot:
    """Bounded-memory per-link jerk envelope for the PNG: max per block of samples."""

    def __init__(self, total: int, nl: int, bins: int = 4000):
        self.block = max(1, -(-total // bins))
        self.t, self.v = [], []
        self.acc_t, self.acc_v, self.acc_n = None, None, 0

    def add(self, t, jerk):
        i = 0
        m = len(t)
        while i < m:
            if self.acc_n == 0:
                self.acc_t, self.acc_v = t[i], np.full(jerk.shape[1], -np.inf)
            take = min(self.block - self.acc_n, m - i)
            self.acc_v = np.maximum(self.acc_v, jerk[i:i + take].max(axis=0))
            self.acc_n += take
            i += take
            if self.acc_n == self.block:
                self.flush()

    def flush(self):
        if self.acc_n:
            self.t.append(self.acc_t)
            self.v.append(self.acc_v)
            self.acc_n = 0


def _write_plot(path, plot: _Plot, summary: AnalysisSummary, link_names, limits):
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    plot.flush()
    fig, ax = plt.subplots(figsize=(11, 5.5), dpi=100)
    t0 = summary.first_stamp or 0
    if plot.t:
        t = (np.asarray(plot.t) - t0) * 1e-9
        v = np.asarray(plot.v)
        for i, name in enumerate(link_names):
            line, = ax.plot(t, v[:, i], lw=1.0, label=name)
            lim = limits[i]
            if math.isfinite(lim):
                ax.axhline(lim, color=line.get_color(), ls="--", lw=0.8)
    drawn = False
    for name, s in summary.links.items():
        for a, b, k, peak in s.violations:
            ax.axvspan((a - t0) * 1e-9, max((b - t0) * 1e-9, (a - t0) * 1e-9 + 1e-3), color="red", alpha=0.15,
                       label=None if drawn else "limit exceeded")
            ax.plot([(a - t0) * 1e-9], [peak], "rx")
            drawn = True
    ax.set_xlabel("time since first sample [s]")
    ax.set_ylabel("jerk bound over link geometry [m/s³]")
    ax.set_title(f"per-link jerk bound ({summary.topic}, {summary.analysed} samples)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)


def analyze_bag(bag, opts: AnalyzeOptions | None = None, **kw) -> AnalysisSummary:
    """Analyse a bag (see the module docstring).  User mistakes raise ``ValueError``."""
    from .kinematics import KinematicModel
    from .resources import bundled_urdf

    opts = opts or AnalyzeOptions()
    for k, v in kw.items():
        if not hasattr(opts, k):
            raise TypeError(f"unknown option {k}")
        setattr(opts, k, v)
    if not 1 <= int(opts.order) <= 32:
        raise ValueError(f"--order must be between 1 and 32, got {opts.order}")
    if opts.window < 2:
        raise ValueError(f"--window must be >= 2, got {opts.window}")
    if opts.storage not in ("mcap", "sqlite3"):
        raise ValueError(f"--storage must be mcap or sqlite3, got {opts.storage!r}")
    if opts.chunk < 1:
        raise ValueError("chunk must be >= 1")
    order = int(opts.order)
    from . import bounds as bounds_mod

    model = KinematicModel.from_urdf(opts.urdf or bundled_urdf())
    links = tuple(opts.links) if opts.links else model.link_names[1:]  # the node's default: all but the root
    unknown = [x for x in links if x not in model.link_names]
    if unknown:
        raise ValueError(f"links {unknown} are not in the robot model; known: {', '.join(model.link_names)}")
    unknown = sorted(set(opts.link_jerk) - set(model.link_names))
    if unknown:
        raise ValueError(f"jerk limits for links {unknown} not in the robot model")
    sel = np.array([model.link_names.index(x) for x in links], dtype=np.intp)
    nsel = len(links)
    limits = _limits_vector(links, opts)
    all_limits = _limits_vector(model.link_names, opts)
    limits_obj = bounds_mod.Limits(jerk=math.inf, link_jerk={n: v for n, v in zip(model.link_names, all_limits)
                                                            if math.isfinite(v)})
    geometry = bounds_mod.prepare_geometry(model, capsule_radius=opts.capsule_radius, missing_mesh="warn")
    fast_bounds = None
    if opts.fast_bounds:
        from . import _fast_bounds

        fast_bounds = _fast_bounds if _fast_bounds.AVAILABLE else None
    b_orders = tuple(range(1, min(order, 3) + 1))
    n_b = len(b_orders)
    # the compiled analysis (bounds of the selected links, checks, limits, message bytes by kernels)
    fast_ok = fast_bounds is not None and order <= 3 and getattr(fast_bounds, "_analyse_c", None) is not None
    lim_pub = np.ascontiguousarray(np.where(np.isfinite(limits), limits, 0.0))
    pool = None
    if fast_ok:
        from concurrent.futures import ThreadPoolExecutor

        pool = ThreadPoolExecutor(2, thread_name_prefix="hyperkin-bag")
    stage_pool = None
    if fast_ok and os.environ.get("HYPERKIN_BAG_PIPELINE", "1") != "0":
        from concurrent.futures import ThreadPoolExecutor

        stage_pool = ThreadPoolExecutor(1, thread_name_prefix="hyperkin-bag-stage")
    out_path = Path(opts.out) if opts.out else None
    if out_path is not None and out_path.exists():
        if not opts.overwrite:
            raise ValueError(f"output {str(out_path)!r} exists; remove it or choose another --out")
        import shutil

        shutil.rmtree(out_path)

    summary = AnalysisSummary(order=order, limits=dict(zip(links, limits.tolist())))
    summary.links = {n: LinkStats(geometry=n not in geometry.no_geometry) for n in links}
    timer = _Timer(summary.timings)
    reader = open_reader(bag)
    writer = csv_file = bulk = None
    try:
        conns = joint_connection(reader, opts.topic)
        msgtype = conns[0].msgtype
        jet = msgtype == JOINT_JET
        summary.topic, summary.msgtype = conns[0].topic, msgtype
        if jet:
            summary.estimator = "given (JointJet)"
        elif opts.causal:
            summary.estimator = f"causal (node's estimator, window {opts.window})"
        else:
            summary.estimator = f"centred offline fit (window {opts.window})"
        total = sum(c.msgcount for c in conns)
        progress = _Progress(total, (sys.stderr.isatty() and total > 50000) if opts.progress is None
                             else bool(opts.progress))
        # causal estimator as in the node
        causal = None
        if not jet and opts.causal:
            from .estimator import CausalPolyEstimator

            causal = CausalPolyEstimator(model.dof, order, window=opts.window, degree=opts.degree,
                                         timeout=opts.timeout, use_velocity=opts.use_velocity)
        centred = None if (jet or causal) else _Centred(order, opts.window, opts.degree, opts.timeout)
        if centred is not None:
            try:
                centred._estimate(np.arange(opts.window + 1) * 10**6, np.zeros((opts.window + 1, model.dof)), None)
            except ValueError as exc:
                raise ValueError(f"estimator settings: {exc}") from None
        if out_path is not None:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if opts.storage == "mcap" else StoragePlugin.SQLITE3
            try:
                writer = Writer(out_path, version=9, storage_plugin=plugin)
                writer.open()
            except Exception as exc:
                raise ValueError(f"cannot create output bag {str(out_path)!r}: {exc}") from None
            ts = typestore()
            c_fields = writer.add_connection(FIELDS_TOPIC, FIELDS_TYPE, typestore=ts) if opts.write_fields else None
            c_bounds = writer.add_connection(BOUNDS_TOPIC, BOUNDS_TYPE, typestore=ts)
            t_fields = _fields_template(links, order, model.root, not jet) if opts.write_fields else None
            t_bounds = _bounds_template(links, model.root)
            summary.outputs["bag"] = str(out_path)
            if opts.storage == "mcap":
                parts = ([(c_fields, t_fields)] if t_fields is not None else []) + [(c_bounds, t_bounds)]
                try:
                    bulk = _McapBulk(writer, parts)
                except _BulkUnsupported:
                    bulk = None
                bulk_tmpls = [tm for _, tm in parts]
        if opts.csv:
            try:
                csv_file = open(opts.csv, "w", newline="")
            except OSError as exc:
                raise ValueError(f"cannot write CSV {opts.csv!r}: {exc.strerror}") from None
            csv_file.write("stamp,link,max_speed,max_acceleration,max_jerk,limit,exceeded\n")
            summary.outputs["csv"] = opts.csv
        plot = _Plot(total, len(links)) if opts.plot else None
        state = {"last": None, "done": 0}
        n_names = ("speed", "acceleration", "jerk")

        def process(t, logt, q, derivs):
            """Fields, bounds, outputs and statistics for accepted samples with derivatives (as the node)."""
            if not len(t):
                return
            if fast_ok:
                r = process_fast(t, logt, q, derivs)
            else:
                r = process_numpy(t, logt, q, derivs)
            if r is None:
                return
            t, speed, acc, jerk, exceeded = r
            with timer("write"):
                if csv_file is not None:
                    _write_csv(csv_file, t, links, speed, acc, jerk, limits, exceeded)
            with timer("summary"):
                for i, name in enumerate(links):
                    s = summary.links[name]
                    for arr, attr in ((speed, "speed"), (acc, "acceleration"), (jerk, "jerk")):
                        k = int(np.argmax(arr[:, i]))
                        if arr[k, i] > getattr(s, f"max_{attr}"):
                            setattr(s, f"max_{attr}", float(arr[k, i]))
                            setattr(s, f"t_{attr}", int(t[k]))
                    ex = exceeded[:, i]
                    if ex.any() or s.open is not None:
                        _track_ranges(s, t, ex, jerk[:, i])
                if plot is not None:
                    plot.add(t, jerk)
                if summary.first_stamp is None:
                    summary.first_stamp = int(t[0])
                summary.last_stamp = int(t[-1])
                summary.analysed += len(t)

        def payloads_of(t, phi, a_, origin, speed, acc, jerk, point, exceeded, margin):
            """Message doubles and bools in template order (numpy), per output part."""
            m = len(t)
            payloads = []
            if t_fields is not None:
                payloads.append((fields_values(phi, a_, origin, order), np.zeros((m, 0), bool)))
            lim_pub = np.broadcast_to(np.where(np.isfinite(limits), limits, 0.0)[:, None], (m, nsel, 1))
            marg_pub = np.where(np.isfinite(margin), margin, np.where(margin > 0, DBL_MAX, -DBL_MAX))
            bvals = np.concatenate([jerk[..., None], point, lim_pub, marg_pub[..., None], speed[..., None],
                                    acc[..., None]], axis=-1).reshape(m, -1)
            flags = np.concatenate([exceeded, exceeded.any(axis=1)[:, None]], axis=1)
            payloads.append((bvals, flags))
            return payloads

        def write_messages(t, logt, payloads):
            tmpls = ([(c_fields, t_fields)] if t_fields is not None else []) + [(c_bounds, t_bounds)]
            if bulk is not None:
                for (_, tm), (vv, ff) in zip(tmpls, payloads):  # guard the batch layout, once per chunk
                    one = np.empty(tm.size, np.uint8)
                    tm.fill(one, 0, tm.size, t[:1], vv[:1], ff[:1])
                    tm.check(t[0], vv[0], ff[0], one)
                bulk.write(logt, t, payloads)
            else:
                for (conn, tm), (vv, ff) in zip(tmpls, payloads):
                    buf, views = tm.encode(t, vv, ff)
                    tm.check(t[0], vv[0], ff[0], views[0])
                    for lt, mv in zip(logt.tolist(), views):
                        writer.write(conn, lt, mv)

        def process_fast(t, logt, q, derivs):
            """Compiled path: fields and bounds in two halves on two threads, messages written by kernels."""
            m = len(t)
            cuts = [0, m // 2, m] if m >= 2048 else [0, m]
            spans = list(zip(cuts[:-1], cuts[1:]))

            def run(fn, args):
                if len(args) == 1:
                    return [fn(*args[0])]
                return list(pool.map(lambda x: fn(*x), args))

            with timer("fields"), np.errstate(all="ignore"):
                fs = run(lambda lo, hi: model.motion_fields(q[lo:hi], derivs[lo:hi]), spans)
            with timer("bounds"), np.errstate(all="ignore"):
                rs = run(lambda f: fast_bounds.analyse(f.phi, f.a, f.pose, geometry, sel, n_b, limits, order >= 3),
                         [(f,) for f in fs])
                srcs = [np.flatnonzero(r["good"]) for r in rs]
                n_good = sum(len(s) for s in srcs)
                if n_good < m:
                    summary.skip("non_finite_output", m - n_good)
                    if not n_good:
                        return None
                good = np.concatenate([r["good"] for r in rs])
                tg, lg = (t, logt) if n_good == m else (t[good], logt[good])

                def cat(key):
                    return np.concatenate([r[key][s] for r, s in zip(rs, srcs)])

                speed, acc, jerk, exceeded = cat("speed"), cat("acc"), cat("jerk"), cat("exceeded")
            with timer("write"):
                if writer is None:
                    pass
                elif bulk is None:
                    phi = np.concatenate([f.phi[s][:, sel] for f, s in zip(fs, srcs)])
                    a_ = np.concatenate([f.a[s][:, sel] for f, s in zip(fs, srcs)])
                    write_messages(tg, lg, payloads_of(tg, phi, a_, cat("origin"), speed, acc, jerk, cat("point"),
                                                       exceeded, cat("margin")))
                else:
                    offs = np.cumsum([0] + [len(s) for s in srcs])

                    def fill_half(h, segs):
                        f, r, src, o0, o1 = fs[h], rs[h], srcs[h], offs[h], offs[h + 1]
                        for buf, r0, rows, s, e in segs:
                            a0, b0 = max(s, o0), min(e, o1)
                            if a0 >= b0:
                                continue
                            sub = rows[a0 - s:b0 - s]
                            ss = src[a0 - o0:b0 - o0]
                            for p, (tm, col, hdr) in enumerate(zip(bulk_tmpls, bulk.cols, bulk.static)):
                                fast_bounds._records_c(sub, col, hdr, tm.runs_raw(), tm.static_runs(), lg[a0:b0],
                                                       tg[a0:b0])
                                dv = np.ndarray((b0 - a0, (tm.size - 4) // 8), "<f8", buffer=buf,
                                                offset=r0 + (a0 - s) * bulk.row + col + _MSG_HDR + 4,
                                                strides=(bulk.row, 8))
                                if tm is t_fields:
                                    fast_bounds._fields_values_c(dv, tm.jcols(), ss, f.phi, f.a, r["origin"], sel,
                                                                 order, n_b)
                                else:
                                    fast_bounds._bounds_values_c(dv, tm.jcols(), sub, col + _MSG_HDR, tm.bpos(), ss,
                                                                 r["speed"], r["acc"], r["jerk"], r["point"],
                                                                 r["exceeded"], r["margin"], lim_pub, DBL_MAX)

                    def fill(segs):
                        run(fill_half, [(h, segs) for h in range(len(fs))])
                        # guard: the first message of the batch against a full rosbags serialisation
                        h = next(i for i, s in enumerate(srcs) if len(s))
                        k0 = int(srcs[h][0])
                        f, r = fs[h], rs[h]
                        one = lambda key: r[key][k0:k0 + 1]  # noqa: E731
                        pl = payloads_of(tg[:1], f.phi[k0:k0 + 1][:, sel], f.a[k0:k0 + 1][:, sel], one("origin"),
                                         one("speed"), one("acc"), one("jerk"), one("point"), one("exceeded"),
                                         one("margin"))
                        buf, r0, rows, s, e = segs[0]
                        for tm, col, (vv, ff) in zip(bulk_tmpls, bulk.cols, pl):
                            tm.check(tg[0], vv[0], ff[0], rows[0, col + _MSG_HDR:col + _MSG_HDR + tm.size])
                            rec = np.empty(_MSG_HDR, np.uint8)
                            rec[:15] = bulk.static[bulk_tmpls.index(tm)]
                            rec[15:23] = rec[23:31] = np.frombuffer(struct.pack("<Q", int(lg[0])), np.uint8)
                            if not np.array_equal(rows[0, col:col + _MSG_HDR], rec):
                                raise RuntimeError("bulk MCAP message record header disagrees")

                    bulk.write(lg, tg, fill=fill)
            return tg, speed, acc, jerk, exceeded

        def process_numpy(t, logt, q, derivs):
            with timer("fields"), np.errstate(all="ignore"):
                f = model.motion_fields(q, derivs)
            with timer("bounds"), np.errstate(all="ignore"):
                origin = None
                if fast_bounds is not None and order <= 3:  # any batch size: results independent of chunking
                    nrm, pts, org = fast_bounds.bounds(f, geometry, len(b_orders))
                    b = bounds_mod.FieldBounds(geometry.link_names, b_orders, nrm, pts, geometry.no_geometry,
                                               geometry.overshoot, geometry.shapes.source)
                    origin = org[:, sel]
                else:
                    b = bounds_mod.field_bounds(model, f, orders=b_orders, geometry=geometry)
                nb = b.max_norm[:, sel]  # (M, L, orders)
                m = len(t)
                zero = np.zeros((m, nsel))
                speed = nb[:, :, 0]
                acc = nb[:, :, 1] if order >= 2 else zero
                if order >= 3:
                    jerk, point = nb[:, :, 2], b.argmax[:, sel, 2]
                    chk = bounds_mod.check_limits(b, limits_obj)
                    exceeded, margin = chk.exceeded[:, sel], chk.margin[:, sel]
                else:  # no jerk field: nothing to bound or check (as the node)
                    jerk, point = zero, f.pose[:, sel][:, :, :3, 3]
                    exceeded, margin = np.zeros((m, nsel), bool), np.full((m, nsel), math.inf)
                phi, a_ = f.phi[:, sel], f.a[:, sel]
                if origin is None:
                    origin = np.einsum("mljab,mlb->mlja", phi, f.pose[:, sel][:, :, :3, 3]) + a_
                good = np.all(np.isfinite(phi), axis=(1, 2, 3, 4)) & np.all(np.isfinite(origin), axis=(1, 2, 3))
                good &= np.all(np.isfinite(nb), axis=(1, 2)) & np.all(np.isfinite(point), axis=(1, 2))
                if not good.all():
                    summary.skip("non_finite_output", int(np.count_nonzero(~good)))
                    t, logt, speed, acc, jerk, point = t[good], logt[good], speed[good], acc[good], jerk[good], point[good]
                    exceeded, margin, phi, a_, origin = exceeded[good], margin[good], phi[good], a_[good], origin[good]
                    m = len(t)
                    if not m:
                        return None
            with timer("write"):
                if writer is not None:
                    write_messages(t, logt, payloads_of(t, phi, a_, origin, speed, acc, jerk, point, exceeded,
                                                        margin))
            return t, speed, acc, jerk, exceeded

        inflight = []

        def stage(*batch):
            """process() of a batch on the stage thread (in order, one batch in flight) while the caller
            reads and estimates the next; stage(None) waits for the last."""
            if inflight:
                inflight.pop().result()
            if batch[0] is None:
                return
            if stage_pool is None or (writer is not None and opts.storage == "sqlite3"):  # sqlite: one thread
                process(*batch)
            else:
                inflight.append(stage_pool.submit(process, *batch))

        with timer("read"):
            chunks = read_joint_samples(reader, conns, model.joint_names, order=order, chunk=opts.chunk, path=bag)
        while True:
            with timer("read"):
                ch = next(chunks, None)
            if ch is None:
                break
            with timer("read"):
                m = len(ch.stamps)
                summary.messages += m
                for name, k in ch.unknown_names.items():
                    summary.unknown_joints[name] = summary.unknown_joints.get(name, 0) + k
                for code, reason in STATUS_REASON.items():
                    summary.skip(reason, int(np.count_nonzero(ch.status == code)))
                finite = np.all(np.isfinite(ch.q), axis=1)
                if jet:
                    finite &= np.all(np.isfinite(ch.derivs), axis=(1, 2))
                else:  # a velocity is either absent or must be finite, as in the node
                    finite &= ~ch.has_velocity | np.all(np.isfinite(ch.velocity), axis=1)
                bad = ch.ok & ~finite
                summary.skip("non_finite", int(np.count_nonzero(bad)))
                keep = ch.ok & finite
                # strictly increasing stamps, relative to the last accepted one
                idx = np.flatnonzero(keep)
                st = ch.stamps[idx]
                run = np.maximum.accumulate(st) if len(st) else st
                prev = np.r_[state["last"] if state["last"] is not None else np.iinfo(np.int64).min, run[:-1]]
                mono = (st >= prev) if jet else (st > prev)  # the node: JointJet may repeat a stamp
                summary.skip("stamp_backwards", int(np.count_nonzero(~mono)))
                idx = idx[mono]
                if len(idx):
                    state["last"] = int(ch.stamps[idx[-1]])
                t, logt, q = ch.stamps[idx], ch.log_times[idx], ch.q[idx]
                vel = ch.velocity[idx] if ch.velocity is not None else None
                has_v = ch.has_velocity[idx] if ch.has_velocity is not None else None
            if jet:
                stage(t, logt, q, ch.derivs[idx])
            elif causal is not None:
                with timer("estimate"):
                    keep_rows, rows = [], []
                    for k in range(len(t)):
                        v = vel[k] if has_v[k] else None
                        d = causal.update(int(t[k]), q[k], v)
                        if d is None:
                            continue
                        keep_rows.append(k)
                        rows.append(d)
                    summary.skip("estimator_warmup", len(t) - len(keep_rows))
                    kr = np.asarray(keep_rows, dtype=np.intp)
                    d = np.asarray(rows).reshape(len(kr), order, model.dof)
                stage(t[kr], logt[kr], q[kr], d)
            else:
                with timer("estimate"):
                    v = vel if opts.use_velocity else np.full_like(q, np.nan)  # NaN rows: no velocity
                    ready = centred.push(t, q, v, {"logt": logt})
                for tt, d, valid, qq, ex in ready:
                    summary.skip("segment_too_short", int(np.count_nonzero(~valid)))
                    stage(tt[valid], ex["logt"][valid], qq[valid], d[valid])
            state["done"] += m
            progress.update(state["done"])
        if centred is not None:
            with timer("estimate"):
                ready = centred.push(np.zeros(0, np.int64), np.zeros((0, model.dof)), np.zeros((0, model.dof)),
                                     {"logt": np.zeros(0, np.int64)}, final=True)
            for tt, d, valid, qq, ex in ready:
                summary.skip("segment_too_short", int(np.count_nonzero(~valid)))
                stage(tt[valid], ex["logt"][valid], qq[valid], d[valid])
        stage(None)
        progress.close(state["done"])
        for s in summary.links.values():
            if s.open is not None:
                s.violations.append(tuple(s.open))
                s.open = None
    finally:
        if stage_pool is not None:
            stage_pool.shutdown(wait=True)  # after an error: the batch in flight ends before the files close
        with timer("write"):
            if bulk is not None:
                bulk.finish()
            if writer is not None:
                writer.close()
            if csv_file is not None:
                csv_file.close()
        reader.close()
        if pool is not None:
            pool.shutdown(wait=True)
    if opts.plot:
        with timer("plot"):
            _write_plot(opts.plot, plot, summary, links, limits)
        summary.outputs["plot"] = opts.plot
    return summary


def _track_ranges(s: LinkStats, t, ex, jerk) -> None:
    """Merge consecutive exceeded samples of one link into [start, end, samples, peak] ranges (across chunks)."""
    n = len(t)
    s.exceeded_samples += int(np.count_nonzero(ex))
    i = 0
    if s.open is not None:
        k = int(np.argmin(ex)) if not ex.all() else n  # first non-exceeded sample
        if k:
            s.open[1], s.open[2] = int(t[k - 1]), s.open[2] + k
            s.open[3] = max(s.open[3], float(jerk[:k].max()))
        if k < n:
            s.violations.append(tuple(s.open))
            s.open = None
        i = k
    d = np.diff(np.r_[0, ex[i:].astype(np.int8), 0])
    starts, ends = np.flatnonzero(d == 1) + i, np.flatnonzero(d == -1) + i  # ends exclusive
    for a, b in zip(starts.tolist(), ends.tolist()):
        rng = [int(t[a]), int(t[b - 1]), b - a, float(jerk[a:b].max())]
        if b < n:
            s.violations.append(tuple(rng))
        else:
            s.open = rng


def _write_csv(f, t, links, speed, acc, jerk, limits, exceeded) -> None:
    sec = t // 1_000_000_000
    nsec = t % 1_000_000_000
    stamps = [f"{a}.{b:09d}" for a, b in zip(sec.tolist(), nsec.tolist())]
    lim = ["" if not math.isfinite(x) else repr(float(x)) for x in limits.tolist()]
    rows = []
    sp, ac, je, exc = speed.tolist(), acc.tolist(), jerk.tolist(), exceeded.tolist()
    for k, st in enumerate(stamps):
        s_k, a_k, j_k, e_k = sp[k], ac[k], je[k], exc[k]
        for i, name in enumerate(links):
            rows.append(f"{st},{name},{s_k[i]!r},{a_k[i]!r},{j_k[i]!r},{lim[i]},{int(e_k[i])}\n")
    f.writelines(rows)
