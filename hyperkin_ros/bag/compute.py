"""The per-link step of the bag analysis: a batch of joint jets in, per-link outputs out.

The computation is :func:`hyperkin_ros.pipeline.link_outputs` (the node's, so the
numbers agree by construction); :class:`LinkStep` holds two sets of T workspaces (T =
``_jit.worker_threads()``, ``HYPERKIN_THREADS``): batches of at least ``SPLIT`` samples are
evaluated in T parts on T threads (the compiled POE, link and σ kernels release the GIL; each
sample is independent of the others, so the numbers do not depend on the split; the parts stay
T results, in order, so nothing is copied) and keeps the
samples whose outputs are all finite (``dropped`` counts the others, reason
``non_finite_output``).  The outputs are the workspaces' reused arrays
(``link_outputs(..., reuse=True)``: no allocation per chunk), the two sets taken in turn: a
batch's results stay valid during the next call and until the one after it, so the analysis
writes batch i while it computes batch i + 1 and must be done with i before i + 2.
"""

from __future__ import annotations

import dataclasses
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from .. import _jit
from ..bounds import Limits
from ..pipeline import LinkOutputs, Workspace, link_outputs

_PER_SAMPLE = tuple(
    f.name
    for f in dataclasses.fields(LinkOutputs)
    if f.name not in ("link_names", "order", "limit")
)


@dataclass
class Results:
    """Per-link outputs of the kept samples of one batch: stamps ``t`` (k,) ns, bag times (k,) ns,
    and ``out``, a :class:`~hyperkin_ros.pipeline.LinkOutputs` of k samples (world frame, SI
    units)."""

    t: np.ndarray
    log_times: np.ndarray
    out: LinkOutputs

    def __len__(self) -> int:
        return len(self.t)

    def part(self, s: int, e: int) -> "Results":
        """Samples [s, e)."""
        return Results(self.t[s:e], self.log_times[s:e], _take(self.out, slice(s, e)))


def _take(out: LinkOutputs, rows) -> LinkOutputs:
    return dataclasses.replace(out, **{k: getattr(out, k)[rows] for k in _PER_SAMPLE})


class LinkStep:
    """The pipeline's outputs of the links ``links`` (jerk limits ``limits`` (S,) m/s³, inf: none)
    for batches; ``limit_confidence``: the workspaces' (see ``pipeline.Workspace``)."""

    SPLIT = 2048  # batches from this size are split over the threads
    MAX_BATCH = 20000
    """The largest batch a call takes (:meth:`pieces` cuts larger ones; the default read chunk):
    the workspaces' reused arrays are ~5.5 kB per sample (iiwa, order 3), 2 × 110 MB."""

    def __init__(
        self, model, order: int, links, limits: np.ndarray, geometry, limit_confidence=0.0
    ):
        lim = Limits(
            jerk=math.inf,
            link_jerk={n: float(v) for n, v in zip(links, limits) if math.isfinite(v)},
        )
        self.threads = _jit.worker_threads()
        # two sets: a batch's results (the reused arrays of one set) stay valid while the next
        # batch is computed into the other set (the outputs stage overlaps the link stage)
        self.sets = [
            [
                Workspace(
                    model, order, links, lim, geometry=geometry, limit_confidence=limit_confidence
                )
                for _ in range(self.threads)
            ]
            for _ in range(2)
        ]
        self.turn = 0
        self.pool = None

    def __call__(self, t, log_times, q, derivs, sigma=None) -> tuple[list[Results], int]:
        """(results of the finite samples, in order (one part per thread), samples dropped for
        non-finite outputs); ``sigma``: the derivatives' 1σ (None: exact), see
        :func:`~hyperkin_ros.pipeline.link_outputs`."""
        m = len(t)
        workspaces, self.turn = self.sets[self.turn], 1 - self.turn
        if m < self.SPLIT or self.threads < 2:
            out = link_outputs(workspaces[0], q, derivs, sigma=sigma, reuse=True)
            parts = [(slice(0, m), out)]
        else:
            if self.pool is None:
                self.pool = ThreadPoolExecutor(
                    self.threads, thread_name_prefix="hyperkin-bag-links"
                )
            k = self.threads
            spans = [slice(m * i // k, m * (i + 1) // k) for i in range(k)]
            parts = list(
                zip(
                    spans,
                    self.pool.map(
                        lambda ws, s: link_outputs(
                            ws,
                            q[s],
                            derivs[s],
                            sigma=None if sigma is None else sigma[s],
                            reuse=True,
                        ),
                        workspaces,
                        spans,
                    ),
                )
            )
        results, dropped = [], 0
        for s, out in parts:
            r, k = self._kept(t[s], log_times[s], out)
            dropped += k
            if r is not None:
                results.append(r)
        return results, dropped

    @classmethod
    def pieces(cls, batch) -> list:
        """``batch`` (an estimation Batch) cut into consecutive pieces of at most
        :attr:`MAX_BATCH` samples (views; one piece: the batch itself)."""
        m = len(batch.t)
        if m <= cls.MAX_BATCH:
            return [batch]
        step = -(-m // -(-m // cls.MAX_BATCH))  # equal pieces
        out = []
        for s in range(0, m, step):
            rows = slice(s, s + step)
            sig = None if batch.sigma is None else batch.sigma[rows]
            out.append(
                type(batch)(
                    batch.t[rows], batch.log_times[rows], batch.q[rows], batch.derivs[rows], sig
                )
            )
        return out

    @staticmethod
    def _kept(t, log_times, out) -> tuple[Results | None, int]:
        good = out.finite
        if good.all():
            return Results(t, log_times, out), 0
        dropped = int(len(good) - np.count_nonzero(good))
        if dropped == len(good):
            return None, dropped
        return Results(t[good], log_times[good], _take(out, good)), dropped

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True)
            self.pool = None
