"""MCAP files without rosbag2's ``metadata.yaml``: bare files, directories of ``.mcap`` files, and
truncated or corrupt ones, read up to the damage.

:class:`McapBag` has the part of ``rosbags``' Reader interface the bag tools use
(``connections``, ``messages``, ``close``) plus ``damage``.  Its connections come
from each file's summary (the ``mcap`` package's public reader) when the file is
intact, else from a scan of the file's records (:func:`scan`, the MCAP file
format: schemas and channels may sit anywhere, also inside chunks).  Messages are
read by :mod:`.mcap_reader`'s chunk reader where the chunks have message indexes
(from the summary, or from the MessageIndex records after each chunk of a file
without footer), else record by record.

Order: the files by name (numbers in names compared as numbers), in each file the
chunks and loose messages in file order, a chunk's messages by log time (ties in
file order), as ``rosbags`` orders one chunk.  Damage: reading stops at a
truncated record (the file's rest is reported unreadable; of a cut uncompressed
chunk its complete records are read); a chunk whose CRC, size or compression is
broken is skipped and reading goes on after it, unless what follows is not an
MCAP record (then the rest is unreadable).
"""

from __future__ import annotations

import re
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .reading import Damage, bag_error

MAGIC = b"\x89MCAP0\r\n"
_OPS = set(range(0x01, 0x10))  # the record opcodes of the MCAP format
_CHUNK, _MESSAGE, _SCHEMA, _CHANNEL, _FOOTER, _INDEX = 0x06, 0x05, 0x03, 0x04, 0x02, 0x07


@dataclass
class Connection:
    """One topic of the files (all channels with this topic and type): rosbags' Connection
    fields the bag tools read."""

    id: int
    topic: str
    msgtype: str
    msgcount: int = 0
    msgdef: str = ""
    channels: set = field(default_factory=set)  # {(file index, channel id)}


@dataclass
class ChunkInfo:
    """A chunk found by scanning: the fields of the ``mcap`` package's ChunkIndex that
    :mod:`.mcap_reader` reads (message index offsets from the MessageIndex records after it)."""

    chunk_start_offset: int
    chunk_length: int
    message_start_time: int
    message_end_time: int
    uncompressed_size: int
    compression: str
    compressed_size: int
    message_index_offsets: dict = field(default_factory=dict)


def natural_key(p: Path):
    """Sort key of file names with numbers compared as numbers (bag_2 before bag_10)."""
    return [int(s) if s.isdigit() else s for s in re.split(r"(\d+)", p.name)]


def _str(b: bytes, p: int) -> tuple[str, int]:
    n = struct.unpack_from("<I", b, p)[0]
    if p + 4 + n > len(b):
        raise ValueError("string past the record end")
    return b[p + 4 : p + 4 + n].decode(), p + 4 + n


def _schema(body: bytes):
    sid = struct.unpack_from("<H", body, 0)[0]
    name, p = _str(body, 2)
    enc, p = _str(body, p)
    data, _ = _str(body, p)
    return sid, name, enc, data


def _channel(body: bytes):
    cid, sid = struct.unpack_from("<HH", body, 0)
    topic, p = _str(body, 4)
    enc, _ = _str(body, p)
    return cid, sid, topic, enc


def _decompress(data: bytes, compression: str, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise ValueError(f"unsupported chunk compression {compression!r}")


def chunk_records(body: bytes, start: int = 0) -> bytes:
    """The decompressed records of the Chunk record body at ``body[start:]``, size and CRC
    checked (ValueError)."""
    _, _, usize, crc = struct.unpack_from("<QQQI", body, start)
    comp, p = _str(body, start + 28)
    (clen,) = struct.unpack_from("<Q", body, p)
    if p + 8 + clen > len(body):
        raise ValueError("chunk records past the chunk end")
    return checked_records(body[p + 8 : p + 8 + clen], comp, usize, crc)


def checked_records(data: bytes, compression: str, usize: int, crc: int) -> bytes:
    """A chunk's records ``data`` decompressed, size and CRC (0: none) checked (ValueError)."""
    try:
        data = _decompress(data, compression, usize)
    except ValueError:
        raise
    except Exception as exc:  # zstandard.ZstdError, lz4's RuntimeError: a corrupt stream
        raise ValueError(f"chunk does not decompress ({exc})") from None
    if len(data) != usize:
        raise ValueError(f"chunk size mismatch: expected {usize} bytes, got {len(data)}")
    if crc and zlib.crc32(data) != crc:
        raise ValueError("chunk checksum mismatch")
    return data


def _inner(data: bytes, span=None, partial: bool = False):
    """Schema, channel and message records of a chunk's records, messages by log time (those in
    the chunk's time ``span`` (start, end), as rosbags' Reader filters them); ``partial``:
    records cut by the end of the file, also the bytes of the complete ones."""
    p, n, msgs, meta = 0, len(data), [], []
    while p < n:
        op, ln = struct.unpack_from("<BQ", data, p) if p + 9 <= n else (None, n)
        if op is None or (op not in _OPS and op < 0x80) or p + 9 + ln > n:
            if partial:
                break
            raise ValueError("truncated record in chunk")
        body = data[p + 9 : p + 9 + ln]
        if op == _MESSAGE:
            cid, _, lt, _ = struct.unpack_from("<HIQQ", body, 0)
            msgs.append((lt, cid, body[22:]))
        elif op in (_SCHEMA, _CHANNEL):
            meta.append((op, body))
        p += 9 + ln
    if span is not None:
        msgs = [m for m in msgs if span[0] <= m[0] <= span[1]]
    msgs.sort(key=lambda m: m[0])
    return (meta, msgs, p) if partial else (meta, msgs)


def scan(path: Path, lazy: bool = False):
    """Events of one MCAP file in file order: ("schema", body), ("channel", body),
    ("messages", [(log time, channel id, data)]), ("damage", Damage); ("end", None) after an
    intact footer.  ``lazy``: chunks are not decompressed but given as ("chunk", ChunkInfo) and
    ("index", (channel id, record offset, messages)) of the MessageIndex records after them, and
    the messages of a cut chunk as ("tail", messages).  I/O errors raise OSError."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
        if head != MAGIC:
            if MAGIC.startswith(head):  # cut inside the magic
                yield "damage", Damage(str(path), 0, size, "truncated")
                return
            raise ValueError("not an MCAP file (no MCAP magic)")
        p = 8
        while True:
            hdr = f.read(9)
            if len(hdr) < 9:
                yield "damage", Damage(str(path), p, size - p, "truncated")
                return
            op, ln = struct.unpack("<BQ", hdr)
            if op not in _OPS and op < 0x80:  # not a record: the framing is lost
                yield "damage", Damage(str(path), p, size - p, "unreadable")
                return
            if p + 9 + ln > size:
                yield from _cut_record(path, f, p, op, size, "tail" if lazy else "messages")
                return
            if lazy and op == _CHUNK:
                info = _chunk_info(f, p, ln)
                if info is None:  # its header does not fit its length: the framing is lost
                    yield "damage", Damage(str(path), p, size - p, "unreadable")
                    return
                yield "chunk", info
                p += 9 + ln
                continue
            body = f.read(ln)
            try:
                if lazy and op == _INDEX and ln >= 6:
                    cid, alen = struct.unpack_from("<HI", body, 0)
                    yield "index", (cid, p, alen // 16)
                elif op == _CHUNK:
                    meta, msgs = _inner(chunk_records(body), struct.unpack_from("<QQ", body))
                    for mop, mbody in meta:
                        yield ("schema" if mop == _SCHEMA else "channel"), mbody
                    yield "messages", msgs
                elif op == _MESSAGE:
                    cid, _, lt, _ = struct.unpack_from("<HIQQ", body, 0)
                    yield "messages", [(lt, cid, body[22:])]
                elif op in (_SCHEMA, _CHANNEL):
                    yield ("schema" if op == _SCHEMA else "channel"), body
                elif op == _FOOTER:
                    tail = f.read(8)
                    if tail != MAGIC:
                        yield "damage", Damage(str(path), p, size - p, "truncated")
                        return
                    yield "end", None
                    return
            except (ValueError, struct.error, UnicodeError):
                what = "corrupt chunk" if op == _CHUNK else "corrupt record"
                yield "damage", Damage(str(path), p, 9 + ln, what)
            p += 9 + ln


def _chunk_info(f, p: int, ln: int) -> ChunkInfo | None:
    """The ChunkInfo of the Chunk record at ``p`` (body length ``ln``, the file just after its
    opcode and length), the file then after the record; None if the header is malformed."""
    head = f.read(32)
    n = struct.unpack_from("<I", head, 28)[0] if len(head) == 32 else ln
    if n > ln - 40:
        return None
    comp = f.read(n)
    (clen,) = struct.unpack("<Q", f.read(8))
    t0, t1, usize = struct.unpack_from("<QQQ", head, 0)
    f.seek(p + 9 + ln)
    return ChunkInfo(p, 9 + ln, t0, t1, usize, comp.decode(errors="replace"), clen)


def _cut_record(path: Path, f, p: int, op: int, size: int, kind: str):
    """The events of a record cut by the end of the file at ``p``: the complete records of an
    uncompressed chunk (no CRC to check them against), then the damage."""
    end = p
    if op == _CHUNK:
        body = f.read(size - p - 9)
        try:
            comp, q = _str(body, 28)
            q += 8
            if comp == "" and q <= len(body):
                span = struct.unpack_from("<QQ", body)
                meta, msgs, used = _inner(body[q:], span, partial=True)
                for mop, mbody in meta:
                    yield ("schema" if mop == _SCHEMA else "channel"), mbody
                if msgs:
                    yield kind, msgs
                end = p + 9 + q + used if used else p
        except (ValueError, struct.error, UnicodeError):
            end = p
    yield "damage", Damage(str(path), end, size - end, "truncated")


def _chunk_meta(path: Path, chunk: ChunkInfo) -> list:
    """The schema and channel records of one chunk (none if it is corrupt: its reading
    reports it)."""
    with open(path, "rb") as f:
        f.seek(chunk.chunk_start_offset)
        body = f.read(chunk.chunk_length)
    try:
        meta, _ = _inner(chunk_records(body, 9))
    except (ValueError, struct.error, UnicodeError):
        return []
    return [("schema" if op == _SCHEMA else "channel", b) for op, b in meta]


def _summary(path: Path):
    """The file's summary through the ``mcap`` package (None: no intact footer and summary)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        if f.seek(0, 2) < 2 * len(MAGIC) + 9:
            return None
        f.seek(-len(MAGIC), 2)
        if f.read(len(MAGIC)) != MAGIC:
            return None
        f.seek(0)
        try:
            return make_reader(f).get_summary()
        except (McapError, ValueError, struct.error, EOFError):  # no intact footer / summary
            return None


def _msgtype(name: str, schema_encoding: str, message_encoding: str) -> str:
    """The rosbag2 type name of a channel; other encodings get a name no joint type matches."""
    if message_encoding != "cdr" or schema_encoding not in ("ros2msg", "ros2idl", ""):
        return f"{name} ({message_encoding or 'no'} encoding)"
    parts = name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else name


class _DamageLog(list):
    """The damage found: a list where the same damage found twice is kept once."""

    def append(self, d: Damage) -> None:
        if d not in self:
            super().append(d)


class McapBag:
    """MCAP files read as one bag (see the module); ``damage``: what could not be read so far."""

    compression_mode = ""

    def __init__(self, files, path):
        self.files, self.path = [Path(f) for f in files], path
        self.damage = _DamageLog()
        self._topics: dict = {}  # (topic, msgtype) -> Connection
        self._chan: dict = {}  # (file index, channel id) -> Connection
        self._summaries, self._chunks, self._tails = [], [], []
        for i, f in enumerate(self.files):
            chunks, tail = None, []
            try:
                summ = _summary(f)
                if summ is not None and summ.statistics is not None:
                    self._add_summary(i, summ)
                else:
                    summ = None
                    found = self._indexed_scan(f)
                    if found is None:
                        self._add_scan(i, f)
                    else:
                        metas, counts, chunks, tail = found
                        self._add_found(i, metas, counts)
            except (OSError, ValueError, struct.error, UnicodeError) as exc:
                raise bag_error(f if len(self.files) > 1 else path, exc) from None
            self._summaries.append(summ)
            self._chunks.append(chunks)
            self._tails.append(tail)
        self.connections = list(self._topics.values())

    def _connection(self, i, cid, topic, msgtype, msgdef) -> Connection:
        c = self._topics.get((topic, msgtype))
        if c is None:
            c = self._topics[(topic, msgtype)] = Connection(
                len(self._topics) + 1, topic, msgtype, msgdef=msgdef
            )
        c.channels.add((i, cid))
        self._chan[(i, cid)] = c
        return c

    def _add_summary(self, i, summ) -> None:
        counts = summ.statistics.channel_message_counts
        for cid, ch in summ.channels.items():
            sc = summ.schemas.get(ch.schema_id)
            name, enc, data = (sc.name, sc.encoding, sc.data) if sc else ("", "", b"")
            c = self._connection(
                i,
                cid,
                ch.topic,
                _msgtype(name, enc, ch.message_encoding),
                data.decode(errors="replace"),
            )
            c.msgcount += int(counts.get(cid, 0))

    def _add_found(self, i, metas, counts) -> None:
        """Connections of file i from its schema and channel records, message counts."""
        schemas = {}
        for kind, value in metas:
            if kind == "schema":
                sid, name, enc, data = _schema(value)
                schemas[sid] = (name, enc, data)
            else:
                cid, sid, topic, enc = _channel(value)
                name, senc, data = schemas.get(sid, ("", "", ""))
                self._connection(i, cid, topic, _msgtype(name, senc, enc), data)
        for cid, k in counts.items():  # messages of channels never declared are not read
            if (i, cid) in self._chan:
                self._chan[(i, cid)].msgcount += k

    def _add_scan(self, i, f: Path) -> None:
        """Connections and counts of file i from scanning every record."""
        metas, counts = [], {}
        for kind, value in scan(f):
            if kind in ("schema", "channel"):
                metas.append((kind, value))
            elif kind == "messages":
                for _, cid, _ in value:
                    counts[cid] = counts.get(cid, 0) + 1
            elif kind == "damage":
                self.damage.append(value)
        self._add_found(i, metas, counts)

    def _indexed_scan(self, f: Path):
        """(schema/channel records, counts, chunks, messages of a cut last chunk) of a chunked
        file whose chunks all have message indexes, from its records without decompressing
        the chunks (but those that declare a channel); None for other files."""
        metas, counts, chunks, tail, known = [], {}, [], [], set()
        damage = []
        for kind, value in scan(f, lazy=True):
            if kind in ("schema", "channel"):
                metas.append((kind, value))
                if kind == "channel":
                    known.add(_channel(value)[0])
            elif kind == "chunk":
                chunks.append(value)
            elif kind == "index" and chunks:
                cid, off, k = value
                chunks[-1].message_index_offsets[cid] = off
                counts[cid] = counts.get(cid, 0) + k
                if cid not in known:  # declared inside this chunk
                    for m in _chunk_meta(f, chunks[-1]):
                        metas.append(m)
                        if m[0] == "channel":
                            known.add(_channel(m[1])[0])
            elif kind == "tail":
                tail = value
                for _, cid, _ in value:
                    counts[cid] = counts.get(cid, 0) + 1
            elif kind == "damage":
                damage.append(value)
            elif kind in ("messages", "index"):  # loose messages / an index without a chunk
                return None
        if not chunks or not all(c.message_index_offsets for c in chunks):
            return None
        for d in damage:
            self.damage.append(d)
        return metas, counts, chunks, tail

    def _file_events(self, i):
        """The message lists of scan() of file i, its damage recorded."""
        for kind, value in scan(self.files[i]):
            if kind == "damage":
                self.damage.append(value)
            elif kind == "messages":
                yield value

    def messages(self, connections=None):
        """(connection, log time ns, CDR bytes) of ``connections`` (default: all), in order; one
        connection's are :meth:`batches`' (the same messages as the analysis reads)."""
        if connections is not None and len(connections) == 1:
            (c,) = connections
            for lt, stacked, raws in self.batches(connections, 2000):
                rows = raws if raws is not None else [bytes(r) for r in stacked]
                for t, raw in zip(lt.tolist(), rows):
                    yield c, t, raw
            return
        want = set(id(c) for c in (connections or self.connections))
        for i in range(len(self.files)):
            try:
                for msgs in self._file_events(i):
                    for lt, cid, data in msgs:
                        c = self._chan.get((i, cid))
                        if c is not None and id(c) in want:
                            yield c, lt, data
            except (OSError, ValueError) as exc:
                raise bag_error(self.files[i], exc) from None

    def batches(self, conns, size: int, chunk_reader: bool = True):
        """Message batches (log times, stacked or None, raws or None) of ``conns``, in order:
        whole chunks through :mod:`.mcap_reader` where a file has its summary."""
        from . import mcap_reader

        want = set(id(c) for c in conns)
        for i, f in enumerate(self.files):
            ids = sorted(cid for (fi, cid), c in self._chan.items() if fi == i and id(c) in want)
            if not ids:
                continue
            plan = None
            if chunk_reader and self._summaries[i] is not None:
                plan = mcap_reader.file_plan(f, self._summaries[i], ids)
            elif chunk_reader and self._chunks[i] is not None:
                chunks = self._chunks[i]
                plan = (
                    f,
                    ids,
                    [c for c in chunks if any(j in c.message_index_offsets for j in ids)],
                )
            if plan is None:
                yield from self._scanned_batches(i, set(ids), size)
                continue
            yield from mcap_reader.read_plan([plan], f, self.damage)
            tail = [(lt, data) for lt, cid, data in self._tails[i] if cid in ids]
            if tail:
                yield np.array([t for t, _ in tail], np.int64), None, [d for _, d in tail]

    def _scanned_batches(self, i, ids, size):
        times, raws = [], []
        try:
            for msgs in self._file_events(i):
                for lt, cid, data in msgs:
                    if cid in ids:
                        times.append(lt)
                        raws.append(data)
                if len(raws) >= size:
                    yield np.array(times, np.int64), None, raws
                    times, raws = [], []
        except (OSError, ValueError) as exc:
            raise bag_error(self.files[i], exc) from None
        if raws:
            yield np.array(times, np.int64), None, raws

    def close(self) -> None:
        """Nothing stays open between reads."""
