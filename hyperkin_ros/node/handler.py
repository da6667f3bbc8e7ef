"""The node's input handling without ROS: validate a JointJet / JointState, match its joints
to the model, estimate missing derivatives, and compute the outputs through the one pipeline.

:class:`InputHandler` takes any object with the message's attributes (rclpy messages, the
raw decoder's :class:`~hyperkin_ros.node.jet_input.DecodedJointJet`, duck-typed test
objects) and returns an :class:`Output` (all finite) or a :class:`Rejection` with a reason of
:data:`REASONS`; JointStates that name a part of the joints are merged (:mod:`.joint_merge`).
Unit tests and fuzzers call it directly.
"""

from __future__ import annotations

import time
from collections import Counter, deque

import numpy as np

from .. import estimator as _est
from ..bounds import Limits, link_jerk_limits, prepare_geometry
from ..kinematics import KinematicModel
from ..pipeline import Workspace, link_outputs
from .joint_merge import (
    JointStateMerger,
    StreamGroupFit,
    causal_estimator,
    handle_merged,
    merger_for,
)
from .loss import LossAccount
from .results import (
    _MATCH_CACHE_CHARS,
    MAX_JOINT_NAMES,
    MAX_UNKNOWN_NAMES,
    REASONS,
    HandlerConfig,
    Output,
    Rejection,
    _output,
    validate_config,
)

__all__ = ["HandlerConfig", "InputHandler", "Output", "Rejection", "REASONS", "MAX_JOINT_NAMES"]


def _as_float_array(value) -> np.ndarray:
    """A ``float64[]`` field as a 1-D float64 array (a view where possible; NaN for junk)."""
    if type(value) is np.ndarray and value.dtype == np.float64 and value.ndim == 1:
        return value  # DecodedJointJet: already a float64 view of the received bytes
    try:
        if hasattr(value, "typecode") and value.typecode == "d":
            return np.frombuffer(value, dtype=np.float64) if len(value) else np.zeros(0)
        return np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return np.full(1, np.nan)


ESTIMATOR_KEYS = (
    "order",
    "estimator_window",
    "estimator_degree",
    "estimator_timeout",
    "estimator_use_velocity",
    "estimator_delay",
    "estimator_time_base",
)
"""HandlerConfig fields whose change restarts the JointState estimators (held samples flushed)."""


_EMPTY = _est.Answers(np.zeros(0, dtype=np.int64), None, None, None)


class _CausalStream:
    """The push/flush interface over a fixed-window
    :class:`~hyperkin_ros.estimator.CausalPolyEstimator` (each sample answered at once, or
    never in the warm-up); ``causal``: the inner estimator (the split-JointState merger
    continues its window)."""

    def __init__(self, causal):
        self.causal = causal

    count = property(lambda self: self.causal.count)
    resets = property(lambda self: self.causal.resets)
    held = 0  # (every sample answered at once or never)

    def reset(self) -> None:
        self.causal.reset()

    def push(self, stamp_ns: int, q, dq):
        c = self.causal
        d = c.update(stamp_ns, q, dq)
        if d is None:
            return _EMPTY
        sig = c.sigma if c.sigma is not None else np.zeros_like(d)
        return _est.Answers(np.array([stamp_ns], dtype=np.int64), q[None], d[None], sig[None])

    def flush(self):
        return _EMPTY


def stream_estimator(cfg: HandlerConfig, dof: int):
    """The JointState estimator of the single-message path for ``cfg``: push(stamp_ns, q, dq)
    -> the held samples now answered (stamps, q, derivs (k, n, dof), σ (k, n, dof)), flush(),
    reset(), count, resets, held.  Window 0: the self-tuned
    :class:`~hyperkin_ros.estimator.StreamEstimator` at ``estimator.delay`` (0: at the newest
    sample); a fixed window: the causal fit at the newest sample (delay not used)."""
    if cfg.estimator_window != 0:
        return _CausalStream(causal_estimator(cfg, dof, cfg.estimator_timeout))
    return _est.StreamEstimator(
        dof,
        cfg.order,
        timeout=cfg.estimator_timeout,
        use_velocity=cfg.estimator_use_velocity,
        delay=float(cfg.estimator_delay),
        time_base=cfg.estimator_time_base,
    )


def _group_fit(est):
    """The single-message path's estimator as a fit a merger group can continue (its window
    kept when the stream turns split), or None (a delay: its held samples are flushed)."""
    if isinstance(est, _CausalStream):
        return est.causal
    if isinstance(est, _est.StreamEstimator) and est.delay_ns == 0:
        return StreamGroupFit(est)
    return None


class _ModelState:
    """A loaded model with everything derived from it for one configuration (swapped as one
    object: atomic): geometry, the pipeline workspace, joint matching caches."""

    def __init__(self, model: KinematicModel, source: str, config: HandlerConfig):
        self.model, self.source = model, source
        self.geometry = prepare_geometry(
            model,
            capsule_radius=config.capsule_radius,
            point_radius=config.point_radius,
            missing_mesh="warn",
        )
        self.joint_index = {n: i for i, n in enumerate(model.joint_names)}
        self.all_columns = np.arange(model.dof)  # (a model-ordered sample's message positions)
        self.match_cache: dict[tuple, object] = {}
        self.last_match = None  # (names tuple, result) of the last cached match
        self.configure(config)

    def configure(self, config: HandlerConfig) -> None:
        """The workspace for ``config`` (validated before): link selection, order, jerk limits
        with the node's semantics (0 or inf: no limit; a per-link 0 inherits the global one)."""
        per_link = link_jerk_limits(self.model, config.jerk_limit, config.jerk_limits)
        limits = Limits(link_jerk=dict(zip(self.model.link_names, per_link)))
        self.workspace = Workspace(
            self.model,
            config.order,
            links=config.links or None,
            jerk_limits=limits,
            geometry=self.geometry,
            limit_confidence=float(config.limit_confidence),
        )
        lim = self.workspace.limit
        self.limit_published = (
            np.where(np.isfinite(lim), lim, 0.0) if self.workspace.check else np.zeros(len(lim))
        )


class InputHandler:
    """Validate + compute, without ROS.  ``handle_joint_jet(msg)`` / ``handle_joint_jets(msgs)`` /
    ``handle_joint_state(msg)`` return :class:`Output` or :class:`Rejection` (JointStates split
    over several messages: ``handle_joint_state_merged(msg)``, a list; an already decoded,
    model-ordered JointState sample: ``estimate_joint_state``, its answers computed by the
    caller, then ``joint_states_computed``; the node's fused step: ``steady_state_due``, its
    compiled call, ``steady_state_pushed``); counters in
    ``accepted``, ``rejected`` (Counter by reason), ``unknown_joints`` (Counter by name), losses
    in ``lost_seq``, ``seq_restarts``, ``suspected_lost``, ``stream_gaps``."""

    def __init__(
        self,
        model: KinematicModel | None = None,
        config: HandlerConfig | None = None,
        source: str = "model",
    ):
        self.config = config or HandlerConfig()
        self.validate_config(self.config, None)
        self._state: _ModelState | None = None
        self.accepted = 0
        self.accepted_by_input = Counter()
        self.rejected: Counter = Counter()
        self.unknown_joints: Counter = Counter()
        self.loss = LossAccount(self.config.estimator_timeout)
        self._last_stamp = {"joint_jet": None, "joint_states": None}
        self._estimator = None  # the JointState stream estimator (push / flush)
        self._held: deque = deque()  # stamps (ns) pushed into it and not answered yet
        self._flushed: list = []  # results of held samples answered outside a message
        self.flushed = 0  # held samples answered by the one-sided fit (pause, change, jump)
        self.last_state_arrival = -float("inf")  # time.monotonic() of the last JointState taken
        self._merge: JointStateMerger | None = None  # once a JointState names only some joints
        self.time_jumps = 0
        self.last_time_jump: str | None = None  # what the last jump was, for the node's log
        if model is not None:
            self.set_model(model, source)

    # ------------------------------------------------------------------ configuration
    @property
    def model(self) -> KinematicModel | None:
        return None if self._state is None else self._state.model

    @property
    def model_source(self) -> str:
        return "none" if self._state is None else self._state.source

    @property
    def workspace(self) -> Workspace | None:
        return None if self._state is None else self._state.workspace

    @property
    def estimator_resets(self) -> int:
        n = 0 if self._estimator is None else self._estimator.resets
        return n if self._merge is None else n + self._merge.resets

    lost_seq = property(lambda self: self.loss.lost_seq)
    seq_restarts = property(lambda self: self.loss.seq_restarts)
    suspected_lost = property(lambda self: self.loss.suspected_lost)
    stream_gaps = property(lambda self: self.loss.stream_gaps)

    validate_config = staticmethod(validate_config)

    def set_config(self, config: HandlerConfig) -> None:
        """Apply new settings (``ValueError`` if invalid; then nothing changes)."""
        self.validate_config(config, self.model)
        old, st = self.config, self._state
        if st is not None and (old.capsule_radius, old.point_radius) != (
            config.capsule_radius,
            config.point_radius,
        ):
            st = _ModelState(st.model, st.source, config)  # (may raise: nothing changed yet)
        restart = any(getattr(old, k) != getattr(config, k) for k in ESTIMATOR_KEYS)
        if restart or st is not self._state:
            self._flush_single()  # held samples answered with the settings they came with
        if st is not None and st is self._state:
            st.configure(config)  # (after the flush: configure changes the workspace in place)
        self.config, self._state = config, st
        if restart:
            self._estimator = self._merge = None
        elif old.joint_states_max_age != config.joint_states_max_age:
            self._merge = None

    def set_model(
        self, model: KinematicModel, source: str = "model", config: HandlerConfig | None = None
    ) -> None:
        """Swap the robot model (and optionally the config) atomically; ``ValueError`` if the
        config does not fit the model — then nothing changes."""
        config = self.config if config is None else config
        self.validate_config(config, model)
        state = _ModelState(model, source, config)  # may raise: old model kept
        self._flush_single()  # samples of the old model: answered with it
        self.config, self._state = config, state
        self._estimator = self._merge = None

    # ------------------------------------------------------------------ shared checks
    def reject(self, reason: str, detail: str) -> Rejection:
        """Count a rejection of ``reason`` (a key of REASONS) and return it."""
        self.rejected[reason] += 1
        return Rejection(reason, detail)

    @staticmethod
    def _stamp(msg):
        try:
            st = msg.header.stamp
            sec, nsec = int(st.sec), int(st.nanosec)
        except (AttributeError, TypeError, ValueError):
            return None
        if not 0 <= nsec < 1_000_000_000:
            return None
        return sec, nsec

    def _match(self, names):
        """Column of every model joint in the message and the unknown names, or (reason, detail);
        cached per name tuple."""
        st = self._state
        last = st.last_match  # a decoded stream repeats one names tuple object: no hashing then
        if last is not None and last[0] is names:
            return last[1]
        key = tuple(names)
        hit = st.match_cache.get(key)
        if hit is None:
            hit = self._match_uncached(key)
            if sum(map(len, key)) <= _MATCH_CACHE_CHARS:  # hostile name lists are not kept
                if len(st.match_cache) > 256:
                    st.match_cache.clear()
                st.match_cache[key] = hit
        if key is names:
            st.last_match = (names, hit)
        return hit

    def _match_uncached(self, key):
        model = self._state.model
        if len(set(key)) != len(key):
            seen, dup = set(), []
            for n in key:
                if n in seen and n not in dup:
                    dup.append(n)
                seen.add(n)
            return "duplicate_joint", f"duplicated joint names {dup[:5]}"
        pos = {n: i for i, n in enumerate(key)}
        missing = [n for n in model.joint_names if n not in pos]
        unknown = tuple(n for n in key if n not in self._state.joint_index)
        if missing:
            # a JointState may carry a part of the joints (merged): (message positions, model
            # columns as key and array, unknown names); None when it names no model joint
            present = [c for c, n in enumerate(model.joint_names) if n in pos]
            split = None
            if present:
                pick = np.array([pos[model.joint_names[c]] for c in present], dtype=np.intp)
                split = (pick, tuple(present), np.array(present, dtype=np.intp), unknown)
            return (
                "missing_joint",
                f"model joints {missing[:5]} missing from the message (it names {list(key)[:8]})",
                split,
            )
        cols = np.array([pos[n] for n in model.joint_names], dtype=np.intp)
        return cols, unknown

    def _common(self, msg, stream: str):
        """Names and stamp: (cols, stamp, n_names) or a Rejection; loss is tracked here."""
        if self._state is None:
            return self.reject("no_model", REASONS["no_model"])
        names = msg.name
        if type(names) is not tuple:  # (a tuple is kept as is: the match cache key)
            try:
                names = tuple(names)
            except TypeError:
                return self.reject("empty", "name is not a list")
        if not names:
            return self.reject("empty", "message has no joint names")
        if len(names) > MAX_JOINT_NAMES:
            return self.reject("too_many_joints", f"{len(names)} names (max {MAX_JOINT_NAMES})")
        stamp = self._stamp(msg)
        if stamp is None:
            return self.reject("bad_stamp", "header.stamp is not a valid time")
        seq = 0
        if stream == "joint_jet":
            try:
                seq = int(getattr(msg, "seq", 0) or 0)
            except (TypeError, ValueError):
                seq = 0
        self.loss.track(stream, seq, stamp[0] * 1_000_000_000 + stamp[1])
        m = self._match(names)
        if isinstance(m[0], str):
            if stream == "joint_states" and len(m) > 2 and m[2] is not None:
                if m[2][3]:
                    self._count_unknown(m[2][3])
                return m[2], stamp, len(names)  # a part of the joints: merged
            return self.reject(m[0], m[1])
        cols, unknown = m
        if unknown:
            self._count_unknown(unknown)
        return cols, stamp, len(names)

    def _count_unknown(self, unknown) -> None:
        counts = self.unknown_joints
        for n in unknown:  # at most MAX_UNKNOWN_NAMES names (each cut to 64 chars) are kept
            n = n if len(n) <= 64 else n[:61] + "..."
            counts[n if n in counts or len(counts) < MAX_UNKNOWN_NAMES else "<other>"] += 1

    def time_jump(self, what: str) -> None:
        """Time went back (a bag loop, a simulation reset, /clock): forget the stream state — last
        stamps, the estimator window, the stamp-gap trackers — and count the jump."""
        self._last_stamp = {"joint_jet": None, "joint_states": None}
        self._flush_single()
        if self._estimator is not None:
            self._estimator.reset()
        if self._merge is not None:
            self._merge.reset()
        self.loss.restart()
        self.time_jumps += 1
        self.last_time_jump = what

    def _check_stamp(self, stream: str, stamp, strict: bool, last=...):
        last = self._last_stamp[stream] if last is ... else last
        back = None if last is None else (last[0] - stamp[0]) + (last[1] - stamp[1]) * 1e-9
        if back is not None and back > self.config.time_jump_reset:
            self.time_jump(
                f"{stream} stamp {stamp[0]}.{stamp[1]:09d} is {back:.3f} s before the last "
                f"accepted {last[0]}.{last[1]:09d}"
            )
            return None
        if last is not None and (stamp < last or (strict and stamp == last)):
            word = "does not increase" if stamp == last else "goes backwards"
            return self.reject(
                "stamp_backwards",
                f"{stream} stamp {stamp[0]}.{stamp[1]:09d} {word} "
                f"(last accepted {last[0]}.{last[1]:09d})",
            )
        return None

    # ------------------------------------------------------------------ JointJet
    def handle_joint_jet(self, msg) -> Output | Rejection:
        """One ``hyperkin_msgs/JointJet`` (exact derivatives)."""
        return self.handle_joint_jets((msg,))[0]

    def handle_joint_jets(self, msgs) -> list:
        """JointJets in arrival order (a backlog): one result per message, each as if handled one
        by one, the valid ones computed as one batch of the pipeline."""
        results: list = [None] * len(msgs)
        keep, qs, ds, stamps = [], [], [], []
        last = self._last_stamp["joint_jet"]
        for i, msg in enumerate(msgs):
            p = self._prepare_jet(msg, last)
            if isinstance(p, Rejection):
                results[i] = p
                continue
            keep.append(i)
            qs.append(p[0])
            ds.append(p[1])
            stamps.append(p[2])
            last = p[2]  # provisional: a later sample is checked against this one
        if keep:
            outs = self.compute(np.stack(qs), np.stack(ds), stamps, estimated=False)
            for i, out in zip(keep, outs):
                results[i] = out
                if isinstance(out, Output):
                    self._last_stamp["joint_jet"] = (out.stamp_sec, out.stamp_nanosec)
                    self.accepted_by_input["joint_jet"] += 1
        return results

    def _prepare_jet(self, msg, last=...):
        """Validate one JointJet: (q, jet) in model order + stamp, or a Rejection."""
        c = self._common(msg, "joint_jet")
        if isinstance(c, Rejection):
            return c
        cols, stamp, k = c
        n = self.config.order
        try:
            rows = [
                _as_float_array(getattr(msg, f))
                for f in ("position", "velocity", "acceleration", "jerk")
            ]
            higher = _as_float_array(msg.higher)
        except AttributeError as exc:
            return self.reject("length_mismatch", f"not a JointJet: {exc}")
        if rows[0].size != k:
            return self.reject(
                "length_mismatch", f"position has {rows[0].size} entries for {k} names"
            )
        given = 0
        for name, r in zip(("velocity", "acceleration", "jerk"), rows[1:]):
            if r.size == 0:
                break
            if r.size != k:
                return self.reject("length_mismatch", f"{name} has {r.size} entries for {k} names")
            given += 1
        if any(r.size for r in rows[1 + given :]) or (higher.size and given < 3):
            return self.reject(
                "length_mismatch",
                "derivative arrays must be filled in order "
                "(velocity, acceleration, jerk, higher) without gaps",
            )
        if higher.size % k:
            return self.reject(
                "length_mismatch", f"higher has {higher.size} entries, not a multiple of {k} names"
            )
        given += higher.size // k
        if given < n:
            return self.reject(
                "missing_derivatives",
                f"JointJet has derivatives up to order {given}, order is {n}",
            )
        full = np.empty(
            (n + 1, k)
        )  # rows q, q', ..., q^(n) in message order: one test, one gather
        for j in range(min(n, 3) + 1):
            full[j] = rows[j]
        if n > 3:
            full[4:] = higher[: (n - 3) * k].reshape(n - 3, k)
        if not np.isfinite(full).all():
            return self.reject("non_finite", "position or derivatives contain NaN/inf")
        bad = self._check_stamp("joint_jet", stamp, strict=False, last=last)
        if bad is not None:
            return bad
        sel = full[:, cols]
        return sel[0], sel[1:], stamp

    # ------------------------------------------------------------------ JointState
    def handle_joint_state(self, msg) -> Output | Rejection | None:
        """One ``sensor_msgs/JointState``: derivatives estimated (``estimated`` set).  Joints split
        over several messages (:mod:`.joint_merge`): the last result this message completed, None
        if none (a message may complete none or several: see :meth:`handle_joint_state_merged`)."""
        r = self._joint_state(msg)
        if type(r) is list:
            return r[-1] if r else None
        return r

    def handle_joint_state_merged(self, msg) -> list:
        """One ``sensor_msgs/JointState``: every result it completes, in stamp order — one for a
        message naming every model joint; for joints split over several messages (merged, see
        :mod:`.joint_merge`) none while its instant waits for other groups, or several."""
        r = self._joint_state(msg)
        return r if type(r) is list else [r]

    def _joint_state(self, msg):
        """A result, or a list of them for the merged path."""
        c = self._common(msg, "joint_states")
        if isinstance(c, Rejection):
            return c
        cols, stamp, k = c
        try:
            pos, vel = _as_float_array(msg.position), _as_float_array(msg.velocity)
        except AttributeError as exc:
            return self.reject("length_mismatch", f"not a JointState: {exc}")
        if pos.size != k:
            return self.reject("length_mismatch", f"position has {pos.size} entries for {k} names")
        if vel.size not in (0, k):
            return self.reject("length_mismatch", f"velocity has {vel.size} entries for {k} names")
        if type(cols) is tuple or self._merge is not None:
            return self._merged(cols, stamp, pos, vel)
        q = pos[cols]
        dq = vel[cols] if vel.size else None
        return self._computed(*self._estimate(stamp[0] * 1_000_000_000 + stamp[1], stamp, q, dq))

    def estimate_joint_state(self, stamp_ns: int, q, dq=None, unknown=()):
        """One JointState sample already decoded and in model order (``q`` float64 (dof,) rad|m,
        ``dq`` (dof,) rad/s|m/s or None; ``stamp_ns`` its header stamp, int ns; ``unknown``: the
        message's names not in the model, counted) through the handler's estimator, with the
        bookkeeping of :meth:`handle_joint_state_merged` (loss tracking, finiteness, stamp order
        and time jumps, the held samples, gaps and their flushes, the arrival time for the pause
        timer) but without computing the outputs of the samples it answers:

        returns ``(results, answers)``: ``results`` a list, in order, of what the caller
        publishes (or warns about) first — Rejections (warm-up, bad stamp, non-finite) and the
        Outputs of held samples that a gap or time jump answered; ``answers`` None, or the
        samples this push answered (:class:`~hyperkin_ros.estimator.Answers`: stamps (k,) ns,
        q (k, dof), derivs (k, n, dof) q̇ … q⁽ⁿ⁾, σ (k, n, dof); all finite, stamp order, each
        sample once, views valid until the next call) for the caller to compute through the
        pipeline; it then reports which gave finite outputs with :meth:`joint_states_computed`.
        A stream whose messages name a part of the joints (merged) answers through the merger:
        its Outputs in ``results``, ``answers`` None."""
        st = self._state
        if st is None:
            return [self.reject("no_model", REASONS["no_model"])], None
        t = int(stamp_ns)
        self.loss.track("joint_states", 0, t)
        if unknown:
            self._count_unknown(unknown)
        dof = st.model.dof
        if q.shape != (dof,) or (dq is not None and dq.shape != (dof,)):
            return [
                self.reject("length_mismatch", f"a sample of {q.shape} for {dof} joints")
            ], None
        stamp = divmod(t, 1_000_000_000)
        if self._merge is not None:
            vel = np.zeros(0) if dq is None else dq
            return self._merged(st.all_columns, stamp, q, vel), None
        return self._estimate(t, stamp, q, dq)

    def joint_states_computed(self, finite) -> None:
        """The bookkeeping of the answers of :meth:`estimate_joint_state` that the caller
        computed (``finite``: per answered sample, whether its outputs were finite), exactly as
        the general path's :meth:`compute`: accepted counters, or a non_finite_output
        rejection."""
        for ok in finite:
            if ok:
                self.accepted += 1
                self.accepted_by_input["joint_states"] += 1
            else:
                self.reject(
                    "non_finite_output", "fields or bounds are not finite (inputs too large)"
                )

    def _estimate(self, t: int, stamp, q, dq):
        """A model-ordered sample at ``t`` ns == ``stamp`` (sec, nanosec) through the
        single-message estimator: (results, answers) as :meth:`estimate_joint_state`."""
        if not (np.isfinite(q).all() and (dq is None or np.isfinite(dq).all())):
            return [self.reject("non_finite", "position or velocity contains NaN/inf")], None
        bad = self._check_stamp("joint_states", stamp, strict=True)  # (a jump flushes)
        if bad is not None:
            return self._with_flushed([bad]), None
        est = self._estimator_for_model()
        held = self._held
        if held and t - held[-1] > self._timeout_ns:  # a gap: the held ones, one-sided fit
            self._flush_single()
        self._last_stamp["joint_states"] = stamp  # in the window now, even during warm-up
        self.last_state_arrival = time.monotonic()
        held.append(t)
        return self._taken(est, est.push(t, q, dq))

    def _taken(self, est, answered):
        """(results, answers) of a push that answered ``answered``, as :meth:`_estimate`."""
        out, a = self._accept(answered)
        held = self._held
        while len(held) > est.held:  # dropped, not held (warm-up: too few samples for a fit)
            held.popleft()
            out.append(self._warmup())
        return self._with_flushed(out), a

    def steady_state_due(self):
        """What the node's fused JointState step (``node.steady_states``) needs to take the next
        sample of a model-ordered stream in one compiled call — ``(last, timeout, expect,
        nheld, buffers)``: the last accepted stamp and estimator.timeout (ns), the stamp the
        estimator answers next in its steady state (the oldest held; ``nheld`` held, 0: the
        sample itself) and ``StreamEstimator.kernel_buffers()`` — or None: no stamp accepted
        since the start or a time jump, a split stream (merged), results of a flush not
        returned yet, or an estimator push that is not its compiled kernel alone (a retune
        under way or due, a fixed window, compiled code off)."""
        last, est = self._last_stamp["joint_states"], self._estimator
        if last is None or self._merge is not None or self._flushed:
            return None
        if type(est) is not _est.StreamEstimator:
            return None
        buffers = est.kernel_buffers()
        if buffers is None:
            return None
        held = self._held
        return (
            last[0] * 1_000_000_000 + last[1],
            self._timeout_ns,
            held[0] if held else 0,
            len(held),
            buffers,
        )

    def steady_state_pushed(self, stamp, t: int, unknown, answered: int, finite):
        """The bookkeeping of a JointState sample that the node's fused step took on the state
        of :meth:`steady_state_due` (``stamp`` (sec, nanosec) == ``t`` ns after the last one
        within estimator.timeout, position and velocity finite, pushed into the estimator,
        which answered ``answered`` samples; ``unknown``: the message's names not in the
        model), as :meth:`estimate_joint_state` does it.  ``finite``: the step computed the one
        sample answered (the one expected, derivatives and σ finite), its outputs finite or
        not — then it is counted (:meth:`joint_states_computed`) and its stamp (ns) returned;
        None: the step computed nothing, and this returns (results, answers) as
        :meth:`estimate_joint_state`."""
        self.loss.track("joint_states", 0, t)
        if unknown:
            self._count_unknown(unknown)
        self._last_stamp["joint_states"] = stamp
        self.last_state_arrival = time.monotonic()
        est = self._estimator
        est.pushed_by_caller()
        held = self._held
        held.append(t)
        if finite is None:
            return self._taken(est, est.answers(answered))
        self.joint_states_computed((finite,))
        return held.popleft()

    def _with_flushed(self, out: list) -> list:
        if self._flushed:
            out, self._flushed = self._flushed + out, []
        return out

    def _accept(self, answered):
        """The held samples the estimator answered (stamps (k,), q (k, dof), derivs (k, n, dof),
        σ (k, n, dof), stamp order): (rejections, the finite ones as Answers or None).  A held
        sample it skipped (warm-up: too few samples for any fit) is an estimator_warmup
        rejection, overflowed derivatives a non_finite_output one (the estimator restarts);
        each held stamp leaves ``_held`` exactly once; a non-finite σ is taken as 0."""
        stamps, q, d, sig = answered
        held = self._held
        k = len(stamps)
        if k == 0:
            return [], None
        if (
            k == 1
            and held
            and held[0] == stamps[0]
            and np.isfinite(d.sum())
            and np.isfinite(sig.sum())
        ):  # steady state: the estimator's own views
            held.popleft()
            return [], answered
        out = []
        keep = np.ones(k, dtype=bool)
        for i, t in enumerate(stamps.tolist()):
            while held and held[0] < t:
                held.popleft()
                out.append(self._warmup())
            if held and held[0] == t:
                held.popleft()
            else:  # not held (answered twice): never published twice
                keep[i] = False
        ok = keep & np.isfinite(d).all(axis=(1, 2))
        if (keep & ~ok).any():
            self._estimator.reset()
            for _ in range(int((keep & ~ok).sum())):
                out.append(self.reject("non_finite_output", "estimated derivatives overflowed"))
        if not ok.any():
            return out, None
        sig = np.where(np.isfinite(sig[ok]), sig[ok], 0.0)
        return out, _est.Answers(stamps[ok], q[ok], d[ok], sig)

    def _answer(self, answered) -> list:
        """Results of the held samples the estimator answered (a flush)."""
        return self._computed(*self._accept(answered))

    def _computed(self, out: list, a) -> list:
        """``out`` (rejections), then an Output (or Rejection) per sample of the answers ``a``
        (or None), stamped with its own stamp."""
        if a is None:
            return out
        # (copies: the estimator's answers are views of its buffers, the Outputs keep q/derivs)
        res = self.compute(
            np.array(a.q),
            np.array(a.derivs),
            [divmod(int(t), 1_000_000_000) for t in a.stamps],
            estimated=True,
            sigma=a.sigma,
        )
        for r in res:
            if type(r) is Output:
                self.accepted_by_input["joint_states"] += 1
        return out + res

    def _warmup(self) -> Rejection:
        est = self._estimator
        why = getattr(est, "reason", None)
        return self.reject(
            "estimator_warmup",
            why
            or f"{0 if est is None else est.count} of the samples needed in the estimator window",
        )

    def _flush_single(self) -> None:
        """The single-message path's held samples, answered by the one-sided fit, into
        ``_flushed`` (those it cannot answer: estimator_warmup)."""
        if not self._held:
            return
        n = len(self._held)
        out = self._answer(self._estimator.flush()) if self._estimator is not None else []
        while self._held:
            self._held.popleft()
            out.append(self._warmup())
        self.flushed += n
        self._flushed.extend(out)

    @property
    def held(self) -> int:
        """JointState samples accepted and not answered yet (estimator.delay)."""
        return len(self._held)

    def flush_joint_states(self) -> list:
        """Answer every held JointState sample now with the one-sided fit (a pause longer than
        estimator.timeout, a model or estimator change, a time jump): their results, and those of
        earlier flushes not returned yet, in stamp order."""
        self._flush_single()
        return self._with_flushed([])

    def take_flushed(self) -> list:
        """The results of held samples answered outside a message (a parameter or model change,
        a clock jump) not returned yet: the node publishes them at once."""
        return self._with_flushed([])

    def _merged(self, cols, stamp, pos, vel) -> list:
        if self._merge is None:  # the first split message: the merger takes over the stream
            self._merge = merger_for(self._state.model.joint_names, self.config)
            last, est = self._last_stamp["joint_states"], self._estimator
            self._flush_single()  # (delayed samples: answered; the groups fit at their newest)
            inner = _group_fit(est)  # a window the merger can continue
            if inner is not None and last is not None:
                self._merge.adopt(inner, last[0] * 1_000_000_000 + last[1])
            elif est is not None:
                self._merge.resets_before = est.resets
            self._estimator = None
        return self._with_flushed(handle_merged(self, self._merge, cols, stamp, pos, vel))

    def _estimator_for_model(self):
        if self._estimator is None:
            self._estimator = stream_estimator(self.config, self._state.model.dof)
            self._timeout_ns = int(round(self.config.estimator_timeout * 1e9))
        return self._estimator

    # ------------------------------------------------------------------ compute
    def compute(self, q, derivs, stamps, estimated: bool, reuse: bool = False, sigma=None) -> list:
        """The pipeline on validated, finite inputs (q (B, dof), derivs (B, n, dof), stamps
        [(sec, nanosec)], ``sigma`` (B, n, dof) 1σ of derivs or None: exact): an Output per
        sample, or a Rejection where the outputs overflowed.  ``reuse``: the workspace's arrays
        (valid until the next such call: consume at once)."""
        st = self._state
        try:
            lo = link_outputs(st.workspace, q, derivs, sigma=sigma, reuse=reuse)
        except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
            return [self.reject("compute_error", str(exc)[:300]) for _ in stamps]
        root, lim = self.config.frame_prefix + st.model.root, st.limit_published
        out = []
        for b, stamp in enumerate(stamps):
            if not lo.finite[b]:
                out.append(
                    self.reject(
                        "non_finite_output", "fields or bounds are not finite (inputs too large)"
                    )
                )
                continue
            self.accepted += 1
            out.append(_output(lo, b, stamp, root, estimated, q[b], derivs[b], lim))
        return out

    def steady_jets(self, stamps, seqs, unknown, finite) -> None:
        """The bookkeeping of JointJets that the node's steady reader (``node.jet_input``)
        validated and the pipeline computed as one batch (``finite``: its flags), exactly as
        :meth:`handle_joint_jets` and :meth:`compute` do it: loss tracking, unknown names, the
        accepted counters and last stamp, or a non_finite_output rejection."""
        track, count = self.loss.track, self._count_unknown
        for stamp, seq, ok in zip(stamps, seqs, finite.tolist()):
            track("joint_jet", seq, stamp[0] * 1_000_000_000 + stamp[1])
            if unknown:
                count(unknown)
            if ok:
                self.accepted += 1
                self.accepted_by_input["joint_jet"] += 1
                self._last_stamp["joint_jet"] = stamp
            else:
                self.reject(
                    "non_finite_output", "fields or bounds are not finite (inputs too large)"
                )

    @property
    def frame_id(self) -> str:
        """The published frame id: frame_prefix + the model's root link."""
        return self.config.frame_prefix + self._state.model.root

    @property
    def last_jet_stamp(self):
        """(sec, nanosec) of the last accepted JointJet, or None."""
        return self._last_stamp["joint_jet"]
