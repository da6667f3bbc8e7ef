"""The per-link step of the bag analysis: a batch of joint jets in, per-link outputs out.

:class:`LinkStep` holds what is built once (model, geometry, link selection,
limits) and returns, per batch, the outputs of the samples whose outputs are
all finite (``dropped`` counts the others, reason ``non_finite_output``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np


@dataclass
class Results:
    """Per-link outputs of the kept samples of one batch (world frame, SI units), S selected links.

    ``t`` stamps (k,) ns, ``log_times`` (k,) ns; ``phi`` (k, S, n, 3, 3), ``a``
    (k, S, n, 3), ``origin`` (k, S, n, 3) fields at the link origins;
    ``angular_velocity`` / ``angular_acceleration`` (k, S, 3); ``max_speed``,
    ``max_acceleration``, ``max_jerk`` (k, S) (0 where the order is missing);
    ``jerk_point`` (k, S, 3); ``exceeded`` (k, S); ``margin`` (k, S) (inf: no limit).
    """

    t: np.ndarray
    log_times: np.ndarray
    phi: np.ndarray
    a: np.ndarray
    origin: np.ndarray
    angular_velocity: np.ndarray
    angular_acceleration: np.ndarray
    max_speed: np.ndarray
    max_acceleration: np.ndarray
    max_jerk: np.ndarray
    jerk_point: np.ndarray
    exceeded: np.ndarray
    margin: np.ndarray

    def __len__(self) -> int:
        return len(self.t)


class LinkStep:
    """Fields, bounds, origin fields, ω, ω̇ and the jerk-limit test of the links ``links`` for batches."""

    def __init__(self, model, order: int, links, limits: np.ndarray, geometry, compiled: bool = True):
        from .. import bounds as bounds_mod
        from .. import _fast_bounds

        self.model, self.order, self.links, self.limits, self.geometry = model, order, tuple(links), limits, geometry
        self.sel = np.array([model.link_names.index(x) for x in self.links], dtype=np.intp)
        self.n_bounds = min(order, 3)
        all_limits = {n: limits[i] for i, n in enumerate(self.links) if math.isfinite(limits[i])}
        self.limits_obj = bounds_mod.Limits(jerk=math.inf, link_jerk=all_limits)
        self.fast = _fast_bounds if (compiled and _fast_bounds.AVAILABLE and order <= 3) else None
        self.pool = None

    SPLIT = 2048  # batches from this size are evaluated in two halves on two threads (the kernels release the GIL)

    def __call__(self, t, log_times, q, derivs) -> tuple[Results | None, int]:
        """(results of the finite samples or None, samples dropped for non-finite outputs)."""
        m = len(t)
        if self.fast is None or m < self.SPLIT:
            return self._evaluate(t, log_times, q, derivs)
        if self.pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self.pool = ThreadPoolExecutor(2, thread_name_prefix="hyperkin-bag-links")
        h = m // 2
        parts = list(self.pool.map(lambda s: self._evaluate(t[s], log_times[s], q[s], derivs[s]),
                                   (slice(0, h), slice(h, m))))
        dropped = parts[0][1] + parts[1][1]
        kept = [r for r, _ in parts if r is not None]
        if len(kept) < 2:
            return (kept[0] if kept else None), dropped
        return Results(*(np.concatenate([getattr(r, f.name) for r in kept])
                         for f in dataclasses.fields(Results))), dropped

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True)
            self.pool = None

    def _evaluate(self, t, log_times, q, derivs) -> tuple[Results | None, int]:
        with np.errstate(all="ignore"):
            f = self.model.motion_fields(q, derivs)
            r = self._fast(f) if self.fast is not None else self._numpy(f)
        speed, acc, jerk, point, exceeded, margin, origin, good = r
        phi, a = f.phi[:, self.sel], f.a[:, self.sel]
        dropped = int(len(good) - np.count_nonzero(good))
        if dropped:
            if dropped == len(good):
                return None, dropped
            t, log_times, phi, a, origin = t[good], log_times[good], phi[good], a[good], origin[good]
            speed, acc, jerk, point, exceeded, margin = (x[good] for x in (speed, acc, jerk, point, exceeded,
                                                                           margin))
        p1 = phi[:, :, 0]
        w = np.stack([p1[..., 2, 1], p1[..., 0, 2], p1[..., 1, 0]], axis=-1)
        if self.order >= 2:
            p2 = phi[:, :, 1]
            wd = np.stack([p2[..., 2, 1] - p2[..., 1, 2], p2[..., 0, 2] - p2[..., 2, 0],
                           p2[..., 1, 0] - p2[..., 0, 1]], axis=-1) * 0.5
        else:
            wd = np.zeros_like(w)
        return Results(t, log_times, phi, a, origin, w, wd, speed, acc, jerk, point, exceeded, margin), dropped

    def _fast(self, f):
        r = self.fast.analyse(f.phi, f.a, f.pose, self.geometry, self.sel, self.n_bounds, self.limits,
                              self.order >= 3)
        return r["speed"], r["acc"], r["jerk"], r["point"], r["exceeded"], r["margin"], r["origin"], r["good"]

    def _numpy(self, f):
        from .. import bounds as bounds_mod

        sel, m = self.sel, len(f.phi)
        b = bounds_mod.field_bounds(self.model, f, orders=tuple(range(1, self.n_bounds + 1)), geometry=self.geometry)
        nb = b.max_norm[:, sel]
        zero = np.zeros((m, len(sel)))
        speed = nb[:, :, 0]
        acc = nb[:, :, 1] if self.order >= 2 else zero
        if self.order >= 3:
            jerk, point = nb[:, :, 2], b.argmax[:, sel, 2]
            chk = bounds_mod.check_limits(b, self.limits_obj)
            exceeded, margin = chk.exceeded[:, sel], chk.margin[:, sel]
        else:  # no jerk field: nothing to bound or check (as the node)
            jerk, point = zero, f.pose[:, sel][:, :, :3, 3]
            exceeded, margin = np.zeros((m, len(sel)), bool), np.full((m, len(sel)), math.inf)
        phi, a = f.phi[:, sel], f.a[:, sel]
        origin = np.einsum("mljab,mlb->mlja", phi, f.pose[:, sel][:, :, :3, 3]) + a
        good = np.all(np.isfinite(phi), axis=(1, 2, 3, 4)) & np.all(np.isfinite(origin), axis=(1, 2, 3))
        good &= np.all(np.isfinite(nb), axis=(1, 2)) & np.all(np.isfinite(point), axis=(1, 2))
        return speed, acc, jerk, point, exceeded, margin, origin[:, :, :self.n_bounds], good
