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
