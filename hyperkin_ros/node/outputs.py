"""What the node publishes per accepted sample: the two outputs as CDR bytes (hyperkin_ros.wire)
and, lazily, the RViz markers."""

from __future__ import annotations

import numpy as np

from ..wire import JerkBoundArrayLayout, MotionFieldArrayLayout

__all__ = ["OutputWriter"]


class OutputWriter:
    """The wire layouts of one link selection, frame and order, with reusable rows: ``write``
    publishes the bounds (the safety signal) and then the fields of each accepted sample."""

    def __init__(self, link_names, frame_id: str, order: int):
        self.key = (tuple(link_names), frame_id, int(order))
        self.fields = MotionFieldArrayLayout(link_names, order, frame_id)
        self.bounds = JerkBoundArrayLayout(link_names, frame_id)
        self._frows = self._brows = None

    def matches(self, link_names, frame_id: str, order: int) -> bool:
        return self.key == (tuple(link_names), frame_id, int(order))

    def write(self, outs, pub_bounds, pub_fields) -> int:
        """Publish the :class:`~hyperkin_ros.node.handler.Output` objects ``outs`` (rows of one
        pipeline batch, or of several); returns how many were published."""
        first = outs[0]
        if (
            len(outs) == 1 and first.row == 0 and first.batch.finite.shape[0] == 1
        ):  # the steady state
            stamp = [first.stamp_sec * 1_000_000_000 + first.stamp_nanosec]
            self._frows = f = self.fields.encode(
                first.batch, stamp, 1 if first.estimated else 0, rows=self._frows
            )
            self._brows = b = self.bounds.encode(first.batch, stamp, rows=self._brows)
            pub_bounds.publish(b[0, : self.bounds.size].tobytes())
            pub_fields.publish(f[0, : self.fields.size].tobytes())
            return 1
        done = 0
        for lo, rows in _by_batch(outs):
            stamps = [o.stamp_sec * 1_000_000_000 + o.stamp_nanosec for o in rows]
            est = np.array([o.estimated for o in rows], dtype=np.uint8)
            idx = [o.row for o in rows]
            sub = lo if idx == list(range(lo.finite.shape[0])) else _rows_of(lo, idx)
            self._frows = f = self.fields.encode(sub, stamps, est, rows=self._frows)
            self._brows = b = self.bounds.encode(sub, stamps, rows=self._brows)
            fs, bs = self.fields.size, self.bounds.size
            for i in range(len(rows)):
                pub_bounds.publish(b[i, :bs].tobytes())
                pub_fields.publish(f[i, :fs].tobytes())
                done += 1
        return done


def _by_batch(outs):
    """(LinkOutputs, [Output]) groups of consecutive outputs of the same pipeline batch."""
    group, lo = [], None
    for o in outs:
        if o.batch is not lo and group:
            yield lo, group
            group = []
        lo = o.batch
        group.append(o)
    if group:
        yield lo, group


def _rows_of(lo, idx):
    """The LinkOutputs ``lo`` restricted to the samples ``idx``."""
    from dataclasses import replace

    i = np.asarray(idx, dtype=np.intp)
    return replace(
        lo,
        phi=lo.phi[i],
        a=lo.a[i],
        position=lo.position[i],
        origin=lo.origin[i],
        angular=lo.angular[i],
        bound=lo.bound[i],
        point=lo.point[i],
        exceeded=lo.exceeded[i],
        margin=lo.margin[i],
        finite=lo.finite[i],
        max_jerk_sigma=lo.max_jerk_sigma[i],
    )
