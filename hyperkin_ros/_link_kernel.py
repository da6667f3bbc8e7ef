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

Vertex search.  With M = Φ_j R, |c + M v|² − |c|² = 2 (Mᵀc)·v + vᵀ(MᵀM)v is a linear form in
the vertex features φ(v) = (x, y, z, x², y², z², xy, xz, yz) (link frame, :func:`pack`).  Every
vertex of the link is evaluated, for every bounded order in one sweep (three forms per pass over
the features, rows contiguous: the loop vectorises); the maximum is taken on the order-preserving
integer keys of the values (an exact, vectorisable max: a float max loop is not without
fast-math), and its first vertex (the lowest index, numpy's argmax rule) by a second vectorised
pass.  No pruning and no state between samples: the result is the exhaustive maximum, bit for
bit what the branch-and-bound search of a539ba7 returned (test/test_kernels.py), and any split of
a batch gives the same numbers.  The value and point are then recomputed the way the numpy
reference computes them (world vertex first, then Φ_j w + a_j), so both paths agree to rounding
(test/test_pipeline.py).  A non-finite field gives a NaN bound at the link origin; values that
overflow (NaN or inf) take the scalar comparison search (NaN never wins; all NaN: the first
vertex).

Speed (the bag analysis's largest stage): everything is written out in the one loop nest of
:func:`link_pass` — a numba helper taking array arguments, inlined or not, costs an atomic
reference-count increment and decrement per array per call — and the indices are unsigned
(:data:`_index`).
"""

from __future__ import annotations

import weakref

import numpy as np

from . import _jit
from ._jit import AVAILABLE, njit

_index = _jit.numba.uint64 if AVAILABLE else int
"""Unsigned array indices in the kernel: numba then skips the negative-index wraparound test
of every access (the vertex loops run about twice as fast)."""


_KEY_MIN = -(2**63)
"""The smallest key (below every double's, NaNs with the sign bit set aside)."""


def _key_py(x):
    """The order-preserving int64 key of a double x: its bits i, i ^ ((i >> 63) & (2^63 − 1)) (a
    negative double's magnitude bits flipped): x < y ⟺ key(x) < key(y) for non-NaN doubles but
    −0 < +0; a NaN with the sign bit clear is above +inf, one with it set below −inf."""
    i = int(np.float64(x).view(np.int64))
    return i ^ ((i >> 63) & (2**63 - 1))


def _unkey_py(k):
    """The double of a key (the inverse of :func:`_key`)."""
    return float(np.int64(k ^ ((k >> 63) & (2**63 - 1))).view(np.float64))


def _key_codegen(to_key: bool):
    """LLVM of the key (bitcast, shift, and, xor) or its inverse: no memory, so it vectorises."""
    from llvmlite import ir

    i64 = ir.IntType(64)

    def codegen(context, builder, signature, args):
        i = builder.bitcast(args[0], i64) if to_key else args[0]
        i = builder.xor(i, builder.and_(builder.ashr(i, i64(63)), i64(2**63 - 1)))
        return i if to_key else builder.bitcast(i, ir.DoubleType())

    return codegen


if AVAILABLE:  # pragma: no cover - depends on the environment
    from numba.core import types as _types
    from numba.extending import intrinsic as _intrinsic

    @_intrinsic
    def _key(typingctx, x):
        if x != _types.float64:
            return None
        return _types.int64(_types.float64), _key_codegen(True)

    @_intrinsic
    def _unkey(typingctx, k):
        if k != _types.int64:
            return None
        return _types.float64(_types.int64), _key_codegen(False)

else:
    _key, _unkey = _key_py, _unkey_py


def link_pass(
    phi,
    a,
    pose,
    sel,
    verts,
    feats,
    start,
    count,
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
    pose (B, L, 4, 4); geometry arrays of :func:`pack` (verts, feats; start, count indexed by
    model link); bound_col (n,): output column of each order's bound (−1: not bounded); lim
    (S,): jerk limit (inf: none), tested when ``check`` on output column ``jerk_col``.  Outputs
    (B, S, …) written in place; ``angular[b, i, 0]`` is ω, ``angular[b, i, 1]`` ω̇ (left as it
    is for n < 2).  Each sample is independent of the others (no state carried between samples)."""
    batch, n, ns = a.shape[0], a.shape[2], sel.shape[0]
    nb = 0  # bounded orders, in increasing order: slot s is order ords[s]
    for j in range(n):
        if bound_col[j] >= 0:
            nb += 1
    ords = np.empty(nb, np.int64)
    nb = 0
    for j in range(n):
        if bound_col[j] >= 0:
            ords[nb] = j
            nb += 1
    kmax = 1
    for i in range(ns):
        kmax = max(kmax, count[sel[i]])
    slots = nb + 2  # (room for a group of three forms starting at any slot)
    coef = np.zeros((slots, 9))
    vals = np.zeros(slots * kmax)  # form values: slot s's at [s * kmax, s * kmax + count)
    tops = np.zeros(slots, np.int64)  # each slot's largest key
    ph0, ph1, ph2, ph3, ph4 = feats[0], feats[1], feats[2], feats[3], feats[4]
    ph5, ph6, ph7, ph8 = feats[5], feats[6], feats[7], feats[8]
    for bb in range(batch):
        b = _index(bb)
        ok = True
        for ii in range(ns):
            i = _index(ii)
            l = _index(sel[i])
            t0, t1, t2 = pose[b, l, 0, 3], pose[b, l, 1, 3], pose[b, l, 2, 3]
            position[b, i, 0], position[b, i, 1], position[b, i, 2] = t0, t1, t2
            acc = t0 + t1 + t2  # every entry of the link's Φ, a and translation finite:
            for jj in range(n):  # a sum is finite iff every term is (or it overflowed)
                j = _index(jj)
                acc += a[b, l, j, 0] + a[b, l, j, 1] + a[b, l, j, 2]
                for r in range(3):
                    acc += phi[b, l, j, r, 0] + phi[b, l, j, r, 1] + phi[b, l, j, r, 2]
            live = np.isfinite(acc)
            ok = ok and live
            k = count[l]
            s0 = _index(start[l])
            for jj in range(n):
                j = _index(jj)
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
                if jj < 2:  # ω = vee(Φ_1), ω̇ = vee(skew part of Φ_2)
                    w0 = 0.5 * (phi[b, l, j, 2, 1] - phi[b, l, j, 1, 2])
                    w1 = 0.5 * (phi[b, l, j, 0, 2] - phi[b, l, j, 2, 0])
                    w2 = 0.5 * (phi[b, l, j, 1, 0] - phi[b, l, j, 0, 1])
                    angular[b, i, j, 0], angular[b, i, j, 1], angular[b, i, j, 2] = w0, w1, w2
            if k == 0 or not live or nb == 0:  # no vertex search: no geometry, or non-finite
                for s in range(nb):
                    col = _index(bound_col[ords[s]])
                    val = 0.0 if k == 0 else np.nan  # no geometry: 0 at the link origin
                    bound[b, i, col] = val
                    point[b, i, col, 0], point[b, i, col, 1], point[b, i, col, 2] = t0, t1, t2
                    ok = ok and (k == 0)
            else:
                # the forms: |c + M v|² − |c|² = f · (x, y, z) + q · (x², y², z², xy, xz, yz)
                r00, r01, r02 = pose[b, l, 0, 0], pose[b, l, 0, 1], pose[b, l, 0, 2]
                r10, r11, r12 = pose[b, l, 1, 0], pose[b, l, 1, 1], pose[b, l, 1, 2]
                r20, r21, r22 = pose[b, l, 2, 0], pose[b, l, 2, 1], pose[b, l, 2, 2]
                for s in range(nb):
                    j = _index(ords[s])
                    p00, p01, p02 = phi[b, l, j, 0, 0], phi[b, l, j, 0, 1], phi[b, l, j, 0, 2]
                    p10, p11, p12 = phi[b, l, j, 1, 0], phi[b, l, j, 1, 1], phi[b, l, j, 1, 2]
                    p20, p21, p22 = phi[b, l, j, 2, 0], phi[b, l, j, 2, 1], phi[b, l, j, 2, 2]
                    c0, c1, c2 = origin[b, i, j, 0], origin[b, i, j, 1], origin[b, i, j, 2]
                    m00 = p00 * r00 + p01 * r10 + p02 * r20
                    m01 = p00 * r01 + p01 * r11 + p02 * r21
                    m02 = p00 * r02 + p01 * r12 + p02 * r22
                    m10 = p10 * r00 + p11 * r10 + p12 * r20
                    m11 = p10 * r01 + p11 * r11 + p12 * r21
                    m12 = p10 * r02 + p11 * r12 + p12 * r22
                    m20 = p20 * r00 + p21 * r10 + p22 * r20
                    m21 = p20 * r01 + p21 * r11 + p22 * r21
                    m22 = p20 * r02 + p21 * r12 + p22 * r22
                    u = _index(s)
                    coef[u, 0] = 2.0 * (m00 * c0 + m10 * c1 + m20 * c2)
                    coef[u, 1] = 2.0 * (m01 * c0 + m11 * c1 + m21 * c2)
                    coef[u, 2] = 2.0 * (m02 * c0 + m12 * c1 + m22 * c2)
                    coef[u, 3] = m00 * m00 + m10 * m10 + m20 * m20
                    coef[u, 4] = m01 * m01 + m11 * m11 + m21 * m21
                    coef[u, 5] = m02 * m02 + m12 * m12 + m22 * m22
                    coef[u, 6] = 2.0 * (m00 * m01 + m10 * m11 + m20 * m21)
                    coef[u, 7] = 2.0 * (m00 * m02 + m10 * m12 + m20 * m22)
                    coef[u, 8] = 2.0 * (m01 * m02 + m11 * m12 + m21 * m22)
                # every vertex's form values, three orders per sweep (features loaded once)
                for g in range(0, nb, 3):
                    u = _index(g)
                    a0, a1, a2 = coef[u, 0], coef[u, 1], coef[u, 2]
                    a3, a4, a5 = coef[u, 3], coef[u, 4], coef[u, 5]
                    a6, a7, a8 = coef[u, 6], coef[u, 7], coef[u, 8]
                    u += 1
                    b0, b1, b2 = coef[u, 0], coef[u, 1], coef[u, 2]
                    b3, b4, b5 = coef[u, 3], coef[u, 4], coef[u, 5]
                    b6, b7, b8 = coef[u, 6], coef[u, 7], coef[u, 8]
                    u += 1
                    d0, d1, d2 = coef[u, 0], coef[u, 1], coef[u, 2]
                    d3, d4, d5 = coef[u, 3], coef[u, 4], coef[u, 5]
                    d6, d7, d8 = coef[u, 6], coef[u, 7], coef[u, 8]
                    oa = _index(g * kmax)
                    ob = oa + _index(kmax)
                    od = ob + _index(kmax)
                    ta = tb = td = _KEY_MIN
                    for yy in range(k):
                        y = _index(yy)
                        v = s0 + y
                        x0, x1, x2, x3, x4 = ph0[v], ph1[v], ph2[v], ph3[v], ph4[v]
                        x5, x6, x7, x8 = ph5[v], ph6[v], ph7[v], ph8[v]
                        va = (
                            a0 * x0
                            + a1 * x1
                            + a2 * x2
                            + a3 * x3
                            + a4 * x4
                            + a5 * x5
                            + a6 * x6
                            + a7 * x7
                            + a8 * x8
                        )
                        vb = (
                            b0 * x0
                            + b1 * x1
                            + b2 * x2
                            + b3 * x3
                            + b4 * x4
                            + b5 * x5
                            + b6 * x6
                            + b7 * x7
                            + b8 * x8
                        )
                        vd = (
                            d0 * x0
                            + d1 * x1
                            + d2 * x2
                            + d3 * x3
                            + d4 * x4
                            + d5 * x5
                            + d6 * x6
                            + d7 * x7
                            + d8 * x8
                        )
                        vals[oa + y], vals[ob + y], vals[od + y] = va, vb, vd
                        ta, tb, td = max(ta, _key(va)), max(tb, _key(vb)), max(td, _key(vd))
                    tops[u - 2], tops[u - 1], tops[u] = ta, tb, td
                for s in range(nb):
                    o = _index(s * kmax)
                    best = _unkey(tops[_index(s)])  # the maximum, exact
                    if np.isfinite(best):  # its first vertex (±0 equal, as the comparison)
                        y = k
                        for yy in range(k):
                            y = min(y, yy if vals[o + _index(yy)] == best else k)
                    else:  # overflow or NaN: the comparisons of the scalar search
                        best, y = -np.inf, -1
                        for yy in range(k):
                            val = vals[o + _index(yy)]
                            if val > best:
                                best, y = val, yy
                        y = max(y, 0)
                    v = s0 + _index(y)
                    j = _index(ords[s])
                    vx, vy, vz = verts[0, v], verts[1, v], verts[2, v]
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
                    val = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
                    col = _index(bound_col[j])
                    bound[b, i, col] = val
                    point[b, i, col, 0], point[b, i, col, 1], point[b, i, col, 2] = w0, w1, w2
                    ok = ok and np.isfinite(val + w0 + w1 + w2)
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


def pack(geometry):
    """The kernel's geometry arrays for a prepared :class:`~hyperkin_ros.bounds.LinkGeometry`
    (cached per geometry object): verts (3, V) and feats (9, V) link-frame vertices (m, m²),
    each link's in its own order (the order of ``geometry.shapes.vertices``, so that the first
    maximum is the lowest vertex index, as numpy's argmax), and start/count (L,) per model link
    into V."""
    hit = _PACKED.get(geometry)
    if hit is not None:
        return hit
    vs, starts, counts = [], [], []
    nv = 0
    for v in geometry.shapes.vertices:
        pts = np.zeros((0, 3)) if v is None else np.asarray(v, float)
        starts.append(nv)
        counts.append(len(pts))
        vs.append(pts)
        nv += len(pts)
    verts = np.ascontiguousarray(np.concatenate(vs).T) if nv else np.zeros((3, 1))
    feats = np.ascontiguousarray(_features(verts.T))
    out = (verts, feats, np.array(starts, np.int64), np.array(counts, np.int64))
    _PACKED[geometry] = out  # (writable arrays: a read-only array is another numba signature)
    return out


def _features(pts):
    """(9, k) vertex features x, y, z, x², y², z², xy, xz, yz of points (k, 3)."""
    x, y, z = np.asarray(pts, float).T
    return np.stack([x, y, z, x * x, y * y, z * z, x * y, x * z, y * z])
