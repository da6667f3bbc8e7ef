"""Self-tuning local polynomial derivatives of noisy joint samples, with a 1σ (numpy only).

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
4. The fit is linear in the data: on a uniform time base a per-joint FIR filter (applied by
   FFT), on true stamps the per-sample fit of :func:`hyperkin_ros.estimator.centered_derivatives`
   with the tuned window.  σ_j = (Var_j + 2 bias_j²)^½: the bias at a sinusoid's peak (√2 ×
   its RMS level; the window itself minimises Var + bias²).

The fit reproduces polynomials of degree ≤ p exactly, whatever the tuning; noise-free data get
the smallest windows.  :func:`auto_derivatives` is the entry point.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import factorial

import numpy as np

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


def _mad(x) -> float:
    return float(np.median(np.abs(x - np.median(x)))) if len(x) else 0.0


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
    period = float(np.median(d))
    if mode == "stamps" or n < 3:
        return TimeBase("stamps", rel, period)
    i = np.arange(n, dtype=float)
    h = n // 2
    r = rel - period * i
    if n >= 8:  # a clock slightly off the median difference: slope from the halves' medians
        period += (np.median(r[h:]) - np.median(r[:h])) / max(
            np.median(i[h:]) - np.median(i[:h]), 1
        )
        r = rel - period * i
    off = float(np.median(r))
    if mode == "auto":
        periodic = n >= _MIN_UNIFORM and _mad(r) <= 1.5 * _mad(d) / np.sqrt(2) + 1e-9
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


def tune(q, dq, period, order, n_max=None) -> Tuning:
    """Choose window and degree per joint and derivative for samples q (N, dof) (and dq or
    None) on a time base of ``period`` s (module doc, steps 2 and 3)."""
    n, dof = q.shape
    n_max = n if n_max is None else n_max
    mmax = order + 4
    cand = []  # (degree, halves, power sums) shared by the joints
    for p in (order, order + 1, order + 2):
        ok = (2 * _HALVES + 1 >= p + 3) & (2 * _HALVES + 1 <= n_max)
        halves = _HALVES[ok] if ok.any() else np.array([max(1, min((n_max - 1) // 2, 3))])
        cand.append((p, halves, _sums(-halves, halves, halves, 2 * p + mmax + 2)))
    half = np.zeros((order, dof), int)
    deg = np.zeros((order, dof), int)
    best = np.full((order, dof), np.inf)
    sqs, svs, rhos = np.zeros(dof), np.full(dof, np.inf), np.zeros((dof, mmax + 1))
    for c in range(dof):
        sqs[c], svs[c], rhos[c] = _joint_levels(
            q[:, c], None if dq is None else dq[:, c], period, mmax
        )
        wq, wv = _weights(sqs[c], svs[c])
        for p, halves, su in cand:
            var, bias, _ = _stats_from_sums(su, halves * period, wq, wv, p, order, mmax)
            mse = var + np.sum((bias * rhos[c]) ** 2, axis=-1)  # (E, order)
            e = np.argmin(mse, axis=0)
            m = mse[e, np.arange(order)]
            better = m < best[:, c]
            best[better, c] = m[better]
            half[better, c] = halves[e[better]]
            deg[better, c] = p
        if np.isfinite(svs[c]) and _velocity_negligible(
            half[:, c], deg[:, c], wq, wv, period, order
        ):
            svs[c] = np.inf  # fitting positions only changes no variance by 0.1 %: faster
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
    k = np.arange(p + 1)
    kk = k[:, None] + k[None, :]
    kl = (k[:, None] * k[None, :]).astype(float)
    wvh = wv / hscale**2  # velocity rows: observation q̇·H, noise σ_v·H
    g = wq * su[:, kk] + (wvh[:, None, None] * kl) * su[:, np.maximum(kk - 2, 0)]
    ginv = np.linalg.inv(g)
    top = min(order, p)
    jf = np.array([factorial(j) for j in range(1, top + 1)], dtype=float)
    dscale = jf / hscale[:, None] ** np.arange(1, top + 1)
    var = np.zeros((len(su), order))
    var[:, :top] = dscale**2 * np.diagonal(ginv, axis1=1, axis2=2)[:, 1 : top + 1]
    bias = np.zeros((len(su), order, mmax + 1))
    for m in range(p + 1, mmax + 1):
        rhs = wq * su[:, k + m] + (wvh[:, None] * (k * m)) * su[:, np.maximum(k + m - 2, 0)]
        dc = np.einsum("eab,eb->ea", ginv, rhs) * (hscale[:, None] ** m / factorial(m))
        bias[:, :top, m] = dscale * dc[:, 1 : top + 1]
    return var, bias, ginv


def _correlate(x, taps, v=None, vtaps=None):
    """y[i, j] = Σ_w taps[j, w] x[i + w] (+ the same of v, vtaps) for i = 0..len(x) − W, taps
    (J, W): direct for short products, else overlap-save FFT blocks of ~8 W (the blocks'
    spectra shared by the J filters)."""
    n, (nj, w) = len(x), taps.shape
    if n * w <= 200_000 or n <= 4 * w:
        y = np.stack([np.convolve(x, t[::-1], mode="valid") for t in taps], axis=1)
        if v is not None:
            y += np.stack([np.convolve(v, t[::-1], mode="valid") for t in vtaps], axis=1)
        return y
    nfft = 1 << int(np.ceil(np.log2(8 * w)))
    step = nfft - w + 1
    nb = -(-(n - w + 1) // step)
    pad = nb * step + w - 1 - n

    def spectrum(sig, tp):
        padded = np.zeros(len(sig) + pad)
        padded[: len(sig)] = sig
        blocks = np.lib.stride_tricks.sliding_window_view(padded, nfft)[::step]
        xs = np.fft.rfft(blocks, axis=1)  # (nb, F)
        return xs[None] * np.fft.rfft(tp[:, ::-1], nfft, axis=1)[:, None]  # (J, nb, F)

    f = spectrum(x, taps) if v is None else spectrum(x, taps) + spectrum(v, vtaps)
    y = np.fft.irfft(f, nfft, axis=2)[:, :, w - 1 :].reshape(nj, -1)[:, : n - w + 1]
    return y.T


@dataclass
class _Fit:
    """One joint's fit settings: weights and the levels that set the error."""

    wq: float
    wv: float
    rho: np.ndarray
    period: float
    order: int


def _one_sided(u_len, e_idx, period, p, fit, want_u=False):
    """Windows [0, L) evaluated at ``e_idx``: (u, hscale s, var, bias², ginv)."""
    mmax = fit.order + 4
    hs = np.maximum(np.maximum(e_idx, u_len - 1 - e_idx), 1)
    su = _sums(-e_idx, u_len - 1 - e_idx, hs, 2 * p + mmax + 2)
    var, bias, ginv = _stats_from_sums(su, hs * period, fit.wq, fit.wv, p, fit.order, mmax)
    u = (np.arange(u_len)[None, :] - e_idx[:, None]) / hs[:, None] if want_u else None
    return u, hs * period, var, np.sum((bias * fit.rho) ** 2, axis=-1), ginv


def _fit_values(u, hs, fit, p, ginv, qw, vw, j):
    """Derivative j (0-based) of the weighted fits of windows u (E, L) to qw (L,) (and vw)."""
    r = np.zeros((len(u), p + 1))
    acc, prev = np.ones_like(u), None  # acc = u^k, prev = u^(k-1)
    for k in range(p + 1):
        r[:, k] = fit.wq * (acc @ qw)
        if k and vw is not None and fit.wv > 0:  # velocity rows: weight (σ_v H)^-2, value q̇ H
            r[:, k] += k * (fit.wv / hs) * (prev @ vw)
        prev, acc = acc, acc * u
    c = np.einsum("ek,ek->e", ginv[:, j + 1], r)
    return c * factorial(j + 1) / hs ** (j + 1)


def _edge(qc, vc, fit, h, p, j, e_idx, cache):
    """Derivative j and σ at indices ``e_idx`` (< h) from the start of qc: the one-sided window
    [0, L) with the least error, L among 2h + 1 and the larger candidates up to 4h + 1 that
    fit (``cache``: the errors of one joint's windows, shared by its derivatives)."""
    n = len(qc)
    lens = [min(2 * h + 1, n)] + [2 * x + 1 for x in _HALVES if h < x <= 2 * h and 2 * x < n]
    key = (p, int(e_idx[0]), len(e_idx), tuple(lens))
    ne = len(e_idx)
    if key not in cache:  # every (window, index) pair in one batch
        ls, es = np.repeat(lens, ne), np.tile(e_idx, len(lens))
        _, _, var, b2, ginv = _one_sided(ls, es, fit.period, p, fit)
        shape = (len(lens), ne, -1)
        cache[key] = (
            (var + b2).reshape(shape),
            (var + _PEAK * b2).reshape(shape),
            np.maximum(np.maximum(es, ls - 1 - es), 1).reshape(len(lens), ne),  # samples
            ginv.reshape(len(lens), ne, p + 1, p + 1),
        )
    mse, sig2, hs_all, ginv_all = cache[key]
    mse, sig2 = mse[:, :, j], sig2[:, :, j]
    pick = np.argmin(mse, axis=0)
    val = np.zeros(ne)
    for g in np.unique(pick):
        rows = np.flatnonzero(pick == g)
        L, hn = lens[g], hs_all[g, rows]
        u = (np.arange(L)[None, :] - e_idx[rows, None]) / hn[:, None]
        vw = None if vc is None else vc[:L]
        val[rows] = _fit_values(u, hn * fit.period, fit, p, ginv_all[g, rows], qc[:L], vw, j)
    return val, np.sqrt(sig2[pick, np.arange(len(e_idx))])


def _apply_joint(qc, vc, fit, half, degree, emit, out, sig):
    """Derivatives and σ of one joint on a uniform grid into ``out``, ``sig`` (N, order) for the
    rows in ``emit`` (slice), each derivative j with its own half window and degree
    (2 h + 1 <= N)."""
    n, order = len(qc), fit.order
    mmax = order + 4
    cache_s, cache_e = {}, {}
    hmax = int(np.max(half[:order]))
    with_v = vc is not None and fit.wv > 0
    taps = np.zeros((2, order, 2 * hmax + 1))  # every derivative's centred taps, one width
    for j in range(order):
        h, p = int(half[j]), int(degree[j])
        u = np.arange(-h, h + 1)[None, :] / h
        hs = np.array([h * fit.period])
        su = _sums(np.array([-h]), np.array([h]), np.array([h]), 2 * p + mmax + 2)
        var, bias, ginv = _stats_from_sums(su, hs, fit.wq, fit.wv, p, order, mmax)
        tq, tv = _taps(u, hs, fit.wq, fit.wv, p, order, ginv)
        taps[0, j, hmax - h : hmax + h + 1], taps[1, j, hmax - h : hmax + h + 1] = (
            tq[0, j],
            tv[0, j],
        )
        sig[max(h, emit.start) : max(min(n - h, emit.stop), 0), j] = np.sqrt(
            var[0, j] + _PEAK * np.sum((bias[0, j] * fit.rho) ** 2)
        )
    lo, hi = max(emit.start, hmax), min(emit.stop, n - hmax)
    if hi > lo:
        vs = vc[lo - hmax : hi + hmax] if with_v else None
        out[lo:hi] = _correlate(
            qc[lo - hmax : hi + hmax], taps[0], vs, taps[1] if with_v else None
        )
    for j in range(order):  # rows interior to derivative j but within hmax of an end
        h, p = int(half[j]), int(degree[j])
        rows = np.r_[
            np.arange(max(h, emit.start), min(hmax, emit.stop, n - h)),
            np.arange(max(n - hmax, hmax, h, emit.start), min(n - h, emit.stop)),
        ]
        for i in rows:
            val = taps[0, j, hmax - h : hmax + h + 1] @ qc[i - h : i + h + 1]
            if with_v:
                val += taps[1, j, hmax - h : hmax + h + 1] @ vc[i - h : i + h + 1]
            out[i, j] = val
    for j in range(order):
        h, p = int(half[j]), int(degree[j])
        start = np.arange(emit.start, min(h, emit.stop))
        if len(start):
            out[start, j], sig[start, j] = _edge(qc, vc, fit, h, p, j, start, cache_s)
        end = np.arange(max(n - h, emit.start), emit.stop)
        if len(end):  # the end, as the start of the time-reversed joint (odd orders flip)
            val, sg = _edge(
                qc[::-1], None if vc is None else -vc[::-1], fit, h, p, j, n - 1 - end, cache_e
            )
            out[end, j], sig[end, j] = (-1.0) ** (j + 1) * val, sg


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
        tb = time_base(t[seg], time_base_mode)
        v = None if dq is None else dq[seg]
        tun = tune(q[seg], v, tb.period, order)
        if tb.kind == "uniform":
            for c in range(dof):
                wq, wv = _weights(tun.sigma_q[c], tun.sigma_v[c])
                fit = _Fit(wq, wv, tun.rho[c], tb.period, order)
                _apply_joint(
                    q[seg, c],
                    None if v is None else v[:, c],
                    fit,
                    tun.half[:, c],
                    tun.degree[:, c],
                    slice(lo - s0, hi - s0),
                    est.derivs[seg, :, c],
                    est.sigma[seg, :, c],
                )
        else:
            _stamps_fit(t[seg], q[seg], v, order, tun, est, s0, slice(lo, hi))
        est.valid[lo:hi] = True
        est.segments.append((int(s0), int(s1), tb.kind, tun))
    return est


def _stamps_fit(t, q, v, order, tun, est, s0, rows):
    """True stamps: the per-sample fit of estimator.centered_derivatives with each joint's
    tuned window and degree (of its highest derivative); velocities where they are more
    informative than the positions; σ at the tuned RMS level."""
    from .estimator import centered_derivatives

    keys = {}
    for c in range(q.shape[1]):
        h, p = int(tun.half[-1, c]), int(tun.degree[-1, c])
        use_v = (
            v is not None and tun.sigma_v[c] * h * np.median(np.diff(t)) * 1e-9 <= tun.sigma_q[c]
        )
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
        est.derivs[rows, :, cols] = d[rows.start - s0 : rows.stop - s0]
    est.sigma[rows] = tun.rms_error[None]
