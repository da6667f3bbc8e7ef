"""Reading a bag: open it, find the joint connection, iterate its raw messages in bag order.

A rosbag2 directory goes through the public ``rosbags`` Reader, except
:func:`message_batches`, which reads whole MCAP chunks with
:mod:`hyperkin_ros.bag.mcap_reader` where that reader can reproduce the
Reader's message order exactly (see there) and falls back to the Reader
otherwise.  Bare ``.mcap`` files, directories of them without metadata.yaml and
MCAP bags whose summary rosbags refuses (truncated recordings) go through
:class:`~hyperkin_ros.bag.mcap_files.McapBag`, which reads up to the damage.
Damage found is kept in ``reader.damage`` and reported by :func:`damage_lines`.
Errors of broken bags become one ``ValueError`` naming the bag.
"""

from __future__ import annotations

from pathlib import Path
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from .msgtypes import JOINT_TYPES


EXIT_DAMAGED = 3
"""Exit status of ``hyperkin analyze`` when a bag is damaged and nothing in it could be
analysed."""


@dataclass
class Damage:
    """A part of an MCAP file that could not be read: file, byte offset, bytes, what."""

    file: str
    offset: int
    unreadable: int
    what: str  # "truncated", "corrupt chunk"/"corrupt record" (skipped), "unreadable" (the rest)


class DamagedBag(ValueError):
    """A damaged bag of which nothing could be analysed (exit status :data:`EXIT_DAMAGED`)."""


def bag_error(path, exc) -> ValueError:
    """The one-line error of a bag that cannot be read."""
    text = str(exc).strip() or type(exc).__name__
    return ValueError(f"cannot read bag {str(path)!r}: {text}")


def bag_source(path) -> tuple[Path | None, list[Path]]:
    """(rosbag2 directory with metadata.yaml or None, MCAP files to read without it) of
    ``path``: a bag directory, a storage file next to its metadata.yaml, a bare ``.mcap`` file
    or a directory of ``.mcap`` files."""
    p = Path(path)
    if not p.exists():
        raise ValueError(f"bag {str(path)!r} does not exist")
    if p.is_file():
        if (p.parent / "metadata.yaml").is_file() and p.suffix in (".mcap", ".db3"):
            return p.parent, []
        from .mcap_files import MAGIC

        with open(p, "rb") as f:
            if not MAGIC.startswith(f.read(len(MAGIC))):
                raise ValueError(f"{str(path)!r} is not a rosbag2 bag directory or an MCAP file")
        return None, [p]
    if (p / "metadata.yaml").is_file():
        return p, []
    from .mcap_files import natural_key

    files = sorted((f for f in p.glob("*.mcap") if f.is_file()), key=natural_key)
    if not files:
        raise ValueError(f"{str(path)!r} is not a bag: no metadata.yaml and no .mcap files in it")
    return None, files


def bag_directory(path) -> Path:
    """The rosbag2 directory of ``path`` (the directory, or a storage file next to its
    metadata.yaml)."""
    d, _ = bag_source(path)
    if d is None:
        raise ValueError(f"{str(path)!r} is not a rosbag2 bag directory (no metadata.yaml)")
    return d


def _listed_mcap(d: Path) -> list[Path]:
    """The MCAP files of a bag directory whose metadata.yaml rosbags refused (listed there, else
    the directory's)."""
    import yaml

    from .mcap_files import natural_key

    try:
        info = yaml.safe_load((d / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        if info.get("storage_identifier") == "sqlite3":
            return []
        files = [d / f for f in info["relative_file_paths"]]
        if all(f.suffix == ".mcap" and f.is_file() for f in files):
            return files
    except (OSError, KeyError, TypeError, yaml.YAMLError):
        pass
    return sorted(d.glob("*.mcap"), key=natural_key)


class RosbagsBag:
    """A rosbag2 bag through ``rosbags``' public Reader, with the damage the chunk reader found."""

    def __init__(self, reader, directory: Path):
        self.reader, self.directory = reader, directory
        self.connections = list(reader.connections)
        self.compression_mode = reader.compression_mode
        self.damage: list[Damage] = []

    def messages(self, connections=None):
        return self.reader.messages(connections=connections or self.connections)

    def batches(self, conns, size: int, chunk_reader: bool = True):
        if chunk_reader:
            from . import mcap_reader

            batches = mcap_reader.chunk_batches(
                self.directory, self.compression_mode, conns, self.directory, self.damage
            )
            if batches is not None:
                return batches
        return _public_batches(self, conns, self.directory, size)

    def close(self) -> None:
        self.reader.close()


def open_reader(path):
    """The opened bag of ``path`` (caller closes): ``rosbags``' Reader for a rosbag2 directory it
    reads, else :class:`~hyperkin_ros.bag.mcap_files.McapBag` (MCAP files without metadata.yaml,
    or whose summary is damaged); clear ``ValueError`` for non-bags."""
    from rosbags.rosbag2 import Reader

    d, files = bag_source(path)
    if d is not None:
        try:
            reader = Reader(d)
            reader.open()
            return RosbagsBag(reader, d)
        except Exception as exc:  # rosbags raises several types for broken bags
            files = _listed_mcap(d)
            if not files:
                raise bag_error(path, exc) from None
    from .mcap_files import McapBag

    return McapBag(files, path)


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
            raise ValueError(
                f"topic {topic!r} has type {bad[0]}, expected one of {', '.join(types)}"
            )
        if len({c.msgtype for c in sel}) > 1:
            raise ValueError(
                f"topic {topic!r} mixes message types {sorted({c.msgtype for c in sel})}"
            )
        return sel
    cands = sorted({c.topic for c in conns if c.msgtype in types})
    if not cands:
        if getattr(reader, "damage", None):
            raise DamagedBag(
                f"{damage_lines(reader, 0)[0]}; nothing to analyse: no {' or '.join(types)} "
                "topic before the damage"
            )
        raise ValueError(f"the bag has no {' or '.join(types)} topic; topics: {listing}")
    for pref in ("/joint_states", "/joint_jet"):
        if pref in cands:
            return [c for c in conns if c.topic == pref]
    if len(cands) > 1:
        raise ValueError(
            f"the bag has several joint topics ({', '.join(cands)}); choose one with --topic"
        )
    return [c for c in conns if c.topic == cands[0]]


def iter_raw(reader, conns, path) -> Iterator[tuple[int, bytes]]:
    """(bag time ns, CDR bytes) of the connections' messages, the Reader's order (counted in
    ``reader.read``)."""
    it = reader.messages(connections=conns)
    st = reader.read = ReadStats()
    while True:
        try:
            _, t, raw = next(it)
        except StopIteration:
            return
        except Exception as exc:  # truncated / corrupt storage
            raise bag_error(path, exc) from None
        st.count += 1
        st.first = t if st.first is None else st.first
        st.last = t
        yield t, raw


def _public_batches(reader, conns, path, size: int):
    """Batches of ``size`` messages through the reader's per-message iteration."""
    times: list[int] = []
    raws: list[bytes] = []
    for t, raw in iter_raw(reader, conns, path):
        times.append(t)
        raws.append(raw)
        if len(raws) >= size:
            yield np.array(times, np.int64), None, raws
            times, raws = [], []
    if raws:
        yield np.array(times, np.int64), None, raws


@dataclass
class ReadStats:
    """Messages a reader yielded: count, first and last bag time (ns)."""

    count: int = 0
    first: int | None = None
    last: int | None = None


def _counted(batches, stats: ReadStats):
    for b in batches:
        if len(b[0]):
            stats.count += len(b[0])
            stats.first = int(b[0][0]) if stats.first is None else stats.first
            stats.last = int(b[0][-1])
        yield b


def message_batches(reader, conns, path, *, size: int = 20000, chunk_reader: bool = True):
    """Batches ``(bag times (k,) int64, stacked (k, bytes) uint8 or None, [bytes] or None)`` in bag
    order.

    ``stacked`` holds k messages of one byte size row by row; otherwise ``raws``.
    ``chunk_reader``: read MCAP chunks directly where possible (same messages,
    same order as the Reader; False: the Reader, for comparisons).  Batch sizes
    follow the storage (MCAP chunks) or ``size`` (the Reader path).  What was read is
    counted in ``reader.read`` (a :class:`ReadStats`).
    """
    reader.read = ReadStats()
    return _counted(reader.batches(conns, size, chunk_reader), reader.read)


def damage_lines(reader, messages: int, verb: str = "analysed") -> list[str]:
    """The salvage report of a damaged bag (empty if intact): one line per damaged file,
    "truncated at byte B: analysed N messages up to t = T s; M bytes unreadable"."""
    damage = getattr(reader, "damage", [])
    if not damage:
        return []
    st = getattr(reader, "read", None) or ReadStats()
    t = 0.0 if st.first is None else (st.last - st.first) * 1e-9
    by_file: dict = {}
    for d in damage:
        by_file.setdefault(d.file, []).append(d)
    lines = []
    for file, ds in by_file.items():
        first = min(ds, key=lambda d: d.offset)
        more = f" (and {len(ds) - 1} more damaged places)" if len(ds) > 1 else ""
        skipped = " skipped" if first.what.startswith("corrupt") else ""
        lines.append(
            f"{Path(file).name}: {first.what} at byte {first.offset}{skipped}{more}: "
            f"{verb} {messages} messages up to t = {t:.6f} s; "
            f"{sum(d.unreadable for d in ds)} bytes unreadable"
        )
    return lines
