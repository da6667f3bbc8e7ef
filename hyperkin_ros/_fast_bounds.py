"""Optional compiled (numba) batch kernel for the per-link field bounds of :mod:`hyperkin_ros.bounds`.

Used by the bag analysis (:mod:`hyperkin_ros.bag`) for large batches when numba is
importable and ``HYPERKIN_FAST`` is not ``0``; :func:`hyperkin_ros.bounds.field_bounds`
(numpy) stays the reference, and test/test_bag.py checks that the two agree (bounds to
1e-12 relative; the reported point carries the maximum — on exact ties between vertices
the two may report different vertices of the same value).

Per sample, link and order j the field at a link-frame vertex v is
a_j + Φ_j (R v + t) = c + M v with c = a_j + Φ_j t (the field at the link origin,
returned as ``origin``) and M = Φ_j R; the vertex of largest |c + M v|² is
searched with that form, and its value and world point are then recomputed the
way the numpy path computes them (world vertex first, then Φ_j w + a_j), so the
returned bound equals the reference to rounding.
"""

from __future__ import annotations

import os

import numpy as np

try:  # pragma: no cover - depends on the environment
    if os.environ.get("HYPERKIN_FAST", "1") == "0":
        raise ImportError("disabled by HYPERKIN_FAST=0")
    import numba
except ImportError:  # pragma: no cover
    numba = None

AVAILABLE = numba is not None


def _kernel(phi, a, pose, verts, start, count, n_orders, norm, point, origin):
    batch, nl = a.shape[0], a.shape[1]
    kmax = 1
    for l in range(nl):
        if count[l] > kmax:
            kmax = count[l]
    sq = np.empty(kmax)
    for b in range(batch):
        for l in range(nl):
            g = pose[b, l]
            t0, t1, t2 = g[0, 3], g[1, 3], g[2, 3]
            s0, k = start[l], count[l]
            for j in range(n_orders):
                p = phi[b, l, j]
                c0 = a[b, l, j, 0] + p[0, 0] * t0 + p[0, 1] * t1 + p[0, 2] * t2
                c1 = a[b, l, j, 1] + p[1, 0] * t0 + p[1, 1] * t1 + p[1, 2] * t2
                c2 = a[b, l, j, 2] + p[2, 0] * t0 + p[2, 1] * t1 + p[2, 2] * t2
                origin[b, l, j, 0] = c0
                origin[b, l, j, 1] = c1
                origin[b, l, j, 2] = c2
                if k == 0:  # no geometry: bound 0 at the link origin
                    norm[b, l, j] = 0.0
                    point[b, l, j, 0] = t0
                    point[b, l, j, 1] = t1
                    point[b, l, j, 2] = t2
                    continue
                m00 = p[0, 0] * g[0, 0] + p[0, 1] * g[1, 0] + p[0, 2] * g[2, 0]
                m01 = p[0, 0] * g[0, 1] + p[0, 1] * g[1, 1] + p[0, 2] * g[2, 1]
                m02 = p[0, 0] * g[0, 2] + p[0, 1] * g[1, 2] + p[0, 2] * g[2, 2]
                m10 = p[1, 0] * g[0, 0] + p[1, 1] * g[1, 0] + p[1, 2] * g[2, 0]
                m11 = p[1, 0] * g[0, 1] + p[1, 1] * g[1, 1] + p[1, 2] * g[2, 1]
                m12 = p[1, 0] * g[0, 2] + p[1, 1] * g[1, 2] + p[1, 2] * g[2, 2]
                m20 = p[2, 0] * g[0, 0] + p[2, 1] * g[1, 0] + p[2, 2] * g[2, 0]
                m21 = p[2, 0] * g[0, 1] + p[2, 1] * g[1, 1] + p[2, 2] * g[2, 1]
                m22 = p[2, 0] * g[0, 2] + p[2, 1] * g[1, 2] + p[2, 2] * g[2, 2]
                for i in range(k):
                    vx, vy, vz = verts[0, s0 + i], verts[1, s0 + i], verts[2, s0 + i]
                    e0 = c0 + m00 * vx + m01 * vy + m02 * vz
                    e1 = c1 + m10 * vx + m11 * vy + m12 * vz
                    e2 = c2 + m20 * vx + m21 * vy + m22 * vz
                    sq[i] = e0 * e0 + e1 * e1 + e2 * e2
                best, bi = sq[0], 0
                for i in range(1, k):
                    if sq[i] > best:
                        best, bi = sq[i], i
                vx, vy, vz = verts[0, s0 + bi], verts[1, s0 + bi], verts[2, s0 + bi]
                w0 = g[0, 0] * vx + g[0, 1] * vy + g[0, 2] * vz + t0
                w1 = g[1, 0] * vx + g[1, 1] * vy + g[1, 2] * vz + t1
                w2 = g[2, 0] * vx + g[2, 1] * vy + g[2, 2] * vz + t2
                e0 = p[0, 0] * w0 + p[0, 1] * w1 + p[0, 2] * w2 + a[b, l, j, 0]
                e1 = p[1, 0] * w0 + p[1, 1] * w1 + p[1, 2] * w2 + a[b, l, j, 1]
                e2 = p[2, 0] * w0 + p[2, 1] * w1 + p[2, 2] * w2 + a[b, l, j, 2]
                norm[b, l, j] = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
                point[b, l, j, 0] = w0
                point[b, l, j, 1] = w1
                point[b, l, j, 2] = w2


if AVAILABLE:  # pragma: no cover - depends on the environment
    _compiled = numba.njit(cache=True, fastmath=False, nogil=True)(_kernel)
else:  # pragma: no cover
    _compiled = None


def pack_geometry(geometry):
    """(vertices (3, V) link frame, start (L,), count (L,)) of a prepared LinkGeometry."""
    cached = getattr(pack_geometry, "_cache", None)
    if cached is not None and cached[0] is geometry:
        return cached[1]
    verts, start, count, s = [], [], [], 0
    for v in geometry.shapes.vertices:
        k = 0 if v is None else len(v)
        start.append(s)
        count.append(k)
        if k:
            verts.append(np.asarray(v, float))
        s += k
    vv = np.ascontiguousarray(np.concatenate(verts).T) if verts else np.zeros((3, 1))
    out = (vv, np.array(start, np.int64), np.array(count, np.int64))
    pack_geometry._cache = (geometry, out)
    return out


def bounds(fields, geometry, n_orders: int):
    """(norm (B, L, n_orders), point (B, L, n_orders, 3), origin (B, L, n_orders, 3)) for orders 1..n_orders.

    ``origin`` is the field a_j + Φ_j t at every link origin t.
    """
    phi, a, pose = (np.ascontiguousarray(x, dtype=float) for x in (fields.phi, fields.a, fields.pose))
    if a.ndim != 4 or not 1 <= n_orders <= a.shape[2]:
        raise ValueError("bounds kernel needs batched fields with at least n_orders orders")
    b, nl = a.shape[:2]
    verts, start, count = pack_geometry(geometry)
    norm = np.empty((b, nl, n_orders))
    point = np.empty((b, nl, n_orders, 3))
    origin = np.empty((b, nl, n_orders, 3))
    _compiled(phi, a, pose, verts, start, count, n_orders, norm, point, origin)
    return norm, point, origin
