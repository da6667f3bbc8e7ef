"""Encoding per-link outputs as MotionFieldArray / JerkBoundArray CDR, a batch at a time.

The byte layouts and the order of the published doubles are :mod:`hyperkin_ros.wire`'s
(the node's); this module writes them into the rows an output bag provides (in
place, for the MCAP writer's chunk buffers) and guards them: the first message of
every batch is compared with a full ``rosbags`` serialisation of the same values.
"""

from __future__ import annotations

import numpy as np

from .. import wire
from .msgtypes import BOUNDS_TOPIC, BOUNDS_TYPE, FIELDS_TOPIC, FIELDS_TYPE, header, typestore

DBL_MAX = wire.DBL_MAX  # published instead of ±inf (JerkBound.margin without a limit), as the node


def _vec(ts, xyz):
    return ts.types["geometry_msgs/msg/Vector3"](x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))


def _fields_message(ts, link_names, n, frame, sec, nsec, values, estimated):
    """A rosbags MotionFieldArray from wire-ordered doubles (S, 12n + 15)."""
    links = []
    for name, r in zip(link_names, values):
        o = 12 * n
        links.append(
            ts.types["hyperkin_msgs/msg/LinkMotionField"](
                link=name,
                phi=r[: 9 * n].copy(),
                a=r[9 * n : 12 * n].copy(),
                linear_velocity=_vec(ts, r[o : o + 3]),
                linear_acceleration=_vec(ts, r[o + 3 : o + 6]),
                linear_jerk=_vec(ts, r[o + 6 : o + 9]),
                angular_velocity=_vec(ts, r[o + 9 : o + 12]),
                angular_acceleration=_vec(ts, r[o + 12 : o + 15]),
            )
        )
    return ts.types[FIELDS_TYPE](
        header=header(ts, sec, nsec, frame), order=n, estimated=bool(estimated), links=links
    )


def _bounds_message(ts, link_names, frame, sec, nsec, values, exceeded):
    """A rosbags JerkBoundArray from wire-ordered doubles (S, 9) and exceeded (S,)."""
    links = [
        ts.types["hyperkin_msgs/msg/JerkBound"](
            link=name,
            max_jerk=float(r[0]),
            max_jerk_sigma=float(r[1]),
            point=ts.types["geometry_msgs/msg/Point"](x=float(r[2]), y=float(r[3]), z=float(r[4])),
            limit=float(r[5]),
            exceeded=bool(ex),
            margin=float(r[6]),
            max_speed=float(r[7]),
            max_acceleration=float(r[8]),
        )
        for name, r, ex in zip(link_names, values, exceeded)
    ]
    return ts.types[BOUNDS_TYPE](
        header=header(ts, sec, nsec, frame), links=links, any_exceeded=bool(exceeded.any())
    )


class _Part:
    """One output topic: its wire layout, message size, row width and reference serialisation."""

    def __init__(self, topic, msgtype, layout, encode, reference):
        self.topic, self.msgtype, self.layout = topic, msgtype, layout
        self.encode, self.reference = encode, reference
        self.size = layout.size
        # rows are this wide (whole float64 views); bytes past size unused
        self.width = layout.rows(1).shape[1]
        self.template = layout.rows(1)[0, : self.size].copy()


class OutputEncoder:
    """The output messages of the analysis: a :class:`_Part` per topic (fields optional, bounds
    always)."""

    def __init__(self, link_names, order: int, frame: str, estimated: bool, write_fields: bool):
        ts = typestore()
        names = tuple(link_names)
        self.parts = []
        if write_fields:
            fl = wire.MotionFieldArrayLayout(names, order, frame)
            self.parts.append(
                _Part(
                    FIELDS_TOPIC,
                    FIELDS_TYPE,
                    fl,
                    lambda out, t, rows: fl.encode(out, t, estimated, rows),
                    lambda out, t: _fields_message(
                        ts,
                        names,
                        order,
                        frame,
                        int(t) // 10**9,
                        int(t) % 10**9,
                        fl.values(out)[0],
                        estimated,
                    ),
                )
            )
        bl = wire.JerkBoundArrayLayout(names, frame)
        self.parts.append(
            _Part(
                BOUNDS_TOPIC,
                BOUNDS_TYPE,
                bl,
                lambda out, t, rows: bl.encode(out, t, rows),
                lambda out, t: _bounds_message(
                    ts,
                    names,
                    frame,
                    int(t) // 10**9,
                    int(t) % 10**9,
                    bl.values(out)[0],
                    out.exceeded[0],
                ),
            )
        )

    def fill(self, r, views, check: bool = True) -> None:
        """Write the messages of Results ``r`` into ``views`` (per part a (k, width) uint8 view
        whose first ``size`` bytes per row are the message; the bytes past it are not written).
        ``check``: compare the first with a full rosbags serialisation."""
        for part, rows in zip(self.parts, views):
            rows[:, : part.size] = part.template
            part.encode(r.out, r.t, rows)
            if check:
                self.check(part, r, rows[0, : part.size])

    def encode(self, r) -> list[np.ndarray]:
        """The messages of Results ``r`` as (k, size) rows per part (new arrays)."""
        rows = [np.empty((len(r), p.width), np.uint8) for p in self.parts]
        self.fill(r, rows)
        return [x[:, : p.size] for x, p in zip(rows, self.parts)]

    @staticmethod
    def check(part: _Part, r, encoded) -> None:
        ref = typestore().serialize_cdr(part.reference(r.part(0, 1).out, r.t[0]), part.msgtype)
        if bytes(ref) != bytes(encoded):
            raise RuntimeError(f"batch encoder of {part.msgtype} disagrees with rosbags")
