"""Encoding per-link outputs as MotionFieldArray / JerkBoundArray CDR, a batch at a time.

A message of the output layout (same links, order, frame) is serialised once by
``rosbags`` with sentinel doubles, the doubles and bools are located in it, and
then every message of a batch is that template with the stamp, doubles and
bools scattered in by numpy.  :meth:`Template.check` compares a message with a
full ``rosbags`` serialisation (done for the first message of every batch).
"""

from __future__ import annotations

import struct
import sys

import numpy as np

from .msgtypes import BOUNDS_TYPE, FIELDS_TYPE, header, typestore

DBL_MAX = sys.float_info.max  # published instead of +inf (JerkBound.margin without a limit), as the node


class Template:
    """Batch CDR encoder of one message layout: ``build(sec, nsec, doubles, bools)`` -> a rosbags message."""

    def __init__(self, build, n_f64: int, n_bool: int, msgtype: str):
        ts = typestore()
        self.build, self.msgtype = build, msgtype
        sentinel = np.random.default_rng(12345).uniform(1.0, 2.0, n_f64) * 1e-200
        raw = bytes(ts.serialize_cdr(build(1, 2, sentinel, np.zeros(n_bool, bool)), msgtype))
        self.size = len(raw)
        offs = np.empty(n_f64, dtype=np.intp)
        for k, v in enumerate(sentinel):
            pos = raw.find(struct.pack("<d", v))
            if pos < 0 or (pos - 4) % 8 or raw.find(struct.pack("<d", v), pos + 1) >= 0:
                raise RuntimeError(f"template for {msgtype}: cannot locate double {k}")
            offs[k] = pos
        boffs = np.empty(n_bool, dtype=np.intp)
        for k in range(n_bool):
            flags = np.zeros(n_bool, bool)
            flags[k] = True
            other = bytes(ts.serialize_cdr(build(1, 2, sentinel, flags), msgtype))
            diff = [i for i in range(len(raw)) if raw[i] != other[i]]
            if len(other) != len(raw) or len(diff) != 1:
                raise RuntimeError(f"template for {msgtype}: cannot locate bool {k}")
            boffs[k] = diff[0]
        self.raw = np.frombuffer(raw, np.uint8).copy()
        self.bool_pos = boffs
        d = (offs - 4) // 8  # double index j <-> message byte 4 + 8 j
        runs, s = [], 0
        for k in range(1, len(d) + 1):  # contiguous runs (double index, value column, length)
            if k == len(d) or d[k] != d[k - 1] + 1:
                runs.append((int(d[s]), s, k - s))
                s = k
        self.runs = tuple(runs)

    def fill(self, rows: np.ndarray, stamps_ns, values, flags) -> None:
        """Write k messages into ``rows`` (k, size) uint8 (any row stride): stamps (k,) ns, doubles, bools."""
        k = len(stamps_ns)
        rows[:] = self.raw
        rows[:, 4:8] = (stamps_ns // 1_000_000_000).astype("<i4").view(np.uint8).reshape(k, 4)
        rows[:, 8:12] = (stamps_ns % 1_000_000_000).astype("<u4").view(np.uint8).reshape(k, 4)
        dv = rows[:, 4:4 + 8 * ((self.size - 4) // 8)].view("<f8")
        for j, c, n in self.runs:
            dv[:, j:j + n] = values[:, c:c + n]
        if len(self.bool_pos):
            rows[:, self.bool_pos] = flags.astype(np.uint8)

    def encode(self, stamps_ns, values, flags) -> np.ndarray:
        """k messages as rows of a (k, size) uint8 array."""
        rows = np.empty((len(stamps_ns), self.size), np.uint8)
        self.fill(rows, stamps_ns, values, flags)
        return rows

    def check(self, stamp_ns, values, flags, encoded) -> None:
        """Compare one encoded message with a full rosbags serialisation (guards the template)."""
        msg = self.build(int(stamp_ns) // 1_000_000_000, int(stamp_ns) % 1_000_000_000, values, flags)
        if bytes(typestore().serialize_cdr(msg, self.msgtype)) != bytes(encoded):
            raise RuntimeError(f"batch encoder of {self.msgtype} disagrees with rosbags")


def _vec(ts, xyz):
    return ts.types["geometry_msgs/msg/Vector3"](x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))


def fields_template(link_names, n: int, frame: str, estimated: bool) -> Template:
    """MotionFieldArray of ``link_names`` at order ``n``: per link phi (9n), a (3n), 5 Vector3 (12n + 15 doubles)."""
    ts = typestore()
    per = 12 * n + 15
    nl = len(link_names)

    def build(sec, nsec, v, flags):
        v = np.asarray(v).reshape(nl, per)
        links = []
        for i, name in enumerate(link_names):
            r, o = v[i], 12 * n
            links.append(ts.types["hyperkin_msgs/msg/LinkMotionField"](
                link=name, phi=r[:9 * n].copy(), a=r[9 * n:12 * n].copy(),
                linear_velocity=_vec(ts, r[o:o + 3]), linear_acceleration=_vec(ts, r[o + 3:o + 6]),
                linear_jerk=_vec(ts, r[o + 6:o + 9]), angular_velocity=_vec(ts, r[o + 9:o + 12]),
                angular_acceleration=_vec(ts, r[o + 12:o + 15])))
        return ts.types[FIELDS_TYPE](header=header(ts, sec, nsec, frame), order=n, estimated=estimated, links=links)

    return Template(build, nl * per, 0, FIELDS_TYPE)


def bounds_template(link_names, frame: str) -> Template:
    """JerkBoundArray of ``link_names``: per link max_jerk, point, limit, margin, max_speed, max_acceleration."""
    ts = typestore()
    nl = len(link_names)

    def build(sec, nsec, v, flags):
        v = np.asarray(v).reshape(nl, 8)
        links = [ts.types["hyperkin_msgs/msg/JerkBound"](
            link=name, max_jerk=float(r[0]),
            point=ts.types["geometry_msgs/msg/Point"](x=float(r[1]), y=float(r[2]), z=float(r[3])),
            limit=float(r[4]), exceeded=bool(flags[i]), margin=float(r[5]), max_speed=float(r[6]),
            max_acceleration=float(r[7])) for i, (name, r) in enumerate(zip(link_names, v))]
        return ts.types[BOUNDS_TYPE](header=header(ts, sec, nsec, frame), links=links, any_exceeded=bool(flags[nl]))

    return Template(build, nl * 8, nl + 1, BOUNDS_TYPE)


def fields_values(r) -> tuple[np.ndarray, np.ndarray]:
    """MotionFieldArray doubles of Results ``r`` in template order (k, S·(12n+15)), and no bools."""
    m, nl, n = r.a.shape[:3]
    zero = np.zeros((m, nl, 3))
    lin = [r.origin[:, :, j] if j < n else zero for j in range(3)]
    parts = [r.phi.reshape(m, nl, 9 * n), r.a.reshape(m, nl, 3 * n)] + lin + [r.angular_velocity,
                                                                               r.angular_acceleration]
    return np.concatenate(parts, axis=-1).reshape(m, -1), np.zeros((m, 0), bool)


def bounds_values(r, limits) -> tuple[np.ndarray, np.ndarray]:
    """JerkBoundArray doubles (k, S·8) and bools (k, S + 1) of Results ``r`` (inf published as 0 / ±DBL_MAX)."""
    m, nl = r.max_jerk.shape
    lim_pub = np.broadcast_to(np.where(np.isfinite(limits), limits, 0.0)[:, None], (m, nl, 1))
    marg = r.margin
    marg_pub = np.where(np.isfinite(marg), marg, np.where(marg > 0, DBL_MAX, -DBL_MAX))
    vals = np.concatenate([r.max_jerk[..., None], r.jerk_point, lim_pub, marg_pub[..., None],
                           r.max_speed[..., None], r.max_acceleration[..., None]], axis=-1).reshape(m, -1)
    flags = np.concatenate([r.exceeded, r.exceeded.any(axis=1)[:, None]], axis=1)
    return vals, flags


class OutputEncoder:
    """The output messages of the analysis: [(topic, msgtype, Template, values function)] per part."""

    def __init__(self, link_names, order: int, frame: str, estimated: bool, limits, write_fields: bool):
        from .msgtypes import BOUNDS_TOPIC, FIELDS_TOPIC

        self.limits = limits
        self.parts = []
        if write_fields:
            self.parts.append((FIELDS_TOPIC, FIELDS_TYPE, fields_template(link_names, order, frame, estimated),
                               fields_values))
        self.parts.append((BOUNDS_TOPIC, BOUNDS_TYPE, bounds_template(link_names, frame),
                           lambda r: bounds_values(r, self.limits)))

    def fill(self, r, views, check: bool = True) -> None:
        """Write the messages of Results ``r`` into ``views`` [(k, size) uint8 per part]; ``check``: compare
        the first with a full rosbags serialisation."""
        for (_, _, tm, values), rows in zip(self.parts, views):
            vals, flags = values(r)
            tm.fill(rows, r.t, vals, flags)
            if check:
                tm.check(r.t[0], vals[0], flags[0], rows[0])
