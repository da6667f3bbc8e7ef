"""The fuzz oracle's model of JointStates split over several messages (README, "Joints split over
several JointState messages"), written from the rule with sets and plain integers: which
instants a message closes and which outcomes each may have.  Values are not modelled (the
handler tests check them against exact polynomials)."""

from __future__ import annotations

from hyperkin_ros.estimator import min_samples


class _G:
    def __init__(self, cols, index, timeout):
        self.cols, self.index, self.timeout = frozenset(cols), index, timeout
        self.stamp = self.before = None
        self.n, self.dq, self.huge, self.overflow = 0, True, 0, False


class MergeOracle:
    """State of the merge rule for one model: groups (by model column set), instants, seen."""

    def __init__(self, dof, cfg):
        self.dof, self.cfg = dof, cfg
        self.degree = cfg.estimator_degree or cfg.order
        self.timeout = round(max(cfg.estimator_timeout, cfg.joint_states_max_age) * 1e9)
        self.max_age = round(cfg.joint_states_max_age * 1e9)
        self.groups: dict[frozenset, _G] = {}
        self.reset()

    def reset(self):
        for g in self.groups.values():
            g.stamp = g.before = None
            g.n, g.huge, g.overflow = 0, 0, False
        self.last = self.newest = self.open = None
        self.wait: list = []
        self.seen: set = set()

    def adopt(self, n, dq, huge, stamp, timeout):
        """The single-message path's window (every joint; its own timeout) becomes a group."""
        g = self.groups[frozenset(range(self.dof))] = _G(range(self.dof), 0, timeout)
        g.n, g.dq, g.huge, g.stamp = n, dq, huge, stamp
        self.newest, self.last, self.seen = stamp, stamp, set(range(self.dof))

    def backwards(self, cols, t) -> bool:
        g = self.groups.get(frozenset(cols))
        return g is not None and g.stamp is not None and t <= g.stamp

    def add(self, cols, t, use_dq, huge) -> list:
        """The instants a valid message of model columns ``cols`` at ``t`` ns closes:
        [(stamp, allowed outcomes)], outcomes among accept and the reasons."""
        key = frozenset(cols)
        g = self.groups.get(key)
        if g is None:
            g = self.groups[key] = _G(cols, len(self.groups), self.timeout)
        done = []
        if self.open is not None and t > self.open:
            done.append(self._close(self.open))
        prev = g.stamp
        if g.n and t - g.stamp > g.timeout:  # the estimator's gap reset
            g.n = 0
        if g.n and use_dq != g.dq:  # velocity presence changed
            g.n = 0
        if g.n == 0:
            g.dq, g.huge = use_dq, 0
        g.n = min(g.n + 1, self.cfg.estimator_window)
        g.huge = self.cfg.estimator_window if huge else max(g.huge - 1, 0)
        g.overflow = None if g.huge else False  # None: may have overflowed (then n is 0)
        g.before, g.stamp = prev, t
        self.seen |= key
        self.newest = t if self.newest is None else max(self.newest, t)
        if (self.last is not None and t <= self.last) or (self.open is not None and t < self.open):
            return done
        if len(key) == self.dof:
            done.append(self._close(t))
            return done
        if self.open is None:
            self.open = t
            self.wait = [h for h in self.groups.values() if h is not g and self._due(h, t, prev)]
        if len(self.seen) == self.dof and all(h.stamp == t for h in self.wait):
            done.append(self._close(t))
        return done

    @staticmethod
    def _due(h, t, prev) -> bool:
        if h.stamp is None or h.stamp >= t:
            return False
        if h.before is None:
            return prev == h.stamp
        period = h.stamp - h.before
        if prev is not None:
            period = min(period, t - prev)
        return 2 * abs(h.stamp + (h.stamp - h.before) - t) < period

    def _close(self, t):
        self.open, self.wait, self.last = None, [], t
        source = {}  # column -> the freshest group carrying it (ties: the newer group)
        for g in sorted(
            (g for g in self.groups.values() if g.stamp is not None),
            key=lambda g: (g.stamp, g.index),
        ):
            for c in g.cols:
                source[c] = g
        if len(source) < self.dof:
            return t, {"missing_joint"}
        used = set(source.values())
        if any(t - g.stamp > self.max_age for g in used):
            return t, {"stale_joint"}
        allowed = set()
        ready = all(g.n >= min_samples(self.degree, g.dq) for g in used)
        if any(g.overflow is None for g in used):  # a fit that may have overflowed
            allowed.add("non_finite_output")
        if any(g.overflow for g in used):
            return t, {"non_finite_output"}
        if not ready:
            return t, allowed | {"estimator_warmup"}
        return t, allowed | (
            {"accept", "non_finite_output"} if any(g.huge for g in used) else {"accept"}
        )

    def sync(self, handler):
        """After a message: a group whose window held a huge value may have overflowed (its
        estimator restarted): take its count and flag from the handler's merger."""
        m = handler._merge
        if m is None:
            return
        for key, g in self.groups.items():
            if g.overflow is None:
                real = m.groups.get(tuple(sorted(key)))
                g.n, g.overflow = real.estimator.count, real.overflow
                if g.n == 0:
                    g.huge = 0
