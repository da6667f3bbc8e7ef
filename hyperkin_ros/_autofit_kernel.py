"""Compiled evaluation of :mod:`hyperkin_ros.autofit`'s one-sided fits at the segment ends.

:func:`edge_eval` is plain loops, compiled by numba when :mod:`hyperkin_ros._jit` allows it
(``HYPERKIN_FAST=0``: autofit takes its vectorised numpy path, ``autofit._edge_eval_numpy``,
the same formulas).  Each *task* is one joint, end and derivative j: for every index e of
its range, the candidate windows' (pre-fitted, :func:`autofit._window_fits`) predicted error
var + Σ_m (b_m ρ_m)² is evaluated and the least one's value and σ² = var + peak Σ_m (b_m ρ_m)²
kept.  Windows are fits in the basis u^k, u = (o − c) / s (samples o of the window, centre c,
scale s); the derivative j at e is D·β with D_k = k!/(k−j−1)! u_e^(k−j−1) / (s P)^(j+1),
var = D G⁻¹ Dᵀ, and b_m the fit's response to the monomial (t − t_e)^m / m! (its positions and
velocities from the power sums S_r = Σ_o u^r by the binomial theorem).
"""

from __future__ import annotations

import numpy as np

from ._jit import AVAILABLE, njit

__all__ = ["AVAILABLE", "edge_eval"]


def edge_eval(
    task_j, task_f, task_e0, task_e1, task_win, task_nwin, win_p, win_c, win_s, ginv, beta,
    su, wq, wv, rho, period, mmax, peak, binom, val, sig2,
):  # fmt: skip
    """Fill val[t, e − e0], sig2[t, e − e0] for every task t and index e0 ≤ e < e1 (module doc).

    task_* (T,): derivative j (0-based), fit (joint) index, index range; task_win (T, A) window
    ids (task_nwin[t] of them, in candidate order: the first least error wins).  win_* (Wn,):
    degree, centre, scale (samples); ginv (Wn, P, P), beta (Wn, P), su (Wn, R) power sums;
    wq, wv (F,) weights (1/rad², 1/(rad/s)²); rho (F, mmax + 1) RMS of the derivatives
    (rad/s^m); period s; binom (R, R) binomial coefficients."""
    P = ginv.shape[1]
    d = np.zeros(P)
    dg = np.zeros(P)
    mom = np.zeros(P)
    momv = np.zeros(P)
    upow = np.zeros(mmax + 2)
    for t in range(task_j.shape[0]):
        jd = task_j[t] + 1
        f = task_f[t]
        for e in range(task_e0[t], task_e1[t]):
            best = np.inf
            v_best = 0.0
            s_best = 0.0
            for a in range(task_nwin[t]):
                w = task_win[t, a]
                p = win_p[w]
                s = win_s[w]
                hs = s * period
                ue = (e - win_c[w]) / s
                upow[0] = 1.0  # (−u_e)^i
                for i in range(1, mmax + 2):
                    upow[i] = upow[i - 1] * (-ue)
                hj = hs**jd
                for k in range(p + 1):
                    if k >= jd:
                        fall = 1.0
                        for i in range(k - jd + 1, k + 1):
                            fall *= i
                        x = 1.0
                        for i in range(k - jd):
                            x *= ue
                        d[k] = fall * x / hj
                    else:
                        d[k] = 0.0
                var = 0.0
                for col in range(p + 1):
                    acc = 0.0
                    for k in range(p + 1):
                        acc += d[k] * ginv[w, k, col]
                    dg[col] = acc
                    var += acc * d[col]
                b2 = 0.0
                for m in range(p + 1, mmax + 1):  # response to (t − t_e)^m / m!
                    for k in range(p + 1):
                        acc = 0.0
                        for r in range(m + 1):
                            acc += binom[m, r] * upow[m - r] * su[w, k + r]
                        mom[k] = acc
                        acc = 0.0
                        if k >= 1:
                            for r in range(m):
                                acc += binom[m - 1, r] * upow[m - 1 - r] * su[w, k - 1 + r]
                        momv[k] = acc
                    fm = 1.0
                    for i in range(2, m + 1):
                        fm *= i
                    cq = wq[f] * hs**m / fm
                    cv = wv[f] / hs * hs ** (m - 1) / (fm / m)
                    b = 0.0
                    for k in range(p + 1):
                        b += dg[k] * (cq * mom[k] + cv * k * momv[k])
                    b2 += (b * rho[f, m]) ** 2
                mse = var + b2
                if mse < best:
                    best = mse
                    acc = 0.0
                    for k in range(p + 1):
                        acc += d[k] * beta[w, k]
                    v_best = acc
                    s_best = var + peak * b2
            val[t, e - task_e0[t]] = v_best
            sig2[t, e - task_e0[t]] = s_best


if AVAILABLE:  # pragma: no cover - depends on the environment
    edge_eval = njit(edge_eval)
