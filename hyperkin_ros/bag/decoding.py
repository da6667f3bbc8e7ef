"""Decoding JointState / JointJet CDR into arrays in the model's joint order, vectorised.

The layout of a message is :func:`hyperkin_ros.wire.joint_layout`'s (the node's
reader).  All messages of one byte layout (same joint names, array lengths,
frame id — the normal case in a bag) are decoded with numpy views into one
stacked buffer; messages with an unusual layout are parsed one by one.  The checks are
the node's InputHandler's: duplicate / missing joints, array lengths, JointJet
derivatives filled in order and at least ``order`` of them, nanosec < 1e9.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from .. import wire
from .msgtypes import JOINT_JET, JOINT_STATE

# sample status codes; the names are the node's rejection reasons (hyperkin_ros.node.REASONS)
S_OK, S_MISSING, S_DUPLICATE, S_LENGTH, S_MISSING_DERIVS, S_MALFORMED, S_EMPTY, S_BAD_STAMP = (
    range(8)
)
STATUS_REASON = {
    S_MISSING: "missing_joint",
    S_DUPLICATE: "duplicate_joint",
    S_LENGTH: "length_mismatch",
    S_MISSING_DERIVS: "missing_derivatives",
    S_MALFORMED: "malformed",
    S_EMPTY: "empty",
    S_BAD_STAMP: "bad_stamp",
}
_BAD_CDR = (ValueError, struct.error, UnicodeError)
_KIND = {JOINT_STATE: "JointState", JOINT_JET: "JointJet"}


def parse_layout(raw: bytes, msgtype: str):
    """(sec, nsec, names, [(byte offset, count)] per float64 array) of a JointState (position,
    velocity, effort) or JointJet (position, velocity, acceleration, jerk, higher), by
    :func:`hyperkin_ros.wire.joint_layout`."""
    kind = _KIND[msgtype]
    lay = wire.joint_layout(raw, kind)
    sec, nsec = lay.stamp(raw)
    arrays = [
        (lay.doff + 8 * lay.arrays[name][0], lay.arrays[name][1])
        for name in wire.JOINT_ARRAYS[kind]
    ]
    return sec, nsec, lay.names, arrays, lay


@dataclass
class Layout:
    """The byte layout of one message: names, arrays [(offset, count)], bytes every message of it
    shares."""

    names: tuple[str, ...]
    arrays: list
    static_mask: np.ndarray  # uint8 (size,): 0xFF where a byte must equal the template's
    template: np.ndarray  # the template message's bytes


def make_layout(raw: bytes, msgtype: str) -> Layout:
    """The layout of the message ``raw``: the bytes that define it are the CDR header and wire's
    layout bytes (frame id, names, array lengths); stamps, doubles, padding and a JointJet's seq
    vary."""
    _, _, names, arrays, lay = parse_layout(raw, msgtype)
    mask = np.zeros(len(raw), np.uint8)
    mask[:4] = 0xFF
    mask[lay.idx] = 0xFF
    return Layout(names, arrays, mask, np.frombuffer(raw, np.uint8))


@dataclass
class JointChunk:
    """Decoded joint samples of one batch, columns in the model's joint order.

    ``stamps`` header stamps (M,) ns; ``log_times`` bag times (M,) ns; ``q``
    (M, dof) rad or m; ``velocity`` (M, dof) JointState only (NaN rows where the
    message had none, ``has_velocity`` (M,)); ``derivs`` (M, n, dof) JointJet
    only; ``status`` (M,) int8 S_OK or a rejection code (STATUS_REASON);
    ``unknown_names``: joint name not in the model -> messages that carried it.
    """

    stamps: np.ndarray
    log_times: np.ndarray
    q: np.ndarray
    velocity: np.ndarray | None
    derivs: np.ndarray | None
    has_velocity: np.ndarray | None
    status: np.ndarray
    unknown_names: dict

    @property
    def ok(self) -> np.ndarray:
        return self.status == S_OK


@dataclass
class _Target:
    """The arrays one batch decodes into."""

    q: np.ndarray
    velocity: np.ndarray | None
    derivs: np.ndarray | None
    has_velocity: np.ndarray
    status: np.ndarray
    sec: np.ndarray
    nsec: np.ndarray
    unknown: dict


class Decoder:
    """Vectorised JointState / JointJet decoding into the model's joint order."""

    def __init__(self, msgtype: str, joint_names, order: int):
        self.jet = msgtype == JOINT_JET
        self.msgtype = msgtype
        self.joints = tuple(joint_names)
        self.dof = len(self.joints)
        self.order = order
        self._plans: dict[tuple, tuple] = {}

    def plan(self, names):
        """(message column of every model joint, unknown names) or (status, ()) as the node
        matches."""
        p = self._plans.get(names)
        if p is None:
            pos = {n: i for i, n in enumerate(names)}
            if len(pos) != len(names):
                p = (S_DUPLICATE, ())
            elif any(j not in pos for j in self.joints):
                p = (S_MISSING, ())
            else:
                known = set(self.joints)
                p = (
                    np.array([pos[j] for j in self.joints], dtype=np.intp),
                    tuple(n for n in names if n not in known),
                )
            if len(self._plans) > 256:
                self._plans.clear()
            self._plans[names] = p
        return p

    def _jet_given(self, arrays, n: int):
        """Derivative orders a JointJet carries, or None when its array lengths are
        inconsistent."""
        given = 0
        for j in range(1, 4):
            cnt = arrays[j][1]
            if cnt == 0:
                break
            if cnt != n:
                return None
            given += 1
        cnt = arrays[4][1]
        if any(arrays[j][1] for j in range(given + 1, 4)) or (cnt and given < 3) or cnt % n:
            return None
        return given + cnt // n

    def _fill(self, rows, names, arrays, get, out: _Target) -> None:
        """Fill rows of ``out`` from arrays [(offset, count)] read through get(offset, count)
        -> (k, count)."""
        idx, unk = self.plan(names)
        n = len(names)
        if n == 0:
            out.status[rows] = S_EMPTY
            return
        if isinstance(idx, int):  # a status: duplicate / missing joints
            out.status[rows] = idx
            return
        if arrays[0][1] != n:
            out.status[rows] = S_LENGTH
            return
        if not self.jet:
            off, cnt = arrays[1]
            if cnt not in (0, n):
                out.status[rows] = S_LENGTH
                return
            for name in unk:
                out.unknown[name] = out.unknown.get(name, 0) + len(rows)
            out.q[rows] = get(*arrays[0])[:, idx]
            if cnt == n:
                out.velocity[rows] = get(off, cnt)[:, idx]
                out.has_velocity[rows] = True
            return
        given = self._jet_given(arrays, n)
        if given is None:
            out.status[rows] = S_LENGTH
            return
        for name in unk:
            out.unknown[name] = out.unknown.get(name, 0) + len(rows)
        if given < self.order:
            out.status[rows] = S_MISSING_DERIVS
            return
        out.q[rows] = get(*arrays[0])[:, idx]
        for j in range(1, min(3, self.order) + 1):
            out.derivs[rows, j - 1] = get(*arrays[j])[:, idx]
        extra = max(self.order - 3, 0)
        if extra:
            h = get(arrays[4][0], extra * n)
            out.derivs[rows, 3 : 3 + extra] = h.reshape(h.shape[0], extra, n)[:, :, idx]

    def _decode_block(self, rows, block, lay: Layout, out: _Target) -> None:
        """Messages ``block`` (k, size) of the layout ``lay`` into rows ``rows``."""
        out.sec[rows] = block[:, 4:8].copy().view("<i4")[:, 0]
        out.nsec[rows] = block[:, 8:12].copy().view("<u4")[:, 0]
        self._fill(
            rows,
            lay.names,
            lay.arrays,
            lambda off, cnt: block[:, off : off + 8 * cnt].copy().view("<f8"),
            out,
        )

    def _decode_one(self, i: int, raw: bytes, out: _Target) -> None:
        try:
            s, ns, names, arrays, _ = parse_layout(raw, self.msgtype)
        except _BAD_CDR:
            out.status[i] = S_MALFORMED
            return
        out.sec[i], out.nsec[i] = s, ns
        self._fill(
            np.array([i]),
            names,
            arrays,
            lambda off, cnt: np.frombuffer(raw, "<f8", count=cnt, offset=off)[None],
            out,
        )

    def _decode_size(self, rows, buf, out: _Target) -> None:
        """Messages of one byte size: a few layouts in bulk, the rest one by one."""
        pending = np.ones(len(rows), dtype=bool)
        for _ in range(4):
            if not pending.any():
                break
            first = int(np.flatnonzero(pending)[0])
            try:
                lay = make_layout(buf[first].tobytes(), self.msgtype)
            except _BAD_CDR:
                out.status[rows[first]] = S_MALFORMED
                pending[first] = False
                continue
            sub = np.flatnonzero(pending)
            cand = buf if len(sub) == len(buf) else buf[sub]
            # static bytes equal the template's: (x ^ template) & mask == 0
            # (elementwise, no gather)
            match = ~np.any(
                np.bitwise_and(np.bitwise_xor(cand, lay.template), lay.static_mask), axis=1
            )
            if not match.all():
                sub, cand = sub[match], cand[match]
            pending[sub] = False
            self._decode_block(rows[sub], cand, lay, out)
        for k in np.flatnonzero(pending):
            self._decode_one(int(rows[k]), buf[k].tobytes(), out)

    def decode(self, log_times, raws, stacked=None) -> JointChunk:
        """Decode messages given as ``raws`` (bytes each) or ``stacked`` (M, size) uint8 (all one
        size)."""
        m = len(raws) if stacked is None else len(stacked)
        dof = self.dof
        out = _Target(
            np.full((m, dof), np.nan),
            None if self.jet else np.full((m, dof), np.nan),
            np.zeros((m, self.order, dof)) if self.jet else None,
            np.zeros(m, dtype=bool),
            np.zeros(m, dtype=np.int8),
            np.zeros(m, dtype=np.int64),
            np.zeros(m, dtype=np.int64),
            {},
        )
        if stacked is not None:
            if m:
                self._decode_size(np.arange(m), stacked, out)
        else:
            lens = np.fromiter(map(len, raws), dtype=np.int64, count=m)
            for size in np.unique(lens):
                rows = np.flatnonzero(lens == size)
                buf = np.frombuffer(b"".join([raws[i] for i in rows]), np.uint8).reshape(
                    len(rows), int(size)
                )
                self._decode_size(rows, buf, out)
        out.status[(out.status == S_OK) & ((out.nsec < 0) | (out.nsec >= 1_000_000_000))] = (
            S_BAD_STAMP
        )
        return JointChunk(
            out.sec * 1_000_000_000 + out.nsec,
            np.asarray(log_times, dtype=np.int64),
            out.q,
            out.velocity,
            out.derivs,
            None if self.jet else out.has_velocity,
            out.status,
            out.unknown,
        )


def _take(pieces, k: int):
    """The first k messages of ``pieces`` [(log times, stacked, raws)], and the rest."""
    head, rest = [], []
    for lt, st, rw in pieces:
        n = len(lt)
        if k >= n:
            head.append((lt, st, rw))
            k -= n
        elif k > 0:
            head.append((lt[:k], None if st is None else st[:k], None if rw is None else rw[:k]))
            rest.append((lt[k:], None if st is None else st[k:], None if rw is None else rw[k:]))
            k = 0
        else:
            rest.append((lt, st, rw))
    return head, rest


def _decode_pieces(dec: Decoder, parts) -> JointChunk:
    lt = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0, np.int64)
    if parts and all(p[1] is not None for p in parts) and len({p[1].shape[1] for p in parts}) == 1:
        st = parts[0][1] if len(parts) == 1 else np.concatenate([p[1] for p in parts])
        return dec.decode(lt, None, stacked=st)
    raws = []
    for _, st, rw in parts:
        raws.extend([r.tobytes() for r in st] if st is not None else rw)
    return dec.decode(lt, raws)


def decode_batches(dec: Decoder, batches, size: int) -> Iterator[JointChunk]:
    """Regroup message batches (log times, stacked or None, raws or None) into decoded chunks of
    ``size``."""
    buf: list = []
    have = 0
    for piece in batches:
        if not len(piece[0]):
            continue
        buf.append(piece)
        have += len(piece[0])
        while have >= size:
            parts, buf = _take(buf, size)
            have -= size
            yield _decode_pieces(dec, parts)
    if have:
        yield _decode_pieces(dec, buf)


def read_joint_samples(
    reader,
    conns,
    joint_names,
    *,
    order: int = 3,
    chunk: int = 20000,
    path="bag",
    chunk_reader: bool = True,
) -> Iterator[JointChunk]:
    """Decoded chunks of ``chunk`` samples of the joint topic in bag order."""
    from .reading import message_batches

    dec = Decoder(conns[0].msgtype, joint_names, order)
    return decode_batches(
        dec, message_batches(reader, conns, path, size=chunk, chunk_reader=chunk_reader), chunk
    )
