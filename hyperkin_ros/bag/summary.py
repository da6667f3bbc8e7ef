"""What an analysis found: counts, per-link maxima with their times, ranges over the jerk limit,
the table."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..bounds import link_jerk_limits
from ..reasons import BAG_REASONS

REASON_TEXT = BAG_REASONS
"""Meaning of each reason a sample was skipped for (the node's table plus the offline fit's)."""


def limits_vector(link_names, jerk_limit, link_jerk: dict) -> np.ndarray:
    """Jerk limit of each of ``link_names`` (m/s³, inf: none) as the node reads its parameters:
    :func:`hyperkin_ros.bounds.link_jerk_limits` (limits of other links are not looked at)."""
    names = tuple(link_names)
    return link_jerk_limits(names, jerk_limit, {k: v for k, v in link_jerk.items() if k in names})


@dataclass
class LinkStats:
    """Maxima of one link (m/s, m/s², m/s³) with their stamps (ns; None while all values are 0)."""

    max_speed: float = 0.0
    t_speed: int | None = None
    max_acceleration: float = 0.0
    t_acceleration: int | None = None
    max_jerk: float = 0.0
    t_jerk: int | None = None
    geometry: bool = True
    violations: list = field(default_factory=list)  # [(start_ns, end_ns, samples, peak)]
    open: list | None = None
    exceeded_samples: int = 0

    def add(self, t, speed, acc, jerk, exceeded) -> None:
        """One batch of this link: stamps (k,) and its per-sample values."""
        for arr, attr in ((speed, "speed"), (acc, "acceleration"), (jerk, "jerk")):
            k = int(np.argmax(arr))
            if arr[k] > getattr(self, f"max_{attr}"):
                setattr(self, f"max_{attr}", float(arr[k]))
                setattr(self, f"t_{attr}", int(t[k]))
        if exceeded.any() or self.open is not None:
            self.track_ranges(t, exceeded, jerk)

    def track_ranges(self, t, ex, jerk) -> None:
        """Merge consecutive exceeded samples into [start, end, samples, peak] ranges (across
        batches)."""
        n = len(t)
        self.exceeded_samples += int(np.count_nonzero(ex))
        i = 0
        if self.open is not None:
            k = int(np.argmin(ex)) if not ex.all() else n  # first non-exceeded sample
            if k:
                self.open[1], self.open[2] = int(t[k - 1]), self.open[2] + k
                self.open[3] = max(self.open[3], float(jerk[:k].max()))
            if k < n:
                self.violations.append(tuple(self.open))
                self.open = None
            i = k
        d = np.diff(np.r_[0, ex[i:].astype(np.int8), 0])
        starts, ends = np.flatnonzero(d == 1) + i, np.flatnonzero(d == -1) + i  # ends exclusive
        for a, b in zip(starts.tolist(), ends.tolist()):
            rng = [int(t[a]), int(t[b - 1]), b - a, float(jerk[a:b].max())]
            if b < n:
                self.violations.append(tuple(rng))
            else:
                self.open = rng

    def close(self) -> None:
        if self.open is not None:
            self.violations.append(tuple(self.open))
            self.open = None


@dataclass
class AnalysisSummary:
    """What :func:`analyze_bag` did: counts, per-link maxima and violation ranges, stage
    timings."""

    topic: str = ""
    msgtype: str = ""
    order: int = 3
    estimator: str = ""
    messages: int = 0
    analysed: int = 0
    skipped: dict = field(default_factory=dict)  # reason -> count
    unknown_joints: dict = field(default_factory=dict)  # name -> messages that carried it
    links: dict = field(default_factory=dict)  # link -> LinkStats
    limits: dict = field(default_factory=dict)  # link -> jerk limit (inf: none)
    first_stamp: int | None = None
    last_stamp: int | None = None
    timings: dict = field(default_factory=dict)
    outputs: dict = field(default_factory=dict)
    damage: list = field(default_factory=list)  # salvage report lines of a damaged bag

    def skip(self, reason: str, count: int) -> None:
        if count:
            self.skipped[reason] = self.skipped.get(reason, 0) + int(count)

    def add_messages(self, ch) -> None:
        """A decoded chunk: messages read and joints not in the model."""
        self.messages += len(ch.stamps)
        for name, k in ch.unknown_names.items():
            self.unknown_joints[name] = self.unknown_joints.get(name, 0) + k

    def add_results(self, r) -> None:
        """Per-link maxima and limit ranges of one batch of Results."""
        o = r.out
        speed, acc, jerk = o.max_speed, o.max_acceleration, o.max_jerk
        for i, s in enumerate(self.links.values()):
            s.add(r.t, speed[:, i], acc[:, i], jerk[:, i], o.exceeded[:, i])
        if self.first_stamp is None:
            self.first_stamp = int(r.t[0])
        self.last_stamp = int(r.t[-1])
        self.analysed += len(r.t)

    @property
    def violations(self) -> dict:
        return {k: v.violations for k, v in self.links.items() if v.violations}

    def _link_lines(self, rel, at) -> list[str]:
        head = (
            f"{'link':<22}{'max speed':>11}{'@t':>9}{'max acc':>11}{'@t':>9}"
            f"{'max jerk':>12}{'@t':>9}"
            f"{'limit':>10}  violations"
        )
        lines = [head, "-" * len(head)]
        for name, s in self.links.items():
            lim = self.limits.get(name, math.inf)
            viol = (
                "-"
                if not s.violations
                else f"{len(s.violations)} ranges, {s.exceeded_samples} samples"
            )
            if not s.geometry:  # (its violations, if any, stay shown: the bound is real)
                viol += " (no geometry: bounds at its origin)"
            lines.append(
                f"{name:<22}{s.max_speed:11.4g}{at(s.t_speed)}{s.max_acceleration:11.4g}"
                f"{at(s.t_acceleration)}{s.max_jerk:12.4g}{at(s.t_jerk)}"
                f"{(f'{lim:.4g}' if math.isfinite(lim) else 'none'):>10}  {viol}"
            )
        for name, s in self.links.items():
            for a, b, k, peak in s.violations[:20]:
                lines.append(
                    f"  {name}: jerk over {self.limits[name]:.4g} m/s^3 "
                    f"from {rel(a):.4f} to {rel(b):.4f} s"
                    f" ({k} samples, peak {peak:.4g})"
                )
            if len(s.violations) > 20:
                lines.append(f"  {name}: ... {len(s.violations) - 20} more ranges")
        return lines

    def table(self) -> str:
        """The human summary printed by ``hyperkin analyze`` (times relative to the first
        stamp, s)."""
        t0 = self.first_stamp or 0

        def rel(t):
            return (t - t0) * 1e-9

        def at(t):
            return f"{'-':>9}" if t is None else f"{rel(t):9.3f}"

        def stamp(t):
            return f"{t // 10**9}.{t % 10**9:09d}"

        lines = [
            f"topic {self.topic} [{self.msgtype}], order {self.order}, "
            f"derivatives: {self.estimator}",
            f"messages {self.messages}, analysed {self.analysed}, skipped "
            + (", ".join(f"{k}: {v}" for k, v in sorted(self.skipped.items())) or "0"),
        ]
        if self.unknown_joints:
            lines.append(
                "ignored joints not in the URDF: "
                + ", ".join(f"{k} ({v} msgs)" for k, v in sorted(self.unknown_joints.items()))
            )
        if self.first_stamp is not None:
            lines.append(
                f"stamps {stamp(self.first_stamp)} .. {stamp(self.last_stamp)} s "
                f"(times below relative to the first, s)"
            )
        lines += [f"damaged bag: {d}" for d in self.damage]
        lines += self._link_lines(rel, at)
        if self.timings:
            total = sum(self.timings.values())
            lines.append(
                "time: "
                + ", ".join(f"{k} {v:.2f} s" for k, v in self.timings.items())
                + f" (total {total:.2f} s, {self.analysed / max(total, 1e-9):,.0f} samples/s)"
            )
        return "\n".join(lines)
