"""Whole-chunk MCAP reading with numpy: the joint topic of a rosbag2 MCAP bag as stacked message
rows.

Why it exists: ``rosbags``' Reader yields one message at a time through Python
(a few µs each); this reader decompresses a chunk, takes the message offsets
from the chunk's message index and slices all messages of one byte size into
one (k, size) uint8 array.  ``benchmarks/bench_bag_io.py`` measures both side
by side (it must stay >= 2x faster end to end, else it goes).

Only public interfaces: the bag's ``metadata.yaml`` (rosbag2 file format), the
``mcap`` package's summary reader (schemas, channels, chunk indexes) and the
MCAP file format itself.  It reproduces the Reader's order (chunks by start
time, inside a chunk by log time, ties in file order) and so takes only bags
where that order is the concatenation of the chunks: chunks that do not
overlap in time, no per-message compression.  :func:`chunk_batches` returns
None for other bags (the caller then uses the Reader); a chunk whose message
index cannot be used is read record by record.  A chunk whose CRC, size or
compression is broken is skipped and noted in the caller's damage list.
:class:`~hyperkin_ros.bag.mcap_files.McapBag` reads bare and truncated files
through :func:`file_plan` / :func:`read_plan` too (chunks in file order).
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from .mcap_files import checked_records
from .reading import Damage, bag_error

_MSG_HDR = 31  # Message record: opcode, length, channel id, sequence, log time, publish time


class _Corrupt(Exception):
    """A chunk whose CRC, size or compression is broken."""


class _Unsupported(Exception):
    """This bag or chunk is not one the chunk reader can reproduce the Reader's order for."""


def _storage_files(bag_dir: Path):
    import yaml

    try:
        info = yaml.safe_load((bag_dir / "metadata.yaml").read_text())[
            "rosbag2_bagfile_information"
        ]
        if info.get("storage_identifier") != "mcap":
            raise _Unsupported("not MCAP storage")
        return [bag_dir / p for p in info["relative_file_paths"]]
    except (OSError, KeyError, TypeError, yaml.YAMLError):
        raise _Unsupported("metadata.yaml not understood") from None


def file_plan(path: Path, summary, ids):
    """(file, channel ids, chunk indexes in file order) of one MCAP file with its summary, or
    None when it has no chunk indexes."""
    if not summary.chunk_indexes or not all(
        c.message_index_offsets for c in summary.chunk_indexes
    ):
        return None  # unchunked, or chunks without message indexes: read record by record
    chunks = [c for c in summary.chunk_indexes if any(i in c.message_index_offsets for i in ids)]
    chunks.sort(key=lambda c: c.chunk_start_offset)
    return path, ids, chunks


def _plan(bag_dir: Path, compression_mode, conns):
    """[(file, channel ids, chunk indexes in the order the Reader yields them)]."""
    from mcap.reader import make_reader

    if compression_mode not in (None, "", "none"):
        raise _Unsupported("compressed bag")
    wanted = {(c.topic, c.msgtype) for c in conns}
    plan, chunks_all = [], []
    for path in _storage_files(bag_dir):
        try:
            with open(path, "rb") as f:
                summary = make_reader(f).get_summary()
        except Exception:  # no or broken summary: the Reader decides
            raise _Unsupported("no MCAP summary") from None
        if summary is None:
            raise _Unsupported("no MCAP summary")
        ids = sorted(
            cid
            for cid, ch in summary.channels.items()
            if ch.message_encoding == "cdr"
            and ch.schema_id in summary.schemas
            and (ch.topic, summary.schemas[ch.schema_id].name) in wanted
        )
        if not ids:
            continue
        one = file_plan(path, summary, ids)
        if one is None:
            raise _Unsupported("unchunked MCAP")
        chunks = sorted(one[2], key=lambda c: (c.message_start_time, c.chunk_start_offset))
        plan.append((path, ids, chunks))
        chunks_all += [
            (c.message_start_time, c.message_end_time, len(plan), c.chunk_start_offset)
            for c in chunks
        ]
    chunks_all.sort()
    for a, b in zip(chunks_all, chunks_all[1:]):
        if not (a[1] < b[0] or (a[1] == b[0] and a[2] == b[2] and a[3] < b[3])):
            raise _Unsupported("chunks overlap in time")
    return plan


def chunk_batches(bag_dir: Path, compression_mode, conns, path, damage=None):
    """Per MCAP chunk ``(log times (k,), stacked (k, size) uint8 or None, raws or None)``, or None
    if unsupported.  ``damage``: a list that corrupt chunks are reported in and skipped (None:
    they raise)."""
    try:
        plan = _plan(bag_dir, compression_mode, conns)
    except _Unsupported:
        return None
    return read_plan(plan, path, damage)


def read_plan(plan, path, damage=None):
    """The batches of a plan, chunk after chunk (see :func:`chunk_batches`)."""
    for file, ids, chunks in plan:
        try:
            with open(file, "rb") as bio:
                for chunk in chunks:
                    try:
                        data = _chunk_data(bio, chunk)
                    except _Corrupt as exc:
                        if damage is None:
                            raise ValueError(str(exc)) from None
                        damage.append(
                            Damage(
                                str(file),
                                chunk.chunk_start_offset,
                                chunk.chunk_length,
                                "corrupt chunk",
                            )
                        )
                        continue
                    try:
                        yield _indexed_messages(bio, data, ids, chunk)
                    except _Unsupported:  # this chunk record by record, as the Reader reads it
                        yield _scanned_messages(data, ids, chunk)
        except (
            OSError,
            ValueError,
            struct.error,
            zlib.error,
            RuntimeError,
        ) as exc:  # truncated / corrupt
            raise bag_error(path, exc) from None


def _read_at(bio, off: int, n: int) -> bytes:
    bio.seek(off)
    b = bio.read(n)
    if len(b) != n:
        raise ValueError("unexpected end of file")
    return b


def _chunk_data(bio, chunk) -> bytes:
    """The decompressed records of a chunk, size and CRC checked (_Corrupt if not)."""
    head_len = 9 + 40 + len(chunk.compression)
    try:
        head = _read_at(bio, chunk.chunk_start_offset, head_len)
        if head[0] != 0x06:
            raise ValueError("chunk index points at no chunk")
        crc = struct.unpack_from("<I", head, 9 + 24)[0]
        data = _read_at(bio, chunk.chunk_start_offset + head_len, chunk.compressed_size)
        return checked_records(data, chunk.compression, chunk.uncompressed_size, crc)
    except ValueError as exc:  # also a chunk reaching past the end of the file
        raise _Corrupt(str(exc)) from None


def _index_entries(bio, ids, chunk):
    """(offsets in the chunk, log times) of the message index records of the channels ``ids``."""
    offs, lts = [], []
    for cid in ids:
        io = chunk.message_index_offsets.get(cid)
        if io is None:
            continue
        op, ln, ch, alen = struct.unpack("<BQHI", _read_at(bio, io, 15))
        if op != 0x07 or ch != cid or alen % 16 or ln != 6 + alen:
            raise _Unsupported("unexpected message index record")
        pairs = np.frombuffer(_read_at(bio, io + 15, alen), "<u8").reshape(-1, 2)
        lts.append(pairs[:, 0].astype(np.int64))
        offs.append(pairs[:, 1].astype(np.int64))
    if not offs:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    off, lt = np.concatenate(offs), np.concatenate(lts)
    o = np.argsort(off, kind="stable")  # file order (the Reader sorts a chunk by log time, stable)
    return off[o], lt[o]


def _record_lengths(recs, off, lt, ids):
    """Record lengths of the Message records at ``off``, checked against the index (opcode,
    channel, time)."""
    n = len(recs)
    if len(off) and (off.min() < 0 or off.max() + _MSG_HDR > n):
        raise _Unsupported("message index offsets outside the chunk")
    step = int(off[1] - off[0]) if len(off) > 1 else 0
    if (
        len(off) > 1 and step > 0 and np.all(np.diff(off) == step)
    ):  # evenly spaced records: a strided view
        hdr = np.lib.stride_tricks.as_strided(recs[int(off[0]) :], (len(off), _MSG_HDR), (step, 1))
    else:
        hdr = recs[off[:, None] + np.arange(_MSG_HDR)]
    reclen = hdr[:, 1:9].copy().view("<u8")[:, 0].astype(np.int64)
    chan = hdr[:, 9:11].copy().view("<u2")[:, 0]
    rlt = hdr[:, 15:23].copy().view("<u8")[:, 0].astype(np.int64)
    chan_ok = np.all(chan == ids[0]) if len(ids) == 1 else np.all(np.isin(chan, ids))
    if (
        np.any(hdr[:, 0] != 0x05)
        or not chan_ok
        or np.any(rlt != lt)
        or np.any(reclen < 22)
        or np.any(off + 9 + reclen > n)
    ):
        raise _Unsupported("message index disagrees with the chunk records")
    if len(off) > 1 and np.any(np.diff(off) < 9 + reclen[:-1]):
        raise _Unsupported("overlapping message records")
    return reclen


def _indexed_messages(bio, data: bytes, ids, chunk):
    """(log times, stacked or None, raws or None) of one chunk through its message index, the
    Reader's order."""
    recs = np.frombuffer(data, np.uint8)
    off, lt = _index_entries(bio, ids, chunk)
    reclen = _record_lengths(recs, off, lt, ids)
    # the Reader's start/stop filter
    keep = (lt >= chunk.message_start_time) & (lt <= chunk.message_end_time)
    if not keep.all():
        off, lt, reclen = off[keep], lt[keep], reclen[keep]
    o = np.argsort(lt, kind="stable")
    off, lt, reclen = off[o], lt[o], reclen[o]
    size = reclen - 22
    k = len(off)
    if not k or not np.all(size == size[0]):
        return (
            lt,
            None,
            [
                data[int(a) + _MSG_HDR : int(a) + 9 + int(b)]
                for a, b in zip(off.tolist(), reclen.tolist())
            ],
        )
    sz = int(size[0])
    start = off + _MSG_HDR
    if k > 1 and np.all(np.diff(start) == start[1] - start[0]) and start[1] > start[0]:
        view = np.lib.stride_tricks.as_strided(
            recs[int(start[0]) :], (k, sz), (int(start[1] - start[0]), 1)
        )
        return lt, view, None  # a view into the chunk (read-only; keeps it alive)
    stacked = np.empty((k, sz), np.uint8)
    for s in range(0, k, 2048):
        e = min(k, s + 2048)
        stacked[s:e] = recs[start[s:e, None] + np.arange(sz)]
    return lt, stacked, None


def _scanned_messages(data: bytes, ids, chunk):
    """One chunk read record by record: (log times, None, raws), the Reader's order."""
    msgs = []
    p, n = 0, len(data)
    while p < n:
        if p + 9 > n:
            raise ValueError("truncated record in chunk")
        op = data[p]
        ln = struct.unpack_from("<Q", data, p + 1)[0]
        if p + 9 + ln > n:
            raise ValueError("truncated record in chunk")
        if op == 0x05:
            cid, _, lt, _ = struct.unpack_from("<HIQQ", data, p + 9)
            if chunk.message_start_time <= lt <= chunk.message_end_time and cid in ids:
                msgs.append((lt, data[p + _MSG_HDR : p + 9 + ln]))
        p += 9 + ln
    msgs.sort(key=lambda x: x[0])
    return np.array([m[0] for m in msgs], dtype=np.int64), None, [m[1] for m in msgs]
