"""Compiled (numba) push of :class:`hyperkin_ros.estimator.StreamEstimator`.

One call per sample does what the estimator's numpy reference path does (test/
test_stream_estimator.py checks the two against each other): check the sample, answer the held
samples first on a gap, store the sample in the doubled ring buffers, and answer the held
samples that are due — by the tuned taps (one dot product per joint and derivative over the
last samples) or by the least-squares polynomial fit of a window around the sample (Householder
QR of the window's design, σ from its residuals).  Nothing is allocated: the ring, the outputs
and a scratch vector are the estimator's arrays.

Layout (all C-contiguous): ``tr`` (2H,) int64 stamps ns, ``qr``/``vr`` (dof, 2H) positions and
velocities (each sample at slot i and i + H, so the last m samples are one slice ending at
slot + H); ``st`` int64 state (``ST_*``), ``par`` int64 parameters (``P_*``); taps ``tq``/``tv``
(d + 1, n, dof, L) and σ ``ts`` (d + 1, n, dof), ``tstart`` (n, dof) the first non-zero tap;
outputs ``ost`` (H,), ``oq`` (H, dof), ``od``/``osg`` (H, n, dof).
"""

from __future__ import annotations

import numpy as np

from ._jit import AVAILABLE, njit, numba

__all__ = ["AVAILABLE", "push", "flush", "entry_points", "ST_SIZE", "P_SIZE"]

# state
ST_SLOT, ST_SEG, ST_HELD, ST_HASV, ST_RESETS, ST_REASON, ST_ARG, ST_MVALID, ST_SINCE = range(9)
ST_SIZE = 9
REFRESH = 64  # slides of a set's moments between exact recomputations: at most, and L / 4
# parameters
(
    P_H,
    P_DOF,
    P_ORDER,
    P_DEGREE,
    P_FITW,
    P_DELAY,
    P_TIMEOUT,
    P_MAXHELD,
    P_USEV,
    P_TUNED,
    P_D,
    P_TAPLEN,
    P_TAPV,
    P_O_TR,  # offsets in ibuf
    P_O_OST,
    P_O_TSTART,
    P_O_QR,  # offsets in fbuf
    P_O_VR,
    P_O_OQ,
    P_O_OD,
    P_O_OS,
    P_O_WORK,
    P_N_WORK,
    P_MOM,  # 1: the tuned taps are applied through sliding window moments
    P_NSETS,
    P_PM,  # moments per set (the largest degree + 1)
    P_O_SIDX,  # ibuf: set of each (derivative, joint) (order, dof)
    P_O_SETI,  # ibuf: per set (joint, length, degree + 1) (order * dof, 3)
    P_O_MQ,  # fbuf: position moments per set (order * dof, pmax)
    P_O_MV,  # fbuf: velocity moments
    P_O_SHIFT,  # fbuf: per set the moments' shift matrix (order * dof, pmax, pmax)
    P_WARM,  # at most this many samples a segment needs before the fit answers (0: its minimum)
    P_WSPAN,  # ... and at most those within this span (ns), but at least WARM_MIN
) = range(33)
P_SIZE = 33
WARM_MIN = 15
# reasons (ST_REASON) and refusals (negative returns)
R_NONE, R_WARMUP, R_HOLD = 0, 1, 2
E_Q, E_DQ, E_STAMP = -1, -2, -3


def work_size(fitw: int, degree: int) -> int:
    """Floats of scratch the polynomial fit of a ``fitw``-sample window needs."""
    p1 = degree + 1
    rows = 2 * fitw
    return rows * p1 + 2 * rows + 5 * p1 + 8


def layout(h: int, dof: int, order: int, fitw: int, degree: int):
    """(par with the offsets set, int64 buffer size, float64 buffer size): ``ibuf`` holds par,
    st, tr (2h), ost (h), tstart (order, dof); ``fbuf`` qr, vr (dof, 2h), oq (h, dof), od, osg
    (h, order, dof), work."""
    par = np.zeros(P_SIZE, np.int64)
    par[P_H], par[P_DOF], par[P_ORDER], par[P_DEGREE], par[P_FITW] = h, dof, order, degree, fitw
    o = P_SIZE + ST_SIZE
    ns, pmax = order * dof, order + 3
    for key, n in (
        (P_O_TR, 2 * h),
        (P_O_OST, h),
        (P_O_TSTART, order * dof),
        (P_O_SIDX, order * dof),
        (P_O_SETI, 3 * ns),
    ):
        par[key], o = o, o + n
    isize, o = o, 0
    nw = work_size(fitw, degree)
    for key, n in (
        (P_O_QR, 2 * h * dof),
        (P_O_VR, 2 * h * dof),
        (P_O_OQ, h * dof),
        (P_O_OD, h * order * dof),
        (P_O_OS, h * order * dof),
        (P_O_WORK, nw),
        (P_O_MQ, ns * pmax),
        (P_O_MV, ns * pmax),
        (P_O_SHIFT, ns * pmax * pmax),
    ):
        par[key], o = o, o + n
    par[P_N_WORK] = nw
    return par, isize, o


def taps_size(e: int, order: int, dof: int, length: int, with_v: bool, pm: int = 0) -> int:
    """Floats of the flat taps array: tq (e, order, dof, length), tv (same, if with_v), σ
    (e, order, dof), then the moments' coefficients α, β (e, order, dof, pm) and basis
    (order * dof, order + 3, length)."""
    nb = order * dof * (order + 3) * length if pm else 0
    return e * order * dof * (length * (2 if with_v else 1) + 1 + 2 * pm) + nb


@njit
def _min_samples(degree, with_v):
    if with_v:
        return max(2, (degree + 2) // 2)
    return max(2, degree + 1)


@njit
def _warm_len(tr, st, par, seg):
    """The warm-up fit's length (and the samples it needs): P_WARM, or the samples of the
    segment's mean period within P_WSPAN if fewer, but at least WARM_MIN."""
    if seg < 2:
        return par[P_WARM]
    end = st[ST_SLOT] + par[P_H]
    per = (tr[end - 1] - tr[end - seg]) / (seg - 1)
    n = int(par[P_WSPAN] / max(per, 1.0)) + 1
    return max(WARM_MIN, min(par[P_WARM], n))


@njit
def _tuned_ok(st, par):
    return (
        par[P_TUNED] != 0
        and min(st[ST_SEG], par[P_H]) >= par[P_TAPLEN]
        and (par[P_TAPV] == 0 or st[ST_HASV] != 0)
    )


@njit
def _poly(tr, qr, vr, start, stop, idx, hasv, par, od, osg, k, work):
    """Least-squares fit of degree P_DEGREE to samples [start, stop) of the ring (velocity rows
    too when ``hasv``), derivatives 1..n at the stamp of ``idx`` into od[k], 1σ into osg[k]."""
    dof, order, p1 = par[P_DOF], par[P_ORDER], par[P_DEGREE] + 1
    m = stop - start
    nr = 2 * m if hasv else m
    a = work[: nr * p1].reshape((nr, p1))
    y = work[nr * p1 : nr * p1 + nr]
    x = work[nr * p1 + nr : nr * p1 + 2 * nr]
    base = nr * p1 + 2 * nr
    coef = work[base : base + p1]
    z = work[base + p1 : base + 2 * p1]
    g = work[base + 2 * p1 : base + 3 * p1]
    vv = work[base + 3 * p1 : base + 4 * p1]  # Householder diagonal
    te = tr[idx]
    d0 = (tr[start] - te) * 1e-9
    d1 = (tr[stop - 1] - te) * 1e-9
    c = 0.5 * (d0 + d1)
    hw = max(0.5 * (d1 - d0), 1e-300)
    xe = -c / hw
    for i in range(m):
        x[i] = ((tr[start + i] - te) * 1e-9 - c) / hw
    for i in range(m):
        acc = 1.0
        for kk in range(p1):
            a[i, kk] = acc
            acc *= x[i]
        if hasv:
            a[m + i, 0] = 0.0
            acc = 1.0
            for kk in range(1, p1):
                a[m + i, kk] = kk * acc
                acc *= x[i]
    # Householder QR in place: R in the upper triangle, the reflectors below (vv: their heads)
    for col in range(p1):
        s = 0.0
        for i in range(col, nr):
            s += a[i, col] * a[i, col]
        nrm = np.sqrt(s)
        alpha = -nrm if a[col, col] >= 0 else nrm
        head = a[col, col] - alpha
        vnorm2 = s - a[col, col] * a[col, col] + head * head
        vv[col] = head
        a[col, col] = alpha
        if vnorm2 > 0:
            for jj in range(col + 1, p1):
                dot = head * a[col, jj]
                for i in range(col + 1, nr):
                    dot += a[i, col] * a[i, jj]
                f = 2.0 * dot / vnorm2
                a[col, jj] -= f * head
                for i in range(col + 1, nr):
                    a[i, jj] -= f * a[i, col]
    ivn = work[base + 4 * p1 : base + 5 * p1]  # 2 / |v|^2 of each reflector (0: none)
    for col in range(p1):
        s = vv[col] * vv[col]
        for i in range(col + 1, nr):
            s += a[i, col] * a[i, col]
        ivn[col] = 2.0 / s if s > 0 else 0.0
    dofree = nr - p1
    for cc in range(dof):
        for i in range(m):
            y[i] = qr[cc, start + i]
            if hasv:
                y[m + i] = vr[cc, start + i] * hw
        for col in range(p1):  # y <- Q^T y
            dot = vv[col] * y[col]
            for i in range(col + 1, nr):
                dot += a[i, col] * y[i]
            f = dot * ivn[col]
            y[col] -= f * vv[col]
            for i in range(col + 1, nr):
                y[i] -= f * a[i, col]
        rss = 0.0
        for i in range(p1, nr):
            rss += y[i] * y[i]
        for col in range(p1 - 1, -1, -1):  # R coef = (Q^T y)[:p1]
            s = y[col]
            for jj in range(col + 1, p1):
                s -= a[col, jj] * coef[jj]
            coef[col] = s / a[col, col]
        s2 = rss / dofree if dofree > 0 else 0.0
        scale = 1.0
        for j in range(1, order + 1):
            scale /= hw
            # g = d^j/dx^j of x^k at xe: k!/(k-j)! xe^(k-j)
            for kk in range(p1):
                if kk < j:
                    g[kk] = 0.0
                else:
                    f = 1.0
                    for r in range(kk - j + 1, kk + 1):
                        f *= r
                    g[kk] = f * xe ** (kk - j)
            val = 0.0
            for kk in range(p1):
                val += g[kk] * coef[kk]
            od[k, j - 1, cc] = val * scale
            # var = s2 |R^-T g|^2: forward substitution R^T z = g
            zz = 0.0
            for r in range(p1):
                s = g[r]
                for q in range(r):
                    s -= a[q, r] * z[q]
                z[r] = s / a[r, r]
                zz += z[r] * z[r]
            osg[k, j - 1, cc] = np.sqrt(s2 * zz) * scale
        if hasv:  # the first row is the measured velocity; σ its rows' residual RMS
            od[k, 0, cc] = vr[cc, idx]
            rv = 0.0
            for i in range(m):
                acc, xp = 0.0, 1.0
                for kk in range(1, p1):
                    acc += kk * coef[kk] * xp
                    xp *= x[i]
                r = (vr[cc, start + i] * hw - acc) / hw
                rv += r * r
            osg[k, 0, cc] = np.sqrt(rv / max(m - 1, 1))


@njit
def _moments(a, exact, since):
    """The tuned windows' moments M_k = Σ_w B_k(w) y_w (B_k the discrete orthonormal
    polynomials of each set's window w = 0..L-1, y the positions and, with velocity taps, the
    velocities) after the newest sample: slid by one sample (the oldest out, the shift
    B_k(w - 1) = Σ_i S[k, i] B_i(w), the newest in), or recomputed from the ring — all sets
    when ``exact``, else each set every min(REFRESH, L / 4) pushes (``since``: pushes since
    the moments were all exact; the sets staggered).  The slides' rounding errors grow like
    (slides / L)^degree: a set is recomputed before they exceed a quarter of its window."""
    tr, qr, vr, st, par, tq, tv, ts, tstart, ost, oq, od, osg, work = a[:14]
    sidx, seti, mq, mv, shift, al, be, bas = a[14:]
    end = st[ST_SLOT] + par[P_H]
    usev = par[P_TAPV] != 0
    for s in range(par[P_NSETS]):
        c, ln, pm = seti[s, 0], seti[s, 1], seti[s, 2]
        b = bas[s]
        every = max(1, min(REFRESH, ln // 4))
        fresh = exact or (since + s) % every == 0
        for which in range(2 if usev else 1):
            y = qr[c] if which == 0 else vr[c]
            m = mq[s] if which == 0 else mv[s]
            if fresh:
                for k in range(pm):
                    m[k] = 0.0
                for k in range(pm):
                    acc = 0.0
                    bk = b[k]
                    for w in range(ln):
                        acc += bk[w] * y[end - ln + w]
                    m[k] = acc
            else:
                old = y[end - 1 - ln]  # the sample that left the window (w = 0)
                for k in range(pm):
                    m[k] -= b[k, 0] * old
                sh = shift[s]
                for k in range(pm - 1, -1, -1):  # M'_k = Σ_{i<=k} S[k, i] M_i (in place)
                    acc = 0.0
                    for i in range(k + 1):
                        acc += sh[k, i] * m[i]
                    m[k] = acc
                new = y[end - 1]  # the newest sample (w = L - 1)
                for k in range(pm):
                    m[k] += b[k, ln - 1] * new


@njit
def _answer(e, k, a):
    """Answer the sample ``e`` before the newest into output row ``k``; False (``st`` reason
    set) while the segment is too short for a fit."""
    tr, qr, vr, st, par, tq, tv, ts, tstart, ost, oq, od, osg, work = a[:14]
    sidx, seti, mq, mv, shift, al, be, bas = a[14:]
    h, dof, order = par[P_H], par[P_DOF], par[P_ORDER]
    end = st[ST_SLOT] + h
    idx = end - 1 - e
    ost[k] = tr[idx]
    for c in range(dof):
        oq[k, c] = qr[c, idx]
    if _tuned_ok(st, par) and e <= par[P_D]:
        ln = par[P_TAPLEN]
        base = end - ln
        usev = par[P_TAPV] != 0
        mom = par[P_MOM] != 0
        for j in range(order):
            for c in range(dof):
                acc = 0.0
                if mom:
                    s = sidx[j, c]
                    for kk in range(seti[s, 2]):
                        acc += al[e, j, c, kk] * mq[s, kk]
                        if usev:
                            acc += be[e, j, c, kk] * mv[s, kk]
                else:
                    y = qr[c]
                    t = tq[e, j, c]
                    for l in range(tstart[j, c], ln):
                        acc += t[l] * y[base + l]
                    if usev:
                        y = vr[c]
                        t = tv[e, j, c]
                        for l in range(tstart[j, c], ln):
                            acc += t[l] * y[base + l]
                od[k, j, c] = acc
                osg[k, j, c] = ts[e, j, c]
        return True
    seg = min(st[ST_SEG], h)
    hasv = st[ST_HASV] != 0
    need = _min_samples(par[P_DEGREE], hasv)
    m = min(par[P_FITW], seg)
    if par[P_WARM] > 0:
        w = _warm_len(tr, st, par, seg)
        need, m = max(need, w), min(w, seg)
    if seg < need:
        st[ST_REASON], st[ST_ARG] = R_WARMUP, seg
        return False
    start = min(max(idx - m // 2, end - seg), end - m)
    _poly(tr, qr, vr, start, start + m, idx, hasv, par, od, osg, k, work)
    return True


@njit
def _answer_held(target, k, a):
    st = a[3]
    while st[ST_HELD] > target:
        e = st[ST_HELD] - 1
        st[ST_HELD] -= 1
        if _answer(e, k, a):
            k += 1
    return k


@njit
def _answer_all(a):
    """Answer every held sample (a flush, a gap): during the warm-up by the fit over the
    samples at hand (each held sample answered once, as before the warm-up rule)."""
    par = a[4]
    w = par[P_WARM]
    par[P_WARM] = 0
    k = _answer_held(0, 0, a)
    par[P_WARM] = w
    return k


@njit
def _target(tr, st, par):
    if _tuned_ok(st, par):
        return min(par[P_D], par[P_MAXHELD])
    if par[P_DELAY] == 0:
        return 0
    seg = min(st[ST_SEG], par[P_H])
    if par[P_WARM] > 0 and seg < _warm_len(tr, st, par, seg):  # warming up: hold them
        return min(st[ST_HELD], par[P_MAXHELD])
    end = st[ST_SLOT] + par[P_H]
    newest = tr[end - 1]
    n = 0
    for i in range(st[ST_HELD]):
        if tr[end - 1 - i] > newest - par[P_DELAY]:
            n += 1
        else:
            break
    return min(n, par[P_MAXHELD])


@njit
def _push(stamp, q, dq, has_dq, a):
    tr, qr, vr, st, par = a[:5]
    h, dof = par[P_H], par[P_DOF]
    for c in range(dof):
        if not np.isfinite(q[c]):
            return E_Q
    use_v = has_dq != 0 and par[P_USEV] != 0
    if use_v:
        for c in range(dof):
            if not np.isfinite(dq[c]):
                return E_DQ
    k = 0
    st[ST_REASON] = R_NONE
    if st[ST_SEG] > 0:
        last = tr[st[ST_SLOT] - 1 + h]
        if stamp <= last:
            return E_STAMP
        if stamp - last > par[P_TIMEOUT] or use_v != (st[ST_HASV] != 0):
            k = _answer_all(a)
            st[ST_SEG] = 0
            st[ST_HELD] = 0
            st[ST_RESETS] += 1
    if st[ST_SEG] == 0:
        st[ST_HASV] = 1 if use_v else 0
        st[ST_MVALID] = 0
    s = st[ST_SLOT]
    tr[s] = stamp
    tr[s + h] = stamp
    for c in range(dof):
        qr[c, s] = q[c]
        qr[c, s + h] = q[c]
        if use_v:
            vr[c, s] = dq[c]
            vr[c, s + h] = dq[c]
    st[ST_SLOT] = (s + 1) % h
    st[ST_SEG] += 1
    st[ST_HELD] += 1
    if par[P_MOM] != 0 and _tuned_ok(st, par):
        exact = st[ST_MVALID] == 0
        since = 0 if exact else st[ST_SINCE] + 1
        _moments(a, exact, since)
        st[ST_MVALID] = 1
        st[ST_SINCE] = since
    else:
        st[ST_MVALID] = 0
    target = _target(tr, st, par)
    k = _answer_held(target, k, a)
    if k == 0 and st[ST_REASON] == R_NONE and st[ST_HELD] > 0:
        st[ST_REASON] = R_HOLD
    return k


@njit
def _views(fbuf, ibuf, taps):
    """The arrays of the flat buffers (see :func:`layout`, :func:`taps_size`)."""
    par = ibuf[:P_SIZE]
    st = ibuf[P_SIZE : P_SIZE + ST_SIZE]
    h, dof, order = par[P_H], par[P_DOF], par[P_ORDER]
    ns, pmax = order * dof, order + 3
    tr = ibuf[par[P_O_TR] : par[P_O_TR] + 2 * h]
    ost = ibuf[par[P_O_OST] : par[P_O_OST] + h]
    o = par[P_O_TSTART]
    tstart = ibuf[o : o + order * dof].reshape((order, dof))
    o = par[P_O_SIDX]
    sidx = ibuf[o : o + order * dof].reshape((order, dof))
    o = par[P_O_SETI]
    seti = ibuf[o : o + 3 * ns].reshape((ns, 3))
    o = par[P_O_QR]
    qr = fbuf[o : o + 2 * h * dof].reshape((dof, 2 * h))
    o = par[P_O_VR]
    vr = fbuf[o : o + 2 * h * dof].reshape((dof, 2 * h))
    o = par[P_O_OQ]
    oq = fbuf[o : o + h * dof].reshape((h, dof))
    o = par[P_O_OD]
    od = fbuf[o : o + h * order * dof].reshape((h, order, dof))
    o = par[P_O_OS]
    osg = fbuf[o : o + h * order * dof].reshape((h, order, dof))
    work = fbuf[par[P_O_WORK] : par[P_O_WORK] + par[P_N_WORK]]
    o = par[P_O_MQ]
    mq = fbuf[o : o + ns * pmax].reshape((ns, pmax))
    o = par[P_O_MV]
    mv = fbuf[o : o + ns * pmax].reshape((ns, pmax))
    o = par[P_O_SHIFT]
    shift = fbuf[o : o + ns * pmax * pmax].reshape((ns, pmax, pmax))
    tuned = par[P_TUNED] != 0
    e = par[P_D] + 1 if tuned else 1
    ln = par[P_TAPLEN] if tuned else 1
    pm = par[P_PM] if tuned else 0
    nt = e * order * dof * ln
    tq = taps[:nt].reshape((e, order, dof, ln))
    o = nt
    tv = tq
    if par[P_TAPV] != 0:
        tv = taps[nt : 2 * nt].reshape((e, order, dof, ln))
        o = 2 * nt
    ns_e = e * order * dof
    ts = taps[o : o + ns_e].reshape((e, order, dof))
    o += ns_e
    al = taps[o : o + ns_e * pm].reshape((e, order, dof, pm))
    be = taps[o + ns_e * pm : o + 2 * ns_e * pm].reshape((e, order, dof, pm))
    o += 2 * ns_e * pm
    nb = ns * pmax * ln if pm else 0
    bas = taps[o : o + nb].reshape((ns if pm else 0, pmax, ln))
    return (
        tr,
        qr,
        vr,
        st,
        par,
        tq,
        tv,
        ts,
        tstart,
        ost,
        oq,
        od,
        osg,
        work,
        sidx,
        seti,
        mq,
        mv,
        shift,
        al,
        be,
        bas,
    )


@njit
def push(stamp, q, dq, has_dq, fbuf, ibuf, taps):
    """One sample (stamp ns, q (dof,), dq (dof,) used when ``has_dq``) on the flat buffers of
    :func:`layout` and the flat ``taps``: the number of output rows it answered (≥ 0), or
    E_Q / E_DQ (non-finite q / dq) / E_STAMP (the stamp does not increase), nothing changed."""
    return _push(stamp, q, dq, has_dq, _views(fbuf, ibuf, taps))


@njit
def flush(fbuf, ibuf, taps):
    """Answer every held sample (one-sided): the number of output rows."""
    a = _views(fbuf, ibuf, taps)
    a[3][ST_REASON] = R_NONE
    return _answer_all(a)


_ENTRY: list = []


def entry_points():
    """(push, flush) compiled for the estimator's exact argument types (C-contiguous float64 /
    int64 arrays, int64 scalars): called directly they skip numba's type dispatch."""
    if not _ENTRY:
        f8, i8 = numba.float64, numba.int64

        def arr(dtype, ndim):
            return numba.types.Array(dtype, ndim, "C")

        common = (arr(f8, 1), arr(i8, 1), arr(f8, 1))  # fbuf, ibuf, taps
        p = push.compile((i8, arr(f8, 1), arr(f8, 1), i8) + common)
        f = flush.compile(common)
        _ENTRY.extend((p, f))
    return _ENTRY[0], _ENTRY[1]
