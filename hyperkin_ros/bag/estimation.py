"""The samples that go on, and their joint derivatives: screening, then given / causal / centred
derivatives.

:class:`Screen` keeps what the node would accept (decoded, finite, stamps
increasing); the derivative steps turn accepted samples into batches
``Batch(t, log_times, q, derivs, sigma)`` with ``derivs`` (k, n, dof) and their 1σ ``sigma``
(k, n, dof; None: exact, or not estimated), through
:mod:`hyperkin_ros.estimator` as the node does (causal) or with its offline
centred fit, streamed over chunks with exact results (:class:`Centred`).
Each step reports what it drops to ``skip(reason, count)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .decoding import STATUS_REASON, JointChunk


@dataclass
class Batch:
    """Accepted samples with derivatives: stamps (k,) ns, bag times (k,) ns, q (k, dof), derivs
    (k, n, dof), and ``sigma`` (k, n, dof) the derivatives' 1σ (units/s^j) where the estimator
    gives one (the self-tuned fits); None: exact (JointJet) or not estimated (fixed windows),
    so ``max_jerk_sigma`` is 0."""

    t: np.ndarray
    log_times: np.ndarray
    q: np.ndarray
    derivs: np.ndarray
    sigma: np.ndarray | None = None


@dataclass
class Accepted:
    """Screened samples of one chunk: as :class:`Batch`, with JointState velocities instead of
    derivatives."""

    t: np.ndarray
    log_times: np.ndarray
    q: np.ndarray
    velocity: np.ndarray | None  # (k, dof) JointState (NaN rows: none)
    has_velocity: np.ndarray | None
    derivs: np.ndarray | None  # (k, n, dof) JointJet


class Screen:
    """Status, finiteness and stamp order as the node's InputHandler checks them (across
    chunks)."""

    def __init__(self, jet: bool):
        self.jet = jet
        self.last_stamp: int | None = None

    def __call__(self, ch: JointChunk, skip) -> Accepted:
        for code, reason in STATUS_REASON.items():
            skip(reason, int(np.count_nonzero(ch.status == code)))
        if self._all_finite(ch):  # (one pass per array; the rows' test only when it fails)
            finite = np.ones(len(ch.stamps), bool)
        else:
            finite = np.all(np.isfinite(ch.q), axis=1)
            if self.jet:
                finite &= np.all(np.isfinite(ch.derivs), axis=(1, 2))
            else:  # a velocity is either absent or must be finite, as in the node
                finite &= ~ch.has_velocity | np.all(np.isfinite(ch.velocity), axis=1)
        ok = ch.ok
        skip("non_finite", int(np.count_nonzero(ok & ~finite)))
        idx = np.flatnonzero(ok & finite)
        st = ch.stamps[idx]
        run = np.maximum.accumulate(st) if len(st) else st
        first = self.last_stamp if self.last_stamp is not None else np.iinfo(np.int64).min
        prev = np.r_[first, run[:-1]]
        mono = (st >= prev) if self.jet else (st > prev)  # the node: a JointJet may repeat a stamp
        skip("stamp_backwards", int(np.count_nonzero(~mono)))
        idx = idx[mono]
        if len(idx):
            self.last_stamp = int(ch.stamps[idx[-1]])
        return Accepted(
            ch.stamps[idx],
            ch.log_times[idx],
            ch.q[idx],
            None if ch.velocity is None else ch.velocity[idx],
            None if ch.has_velocity is None else ch.has_velocity[idx],
            None if ch.derivs is None else ch.derivs[idx],
        )

    def _all_finite(self, ch: JointChunk) -> bool:
        """Every q (and derivative, or present velocity) finite: their sums are (a sum that
        overflows only sends the rows through the exact test)."""
        if not np.isfinite(np.sum(ch.q)):
            return False
        if self.jet:
            return bool(np.isfinite(np.sum(ch.derivs)))
        return bool(ch.has_velocity.all() and np.isfinite(np.sum(ch.velocity)))


class GivenDerivatives:
    """JointJet: the message's derivatives as they are."""

    description = "given (JointJet)"

    def feed(self, a: Accepted, skip) -> list[Batch]:
        return [Batch(a.t, a.log_times, a.q, a.derivs)]

    def finish(self, skip) -> list[Batch]:
        return []


class CausalDerivatives:
    """JointState through the node's causal estimator, sample by sample (same numbers as the
    node)."""

    def __init__(
        self, dof: int, order: int, window: int, degree, timeout: float, use_velocity: bool
    ):
        from ..estimator import CausalPolyEstimator

        self.dof, self.order = dof, order
        window = window or 15  # (the node's default)
        self.estimator = CausalPolyEstimator(
            dof, order, window=window, degree=degree, timeout=timeout, use_velocity=use_velocity
        )
        self.description = f"causal (node's estimator, window {window})"

    def feed(self, a: Accepted, skip) -> list[Batch]:
        keep, rows, sig = [], [], []
        for k in range(len(a.t)):
            d = self.estimator.update(
                int(a.t[k]), a.q[k], a.velocity[k] if a.has_velocity[k] else None
            )
            if d is not None:
                keep.append(k)
                rows.append(d)
                s = getattr(self.estimator, "sigma", None)  # (the self-tuning mode's 1σ)
                sig.append(np.zeros((self.order, self.dof)) if s is None else s)
        skip("estimator_warmup", len(a.t) - len(keep))
        kr = np.asarray(keep, dtype=np.intp)
        shape = (len(kr), self.order, self.dof)
        sigma = np.asarray(sig, dtype=float).reshape(shape)
        return [
            Batch(
                a.t[kr],
                a.log_times[kr],
                a.q[kr],
                np.asarray(rows).reshape(shape),
                sigma if sigma.any() else None,
            )
        ]

    def finish(self, skip) -> list[Batch]:
        return []


class Centred:
    """Streams :func:`centered_derivatives` over chunks with a context of ``window`` samples on
    each side.

    Results equal a single call over the whole recording: the centred window of
    a sample (and its segment clipping) only sees ``window // 2`` neighbours, and
    segments split at gaps are local.  ``push`` returns
    [(t, derivs, valid, q, log times, sigma)] ready to emit (sigma None: a fixed window gives
    none).
    """

    def __init__(self, order, window, degree, timeout):
        self.order, self.window, self.degree, self.timeout = order, window, degree, timeout
        self.ctx = None  # (t, q, v) of the last `window` emitted samples
        self.pend = []  # [(t, q, v, log times)] not emitted yet

    def estimate(self, t, q, v):
        """(derivs (k, n, dof), valid (k,)) of one stretch of samples."""
        from ..estimator import centered_derivatives

        use_v = v is not None and np.all(np.isfinite(v))
        return centered_derivatives(
            t,
            q,
            self.order,
            window=self.window,
            degree=self.degree,
            timeout=self.timeout,
            dq=v if use_v else None,
        )

    def push(self, t, q, v, logt, final=False):
        if len(t):
            self.pend.append((t, q, v, logt))
        total = sum(len(p[0]) for p in self.pend)
        w = self.window
        if not final and total <= 2 * w:
            return []
        n_emit = total if final else total - w
        if n_emit <= 0:
            return []
        cat = [np.concatenate([p[i] for p in self.pend]) for i in range(4)]
        if self.ctx is not None:
            c = len(self.ctx[0])
            full = [np.concatenate([self.ctx[i], cat[i]]) for i in range(3)]
        else:
            c, full = 0, cat[:3]
        d, valid = self.estimate(*full)
        out = (
            cat[0][:n_emit],
            d[c : c + n_emit],
            valid[c : c + n_emit],
            cat[1][:n_emit],
            cat[3][:n_emit],
            None,
        )
        keep_from = max(0, c + n_emit - w)
        self.ctx = tuple(full[i][keep_from : c + n_emit] for i in range(3))
        rest = [x[n_emit:] for x in cat]
        self.pend = [tuple(rest)] if len(rest[0]) else []
        return [out]


class AutoCentred:
    """Streams the self-tuning centred fit (:mod:`hyperkin_ros.autofit`) over chunks, segment by
    segment (split at gaps longer than ``timeout``, as ``auto_derivatives`` does).

    A segment's time base and tuning (``autofit.setup_segment``) come from its first ``TUNE``
    samples (a shorter segment: all of it, so that its result is ``auto_derivatives``' of it);
    its rows are then fitted (``autofit.fit_rows``) in blocks of ``BLOCK`` (by their index in
    the segment) with up to ``CONTEXT`` samples on each side within the segment.  So the
    results depend neither on how the bag was chunked nor on ``BLOCK`` (to rounding), and the
    segment is tuned once.  Velocities are fitted when every sample of the tuning span has one
    (and of the block being fitted).  ``push`` returns what :meth:`Centred.push` does, with the
    fit's 1σ of every derivative."""

    BLOCK = 65536
    CONTEXT = 1024  # > the largest centred half window (autofit.MAX_HALF), and ≥ 2 MAX_HALF + 1
    TUNE = 131072  # samples of a segment its tuning looks at (8 Welch segments of 16 384)

    def __init__(self, order, timeout, time_base="auto"):
        self.order, self.timeout, self.time_base = order, timeout, time_base
        self.gap = int(round(timeout * 1e9))
        self.pend = []  # [(t, q, v, log times)] not emitted yet
        self.npend = 0
        self.cut = None  # index in the pending samples where the next segment starts
        self.last = None  # stamp of the last sample pushed
        self.ctx = None  # (t, q, v) of the current segment's last ≤ CONTEXT emitted samples
        self.setup = None  # autofit.SegmentSetup of the current segment (None: not tuned yet)
        self.use_v = False

    def _flat(self):
        """The pending samples as one (t, q, v, log times) (concatenated once)."""
        if len(self.pend) > 1:
            self.pend = [tuple(np.concatenate([p[i] for p in self.pend]) for i in range(4))]
        return self.pend[0]

    def _take(self, k):
        """The first k pending samples (t, q, v, log times), removed from the pending ones."""
        cat = self._flat()
        self.pend = [tuple(x[k:] for x in cat)] if len(cat[0]) > k else []
        self.npend -= k
        if self.cut is not None:
            self.cut -= k
        return [x[:k] for x in cat]

    def _peek(self, k):
        return [x[:k] for x in self._flat()]

    def push(self, t, q, v, logt, final=False):
        from .. import autofit

        if len(t):
            if self.cut is None:  # the first gap in the pending samples (a segment's end)
                prev = np.r_[t[0] if self.last is None else self.last, t[:-1]]
                gaps = np.flatnonzero(t - prev > self.gap)
                if len(gaps):
                    self.cut = self.npend + int(gaps[0])
            self.pend.append((t, q, v, logt))
            self.npend += len(t)
            self.last = int(t[-1])
        out = []
        b, c = self.BLOCK, self.CONTEXT
        while self.npend:
            ended = self.cut is not None or final
            seg = self.cut if self.cut is not None else self.npend  # rows of this segment
            if self.setup is None:  # nothing of the segment emitted yet: tune it first
                if not ended and seg < self.TUNE:
                    break
                if seg < autofit.min_segment(self.order):
                    st, sq, _, sl = self._take(seg)
                    dof = sq.shape[1]
                    z = np.zeros((seg, self.order, dof))
                    out.append((st, z, np.zeros(seg, bool), sq, sl, z))
                    self._next_segment()
                    continue
                span = min(seg, self.TUNE)
                st, sq, sv, _ = self._peek(span)
                self.use_v = bool(np.all(np.isfinite(sv)))
                self.setup = autofit.setup_segment(
                    st, sq, self.order, dq=sv if self.use_v else None,
                    time_base_mode=self.time_base,
                )  # fmt: skip
            room = seg if ended else seg - c  # rows that can be fitted now
            if room < b and not (ended and room > 0):
                break
            ne = min(b, room)
            ahead = min(seg, ne + c)
            nt, nq, nv, nl = self._peek(ahead)
            nc = 0 if self.ctx is None else len(self.ctx[0])
            full = [nt, nq, nv] if self.ctx is None else [
                np.concatenate([self.ctx[i], x]) for i, x in enumerate((nt, nq, nv))
            ]  # fmt: skip
            dq = full[2] if self.use_v and np.all(np.isfinite(full[2])) else None
            d = np.zeros((len(full[0]), self.order, nq.shape[1]))
            s = np.zeros_like(d)
            rows = slice(nc, nc + ne)
            autofit.fit_rows(self.setup, full[0], full[1], dq, rows, d, s)
            out.append((nt[:ne], d[rows], np.ones(ne, bool), nq[:ne], nl[:ne], s[rows]))
            keep = max(0, nc + ne - c)
            self.ctx = tuple(x[keep : nc + ne] for x in full)
            self._take(ne)
            if self.cut == 0 or (final and not self.npend):
                self._next_segment()
        return out

    def _next_segment(self):
        """The current segment is done: the pending samples (if any) start the next one."""
        self.setup, self.ctx = None, None
        self.cut = None
        if self.npend:  # a later gap among the pending samples
            st = self._flat()[0]
            gaps = np.flatnonzero(np.diff(st) > self.gap)
            self.cut = int(gaps[0]) + 1 if len(gaps) else None


class CentredDerivatives:
    """JointState through the offline centred fit (uses future samples); ``use_velocity``: fit
    measured ones."""

    def __init__(
        self, dof: int, order: int, window: int, degree, timeout: float, use_velocity: bool
    ):
        self.dof, self.use_velocity = dof, use_velocity
        if not window:  # the default: the self-tuning fit (a window or degree: a manual override)
            if degree:
                raise ValueError("estimator settings: --degree needs --window (a manual fit)")
            self.centred = AutoCentred(order, timeout)
            self.description = "self-tuned centred fit (window and degree per joint)"
            return
        self.centred = Centred(order, window, degree, timeout)
        self.description = f"centred offline fit (window {window})"
        try:  # the estimator's own checks of the settings, before any sample
            self.centred.estimate(np.arange(window + 1) * 10**6, np.zeros((window + 1, dof)), None)
        except ValueError as exc:
            raise ValueError(f"estimator settings: {exc}") from None

    @staticmethod
    def _batches(ready, skip) -> list[Batch]:
        out = []
        for t, d, valid, q, logt, sigma in ready:
            bad = int(np.count_nonzero(~valid))
            skip("segment_too_short", bad)
            if bad:
                t, logt, q, d = t[valid], logt[valid], q[valid], d[valid]
                sigma = None if sigma is None else sigma[valid]
            out.append(Batch(t, logt, q, d, sigma))
        return out

    def feed(self, a: Accepted, skip) -> list[Batch]:
        v = a.velocity if self.use_velocity else np.full_like(a.q, np.nan)  # NaN rows: no velocity
        return self._batches(self.centred.push(a.t, a.q, v, a.log_times), skip)

    def finish(self, skip) -> list[Batch]:
        empty = np.zeros((0, self.dof))
        return self._batches(
            self.centred.push(
                np.zeros(0, np.int64), empty, empty, np.zeros(0, np.int64), final=True
            ),
            skip,
        )


def derivative_step(jet: bool, dof: int, opts):
    """The derivative step of the options ``opts`` (AnalyzeOptions)."""
    if jet:
        return GivenDerivatives()
    cls = CausalDerivatives if opts.causal else CentredDerivatives
    return cls(dof, int(opts.order), opts.window, opts.degree, opts.timeout, opts.use_velocity)
