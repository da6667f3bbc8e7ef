"""Decoding JointState / JointJet CDR into arrays in the model's joint order, vectorised.

The layout of a message is :func:`hyperkin_ros.wire.joint_layout`'s (the node's
reader).  All messages of one byte layout (same joint names, array lengths,
frame id — the normal case in a bag) are decoded together: with compiled code one pass per
layout over the rows where they lie (:mod:`._decode_kernel`, also strided views into an MCAP
chunk), else numpy views into one stacked buffer; :func:`decode_batches` decodes each batch
straight into its rows of the chunk.  Messages with an unusual layout are parsed one by one.
The checks are
the node's InputHandler's: duplicate / missing joints, array lengths, JointJet
derivatives filled in order and at least ``order`` of them, nanosec < 1e9.
"""

from __future__ import annotations

import dataclasses
import struct
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from .. import wire
from .._jit import AVAILABLE
from ._decode_kernel import gather_rows, words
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
        self._recent: dict[int, list] = {}  # message size -> recently used layouts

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

    def _layout_plan(self, names, arrays):
        """What a layout decodes to, as :meth:`_fill` decides it: (status, count its unknown
        names, gather (R, dof) int64 byte offsets in the message (row 0 q, then the
        derivatives / velocity) or None, has velocity)."""
        idx, unk = self.plan(names)
        n = len(names)
        if n == 0:
            return S_EMPTY, False, None, False
        if isinstance(idx, int):
            return idx, False, None, False
        if arrays[0][1] != n:
            return S_LENGTH, False, None, False
        rows = [arrays[0][0] + 8 * idx]
        if not self.jet:
            cnt = arrays[1][1]
            if cnt not in (0, n):
                return S_LENGTH, False, None, False
            if cnt == n:
                rows.append(arrays[1][0] + 8 * idx)
            return S_OK, True, np.array(rows, dtype=np.int64), cnt == n
        given = self._jet_given(arrays, n)
        if given is None:
            return S_LENGTH, False, None, False
        if given < self.order:
            return S_MISSING_DERIVS, True, None, False
        for j in range(1, min(3, self.order) + 1):
            rows.append(arrays[j][0] + 8 * idx)
        for e in range(max(self.order - 3, 0)):
            rows.append(arrays[4][0] + 8 * (e * n + idx))
        return S_OK, True, np.array(rows, dtype=np.int64), False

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
        if AVAILABLE:
            return self._decode_size_compiled(rows, buf, out)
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

    def _prepared(self, row: np.ndarray, size: int):
        """The compiled pass's arguments for the layout of the message ``row`` (None: not a
        message of the type): (status, count unknown names, gather (R, dof) float64 indices
        from ``doff``, has velocity, the layout bytes as :func:`._decode_kernel.gather_rows`
        compares them (words, their masks and template values, tail bytes and theirs),
        ``doff``, ``nd``, Layout); the last few layouts are reused while their bytes match."""
        for prep in self._recent.get(size, ()):
            lay = prep[-1]
            if not np.any((row ^ lay.template) & lay.static_mask):
                return prep
        try:
            lay = make_layout(row.tobytes(), self.msgtype)
        except _BAD_CDR:
            return None
        code, count_unknown, gather, has_vel = self._layout_plan(lay.names, lay.arrays)
        doff = int(gather.min()) if gather is not None else 0
        nd = int(gather.max() - doff) // 8 + 1 if gather is not None else 0
        gather = np.zeros((0, self.dof), np.int64) if gather is None else (gather - doff) // 8
        static = lay.static_mask.astype(bool)
        size = len(static)
        nw = size // 8
        wm = np.zeros(8 * nw, np.uint8)
        wm[static[: 8 * nw]] = 0xFF
        wm = wm.view("<u8")
        widx = np.flatnonzero(wm).astype(np.int64)
        tail = np.flatnonzero(static[8 * nw :]).astype(np.int64) + 8 * nw
        prep = (
            code,
            count_unknown,
            np.ascontiguousarray(gather, dtype=np.int64),
            has_vel,
            (
                widx,
                np.ascontiguousarray(wm[widx]),
                np.ascontiguousarray(lay.template[: 8 * nw].copy().view("<u8")[widx]),
                tail,
                np.ascontiguousarray(lay.template[tail]),
            ),
            doff,
            nd,
            lay,
        )
        if len(self._recent) > 16:
            self._recent.clear()
        recent = self._recent.setdefault(size, [])
        recent.insert(0, prep)
        del recent[4:]
        return prep

    def _decode_size_compiled(self, rows, buf, out: _Target) -> None:
        """:meth:`_decode_size` with the layout match and the gather in one compiled pass per
        layout (:func:`._decode_kernel.gather_rows`; ``buf`` may be a strided view)."""
        k, size = buf.shape
        stride = buf.strides[0] if k > 1 else size
        if buf.strides[1] != 1 or stride < size:
            buf = np.ascontiguousarray(buf)
            stride = size
        # the k rows as one 1-D run of bytes from the first (a view)
        # rows 0 .. k - 2 as one 1-D run of bytes (a view; the 8-byte words of a message may
        # reach 7 bytes past it), the last one copied with room after it
        flat = np.lib.stride_tricks.as_strided(buf, ((k - 1) * stride + size,), (1,))
        wflat, fflat = words(flat)
        last = np.zeros(size + 16, np.uint8)
        last[:size] = buf[k - 1]
        wlast, flast = words(last)
        pending = np.ones(k, np.uint8)
        hit = np.empty(k, np.uint8)
        rows = np.ascontiguousarray(rows, dtype=np.int64)
        left = k
        for _ in range(4):
            if not left:
                return
            first = int(np.argmax(pending))
            prep = self._prepared(buf[first], size)
            if prep is None:
                out.status[rows[first]] = S_MALFORMED
                pending[first] = 0
                left -= 1
                continue
            code, count_unknown, gather, has_vel, wargs, doff, nd, lay = prep
            nm = 0
            d = out.derivs if self.jet else out.velocity[:, None, :]
            for u8, w64, f64, a, b in (
                (flat, wflat, fflat, 0, k - 1),
                (last, wlast, flast, k - 1, k),
            ):
                nm += gather_rows(
                    u8,
                    w64,
                    f64,
                    stride,
                    b - a,
                    *wargs,
                    doff,
                    gather,
                    rows[a:b],
                    out.sec,
                    out.nsec,
                    out.q,
                    d,
                    pending[a:b],
                    hit[a:b],
                )
            left -= nm
            if code != S_OK or has_vel:
                sel = rows if nm == k else rows[hit.view(bool)]
                if code != S_OK:
                    out.status[sel] = code
                if has_vel:
                    out.has_velocity[sel] = True
            if count_unknown:
                for name in self.plan(lay.names)[1]:
                    out.unknown[name] = out.unknown.get(name, 0) + nm
        for j in np.flatnonzero(pending):
            self._decode_one(int(rows[j]), buf[j].tobytes(), out)

    def target(self, m: int) -> _Target:
        """Empty arrays for m messages (q NaN, status S_OK)."""
        dof = self.dof
        return _Target(
            np.full((m, dof), np.nan),
            None if self.jet else np.full((m, dof), np.nan),
            np.zeros((m, self.order, dof)) if self.jet else None,
            np.zeros(m, dtype=bool),
            np.zeros(m, dtype=np.int8),
            np.zeros(m, dtype=np.int64),
            np.zeros(m, dtype=np.int64),
            {},
        )

    def decode_into(self, out: _Target, row0: int, raws, stacked=None) -> None:
        """Messages ``raws`` or ``stacked`` (k, size) uint8 (any row stride) into rows
        [row0, row0 + k) of ``out``."""
        if stacked is not None:
            if len(stacked):
                self._decode_size(np.arange(row0, row0 + len(stacked)), stacked, out)
            return
        m = len(raws)
        lens = np.fromiter(map(len, raws), dtype=np.int64, count=m)
        for size in np.unique(lens):
            rows = np.flatnonzero(lens == size)
            buf = np.frombuffer(b"".join([raws[i] for i in rows]), np.uint8).reshape(
                len(rows), int(size)
            )
            self._decode_size(rows + row0, buf, out)

    def chunk(self, out: _Target, log_times, m: int | None = None) -> JointChunk:
        """The JointChunk of the first ``m`` (default all) rows of ``out``."""
        if m is not None and m != len(out.status):
            out = dataclasses.replace(
                out,
                **{
                    f: getattr(out, f)[:m]
                    for f in ("q", "velocity", "derivs", "has_velocity", "status", "sec", "nsec")
                    if getattr(out, f) is not None
                },
            )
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

    def decode(self, log_times, raws, stacked=None) -> JointChunk:
        """Decode messages given as ``raws`` (bytes each) or ``stacked`` (M, size) uint8 (all one
        size)."""
        m = len(raws) if stacked is None else len(stacked)
        out = self.target(m)
        self.decode_into(out, 0, raws, stacked)
        return self.chunk(out, log_times)


def decode_batches(dec: Decoder, batches, size: int) -> Iterator[JointChunk]:
    """Regroup message batches (log times, stacked or None, raws or None) into decoded chunks of
    ``size``: each batch is decoded straight into its rows of the chunk (no stacked copy)."""
    out, have, times = None, 0, []
    for lt, st, rw in batches:
        n, p = len(lt), 0
        while p < n:
            if out is None:
                out, have, times = dec.target(size), 0, []
            k = min(n - p, size - have)
            if st is not None:
                dec.decode_into(out, have, None, st[p : p + k])
            else:
                dec.decode_into(out, have, rw[p : p + k])
            times.append(lt[p : p + k])
            have, p = have + k, p + k
            if have == size:
                yield dec.chunk(out, np.concatenate(times))
                out = None
    if out is not None and have:
        yield dec.chunk(out, np.concatenate(times), have)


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
