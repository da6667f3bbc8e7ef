"""Writing the outputs: the output bag (MotionFieldArray / JerkBoundArray messages of each batch,
stamped like the input), and every output file under a temporary name.

:class:`McapOutput` (the default storage) writes through the hand-written
:mod:`hyperkin_ros.bag.mcap_writer`; :class:`RosbagsOutput` through the public
``rosbags`` Writer, one message at a time (sqlite3 storage, and MCAP for
comparisons).  Both take Results of :mod:`hyperkin_ros.bag.compute` and an
:class:`~hyperkin_ros.bag.encoding.OutputEncoder`; bag time = the input
message's bag time.

Outputs are never half-written under their names (:class:`Staged`): each is
written as ``NAME.partial/NAME`` and renamed to ``NAME`` when complete
(replacing an older one only then).  After an error the partial output, closed
and complete up to the last sample written, stays in ``NAME.partial/``
(removed if it has no sample).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from .msgtypes import typestore


def _remove(p: Path) -> None:
    shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()


def prepare_path(out, overwrite: bool) -> Path:
    """The output bag path; an existing one is an error without ``overwrite`` (it is replaced
    only when the new bag is complete)."""
    p = Path(out)
    if p.exists() and not overwrite:
        raise ValueError(f"output {str(p)!r} exists; remove it or choose another --out")
    return p


class Staged:
    """An output ``final`` written as ``final.partial/final`` (``path``) and renamed when
    complete."""

    def __init__(self, final, what: str = "output", parents: bool = False):
        self.final = Path(final)
        self.stage = self.final.with_name(self.final.name + ".partial")
        self.path = self.stage / self.final.name
        try:
            if self.stage.exists() or self.stage.is_symlink():
                _remove(self.stage)  # left by an earlier run that failed
            self.stage.mkdir(parents=parents)
        except OSError as exc:
            raise ValueError(
                f"cannot write {what} {str(self.final)!r}: {exc.strerror or exc}"
            ) from None

    def commit(self) -> None:
        """Rename the complete output to its name (an older output there is replaced)."""
        if self.final.is_dir() and not self.final.is_symlink():
            old = self.stage / (self.final.name + ".old")
            os.rename(self.final, old)
            os.rename(self.path, self.final)
            shutil.rmtree(old)
        else:
            os.replace(self.path, self.final)
        self.stage.rmdir()

    def abandon(self, keep: bool) -> None:
        """After an error: keep the partial output in ``stage`` (``keep``) or remove it."""
        if not keep and self.stage.exists():
            shutil.rmtree(self.stage)


class StagedSink:
    """A sink (``write(results)``, ``close(ok)``) of ``make(path)`` written through
    :class:`Staged`."""

    def __init__(self, make, final, what: str = "output", parents: bool = False):
        self.staged = Staged(final, what, parents)
        try:
            self.sink = make(self.staged.path)
        except BaseException:
            self.staged.abandon(False)
            raise
        self.samples = 0

    def write(self, r) -> None:
        self.sink.write(r)
        self.samples += len(r)

    def close(self, ok: bool = True) -> None:
        try:
            self.sink.close(ok)
        except BaseException:
            self.staged.abandon(self.samples > 0)
            raise
        if ok:
            self.staged.commit()
        else:
            self.staged.abandon(self.samples > 0)


def open_csv(path, links, limits) -> StagedSink:
    """The CSV output (:class:`~hyperkin_ros.bag.report.CsvOutput`) through :class:`Staged`."""
    from .report import CsvOutput

    return StagedSink(lambda p: CsvOutput(str(p), links, limits), path, "CSV")


def write_staged(path, write) -> None:
    """``write(temporary path)`` writes a whole file (a plot); renamed to ``path`` when it
    returns."""
    st = Staged(path)
    try:
        write(str(st.path))
    except BaseException:
        st.abandon(False)
        raise
    st.commit()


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


def open_output(path: Path, encoder, storage: str) -> StagedSink:
    """The output bag of ``storage`` ("mcap": the hand-written writer; "sqlite3": rosbags'),
    through :class:`Staged`."""
    if storage == "mcap":
        return StagedSink(lambda p: McapOutput(p, encoder), path, "output bag", True)
    return StagedSink(lambda p: RosbagsOutput(p, encoder, storage), path, "output bag", True)
