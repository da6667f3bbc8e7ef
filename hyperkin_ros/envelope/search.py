"""Worst-case envelope of every link's speed, acceleration and jerk under joint limits.

``envelope(model, limits)`` gives, per link and order j = 1..n, ``upper``: a rigorous bound
of max |d^j p/dt^j| over the link's geometry (the vertex sets of ``field_bounds``) over every
q inside the position limits and |q̇ᵢ| ≤ vᵢ, |q̈ᵢ| ≤ aᵢ, |q⃛ᵢ| ≤ jᵢ; ``lower``: the value at a
witness state inside the limits, recomputed through ``KinematicModel.motion_fields`` and
``field_bounds`` (a user re-evaluating the witness gets ``lower``); gap = (upper − lower)/upper.

Method: branch and bound per link and order over nodes = (box of the link's joint positions,
box of its joint velocities, patch of directions of a cube face), bounded by
:func:`hyperkin_ros.envelope.enclosure.node_bounds`; the inner maximum over the highest
derivatives (and q̈ for the jerk) is exact through the zonotope's support.  Symmetries: the
first joint's position changes no norm (fixed at mid-range when its column moves no other
joint of the path), joints off the path do not move the link, and time reversal
(q̇, q̈, q⃛) → (−q̇, q̈, −q⃛) keeps every norm (the first column's q̇ ≥ 0).  Nodes are
evaluated in batches, the one with the largest bound first; nodes whose bound is at most
lower / (1 − gap) are dropped (their largest bound is kept for ``upper``).  The witness is
the best node centre improved by a pattern search over (q, q̇) with the inner maximum.
All searches share ``time_limit`` and take turns (one batch of splits each).
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..bounds import LinkGeometry, field_bounds, prepare_geometry
from ..kinematics import FIXED
from .enclosure import ROUNDING, inner_max, link_chain, node_bounds, order_constants
from .limits import JointLimits

__all__ = ["envelope", "Envelope", "OrderEnvelope", "ORDER_NAMES"]

ORDER_NAMES = {1: "speed", 2: "acceleration", 3: "jerk"}
"""JSON key of each order (m/s, m/s², m/s³)."""

_BATCH = 24  # nodes split per step (48 children evaluated in one call)
_PROGRESS_S = 0.5


@dataclass(frozen=True, eq=False)
class OrderEnvelope:
    """Envelope of one link and order j: ``upper`` (rigorous), ``lower`` (at the witness),
    ``gap`` = (upper − lower)/upper (0 when upper is at the rounding allowance: a field that
    is zero, e.g. a link whose points lie on every axis moving it); units m/s^j.

    ``witness_q`` (dof,) and ``witness_derivatives`` (j, dof) (rows q̇, q̈, q⃛ up to j) are in
    the model's joint order; ``share`` (dof,): each joint's fraction of the highest-derivative
    term at the witness (|u·A_c x_c| / Σ, u the field's direction at the witness point; the
    joint whose limit dominates has the largest share).  ``boxes``: nodes evaluated.
    """

    upper: float
    lower: float
    gap: float
    witness_q: np.ndarray
    witness_derivatives: np.ndarray
    share: np.ndarray
    boxes: int = 0


@dataclass(frozen=True, eq=False)
class Envelope:
    """Result of :func:`envelope`: ``links[name][j]`` is the :class:`OrderEnvelope` of order j.

    ``stopped`` is "gap" when every link and order reached the gap asked, else "time_limit";
    ``elapsed_s`` the wall time of the search (s).
    """

    robot: str
    order: int
    joint_names: tuple[str, ...]
    links: dict = field(default_factory=dict)
    stopped: str = "gap"
    elapsed_s: float = 0.0

    def as_json(self) -> dict:
        """The issue's JSON schema (SI units, joint arrays in ``joint_names`` order), plus
        "sensitivity" (per-joint shares), "boxes" per entry and "elapsed_s"."""
        links = {}
        for name, per in self.links.items():
            links[name] = {
                ORDER_NAMES[j]: {
                    "upper": float(e.upper),
                    "lower": float(e.lower),
                    "gap": float(e.gap),
                    "witness": {
                        "q": [float(x) for x in e.witness_q],
                        "derivatives": [[float(x) for x in row] for row in e.witness_derivatives],
                    },
                    "sensitivity": [float(x) for x in e.share],
                    "boxes": int(e.boxes),
                }
                for j, e in per.items()
            }
        return {
            "robot": self.robot,
            "order": int(self.order),
            "joint_names": list(self.joint_names),
            "links": links,
            "stopped": self.stopped,
            "elapsed_s": float(self.elapsed_s),
        }


# ------------------------------------------------------------------------------ input checks
def _check_limits(model, limits, order: int) -> None:
    if not isinstance(limits, JointLimits):
        raise ValueError(f"limits must be a JointLimits, got {type(limits).__name__}")
    names = tuple(limits.joint_names)
    want = tuple(model.joint_names)
    if names != want:
        missing = [n for n in want if n not in names]
        extra = [n for n in names if n not in want]
        if missing or extra:
            raise ValueError(
                "joint limits do not match the model's joints: "
                + (f"missing {missing}" if missing else "")
                + ("; " if missing and extra else "")
                + (f"not in the model {extra}" if extra else "")
            )
        raise ValueError(f"joint limits must list the joints in the model's order {list(want)}")
    fields = [("lower", 0), ("upper", 0), ("velocity", 1), ("acceleration", 2), ("jerk", 3)]
    for what, need in fields:
        try:
            arr = np.asarray(getattr(limits, what), dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"joint limits: {what} is not numeric") from None
        if arr.shape != (len(want),):
            raise ValueError(
                f"joint limits: {what} has shape {arr.shape}, want ({len(want)},) for "
                f"joints {list(want)}"
            )
        if need > order:
            continue
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise ValueError(
                f"joint limits: {what} of joint {want[bad[0]]!r} is {arr[bad[0]]!r} "
                "(must be finite: the envelope would be unbounded)"
            )
        if need and np.any(arr <= 0):
            i = int(np.flatnonzero(arr <= 0)[0])
            raise ValueError(
                f"joint limits: {what} of joint {want[i]!r} must be > 0, got {arr[i]!r}"
            )
    lo, hi = np.asarray(limits.lower, float), np.asarray(limits.upper, float)
    inv = np.flatnonzero(lo > hi)
    if inv.size:
        i = int(inv[0])
        raise ValueError(
            f"joint limits: position range of joint {want[i]!r} is inverted "
            f"(lower {lo[i]!r} > upper {hi[i]!r})"
        )


def _check_args(model, limits, links, order, gap, time_limit, progress):
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)):
        raise ValueError(f"order must be an integer 1..3, got {order!r}")
    if not 1 <= int(order) <= 3:
        raise ValueError(
            f"order {order} not available: joint limits give |q̇|, |q̈|, |q⃛| (orders 1..3)"
        )
    try:
        g = float(gap)
    except (TypeError, ValueError):
        raise ValueError(f"gap must be a number in (0, 1), got {gap!r}") from None
    if not 0.0 < g < 1.0:
        raise ValueError(f"gap must be in (0, 1), got {gap!r}")
    if time_limit is not None:
        try:
            t = float(time_limit)
        except (TypeError, ValueError):
            raise ValueError(
                f"time_limit must be a number of seconds > 0, got {time_limit!r}"
            ) from None
        if not (t > 0 and math.isfinite(t)):
            raise ValueError(f"time_limit must be finite and > 0 s, got {time_limit!r}")
    if progress is not None and not callable(progress):
        raise ValueError("progress must be callable(dict) or None")
    _check_limits(model, limits, int(order))
    moving = _moving_links(model)
    if links is None:
        return moving
    if isinstance(links, str):
        links = [links]
    out = []
    for name in links:
        if name not in model.link_names:
            raise ValueError(f"unknown link {name!r}; known: {', '.join(model.link_names)}")
        index = model.link_names.index(name)
        if index not in out:  # a name given twice is searched once
            out.append(index)
    return out


def _moving_links(model) -> list[int]:
    """Indices of the links with a moving joint on their path from the root."""
    moves = np.zeros(len(model.link_names), bool)
    for i in range(1, len(model.link_names)):
        moves[i] = moves[int(model.parent[i])] or model.kind[i] != FIXED
    return [int(i) for i in np.flatnonzero(moves)]


# ------------------------------------------------------------------------------ one search
class _Search:
    """Branch and bound of one link and order (see the module docstring)."""

    def __init__(self, model, chain, order, limits, gap):
        self.model, self.chain, self.order, self.gap = model, chain, order, gap
        cols = chain.cols
        self.nc = nc = len(cols)
        self.v = np.asarray(limits.velocity, float)[cols]
        self.a = np.asarray(limits.acceleration, float)[cols]
        self.j = np.asarray(limits.jerk, float)[cols]
        self.const = order_constants(chain, order, self.v, self.a, self.j)
        lo, hi = np.asarray(limits.lower, float), np.asarray(limits.upper, float)
        self.base_q = 0.5 * (lo + hi)
        self.qlo, self.qhi = lo[cols].copy(), hi[cols].copy()
        if chain.symmetric >= 0:  # the first joint's position changes no norm
            mid = self.base_q[cols[chain.symmetric]]
            self.qlo[chain.symmetric] = self.qhi[chain.symmetric] = mid
        if order >= 2:
            self.vlo, self.vhi = -self.v.copy(), self.v.copy()
            self.vlo[0] = 0.0  # time reversal keeps every norm
        else:
            self.vlo = self.vhi = np.zeros(nc)
        self.heap: list = []
        self.turns = 0
        self.count = 0
        self.boxes = 0
        self.pruned_max = 0.0
        self.best = -1.0
        self.best_state = None  # (q cols, qd cols, signs)
        self.ascended_at = -2.0
        self._push(np.r_[self.qlo, self.qhi, self.vlo, self.vhi][None])
        self.ascend(iterations=8)

    # node rows: [qlo (nc), qhi, vlo, vhi]
    def _nodes(self, rows):
        nc = self.nc
        qlo, qhi = rows[:, :nc], rows[:, nc : 2 * nc]
        vlo, vhi = rows[:, 2 * nc : 3 * nc], rows[:, 3 * nc : 4 * nc]
        q = np.repeat(self.base_q[None], len(rows), axis=0)
        qd = np.zeros_like(q)
        q[:, self.chain.cols] = 0.5 * (qlo + qhi)
        qd[:, self.chain.cols] = 0.5 * (vlo + vhi)
        return {
            "q": q,
            "qd": qd,
            "hq": 0.5 * (qhi - qlo),
            "hv": 0.5 * (vhi - vlo),
        }

    @property
    def threshold(self) -> float:
        """Nodes bounded by at most this cannot change the result at the gap asked (and a
        bound at the rounding allowance is a zero field)."""
        floor = 10.0 * ROUNDING * self.const.f_scale
        return max(self.best / (1.0 - self.gap) if self.best > 0 else 0.0, floor)

    def _push(self, rows):
        node = self._nodes(rows)
        res = node_bounds(self.model, self.chain, self.const, node)
        self.boxes += len(rows)
        k = int(np.argmax(res["value"]))
        if res["value"][k] > self.best:
            self._improve(res["value"][k], node["q"][k], node["qd"][k], res["signs"][k])
        thr = self.threshold
        for i in range(len(rows)):
            u = float(res["upper"][i])
            if u <= thr:
                self.pruned_max = max(self.pruned_max, u)
                continue
            self.count += 1
            heapq.heappush(self.heap, (-u, self.count, rows[i], int(np.argmax(res["score"][i]))))

    def _improve(self, value, q, qd, signs):
        self.best = float(value)
        self.best_state = (q.copy(), qd.copy(), signs.copy())

    @property
    def upper(self) -> float:
        top = -self.heap[0][0] if self.heap else 0.0
        return max(top, self.pruned_max, self.best)

    @property
    def done(self) -> bool:
        return not self.heap or -self.heap[0][0] <= self.threshold

    @property
    def current_gap(self) -> float:
        up = self.upper
        floor = 10.0 * ROUNDING * self.const.f_scale
        return (up - max(self.best, 0.0)) / up if up > floor else 0.0

    def step(self):
        """Split the ``_BATCH`` nodes of largest bound and bound their children."""
        thr = self.threshold
        kids = []
        while self.heap and len(kids) < 2 * _BATCH:
            negu, _, row, dim = heapq.heappop(self.heap)
            if -negu <= thr:
                self.pruned_max = max(self.pruned_max, -negu)
                continue
            kids.extend(self._split(row, dim))
        if kids:
            self._push(np.array(kids))

    def _split(self, row, dim):
        nc = self.nc
        a, b = row.copy(), row.copy()
        lo_i = dim if dim < nc else 2 * nc + (dim - nc)  # a position or a velocity interval
        hi_i = lo_i + nc
        mid = 0.5 * (row[lo_i] + row[hi_i])
        a[hi_i], b[lo_i] = mid, mid
        return [a, b]

    # -------------------------------------------------------------------------- the witness
    def _inner(self, qc, qdc):
        q = np.repeat(self.base_q[None], len(qc), axis=0)
        qd = np.zeros_like(q)
        q[:, self.chain.cols] = qc
        qd[:, self.chain.cols] = qdc
        val, signs = inner_max(self.model, self.chain, self.const, q, qd)
        return val, signs, q, qd

    def ascend(self, iterations: int = 30):
        """Pattern search over (q, q̇) of the link (inside the limits) from the best state."""
        if self.best_state is None:
            return
        self.ascended_at = self.best
        cols = self.chain.cols
        qc, qdc = self.best_state[0][cols].copy(), self.best_state[1][cols].copy()
        lo = np.r_[self.qlo, self.vlo if self.order >= 2 else np.zeros(self.nc)]
        hi = np.r_[self.qhi, self.vhi if self.order >= 2 else np.zeros(self.nc)]
        x = np.r_[qc, qdc]
        free = np.flatnonzero(hi > lo)
        if free.size == 0:
            val, signs, q, qd = self._inner(qc[None], qdc[None])
            if val[0] > self.best:
                self._improve(val[0], q[0], qd[0], signs[0])
            return
        step = 0.25 * (hi - lo)
        val, signs, q, qd = self._inner(x[None, : self.nc], x[None, self.nc :])
        fx = val[0]
        if fx > self.best:
            self._improve(fx, q[0], qd[0], signs[0])
        for _ in range(iterations):
            cand = np.repeat(x[None], 2 * free.size, axis=0)
            idx = np.arange(free.size)
            cand[idx, free] += step[free]
            cand[free.size + idx, free] -= step[free]
            cand = np.clip(cand, lo, hi)
            val, signs, q, qd = self._inner(cand[:, : self.nc], cand[:, self.nc :])
            k = int(np.argmax(val))
            if val[k] > fx:
                x, fx = cand[k], val[k]
                if fx > self.best:
                    self._improve(fx, q[k], qd[k], signs[k])
            else:
                step = 0.5 * step
                if np.all(step[free] < 1e-7 * np.maximum(hi - lo, 1e-300)[free]):
                    break

    def result(self, geometry) -> OrderEnvelope:
        """The witness re-evaluated through KinematicModel + field_bounds, and the bounds."""
        model, order, cols, nc = self.model, self.order, self.chain.cols, self.nc
        q, qd, signs = self.best_state
        d = np.zeros((order, model.dof))
        if order == 1:
            d[0, cols] = signs[:nc] * self.v
        elif order == 2:
            d[0], d[1, cols] = qd, signs[:nc] * self.a
        else:
            d[0], d[1, cols], d[2, cols] = qd, signs[nc:] * self.a, signs[:nc] * self.j
        f = model.motion_fields(q, d)
        b = field_bounds(model, f, orders=[order], geometry=geometry)
        lower = float(b.max_norm[self.chain.link, 0])
        upper = max(self.upper, lower)
        floor = 10.0 * ROUNDING * self.const.f_scale  # a bound at rounding level: a zero field
        gap = (upper - lower) / upper if upper > floor else 0.0
        return OrderEnvelope(
            upper, lower, gap, q.copy(), d, self._share(q, d, b), boxes=self.boxes
        )

    def _share(self, q, d, b) -> np.ndarray:
        """Per-joint fraction of the highest-derivative term along the witness field."""
        model, order, link = self.model, self.order, self.chain.link
        point = b.argmax[link, 0]
        base = d.copy()
        base[order - 1] = 0.0
        dof = model.dof
        rows = np.repeat(base[None], dof + 1, axis=0)
        for i in range(dof):
            rows[i + 1, order - 1, i] = d[order - 1, i]
        f = model.motion_fields(np.repeat(q[None], dof + 1, axis=0), rows)
        vals = f.at(link, point)[:, order - 1]  # (dof + 1, 3)
        total = model.motion_fields(q, d).at(link, point)[order - 1]
        n = np.linalg.norm(total)
        if n == 0:
            return np.zeros(dof)
        part = np.abs((vals[1:] - vals[0]) @ (total / n))
        s = part.sum()
        return part / s if s > 0 else part


# ------------------------------------------------------------------------------ the driver
def envelope(
    model,
    limits: JointLimits,
    *,
    links=None,
    order: int = 3,
    gap: float = 0.05,
    time_limit: float | None = None,
    progress: Callable[[dict], None] | None = None,
    geometry: LinkGeometry | None = None,
) -> Envelope:
    """Worst-case envelope of every moving link (or ``links``: names) for orders 1..``order``.

    ``limits``: :class:`JointLimits` in the model's joint order (positions, |q̇|, |q̈|, |q⃛|;
    only the derivatives up to ``order`` are needed).  Stops when every (link, order) has
    (upper − lower)/upper ≤ ``gap`` (``stopped`` "gap") or after ``time_limit`` s
    ("time_limit").  ``progress(dict)`` is called about every 0.5 s with link, order, upper,
    lower, gap, boxes, elapsed.  ``geometry``: the vertex sets to bound over
    (:func:`~hyperkin_ros.bounds.prepare_geometry` of ``model``, whose defaults are used when
    None; pass one built with a mesh ``resolver`` or ``missing_mesh="warn"``).  Links fixed
    to the root are left out (their fields are 0); a named one is reported with upper =
    lower = 0.  Raises ``ValueError`` (one line) on bad
    input.
    """
    idx = _check_args(model, limits, links, order, gap, time_limit, progress)
    order, gap = int(order), float(gap)
    start = time.monotonic()
    deadline = math.inf if time_limit is None else start + float(time_limit)
    geometry = prepare_geometry(model) if geometry is None else geometry
    if tuple(geometry.link_names) != tuple(model.link_names):
        raise ValueError("geometry was prepared for another model (its links differ)")
    moving = set(_moving_links(model))
    searches: list[_Search] = []
    zero: dict = {}
    for li in idx:
        name = model.link_names[li]
        if li not in moving:
            zero[name] = li
            continue
        chain = link_chain(model, li, geometry.shapes.vertices[li], limits.lower, limits.upper)
        for j in range(1, order + 1):  # every (link, order) gets its search and an upper bound,
            searches.append(_Search(model, chain, j, limits, gap))  # however short time_limit
    last = time.monotonic()
    stopped = "gap"
    rounds = 0
    while True:
        open_ = [s for s in searches if not s.done]
        if not open_:
            break
        if time.monotonic() > deadline:
            stopped = "time_limit"
            break
        # the searches take turns (each split batch a turn), the largest gap first in a round:
        # one slow, high-dimensional search must not starve the others
        rounds += 1
        s = sorted(open_, key=lambda x: (x.turns, -x.current_gap))[0]
        s.turns += 1
        s.step()
        if s.best > s.ascended_at * 1.0001 and s.boxes % 480 < 2 * _BATCH:
            s.ascend()
        now = time.monotonic()
        if progress is not None and now - last >= _PROGRESS_S:
            last = now
            worst = max(searches, key=lambda x: x.current_gap)
            progress(
                {
                    "link": s.chain.name,
                    "order": s.order,
                    "upper": s.upper,
                    "lower": s.best,
                    "gap": s.current_gap,
                    "boxes": s.boxes,
                    "elapsed": now - start,
                    "worst_gap": worst.current_gap,
                    "worst": f"{worst.chain.name} order {worst.order}",
                    "within_gap": sum(x.current_gap <= gap for x in searches),
                    "searches": len(searches),
                }
            )
    for s in searches:  # a last ascent where the search found a better state since the last
        if s.best > s.ascended_at * 1.0001 or s.ascended_at < 0:
            s.ascend(iterations=12)
    out: dict = {}
    for s in searches:
        out.setdefault(s.chain.name, {})[s.order] = s.result(geometry)
    for name in zero:
        out[name] = {
            j: OrderEnvelope(
                0.0,
                0.0,
                0.0,
                0.5 * (limits.lower + limits.upper),
                np.zeros((j, model.dof)),
                np.zeros(model.dof),
            )
            for j in range(1, order + 1)
        }
    ordered = {n: out[n] for n in (model.link_names[i] for i in idx) if n in out}
    robot = model.urdf.robot.name if model.urdf is not None else "dh"
    return Envelope(
        robot, order, tuple(model.joint_names), ordered, stopped, time.monotonic() - start
    )
