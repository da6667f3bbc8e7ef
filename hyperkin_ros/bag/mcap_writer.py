"""A rosbag2 MCAP bag of fixed-size, pre-serialised messages, written with numpy (no per-message
Python).

Why it exists: ``rosbags``' Writer costs ~10 µs of Python per message and the
analysis writes two messages per sample; this writer lays whole chunks out
with numpy (one row per sample holding one Message record per topic), writes
their message indexes, and at the end the summary section (schemas, channels,
statistics, chunk indexes, metadata index), the footer and ``metadata.yaml``
as rosbag2 and ``rosbags`` write them — so ``ros2 bag``, ``rosbags`` and the
``mcap`` tools read the bag.  ``benchmarks/bench_bag_io.py`` measures it
against ``rosbags``' Writer and the ``mcap`` package's writer (it must stay
>= 2x faster end to end, else it goes).  Chunks are not compressed.

The file is appended with ``O_DIRECT`` (page-aligned blocks, on a writer
thread) where the file system allows it: on this class of VM buffered writes
cost ~2.7 s of kernel CPU per GB, direct ones ~0.1 s.  Everything is written
through this module's own file descriptors; nothing of another library is touched.
"""

from __future__ import annotations

import os
import struct
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MAGIC = b"\x89MCAP0\r\n"
_MSG_HDR = 31  # Message record: opcode, length, channel id, sequence, log time, publish time
# Chunk record: opcode, length, start, end, uncompressed size, crc, compression "", size
_CHUNK_HDR = 49
_BLOCK = 4096  # O_DIRECT alignment (file offset, length, memory)
CHUNK_BYTES = 4 << 20


def _string(s: str) -> bytes:
    b = s.encode()
    return struct.pack("<I", len(b)) + b


def _str_map(d: dict) -> bytes:
    body = b"".join(_string(k) + _string(v) for k, v in d.items())
    return struct.pack("<I", len(body)) + body


def _record(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def aligned_empty(n: int) -> np.ndarray:
    """An uninitialised uint8 buffer of n bytes at a page-aligned address."""
    a = np.empty(n + _BLOCK, np.uint8)
    o = (-a.ctypes.data) % _BLOCK
    return a[o : o + n]


class _Appender:
    """Appends bytes to a file: whole pages with O_DIRECT on a writer thread, the unaligned tail
    kept back."""

    def __init__(self, path: Path, buf_bytes: int):
        self.fd_plain = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self.fd_direct = None
        if hasattr(os, "O_DIRECT"):
            try:
                self.fd_direct = os.open(path, os.O_WRONLY | os.O_DIRECT)
            except OSError:
                self.fd_direct = None
        self.tail = np.zeros(0, np.uint8)  # bytes not written yet, from file offset `written`
        self.written = 0
        self.buf_bytes = buf_bytes
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="hyperkin-bag-write")
        self.pending = []  # [(future, buffer)]
        # recycled page-aligned buffers (fresh pages cost a fault and a zeroing each)
        self.free = []

    @property
    def position(self) -> int:
        """File offset of the next byte appended."""
        return self.written + len(self.tail)

    def buffer(self, n: int, r: int | None = None) -> tuple[np.ndarray, int]:
        """A buffer for n more bytes and the offset in it where they go: after ``r`` bytes, the
        length the tail will have when the buffer is committed (default: the tail now), which go in
        front of them."""
        r = len(self.tail) if r is None else r
        need = r + n
        for i in range(len(self.free) - 1, -1, -1):
            if len(self.free[i]) >= need:
                return self.free.pop(i), r
        return aligned_empty(max(need, self.buf_bytes)), r

    def commit(self, buf: np.ndarray, end: int) -> None:
        """Append buf[len(tail):end] (buf from :meth:`buffer`): whole pages now, the rest as the
        new tail."""
        r = len(self.tail)
        if end < r:
            raise ValueError("buffer committed out of order")
        buf[:r] = self.tail
        n_al = end - end % _BLOCK
        self.tail = buf[n_al:end].copy()
        if n_al:
            self._reap(False)
            while len(self.pending) >= 8:  # bounded queue: wait for the oldest write
                self._reap_one()
            self.pending.append((self.pool.submit(self._pwrite, buf, n_al, self.written), buf))
            self.written += n_al
        elif len(buf) >= self.buf_bytes:
            self.free.append(buf)

    def append(self, data: bytes) -> None:
        buf, r = self.buffer(len(data))
        buf[r : r + len(data)] = np.frombuffer(data, np.uint8)
        self.commit(buf, r + len(data))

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
            except (
                OSError
            ):  # e.g. EINVAL: the file system refuses direct I/O; buffered from now on
                self.fd_direct = None
        while done < n:
            done += os.pwrite(self.fd_plain, mv[done:], off + done)

    def _reap_one(self) -> None:
        fut, buf = self.pending.pop(0)
        fut.result()
        if len(buf) >= self.buf_bytes and len(self.free) < 64:
            self.free.append(buf)

    def _reap(self, block: bool) -> None:
        while self.pending and (block or self.pending[0][0].done()):
            self._reap_one()

    def close(self) -> None:
        """Wait for the writes, write the tail, close the file."""
        try:
            self._reap(True)
            tail = self.tail.tobytes()
            done = 0
            while done < len(tail):
                done += os.pwrite(self.fd_plain, tail[done:], self.written + done)
        finally:
            self.pool.shutdown(wait=True)
            for fd in (self.fd_plain, self.fd_direct):
                if fd is not None:
                    os.close(fd)


class McapBagWriter:
    """A new rosbag2 bag directory with one MCAP file; every topic's messages have one fixed byte
    size.

    ``topics``: [(topic, msgtype, message size, view width >= size)]; :meth:`write`
    takes the bag times of k samples and a ``fill(s, e, views)`` callback that
    writes the messages of samples [s, e) into ``views`` (one (e - s, width)
    uint8 view per topic, inside the chunk buffer; the bytes past ``size`` of
    a row belong to the next record and must not be written).  :meth:`close` writes the summary,
    the footer and metadata.yaml.  ``typestore``: message definitions.
    """

    def __init__(self, bag_dir, topics, typestore):
        self.dir = Path(bag_dir)
        self.dir.mkdir(parents=True, exist_ok=False)
        self.path = self.dir / f"{self.dir.name}_0.mcap"
        self.topics = list(topics)
        self.schemas, self.channels = [], []
        for i, (topic, msgtype, _, _) in enumerate(self.topics, start=1):
            msgdef, _ = typestore.generate_msgdef(msgtype, ros_version=2)
            enc = "ros2idl" if msgdef.startswith("=" * 80 + "\nIDL: ") else "ros2msg"
            self.schemas.append(
                _record(
                    0x03,
                    struct.pack("<H", i)
                    + _string(msgtype)
                    + _string(enc)
                    + struct.pack("<I", len(msgdef.encode()))
                    + msgdef.encode(),
                )
            )
            self.channels.append(
                _record(
                    0x04,
                    struct.pack("<HH", i, i)
                    + _string(topic)
                    + _string("cdr")
                    + _str_map({"offered_qos_profiles": "[]"}),
                )
            )
        self.digests = [typestore.hash_rihs01(m) for _, m, _, _ in self.topics]
        self.cols, col = [], 0
        self.headers = []  # the constant first 15 bytes of each topic's Message records
        for i, (_, _, size, width) in enumerate(self.topics, start=1):
            if not 0 <= width - size <= 15:
                raise ValueError("view width must be the message size + at most 15 bytes")
            self.cols.append(col)
            self.headers.append(
                np.frombuffer(struct.pack("<BQHI", 0x05, 22 + size, i, 0), np.uint8)
            )
            col += _MSG_HDR + size
        self.row = col
        self.rows_per_chunk = max(1, CHUNK_BYTES // self.row)
        buf_bytes = (
            _CHUNK_HDR
            + self.rows_per_chunk * (self.row + 16 * len(self.topics))
            + 2 * _BLOCK
            + 4096
        )
        self.out = _Appender(self.path, buf_bytes)
        self.out.append(
            MAGIC
            + _record(0x01, _string("ros2") + _string("hyperkin_ros"))
            + b"".join(self.schemas)
            + b"".join(self.channels)
        )
        self.chunk_indexes = []
        self.fill_pool = ThreadPoolExecutor(2, thread_name_prefix="hyperkin-bag-fill")
        self.count = 0
        self.t_min, self.t_max = None, None
        self.open = None  # the chunk being filled (_Chunk), not complete yet

    def write(self, log_times, fill) -> None:
        """k samples, one message per topic each: bag times (k,) ns; ``fill(s, e, views)`` writes
        them.

        Chunks hold :attr:`rows_per_chunk` samples whatever the calls' sizes (the last chunk of
        the bag fewer): a call first tops up the chunk the previous one left open, then lays out
        whole chunks, then opens one for its remainder.  The rows of one call are filled on two
        threads (numpy releases the GIL while it copies) before it returns (the caller may reuse
        its arrays), then the complete chunks are indexed and appended in order.
        """
        logt = np.asarray(log_times, dtype=np.int64)
        n, rpc = len(logt), self.rows_per_chunk
        jobs, s = [], 0  # (chunk, first row in it, samples [s, e) of this call, their bag times)
        c, k = self.open, 0 if self.open is None else self.open.k
        r = len(self.out.tail)  # when a new chunk is committed (no chunk open: now)
        while s < n:
            if c is None:
                c, k = self._layout(r), 0
            e = min(n, s + rpc - k)
            jobs.append((c, k, s, e, logt[s:e]))
            k, s = k + e - s, e
            if k == rpc:
                r, c = (c.r + self._chunk_bytes(rpc)) % _BLOCK, None  # (the tail after it)
        if len(jobs) > 1:
            list(self.fill_pool.map(lambda job: self._fill_rows(fill, *job), jobs))
        elif jobs:
            self._fill_rows(fill, *jobs[0])
        # filled (after an error in fill, nothing of this call is kept): complete chunks out
        for ch, row, s, e, lt in jobs:
            ch.lts.append(lt.copy())  # (the caller may reuse log_times)
            ch.k = row + e - s
            if ch.k == rpc:
                self._index(ch)
        self.open = c
        if n:
            self.count += n
            lo, hi = int(logt.min()), int(logt.max())
            self.t_min = lo if self.t_min is None else min(self.t_min, lo)
            self.t_max = hi if self.t_max is None else max(self.t_max, hi)

    def _chunk_bytes(self, k: int) -> int:
        """File bytes of a chunk of k samples with its message indexes."""
        # (>= 15 bytes after the records)
        return _CHUNK_HDR + k * self.row + len(self.topics) * (15 + 16 * k)

    def _layout(self, r: int) -> "_Chunk":
        """A buffer for a chunk of up to :attr:`rows_per_chunk` samples, committed when the tail
        is ``r`` bytes long (its header is written when it is complete: :meth:`_index`)."""
        buf, r = self.out.buffer(self._chunk_bytes(self.rows_per_chunk), r)
        return _Chunk(buf, r, [], 0)

    def _fill_rows(self, fill, c: "_Chunk", row: int, s: int, e: int, lt) -> None:
        """Message record headers (bag times ``lt``) of the chunk's rows [row, row + e − s) and
        ``fill(s, e, views)`` of their messages."""
        k = e - s
        r0 = c.r + _CHUNK_HDR + row * self.row
        rows = c.buf[r0 : r0 + k * self.row].reshape(k, self.row)
        ltb = lt.astype("<u8").view(np.uint8).reshape(k, 8)
        views = []
        for (_, _, size, width), col, hdr in zip(self.topics, self.cols, self.headers):
            rows[:, col : col + 15] = hdr
            rows[:, col + 15 : col + 23] = ltb
            rows[:, col + 23 : col + 31] = ltb
            # (k, width) rows from the message start; the last row reaches into the bytes after
            # them
            views.append(
                np.lib.stride_tricks.as_strided(
                    c.buf[r0 + col + _MSG_HDR :], (k, width), (self.row, 1)
                )
            )
        fill(s, e, views)

    def _index(self, c: "_Chunk") -> None:
        """The message indexes after the chunk, its chunk index entry; the chunk appended to the
        file."""
        nt, k, buf = len(self.topics), c.k, c.buf
        rec_len = k * self.row
        idx_len = nt * (15 + 16 * k)
        if len(self.out.tail) != c.r:
            raise RuntimeError("MCAP chunks committed out of order")
        lt = np.concatenate(c.lts)
        t0, t1 = int(lt.min()), int(lt.max())
        buf[c.r : c.r + _CHUNK_HDR] = np.frombuffer(
            struct.pack("<BQQQQIIQ", 0x06, 40 + rec_len, t0, t1, rec_len, 0, 0, rec_len), np.uint8
        )
        chunk_off = self.out.position
        q = c.r + _CHUNK_HDR + rec_len
        index_offsets = []
        for i, col in enumerate(self.cols, start=1):
            index_offsets.append(struct.pack("<HQ", i, chunk_off + (q - c.r)))
            buf[q : q + 15] = np.frombuffer(
                struct.pack("<BQHI", 0x07, 6 + 16 * k, i, 16 * k), np.uint8
            )
            pairs = np.empty((k, 2), "<u8")
            pairs[:, 0] = lt
            pairs[:, 1] = col + np.arange(k, dtype=np.int64) * self.row
            buf[q + 15 : q + 15 + 16 * k] = pairs.view(np.uint8).reshape(-1)
            q += 15 + 16 * k
        self.chunk_indexes.append(
            _record(
                0x08,
                struct.pack("<QQQQI", t0, t1, chunk_off, _CHUNK_HDR + rec_len, 10 * nt)
                + b"".join(index_offsets)
                + struct.pack("<QIQQ", idx_len, 0, rec_len, rec_len),
            )
        )
        self.out.commit(buf, q)

    def _metadata(self) -> dict:
        start = self.t_min or 0
        duration = max(0, (self.t_max or 0) - start)
        total = self.count * len(self.topics)
        return {
            "version": 9,
            "storage_identifier": "mcap",
            "relative_file_paths": [self.path.name],
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": total,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": topic,
                        "type": msgtype,
                        "serialization_format": "cdr",
                        "offered_qos_profiles": [],
                        "type_description_hash": digest,
                    },
                    "message_count": self.count,
                }
                for (topic, msgtype, _, _), digest in zip(self.topics, self.digests)
            ],
            "compression_format": "",
            "compression_mode": "",
            "files": [
                {
                    "path": self.path.name,
                    "starting_time": {"nanoseconds_since_epoch": start},
                    "duration": {"nanoseconds": duration},
                    "message_count": total,
                }
            ],
            "custom_data": None,
            "ros_distro": "jazzy",
        }

    def close(self) -> None:
        """Metadata record, data end, summary, footer; then metadata.yaml."""
        import yaml

        if self.open is not None and self.open.k:  # the last chunk (not full)
            self._index(self.open)
        self.open = None
        info = self._metadata()
        meta_off = self.out.position
        meta = _record(
            0x0C,
            _string("rosbag2") + _str_map({"serialized_metadata": yaml.safe_dump(info).strip()}),
        )
        self.out.append(meta + _record(0x0F, struct.pack("<I", 0)))
        nt = len(self.topics)
        stats = _record(
            0x0B,
            struct.pack(
                "<QHIIIIQQ",
                self.count * nt,
                nt,
                nt,
                0,
                1,
                len(self.chunk_indexes),
                self.t_min or 0,
                self.t_max or 0,
            )
            + struct.pack("<I", 10 * nt)
            + b"".join(struct.pack("<HQ", i, self.count) for i in range(1, nt + 1)),
        )
        groups = [
            (0x03, b"".join(self.schemas)),
            (0x04, b"".join(self.channels)),
            (0x0B, stats),
            (0x08, b"".join(self.chunk_indexes)),
            (0x0D, _record(0x0D, struct.pack("<QQ", meta_off, len(meta)) + _string("rosbag2"))),
        ]
        summary_start = self.out.position
        pos, offsets = summary_start, []
        for op, body in groups:
            offsets.append(_record(0x0E, struct.pack("<BQQ", op, pos, len(body))))
            pos += len(body)
        self.out.append(b"".join(body for _, body in groups))
        offsets_start = self.out.position
        self.out.append(
            b"".join(offsets)
            + _record(0x02, struct.pack("<QQI", summary_start, offsets_start, 0))
            + MAGIC
        )
        self.out.close()
        self.fill_pool.shutdown(wait=True)
        (self.dir / "metadata.yaml").write_text(
            yaml.safe_dump({"rosbag2_bagfile_information": info})
        )


@dataclass
class _Chunk:
    """One chunk being written: its buffer (record from ``r``), the bag times of its rows so far
    (one array per call), its row count ``k``."""

    buf: np.ndarray
    r: int
    lts: list
    k: int
