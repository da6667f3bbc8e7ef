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
"""

from __future__ import annotations

from math import factorial

import numpy as np

__all__ = ["CausalPolyEstimator", "centered_derivatives", "min_samples"]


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
_FALLBACK_WINDOW = 15  # the fixed fit before the first tuning and on true irregular stamps


class Answers(tuple):
    """The samples one :meth:`StreamEstimator.push` / :meth:`~StreamEstimator.flush` answered:
    ``stamps`` (k,) int64 ns (each sample's own stamp), ``q`` (k, dof) rad|m, ``derivs``
    (k, n, dof) q̇ … q⁽ⁿ⁾ (units/s^j), ``sigma`` (k, n, dof) their 1σ.  A 4-tuple; the arrays
    are views of the estimator's buffers, valid until its next call."""

    __slots__ = ()

    def __new__(cls, stamps, q, derivs, sigma):
        return tuple.__new__(cls, (stamps, q, derivs, sigma))

    stamps = property(lambda s: s[0])
    q = property(lambda s: s[1])
    derivs = property(lambda s: s[2])
    sigma = property(lambda s: s[3])

    def __len__(self):  # the number of samples answered (k), not 4
        return len(self[0])

    def __iter__(self):
        return iter((self[0], self[1], self[2], self[3]))


def _check_stream_params(dof, order, window, degree, timeout, delay, time_base):
    from .autofit import TIME_BASES

    def num(x, name):
        try:
            return float(x)
        except (TypeError, ValueError):
            raise ValueError(f"estimator {name} must be a number, got {x!r}") from None

    if not (isinstance(dof, (int, np.integer)) and dof >= 1):
        raise ValueError(f"estimator dof must be an integer >= 1, got {dof!r}")
    if not (isinstance(order, (int, np.integer)) and order >= 1):
        raise ValueError(f"estimator order must be an integer >= 1, got {order!r}")
    if not (isinstance(window, (int, np.integer)) and window >= 0):
        raise ValueError(
            f"estimator window must be an integer >= 0 (0: self-tuned), got {window!r}"
        )
    if degree is not None:
        if not isinstance(degree, (int, np.integer)):
            raise ValueError(f"estimator degree must be an integer or None, got {degree!r}")
        if window == 0:
            raise ValueError("estimator degree needs a fixed window (window 0 tunes the degree)")
        if degree < order:
            raise ValueError(f"estimator degree ({degree}) must be >= order ({order})")
    deg = order if degree is None else int(degree)
    if window and window < deg + 1:
        raise ValueError(f"estimator window ({window}) must be at least degree + 1 ({deg + 1})")
    if window > _HISTORY // 2:
        raise ValueError(f"estimator window ({window}) must be <= {_HISTORY // 2} samples")
    t = num(timeout, "timeout")
    if not (t > 0 and np.isfinite(t)):
        raise ValueError(f"estimator timeout must be a finite number > 0 s, got {timeout!r}")
    d = num(delay, "delay")
    if not (d >= 0 and np.isfinite(d)):
        raise ValueError(f"estimator delay must be a finite number >= 0 s, got {delay!r}")
    if d >= t * _HISTORY / 4:
        raise ValueError(f"estimator delay ({d} s) is too long for its timeout ({t} s)")
    if time_base not in TIME_BASES:
        raise ValueError(
            f"estimator time_base must be one of {', '.join(TIME_BASES)}, got {time_base!r}"
        )
    return deg, t, d


def _poly_fit_at(dt, q, v, degree, order):
    """Least-squares polynomial fit of one window, derivatives at dt = 0 and their 1σ.

    ``dt`` (m,) s relative to the evaluation instant; ``q`` (m, dof); ``v`` (m, dof) or None
    (velocity rows).  The variable is centred and scaled onto [-1, 1] over the window.  σ is the
    ordinary least-squares one: residual variance (pooled over the window's rows, velocity rows
    scaled as they enter) × the filter's squared norm.  Returns (derivs, sigma) (order, dof)
    (zero rows beyond the degree; with velocities the first row is v at dt = 0, σ its rows'
    residual RMS)."""
    m = len(dt)
    c = 0.5 * (dt[0] + dt[-1])
    hw = max(0.5 * (dt[-1] - dt[0]), 1e-300)
    x = (dt - c) / hw
    xe = -c / hw  # the evaluation instant
    a = _design(x, degree, v is not None)
    rhs = q if v is None else np.concatenate([q, v * hw], axis=0)
    coef, _, rank, _ = np.linalg.lstsq(a, rhs, rcond=None)
    res = rhs - a @ coef
    dofree = a.shape[0] - (degree + 1)
    s2 = np.sum(res * res, axis=0) / dofree if dofree > 0 else np.zeros(q.shape[1])
    g = np.linalg.pinv(a.T @ a)
    k = np.arange(degree + 1)
    top = min(order, degree)
    rows = np.zeros((top, degree + 1))  # d^j/dt^j at xe of x^k, /hw^j
    for j in range(1, top + 1):
        ok = k >= j
        kk = k[ok]
        rows[j - 1, ok] = (
            np.array([factorial(int(i)) / factorial(int(i) - j) for i in kk])
            * xe ** (kk - j)
            / hw**j
        )
    out = np.zeros((order, q.shape[1]))
    sig = np.zeros_like(out)
    out[:top] = rows @ coef
    sig[:top] = np.sqrt(np.einsum("ja,ab,jb->j", rows, g, rows)[:, None] * s2[None])
    if v is not None:
        i0 = int(np.argmin(np.abs(dt)))
        if dt[i0] == 0:
            out[0] = v[i0]
            r = res[m:] / hw
            sig[0] = np.sqrt(np.mean(r * r, axis=0) * m / max(m - 1, 1))
    return out, sig


class StreamEstimator:
    """Joint derivatives of a live stream of samples, with their 1σ (the node's estimator).

    ``StreamEstimator(dof, order, *, window=0, degree=None, timeout=0.1, use_velocity=True,
    delay=0.0, time_base="auto")``.  ``window`` 0: self-tuned (:mod:`.causal_autofit` on a
    periodic clock: window and degree per joint and derivative from the data); before the first
    tuning, and on true irregular stamps, the least-squares polynomial fit over 15 samples.
    ``window`` ≥ 1: that fixed polynomial fit (``degree`` None = ``order``).  ``timeout`` s: a
    longer gap between stamps restarts the stream.  ``delay`` s: each sample is answered when
    the newest stamp is ``delay`` past it (on a periodic clock: round(delay / period) samples
    later), by a fit over samples on both sides of it; 0 = at once, one-sided.  ``time_base``
    auto | stamps | uniform (:func:`.autofit.time_base`).

    :meth:`push` ``(stamp_ns, q, dq=None)`` adds one sample and returns the :class:`Answers`
    it released, in stamp order, each sample exactly once (with delay 0: this sample, or none
    during warm-up — ``reason`` says why).  A gap longer than ``timeout`` first answers the held
    samples one-sided (returned by the same push) and restarts.  :meth:`flush` answers the held
    samples one-sided (a pause, a parameter change, shutdown); :meth:`reset` drops them (a time
    jump: flush first).  A stamp that does not increase, a wrong shape or a non-finite value is
    refused (``ValueError``) and leaves the state alone.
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
    ):
        deg, timeout, delay = _check_stream_params(
            dof, order, window, degree, timeout, delay, time_base
        )
        self.dof, self.order, self.window = int(dof), int(order), int(window)
        self.degree = deg
        self.timeout_ns = int(round(timeout * 1e9))
        self.delay, self.delay_ns = delay, int(round(delay * 1e9))
        self.time_base = time_base
        self.use_velocity = bool(use_velocity)
        self._fit_window = self.window or _FALLBACK_WINDOW
        self._tuner = None
        if self.window == 0:
            from .causal_autofit import CausalTuner

            self._tuner = CausalTuner(self.dof, self.order, delay, time_base)
        h = _HISTORY
        # doubled ring buffers (each sample at i and i + H): the last m samples are one slice
        self._t = np.zeros(2 * h, np.int64)
        self._q = np.zeros((2 * h, self.dof))
        self._v = np.zeros((2 * h, self.dof))
        self._i = 0  # ring slot of the next sample
        self._seg = 0  # samples since the last reset
        self._has_v = False  # the segment's samples carry velocities
        self._held = 0  # newest samples not yet answered
        self._max_held = h - 2 * self._fit_window - 8
        self.resets = 0
        self.reason = None  # why the last call answered fewer samples than it took, or None
        self._ost = np.zeros(h, np.int64)
        self._oq = np.zeros((h, self.dof))
        self._od = np.zeros((h, self.order, self.dof))
        self._os = np.zeros((h, self.order, self.dof))

    # ------------------------------------------------------------------ state
    @property
    def count(self) -> int:
        """Samples since the last reset (at most the history kept)."""
        return min(self._seg, _HISTORY)

    @property
    def held(self) -> int:
        """Samples taken but not answered yet (≈ delay × rate)."""
        return self._held

    @property
    def needed(self) -> int:
        """Samples a segment needs before its first answer."""
        return min_samples(self.degree, self.use_velocity and self._has_v)

    def reset(self) -> None:
        """Drop the segment and the held samples (a time jump; :meth:`flush` first)."""
        self._seg = self._held = 0
        self.resets += 1
        if self._tuner is not None:
            self._tuner.reset()

    def flush(self) -> Answers:
        """Answer every held sample with the one-sided fit (oldest first)."""
        k = self._answer_held(0, 0)
        return self._answers(k)

    # ------------------------------------------------------------------ push
    def push(self, stamp_ns, q, dq=None) -> Answers:
        stamp_ns = int(stamp_ns)
        q = np.asarray(q, dtype=float)
        if q.shape != (self.dof,):
            raise ValueError(f"q must have shape ({self.dof},), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("q contains non-finite values")
        if dq is not None:
            dq = np.asarray(dq, dtype=float)
            if dq.shape != (self.dof,):
                raise ValueError(f"dq must have shape ({self.dof},), got {dq.shape}")
            if not np.all(np.isfinite(dq)):
                raise ValueError("dq contains non-finite values")
        use_v = self.use_velocity and dq is not None
        k = 0
        if self._seg:
            last = int(self._t[self._i - 1 + _HISTORY])
            if stamp_ns <= last:
                raise ValueError(f"stamp {stamp_ns} ns does not increase (last {last} ns)")
            if stamp_ns - last > self.timeout_ns or use_v != self._has_v:
                k = self._answer_held(0, 0)
                self.reset()
        if self._seg == 0:
            self._has_v = use_v
        i = self._i
        for s in (i, i + _HISTORY):
            self._t[s], self._q[s] = stamp_ns, q
            if use_v:
                self._v[s] = dq
        self._i = (i + 1) % _HISTORY
        self._seg += 1
        self._held += 1
        if self._tuner is not None:
            self._tuner.push(stamp_ns, q, dq if use_v else None)
        k = self._answer_held(self._target_held(), k)
        return self._answers(k)

    # ------------------------------------------------------------------ internals
    def _answers(self, k):
        return Answers(self._ost[:k], self._oq[:k], self._od[:k], self._os[:k])

    def _tuned(self):
        """The tuner's taps when they apply to the current segment, else None."""
        tu = self._tuner
        if tu is None or tu.taps is None:
            return None
        tq, tv, _, _ = tu.taps
        if tu._fresh < tq.shape[1] or (tv is not None and not self._has_v):
            return None
        return tu.taps

    def _target_held(self):
        taps = self._tuned()
        if taps is not None:
            return min(taps[3], self._max_held)
        if not self.delay_ns:
            return 0
        end = self._i + _HISTORY
        t = self._t[end - self._held : end]
        return min(int(np.count_nonzero(t > t[-1] - self.delay_ns)), self._max_held)

    def _answer_held(self, target, k):
        """Answer held samples (oldest first) until ``target`` are held; rows from ``k`` of the
        output buffers.  Returns the new row count."""
        self.reason = None
        while self._held > target:
            e = self._held - 1  # offset of the oldest held sample from the newest
            self._held -= 1
            if self._answer(e, k):
                k += 1
        if self._held and k == 0 and self.reason is None:
            self.reason = f"holding {self._held} samples for the {self.delay} s delay"
        return k

    def _answer(self, e, k):
        """Fit for the sample ``e`` before the newest into output row ``k``; False if the
        segment is too short (``reason`` set)."""
        end = self._i + _HISTORY
        idx = end - 1 - e
        self._ost[k], self._oq[k] = self._t[idx], self._q[idx]
        taps = self._tuned()
        if taps is not None and e == taps[3]:
            tq, tv, sig, _ = taps
            L = tq.shape[1]
            out = np.einsum("jlc,lc->jc", tq, self._q[end - L : end])
            if tv is not None:
                out += np.einsum("jlc,lc->jc", tv, self._v[end - L : end])
            self._od[k], self._os[k] = out, sig
            return True
        seg = min(self._seg, _HISTORY)
        need = self.needed
        if seg < need:
            self.reason = f"estimator warm-up: {seg} of the {need} samples needed"
            return False
        m = min(self._fit_window, seg)
        # the window of m samples centred on the sample, shifted inside the segment's samples
        start = min(max(idx - m // 2, end - seg), end - m)
        stop = start + m
        t = self._t[start:stop]
        dt = (t - self._t[idx]).astype(float) * 1e-9
        v = self._v[start:stop] if self._has_v else None
        self._od[k], self._os[k] = _poly_fit_at(
            dt, self._q[start:stop], v, self.degree, self.order
        )
        return True
