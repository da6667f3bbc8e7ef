"""Compiled evaluation of :mod:`hyperkin_ros.autofit`'s one-sided fits at the segment ends.

:func:`edge_eval` is plain loops, compiled by numba when :mod:`hyperkin_ros._jit` allows it
(``HYPERKIN_FAST=0``: autofit takes its vectorised numpy path, ``autofit._edge_eval_numpy``,
the same formulas).  Each *task* is one joint, end and derivative j: for every index e of
its range, the candidate windows' (pre-fitted, :func:`autofit._window_fits`) predicted error
var + Σ_m (b_m ρ_m)² is evaluated and the least one's value and σ² = var + peak Σ_m (b_m ρ_m)²
kept (the numpy path evaluates these directly at each index, this kernel from their
polynomials in u_e).  Windows are fits in the basis u^k, u = (o − c) / s (samples o of the
window, centre c, scale s); the derivative j at e is D·β with
D_k = k!/(k−j−1)! u_e^(k−j−1) / (s P)^(j+1), var = D G⁻¹ Dᵀ, and b_m the fit's response to the
monomial (t − t_e)^m / m! (its positions and velocities from the power sums S_r = Σ_o u^r by
the binomial theorem).
"""

from __future__ import annotations

import numpy as np

from ._jit import AVAILABLE, njit

__all__ = ["AVAILABLE", "col_absmax", "direct_rows", "edge_eval", "spectral_mac", "scatter_rows"]


def edge_eval(
    task_j, task_f, task_e0, task_e1, task_win, task_nwin, win_p, win_c, win_s, ginv, beta,
    su, wq, wv, rho, period, mmax, peak, binom, val, sig2,
):  # fmt: skip
    """Fill val[t, e − e0], sig2[t, e − e0] for every task t and index e0 ≤ e < e1 (module doc).

    task_* (T,): derivative j (0-based), fit (joint) index, index range; task_win (T, A) window
    ids (task_nwin[t] of them, in candidate order: the first least error wins).  win_* (Wn,):
    degree, centre, scale (samples); ginv (Wn, P, P), beta (Wn, P), su (Wn, R) power sums;
    wq, wv (F,) weights (1/rad², 1/(rad/s)²); rho (F, mmax + 1) RMS of the derivatives
    (rad/s^m); period s; binom (R, R) binomial coefficients.

    Per task and window, the value, the variance and each bias b_m are polynomials in u_e
    (degrees p − j − 1, 2 (p − j − 1), p − j − 1 + m): their coefficients are formed once and
    evaluated by Horner's rule at every index."""
    P = ginv.shape[1]
    na = task_win.shape[1]
    nq = 2 * P + mmax + 2
    pv = np.zeros((na, nq))  # value
    pvar = np.zeros((na, nq))
    pb = np.zeros((na, mmax + 1, nq))  # b_m, ρ_m-weighted
    deg = np.zeros(na, np.int64)  # p − j − 1
    dsh = np.zeros(P)  # d_{t + jd}: coefficient of u_e^t in D_(t + jd)
    dgc = np.zeros((P, P))  # (G⁻¹ D)_l: coefficient of u_e^t
    rc = np.zeros((P, nq))  # right-hand side of b_m, row l: coefficient of u_e^t
    for t in range(task_j.shape[0]):
        jd = task_j[t] + 1
        f = task_f[t]
        for a in range(task_nwin[t]):
            w = task_win[t, a]
            p = win_p[w]
            hs = win_s[w] * period
            hj = hs**jd
            dq = p - jd  # degree of D in u_e
            deg[a] = dq
            for i in range(nq):
                pv[a, i] = 0.0
                pvar[a, i] = 0.0
                for m in range(mmax + 1):
                    pb[a, m, i] = 0.0
            for i in range(dq + 1):
                k = i + jd
                fall = 1.0
                for x in range(i + 1, k + 1):
                    fall *= x
                dsh[i] = fall / hj
                pv[a, i] = dsh[i] * beta[w, k]
            for col in range(p + 1):
                for i in range(dq + 1):
                    dgc[col, i] = dsh[i] * ginv[w, i + jd, col]
            for col in range(jd, p + 1):  # var = Σ_l (G⁻¹ D)_l D_l
                for i in range(dq + 1):
                    pvar[a, i + col - jd] += dgc[col, i] * dsh[col - jd]
            for m in range(p + 1, mmax + 1):  # response to (t − t_e)^m / m!
                fm = 1.0
                for x in range(2, m + 1):
                    fm *= x
                cq = wq[f] * hs**m / fm
                cv = wv[f] / hs * hs ** (m - 1) / (fm / m)
                for col in range(p + 1):
                    sgn = 1.0
                    for i in range(m + 1):  # (−u_e)^i from Σ_r C(m, r) (−u_e)^(m−r) S_(l+r)
                        x = cq * binom[m, m - i] * su[w, col + m - i]
                        if col >= 1 and i < m:
                            x += cv * col * binom[m - 1, m - 1 - i] * su[w, col - 1 + m - 1 - i]
                        rc[col, i] = sgn * x
                        sgn = -sgn
                for col in range(p + 1):
                    for i in range(dq + 1):
                        g = dgc[col, i] * rho[f, m]
                        for x in range(m + 1):
                            pb[a, m, i + x] += g * rc[col, x]
        for e in range(task_e0[t], task_e1[t]):
            best = np.inf
            v_best = 0.0
            s_best = 0.0
            for a in range(task_nwin[t]):
                w = task_win[t, a]
                p = win_p[w]
                ue = (e - win_c[w]) / win_s[w]
                dq = deg[a]
                var = 0.0
                for i in range(2 * dq, -1, -1):
                    var = var * ue + pvar[a, i]
                b2 = 0.0
                for m in range(p + 1, mmax + 1):
                    b = 0.0
                    for i in range(dq + m, -1, -1):
                        b = b * ue + pb[a, m, i]
                    b2 += b * b
                mse = var + b2
                if mse < best:
                    best = mse
                    x = 0.0
                    for i in range(dq, -1, -1):
                        x = x * ue + pv[a, i]
                    v_best = x
                    s_best = var + peak * b2
            val[t, e - task_e0[t]] = v_best
            sig2[t, e - task_e0[t]] = s_best


def spectral_mac(xs, ts, y):
    """y[c, j, b, f] = Σ_s xs[s, c, b, f] ts[s, c, j, f]: the spectra (S signals, dof joints,
    nb blocks, F bins) times each joint's filters (S, dof, order, F), summed over the signals
    (positions, velocities) in order, in one pass."""
    ns, dof, nb, nf = xs.shape
    order = ts.shape[2]
    for c in range(dof):
        for j in range(order):
            for b in range(nb):
                for f in range(nf):
                    acc = xs[0, c, b, f] * ts[0, c, j, f]
                    for s in range(1, ns):
                        acc += xs[s, c, b, f] * ts[s, c, j, f]
                    y[c, j, b, f] = acc


def scatter_rows(y, w0, step, nrows, out, r0):
    """out[r0 + i, j, c] = y[c, j, i // step, w0 + i % step] for i < nrows: the valid part of
    each overlap-save block (dof, order, nb, nfft) into rows of the (N, order, dof) result."""
    dof, order = y.shape[0], y.shape[1]
    for i in range(nrows):
        b = i // step
        t = w0 + i - b * step
        for j in range(order):
            for c in range(dof):
                out[r0 + i, j, c] = y[c, j, b, t]


def direct_rows(buf, taps, nrows, y):
    """y[c, j, i] = Σ_s Σ_k taps[s, c, j, k] buf[s, c, i + k] for i < nrows: the short filters'
    direct form on the chunk buffer of the overlap-save path (S signals, dof, ≥ nrows + W − 1),
    vectorised along i."""
    ns, dof, order, w = taps.shape
    for c in range(dof):
        for j in range(order):
            for i in range(nrows):
                y[c, j, i] = 0.0
            for s in range(ns):
                for k in range(w):
                    tk = taps[s, c, j, k]
                    if tk != 0.0:
                        for i in range(nrows):
                            y[c, j, i] += tk * buf[s, c, i + k]


def col_absmax(y, cols, out):
    """out[a] = max_i |y[i, cols[a]]| (finite y)."""
    for a in range(len(cols)):
        out[a] = 0.0
    for i in range(y.shape[0]):
        for a in range(len(cols)):
            x = abs(y[i, cols[a]])
            if x > out[a]:
                out[a] = x


if AVAILABLE:  # pragma: no cover - depends on the environment
    direct_rows = njit(direct_rows)
    col_absmax = njit(col_absmax)
    edge_eval = njit(edge_eval)
    spectral_mac = njit(spectral_mac)
    scatter_rows = njit(scatter_rows)
