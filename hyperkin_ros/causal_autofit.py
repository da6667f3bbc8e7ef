"""The self-tuning fit of :mod:`hyperkin_ros.autofit` for a live stream (numpy only).

:class:`CausalTuner` keeps the last ``HISTORY`` samples of a stream; after 64, 256, 1024 and
then every 2048 samples it re-detects the time base and, on a periodic clock, re-tunes per
joint and derivative the window length L (2h + 1, h from autofit's candidates, up to the
history) and degree p ∈ {n, n + 1, n + 2} of a one-sided fit evaluated ``delay`` samples before
the newest one (least predicted mean squared error, as autofit), and keeps its taps.  An
estimate is then one dot product of the last L samples per joint and derivative.  On true
irregular stamps (or before the first tuning) it has no taps and the caller falls back to its
fixed-window fit.  (Used by ``CausalPolyEstimator(window=None)``.)

:func:`tune_stream` is the same tuning for :class:`~hyperkin_ros.estimator.StreamEstimator`, as
a generator of steps of a few ms (so that a retune can be spread over samples), returning a
:class:`TapSet` with taps for every offset 0..d (held samples answered one-sided on a flush).
Both refuse a clock whose stamps stray more than a quarter period from its line in 10 % of the
samples (:func:`_on_clock`).
"""

from __future__ import annotations

from math import factorial

import numpy as np

from . import autofit as A

__all__ = ["CausalTuner"]

HISTORY = 4096
_FIRST = (64, 256, 1024)
_EVERY = 2048


class CausalTuner:
    """Tuning and taps of the causal self-tuning fit of one stream (``delay``: seconds)."""

    def __init__(self, dof: int, order: int, delay: float = 0.0, time_base: str = "auto"):
        if not delay >= 0:
            raise ValueError(f"estimator delay must be >= 0 s, got {delay}")
        if time_base not in A.TIME_BASES:
            raise ValueError(
                f"time_base must be one of {', '.join(A.TIME_BASES)}, got {time_base!r}"
            )
        self.dof, self.order, self.delay, self.time_base = dof, order, float(delay), time_base
        # doubled ring buffers (each sample at i and i + HISTORY): the last m are one slice
        self._t = np.zeros(2 * HISTORY, np.int64)
        self._q = np.zeros((2 * HISTORY, dof))
        self._v = np.full((2 * HISTORY, dof), np.nan)
        self._n = 0  # samples pushed (total, for the tuning schedule)
        self._fresh = 0  # samples since the last reset
        self.taps = None  # (q taps (dof, order, L), v taps or None, σ (order, dof), delay d)

    def reset(self) -> None:
        """A gap: the window refills (the tuning is kept: the same robot, the same noise)."""
        self._fresh = 0

    def push(self, stamp_ns: int, q, dq) -> None:
        i = self._n % HISTORY
        for k in (i, i + HISTORY):
            self._t[k], self._q[k] = stamp_ns, q
            self._v[k] = np.nan if dq is None else dq
        self._n += 1
        self._fresh += 1
        if self._n in _FIRST or (self._n > _FIRST[-1] and self._n % _EVERY == 0):
            self._retune()

    def _ordered(self, m):
        """Views of the last m samples (m <= HISTORY), oldest first."""
        end = (self._n - 1) % HISTORY + HISTORY + 1
        return self._t[end - m : end], self._q[end - m : end], self._v[end - m : end]

    def _retune(self) -> None:
        m = min(self._n, HISTORY, self._fresh)
        t, q, v = self._ordered(m)
        if m < 32 or np.any(np.diff(t) <= 0):
            return
        tb = A.time_base(t, self.time_base)
        if tb.kind != "uniform" or (self.time_base == "auto" and not _on_clock(t, tb)):
            self.taps = None
            return
        v = v if np.all(np.isfinite(v)) else None
        self.taps = _causal_taps(q, v, tb.period, self.order, int(round(self.delay / tb.period)))

    def estimate(self):
        """(derivs (order, dof), σ (order, dof), stamp ns of the sample d back that they describe)
        or None (no taps, or fewer samples since a reset than the window needs)."""
        if self.taps is None:
            return None
        tq, tv, sig, d = self.taps
        L = tq.shape[1]
        if self._fresh < L:
            return None
        t, q, v = self._ordered(L)
        out = np.einsum("jlc,lc->jc", tq, q)
        if tv is not None:
            if not np.all(np.isfinite(v)):
                return None  # velocities went missing since the tuning: wait for the next one
            out += np.einsum("jlc,lc->jc", tv, v)
        return out, sig, int(t[L - 1 - d])


def _smooth_length(n: int) -> int:
    """The largest 2^a 3^b 5^c <= n (n >= 1): an FFT length pocketfft does fast (4093, a
    prime, takes ~40x longer than 4050)."""
    best, p2 = 1, 1
    while p2 <= n:
        p3 = p2
        while p3 <= n:
            p5 = p3
            while p5 <= n:
                best = max(best, p5)
                p5 *= 5
            p3 *= 3
        p2 *= 2
    return best


def _on_clock(t, tb) -> bool:
    """The stamps stay near the clock's line: 90 % of them within a quarter period (a random
    walk of true irregular stamps can pass the MAD test of a short history; host jitter of
    a periodic clock, up to ~15 % of the period, passes this one)."""
    r = (t - t[0]).astype(float) * 1e-9 - tb.times
    return float(np.quantile(np.abs(r - np.median(r)), 0.9)) <= 0.25 * tb.period


def periodic_clock(t, mode: str = "auto") -> bool:
    """Whether stamps ``t`` (m,) int ns look like a periodic clock to :func:`tune_stream` (a
    uniform time base and, for ``auto``, stamps near its line); False for fewer than 32."""
    if len(t) < 32 or np.any(np.diff(t) <= 0):
        return False
    tb = A.time_base(t, mode)
    return tb.kind == "uniform" and (mode != "auto" or _on_clock(t, tb))


def _causal_taps(q, v, period, order, d):
    """Per joint and derivative the one-sided window (evaluated d samples before its end) and
    degree of least predicted error: (q taps (dof, order, Lmax) aligned at the newest sample,
    v taps or None, σ (order, dof), d), or None when no window longer than 2d fits."""
    m, dof = q.shape
    mmax = order + 4
    lens = np.array([2 * h + 1 for h in A._HALVES if 2 * d < 2 * h + 1 <= m])
    if not len(lens):
        return None
    e = lens - 1 - d  # evaluation index in each window
    hs = np.maximum(np.maximum(e, d), 1)
    tq = np.zeros((dof, order, int(lens.max())))
    tv = np.zeros_like(tq) if v is not None else None
    sig = np.zeros((order, dof))
    keep_v = False
    for c in range(dof):
        sq, sv, rho = A._joint_levels(q[:, c], None if v is None else v[:, c], period, mmax)
        wq, wv = A._weights(sq, sv)
        best = np.full(order, np.inf)
        pick = [None] * order
        for p in (order, order + 1, order + 2):
            ok = lens >= p + 2
            if not ok.any():
                continue
            su = A._sums(-e[ok], d + 0 * e[ok], hs[ok], 2 * p + mmax + 2)
            var, bias, ginv = A._stats_from_sums(su, hs[ok] * period, wq, wv, p, order, mmax)
            b2 = np.sum((bias * rho) ** 2, axis=-1)
            mse = var + b2  # (E, order)
            for j in range(order):
                k = int(np.argmin(mse[:, j]))
                if mse[k, j] < best[j]:
                    best[j] = mse[k, j]
                    pick[j] = (p, int(lens[ok][k]), ginv[k], var[k, j] + A._PEAK * b2[k, j])
        for j in range(order):
            p, L, gi, s2 = pick[j]
            sig[j, c] = np.sqrt(s2)
            h = max(L - 1 - d, d, 1)
            u = (np.arange(L)[None, :] - (L - 1 - d)) / h
            a, b = A._taps(u, np.array([h * period]), wq, wv, p, order, gi[None])
            tq[c, j, -L:] = a[0, j]
            if tv is not None:
                tv[c, j, -L:] = b[0, j]
        if tv is not None and not A._velocity_negligible(
            np.array([x[1] // 2 for x in pick]),
            np.array([x[0] for x in pick]),
            wq,
            wv,
            period,
            order,
        ):
            keep_v = True
    if tv is not None and not keep_v:
        tv = None  # the velocities lower no variance by 0.1 %: positions only (faster)
    nz = np.any(tq != 0, axis=(0, 1))
    if tv is not None:
        nz |= np.any(tv != 0, axis=(0, 1))
    used = tq.shape[2] - int(np.argmax(nz))  # the longest window chosen

    def lay(x):  # (order, L, dof), contiguous: one product with the (L, dof) window
        return None if x is None else np.ascontiguousarray(x[:, :, -used:].transpose(1, 2, 0))

    return lay(tq), lay(tv), sig, d


# --------------------------------------------------------------------------- StreamEstimator


class TapSet:
    """The tuned fit of a stream on a periodic clock of ``period`` s, answering a sample ``e``
    samples before the newest (e = 0..d, d = round(delay / period)) with one dot product of
    the last ``length`` samples per joint and derivative:

    derivative j of joint c at offset e = Σ_l q[e, j, c, l] q_c(l) + Σ_l v[e, j, c, l] q̇_c(l)
    (l over the last ``length`` samples, oldest first; ``v`` None: positions only), with 1σ
    ``sigma[e, j, c]``.  ``half``/``degree`` (order, dof): the window (samples, one-sided:
    its length) and degree chosen at offset d, shared by the other offsets."""

    __slots__ = ("period", "d", "q", "v", "sigma", "length", "window", "degree")

    def __init__(self, period, d, q, v, sigma, window, degree):
        self.period, self.d, self.q, self.v, self.sigma = period, d, q, v, sigma
        self.length, self.window, self.degree = q.shape[-1], window, degree


def tune_stream(t, q, v, order: int, delay: float, mode: str = "auto"):
    """A generator tuning a stream's fit from its recent samples (stamps ``t`` (m,) int ns,
    ``q`` (m, dof), ``v`` (m, dof) or None; ``delay`` s): it yields after each step of a few
    ms (time base; per joint: levels, each degree's errors, taps) so that a caller can spread
    the work over several samples, and returns a :class:`TapSet`, or None (true irregular
    stamps, or too few samples for a window longer than 2d).  The window and degree per joint
    and derivative minimise the predicted error at d samples before the newest, as
    :func:`_causal_taps` (autofit's levels and error model)."""
    m = _smooth_length(len(t) - 3) + 3  # the spectra's FFT length (m - 3) 5-smooth: fast
    t, q = t[-m:], q[-m:]
    v = None if v is None else v[-m:]
    dof = q.shape[1]
    if m < 32 or np.any(np.diff(t) <= 0):
        return None
    tb = A.time_base(t, mode)
    if tb.kind != "uniform" or (mode == "auto" and not _on_clock(t, tb)):
        return None
    period = tb.period
    d = int(round(delay / period))
    yield
    mmax = order + 4
    lens = np.array([2 * h + 1 for h in A._HALVES if 2 * d < 2 * h + 1 <= m])
    if not len(lens):
        return None
    ev = lens - 1 - d  # evaluation index in each window
    hs = np.maximum(np.maximum(ev, d), 1)
    picks, weights = [], []
    for c in range(dof):
        y = q[:, c]
        sq, rho = A._levels(y, period, mmax)  # as autofit._joint_levels, in two steps
        sq = max(sq, 1e-13 * (1.0 + float(np.max(np.abs(y)))))
        sv = np.inf
        yield
        if v is not None:
            sv = max(
                A._levels(v[:, c], period, 1)[0], 1e-13 * (1.0 + float(np.max(np.abs(v[:, c]))))
            )
            yield
        wq, wv = A._weights(sq, sv)
        best = np.full(order, np.inf)
        pick = [None] * order
        for p in (order, order + 1, order + 2):
            ok = lens >= p + 2
            if not ok.any():
                continue
            su = A._sums(-ev[ok], d + 0 * ev[ok], hs[ok], 2 * p + mmax + 2)
            var, bias, _ = A._stats_from_sums(su, hs[ok] * period, wq, wv, p, order, mmax)
            mse = var + np.sum((bias * rho) ** 2, axis=-1)  # (E, order)
            for j in range(order):
                k = int(np.argmin(mse[:, j]))
                if mse[k, j] < best[j]:
                    best[j], pick[j] = mse[k, j], (p, int(lens[ok][k]))
            yield
        if wv > 0 and A._velocity_negligible(
            np.array([x[1] // 2 for x in pick]),
            np.array([x[0] for x in pick]),
            wq,
            wv,
            period,
            order,
        ):
            wv = 0.0  # the velocities lower no variance by 0.1 %: positions only (exact, faster)
        picks.append(pick)
        weights.append((wq, wv, rho))
    length = max(x[1] for pk in picks for x in pk)
    use_v = any(w[1] > 0 for w in weights)
    tq = np.zeros((d + 1, order, dof, length))
    tv = np.zeros_like(tq) if use_v else None
    sig = np.zeros((d + 1, order, dof))
    window = np.zeros((order, dof), np.int64)
    degree = np.zeros((order, dof), np.int64)
    e = np.arange(d + 1)
    for c in range(dof):
        wq, wv, rho = weights[c]
        for j in range(order):
            p, L = picks[c][j]
            window[j, c], degree[j, c] = L, p
            ei = L - 1 - e  # evaluation index in the window, per offset e
            h = np.maximum(np.maximum(ei, e), 1)
            su = A._sums(-ei, e, h, 2 * p + mmax + 2)
            var, bias, ginv = A._stats_from_sums(su, h * period, wq, wv, p, order, mmax)
            b2 = np.sum((bias[:, j] * rho) ** 2, axis=-1)
            sig[:, j, c] = np.sqrt(var[:, j] + A._PEAK * b2)
            u = (np.arange(L)[None, :] - ei[:, None]) / h[:, None]
            a, b = _taps_row(u, h * period, wq, wv, p, j, ginv)
            tq[:, j, c, length - L :] = a
            if tv is not None:
                tv[:, j, c, length - L :] = b
            yield
    return TapSet(period, d, tq, tv, sig, window, degree)


def _taps_row(u, hscale, wq, wv, p, j, ginv):
    """The taps of derivative j + 1 alone (autofit._taps' row j, powers by products rather
    than ``**``): on positions and velocities, (E, W) each, for windows u (E, W) (offsets over
    the half width), ``hscale`` (E,) s, ``ginv`` (E, p + 1, p + 1)."""
    pw = np.empty(u.shape + (p + 1,))
    pw[..., 0] = 1.0
    for k in range(1, p + 1):
        pw[..., k] = pw[..., k - 1] * u
    g = ginv[:, j + 1, :]  # (E, p + 1)
    fac = factorial(j + 1) / hscale ** (j + 1)
    tq = (wq * fac)[:, None] * (pw @ g[:, :, None])[..., 0]
    if not wv:
        return tq, np.zeros_like(tq)
    gk = g[:, 1:] * np.arange(1, p + 1)  # d/du u^k = k u^(k-1)
    tv = (wv / hscale * fac)[:, None] * (pw[..., :p] @ gk[:, :, None])[..., 0]
    return tq, tv
