"""A frozen copy of the branch-and-bound link pass of commit a539ba7 (hyperkin_ros/_link_kernel.py
before the vertex sweep), kept as the oracle of test/test_kernels.py: the sweep must give
bit-identical outputs.  Not used by the package.  (Its docstrings are the original ones.)

The compiled per-link pass of :mod:`hyperkin_ros.pipeline` (numba; ``HYPERKIN_FAST=0`` → none).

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
in the vertex features φ(v) = (x, y, z, x², y², z², xy, xz, yz); vertices are grouped in small
clusters, each with the box [φ̄ − r, φ̄ + r] of its vertices' features, so that form · φ(v) ≤
form · φ̄ + |form| · r for every vertex of the cluster (one vectorised loop gives every cluster's
bound).  The search starts from the previous sample's maximum (consecutive samples are close)
and skips a cluster whose bound cannot beat the best value so far (by more than any rounding:
the tolerance 1e-9 (|c| + ‖M‖_F rmax)² is orders of magnitude above the rounding of either
sum).  The result is the exhaustive maximum, ties to
the lowest vertex index; its value and point are then recomputed the way the numpy reference
computes them (world vertex first, then Φ_j w + a_j), so both paths agree to rounding
(test/test_pipeline.py).  A non-finite field gives a NaN bound at the link origin.

Speed (the bag analysis's largest stage): everything is written out in the one loop nest of
:func:`link_pass` — a numba helper taking array arguments, inlined or not, costs an atomic
reference-count increment and decrement per array per call (measured: 15 % of the pass), and
the indices are unsigned (:data:`_index`).
"""

from __future__ import annotations

import weakref

import numpy as np

from hyperkin_ros import _jit
from hyperkin_ros._jit import AVAILABLE, njit

CLUSTER_SIZE = 16
"""Vertices per cluster of the branch-and-bound search."""


_index = _jit.numba.uint64 if AVAILABLE else int
"""Unsigned array indices in the kernel: numba then skips the negative-index wraparound test
of every access (the vertex loops run about twice as fast)."""


def _finite_link(phi, a, pose, b, l):
    """Every entry of a link's Φ (n, 3, 3), a (n, 3) and pose translation finite."""
    acc = pose[b, l, 0, 3] + pose[b, l, 1, 3] + pose[b, l, 2, 3]
    for j in range(a.shape[2]):
        acc += a[b, l, j, 0] + a[b, l, j, 1] + a[b, l, j, 2]
        for r in range(3):
            acc += phi[b, l, j, r, 0] + phi[b, l, j, r, 1] + phi[b, l, j, r, 2]
    # a sum is finite iff every term is (or it overflowed: not usable either)
    return np.isfinite(acc)


_finite_link = njit(_finite_link)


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
    ub = np.empty(clu.shape[1])
    for b in range(batch):
        ok = True
        for i in range(ns):
            l = sel[i]
            t0, t1, t2 = pose[b, l, 0, 3], pose[b, l, 1, 3], pose[b, l, 2, 3]
            position[b, i, 0], position[b, i, 1], position[b, i, 2] = t0, t1, t2
            acc = t0 + t1 + t2  # every entry of the link's Φ, a and translation finite:
            for j in range(n):  # a sum is finite iff every term is (or it overflowed)
                acc += a[b, l, j, 0] + a[b, l, j, 1] + a[b, l, j, 2]
                for r in range(3):
                    acc += phi[b, l, j, r, 0] + phi[b, l, j, r, 1] + phi[b, l, j, r, 2]
            live = np.isfinite(acc)
            ok = ok and live
            for j in range(n):
                c0 = (
                    a[b, l, j, 0]
                    + phi[b, l, j, 0, 0] * t0
                    + phi[b, l, j, 0, 1] * t1
                    + phi[b, l, j, 0, 2] * t2
                )
                c1 = (
                    a[b, l, j, 1]
                    + phi[b, l, j, 1, 0] * t0
                    + phi[b, l, j, 1, 1] * t1
                    + phi[b, l, j, 1, 2] * t2
                )
                c2 = (
                    a[b, l, j, 2]
                    + phi[b, l, j, 2, 0] * t0
                    + phi[b, l, j, 2, 1] * t1
                    + phi[b, l, j, 2, 2] * t2
                )
                origin[b, i, j, 0], origin[b, i, j, 1], origin[b, i, j, 2] = c0, c1, c2
                ok = ok and np.isfinite(c0 + c1 + c2)
                if j < 2:  # ω = vee(Φ_1), ω̇ = vee(skew part of Φ_2)
                    w0 = 0.5 * (phi[b, l, j, 2, 1] - phi[b, l, j, 1, 2])
                    w1 = 0.5 * (phi[b, l, j, 0, 2] - phi[b, l, j, 2, 0])
                    w2 = 0.5 * (phi[b, l, j, 1, 0] - phi[b, l, j, 0, 1])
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
                    m00 = (
                        phi[b, l, j, 0, 0] * pose[b, l, 0, 0]
                        + phi[b, l, j, 0, 1] * pose[b, l, 1, 0]
                        + phi[b, l, j, 0, 2] * pose[b, l, 2, 0]
                    )
                    m01 = (
                        phi[b, l, j, 0, 0] * pose[b, l, 0, 1]
                        + phi[b, l, j, 0, 1] * pose[b, l, 1, 1]
                        + phi[b, l, j, 0, 2] * pose[b, l, 2, 1]
                    )
                    m02 = (
                        phi[b, l, j, 0, 0] * pose[b, l, 0, 2]
                        + phi[b, l, j, 0, 1] * pose[b, l, 1, 2]
                        + phi[b, l, j, 0, 2] * pose[b, l, 2, 2]
                    )
                    m10 = (
                        phi[b, l, j, 1, 0] * pose[b, l, 0, 0]
                        + phi[b, l, j, 1, 1] * pose[b, l, 1, 0]
                        + phi[b, l, j, 1, 2] * pose[b, l, 2, 0]
                    )
                    m11 = (
                        phi[b, l, j, 1, 0] * pose[b, l, 0, 1]
                        + phi[b, l, j, 1, 1] * pose[b, l, 1, 1]
                        + phi[b, l, j, 1, 2] * pose[b, l, 2, 1]
                    )
                    m12 = (
                        phi[b, l, j, 1, 0] * pose[b, l, 0, 2]
                        + phi[b, l, j, 1, 1] * pose[b, l, 1, 2]
                        + phi[b, l, j, 1, 2] * pose[b, l, 2, 2]
                    )
                    m20 = (
                        phi[b, l, j, 2, 0] * pose[b, l, 0, 0]
                        + phi[b, l, j, 2, 1] * pose[b, l, 1, 0]
                        + phi[b, l, j, 2, 2] * pose[b, l, 2, 0]
                    )
                    m21 = (
                        phi[b, l, j, 2, 0] * pose[b, l, 0, 1]
                        + phi[b, l, j, 2, 1] * pose[b, l, 1, 1]
                        + phi[b, l, j, 2, 2] * pose[b, l, 2, 1]
                    )
                    m22 = (
                        phi[b, l, j, 2, 0] * pose[b, l, 0, 2]
                        + phi[b, l, j, 2, 1] * pose[b, l, 1, 2]
                        + phi[b, l, j, 2, 2] * pose[b, l, 2, 2]
                    )
                    f0 = 2.0 * (m00 * c0 + m10 * c1 + m20 * c2)
                    f1 = 2.0 * (m01 * c0 + m11 * c1 + m21 * c2)
                    f2 = 2.0 * (m02 * c0 + m12 * c1 + m22 * c2)
                    q00 = m00 * m00 + m10 * m10 + m20 * m20
                    q11 = m01 * m01 + m11 * m11 + m21 * m21
                    q22 = m02 * m02 + m12 * m12 + m22 * m22
                    q01 = 2.0 * (m00 * m01 + m10 * m11 + m20 * m21)
                    q02 = 2.0 * (m00 * m02 + m10 * m12 + m20 * m22)
                    q12 = 2.0 * (m01 * m02 + m11 * m12 + m21 * m22)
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
                    sc = np.sqrt(cn2) + mf * rmax[l]
                    tol = 1e-9 * sc * sc
                    a0, a1, a2, a3, a4 = abs(f0), abs(f1), abs(f2), abs(q00), abs(q11)
                    a5, a6, a7, a8 = abs(q22), abs(q01), abs(q02), abs(q12)
                    for x in range(cl_count[l]):  # every cluster's bound: one vectorised loop
                        u = _index(cl_start[l] + x)
                        ub[x] = (
                            f0 * clu[0, u]
                            + f1 * clu[1, u]
                            + f2 * clu[2, u]
                            + q00 * clu[3, u]
                            + q11 * clu[4, u]
                            + q22 * clu[5, u]
                            + q01 * clu[6, u]
                            + q02 * clu[7, u]
                            + q12 * clu[8, u]
                        ) + (
                            a0 * clu[9, u]
                            + a1 * clu[10, u]
                            + a2 * clu[11, u]
                            + a3 * clu[12, u]
                            + a4 * clu[13, u]
                            + a5 * clu[14, u]
                            + a6 * clu[15, u]
                            + a7 * clu[16, u]
                            + a8 * clu[17, u]
                        )
                    best, bi, bpos = -np.inf, -1, -1
                    if (
                        prev[i, j] >= 0
                    ):  # the previous sample's maximum: usually (near) this one's, a strong start
                        v = _index(prev[i, j])
                        best = (
                            f0 * feats[0, v]
                            + f1 * feats[1, v]
                            + f2 * feats[2, v]
                            + q00 * feats[3, v]
                            + q11 * feats[4, v]
                            + q22 * feats[5, v]
                            + q01 * feats[6, v]
                            + q02 * feats[7, v]
                            + q12 * feats[8, v]
                        )
                        bi, bpos = vidx[v], prev[i, j]
                    for x in range(cl_count[l]):
                        if ub[x] < best - tol:
                            continue
                        u = _index(cl_start[l] + x)
                        v0 = int(clu[18, u])
                        for y in range(int(clu[19, u])):
                            v = _index(v0 + y)
                            val = (
                                f0 * feats[0, v]
                                + f1 * feats[1, v]
                                + f2 * feats[2, v]
                                + q00 * feats[3, v]
                                + q11 * feats[4, v]
                                + q22 * feats[5, v]
                                + q01 * feats[6, v]
                                + q02 * feats[7, v]
                                + q12 * feats[8, v]
                            )
                            if val > best or (val == best and vidx[v] < bi):
                                best, bi, bpos = val, vidx[v], v0 + y
                    if not np.isfinite(
                        best
                    ):  # overflow: the exhaustive search, no cluster bound trusted
                        best, bi, bpos = -np.inf, -1, -1
                        for v in range(start[l], start[l] + k):
                            val = (
                                f0 * feats[0, v]
                                + f1 * feats[1, v]
                                + f2 * feats[2, v]
                                + q00 * feats[3, v]
                                + q11 * feats[4, v]
                                + q22 * feats[5, v]
                                + q01 * feats[6, v]
                                + q02 * feats[7, v]
                                + q12 * feats[8, v]
                            )
                            if val > best or (val == best and vidx[v] < bi):
                                best, bi, bpos = val, vidx[v], v
                        if bpos < 0:
                            bpos = start[l]
                    vx, vy, vz = verts[0, bpos], verts[1, bpos], verts[2, bpos]
                    w0 = pose[b, l, 0, 0] * vx + pose[b, l, 0, 1] * vy + pose[b, l, 0, 2] * vz + t0
                    w1 = pose[b, l, 1, 0] * vx + pose[b, l, 1, 1] * vy + pose[b, l, 1, 2] * vz + t1
                    w2 = pose[b, l, 2, 0] * vx + pose[b, l, 2, 1] * vy + pose[b, l, 2, 2] * vz + t2
                    e0 = (
                        phi[b, l, j, 0, 0] * w0
                        + phi[b, l, j, 0, 1] * w1
                        + phi[b, l, j, 0, 2] * w2
                        + a[b, l, j, 0]
                    )
                    e1 = (
                        phi[b, l, j, 1, 0] * w0
                        + phi[b, l, j, 1, 1] * w1
                        + phi[b, l, j, 1, 2] * w2
                        + a[b, l, j, 1]
                    )
                    e2 = (
                        phi[b, l, j, 2, 0] * w0
                        + phi[b, l, j, 2, 1] * w1
                        + phi[b, l, j, 2, 2] * w2
                        + a[b, l, j, 2]
                    )
                    val, x0, x1, x2 = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2), w0, w1, w2
                    prev[i, j] = bpos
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
    vertices in cluster order, start/count (L,) per link into V, clusters (20, U) (rows 0–8: the
    centre φ̄ of the box of the cluster's vertex features, 9–17: its half widths r, 18: first
    vertex, 19: vertex count), cl_start/cl_count (L,) per link into U, vidx (V,)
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
            f = _features(pts[group])
            lo, hi = f.min(axis=1), f.max(axis=1)
            centre = 0.5 * lo + 0.5 * hi
            # half ranges covering [lo, hi] from the rounded centre, with a margin
            half = np.maximum(hi - centre, centre - lo) * (1 + 1e-12)
            cl.append([*centre, *half, nv, len(group)])
            vs.append(pts[group])
            idx.append(group)
            nv += len(group)
        clc.append(len(cl) - cls[-1])
    verts = np.ascontiguousarray(np.concatenate(vs).T) if vs else np.zeros((3, 1))
    feats = np.ascontiguousarray(_features(verts.T))
    out = (
        verts,
        feats,
        np.array(starts, np.int64),
        np.array(counts, np.int64),
        np.ascontiguousarray(np.array(cl, float).T) if cl else np.zeros((20, 1)),
        np.array(cls, np.int64),
        np.array(clc, np.int64),
        np.concatenate(idx).astype(np.int64) if idx else np.zeros(1, np.int64),
        np.array(rmax, float),
    )
    per_geometry[size] = out  # (writable arrays: a read-only array is another numba signature)
    return out


def _features(pts):
    """(9, k) vertex features x, y, z, x², y², z², xy, xz, yz of points (k, 3)."""
    x, y, z = np.asarray(pts, float).T
    return np.stack([x, y, z, x * x, y * y, z * z, x * y, x * z, y * z])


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
