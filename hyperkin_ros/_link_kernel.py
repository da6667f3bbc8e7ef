"""The compiled per-link pass of :mod:`hyperkin_ros.pipeline` (numba; ``HYPERKIN_FAST=0`` → none).

One kernel, :func:`link_pass`, computes for every sample b, selected link i (model link
``sel[i]``) and order j = 1..n, from the fields Φ_j, a_j and the link pose g = (R, t):

* the field at the link origin, c_j = a_j + Φ_j t (eq. 58 at r = t);
* for the orders asked (``bound_col[j] >= 0``): the bound max |a_j + Φ_j w| over the link's
  vertices w = R v + t (the hull of its geometry, :mod:`hyperkin_ros.bounds`) and the world
  point where it is reached;
* ω = vee(Φ_1) and ω̇ = vee(skew part of Φ_2) (Φ_2 = ω̇^ + ω̂², ω̂² symmetric);
* the jerk-limit test (``exceeded = bound > limit``, ``margin = limit − bound``; equal is not
  exceeded) and ``finite[b]``: every output of the sample finite.

Vertex search.  With M = Φ_j R, |c + M v|² − |c|² = 2 (Mᵀc)·v + vᵀ(MᵀM)v is a quadratic form
in the vertex features (x, y, z, x², y², z², xy, xz, yz); vertices are grouped in small clusters
(centre x̄, radius ρ) and a cluster whose bound |c + M x̄| + ‖M‖_F ρ cannot beat the best value
so far (by more than any rounding) is skipped.  The result is the exhaustive maximum, ties to
the lowest vertex index; its value and point are then recomputed the way the numpy reference
computes them (world vertex first, then Φ_j w + a_j), so both paths agree to rounding
(test/test_pipeline.py).  A non-finite field gives a NaN bound at the link origin.
"""

from __future__ import annotations

import weakref

import numpy as np

from ._jit import AVAILABLE, njit

CLUSTER_SIZE = 16
"""Vertices per cluster of the branch-and-bound search."""


def _form_value(c, feats, v):
    """|c + M v|² − |c|² at vertex v: the quadratic form ``c`` (9 coefficients) on its features."""
    return (
        c[0] * feats[0, v]
        + c[1] * feats[1, v]
        + c[2] * feats[2, v]
        + c[3] * feats[3, v]
        + c[4] * feats[4, v]
        + c[5] * feats[5, v]
        + c[6] * feats[6, v]
        + c[7] * feats[7, v]
        + c[8] * feats[8, v]
    )


_form_value = njit(_form_value, inline=True)


def _bound(p, aj, g, c0, c1, c2, verts, feats, clu, u0, nu, s0, k, vidx, rmax, start_pos):
    """(value, w0, w1, w2, position) of max |a_j + Φ_j w| over one link's k vertices."""
    t0, t1, t2 = g[0, 3], g[1, 3], g[2, 3]
    m00 = p[0, 0] * g[0, 0] + p[0, 1] * g[1, 0] + p[0, 2] * g[2, 0]
    m01 = p[0, 0] * g[0, 1] + p[0, 1] * g[1, 1] + p[0, 2] * g[2, 1]
    m02 = p[0, 0] * g[0, 2] + p[0, 1] * g[1, 2] + p[0, 2] * g[2, 2]
    m10 = p[1, 0] * g[0, 0] + p[1, 1] * g[1, 0] + p[1, 2] * g[2, 0]
    m11 = p[1, 0] * g[0, 1] + p[1, 1] * g[1, 1] + p[1, 2] * g[2, 1]
    m12 = p[1, 0] * g[0, 2] + p[1, 1] * g[1, 2] + p[1, 2] * g[2, 2]
    m20 = p[2, 0] * g[0, 0] + p[2, 1] * g[1, 0] + p[2, 2] * g[2, 0]
    m21 = p[2, 0] * g[0, 1] + p[2, 1] * g[1, 1] + p[2, 2] * g[2, 1]
    m22 = p[2, 0] * g[0, 2] + p[2, 1] * g[1, 2] + p[2, 2] * g[2, 2]
    f0 = 2.0 * (m00 * c0 + m10 * c1 + m20 * c2)
    f1 = 2.0 * (m01 * c0 + m11 * c1 + m21 * c2)
    f2 = 2.0 * (m02 * c0 + m12 * c1 + m22 * c2)
    q00 = m00 * m00 + m10 * m10 + m20 * m20
    q11 = m01 * m01 + m11 * m11 + m21 * m21
    q22 = m02 * m02 + m12 * m12 + m22 * m22
    q01 = 2.0 * (m00 * m01 + m10 * m11 + m20 * m21)
    q02 = 2.0 * (m00 * m02 + m10 * m12 + m20 * m22)
    q12 = 2.0 * (m01 * m02 + m11 * m12 + m21 * m22)
    form = (f0, f1, f2, q00, q11, q22, q01, q02, q12)
    mf = np.sqrt(
        m00 * m00
        + m01 * m01
        + m02 * m02
        + m10 * m10
        + m11 * m11
        + m12 * m12
        + m20 * m20
        + m21 * m21
        + m22 * m22
    )
    cn2 = c0 * c0 + c1 * c1 + c2 * c2
    sc = np.sqrt(cn2) + mf * rmax
    tol = 1e-9 * sc * sc
    best, bi, bpos = -np.inf, -1, -1
    if start_pos >= 0:  # the previous sample's maximum: usually (near) this one's, a strong start
        v = start_pos
        best = _form_value(form, feats, v)
        bi, bpos = vidx[v], v
    for u in range(u0, u0 + nu):
        x0 = c0 + m00 * clu[0, u] + m01 * clu[1, u] + m02 * clu[2, u]
        x1 = c1 + m10 * clu[0, u] + m11 * clu[1, u] + m12 * clu[2, u]
        x2 = c2 + m20 * clu[0, u] + m21 * clu[1, u] + m22 * clu[2, u]
        ub = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2) + mf * clu[3, u]
        if ub * ub - cn2 < best - tol:
            continue
        for v in range(int(clu[4, u]), int(clu[4, u]) + int(clu[5, u])):
            val = _form_value(form, feats, v)
            if val > best or (val == best and vidx[v] < bi):
                best, bi, bpos = val, vidx[v], v
    if not np.isfinite(best):  # overflow: the exhaustive search, no cluster bound trusted
        best, bi, bpos = -np.inf, -1, -1
        for v in range(s0, s0 + k):
            val = _form_value(form, feats, v)
            if val > best or (val == best and vidx[v] < bi):
                best, bi, bpos = val, vidx[v], v
        if bpos < 0:
            bpos = s0
    vx, vy, vz = verts[0, bpos], verts[1, bpos], verts[2, bpos]
    w0 = g[0, 0] * vx + g[0, 1] * vy + g[0, 2] * vz + t0
    w1 = g[1, 0] * vx + g[1, 1] * vy + g[1, 2] * vz + t1
    w2 = g[2, 0] * vx + g[2, 1] * vy + g[2, 2] * vz + t2
    e0 = p[0, 0] * w0 + p[0, 1] * w1 + p[0, 2] * w2 + aj[0]
    e1 = p[1, 0] * w0 + p[1, 1] * w1 + p[1, 2] * w2 + aj[1]
    e2 = p[2, 0] * w0 + p[2, 1] * w1 + p[2, 2] * w2 + aj[2]
    return np.sqrt(e0 * e0 + e1 * e1 + e2 * e2), w0, w1, w2, bpos


_bound = njit(_bound, inline=True)


def _finite_link(p_all, a_all, g):
    """Every entry of a link's Φ (n, 3, 3), a (n, 3) and pose translation finite."""
    acc = g[0, 3] + g[1, 3] + g[2, 3]
    for j in range(a_all.shape[0]):
        acc += a_all[j, 0] + a_all[j, 1] + a_all[j, 2]
        for r in range(3):
            acc += p_all[j, r, 0] + p_all[j, r, 1] + p_all[j, r, 2]
    # a sum is finite iff every term is (or it overflowed: not usable either)
    return np.isfinite(acc)


_finite_link = njit(_finite_link, inline=True)


def link_pass(
    phi,
    a,
    pose,
    sel,
    verts,
    feats,
    start,
    count,
    clu,
    cl_start,
    cl_count,
    vidx,
    rmax,
    bound_col,
    lim,
    check,
    jerk_col,
    position,
    origin,
    angular,
    bound,
    point,
    exceeded,
    margin,
    finite,
):
    """The pass of the module docstring on batched fields phi (B, L, n, 3, 3), a (B, L, n, 3),
    pose (B, L, 4, 4); geometry arrays of :func:`pack` indexed by model link; bound_col (n,):
    output column of each order's bound (−1: not bounded); lim (S,): jerk limit (inf: none),
    tested when ``check`` on output column ``jerk_col``.  Outputs (B, S, …) written in place;
    ``angular[b, i, 0]`` is ω, ``angular[b, i, 1]`` ω̇ (left as it is for n < 2)."""
    batch, n, ns = a.shape[0], a.shape[2], sel.shape[0]
    prev = np.full((ns, n), -1, np.int64)
    for b in range(batch):
        ok = True
        for i in range(ns):
            l = sel[i]
            g = pose[b, l]
            t0, t1, t2 = g[0, 3], g[1, 3], g[2, 3]
            position[b, i, 0], position[b, i, 1], position[b, i, 2] = t0, t1, t2
            live = _finite_link(phi[b, l], a[b, l], g)
            ok = ok and live
            for j in range(n):
                p, aj = phi[b, l, j], a[b, l, j]
                c0 = aj[0] + p[0, 0] * t0 + p[0, 1] * t1 + p[0, 2] * t2
                c1 = aj[1] + p[1, 0] * t0 + p[1, 1] * t1 + p[1, 2] * t2
                c2 = aj[2] + p[2, 0] * t0 + p[2, 1] * t1 + p[2, 2] * t2
                origin[b, i, j, 0], origin[b, i, j, 1], origin[b, i, j, 2] = c0, c1, c2
                ok = ok and np.isfinite(c0 + c1 + c2)
                if j < 2:  # ω = vee(Φ_1), ω̇ = vee(skew part of Φ_2)
                    w0 = 0.5 * (p[2, 1] - p[1, 2])
                    w1 = 0.5 * (p[0, 2] - p[2, 0])
                    w2 = 0.5 * (p[1, 0] - p[0, 1])
                    angular[b, i, j, 0], angular[b, i, j, 1], angular[b, i, j, 2] = w0, w1, w2
                col = bound_col[j]
                if col < 0:
                    continue
                k = count[l]
                if k == 0:  # no geometry: 0 at the link origin
                    val, x0, x1, x2 = 0.0, t0, t1, t2
                elif not live:
                    val, x0, x1, x2 = np.nan, t0, t1, t2
                else:
                    val, x0, x1, x2, pos = _bound(
                        p,
                        aj,
                        g,
                        c0,
                        c1,
                        c2,
                        verts,
                        feats,
                        clu,
                        cl_start[l],
                        cl_count[l],
                        start[l],
                        k,
                        vidx,
                        rmax[l],
                        prev[i, j],
                    )
                    prev[i, j] = pos
                bound[b, i, col] = val
                point[b, i, col, 0], point[b, i, col, 1], point[b, i, col, 2] = x0, x1, x2
                ok = ok and np.isfinite(val + x0 + x1 + x2)
            if check and jerk_col >= 0:
                mj = bound[b, i, jerk_col]
                exceeded[b, i] = mj > lim[i]
                margin[b, i] = lim[i] - mj
            else:
                exceeded[b, i] = False
                margin[b, i] = np.inf
        finite[b] = ok


if AVAILABLE:  # pragma: no cover - depends on the environment
    link_pass = njit(link_pass)


# ------------------------------------------------------------------------------ geometry packing
_PACKED: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def pack(geometry, size: int = CLUSTER_SIZE):
    """The kernel's geometry arrays for a prepared :class:`~hyperkin_ros.bounds.LinkGeometry`
    (cached per geometry object and cluster size): verts (3, V) and feats (9, V) link-frame
    vertices in cluster order, start/count (L,) per link into V, clusters (6, U) (centre x, y,
    z, radius, first vertex, vertex count), cl_start/cl_count (L,) per link into U, vidx (V,)
    each vertex's index within its link, rmax (L,) the largest vertex distance from the link
    origin (m)."""
    per_geometry = _PACKED.setdefault(geometry, {})
    hit = per_geometry.get(size)
    if hit is not None:
        return hit
    vs, idx, cl, cls, clc, rmax, starts, counts = [], [], [], [], [], [], [], []
    nv = 0
    for v in geometry.shapes.vertices:
        pts = np.zeros((0, 3)) if v is None else np.asarray(v, float)
        starts.append(nv)
        counts.append(len(pts))
        cls.append(len(cl))
        rmax.append(float(np.sqrt((pts**2).sum(axis=1)).max()) if len(pts) else 0.0)
        for group in _split(pts, size):
            centre = pts[group].mean(axis=0)
            rad = float(np.sqrt(((pts[group] - centre) ** 2).sum(axis=1)).max()) * (1 + 1e-12)
            cl.append([centre[0], centre[1], centre[2], rad, nv, len(group)])
            vs.append(pts[group])
            idx.append(group)
            nv += len(group)
        clc.append(len(cl) - cls[-1])
    verts = np.ascontiguousarray(np.concatenate(vs).T) if vs else np.zeros((3, 1))
    x, y, z = verts
    feats = np.ascontiguousarray(np.stack([x, y, z, x * x, y * y, z * z, x * y, x * z, y * z]))
    out = (
        verts,
        feats,
        np.array(starts, np.int64),
        np.array(counts, np.int64),
        np.ascontiguousarray(np.array(cl, float).T) if cl else np.zeros((6, 1)),
        np.array(cls, np.int64),
        np.array(clc, np.int64),
        np.concatenate(idx).astype(np.int64) if idx else np.zeros(1, np.int64),
        np.array(rmax, float),
    )
    per_geometry[size] = out  # (writable arrays: a read-only array is another numba signature)
    return out


def _split(pts, size: int):
    """Index groups of at most ``size`` points: recursive median split along the widest axis."""
    groups, todo = [], [np.arange(len(pts))] if len(pts) else []
    while todo:
        g = todo.pop()
        if len(g) <= size:
            groups.append(np.sort(g))
            continue
        ax = int(np.argmax(np.ptp(pts[g], axis=0)))
        o = g[np.argsort(pts[g, ax], kind="stable")]
        todo += [o[len(o) // 2 :], o[: len(o) // 2]]
    return groups
