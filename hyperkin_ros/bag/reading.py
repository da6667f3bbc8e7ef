"""Reading a rosbag2 bag: open it, find the joint connection, iterate its raw messages in bag
order.

Everything here goes through the public ``rosbags`` Reader, except
:func:`message_batches`, which reads whole MCAP chunks with
:mod:`hyperkin_ros.bag.mcap_reader` where that reader can reproduce the
Reader's message order exactly (see there) and falls back to the Reader
otherwise.  Errors of broken bags become one ``ValueError`` naming the bag.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from .msgtypes import JOINT_TYPES


def bag_error(path, exc) -> ValueError:
    """The one-line error of a bag that cannot be read."""
    text = str(exc).strip() or type(exc).__name__
    return ValueError(f"cannot read bag {str(path)!r}: {text}")


def bag_directory(path) -> Path:
    """The rosbag2 directory of ``path`` (the directory, or a storage file next to its
    metadata.yaml)."""
    p = Path(path)
    if not p.exists():
        raise ValueError(f"bag {str(path)!r} does not exist")
    if p.is_file():
        if (p.parent / "metadata.yaml").is_file():
            p = p.parent
        else:
            raise ValueError(
                f"{str(path)!r} is a file, not a rosbag2 bag directory "
                "(no metadata.yaml next to it)"
            )
    if not (p / "metadata.yaml").is_file():
        raise ValueError(f"{str(path)!r} is not a rosbag2 bag directory (no metadata.yaml)")
    return p


def open_reader(path):
    """An opened ``rosbags.rosbag2.Reader`` (caller closes); clear ``ValueError`` for non-bags."""
    from rosbags.rosbag2 import Reader

    p = bag_directory(path)
    try:
        reader = Reader(p)
        reader.open()
    except Exception as exc:  # rosbags raises several types for broken bags
        raise bag_error(path, exc) from None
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
    """(bag time ns, CDR bytes) of the connections' messages, the Reader's order."""
    it = reader.messages(connections=conns)
    while True:
        try:
            _, t, raw = next(it)
        except StopIteration:
            return
        except Exception as exc:  # truncated / corrupt storage
            raise bag_error(path, exc) from None
        yield t, raw


def _public_batches(reader, conns, path, size: int):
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


def message_batches(reader, conns, path, *, size: int = 20000, chunk_reader: bool = True):
    """Batches ``(bag times (k,) int64, stacked (k, bytes) uint8 or None, [bytes] or None)`` in bag
    order.

    ``stacked`` holds k messages of one byte size row by row; otherwise ``raws``.
    ``chunk_reader``: read MCAP chunks directly where possible (same messages,
    same order as the Reader; False: the Reader, for comparisons).  Batch sizes
    follow the storage (MCAP chunks) or ``size`` (the Reader path).
    """
    if chunk_reader:
        from . import mcap_reader

        batches = mcap_reader.chunk_batches(
            bag_directory(path), reader.compression_mode, conns, path
        )
        if batches is not None:
            return batches
    return _public_batches(reader, conns, path, size)
