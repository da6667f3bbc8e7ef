"""JointState streams whose joints arrive split over several messages, merged into model samples
(plain numpy, no ROS).

A robot's joints may come in several JointState messages (arm and wrist or gripper drivers
apart, several joint_state_broadcasters), as robot_state_publisher merges them.  A *group* is
the set of model joints one message names; each group has its own derivative estimator and keeps
its latest jet (q and its derivatives at its latest stamp).  For a message of group G at stamp t
(after G's previous stamp):

1. An instant still open before t is closed first (a later stamp shows that no more messages
   will come for it); then G's estimator takes the sample.
2. A message at or before the last closed instant, or before the open one, only updates G.
3. A group naming every model joint closes its instant at once.  Otherwise t opens an instant
   (or joins the open one at t) and it closes as soon as every group *due* at t when it opened
   has arrived at t.  Due: the group's next stamp, predicted from its last period, is less than
   half a period (the shorter of its own and the opening group's) from t: it publishes at that
   instant too, so a slower group (a gripper at a tenth of the arm's rate) is waited for only
   at its own instants (a group with one stamp so far: if it was at the opening group's
   previous instant).  Until
   every model joint has been seen once, only a later stamp closes an instant.
4. One sample per closed instant t: every model joint's value is that of the freshest group
   carrying it, Taylor-extrapolated from that group's jet to t; a joint whose group is more than
   ``max_age`` older than t gives ``stale_joint``, one never seen ``missing_joint``, a group still
   filling its estimator window ``estimator_warmup``, an overflowed fit ``non_finite_output``.
"""

from __future__ import annotations

from math import factorial

import numpy as np

from ..estimator import CausalPolyEstimator, StreamEstimator
from .results import Output

__all__ = [
    "JointStateMerger",
    "taylor_shift",
    "MAX_GROUPS",
    "merger_for",
    "handle_merged",
    "causal_estimator",
    "StreamGroupFit",
]

MAX_GROUPS = 32
"""Distinct joint groups kept (bounded memory); beyond it the least recently updated goes."""


def taylor_shift(jet: np.ndarray, dt: float) -> np.ndarray:
    """A jet (rows q, q', …, q^(n), each (k,)) moved ``dt`` s on by its Taylor series:
    row j = Σ_{m≥j} q^(m) dt^(m-j) / (m-j)! (exact for polynomials of degree ≤ n)."""
    n1 = jet.shape[0]
    p = np.arange(n1)
    shift = p[None, :] - p[:, None]  # m - j
    coef = np.zeros((n1, n1))
    up = shift >= 0
    coef[up] = [dt**s / factorial(s) for s in shift[up].tolist()]
    return coef @ jet


class _Group:
    __slots__ = ("cols", "estimator", "stamp", "before", "q", "jet", "overflow", "sigma")

    def __init__(self, cols: np.ndarray, estimator):
        self.cols, self.estimator = cols, estimator
        self.stamp = self.before = None  # ns of the latest sample and of the one before
        self.q = self.jet = None  # latest q (k,) and derivatives (n, k); jet None in warm-up
        self.overflow = False  # the latest fit was not finite (the estimator restarted)
        self.sigma = None  # 1σ (n, k) of jet (self-tuned fit), None: unknown (taken as 0)


class JointStateMerger:
    """The rule of the module docstring for one model: ``add`` one message's model columns,
    stamp (ns), q and optional dq; it returns the instants it closed, each ``(t_ns, sample)``
    with sample ``(q (dof,), derivatives (n, dof))`` or ``(reason, detail)``."""

    def __init__(self, joint_names, order: int, make_estimator, max_age_s: float):
        self.names = tuple(joint_names)
        self.dof, self.order = len(self.names), int(order)
        self.max_age_ns = int(round(float(max_age_s) * 1e9))
        self._make = make_estimator  # k joints -> their fit (causal_estimator's interface)
        self.groups: dict[tuple, _Group] = {}
        self.last = None  # ns of the last closed instant
        self.newest = None  # ns of the newest stamp of any group
        self._open = None  # ns of the instant still open
        self._wait: tuple = ()  # groups that instant waits for
        self._seen = np.zeros(self.dof, dtype=bool)
        self._all_seen = False
        self.resets_before = 0  # estimator resets of groups dropped since
        self.sigma_at: dict[int, np.ndarray] = {}  # closed instant ns -> 1σ (n, dof) of it

    @property
    def resets(self) -> int:
        """Estimator resets (timeouts) over every group."""
        return self.resets_before + sum(g.estimator.resets for g in self.groups.values())

    def reset(self) -> None:
        """Forget every history and instant (a time jump): the first instant after it waits for
        every joint again."""
        for g in self.groups.values():
            g.estimator.reset()
            g.stamp = g.before = g.q = g.jet = None
            g.overflow = False
        self.last = self.newest = self._open = None
        self._wait = ()
        self._seen[:] = False
        self._all_seen = False

    def adopt(self, estimator, stamp: int) -> None:
        """Take over the estimator of the single-message path (every joint), whose latest sample
        is at ``stamp`` ns, as the group of every joint: a stream that turns split keeps its
        window (the group's jet comes with its next message).  The single path answered the
        instant ``stamp`` already: it counts as the last closed one (older messages update their
        group only)."""
        g = self._new_group(tuple(range(self.dof)), np.arange(self.dof), estimator)
        g.stamp = self.newest = self.last = stamp
        self._seen[:], self._all_seen = True, True

    def last_stamp(self, key: tuple):
        """ns of the latest sample of the group ``key`` (its model columns), or None."""
        g = self.groups.get(key)
        return None if g is None else g.stamp

    def add(self, key: tuple, cols: np.ndarray, t: int, q: np.ndarray, dq) -> list:
        """One message of group ``key`` == tuple(``cols``) (model columns) at ``t`` ns, after the
        group's last stamp (the caller checks); ``q``/``dq`` (k,) in the order of ``cols``."""
        g = self.groups.get(key)
        if g is None:
            g = self._new_group(key, cols)
        done = []
        if self._open is not None and t > self._open:
            done.append(self._close(self._open))
        prev = g.stamp
        jet = g.estimator.update(t, q, dq)
        g.overflow = jet is not None and not np.isfinite(jet).all()
        if g.overflow:
            g.estimator.reset()
            jet = None
        g.before, g.stamp, g.q, g.jet = g.stamp, t, q, jet
        g.sigma = getattr(g.estimator, "sigma", None) if jet is not None else None
        if not self._all_seen:
            self._seen[g.cols] = True
            self._all_seen = bool(self._seen.all())
        self.newest = t if self.newest is None or t > self.newest else self.newest
        if (self.last is not None and t <= self.last) or (
            self._open is not None and t < self._open
        ):
            return done  # an instant already closed, or older than the open one: history only
        if len(cols) == self.dof:
            done.append(self._close(t))
            return done
        if self._open is None:  # this message opens instant t: wait for the groups due at t
            self._open = t
            self._wait = tuple(h for h in self.groups.values() if h is not g and _due(h, t, prev))
        if self._all_seen and all(h.stamp == t for h in self._wait):
            done.append(self._close(t))
        return done

    def _new_group(self, key: tuple, cols: np.ndarray, estimator=None) -> _Group:
        if len(self.groups) >= MAX_GROUPS:  # drop the least recently updated group
            old = min(self.groups, key=lambda k: self.groups[k].stamp or -(2**63))
            gone = self.groups.pop(old)
            self.resets_before += gone.estimator.resets
            self._wait = tuple(h for h in self._wait if h is not gone)
            self._seen[:] = False
            for h in self.groups.values():
                if h.stamp is not None:
                    self._seen[h.cols] = True
            self._all_seen = bool(self._seen.all())
        est = self._make(len(cols)) if estimator is None else estimator
        g = self.groups[key] = _Group(np.asarray(cols, dtype=np.intp), est)
        return g

    def _close(self, t: int):
        self._open, self._wait, self.last = None, (), t
        return t, self._sample(t)

    def _sample(self, t: int):
        """The model's (q, derivatives) at instant ``t`` from every group's latest jet, or
        (reason, detail).  Groups are applied oldest first: the freshest carrying a joint wins."""
        q, d = np.empty(self.dof), np.empty((self.order, self.dof))
        state = np.zeros(self.dof, dtype=np.int8)  # 0 never seen, 1 ok, 2 stale, 3 warm-up, 4 NaN
        age_of = np.zeros(self.dof, dtype=np.int64)
        live = sorted((g for g in self.groups.values() if g.stamp is not None), key=_stamp_of)
        for g in live:
            age = t - g.stamp
            age_of[g.cols] = age
            if age > self.max_age_ns:
                state[g.cols] = 2
            elif g.overflow:
                state[g.cols] = 4
            elif g.jet is None:
                state[g.cols] = 3
            else:
                state[g.cols] = 1
                if age == 0:
                    q[g.cols], d[:, g.cols] = g.q, g.jet
                else:
                    moved = taylor_shift(np.vstack([g.q[None], g.jet]), age * 1e-9)
                    q[g.cols], d[:, g.cols] = moved[0], moved[1:]
        if (state == 1).all():
            sig = np.zeros((self.order, self.dof))
            for g in live:  # (the σ of each group's latest fit, not moved to t)
                if g.sigma is not None:
                    sig[:, g.cols] = g.sigma
            if len(self.sigma_at) > 64:  # (handle_merged takes them; a bare add() does not)
                self.sigma_at.clear()
            self.sigma_at[t] = sig
            return q, d
        return self._why(state, age_of, live)

    def _why(self, state, age_of, live):
        names = self.names
        bad = np.flatnonzero(state == 0).tolist()
        if bad:
            return (
                "missing_joint",
                f"model joints {[names[i] for i in bad[:5]]} in no JointState message yet",
            )
        bad = np.flatnonzero(state == 2).tolist()
        if bad:
            return (
                "stale_joint",
                f"model joints {[names[i] for i in bad[:5]]} last updated "
                f"{age_of[bad].min() * 1e-9:.3f} s before the sample "
                f"(joint_states.max_age {self.max_age_ns * 1e-9:g} s)",
            )
        if (state == 4).any():
            return "non_finite_output", "estimated derivatives overflowed"
        bad = np.flatnonzero(state == 3)
        counts = {g.estimator.count for g in live if (state[g.cols] == 3).any()} or {0}
        return (
            "estimator_warmup",
            f"{min(counts)} of the samples needed in the estimator window of joints "
            f"{[names[i] for i in bad[:5].tolist()]}",
        )


def _stamp_of(g: _Group) -> int:
    return g.stamp


def _due(h: _Group, t: int, prev) -> bool:
    """Group ``h`` is due at an instant ``t`` opened by a group whose previous stamp is ``prev``
    (ns, None: its first): ``h`` has not sent ``t`` yet and its next stamp, predicted from its
    last period, is less than half of the shorter period from ``t``; with one stamp so far, it
    was at the opening group's previous instant."""
    if h.stamp is None or h.stamp >= t:
        return False
    if h.before is None:
        return prev is not None and h.stamp == prev
    period = h.stamp - h.before
    if prev is not None and t - prev < period:
        period = t - prev
    return 2 * abs(h.stamp + (h.stamp - h.before) - t) < period


def merger_for(joint_names, cfg) -> JointStateMerger:
    """A merger for a model's joints with the estimator settings of HandlerConfig ``cfg``; a
    group's window restarts after a gap longer than both estimator.timeout and max_age (a joint
    that old is still merged)."""

    timeout = max(cfg.estimator_timeout, cfg.joint_states_max_age)
    return JointStateMerger(
        joint_names,
        cfg.order,
        lambda k: causal_estimator(cfg, k, timeout),
        cfg.joint_states_max_age,
    )


class StreamGroupFit:
    """A group's fit at its newest sample through a
    :class:`~hyperkin_ros.estimator.StreamEstimator` at delay 0 (the self-tuned fit, as the
    single-message path): ``update(t_ns, q, dq)`` ->
    derivatives (n, k) at ``t_ns`` or None (warm-up), ``sigma`` (n, k) their 1σ; ``count``,
    ``resets``, ``reset()`` of the stream."""

    __slots__ = ("stream", "sigma")

    def __init__(self, stream: StreamEstimator):
        if stream.delay_ns:
            raise ValueError("a split JointState group fits at its newest sample: delay 0")
        self.stream, self.sigma = stream, None

    count = property(lambda self: self.stream.count)
    resets = property(lambda self: self.stream.resets)

    def reset(self) -> None:
        self.stream.reset()
        self.sigma = None

    def update(self, stamp_ns: int, q, dq=None):
        a = self.stream.push(stamp_ns, q, dq)  # (delay 0: this sample, or none)
        if not len(a):
            self.sigma = None
            return None
        self.sigma = a.sigma[-1].copy()
        return a.derivs[-1].copy()


def causal_estimator(cfg, k: int, timeout: float):
    """The fit at the newest sample for HandlerConfig ``cfg`` and ``k`` joints (a merger
    group's), a gap longer than ``timeout`` s restarting it: window 0 the self-tuned
    :class:`StreamGroupFit` (delay 0: a group answers its newest sample), else
    :class:`~hyperkin_ros.estimator.CausalPolyEstimator` over ``estimator.window`` samples."""
    if cfg.estimator_window == 0:
        return StreamGroupFit(
            StreamEstimator(
                k,
                cfg.order,
                timeout=timeout,
                use_velocity=cfg.estimator_use_velocity,
                time_base=cfg.estimator_time_base,
            )
        )
    return CausalPolyEstimator(
        k,
        cfg.order,
        window=cfg.estimator_window,
        degree=cfg.estimator_degree or None,
        timeout=timeout,
        use_velocity=cfg.estimator_use_velocity,
        time_base=cfg.estimator_time_base,
    )


def handle_merged(handler, m: JointStateMerger, cols, stamp, pos, vel) -> list:
    """One validated JointState of ``handler`` (an InputHandler) through merger ``m``: ``cols``
    the match's split tuple (message positions, key, model columns, unknown names) or the message
    positions of every model joint; ``stamp`` (sec, nanosec); ``pos``/``vel`` the message arrays.
    The results (Output / Rejection, counted by the handler) of the instants it closed."""
    if type(cols) is tuple:
        pick, key, model_cols = cols[:3]
    else:  # every joint, in a stream that also has split messages
        pick, key, model_cols = cols, tuple(range(m.dof)), np.arange(m.dof)
    q = pos[pick]
    dq = vel[pick] if vel.size else None
    if not (np.isfinite(q).all() and (dq is None or np.isfinite(dq).all())):
        return [handler.reject("non_finite", "position or velocity contains NaN/inf")]
    t = stamp[0] * 1_000_000_000 + stamp[1]
    if m.newest is not None and (m.newest - t) * 1e-9 > handler.config.time_jump_reset:
        s, ns = divmod(m.newest, 1_000_000_000)
        handler.time_jump(  # (resets m)
            f"joint_states stamp {stamp[0]}.{stamp[1]:09d} is {(m.newest - t) * 1e-9:.3f} s "
            f"before the newest accepted {s}.{ns:09d}"
        )
    last = m.last_stamp(key)
    if last is not None and t <= last:
        s, ns = divmod(last, 1_000_000_000)
        word = "does not increase" if t == last else "goes backwards"
        return [
            handler.reject(
                "stamp_backwards",
                f"joint_states stamp {stamp[0]}.{stamp[1]:09d} {word} (last of its joints "
                f"{s}.{ns:09d})",
            )
        ]
    out = []
    for t_c, sample in m.add(key, model_cols, t, q, dq):
        if isinstance(sample[0], str):
            out.append(handler.reject(*sample))
            continue
        qs, ds = sample
        if not (np.isfinite(qs).all() and np.isfinite(ds).all()):
            out.append(handler.reject("non_finite_output", "merged joint values overflowed"))
            continue
        sig = m.sigma_at.pop(t_c, None)
        r = handler.compute(
            qs[None],
            ds[None],
            [divmod(t_c, 1_000_000_000)],
            estimated=True,
            sigma=None if sig is None else sig[None],
        )[0]
        if isinstance(r, Output):
            handler.accepted_by_input["joint_states"] += 1
        out.append(r)
    handler._last_stamp["joint_states"] = divmod(m.newest, 1_000_000_000)
    return out
