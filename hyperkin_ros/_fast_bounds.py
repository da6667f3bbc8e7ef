"""Optional compiled (numba) kernels for the per-link field bounds of :mod:`hyperkin_ros.bounds`.

Used when numba is importable and ``HYPERKIN_FAST`` is not ``0``: by
:func:`hyperkin_ros.bounds.field_bounds` (single samples and batches, any subset of
orders), by the node through it and through its JointJet fast path (``_jet_inputs``,
``_jet_outputs``: CDR bytes in, CDR bytes out), and by the bag analysis
(:mod:`hyperkin_ros.bag`, which also has the fused kernels below).  The numpy path of ``field_bounds`` stays the
reference: test/test_bounds.py and test/test_bag.py check that they agree (bounds to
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

import weakref

import numpy as np

from ._fast import AVAILABLE, numba  # one numba import guard (and HYPERKIN_FAST switch) for both kernels


def _phi_r(p, g):
    """The nine entries (row-major) of M = Φ_j R, R the rotation block of the pose g."""
    return (p[0, 0] * g[0, 0] + p[0, 1] * g[1, 0] + p[0, 2] * g[2, 0],
            p[0, 0] * g[0, 1] + p[0, 1] * g[1, 1] + p[0, 2] * g[2, 1],
            p[0, 0] * g[0, 2] + p[0, 1] * g[1, 2] + p[0, 2] * g[2, 2],
            p[1, 0] * g[0, 0] + p[1, 1] * g[1, 0] + p[1, 2] * g[2, 0],
            p[1, 0] * g[0, 1] + p[1, 1] * g[1, 1] + p[1, 2] * g[2, 1],
            p[1, 0] * g[0, 2] + p[1, 1] * g[1, 2] + p[1, 2] * g[2, 2],
            p[2, 0] * g[0, 0] + p[2, 1] * g[1, 0] + p[2, 2] * g[2, 0],
            p[2, 0] * g[0, 1] + p[2, 1] * g[1, 1] + p[2, 2] * g[2, 1],
            p[2, 0] * g[0, 2] + p[2, 1] * g[1, 2] + p[2, 2] * g[2, 2])


if AVAILABLE:  # pragma: no cover - compiled helper, inlined into the kernels below
    _phi_r = numba.njit(inline="always", cache=True)(_phi_r)


def _link_bound(p, aj, g, c0, c1, c2, verts, s0, k, sq):
    """max |a_j + Φ_j w| over the k link-frame vertices verts[:, s0:s0 + k] placed by the pose g,
    with c = a_j + Φ_j t the field at the link origin: (norm, world point).  The vertex is searched
    with |c + M v|² (M = Φ_j R); its value and point are then recomputed the way the numpy path
    computes them (world vertex first, then Φ_j w + a_j).  No geometry (k = 0): 0 at the origin;
    a NaN value anywhere gives a NaN bound (as numpy's argmax)."""
    t0, t1, t2 = g[0, 3], g[1, 3], g[2, 3]
    if k == 0:
        return 0.0, t0, t1, t2
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = _phi_r(p, g)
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
    nan = best != best
    for i in range(k):
        if sq[i] != sq[i]:
            nan = True
    vx, vy, vz = verts[0, s0 + bi], verts[1, s0 + bi], verts[2, s0 + bi]
    w0 = g[0, 0] * vx + g[0, 1] * vy + g[0, 2] * vz + t0
    w1 = g[1, 0] * vx + g[1, 1] * vy + g[1, 2] * vz + t1
    w2 = g[2, 0] * vx + g[2, 1] * vy + g[2, 2] * vz + t2
    e0 = p[0, 0] * w0 + p[0, 1] * w1 + p[0, 2] * w2 + aj[0]
    e1 = p[1, 0] * w0 + p[1, 1] * w1 + p[1, 2] * w2 + aj[1]
    e2 = p[2, 0] * w0 + p[2, 1] * w1 + p[2, 2] * w2 + aj[2]
    return (np.nan if nan else np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)), w0, w1, w2


def _origin_field(p, aj, g):
    """a_j + Φ_j t, the field at the link origin t (the translation of the pose g)."""
    t0, t1, t2 = g[0, 3], g[1, 3], g[2, 3]
    return (aj[0] + p[0, 0] * t0 + p[0, 1] * t1 + p[0, 2] * t2,
            aj[1] + p[1, 0] * t0 + p[1, 1] * t1 + p[1, 2] * t2,
            aj[2] + p[2, 0] * t0 + p[2, 1] * t1 + p[2, 2] * t2)


def _scratch(count):
    """Room for the squared values of the largest vertex set (at least one)."""
    kmax = 1
    for i in range(count.shape[0]):
        if count[i] > kmax:
            kmax = count[i]
    return np.empty(kmax)


if AVAILABLE:  # pragma: no cover - compiled helpers, inlined into the kernels below
    _scratch = numba.njit(inline="always", cache=True)(_scratch)
    _link_bound = numba.njit(inline="always", cache=True)(_link_bound)
    _origin_field = numba.njit(inline="always", cache=True)(_origin_field)


def _kernel(phi, a, pose, verts, start, count, ords, norm, point, origin):
    # ords: 0-based order indices into phi/a (axis 2); outputs have len(ords) orders
    batch, nl = a.shape[0], a.shape[1]
    sq = _scratch(count)
    for b in range(batch):
        for l in range(nl):
            g = pose[b, l]
            s0, k = start[l], count[l]
            for j in range(ords.shape[0]):  # output column j is order ords[j] + 1
                p, aj = phi[b, l, ords[j]], a[b, l, ords[j]]
                c0, c1, c2 = _origin_field(p, aj, g)
                origin[b, l, j, 0] = c0
                origin[b, l, j, 1] = c1
                origin[b, l, j, 2] = c2
                nrm, w0, w1, w2 = _link_bound(p, aj, g, c0, c1, c2, verts, s0, k, sq)
                norm[b, l, j] = nrm
                point[b, l, j, 0] = w0
                point[b, l, j, 1] = w1
                point[b, l, j, 2] = w2


def _node_kernel(phi, a, pose, verts, start, count, sel, m, norm, point, origin, t, wd, good):
    """What the node publishes of each sample b, for the selected links sel (indices into L; start and
    count are per selected link): bounds of orders 1..m (as _kernel: the same numbers and points),
    the field at the link origin for every order, the link origins t, ω = vee(Φ_1) and ω̇ = vee(Φ_2)
    (wd[..., 0, :] and wd[..., 1, :] when n >= 2), and good[b]: all of it and Φ, a finite."""
    batch, n, ns = a.shape[0], a.shape[2], sel.shape[0]
    sq = _scratch(count)
    for b in range(batch):
        ok = True
        for i in range(ns):
            l = sel[i]
            g = pose[b, l]
            t[b, i, 0], t[b, i, 1], t[b, i, 2] = g[0, 3], g[1, 3], g[2, 3]
            for j in range(n):
                p, aj = phi[b, l, j], a[b, l, j]
                c0, c1, c2 = _origin_field(p, aj, g)
                origin[b, i, j, 0] = c0
                origin[b, i, j, 1] = c1
                origin[b, i, j, 2] = c2
                acc = c0 + c1 + c2 + aj[0] + aj[1] + aj[2]  # finite iff every term is (or overflow)
                for r in range(3):
                    acc += p[r, 0] + p[r, 1] + p[r, 2]
                if j < m:
                    nrm, w0, w1, w2 = _link_bound(p, aj, g, c0, c1, c2, verts, start[i], count[i], sq)
                    norm[b, i, j] = nrm
                    point[b, i, j, 0] = w0
                    point[b, i, j, 1] = w1
                    point[b, i, j, 2] = w2
                    acc += nrm + w0 + w1 + w2
                if j < 2:  # vee(Φ_j) = 0.5 (Φ[i, j] - Φ[j, i]) for (i, j) = (2, 1), (0, 2), (1, 0)
                    wd[b, i, j, 0] = 0.5 * (p[2, 1] - p[1, 2])
                    wd[b, i, j, 1] = 0.5 * (p[0, 2] - p[2, 0])
                    wd[b, i, j, 2] = 0.5 * (p[1, 0] - p[0, 1])
                    acc += wd[b, i, j, 0] + wd[b, i, j, 1] + wd[b, i, j, 2]
                if not np.isfinite(acc):
                    ok = False
            ok = ok and np.isfinite(g[0, 3] + g[1, 3] + g[2, 3])
        good[b] = ok


if AVAILABLE:  # pragma: no cover - depends on the environment
    _compiled = numba.njit(cache=True, fastmath=False, nogil=True)(_kernel)
    _node_compiled = numba.njit(cache=True, fastmath=False, nogil=True)(_node_kernel)
else:  # pragma: no cover
    _compiled = _node_compiled = None


_PACKED: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()  # per LinkGeometry (immutable, per model)


def pack_geometry(geometry):
    """(vertices (3, V) link frame, start (L,), count (L,)) of a prepared LinkGeometry (cached)."""
    hit = _PACKED.get(geometry)
    if hit is not None:
        return hit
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
    _PACKED[geometry] = out  # (writable: a read-only array would be another numba signature)
    return out


def bounds(fields, geometry, n_orders: int):
    """(norm (B, L, n_orders), point (B, L, n_orders, 3), origin (B, L, n_orders, 3)) for orders 1..n_orders.

    ``origin`` is the field a_j + Φ_j t at every link origin t.
    """
    phi, a, pose = (np.ascontiguousarray(x, dtype=float) for x in (fields.phi, fields.a, fields.pose))
    if a.ndim != 4 or not 1 <= n_orders <= a.shape[2]:
        raise ValueError("bounds kernel needs batched fields with at least n_orders orders")
    return _run(phi, a, pose, geometry, _arange(n_orders))


def _run(phi, a, pose, geometry, ords):
    """The kernel on batched float64 fields for the orders ``ords``: (norm, point, origin)."""
    b, nl, m = a.shape[0], a.shape[1], ords.shape[0]
    verts, start, count = pack_geometry(geometry)
    norm = np.empty((b, nl, m))
    point = np.empty((b, nl, m, 3))
    origin = np.empty((b, nl, m, 3))
    _compiled(phi, a, pose, verts, start, count, ords, norm, point, origin)
    return norm, point, origin


_ARANGE: dict[int, np.ndarray] = {}


def _arange(n: int) -> np.ndarray:
    r = _ARANGE.get(n)
    if r is None:
        r = _ARANGE[n] = np.arange(n, dtype=np.int64)
    return r


def field_bounds(phi, a, pose, geometry, ords):
    """(norm (B, L, m), point (B, L, m, 3)) of the orders ``ords`` (0-based int64 indices, length m)
    of batched float64 fields: what :func:`hyperkin_ros.bounds.field_bounds` returns, computed by
    the compiled kernel (its default path when numba is available)."""
    norm, point, _ = _run(phi, a, pose, geometry, ords)
    return norm, point


def node_outputs(phi, a, pose, verts, start, count, sel, m: int):
    """:func:`_node_kernel` on batched float64 fields (B, L, n, ...) for the selected links ``sel``
    (int64, with ``start``/``count`` of those links into ``verts``): (norm (B, S, m), point (B, S, m, 3),
    origin (B, S, n, 3), t (B, S, 3), wd (B, S, 2, 3), good (B,))."""
    b, n, ns = a.shape[0], a.shape[2], sel.shape[0]
    norm = np.empty((b, ns, m))
    point = np.empty((b, ns, m, 3))
    origin = np.empty((b, ns, n, 3))
    t = np.empty((b, ns, 3))
    wd = np.zeros((b, ns, 2, 3))
    good = np.empty(b, np.bool_)
    _node_compiled(phi, a, pose, verts, start, count, sel, m, norm, point, origin, t, wd, good)
    return norm, point, origin, t, wd, good


# ------------------------------------------------------------------------------ the node's steady state
def _jet_inputs(u8, idx, vals, d, gather, q, dq):
    """A JointJet's CDR bytes u8 of the fast path's layout (u8[idx] == vals: frame id, names, array
    lengths)? Then its jet, d[gather] (d: the message's doubles), is copied into q (1, dof) and
    dq (1, n, dof) in model order and True returned; else False (nothing written)."""
    for i in range(idx.shape[0]):
        if u8[idx[i]] != vals[i]:
            return False
    dof, n = q.shape[1], dq.shape[1]
    for c in range(dof):
        q[0, c] = d[gather[c]]
    for j in range(n):
        for c in range(dof):
            dq[0, j, c] = d[gather[(j + 1) * dof + c]]
    return True


def _jet_outputs(d, fin, phi, a, pose, verts, start, count, sel, m, lim, lim_pub, check,
                 fv, fslots, bv, bslots, u8f, est_at, u8b, bflags, norm, point, origin, t, wd, good, dbl_max):
    """One JointJet sample, from its fields to both outputs' CDR (the node's fast path, see
    hyperkin_ros.node._FastJet): every input double d[fin] finite, :func:`_node_kernel` on the
    fields (batch of one), the jerk limit test, then the MotionFieldArray doubles into fv at fslots
    (per selected link: Φ 9n, a 3n, linear v/a/j at the origin (-1: slot not written), ω, ω̇) and
    the JerkBoundArray doubles into bv at bslots (jerk bound, point, limit, margin, speed bound,
    acceleration bound) with its bools (u8b[bflags]: exceeded per link, any) and ``estimated``
    (u8f[est_at]) cleared.  Same numbers as InputHandler._compute + RawOutputBuilder.
    Returns 0 if an input or output is not finite (nothing usable written), 1 if written, 2 if
    written and some link exceeds its limit."""
    for i in range(fin.shape[0]):
        if not np.isfinite(d[fin[i]]):
            return 0
    _node_compiled(phi, a, pose, verts, start, count, sel, m, norm, point, origin, t, wd, good)
    if not good[0]:
        return 0
    n, ns = a.shape[2], sel.shape[0]
    anyx = False
    for i in range(ns):
        l = sel[i]
        row = fslots[i]
        c = 0
        for j in range(n):
            for r in range(3):
                for cc in range(3):
                    fv[row[c]] = phi[0, l, j, r, cc]
                    c += 1
        for j in range(n):
            for r in range(3):
                fv[row[c]] = a[0, l, j, r]
                c += 1
        for j in range(3):
            for r in range(3):
                if row[c] >= 0:
                    fv[row[c]] = origin[0, i, j, r]
                c += 1
        for j in range(2):
            for r in range(3):
                fv[row[c]] = wd[0, i, j, r]
                c += 1
        if n >= 3:
            mj, p0, p1, p2 = norm[0, i, 2], point[0, i, 2, 0], point[0, i, 2, 1], point[0, i, 2, 2]
        else:  # no jerk field: 0 at the link origin
            mj, p0, p1, p2 = 0.0, t[0, i, 0], t[0, i, 1], t[0, i, 2]
        if check and n >= 3:  # equal is not exceeded (bounds.check_limits)
            margin, exc, lp = lim[i] - mj, mj > lim[i], lim_pub[i]
        else:
            margin, exc, lp = np.inf, False, 0.0
        if not np.isfinite(margin):
            margin = dbl_max if margin > 0 else -dbl_max
        row = bslots[i]
        bv[row[0]] = mj
        bv[row[1]] = p0
        bv[row[2]] = p1
        bv[row[3]] = p2
        bv[row[4]] = lp
        bv[row[5]] = margin
        bv[row[6]] = norm[0, i, 0]
        bv[row[7]] = norm[0, i, 1] if m >= 2 else 0.0
        u8b[bflags[i]] = 1 if exc else 0
        anyx = anyx or exc
    u8b[bflags[ns]] = 1 if anyx else 0
    u8f[est_at] = 0
    return 2 if anyx else 1


if AVAILABLE:  # pragma: no cover - depends on the environment
    _jet_inputs_c = numba.njit(cache=True, fastmath=False, nogil=True)(_jet_inputs)
    _jet_outputs_c = numba.njit(cache=True, fastmath=False, nogil=True)(_jet_outputs)
else:  # pragma: no cover
    _jet_inputs_c = _jet_outputs_c = None


# ------------------------------------------------------------------------------ bag analysis kernels
# (hyperkin_ros.bag): bounds of the selected links with the finite checks and the jerk limit check folded
# in, and the output messages (MotionFieldArray / JerkBoundArray CDR inside MCAP Message records) written
# straight into the chunk buffer.  Same numbers as the generic path (test/test_bag.py checks the bytes).
def _analyse(phi, a, pose, verts, feats, start, count, sel, n_orders, limits, check_jerk,
             speed, acc, jerk, point, origin, exceeded, margin, good, clu, cl_start, cl_count, vidx, rmax):
    """Per sample b and selected link i (link sel[i]): speed/acc/jerk bounds (0 above n_orders), the point
    of the jerk bound (the link origin below order 3), the field at the link origin per order, exceeded /
    margin of the jerk limit, and good[b]: every Φ, origin, bound and point finite."""
    batch, n = a.shape[0], a.shape[2]
    ns = sel.shape[0]
    prev = np.full((ns, 3), -1, np.int64)  # per link and order: storage position of the last maximum
    nrm = np.empty(3)
    for b in range(batch):
        ok = True
        for ii in range(ns):
            l = sel[ii]
            g = pose[b, l]
            t0, t1, t2 = g[0, 3], g[1, 3], g[2, 3]
            s0, k = start[l], count[l]
            for j in range(n):
                for r in range(3):
                    for c in range(3):
                        if not np.isfinite(phi[b, l, j, r, c]):
                            ok = False
            nrm[0] = 0.0
            nrm[1] = 0.0
            nrm[2] = 0.0
            pj0, pj1, pj2 = t0, t1, t2
            for j in range(n_orders):
                p = phi[b, l, j]
                c0, c1, c2 = _origin_field(p, a[b, l, j], g)
                origin[b, ii, j, 0] = c0
                origin[b, ii, j, 1] = c1
                origin[b, ii, j, 2] = c2
                if not (np.isfinite(c0) and np.isfinite(c1) and np.isfinite(c2)):
                    ok = False
                if k == 0:  # no geometry: bound 0 at the link origin
                    continue
                m00, m01, m02, m10, m11, m12, m20, m21, m22 = _phi_r(p, g)
                # search |c + M v|^2 - |c|^2 = 2 (M^T c).v + v^T (M^T M) v (no cancellation against |c|^2)
                b0 = 2.0 * (m00 * c0 + m10 * c1 + m20 * c2)
                b1 = 2.0 * (m01 * c0 + m11 * c1 + m21 * c2)
                b2 = 2.0 * (m02 * c0 + m12 * c1 + m22 * c2)
                q00 = m00 * m00 + m10 * m10 + m20 * m20
                q11 = m01 * m01 + m11 * m11 + m21 * m21
                q22 = m02 * m02 + m12 * m12 + m22 * m22
                q01 = 2.0 * (m00 * m01 + m10 * m11 + m20 * m21)
                q02 = 2.0 * (m00 * m02 + m10 * m12 + m20 * m22)
                q12 = 2.0 * (m01 * m02 + m11 * m12 + m21 * m22)
                # branch and bound over vertex clusters (centre x̄, radius ρ): |c + M v| <= |c + M x̄| + |M|_F ρ.
                # A cluster whose bound is below the best value so far by more than any rounding is skipped,
                # so the result is the exhaustive one: the largest value, ties to the lowest vertex index —
                # whatever the batch, the start or the visiting order.
                mf = np.sqrt(m00 * m00 + m01 * m01 + m02 * m02 + m10 * m10 + m11 * m11 + m12 * m12
                             + m20 * m20 + m21 * m21 + m22 * m22)
                cn2 = c0 * c0 + c1 * c1 + c2 * c2
                u0, nu = cl_start[l], cl_count[l]
                sc = np.sqrt(cn2) + mf * rmax[l]
                tol = 1e-9 * sc * sc
                best, bi, bpos = -np.inf, -1, -1
                pv = prev[ii, j]  # the previous sample's maximum: usually (near) this one's, a strong start
                if pv >= 0:
                    best = (b0 * feats[0, pv] + b1 * feats[1, pv] + b2 * feats[2, pv] + q00 * feats[3, pv]
                            + q11 * feats[4, pv] + q22 * feats[5, pv] + q01 * feats[6, pv] + q02 * feats[7, pv]
                            + q12 * feats[8, pv])
                    bi, bpos = vidx[pv], pv
                if not np.isfinite(best):
                    best, bi, bpos = -np.inf, -1, -1
                for u in range(u0, u0 + nu):
                    x0 = c0 + m00 * clu[0, u] + m01 * clu[1, u] + m02 * clu[2, u]
                    x1 = c1 + m10 * clu[0, u] + m11 * clu[1, u] + m12 * clu[2, u]
                    x2 = c2 + m20 * clu[0, u] + m21 * clu[1, u] + m22 * clu[2, u]
                    ub = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2) + mf * clu[3, u]
                    if ub * ub - cn2 < best - tol:
                        continue
                    for v in range(int(clu[4, u]), int(clu[4, u]) + int(clu[5, u])):
                        val = (b0 * feats[0, v] + b1 * feats[1, v] + b2 * feats[2, v] + q00 * feats[3, v]
                               + q11 * feats[4, v] + q22 * feats[5, v] + q01 * feats[6, v] + q02 * feats[7, v]
                               + q12 * feats[8, v])
                        if val > best or (val == best and vidx[v] < bi):
                            best, bi, bpos = val, vidx[v], v
                if not np.isfinite(best):  # overflow / NaN: the exhaustive search, no bound trusted
                    best, bi, bpos = -np.inf, -1, -1
                    for v in range(s0, s0 + k):
                        val = (b0 * feats[0, v] + b1 * feats[1, v] + b2 * feats[2, v] + q00 * feats[3, v]
                               + q11 * feats[4, v] + q22 * feats[5, v] + q01 * feats[6, v] + q02 * feats[7, v]
                               + q12 * feats[8, v])
                        if val > best or (val == best and vidx[v] < bi):
                            best, bi, bpos = val, vidx[v], v
                    if bpos < 0:  # all NaN: the link's first vertex
                        for v in range(s0, s0 + k):
                            if vidx[v] == 0:
                                bpos = v
                prev[ii, j] = bpos
                # value and world point recomputed as the numpy path does (world vertex, then Φ w + a)
                vx, vy, vz = verts[0, bpos], verts[1, bpos], verts[2, bpos]
                w0 = g[0, 0] * vx + g[0, 1] * vy + g[0, 2] * vz + t0
                w1 = g[1, 0] * vx + g[1, 1] * vy + g[1, 2] * vz + t1
                w2 = g[2, 0] * vx + g[2, 1] * vy + g[2, 2] * vz + t2
                e0 = p[0, 0] * w0 + p[0, 1] * w1 + p[0, 2] * w2 + a[b, l, j, 0]
                e1 = p[1, 0] * w0 + p[1, 1] * w1 + p[1, 2] * w2 + a[b, l, j, 1]
                e2 = p[2, 0] * w0 + p[2, 1] * w1 + p[2, 2] * w2 + a[b, l, j, 2]
                nrm[j] = np.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
                if j == 2:
                    pj0, pj1, pj2 = w0, w1, w2
            speed[b, ii] = nrm[0]
            acc[b, ii] = nrm[1]
            jerk[b, ii] = nrm[2]
            point[b, ii, 0] = pj0
            point[b, ii, 1] = pj1
            point[b, ii, 2] = pj2
            if not (np.isfinite(nrm[0]) and np.isfinite(nrm[1]) and np.isfinite(nrm[2])
                    and np.isfinite(pj0) and np.isfinite(pj1) and np.isfinite(pj2)):
                ok = False
            lim = limits[ii]
            if check_jerk:
                exceeded[b, ii] = nrm[2] > lim
                margin[b, ii] = lim - nrm[2]
            else:
                exceeded[b, ii] = False
                margin[b, ii] = np.inf
        good[b] = ok


def _put_u32(rows, r, pos, v):
    rows[r, pos] = v & 0xFF
    rows[r, pos + 1] = (v >> 8) & 0xFF
    rows[r, pos + 2] = (v >> 16) & 0xFF
    rows[r, pos + 3] = (v >> 24) & 0xFF


def _records(rows, col, hdr, raw, runs, logt, stamps):
    """MCAP Message record headers (opcode .. publish time), the message's fixed bytes (``runs`` of the
    template ``raw``: everything no value, bool or the stamp covers) and the stamp."""
    k, nr = rows.shape[0], runs.shape[0]
    for r in range(k):
        for i in range(15):
            rows[r, col + i] = hdr[i]
        lt = logt[r]
        for i in range(8):
            byte = (lt >> (8 * i)) & 0xFF
            rows[r, col + 15 + i] = byte
            rows[r, col + 23 + i] = byte
        m0 = col + 31
        ru = np.uint64(r)  # unsigned indices: no negative-index wraparound test per byte (4x faster)
        for q in range(nr):
            s0, n = np.uint64(runs[q, 0]), np.uint64(runs[q, 1])
            o = np.uint64(m0) + s0
            for i in range(n):
                rows[ru, o + i] = raw[s0 + i]
        st = stamps[r]
        sec = st // 1000000000
        nsec = st - sec * 1000000000
        _put_u32_c(rows, r, m0 + 4, sec & 0xFFFFFFFF)
        _put_u32_c(rows, r, m0 + 8, nsec)


def _fields_values(dv, jcol, src, phi, a, origin, sel, n, n_orders):
    """MotionFieldArray doubles of output row r from sample src[r]: per link Φ (9n), a (3n), the field at the
    link origin for orders 1..3 (0 above n_orders), ω = vee(Φ_1), ω̇ = vee(skew part of Φ_2) (0 for n < 2)."""
    ns = sel.shape[0]
    per = 12 * n + 15
    for r in range(src.shape[0]):
        b = src[r]
        for ii in range(ns):
            l = sel[ii]
            base = ii * per
            q = 0
            for j in range(n):
                for x in range(3):
                    for y in range(3):
                        dv[r, jcol[base + q]] = phi[b, l, j, x, y]
                        q += 1
            for j in range(n):
                for x in range(3):
                    dv[r, jcol[base + q]] = a[b, l, j, x]
                    q += 1
            for j in range(3):
                for x in range(3):
                    dv[r, jcol[base + q]] = origin[b, ii, j, x] if j < n_orders else 0.0
                    q += 1
            dv[r, jcol[base + q]] = phi[b, l, 0, 2, 1]
            dv[r, jcol[base + q + 1]] = phi[b, l, 0, 0, 2]
            dv[r, jcol[base + q + 2]] = phi[b, l, 0, 1, 0]
            if n >= 2:
                dv[r, jcol[base + q + 3]] = (phi[b, l, 1, 2, 1] - phi[b, l, 1, 1, 2]) * 0.5
                dv[r, jcol[base + q + 4]] = (phi[b, l, 1, 0, 2] - phi[b, l, 1, 2, 0]) * 0.5
                dv[r, jcol[base + q + 5]] = (phi[b, l, 1, 1, 0] - phi[b, l, 1, 0, 1]) * 0.5
            else:
                dv[r, jcol[base + q + 3]] = 0.0
                dv[r, jcol[base + q + 4]] = 0.0
                dv[r, jcol[base + q + 5]] = 0.0


def _bounds_values(dv, jcol, rows, col, bpos, src, speed, acc, jerk, point, exceeded, margin, lim_pub, dbl_max):
    """JerkBoundArray doubles (per link: jerk, point, limit, margin, speed, acceleration) and bools
    (exceeded per link, any) of output row r from compact sample src[r]."""
    ns = speed.shape[1]
    for r in range(src.shape[0]):
        b = src[r]
        anyx = False
        for ii in range(ns):
            base = 8 * ii
            dv[r, jcol[base]] = jerk[b, ii]
            dv[r, jcol[base + 1]] = point[b, ii, 0]
            dv[r, jcol[base + 2]] = point[b, ii, 1]
            dv[r, jcol[base + 3]] = point[b, ii, 2]
            dv[r, jcol[base + 4]] = lim_pub[ii]
            mg = margin[b, ii]
            if not np.isfinite(mg):
                mg = dbl_max if mg > 0 else -dbl_max
            dv[r, jcol[base + 5]] = mg
            dv[r, jcol[base + 6]] = speed[b, ii]
            dv[r, jcol[base + 7]] = acc[b, ii]
            e = exceeded[b, ii]
            rows[r, col + bpos[ii]] = 1 if e else 0
            anyx = anyx or e
        rows[r, col + bpos[ns]] = 1 if anyx else 0


if AVAILABLE:  # pragma: no cover - depends on the environment
    _jit = numba.njit(cache=True, fastmath=False, nogil=True)
    _analyse_c = _jit(_analyse)
    _put_u32_c = _jit(_put_u32)
    _records_c = _jit(_records)
    _fields_values_c = _jit(_fields_values)
    _bounds_values_c = _jit(_bounds_values)
else:  # pragma: no cover
    _analyse_c = _records_c = _fields_values_c = _bounds_values_c = None


def vertex_features(geometry):
    """(9, V) per link-frame vertex: x, y, z, x², y², z², xy, xz, yz (the quadratic-form search of _analyse)."""
    cached = getattr(vertex_features, "_cache", None)
    if cached is not None and cached[0] is geometry:
        return cached[1]
    vv, _, _ = pack_geometry(geometry)
    x, y, z = vv
    out = np.ascontiguousarray(np.stack([x, y, z, x * x, y * y, z * z, x * y, x * z, y * z]))
    vertex_features._cache = (geometry, out)
    return out


def clusters(geometry, size: int = 16):
    """Vertices regrouped into small clusters per link (recursive median split along the widest axis).

    Returns (verts (3, V), feats (9, V)) in cluster order, start/count per link (into V), the clusters
    (6, U): centre x, y, z, radius, first vertex, vertex count; cl_start/cl_count per link (into U);
    vidx (V,) each vertex's index within its link; rmax (L,) the largest vertex distance per link.
    """
    cached = getattr(clusters, "_cache", None)
    if cached is not None and cached[0] is geometry and cached[1] == size:
        return cached[2]
    vv, start, count = pack_geometry(geometry)
    vs, idx, cl, cls, clc, rmax = [], [], [], [], [], []
    nv = 0
    for l in range(len(start)):
        k = int(count[l])
        cls.append(len(cl))
        if k == 0:
            clc.append(0)
            rmax.append(0.0)
            continue
        pts = vv[:, start[l]:start[l] + k].T
        rmax.append(float(np.sqrt((pts ** 2).sum(axis=1)).max()))
        groups, todo = [], [np.arange(k)]
        while todo:
            g = todo.pop()
            if len(g) <= size:
                groups.append(g)
                continue
            ax = int(np.argmax(np.ptp(pts[g], axis=0)))
            o = g[np.argsort(pts[g, ax], kind="stable")]
            todo += [o[len(o) // 2:], o[:len(o) // 2]]
        for g in groups:
            g = np.sort(g)
            c = pts[g].mean(axis=0)
            rad = float(np.sqrt(((pts[g] - c) ** 2).sum(axis=1)).max()) * (1 + 1e-12)
            cl.append([c[0], c[1], c[2], rad, nv, len(g)])
            vs.append(pts[g])
            idx.append(g)
            nv += len(g)
        clc.append(len(cl) - cls[-1])
    if vs:
        v = np.ascontiguousarray(np.concatenate(vs).T)
    else:
        v = np.zeros((3, 1))
    x, y, z = v
    feats = np.ascontiguousarray(np.stack([x, y, z, x * x, y * y, z * z, x * y, x * z, y * z]))
    new_start = np.zeros(len(start), np.int64)
    for l in range(len(start)):  # the vertices of link l are its clusters' vertices, contiguous
        new_start[l] = int(cl[cls[l]][4]) if clc[l] else 0
    out = (v, feats, new_start, np.asarray(count, np.int64),
           np.ascontiguousarray(np.array(cl, float).T) if cl else np.zeros((6, 1)),
           np.array(cls, np.int64), np.array(clc, np.int64),
           np.concatenate(idx).astype(np.int64) if idx else np.zeros(1, np.int64), np.array(rmax, float))
    clusters._cache = (geometry, size, out)
    return out


def analyse(phi, a, pose, geometry, sel, n_orders, limits, check_jerk):
    """Compact per-sample results of :func:`_analyse` for batched fields (B, L, n, ...)."""
    phi, a, pose = (np.ascontiguousarray(x, dtype=float) for x in (phi, a, pose))
    if a.ndim != 4 or not 1 <= n_orders <= min(3, a.shape[2]):
        raise ValueError("analyse needs batched fields with 1 <= n_orders <= min(3, order)")
    b, ns = a.shape[0], len(sel)
    verts, feats, start, count, clu, cl_start, cl_count, vidx, rmax = clusters(geometry)
    out = dict(speed=np.empty((b, ns)), acc=np.empty((b, ns)), jerk=np.empty((b, ns)), point=np.empty((b, ns, 3)),
               origin=np.empty((b, ns, n_orders, 3)), exceeded=np.empty((b, ns), np.bool_),
               margin=np.empty((b, ns)), good=np.empty(b, np.bool_))
    _analyse_c(phi, a, pose, verts, feats, start, count, np.asarray(sel, np.int64), n_orders,
               np.asarray(limits, float), bool(check_jerk), out["speed"], out["acc"], out["jerk"], out["point"],
               out["origin"], out["exceeded"], out["margin"], out["good"], clu, cl_start, cl_count, vidx, rmax)
    return out
