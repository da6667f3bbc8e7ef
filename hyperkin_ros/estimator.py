"""Joint-derivative estimation from sampled positions (numpy only).

A local polynomial least-squares fit in the style of Savitzky–Golay, but over
the *real*, non-uniform sample stamps: over a window of samples (t_i, q_i) —
and, when available, measured velocities q̇_i — fit per joint

    q(t) ≈ Σ_{k=0..d} c_k x^k,     x an affine map of t onto [-1, 1] over the window

and read the derivatives at the evaluation stamp t* off the coefficients
(0 for j > d).  The centred, scaled variable keeps the Vandermonde matrix well
conditioned; stamps are integer nanoseconds, differenced before
conversion to float, so the ~1e9 s epoch does not eat digits.

The fit is exact (to rounding) whenever the samples come from a polynomial of
degree ≤ d: the least-squares system is then consistent and has the true
coefficients as its unique solution (at least d + 1 distinct stamps, or
⌈(d + 1)/2⌉ when velocities are fitted too, as in Hermite interpolation).

* :class:`CausalPolyEstimator`: online, for a live stream; the window is the
  last W samples and t* is the newest stamp (so it only uses the past).  A gap
  longer than ``timeout`` between consecutive stamps resets the window (no
  differentiation across a publisher restart); a stamp that does not increase
  is refused (``ValueError``) and leaves the window untouched.
* :func:`centered_derivatives`: offline, for recorded data (e.g. a bag): the
  window is centred on each sample (shifted at the ends of a segment), with
  the same gap splitting.  Batched with numpy; no per-sample Python fit.
* :class:`StreamEstimator`: the node's streaming estimator — self-tuned on a
  periodic clock (:mod:`.causal_autofit`), answering each sample once,
  ``delay`` s after it with samples on both sides, with a 1σ beside every
  derivative; compiled per-sample work (:mod:`._estimator_kernel`).
"""

from __future__ import annotations

from math import factorial

import numpy as np

__all__ = [
    "Answers",
    "CausalPolyEstimator",
    "StreamEstimator",
    "centered_derivatives",
    "min_samples",
]


def min_samples(degree: int, with_velocity: bool) -> int:
    """Fewest distinct stamps that determine a degree-``degree`` fit."""
    return max(2, -(-(degree + 1) // 2)) if with_velocity else max(2, degree + 1)


def _design(tau: np.ndarray, degree: int, with_velocity: bool) -> np.ndarray:
    """Rows [τ^k] (positions) and, with velocities, [k τ^(k-1)] (velocities × h):
    (..., m·(1|2), d+1)."""
    k = np.arange(degree + 1)
    pos = tau[..., None] ** k
    if not with_velocity:
        return pos
    km1 = np.maximum(k - 1, 0)
    vel = k * tau[..., None] ** km1
    return np.concatenate([pos, vel], axis=-2)


def _derivative_scale(order: int, degree: int, h) -> np.ndarray:
    """j! / h^j for j = 1..order (zero rows beyond the degree): (..., order)."""
    j = np.arange(1, order + 1)
    fact = np.array([float(factorial(int(x))) for x in j])
    h = np.asarray(h, dtype=float)[..., None]
    return np.where(j <= degree, fact / h**j, 0.0)


class CausalPolyEstimator:
    """Online causal polynomial derivative estimator over the last ``window`` samples.

    ``update(stamp_ns, q, dq=None)`` adds a sample and returns the estimated
    derivatives at that stamp, shape (order, dof) — rows q̇, q̈, q⃛, … — or
    ``None`` while the window holds fewer than :func:`min_samples` stamps
    (warm-up, also right after a reset).  When ``dq`` is given (and
    ``use_velocity``), measured velocities enter the fit as extra rows and the
    first row returned is the measured velocity itself.

    ``window=None``: self-tuning (:mod:`hyperkin_ros.causal_autofit`) on a periodic clock
    (``time_base`` auto | stamps | uniform); until the first tuning, on true irregular stamps
    and while a window refills after a reset, the fit over the last 15 samples.  Tuned
    estimates set ``sigma`` (order, dof) and describe the sample ``delay`` seconds before the
    newest one (``estimate_stamp``, ns; the newest stamp otherwise).
    """

    def __init__(
        self,
        dof: int,
        order: int,
        *,
        window: int | None = 15,
        degree: int | None = None,
        timeout: float = 0.1,
        use_velocity: bool = True,
        delay: float = 0.0,
        time_base: str = "auto",
    ):
        self._tuner = None
        if window is None:  # self-tuning (causal_autofit), window 15 until tuned / on true stamps
            if degree:
                raise ValueError("estimator degree needs a fixed window (window=None tunes both)")
            from .causal_autofit import CausalTuner

            self._tuner = CausalTuner(int(dof), int(order), delay, time_base)
            window = 15
        degree = order if not degree else int(degree)
        if dof < 1 or order < 1:
            raise ValueError(
                f"estimator needs dof >= 1 and order >= 1, got dof={dof}, order={order}"
            )
        if degree < 1:
            raise ValueError(f"estimator degree must be >= 1, got {degree}")
        if window < degree + 1:
            raise ValueError(
                f"estimator window ({window}) must be at least degree + 1 ({degree + 1})"
            )
        if not timeout > 0:
            raise ValueError(f"estimator timeout must be > 0 s, got {timeout}")
        self.dof, self.order, self.degree, self.window = int(dof), int(order), degree, int(window)
        self.timeout_ns = int(round(float(timeout) * 1e9))
        self.use_velocity = bool(use_velocity)
        self._t = np.zeros(self.window, dtype=np.int64)
        self._q = np.zeros((self.window, self.dof))
        self._dq = np.zeros((self.window, self.dof))
        self._n = 0  # valid samples, stored in the last _n rows
        self._has_dq = True  # all samples in the window carry a velocity
        self.resets = 0
        self.sigma = None  # 1σ (order, dof) of the last estimate (self-tuning mode, else None)
        self.estimate_stamp = None  # stamp ns the last estimate describes (newest − delay)
        # d^j/dx^j of x^k at x = 1: k!/(k-j)! (k >= j), rows j = 1..degree
        kk = np.arange(self.degree + 1)
        self._endpoint = np.array(
            [
                [factorial(k) / factorial(k - j) if k >= j else 0.0 for k in kk]
                for j in range(1, self.degree + 1)
            ]
        )

    def reset(self) -> None:
        self._n = 0
        self._has_dq = True

    @property
    def count(self) -> int:
        return self._n

    def update(self, stamp_ns: int, q, dq=None):
        stamp_ns = int(stamp_ns)
        q = np.asarray(q, dtype=float)
        if q.shape != (self.dof,):
            raise ValueError(f"q must have shape ({self.dof},), got {q.shape}")
        if dq is not None:
            dq = np.asarray(dq, dtype=float)
            if dq.shape != (self.dof,):
                raise ValueError(f"dq must have shape ({self.dof},), got {dq.shape}")
        if self._n:
            last = int(self._t[-1])
            if stamp_ns <= last:
                raise ValueError(f"stamp {stamp_ns} ns does not increase (last {last} ns)")
            if stamp_ns - last > self.timeout_ns:
                self.reset()
                self.resets += 1
                if self._tuner is not None:
                    self._tuner.reset()
        use_dq = self.use_velocity and dq is not None
        if self._n and use_dq != self._has_dq:
            # velocity presence changed: keep the window consistent by starting over
            self.reset()
        if self._n == 0:
            self._has_dq = use_dq
        # shift left by one, append at the end (W is small: a copy is cheaper than a ring index)
        self._t[:-1] = self._t[1:]
        self._q[:-1] = self._q[1:]
        self._t[-1], self._q[-1] = stamp_ns, q
        if use_dq:
            self._dq[:-1] = self._dq[1:]
            self._dq[-1] = dq
        self._n = min(self._n + 1, self.window)
        self.sigma, self.estimate_stamp = None, stamp_ns
        if self._tuner is not None:
            self._tuner.push(stamp_ns, q, dq if use_dq else None)
            tuned = self._tuner.estimate()
            if tuned is not None:
                out, self.sigma, self.estimate_stamp = tuned
                return out
        if self._n < min_samples(self.degree, self._has_dq):
            return None
        m = self._n
        dt = (self._t[-m:] - stamp_ns).astype(float) * 1e-9  # ≤ 0, newest last
        h = float(-dt[0])
        # x = 1 + 2 dt / h ∈ [-1, 1] (newest at x = 1): a centred Vandermonde is far better
        # conditioned than one on [-1, 0]
        x = 1.0 + 2.0 * dt / h
        a = _design(x, self.degree, self._has_dq)
        rhs = self._q[-m:]
        if self._has_dq:
            rhs = np.concatenate([rhs, self._dq[-m:] * (0.5 * h)], axis=0)
        coef = None
        if self.degree <= 3:  # normal equations (4x faster); lstsq (SVD) above, where cond² hurts
            try:
                coef = np.linalg.solve(a.T @ a, a.T @ rhs)
            except np.linalg.LinAlgError:
                pass
        if coef is None:
            coef = np.linalg.lstsq(a, rhs, rcond=None)[0]
        top = min(self.order, self.degree)
        out = np.zeros((self.order, self.dof))
        out[:top] = (self._endpoint[:top] @ coef) * ((2.0 / h) ** np.arange(1, top + 1))[:, None]
        if self._has_dq:
            out[0] = dq
        return out


def _checked(stamps_ns, q, dq):
    """(stamps int64 (N,), q (N, dof), dq or None) of an offline fit, checked."""
    t = np.asarray(stamps_ns, dtype=np.int64)
    q = np.asarray(q, dtype=float)
    if t.ndim != 1 or q.ndim != 2 or q.shape[0] != t.shape[0]:
        raise ValueError(f"need stamps (N,) and q (N, dof); got {t.shape} and {q.shape}")
    if dq is not None:
        dq = np.asarray(dq, dtype=float)
        if dq.shape != q.shape:
            raise ValueError(f"dq must have the shape of q {q.shape}, got {dq.shape}")
    if np.any(np.diff(t) <= 0):
        raise ValueError("stamps must be strictly increasing")
    if not (np.all(np.isfinite(q)) and (dq is None or np.all(np.isfinite(dq)))):
        raise ValueError("q/dq contain non-finite values")
    return t, q, dq


def centered_derivatives(
    stamps_ns,
    q,
    order: int,
    *,
    window: int = 15,
    degree: int | None = None,
    timeout: float = 0.1,
    dq=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Offline centred local polynomial derivatives for a whole recording.

    ``stamps_ns`` (N,) integer nanoseconds, strictly increasing; ``q`` (N, dof);
    optional ``dq`` (N, dof) measured velocities (fitted as extra rows).
    Returns ``(derivs, valid)``: ``derivs`` (N, order, dof) at each stamp and a
    boolean ``valid`` (N,) that is False for samples in segments (split at gaps
    longer than ``timeout``) too short for the fit — their rows are zero.
    """
    t, q, dq = _checked(stamps_ns, q, dq)
    degree = order if not degree else int(degree)
    if window < degree + 1:
        raise ValueError(f"window ({window}) must be at least degree + 1 ({degree + 1})")
    n_all, dof = q.shape
    derivs = np.zeros((n_all, order, dof))
    valid = np.zeros(n_all, dtype=bool)
    cuts = np.flatnonzero(np.diff(t) > int(round(timeout * 1e9))) + 1
    bounds = np.r_[0, cuts, n_all]
    with_v = dq is not None
    for s0, s1 in zip(bounds[:-1], bounds[1:]):
        m = min(window, s1 - s0)
        if m < min_samples(degree, with_v):
            continue
        idx = np.arange(s0, s1)
        start = np.clip(idx - m // 2, s0, s1 - m)  # centred, shifted at the segment ends
        win = start[:, None] + np.arange(m)  # (S, m)
        # The fit is linear in the data: one filter per local stamp pattern (integer offsets of the
        # window from the sample), computed once per distinct pattern (few for uniform stamps) and
        # applied to every sample with that pattern; a sample's result depends on its window only.
        off = t[win] - t[idx][:, None]  # (S, m) int64
        ref = off[len(idx) // 2]
        same = np.all(off == ref, axis=1)
        pat = np.zeros(len(idx), dtype=np.intp)
        rest = np.flatnonzero(~same)
        if len(rest):
            uniq, inv = np.unique(off[rest], axis=0, return_inverse=True)
            pats = np.concatenate([ref[None], uniq])
            pat[rest] = inv.reshape(-1) + 1
        else:
            pats = ref[None]
        dt = pats.astype(float) * 1e-9
        h = np.max(np.abs(dt), axis=1)  # > 0 since m >= 2
        a = _design(dt / h[:, None], degree, with_v)  # (U, m·k, d+1)
        qm, rm = np.linalg.qr(a)  # batched reduced QR
        top = min(order, degree)
        filt = np.linalg.solve(rm, np.swapaxes(qm, -1, -2))[:, 1 : top + 1]  # (U, top, m·k)
        filt = filt * _derivative_scale(top, degree, h)[:, :, None]
        if with_v:
            filt[:, :, m:] *= h[:, None, None]  # velocity rows enter scaled by h
        out = np.empty((len(idx), top, dof))
        for u in range(len(pats)):
            rows = np.flatnonzero(pat == u) if len(pats) > 1 else slice(None)
            w = win[rows]
            fu = filt[u]
            acc = np.einsum("jk,skd->sjd", fu[:, :m], q[w], optimize=False)
            if with_v:
                acc += np.einsum("jk,skd->sjd", fu[:, m:], dq[w], optimize=False)
            out[rows] = acc
        derivs[idx, :top] = out
        valid[idx] = True
    return derivs, valid


# --------------------------------------------------------------------------- streaming estimator

_HISTORY = 4096  # samples the stream keeps (tuning history, held samples, fit windows)
_FALLBACK_WINDOW = 15  # the fixed fit on true irregular stamps
_WARMUP = 64  # window 0, periodic clock (or not tuned yet): samples before the first answer
_WARM_FIT = 64  # ... and the polynomial fit's window until the tuned taps answer
_WARM_SPAN_NS = 64_000_000  # ... both at most the samples within 64 ms (at least 15)
_TUNE_AT = (64, 128, 256, 1024, 4096)  # tunings after these many samples, then every
_RETUNE_S = 30.0  # ... 30 s of samples (at least _HISTORY): ~50-70 ms of CPU each


class Answers(tuple):
    """The samples one :meth:`StreamEstimator.push` / :meth:`~StreamEstimator.flush` answered:
    ``stamps`` (k,) int64 ns (each sample's own stamp), ``q`` (k, dof) rad|m, ``derivs``
    (k, n, dof) q̇ … q⁽ⁿ⁾ (units/s^j), ``sigma`` (k, n, dof) their 1σ.  A 4-tuple; ``len`` is
    k.  The arrays are views of the estimator's buffers, valid until its next call: copy what
    you keep."""

    __slots__ = ()

    def __new__(cls, stamps, q, derivs, sigma):
        return tuple.__new__(cls, (stamps, q, derivs, sigma))

    stamps = property(lambda s: tuple.__getitem__(s, 0))
    q = property(lambda s: tuple.__getitem__(s, 1))
    derivs = property(lambda s: tuple.__getitem__(s, 2))
    sigma = property(lambda s: tuple.__getitem__(s, 3))

    def __len__(self):  # the number of samples answered (k), not 4
        return len(tuple.__getitem__(self, 0))

    def __iter__(self):
        return iter(tuple.__iter__(self))


def _check_stream_params(dof, order, window, degree, timeout, delay, time_base):
    from .autofit import TIME_BASES

    def num(x, name):
        try:
            return float(x)
        except (TypeError, ValueError):
            raise ValueError(f"estimator {name} must be a number, got {x!r}") from None

    def integer(x):
        return isinstance(x, (int, np.integer)) and not isinstance(x, bool)

    if not (integer(dof) and dof >= 1):
        raise ValueError(f"estimator dof must be an integer >= 1, got {dof!r}")
    if not (integer(order) and order >= 1):
        raise ValueError(f"estimator order must be an integer >= 1, got {order!r}")
    if not (integer(window) and window >= 0):
        raise ValueError(
            f"estimator window must be an integer >= 0 (0: self-tuned), got {window!r}"
        )
    if degree is not None:
        if not integer(degree):
            raise ValueError(f"estimator degree must be an integer or None, got {degree!r}")
        if window == 0:
            raise ValueError("estimator degree needs a fixed window (window 0 tunes the degree)")
        if degree < order:
            raise ValueError(f"estimator degree ({degree}) must be >= order ({order})")
    deg = order if degree is None else int(degree)
    if window and window < deg + 1:
        raise ValueError(f"estimator window ({window}) must be at least degree + 1 ({deg + 1})")
    if window > _HISTORY // 4:
        raise ValueError(f"estimator window ({window}) must be <= {_HISTORY // 4} samples")
    t = num(timeout, "timeout")
    if not (t > 0 and np.isfinite(t)):
        raise ValueError(f"estimator timeout must be a finite number > 0 s, got {timeout!r}")
    d = num(delay, "delay")
    if not (d >= 0 and np.isfinite(d)):
        raise ValueError(f"estimator delay must be a finite number >= 0 s, got {delay!r}")
    if time_base not in TIME_BASES:
        raise ValueError(
            f"estimator time_base must be one of {', '.join(TIME_BASES)}, got {time_base!r}"
        )
    return deg, t, d


def _poly_fit_at(dt, q, v, degree, order):
    """Least-squares polynomial fit of one window, derivatives at dt = 0 and their 1σ (the
    reference of the compiled fit).

    ``dt`` (m,) s relative to the evaluation instant; ``q`` (m, dof); ``v`` (m, dof) or None
    (velocity rows).  The variable is centred and scaled onto [-1, 1] over the window.  σ is the
    ordinary least-squares one: residual variance (pooled over the window's rows, velocity rows
    scaled as they enter) × the filter's squared norm.  Returns (derivs, sigma) (order, dof),
    degree ≥ order; with velocities the first row is v at dt = 0, σ its rows' residual RMS."""
    m = len(dt)
    c = 0.5 * (dt[0] + dt[-1])
    hw = max(0.5 * (dt[-1] - dt[0]), 1e-300)
    x = (dt - c) / hw
    xe = -c / hw  # the evaluation instant
    a = _design(x, degree, v is not None)
    rhs = q if v is None else np.concatenate([q, v * hw], axis=0)
    coef = np.linalg.lstsq(a, rhs, rcond=None)[0]
    res = rhs - a @ coef
    dofree = a.shape[0] - (degree + 1)
    s2 = np.sum(res * res, axis=0) / dofree if dofree > 0 else np.zeros(q.shape[1])
    g = np.linalg.pinv(a.T @ a)
    k = np.arange(degree + 1)
    rows = np.zeros((order, degree + 1))  # d^j/dt^j at xe of x^k
    for j in range(1, order + 1):
        kk = k[k >= j]
        fall = np.array([factorial(int(i)) / factorial(int(i) - j) for i in kk])
        rows[j - 1, kk] = fall * xe ** (kk - j) / hw**j
    out = rows @ coef
    sig = np.sqrt(np.einsum("ja,ab,jb->j", rows, g, rows)[:, None] * s2[None])
    if v is not None:
        i0 = int(np.argmin(np.abs(dt)))
        out[0] = v[i0]
        r = res[m:] / hw
        sig[0] = np.sqrt(np.sum(r * r, axis=0) / max(m - 1, 1))
    return out, sig


class StreamEstimator:
    """Joint derivatives of a live stream of samples, with their 1σ (the node's estimator).

    ``StreamEstimator(dof, order, *, window=0, degree=None, timeout=0.1, use_velocity=True,
    delay=0.0, time_base="auto")``.  ``window`` 0: self-tuned on a periodic clock
    (:func:`.causal_autofit.tune_stream`: window and degree per joint and derivative from the
    last 4096 samples, after 64, 128, 256, 1024, 4096 samples and then every 30 s of samples — a
    retune due right after a gap waits for as many samples of the new segment — the
    work — 50–70 ms of CPU — spread over the following ~60 pushes, ≤ ~3 ms each); until the
    tuned taps answer (before the first tuning, and while a restarted segment refills their
    window) the least-squares polynomial fit over the last 64 samples, a segment's first 63
    being warm-up (with a delay: held until the 64th, then answered); on true irregular
    stamps the fit over 15 samples.  ``window`` ≥ 1: that fixed polynomial fit (``degree`` None =
    ``order``; ≥ ``order``).  ``timeout`` s: a longer gap between stamps restarts the stream.
    ``delay`` s: each sample is answered once the newest stamp is ``delay`` past it (on a tuned
    clock: round(delay / period) samples later), by a fit over samples on both sides of it;
    0 = at once, one-sided; at most 2048 samples are held (a delay longer than 2048 periods
    answers each sample 2048 samples later).  ``time_base`` auto | stamps | uniform
    (:func:`.autofit.time_base`).  σ: the tuned fit's predicted error (var + 2 bias²)^½, or the
    polynomial fit's least-squares σ from its residuals (the noise only).

    :meth:`push` ``(stamp_ns, q, dq=None)`` adds one sample and returns the :class:`Answers`
    it released, in stamp order, each sample exactly once (with delay 0: this sample, or none
    during warm-up — ``reason`` says why).  A gap longer than ``timeout``, or velocities that
    come or go, first answers the held samples one-sided (returned by the same push) and
    restarts.  :meth:`flush` answers the held samples one-sided (a pause, a parameter change,
    shutdown); :meth:`reset` drops them (a time jump: flush first).  A stamp that does not
    increase, a wrong shape or a non-finite value is refused (``ValueError``) and leaves the
    state alone.  The per-sample work is compiled (:mod:`._estimator_kernel`; ``HYPERKIN_FAST=0``:
    the numpy reference path) and allocates nothing.
    """

    def __init__(
        self,
        dof: int,
        order: int,
        *,
        window: int = 0,
        degree: int | None = None,
        timeout: float = 0.1,
        use_velocity: bool = True,
        delay: float = 0.0,
        time_base: str = "auto",
        _compiled: bool | None = None,
    ):
        from . import _estimator_kernel as K

        deg, timeout, delay = _check_stream_params(
            dof, order, window, degree, timeout, delay, time_base
        )
        self.dof, self.order, self.window = int(dof), int(order), int(window)
        self.degree = deg
        self.timeout_ns = int(round(timeout * 1e9))
        self.delay, self.delay_ns = delay, int(round(delay * 1e9))
        self.time_base = time_base
        self.use_velocity = bool(use_velocity)
        self.tuning = None  # the TapSet in use (window 0, periodic clock), or None
        h, fitw = _HISTORY, self.window or max(_WARM_FIT, _FALLBACK_WINDOW)
        self._k = K
        par, isize, fsize = K.layout(h, self.dof, self.order, fitw, deg)
        par[[K.P_DELAY, K.P_TIMEOUT, K.P_MAXHELD]] = self.delay_ns, self.timeout_ns, h // 2
        par[K.P_USEV] = int(self.use_velocity)
        # two flat buffers (one argument each for the compiled push) and views of them
        self._ibuf, self._fbuf = np.zeros(isize, np.int64), np.zeros(fsize)
        self._ibuf[: K.P_SIZE] = par
        self._par = self._ibuf[: K.P_SIZE]
        self._st = self._ibuf[K.P_SIZE : K.P_SIZE + K.ST_SIZE]

        def iv(key, shape):
            o = int(par[key])
            return self._ibuf[o : o + int(np.prod(shape))].reshape(shape)

        def fv(key, shape):
            o = int(par[key])
            return self._fbuf[o : o + int(np.prod(shape))].reshape(shape)

        n, dof = self.order, self.dof
        # doubled ring buffers (each sample at i and i + H): the last m samples are one slice
        self._t = iv(K.P_O_TR, (2 * h,))
        self._ost = iv(K.P_O_OST, (h,))
        self._tstart = iv(K.P_O_TSTART, (n, dof))
        self._q, self._v = fv(K.P_O_QR, (dof, 2 * h)), fv(K.P_O_VR, (dof, 2 * h))
        self._oq, self._od, self._os = (
            fv(K.P_O_OQ, (h, dof)),
            fv(K.P_O_OD, (h, n, dof)),
            fv(K.P_O_OS, (h, n, dof)),
        )
        self._nodq = np.zeros(self.dof)
        self._no_taps()
        self._clock(self.window == 0)
        self._pushed = 0  # samples taken (the tuning schedule)
        self._next_tuning = _TUNE_AT[0] if self.window == 0 else np.inf
        self._check_at = self._next_tuning  # the push that looks at it next (while it waits)
        self._tune_need = _TUNE_AT[0]  # samples of the segment the next retune waits for
        self._shape = (self.dof,)
        self._answered = [None] * (h + 1)
        self._job = None  # the retune under way (a generator), or None
        fast = K.AVAILABLE if _compiled is None else bool(_compiled)
        if fast:
            self._kpush, self._kflush = K.entry_points()
        else:
            ref = _RefKernel(self)
            self._kpush, self._kflush = ref.push, ref.flush
        self.compiled = fast

    # ------------------------------------------------------------------ state
    @property
    def count(self) -> int:
        """Samples since the last reset (at most the 4096 kept)."""
        return int(min(self._st[self._k.ST_SEG], _HISTORY))

    @property
    def resets(self) -> int:
        """Restarts so far (gaps, velocities that came or went, :meth:`reset`)."""
        return int(self._st[self._k.ST_RESETS])

    @property
    def held(self) -> int:
        """Samples taken but not answered yet (≈ delay × rate)."""
        return int(self._st[self._k.ST_HELD])

    @property
    def needed(self) -> int:
        """Samples a segment needs before its first answer (by the polynomial fit)."""
        K, st, par = self._k, self._st, self._par
        need = min_samples(self.degree, self.use_velocity and bool(st[K.ST_HASV]))
        if par[K.P_WARM] > 0:  # the warm-up (64 samples at 1 kHz, 15 at 100 Hz)
            need = max(need, _RefKernel._warm_len(self, self._t, st, par, self.count))
        return need

    @property
    def reason(self) -> str | None:
        """Why the last call answered no sample, or None."""
        K, st = self._k, self._st
        r = st[K.ST_REASON]
        if r == K.R_WARMUP:
            return f"estimator warm-up: {st[K.ST_ARG]} of the {self.needed} samples needed"
        if r == K.R_HOLD:
            return f"holding {self.held} samples for the {self.delay} s delay"
        return None

    def reset(self) -> None:
        """Drop the segment and the held samples (a time jump; :meth:`flush` first)."""
        K, st = self._k, self._st
        st[K.ST_SEG] = st[K.ST_HELD] = 0
        st[K.ST_RESETS] += 1
        st[K.ST_REASON] = K.R_NONE

    # ------------------------------------------------------------------ push / flush
    def push(self, stamp_ns, q, dq=None) -> Answers:
        """Take one sample (stamp int ns, q (dof,), optional measured dq (dof,)); the samples
        it answered (see the class doc)."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != self._shape:
            raise ValueError(f"q must have shape ({self.dof},), got {q.shape}")
        if dq is None:
            has, dq = 0, self._nodq
        else:
            has, dq = 1, np.asarray(dq, dtype=np.float64)
            if dq.shape != self._shape:
                raise ValueError(f"dq must have shape ({self.dof},), got {dq.shape}")
        stamp = int(stamp_ns)
        try:
            k = self._kpush(stamp, q, dq, has, self._fbuf, self._ibuf, self._taps)
        except (TypeError, OverflowError):  # the compiled entry takes C arrays and an int64
            if not -(2**63) <= stamp < 2**63:
                raise ValueError(f"stamp {stamp} ns is out of the int64 range") from None
            q, dq = np.ascontiguousarray(q), np.ascontiguousarray(dq)
            k = self._kpush(stamp, q, dq, has, self._fbuf, self._ibuf, self._taps)
        if k < 0:
            self._refused(k, stamp)
        self._pushed += 1
        if self._job is not None:
            self._step()
        elif self._pushed >= self._check_at:
            self._start_tuning()
        return self.answers(k)  # (views of the output rows 0..k-1: the buffers never move)

    # ------------------------------------------------------------------ a caller's compiled push
    def kernel_buffers(self):
        """(fbuf, ibuf, taps): the arrays the compiled push (``_estimator_kernel._push`` on
        ``_views`` of them) takes, when the next push is that call alone — compiled code, no
        retune under way or due at it — so a caller's compiled code may do it (then
        :meth:`pushed_by_caller`); else None.  ``taps`` is replaced by a retune: ask each time."""
        if self.compiled and self._job is None and self._pushed + 1 < self._check_at:
            return self._fbuf, self._ibuf, self._taps
        return None

    def pushed_by_caller(self) -> None:
        """A push that a caller's compiled code did on :meth:`kernel_buffers` (counted for the
        tuning schedule, as :meth:`push` counts its own)."""
        self._pushed += 1

    def answers(self, k: int) -> Answers:
        """The output rows 0..k-1 of the last push or flush (what :meth:`push` returned)."""
        a = self._answered[k]
        if a is None:
            a = self._answered[k] = Answers(
                self._ost[:k], self._oq[:k], self._od[:k], self._os[:k]
            )
        return a

    def flush(self) -> Answers:
        """Answer every held sample with the one-sided fit (oldest first)."""
        k = self._kflush(self._fbuf, self._ibuf, self._taps)
        return Answers(self._ost[:k], self._oq[:k], self._od[:k], self._os[:k])

    # ------------------------------------------------------------------ internals
    def _refused(self, code, stamp):
        K = self._k
        if code == K.E_Q:
            raise ValueError("q contains non-finite values")
        if code == K.E_DQ:
            raise ValueError("dq contains non-finite values")
        last = int(self._t[self._st[K.ST_SLOT] - 1 + _HISTORY])
        raise ValueError(f"stamp {stamp} ns does not increase (last {last} ns)")

    def _new_taps(self, e, length, with_v, pm=0):
        """A flat taps array for ``e`` offsets and its views: (buffer, tq, tv, σ, and the
        moments' coefficients α, β (e, order, dof, pm))."""
        n, dof = self.order, self.dof
        buf = np.zeros(self._k.taps_size(e, n, dof, length, with_v, pm))
        nt = e * n * dof * length
        tq = buf[:nt].reshape(e, n, dof, length)
        tv = buf[nt : 2 * nt].reshape(tq.shape) if with_v else tq
        o = 2 * nt if with_v else nt
        ts = buf[o : o + e * n * dof].reshape(e, n, dof)
        o += e * n * dof
        al = buf[o : o + e * n * dof * pm].reshape(e, n, dof, pm)
        o += e * n * dof * pm
        be = buf[o : o + e * n * dof * pm].reshape(e, n, dof, pm)
        return buf, tq, tv, ts, al, be

    def _no_taps(self):
        K = self._k
        self._taps, self._tq, self._tv, self._ts, self._al, self._be = self._new_taps(1, 1, False)
        self._tstart[:] = 0
        self._par[[K.P_TUNED, K.P_D, K.P_TAPLEN, K.P_TAPV, K.P_MOM, K.P_NSETS, K.P_PM]] = 0
        self.tuning = None

    def _start_tuning(self):
        """The retune due, once the segment holds the samples it was scheduled for (after a
        gap: that many of the new segment; the taps in use answer meanwhile).  A stream whose
        segments never grow that long (a gap more often than every ``_HISTORY`` samples) is
        retuned once the retune is ``_tune_need`` samples overdue, on a segment of at least
        ``_TUNE_AT[3]`` samples (enough for any window), so it is not left on old taps."""
        K, st = self._k, self._st
        m = int(min(st[K.ST_SEG], _HISTORY))
        need, pushed = self._tune_need, self._pushed
        overdue = pushed - self._next_tuning >= need
        if m < need and not (overdue and m >= _TUNE_AT[3]):
            # the first push at which either can hold (a segment grows by one per push)
            opens = max(self._next_tuning + need - pushed, _TUNE_AT[3] - m)
            self._check_at = pushed + min(need - m, opens)
            return
        later = [n for n in _TUNE_AT if n > pushed]
        if later:
            self._next_tuning = self._tune_need = later[0]
        else:
            period = 1e-3 if self.tuning is None else self.tuning.period
            self._next_tuning = pushed + max(_HISTORY, int(_RETUNE_S / period))
            self._tune_need = _HISTORY
        self._check_at = self._next_tuning
        end = int(st[K.ST_SLOT]) + _HISTORY
        t = self._t[end - m : end].copy()
        q = self._q[:, end - m : end].T.copy()
        v = self._v[:, end - m : end].T.copy() if st[K.ST_HASV] else None
        self._job = self._tuning_job(t, q, v)

    def _step(self):
        """One step of the retune under way (the last one puts its taps in use)."""
        try:
            next(self._job)
        except StopIteration:
            self._job = None

    def _tuning_job(self, t, q, v):
        """Tune (:func:`.causal_autofit.tune_stream`), then build the taps' arrays and moment
        sets off to the side, yielding between steps, and put them in use at the end (a few
        array assignments)."""
        from .causal_autofit import periodic_clock, tune_stream

        K, par = self._k, self._par
        taps = yield from tune_stream(t, q, v, self.order, self.delay, self.time_base)
        if taps is None:  # true irregular stamps, or too few samples for the delay's window
            self._no_taps()
            self._clock(periodic_clock(t, self.time_base))
            return
        with_v = taps.v is not None
        sets = {}  # (joint, window length) -> [(derivative, degree)]
        for j in range(self.order):
            for c in range(self.dof):
                sets.setdefault((c, int(taps.window[j, c])), []).append(
                    (j, int(taps.degree[j, c]))
                )
        pm = max(p for mem in sets.values() for _, p in mem) + 1
        new = self._new_taps(taps.d + 1, taps.length, with_v, pm)
        yield
        buf, tq, tv, ts, al, be = new
        ts[:] = taps.sigma
        for j in range(self.order):  # (E, dof, L) each: a few MB at a 50 ms delay
            tq[:, j] = taps.q[:, j]
            yield
            if with_v:
                tv[:, j] = taps.v[:, j]
                yield
        tstart = taps.length - taps.window  # the taps are zero before their window
        mom = yield from self._moment_sets(sets, taps, new)
        # in use from the next push: the arrays, then the parameters that describe them
        self._taps, self._tq, self._tv, self._ts, self._al, self._be = new
        self._tstart[:] = tstart
        if mom is not None:
            sidx, seti, shift = mom
            o = int(par[K.P_O_SIDX])
            self._ibuf[o : o + sidx.size] = sidx.ravel()
            o = int(par[K.P_O_SETI])
            self._ibuf[o : o + seti.size] = seti.ravel()
            o = int(par[K.P_O_SHIFT])
            self._fbuf[o : o + shift.size] = shift.ravel()
            par[K.P_NSETS] = len(sets)
        par[K.P_PM] = pm
        par[K.P_D], par[K.P_TAPLEN] = taps.d, taps.length
        par[K.P_TAPV] = int(with_v)
        par[K.P_MOM] = int(mom is not None)
        self._st[K.ST_MVALID] = 0
        par[K.P_TUNED] = 1
        self._clock(True)
        self.tuning = taps

    def _clock(self, periodic):
        """Window 0: on a periodic clock (or before the first tuning) the polynomial fit
        answers only once a segment has _WARMUP samples, over up to _WARMUP of them (a 15-sample
        fit of a noisy stream is ~1 800 % off in jerk); on true irregular stamps the
        15-sample fit from the polynomial's minimum on."""
        if self.window == 0:
            K = self._k
            self._par[K.P_FITW] = _WARM_FIT if periodic else _FALLBACK_WINDOW
            self._par[K.P_WARM] = _WARMUP if periodic else 0
            self._par[K.P_WSPAN] = _WARM_SPAN_NS

    def _moment_sets(self, sets, taps, new):
        """The taps of each (derivative, joint) are a polynomial of its degree over its window:
        as coefficients α, β in the window's discrete orthonormal polynomials B_k (k ≤ the
        degree) they apply to the window's moments Σ_w B_k(w) y_w, which slide by one sample
        in O(degree²) (the compiled path; the reference applies the taps themselves).  A
        generator (one step per set) returning (set of each (derivative, joint), per set
        (joint, length, degree + 1), shift matrices), and α, β and the bases written into
        ``new``; or None (apply the taps directly) if a set's basis does not reproduce its
        taps to 1e-9."""
        buf, tq, tv, _, al, be = new
        ns, pmax = self.order * self.dof, self.order + 3
        sidx = np.zeros((self.order, self.dof), np.int64)
        seti = np.zeros((ns, 3), np.int64)
        shift = np.zeros((ns, pmax, pmax))
        nb = ns * pmax * taps.length
        bas = buf[len(buf) - nb :].reshape(ns, pmax, taps.length)
        ln_all = taps.length
        for s, ((c, ln), members) in enumerate(sets.items()):
            p1 = max(p for _, p in members) + 1
            half = 0.5 * (ln - 1)
            x = (np.arange(ln) - half) / half
            vand = x[:, None] ** np.arange(p1)
            qb, rb = np.linalg.qr(vand)  # B_k(w) = qb[w, k]: degree k in w, orthonormal
            back = ((x - 1.0 / half)[:, None] ** np.arange(p1)) @ np.linalg.inv(rb)  # B(w - 1)
            shift[s, :p1, :p1] = back.T @ qb
            bas[s, :p1, :ln] = qb.T
            seti[s] = c, ln, p1
            for j, _ in members:
                sidx[j, c] = s
                for tap, coef in ((tq, al), (tv, be)) if taps.v is not None else ((tq, al),):
                    w = tap[:, j, c, ln_all - ln :]  # (E, ln)
                    sol = w @ qb  # (E, p1)
                    if np.max(np.abs(sol @ qb.T - w)) > 1e-9 * max(np.max(np.abs(w)), 1e-300):
                        return None
                    if np.any(tap[:, j, c, : ln_all - ln] != 0):
                        return None
                    coef[:, j, c, :p1] = sol
            yield
        return sidx, seti, shift


class _RefKernel:
    """The numpy reference of :mod:`._estimator_kernel`'s push and flush (``HYPERKIN_FAST=0``,
    and the tests' second opinion): the same state arrays, the same rules, numpy fits."""

    def __init__(self, est):
        self.k, self._k, self.est = est._k, est._k, est

    def _arrays(self):
        e = self.est
        return (
            e._t,
            e._q,
            e._v,
            e._st,
            e._par,
            e._tq,
            e._tv,
            e._ts,
            e._tstart,
            e._ost,
            e._oq,
            e._od,
            e._os,
            None,
        )

    def _tuned_ok(self, st, par):
        K = self.k
        return bool(
            par[K.P_TUNED]
            and min(st[K.ST_SEG], par[K.P_H]) >= par[K.P_TAPLEN]
            and (not par[K.P_TAPV] or st[K.ST_HASV])
        )

    def _warm_len(self, tr, st, par, seg):
        K = self._k
        if seg < 2:
            return int(par[K.P_WARM])
        end = int(st[K.ST_SLOT] + par[K.P_H])
        per = (int(tr[end - 1]) - int(tr[end - seg])) / (seg - 1)
        n = int(par[K.P_WSPAN] / max(per, 1.0)) + 1
        return max(K.WARM_MIN, min(int(par[K.P_WARM]), n))

    def _answer(self, e, k, a):
        K = self.k
        tr, qr, vr, st, par, tq, tv, ts, tstart, ost, oq, od, osg, _ = a
        h = int(par[K.P_H])
        end = int(st[K.ST_SLOT]) + h
        idx = end - 1 - e
        ost[k], oq[k] = tr[idx], qr[:, idx]
        if self._tuned_ok(st, par) and e <= par[K.P_D]:
            ln = int(par[K.P_TAPLEN])
            out = np.einsum("jcl,cl->jc", tq[e], qr[:, end - ln : end])
            if par[K.P_TAPV]:
                out += np.einsum("jcl,cl->jc", tv[e], vr[:, end - ln : end])
            od[k], osg[k] = out, ts[e]
            return True
        seg = int(min(st[K.ST_SEG], h))
        hasv = bool(st[K.ST_HASV])
        need = min_samples(int(par[K.P_DEGREE]), hasv)
        m = min(int(par[K.P_FITW]), seg)
        if par[K.P_WARM] > 0:
            w = self._warm_len(tr, st, par, seg)
            need, m = max(need, w), min(w, seg)
        if seg < need:
            st[K.ST_REASON], st[K.ST_ARG] = K.R_WARMUP, seg
            return False
        start = min(max(idx - m // 2, end - seg), end - m)
        dt = (tr[start : start + m] - tr[idx]).astype(float) * 1e-9
        v = vr[:, start : start + m].T if hasv else None
        od[k], osg[k] = _poly_fit_at(
            dt, qr[:, start : start + m].T, v, int(par[K.P_DEGREE]), int(par[K.P_ORDER])
        )
        return True

    def _answer_held(self, target, k, a):
        st = a[3]
        K = self.k
        while st[K.ST_HELD] > target:
            e = int(st[K.ST_HELD]) - 1
            st[K.ST_HELD] -= 1
            if self._answer(e, k, a):
                k += 1
        return k

    def _target(self, tr, st, par):
        K = self.k
        if self._tuned_ok(st, par):
            return min(int(par[K.P_D]), int(par[K.P_MAXHELD]))
        if par[K.P_DELAY] == 0:
            return 0
        seg = min(int(st[K.ST_SEG]), int(par[K.P_H]))
        if par[K.P_WARM] > 0 and seg < self._warm_len(tr, st, par, seg):  # warming up: hold
            return min(int(st[K.ST_HELD]), int(par[K.P_MAXHELD]))
        end = int(st[K.ST_SLOT] + par[K.P_H])
        held = tr[end - int(st[K.ST_HELD]) : end]
        newer = held > held[-1] - par[K.P_DELAY]
        n = int(np.argmin(newer[::-1])) if not newer.all() else len(held)
        return min(n, int(par[K.P_MAXHELD]))

    def push(self, stamp, q, dq, has_dq, fbuf, ibuf, taps):
        K = self.k
        a = self._arrays()
        tr, qr, vr, st, par = a[:5]
        h = int(par[K.P_H])
        if not np.all(np.isfinite(q)):
            return K.E_Q
        use_v = bool(has_dq) and bool(par[K.P_USEV])
        if use_v and not np.all(np.isfinite(dq)):
            return K.E_DQ
        k = 0
        st[K.ST_REASON] = K.R_NONE
        if st[K.ST_SEG]:
            last = int(tr[st[K.ST_SLOT] - 1 + h])
            if stamp <= last:
                return K.E_STAMP
            if stamp - last > par[K.P_TIMEOUT] or use_v != bool(st[K.ST_HASV]):
                k = self._answer_all(a)
                st[K.ST_SEG] = st[K.ST_HELD] = 0
                st[K.ST_RESETS] += 1
        if not st[K.ST_SEG]:
            st[K.ST_HASV] = int(use_v)
        s = int(st[K.ST_SLOT])
        tr[[s, s + h]] = stamp
        qr[:, s] = qr[:, s + h] = q
        if use_v:
            vr[:, s] = vr[:, s + h] = dq
        st[K.ST_SLOT] = (s + 1) % h
        st[K.ST_SEG] += 1
        st[K.ST_HELD] += 1
        k = self._answer_held(self._target(tr, st, par), k, a)
        if k == 0 and st[K.ST_REASON] == K.R_NONE and st[K.ST_HELD]:
            st[K.ST_REASON] = K.R_HOLD
        return k

    def flush(self, fbuf, ibuf, taps):
        K = self.k
        a = self._arrays()
        a[3][K.ST_REASON] = K.R_NONE
        return self._answer_all(a)

    def _answer_all(self, a):
        par, K = a[4], self.k
        w = int(par[K.P_WARM])
        par[K.P_WARM] = 0
        k = self._answer_held(0, 0, a)
        par[K.P_WARM] = w
        return k
