"""Self-tuning local polynomial derivatives of noisy joint samples, with a 1σ (numpy; the hot
loops compiled in :mod:`hyperkin_ros._autofit_kernel` when :mod:`hyperkin_ros._jit` allows).

Per segment (stamps split at gaps longer than ``timeout``) and per joint:

1. **Time base** (:func:`time_base`): a robust line of the stamps against the sample index
   (period = median stamp difference, refined by the medians of both halves).  ``auto`` takes
   the line's times (a periodic clock plus host jitter and late stamps) when the residuals
   scatter no more than the stamp differences do (MAD(r) ≤ 1.5 MAD(Δt)/√2 + 1 ns, at least
   32 samples); true irregular sample times wander like a random walk and keep ``stamps``.
2. **Noise and signal levels** from the Hann-windowed periodogram of the detrended positions
   (and velocities) on that time base: the white-noise level σ is the median of the upper
   half of the spectrum / ln 2; the RMS of the m-th derivative ρ_m = (Σ ω^2m (S − σ²))^½ over
   the bins above 30 σ².
3. **Bandwidth and degree** per derivative j: the window W (odd, 7 … 2·MAX_HALF + 1 samples)
   and degree p ∈ {n, n + 1, n + 2} (n the order) minimising the mean squared error
   Var_j + Σ_{m = p+1, p+2} (b_jm ρ_m)² of the weighted least-squares fit (positions weighted
   1/σ_q², velocity rows 1/σ_v²: the generalised least-squares fit of both; Var and the bias
   coefficients b from the window's power sums).  The first and last W/2 samples of a segment
   use a one-sided window of the length that minimises their own error.
4. The fit is linear in the data: on a uniform time base a per-joint FIR filter (every joint
   and derivative of a chunk of ~32 768 rows by one overlap-save FFT each way, short filters
   of ≤ 17 taps in the direct form), the one-sided end rows from one fit per candidate window
   evaluated at each row; on true stamps the per-sample fit of
   :func:`hyperkin_ros.estimator.centered_derivatives` with the tuned window.
   σ_j = (Var_j + 2 bias_j²)^½: the bias at a sinusoid's peak (√2 × its RMS level; the window
   itself minimises Var + bias²).

The fit reproduces polynomials of degree ≤ p exactly, whatever the tuning; noise-free data get
the smallest windows.  :func:`auto_derivatives` is the entry point; :func:`setup_segment`
(steps 1–3) and :func:`fit_rows` (step 4) split it for streaming (the bag tools tune a segment
once and fit it in blocks).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from math import comb, factorial

import numpy as np

from . import _autofit_kernel as _K
from .jerk_sigma import max_jerk_sigma

__all__ = [
    "max_jerk_sigma",
    "TimeBase",
    "Tuning",
    "time_base",
    "tune",
    "auto_derivatives",
    "TIME_BASES",
    "Estimate",
    "min_segment",
    "SegmentSetup",
    "setup_segment",
    "fit_rows",
]

TIME_BASES = ("auto", "stamps", "uniform")
MAX_HALF = 500  # largest half window, samples
_HALVES = np.unique(np.round(np.geomspace(3, MAX_HALF, 28)).astype(int))
_MIN_UNIFORM = 32
_SPECTRUM = 16384  # Welch segment length of the level estimate, samples
_MAX_BLOCKS = 8  # Welch segments used at most
_PEAK = 2.0  # σ² = var + 2 bias²: the bias at a sinusoid's peak (√2 × its RMS), not its RMS


@dataclass(frozen=True)
class TimeBase:
    """``kind`` 'uniform' or 'stamps'; ``times`` (N,) s from the first sample; ``period`` s."""

    kind: str
    times: np.ndarray
    period: float


def _median(x) -> float:
    """np.median of a finite 1-D array (the same number), without its NaN pass."""
    n = len(x)
    h = n // 2
    if n % 2:
        return float(np.partition(x, h)[h])
    part = np.partition(x, (h - 1, h))
    return float((part[h - 1] + part[h]) / 2)


def _mad(x, med=None) -> float:
    """Median absolute deviation (``med``: the median of x, if known)."""
    if not len(x):
        return 0.0
    return _median(np.abs(x - (_median(x) if med is None else med)))


def time_base(stamps_ns, mode: str = "auto") -> TimeBase:
    """The sample times of one segment (stamps (N,) int ns, increasing); see the module doc."""
    if mode not in TIME_BASES:
        raise ValueError(f"time_base must be one of {', '.join(TIME_BASES)}, got {mode!r}")
    t = np.asarray(stamps_ns, dtype=np.int64)
    rel = (t - t[0]).astype(float) * 1e-9
    n = len(t)
    if n < 2:
        return TimeBase("stamps", rel, 1.0)
    d = np.diff(rel)
    dmed = _median(d)
    period = dmed
    if mode == "stamps" or n < 3:
        return TimeBase("stamps", rel, period)
    i = np.arange(n, dtype=float)
    h = n // 2
    r = rel - period * i
    if n >= 8:  # a clock slightly off the median difference: slope from the halves' medians
        # (of the indices h..n-1 and 0..h-1: (n + h - 1) / 2 and (h - 1) / 2)
        period += (_median(r[h:]) - _median(r[:h])) / max(n / 2, 1)
        r = rel - period * i
    off = _median(r)
    if mode == "auto":
        periodic = n >= _MIN_UNIFORM and _mad(r, off) <= 1.5 * _mad(d, dmed) / np.sqrt(2) + 1e-9
        if not periodic:
            return TimeBase("stamps", rel, period)
    return TimeBase("uniform", off + period * i, period)


def _levels(y, period, mmax, diff=3):
    """(σ, ρ (mmax + 1,)) of one signal: white-noise level and RMS of its derivatives 0..mmax
    (ρ_m for m < ``diff`` is not estimated: 0).  The periodogram (Welch, Hann segments of up to
    _SPECTRUM samples) is taken of the ``diff``-th difference and divided by
    |2 sin(ωP/2)|^(2 diff): strong slow motion then leaks little into the bins that weigh
    ω^(2m)."""
    n = min(len(y) - diff, _SPECTRUM)
    if n < 8:
        return 0.0, np.zeros(mmax + 1)
    yd = np.diff(y, diff)
    w = np.hanning(n)
    hop = n // 2
    blocks = np.lib.stride_tricks.sliding_window_view(yd, n)[::hop]  # Welch: 50 % overlap
    if len(blocks) > _MAX_BLOCKS:  # long recordings: evenly spread segments
        blocks = blocks[
            np.unique(np.linspace(0, len(blocks) - 1, _MAX_BLOCKS).round().astype(int))
        ]
    s = np.mean(np.abs(np.fft.rfft(blocks * w, axis=1)) ** 2, axis=0) / np.sum(w * w)
    kk = len(blocks)
    med = np.log(2) if kk == 1 else 1.0 - 1.0 / (3.0 * kk)  # median / mean of the averages
    k = np.arange(len(s))
    om = 2 * np.pi * k / (n * period)
    gain = np.abs(2 * np.sin(0.5 * om * period)) ** (2 * diff)
    gain[0] = np.inf
    s = s / gain
    noise = float(np.median(s[len(s) // 2 :]) / med)
    keep = s > 30 * noise  # a noise bin exceeds 30 σ² with probability e^-30
    c = np.where(2 * k == n, 1.0, 2.0)
    pw = np.where(keep, (s - noise) * c, 0.0) / n
    rho = np.array([np.sum(pw * om ** (2 * m)) if m >= diff else 0.0 for m in range(mmax + 1)])
    return float(np.sqrt(noise)), np.sqrt(rho)


def _taps(u, hscale, wq, wv, p, order, ginv):
    """Filter taps on positions and velocities: (E, order, W) each (zero rows beyond p)."""
    k = np.arange(p + 1)
    a = u[:, :, None] ** k  # (E, W, p+1)
    b = k * u[:, :, None] ** np.maximum(k - 1, 0)
    top = min(order, p)
    jf = np.array([factorial(j) for j in range(1, top + 1)], dtype=float)
    dscale = jf / hscale[:, None] ** np.arange(1, top + 1)
    gi = ginv[:, 1 : top + 1]  # (E, top, p+1)
    tq = np.zeros((len(u), order, u.shape[1]))
    tv = np.zeros_like(tq)
    tq[:, :top] = wq * np.einsum("ejk,ewk->ejw", gi, a) * dscale[:, :, None]
    # velocity rows: observation q̇·H, weight 1/(σ_v H)²; the tap on q̇ is (G⁻¹ b)_j / (σ_v² H)
    tv[:, :top] = (wv / hscale)[:, None, None] * np.einsum("ejk,ewk->ejw", gi, b)
    tv[:, :top] *= dscale[:, :, None]
    return tq, tv


@dataclass
class Tuning:
    """Per joint and derivative j (order, dof): half window ``half`` (samples), ``degree``;
    noise levels ``sigma_q`` (rad) and ``sigma_v`` (rad/s or inf: no velocities) per joint."""

    half: np.ndarray
    degree: np.ndarray
    sigma_q: np.ndarray
    sigma_v: np.ndarray
    rms_error: np.ndarray  # (order, dof) predicted RMS error of each derivative (units/s^j)
    rho: np.ndarray  # (dof, order + 5) RMS of the derivatives 0..order+4 (units/s^m)


def _weights(sq, sv):
    return 1.0 / sq**2, (0.0 if not np.isfinite(sv) else 1.0 / sv**2)


_TABLE: dict = {}


def _power_table(rmax: int, xmax: int) -> np.ndarray:
    """T[r, x] = Σ_{o=1..x} o^r (r ≤ rmax, x ≤ xmax), cached."""
    t = _TABLE.get("t")
    if t is None or t.shape[0] <= rmax or t.shape[1] <= xmax:
        r = max(rmax, 24)
        x = max(xmax, 2 * MAX_HALF + 2, 0 if t is None else t.shape[1] - 1)
        o = np.arange(x + 1, dtype=float)
        t = np.cumsum(o[None, :] ** np.arange(r + 1)[:, None], axis=1)
        t[0] -= 1.0  # 0^0 is not part of Σ_{o ≥ 1}
        _TABLE["t"] = t
    return t


def _sums(lo, hi, hs, rmax):
    """Σ_{o=lo..hi} (o / hs)^r for r = 0..rmax, integer offsets lo ≤ 0 ≤ hi (arrays (E,)):
    (E, rmax + 1), from prefix sums of o^r."""
    lo, hi = np.asarray(lo, int), np.asarray(hi, int)
    t = _power_table(rmax, int(max(hi.max(), -lo.min())))
    r = np.arange(rmax + 1)
    s = t[r][:, hi].T + ((-1.0) ** r) * t[r][:, -lo].T
    s[:, 0] += 1.0
    return s / np.asarray(hs, float)[:, None] ** r


_HANN: dict = {}


def _hann(n: int):
    """(Hann window (n,), Σ w²), cached."""
    w = _HANN.get(n)
    if w is None:
        win = np.hanning(n)
        w = _HANN[n] = (win, float(np.sum(win * win)))
    return w


def _levels_cols(y, period, mmax, diff=3):
    """:func:`_levels` of every column of y (N, k) at once: (σ (k,), ρ (k, mmax + 1)).  Only
    the Welch segments used are differenced."""
    nall, kc = y.shape
    n = min(nall - diff, _SPECTRUM)
    if n < 8:
        return np.zeros(kc), np.zeros((kc, mmax + 1))
    hop = n // 2
    count = (nall - diff - n) // hop + 1  # Welch segments at 50 % overlap
    picks = np.arange(count)
    if count > _MAX_BLOCKS:  # long recordings: evenly spread segments
        picks = np.unique(np.linspace(0, count - 1, _MAX_BLOCKS).round().astype(int))
    w, ww = _hann(n)
    blocks = np.empty((kc, len(picks), n))
    for i, b in enumerate(picks * hop):
        blocks[:, i] = np.diff(y[b : b + n + diff].T, diff, axis=1)
    blocks *= w
    f = np.fft.rfft(blocks, axis=2)
    s = np.mean(f.real**2 + f.imag**2, axis=1) / ww  # (k, F)
    kk = len(picks)
    med = np.log(2) if kk == 1 else 1.0 - 1.0 / (3.0 * kk)  # median / mean of the averages
    gain, c, omp = _spectrum_tables(n, diff, mmax)
    s /= gain
    upper = s[:, s.shape[1] // 2 :]  # its median per row (np.median's number)
    h = upper.shape[1] // 2
    part = np.partition(upper, (h - 1, h), axis=1)
    mid = part[:, h] if upper.shape[1] % 2 else (part[:, h - 1] + part[:, h]) / 2
    noise = mid / med
    rho = np.zeros((kc, mmax + 1))
    if mmax >= diff:
        keep = s > 30 * noise[:, None]  # a noise bin exceeds 30 σ² with probability e^-30
        pw = np.where(keep, (s - noise[:, None]) * c, 0.0) / n
        rho[:, diff:] = (pw @ omp) / period ** (2 * np.arange(diff, mmax + 1))
    return np.sqrt(noise), np.sqrt(rho)


def _spectrum_tables(n, diff, mmax):
    """Per Welch length n (cached): the gain |2 sin(ωP/2)|^(2 diff) of the difference (inf at
    0), the one-sided weights (1 at Nyquist, else 2), and (ωP)^(2m) for m = diff..mmax."""
    key = (n, diff, mmax)
    hit = _HANN.get(key)
    if hit is None:
        k = np.arange(n // 2 + 1)
        omp = 2 * np.pi * k / n  # ω P
        gain = np.abs(2 * np.sin(0.5 * omp)) ** (2 * diff)
        gain[0] = np.inf
        c = np.where(2 * k == n, 1.0, 2.0)
        hit = _HANN[key] = (gain, c, omp[:, None] ** (2 * np.arange(diff, max(mmax, diff) + 1)))
    return hit


def _floored(sig, y):
    """max(σ_c, 1e-13 (1 + max |y_c|)) per column c: the rounding level (the per-column maxima
    only where the largest |y| of all columns could raise the floor above σ)."""
    top = max(float(y.max()), -float(y.min()))
    low = sig < 1e-13 * (1.0 + top)
    if low.any():
        col = np.flatnonzero(low)
        if _K.AVAILABLE:
            ymax = np.zeros(len(col))
            _K.col_absmax(y, col, ymax)
        else:
            ymax = np.maximum(y[:, col].max(axis=0), -y[:, col].min(axis=0))
        sig = sig.copy()
        sig[col] = np.maximum(sig[col], 1e-13 * (1.0 + ymax))
    return sig


def tune(q, dq, period, order, n_max=None) -> Tuning:
    """Choose window and degree per joint and derivative for samples q (N, dof) (and dq or
    None) on a time base of ``period`` s (module doc, steps 2 and 3); every joint at once."""
    n, dof = q.shape
    n_max = n if n_max is None else n_max
    mmax = order + 4
    sqs, rhos = _levels_cols(q, period, mmax)
    sqs = _floored(sqs, q)
    svs = np.full(dof, np.inf)
    if dq is not None:
        svs = _floored(_levels_cols(dq, period, 1)[0], dq)
    wq = 1.0 / sqs**2
    wv = np.where(np.isfinite(svs), 1.0 / svs**2, 0.0)
    half = np.zeros((order, dof), int)
    deg = np.zeros((order, dof), int)
    best = np.full((order, dof), np.inf)
    var1, var0 = np.zeros((order, dof)), np.zeros((order, dof))  # chosen: with / without v
    cols = np.arange(dof)
    for p in (order, order + 1, order + 2):
        ok = (2 * _HALVES + 1 >= p + 3) & (2 * _HALVES + 1 <= n_max)
        halves = _HALVES[ok] if ok.any() else np.array([max(1, min((n_max - 1) // 2, 3))])
        ne = len(halves)
        su = _sums(-halves, halves, halves, 2 * p + mmax + 2)
        hs = halves * period
        var, bias, _ = _stats_from_sums(
            np.tile(su, (dof, 1)), np.tile(hs, dof), np.repeat(wq, ne), np.repeat(wv, ne),
            p, order, mmax,
        )  # fmt: skip
        var = var.reshape(dof, ne, order)
        bias = bias.reshape(dof, ne, order, mmax + 1)
        mse = var + np.sum((bias * rhos[:, None, None, :]) ** 2, axis=-1)  # (dof, E, order)
        e = np.argmin(mse, axis=1)  # (dof, order)
        m = np.take_along_axis(mse, e[:, None, :], axis=1)[:, 0].T  # (order, dof)
        better = m < best
        best[better] = m[better]
        half[better] = halves[e.T[better]]
        deg[better] = p
        var1[better] = np.take_along_axis(var, e[:, None, :], axis=1)[:, 0].T[better]
        if dq is not None:  # positions only: the variance scales with 1 / wq
            v0 = _stats_from_sums(su, hs, 1.0, 0.0, p, order, p)[0]  # (E, order)
            var0[better] = (v0[e.T, np.arange(order)[:, None]] / wq[cols])[better]
    if dq is not None:  # fitting positions only changes no variance by 0.1 %: faster
        svs[np.all(var0 <= 1.001 * var1, axis=0)] = np.inf
    return Tuning(half, deg, sqs, svs, np.sqrt(best), rhos)


def _velocity_negligible(half, deg, wq, wv, period, order):
    """The velocity rows lower no derivative's variance by more than 0.1 % at its window."""
    for j in range(order):
        h, p = int(half[j]), int(deg[j])
        su = _sums(np.array([-h]), np.array([h]), np.array([h]), 2 * p + 2)
        hs = np.array([h * period])
        v1 = _stats_from_sums(su, hs, wq, wv, p, order, p)[0][0, j]
        v0 = _stats_from_sums(su, hs, wq, 0.0, p, order, p)[0][0, j]
        if v0 > 1.001 * v1:
            return False
    return True


def _joint_levels(y, v, period, mmax):
    """(σ_q, σ_v (inf: no velocities), ρ) of one joint, with floors at rounding level."""
    sq, rho = _levels(y, period, mmax)
    sq = max(sq, 1e-13 * (1.0 + float(np.max(np.abs(y)))))
    if v is None:
        return sq, np.inf, rho
    sv = max(_levels(v, period, 1)[0], 1e-13 * (1.0 + float(np.max(np.abs(v)))))
    return sq, sv, rho


def _stats_from_sums(su, hscale, wq, wv, p, order, mmax):
    """Weighted degree-p fits of windows evaluated at u = 0, from the power sums ``su``
    (E, R) of u = offset / scale: (var (E, order) of the derivatives j = 1..order (units²/s^2j),
    bias coefficients (E, order, mmax + 1) on the m-th derivative's level, G⁻¹ (E, p+1, p+1));
    ``hscale`` (E,) s per unit of u; weights ``wq``, ``wv`` scalars or (E,) per window."""
    k = np.arange(p + 1)
    kk = k[:, None] + k[None, :]
    kl = (k[:, None] * k[None, :]).astype(float)
    wq = np.broadcast_to(np.asarray(wq, float), hscale.shape)  # per row or one for all
    wvh = wv / hscale**2  # velocity rows: observation q̇·H, noise σ_v·H
    g = wq[:, None, None] * su[:, kk] + (wvh[:, None, None] * kl) * su[:, np.maximum(kk - 2, 0)]
    ginv = np.linalg.inv(g)
    top = min(order, p)
    jf = np.array([factorial(j) for j in range(1, top + 1)], dtype=float)
    dscale = jf / hscale[:, None] ** np.arange(1, top + 1)
    var = np.zeros((len(su), order))
    var[:, :top] = dscale**2 * np.diagonal(ginv, axis1=1, axis2=2)[:, 1 : top + 1]
    bias = np.zeros((len(su), order, mmax + 1))
    for m in range(p + 1, mmax + 1):
        rhs = (
            wq[:, None] * su[:, k + m] + (wvh[:, None] * (k * m)) * su[:, np.maximum(k + m - 2, 0)]
        )
        dc = np.einsum("eab,eb->ea", ginv, rhs) * (hscale[:, None] ** m / factorial(m))
        bias[:, :top, m] = dscale * dc[:, 1 : top + 1]
    return var, bias, ginv


_CHUNK = 1 << 15  # output rows per FFT chunk (its spectra stay in the cache)
_DIRECT_MAX = 17  # longest filter applied in the direct form (compiled) instead of by FFT


def _fft_size(w: int) -> int:
    """Overlap-save FFT length for taps of width ``w``: a power of two ≥ 4 w (≥ 64)."""
    return max(64, 1 << int(np.ceil(np.log2(4 * w))))


def _fir(q, v, tq, tv, lo, hi, out):
    """out[i, j, c] = Σ_w tq[c, j, w] q[i − H + w, c] (+ the same of tv and v) for rows
    lo ≤ i < hi, W = 2 H + 1 taps, q and v taken as 0 outside their N rows: overlap-save FFT
    over chunks of ~_CHUNK rows, every joint and derivative of a chunk in one transform call
    each way (the spectrum of a joint's block shared by its derivatives).  The positions enter
    minus the chunk's first row (a derivative's taps sum to zero: rounding only)."""
    n, dof = q.shape
    w = tq.shape[2]
    hw = (w - 1) // 2
    ns = 1 if v is None else 2
    order = tq.shape[1]
    direct = _K.AVAILABLE and w <= _DIRECT_MAX
    if direct:  # short filters: the direct form (compiled), one "block" per chunk
        step = nfft = per = _CHUNK
        taps = np.ascontiguousarray(np.stack([tq, tv][:ns]))
    else:
        nfft = _fft_size(w)
        step = nfft - w + 1
        per = max(1, _CHUNK // step) * step
        tspec = np.fft.rfft(np.stack([tq, tv][:ns])[..., ::-1], nfft, axis=3)
        nf = tspec.shape[3]
        xs = _scratch("fir_xs", (ns, dof, per // step, nf), complex)
        spec = _scratch("fir_spec", (dof, order, per // step, nf), complex)
    buf = _scratch("fir_buf", (ns, dof, per + w - 1))
    y = _scratch("fir_y", (dof, order, per // step, nfft))
    for r0 in range(lo, hi, per):
        r1 = min(hi, r0 + per)
        nb = -(-(r1 - r0) // step)
        a = r0 - hw  # source row of buf[..., 0]
        top = (r1 - r0 if direct else nb * step) + w - 1  # columns used
        sa, sb = max(a, 0), min(a + top, n)
        buf[..., : sa - a] = 0.0
        buf[..., sb - a : top] = 0.0
        buf[0, :, sa - a : sb - a] = (q[sa:sb] - q[min(max(r0, 0), n - 1)]).T
        if v is not None:
            buf[1, :, sa - a : sb - a] = v[sa:sb].T
        if direct:
            _K.direct_rows(buf, taps, r1 - r0, y.reshape(dof, order, per))
            _K.scatter_rows(y, 0, step, r1 - r0, out, r0)
            continue
        frames = np.lib.stride_tricks.sliding_window_view(buf, nfft, axis=2)[
            :, :, : nb * step : step
        ]
        np.fft.rfft(frames, axis=3, out=xs[:, :, :nb])  # (S, dof, nb, F)
        if _K.AVAILABLE:
            _K.spectral_mac(xs[:, :, :nb], tspec, spec[:, :, :nb])
        else:
            np.multiply(xs[0][:, None, :nb], tspec[0][:, :, None], out=spec[:, :, :nb])
            for s in range(1, ns):
                spec[:, :, :nb] += xs[s][:, None, :nb] * tspec[s][:, :, None]
        np.fft.irfft(spec[:, :, :nb], nfft, axis=3, out=y[:, :, :nb])  # (dof, order, nb, nfft)
        if _K.AVAILABLE:
            _K.scatter_rows(y[:, :, :nb], w - 1, step, r1 - r0, out, r0)
        else:
            yv = y[:, :, :nb, w - 1 :].reshape(dof, order, -1)[:, :, : r1 - r0]
            out[r0:r1] = yv.transpose(2, 1, 0)


_LOCAL = threading.local()


def _scratch(name, shape, dtype=float):
    """A reusable array of this thread (contents undefined): the FIR's chunk buffers are not
    allocated (and page-faulted) again on every call."""
    bufs = _LOCAL.__dict__.setdefault("bufs", {})
    size = int(np.prod(shape))
    b = bufs.get(name)
    if b is None or b.size < size or b.dtype != np.dtype(dtype):
        b = bufs[name] = np.empty(size, dtype)
    return b[:size].reshape(shape)


@dataclass
class _Fit:
    """One joint's fit settings: weights and the levels that set the error."""

    wq: float
    wv: float
    rho: np.ndarray
    period: float
    order: int


def _window_fits(q, v, fits, wins, period, mmax, width):
    """The one-sided windows ``wins`` {(joint, end, degree p, length L): id} fitted: degree,
    centre c, scale s (samples), G⁻¹ (Wn, width, width), β (Wn, width) in the basis u^k,
    u = (o − c) / s, and the power sums S_r of u (Wn, R).  End 1 is the time-reversed joint
    (velocities negated); positions enter minus the end sample (derivatives unchanged)."""
    nw = len(wins)
    rmax = 2 * (width - 1) + mmax + 2
    keys = sorted(wins, key=wins.get)
    wp = np.array([k[2] for k in keys], np.int64)
    lens = np.array([k[3] for k in keys], np.int64)
    wc = (lens - 1) // 2
    ws = np.maximum(wc, 1)
    ginv = np.zeros((nw, width, width))
    beta = np.zeros((nw, width))
    su = _sums(-wc, wc, ws, rmax)
    hs = ws * period
    for p in np.unique(wp):
        g_ids = np.flatnonzero(wp == p)
        k = np.arange(p + 1)
        kk = k[:, None] + k[None, :]
        wq = np.array([fits[keys[i][0]].wq for i in g_ids])
        wvh = np.array([fits[keys[i][0]].wv for i in g_ids]) / hs[g_ids] ** 2
        s = su[g_ids]
        g = (
            wq[:, None, None] * s[:, kk]
            + (wvh[:, None, None] * (k[:, None] * k[None, :])) * s[:, np.maximum(kk - 2, 0)]
        )
        ginv[g_ids, : p + 1, : p + 1] = np.linalg.inv(g)
    # data moments Σ_o u^k x_o and Σ_o u^k v_o of every window at once (zero beyond its length)
    lmax = int(lens.max())
    ce = np.array([2 * k[0] + k[1] for k in keys])
    x = np.empty((2, lmax, q.shape[1]))
    x[0], x[1] = q[:lmax] - q[0], q[::-1][:lmax] - q[-1]
    xw = x.transpose(2, 0, 1).reshape(-1, lmax)[ce]  # (Wn, L)
    wq = np.array([fits[k[0]].wq for k in keys])
    wvh = np.array([fits[k[0]].wv for k in keys]) / hs  # velocity rows: weight (σ_v H)^-2
    if v is not None:
        y = np.empty_like(x)
        y[0], y[1] = v[:lmax], -v[::-1][:lmax]
        vw = y.transpose(2, 0, 1).reshape(-1, lmax)[ce]
    o = np.arange(lmax)
    u = (o[None, :] - wc[:, None]) / ws[:, None]
    upow = (o[None, :] < lens[:, None]).astype(float)  # u^k inside each window
    r = np.zeros((nw, width))
    for k in range(width):
        r[:, k] += wq * np.einsum("wl,wl->w", upow, xw)
        if v is not None and k + 1 < width:  # value q̇ H on the row of u^(k+1)
            r[:, k + 1] += (k + 1) * wvh * np.einsum("wl,wl->w", upow, vw)
        upow *= u
    beta[:] = np.einsum("wab,wb->wa", ginv, r)  # zero beyond each window's degree
    return wp, wc, ws, ginv, beta, su


def _edges(q, v, fits, tun, order, emit, out, sig):
    """The first and last h rows (those in ``emit``) of every joint's derivative j: one-sided
    fits, the window length per row minimising the predicted error (L among 2h + 1 and the
    larger candidates up to 4h + 1 that fit); the end as the start of the time-reversed joint
    (odd orders flip)."""
    n, dof = q.shape
    mmax = order + 4
    tasks, wins = [], {}
    for c in range(dof):
        for end in (0, 1):
            for j in range(order):
                h, p = int(tun.half[j, c]), int(tun.degree[j, c])
                if end == 0:
                    e0, e1 = emit.start, min(h, emit.stop)
                else:
                    e0, e1 = max(n - emit.stop, 0), min(h, n - emit.start)
                if e1 <= e0:
                    continue
                lens = [min(2 * h + 1, n)]
                lens += [2 * y + 1 for y in _HALVES if h < y <= 2 * h and 2 * y < n]
                ids = [wins.setdefault((c, end, p, L), len(wins)) for L in lens]
                tasks.append((c, end, j, e0, e1, ids))
    if not tasks:
        return
    width = int(np.max(tun.degree)) + 1
    wp, wc, ws, ginv, beta, su = _window_fits(q, v, fits, wins, fits[0].period, mmax, width)
    nt = len(tasks)
    t_j = np.array([t[2] for t in tasks], np.int64)
    t_f = np.array([t[0] for t in tasks], np.int64)
    t_e0 = np.array([t[3] for t in tasks], np.int64)
    t_e1 = np.array([t[4] for t in tasks], np.int64)
    t_nw = np.array([len(t[5]) for t in tasks], np.int64)
    t_win = np.zeros((nt, int(t_nw.max())), np.int64)
    for i, t in enumerate(tasks):
        t_win[i, : len(t[5])] = t[5]
    wq = np.array([f.wq for f in fits])
    wv = np.array([f.wv for f in fits])
    rho = np.stack([f.rho for f in fits])
    val = np.zeros((nt, int(np.max(t_e1 - t_e0))))
    sig2 = np.zeros_like(val)
    args = (t_j, t_f, t_e0, t_e1, t_win, t_nw, wp, wc, ws, ginv, beta, su, wq, wv, rho)
    if _K.AVAILABLE:
        binom = np.array([[comb(a, b) for b in range(su.shape[1])] for a in range(su.shape[1])])
        _K.edge_eval(*args, fits[0].period, mmax, _PEAK, binom.astype(float), val, sig2)
    else:
        _edge_eval_numpy(*args, fits[0].period, mmax, val, sig2)
    for i, (c, end, j, e0, e1, _) in enumerate(tasks):
        e = np.arange(e0, e1)
        rows = e if end == 0 else n - 1 - e
        sgn = 1.0 if end == 0 else (-1.0) ** (j + 1)
        out[rows, j, c] = sgn * val[i, : e1 - e0]
        sig[rows, j, c] = np.sqrt(sig2[i, : e1 - e0])


def _edge_eval_numpy(
    t_j, t_f, t_e0, t_e1, t_win, t_nw, wp, wc, ws, ginv, beta, su, wq, wv, rho, period, mmax,
    val, sig2,
):  # fmt: skip
    """:func:`hyperkin_ros._autofit_kernel.edge_eval` vectorised over the indices (the numpy
    reference path, same formulas)."""
    for t in range(len(t_j)):
        jd, f = int(t_j[t]) + 1, int(t_f[t])
        e = np.arange(t_e0[t], t_e1[t])
        ne = len(e)
        best = np.full(ne, np.inf)
        for a in range(t_nw[t]):
            w = int(t_win[t, a])
            p, s = int(wp[w]), float(ws[w])
            hs = s * period
            k = np.arange(p + 1)
            fall = np.array([factorial(i) / factorial(i - jd) if i >= jd else 0.0 for i in k])
            ue = (e - wc[w]) / s
            d = fall * ue[:, None] ** np.maximum(k - jd, 0) / hs**jd  # (E, p+1)
            dg = d @ ginv[w, : p + 1, : p + 1]
            var = np.einsum("ek,ek->e", dg, d)
            b2 = np.zeros(ne)
            for m in range(p + 1, mmax + 1):  # the fit's response to (t − t_e)^m / m!
                rhs = wq[f] * hs**m / factorial(m) * _moments(su[w], ue, m, p)
                mv = np.zeros_like(rhs)
                mv[:, 1:] = _moments(su[w], ue, m - 1, p)[:, :-1]
                rhs += wv[f] / hs * hs ** (m - 1) / factorial(m - 1) * k * mv
                b2 += (np.einsum("ek,ek->e", dg, rhs) * rho[f, m]) ** 2
            mse = var + b2
            take = mse < best
            best[take] = mse[take]
            val[t, :ne][take] = (d @ beta[w, : p + 1])[take]
            sig2[t, :ne][take] = (var + _PEAK * b2)[take]


def _moments(su, ue, mm, p):
    """(E, p+1): Σ_o u^k (u − u_e)^mm from the power sums ``su`` (binomial theorem)."""
    r = np.arange(mm + 1)
    coef = np.array([comb(mm, i) for i in r]) * (-ue[:, None]) ** (mm - r)  # (E, mm+1)
    return coef @ su[np.arange(p + 1)[None, :] + r[:, None]]


def _centred_taps(fits, tun, order):
    """Centred FIR taps of every joint and derivative on positions and velocities (dof, order,
    2 H + 1) each (H the largest half window; zero beyond a derivative's own h), and their σ
    (order, dof) = (var + _PEAK Σ_m (b_m ρ_m)²)^½; the fits batched per degree."""
    dof, mmax, period = len(fits), order + 4, fits[0].period
    hmax = int(np.max(tun.half[:order]))
    tq = np.zeros((dof, order, 2 * hmax + 1))
    tv = np.zeros_like(tq)
    sig_c = np.zeros((order, dof))
    wq = np.array([f.wq for f in fits])
    wv = np.array([f.wv for f in fits])
    rho = np.stack([f.rho for f in fits])
    o = np.arange(-hmax, hmax + 1)
    for p in np.unique(tun.degree[:order]):
        jj, cc = np.nonzero(tun.degree[:order] == p)
        h = tun.half[jj, cc].astype(int)
        hs = h * period
        su = _sums(-h, h, h, 2 * p + mmax + 2)
        var, bias, ginv = _stats_from_sums(su, hs, wq[cc], wv[cc], p, order, mmax)
        rows = np.arange(len(h))
        sig_c[jj, cc] = np.sqrt(
            var[rows, jj] + _PEAK * np.sum((bias[rows, jj] * rho[cc]) ** 2, axis=-1)
        )
        gi = ginv[rows, jj + 1]  # (E, p+1): the row of derivative j
        dscale = np.array([factorial(j + 1) for j in jj]) / hs ** (jj + 1)
        u = o[None, :] / h[:, None]
        upow = (np.abs(o)[None, :] <= h[:, None]).astype(float)  # u^k inside each window
        aq, av = np.zeros((len(h), len(o))), np.zeros((len(h), len(o)))
        for k in range(p + 1):
            aq += gi[:, k, None] * upow
            if k < p:  # the tap on q̇: Σ_k (G⁻¹)_jk k u^(k−1)
                av += ((k + 1) * gi[:, k + 1])[:, None] * upow
            upow *= u
        tq[cc, jj] = (wq[cc] * dscale)[:, None] * aq
        # velocity rows: observation q̇·H, weight 1/(σ_v H)²; the tap on q̇ is (G⁻¹ b)_j / (σ_v² H)
        tv[cc, jj] = (wv[cc] / hs * dscale)[:, None] * av
    return tq, tv, sig_c


def _uniform_fit(q, v, tun, period, order, emit, out, sig):
    """Derivatives and σ of one segment on a uniform grid (q, v (N, dof), v or None) into
    ``out``, ``sig`` (N, order, dof) for the rows in ``emit``: each joint's derivative j with
    its own half window h and degree (2 h + 1 ≤ N); centred FIR taps inside, one-sided fits in
    the first and last h rows."""
    dof = q.shape[1]
    fits = []
    for c in range(dof):
        wq, wv = _weights(tun.sigma_q[c], tun.sigma_v[c])
        fits.append(_Fit(wq, 0.0 if v is None else wv, tun.rho[c], period, order))
    tq, tv, sig_c = _centred_taps(fits, tun, order)
    with_v = v is not None and any(f.wv > 0 for f in fits)
    sig[emit] = sig_c
    _fir(q, v if with_v else None, tq, tv, emit.start, emit.stop, out)
    _edges(q, v if with_v else None, fits, tun, order, emit, out, sig)


@dataclass
class Estimate:
    """``derivs`` and ``sigma`` (N, order, dof): derivatives q̇, q̈, q⃛, … and their 1σ; ``valid``
    (N,): False in segments too short for a fit (rows zero); ``segments``: [(start, stop,
    time base kind, Tuning)]."""

    derivs: np.ndarray
    sigma: np.ndarray
    valid: np.ndarray
    segments: list


def min_segment(order: int) -> int:
    """Fewest samples of a segment the self-tuning fit takes (a degree-``order`` window)."""
    return 2 * ((order + 3) // 2) + 1


def auto_derivatives(
    stamps_ns,
    q,
    order: int,
    *,
    dq=None,
    timeout: float = 0.1,
    time_base_mode: str = "auto",
    emit: slice | None = None,
) -> Estimate:
    """Self-tuned centred derivatives (module doc) of a recording: ``stamps_ns`` (N,) int ns,
    strictly increasing, ``q`` (N, dof), optional measured velocities ``dq`` (N, dof).  Only the
    rows in ``emit`` (default all) are computed (the others stay zero)."""
    from .estimator import _checked

    t, q, dq = _checked(stamps_ns, q, dq)
    if time_base_mode not in TIME_BASES:
        raise ValueError(
            f"time_base must be one of {', '.join(TIME_BASES)}, got {time_base_mode!r}"
        )
    n_all, dof = q.shape
    emit = slice(0, n_all) if emit is None else slice(*emit.indices(n_all)[:2])
    est = Estimate(
        np.zeros((n_all, order, dof)), np.zeros((n_all, order, dof)), np.zeros(n_all, bool), []
    )
    cuts = np.flatnonzero(np.diff(t) > int(round(timeout * 1e9))) + 1
    bounds = np.r_[0, cuts, n_all]
    for s0, s1 in zip(bounds[:-1], bounds[1:]):
        lo, hi = max(s0, emit.start), min(s1, emit.stop)
        if hi <= lo or s1 - s0 < min_segment(order):
            continue
        seg = slice(s0, s1)
        v = None if dq is None else dq[seg]
        setup = setup_segment(t[seg], q[seg], order, dq=v, time_base_mode=time_base_mode)
        fit_rows(
            setup, t[seg], q[seg], v, slice(lo - s0, hi - s0), est.derivs[seg], est.sigma[seg]
        )
        est.valid[lo:hi] = True
        est.segments.append((int(s0), int(s1), setup.kind, setup.tuning))
    return est


@dataclass
class SegmentSetup:
    """One segment's fixed settings: time base ``kind`` ('uniform' or 'stamps'), ``period`` s,
    the median stamp difference ``dt`` s, the ``tuning`` (and, filled on first use, the centred
    taps of a uniform grid per use of velocities)."""

    kind: str
    period: float
    dt: float
    tuning: Tuning
    taps: dict = field(default_factory=dict)


def setup_segment(stamps_ns, q, order, *, dq=None, time_base_mode="auto") -> SegmentSetup:
    """Time base and tuning of one segment from its samples (stamps (N,) int ns increasing, q
    (N, dof), dq or None): the steps 1–3 of the module doc."""
    tb = time_base(stamps_ns, time_base_mode)
    dt = float(_median(np.diff(np.asarray(stamps_ns, np.int64)))) * 1e-9 if len(q) > 1 else 0.0
    return SegmentSetup(tb.kind, tb.period, dt, tune(q, dq, tb.period, order))


def fit_rows(setup: SegmentSetup, stamps_ns, q, dq, emit: slice, out, sig) -> None:
    """Step 4 of the module doc with a segment's ``setup``: derivatives and σ of the rows
    ``emit`` of samples (stamps (N,) ns, q (N, dof), dq or None) into ``out``, ``sig``
    (N, order, dof).  The first and last rows are taken as the segment's ends: the samples may
    be a stretch of a longer segment, with at least the largest window's half (≤ MAX_HALF)
    of context beside the emitted rows that are not at its ends."""
    order = out.shape[1]
    tun = setup.tuning
    if setup.kind != "uniform":
        _stamps_fit(np.asarray(stamps_ns, np.int64), q, dq, order, tun, setup.dt, emit, out, sig)
        return
    with_v = dq is not None and bool(np.any(np.isfinite(tun.sigma_v)))
    taps = setup.taps.get(with_v)
    if taps is None:
        fits = []
        for c in range(q.shape[1]):
            wq, wv = _weights(tun.sigma_q[c], tun.sigma_v[c])
            fits.append(_Fit(wq, wv if with_v else 0.0, tun.rho[c], setup.period, order))
        taps = setup.taps[with_v] = (fits, *_centred_taps(fits, tun, order))
    fits, tq, tv, sig_c = taps
    sig[emit] = sig_c
    _fir(q, dq if with_v else None, tq, tv, emit.start, emit.stop, out)
    _edges(q, dq if with_v else None, fits, tun, order, emit, out, sig)


def _stamps_fit(t, q, v, order, tun, dt, emit, out, sig):
    """True stamps: the per-sample fit of estimator.centered_derivatives with each joint's
    tuned window and degree (of its highest derivative); velocities where they are more
    informative than the positions (``dt`` s the median stamp difference); σ at the tuned RMS
    level; the rows ``emit`` into ``out``, ``sig`` (N, order, dof)."""
    from .estimator import centered_derivatives

    keys = {}
    for c in range(q.shape[1]):
        h, p = int(tun.half[-1, c]), int(tun.degree[-1, c])
        use_v = v is not None and tun.sigma_v[c] * h * dt <= tun.sigma_q[c]
        keys.setdefault((h, p, use_v), []).append(c)
    for (h, p, use_v), cols in keys.items():
        d, _ = centered_derivatives(
            t,
            q[:, cols],
            order,
            window=2 * h + 1,
            degree=p,
            timeout=1e9,
            dq=v[:, cols] if use_v else None,
        )
        out[emit, :, cols] = d[emit]
    sig[emit] = tun.rms_error[None]
