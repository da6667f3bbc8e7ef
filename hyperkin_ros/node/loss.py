"""Samples that never reached the node: exact from JointJet ``seq`` gaps, else from stamp gaps."""

from __future__ import annotations

from collections import Counter, deque

LOSS_GAP_FACTOR = 1.5
"""A stamp gap counts as suspected loss when it exceeds this many median periods."""


class GapTracker:
    """Samples missing from one stream, estimated from its header stamps (no sequence numbers).

    Keeps the last 64 periods between consecutive increasing stamps; once 8 are known,
    a gap ``d`` longer than ``LOSS_GAP_FACTOR`` median periods ``p`` counts
    ``round(d / p) - 1`` samples as suspected lost (exact for a uniform stream, an
    estimate under jitter), unless it is longer than ``max_gap_ns``: that is a pause or a
    publisher restart (counted in ``gaps``), not loss.  Gap periods do not enter the median.
    """

    __slots__ = ("periods", "last", "median", "gaps", "max_gap_ns", "_since")

    def __init__(self, max_gap_ns: int):
        self.periods = deque(maxlen=64)
        self.last = None
        self.median = 0
        self.gaps = 0
        self.max_gap_ns = int(max_gap_ns)
        self._since = 0

    def observe(self, t_ns: int, count: bool = True) -> int:
        """Suspected lost samples between the last stamp and ``t_ns`` (0 unless ``count``)."""
        last = self.last
        if (
            last is None or t_ns <= last
        ):  # first sample, or backwards/repeated (rejected or harmless)
            if last is None:
                self.last = t_ns
            return 0
        self.last = t_ns
        d = t_ns - last
        med = self.median
        if med and d > LOSS_GAP_FACTOR * med:
            if d > self.max_gap_ns:
                self.gaps += 1
                return 0
            return max(int(round(d / med)) - 1, 1) if count else 0
        self.periods.append(d)
        self._since += 1
        if len(self.periods) >= 8 and (self._since >= 16 or not med):
            self._since = 0
            s = sorted(self.periods)
            h = len(s) // 2
            # = int(np.median(...)) (the ints are far below 2**53: the float mean is exact)
            self.median = int(s[h] if len(s) % 2 else (s[h - 1] + s[h]) / 2)
        return 0


class LossAccount:
    """Loss accounting of the node's inputs: ``lost_seq`` (exact, JointJet seq gaps),
    ``seq_restarts`` (a seq that does not increase), ``suspected_lost[stream]`` (stamp gaps,
    for JointState and JointJet without seq) and ``stream_gaps`` (pauses, not loss)."""

    def __init__(self, max_gap_s: float):
        self.max_gap_ns = int(max_gap_s * 1e9)
        self.lost_seq = 0
        self.seq_restarts = 0
        self.suspected_lost: Counter = Counter()
        self._seq_last = 0
        self._gaps: dict[str, GapTracker] = {}

    def track(self, stream: str, seq: int, stamp_ns: int) -> None:
        """One sample of ``stream`` with sequence number ``seq`` (0: none) and stamp (ns)."""
        if seq > 0:
            last = self._seq_last
            if last and seq > last + 1:
                self.lost_seq += seq - last - 1
            elif last and seq <= last:  # the publisher restarted (or a second one joined)
                self.seq_restarts += 1
            self._seq_last = seq
        g = self._gaps.get(stream)
        if g is None:
            g = self._gaps[stream] = GapTracker(self.max_gap_ns)
        missing = g.observe(stamp_ns, count=seq == 0)
        if missing:
            self.suspected_lost[stream] += missing

    def restart(self) -> None:
        """After a time jump: the stamp-gap trackers and the seq count start over (no loss)."""
        self._gaps.clear()
        self._seq_last = 0

    @property
    def stream_gaps(self) -> int:
        return sum(g.gaps for g in self._gaps.values())
