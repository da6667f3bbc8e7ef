"""Min/max decimation for plotting long runs without losing peaks.

Samples are cut into buckets of consecutive samples; each bucket keeps its smallest and its
largest sample (in time order; one point when they are the same sample).  Streaming, with
bounded memory: when the buckets outnumber ``buckets``, neighbours are merged in pairs (the
bucket size doubles).  A series of at most ``2 * buckets`` samples comes back unchanged.
Ties: the minimum keeps the earliest sample, the maximum the latest (a flat bucket keeps its
two ends).
"""

from __future__ import annotations

import numpy as np

BUCKETS = 2000


class MinMaxDecimator:
    """Streaming min/max decimation of ``columns`` series sharing one time axis.

    ``total`` (the expected sample count, or None) sets the first bucket size; :meth:`add`
    takes stamps (k,) and values (k, columns); :meth:`series` gives each column's points.
    """

    def __init__(self, columns: int, total: int | None = None, buckets: int = BUCKETS):
        if buckets < 1:
            raise ValueError(f"buckets must be >= 1, got {buckets}")
        self.columns, self.buckets = int(columns), int(buckets)
        self.block = max(1, -(-int(total or 0) // self.buckets))
        self.count = 0  # samples seen
        self.pend_t = np.empty(0, np.int64)
        self.pend_v = np.empty((0, self.columns))
        # per bucket and column: sample index, stamp, value of the min and of the max
        self.parts: list[tuple] = []
        self.nb = 0

    def add(self, t, values) -> None:
        """One batch: stamps (k,) and values (k, columns), after the previous batch in time."""
        t = np.asarray(t, np.int64)
        v = np.asarray(values, float).reshape(len(t), self.columns)
        first = self.count - len(self.pend_t)  # sample index of the pending buffer's start
        self.count += len(t)
        t, v = np.concatenate([self.pend_t, t]), np.concatenate([self.pend_v, v])
        full = len(t) // self.block * self.block
        if full:
            self.parts.append(_reduce(t[:full], v[:full], self.block, first))
            self.nb += full // self.block
        self.pend_t, self.pend_v = t[full:], v[full:]
        while self.nb > self.buckets:
            self._merge()

    def _merge(self) -> None:
        blocks = [np.concatenate(x) for x in zip(*self.parts)]
        self.parts = [_pairs(*blocks)]
        self.nb = len(self.parts[0][0])
        self.block *= 2

    def series(self, column: int) -> tuple[np.ndarray, np.ndarray]:
        """(stamps, values) of ``column``'s kept samples in time order (pending ones
        included)."""
        parts = list(self.parts)
        if len(self.pend_t):
            n = len(self.pend_t)
            parts.append(_reduce(self.pend_t, self.pend_v, n, self.count - n))
        if not parts:
            return np.empty(0, np.int64), np.empty(0)
        imin, tmin, vmin, imax, tmax, vmax = (
            np.concatenate([p[k] for p in parts]) for k in range(6)
        )
        idx = np.concatenate([imin[:, column], imax[:, column]])
        t = np.concatenate([tmin[:, column], tmax[:, column]])
        v = np.concatenate([vmin[:, column], vmax[:, column]])
        idx, keep = np.unique(idx, return_index=True)  # sorted by sample index, duplicates once
        return t[keep], v[keep]


def _reduce(t, v, block: int, first: int) -> tuple:
    """Min and max sample of each run of ``block`` samples (len(t) a multiple of block)."""
    nb, c = len(t) // block, v.shape[1]
    vb = v.reshape(nb, block, c)
    kmin = np.argmin(vb, axis=1)  # first occurrence
    kmax = block - 1 - np.argmax(vb[:, ::-1], axis=1)  # last occurrence
    base = (np.arange(nb) * block)[:, None]
    imin, imax = base + kmin, base + kmax
    return (
        imin + first,
        t[imin],
        np.take_along_axis(vb, kmin[:, None, :], axis=1)[:, 0],
        imax + first,
        t[imax],
        np.take_along_axis(vb, kmax[:, None, :], axis=1)[:, 0],
    )


def _pairs(imin, tmin, vmin, imax, tmax, vmax) -> tuple:
    """Neighbouring buckets merged in pairs (an odd last one kept as it is)."""
    m = len(imin) // 2 * 2

    def pick(a, cond):
        merged = np.where(cond, a[1:m:2], a[0:m:2])
        return np.concatenate([merged, a[m:]])

    later_min = vmin[1:m:2] < vmin[0:m:2]  # ties: the earlier minimum
    later_max = vmax[1:m:2] >= vmax[0:m:2]  # ties: the later maximum
    return (
        pick(imin, later_min),
        pick(tmin, later_min),
        pick(vmin, later_min),
        pick(imax, later_max),
        pick(tmax, later_max),
        pick(vmax, later_max),
    )


def decimate(t, y, buckets: int = BUCKETS) -> tuple[np.ndarray, np.ndarray]:
    """Min/max decimation of one series (stamps ``t``, values ``y``): at most ``2 * buckets``
    points, the series itself when it has no more."""
    t = np.asarray(t)
    d = MinMaxDecimator(1, len(t), buckets)
    d.add(np.arange(len(t)), np.asarray(y, float)[:, None])  # stamps: the sample indices
    idx, v = d.series(0)
    return t[idx], v
