"""Writing the output bag: MotionFieldArray / JerkBoundArray messages of each batch, stamped like
the input.

:class:`McapOutput` (the default storage) writes through the hand-written
:mod:`hyperkin_ros.bag.mcap_writer`; :class:`RosbagsOutput` through the public
``rosbags`` Writer, one message at a time (sqlite3 storage, and MCAP for
comparisons).  Both take Results of :mod:`hyperkin_ros.bag.compute` and an
:class:`~hyperkin_ros.bag.encoding.OutputEncoder`; bag time = the input
message's bag time.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from .msgtypes import typestore


def prepare_path(out, overwrite: bool) -> Path:
    """The output bag path, an existing one removed with ``overwrite`` (else a ValueError)."""
    p = Path(out)
    if p.exists():
        if not overwrite:
            raise ValueError(f"output {str(p)!r} exists; remove it or choose another --out")
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    return p


class McapOutput:
    """The output bag through :class:`~hyperkin_ros.bag.mcap_writer.McapBagWriter`."""

    def __init__(self, path: Path, encoder):
        from .mcap_writer import McapBagWriter

        self.encoder = encoder
        try:
            self.bag = McapBagWriter(
                path, [(p.topic, p.msgtype, p.size, p.width) for p in encoder.parts], typestore()
            )
        except OSError as exc:
            raise ValueError(
                f"cannot create output bag {str(path)!r}: {exc.strerror or exc}"
            ) from None

    def write(self, r) -> None:
        self.bag.write(
            r.log_times, lambda s, e, views: self.encoder.fill(r.part(s, e), views, check=s == 0)
        )

    def close(self, ok: bool = True) -> None:
        """Summary, footer and metadata.yaml, also after an error (the samples written so far stay
        readable)."""
        self.bag.close()


class RosbagsOutput:
    """The output bag through ``rosbags.rosbag2.Writer`` (``storage``: "mcap" or "sqlite3")."""

    def __init__(self, path: Path, encoder, storage: str):
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.encoder = encoder
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        try:
            self.writer = Writer(path, version=9, storage_plugin=plugin)
            self.writer.open()
        except Exception as exc:
            raise ValueError(f"cannot create output bag {str(path)!r}: {exc}") from None
        ts = typestore()
        self.conns = [
            self.writer.add_connection(p.topic, p.msgtype, typestore=ts) for p in encoder.parts
        ]

    def write(self, r) -> None:
        rows = self.encoder.encode(r)
        times = r.log_times.tolist()
        for conn, part in zip(self.conns, rows):
            for lt, row in zip(times, part):
                self.writer.write(conn, lt, row.data)

    def close(self, ok: bool = True) -> None:
        self.writer.close()


def open_output(path: Path, encoder, storage: str):
    """The output bag of ``storage`` ("mcap": the hand-written writer; "sqlite3": rosbags')."""
    if storage == "mcap":
        return McapOutput(path, encoder)
    return RosbagsOutput(path, encoder, storage)
