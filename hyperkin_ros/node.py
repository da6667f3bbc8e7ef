"""ROS 2 node ``hyperkin``: live per-link motion fields and jerk bounds.

Two layers:

* :class:`InputHandler` — pure Python + numpy, no rclpy: validates one
  JointJet / JointState message (duck-typed: any object with the message's
  attributes), matches joints by name, estimates missing derivatives for
  JointState, computes the fields and bounds, and returns either an
  :class:`Output` (numpy arrays, all finite) or a :class:`Rejection` with a
  named reason.  Unit tests and fuzzers call it directly.
* :class:`HyperkinNode` — the rclpy plumbing: parameters (declared with
  descriptors, run-time validation), subscriptions, publishers, diagnostics,
  robot model sources.  :func:`main` is the ``hyperkin_node`` console script.
  Its steady JointJet stream takes :class:`_FastJet` (CDR bytes in, CDR bytes
  out, two compiled calls), which publishes exactly what the general path
  (decode → InputHandler → message builders) would.

See ``config/hyperkin.yaml`` for every parameter.
"""

from __future__ import annotations

import gc
import math
import os
import signal
import struct
import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field, replace

import numpy as np

from .estimator import CausalPolyEstimator
from .kinematics import MAX_ORDER, KinematicModel

__all__ = ["HandlerConfig", "InputHandler", "Output", "Rejection", "REASONS", "HyperkinNode", "main"]

MAX_JOINT_NAMES = 10_000
"""Messages with more names than this are rejected outright (bounded work per message)."""

MAX_UNKNOWN_NAMES = 256
"""Distinct unknown joint names counted by name (more are counted under ``<other>``): bounded memory."""

_MATCH_CACHE_CHARS = 4096
"""Name lists longer than this (total characters) are matched without caching (bounded memory)."""

REASONS = {
    "empty": "message has no joint names",
    "no_model": "no robot model loaded yet (waiting for robot_description_topic)",
    "too_many_joints": f"more than {MAX_JOINT_NAMES} joint names",
    "length_mismatch": "array lengths do not match the joint names",
    "missing_derivatives": "the JointJet carries fewer derivatives than the configured order",
    "non_finite": "NaN or infinite value in the input",
    "missing_joint": "a model joint is missing from the message",
    "duplicate_joint": "a joint name appears more than once",
    "bad_stamp": "header stamp is invalid (nanosec >= 1e9)",
    "stamp_backwards": "header stamp goes backwards (or does not increase, for JointState)",
    "estimator_warmup": "JointState estimator window not filled yet (not an error)",
    "non_finite_output": "the fields or bounds overflowed (inputs too large)",
    "compute_error": "the kinematics or bounds computation raised",
    "malformed": "the message bytes are not a valid JointJet (CDR)",
}

LOSS_GAP_FACTOR = 1.5
"""A stamp gap counts as suspected loss when it exceeds this many median periods."""


class _GapTracker:
    """Samples missing from a stream, estimated from its header stamps (no sequence numbers).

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
        last = self.last
        if last is None or t_ns <= last:  # first sample, or backwards/repeated (rejected or harmless)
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


@dataclass(frozen=True)
class HandlerConfig:
    """Settings of :class:`InputHandler` (mirrors the node parameters)."""

    order: int = 3
    links: tuple[str, ...] = ()  # () = every link except the root
    jerk_limit: float = 0.0  # global, m/s^3; <= 0 or inf: none
    jerk_limits: dict = field(default_factory=dict)  # link -> m/s^3; 0: use jerk_limit; inf: none
    estimator_window: int = 15
    estimator_degree: int = 0  # 0: same as order
    estimator_timeout: float = 0.1  # s
    estimator_use_velocity: bool = True
    capsule_radius: float = 0.05  # m, bounds fallback geometry


@dataclass
class Output:
    """Everything published for one accepted sample (numpy, selected links only)."""

    stamp_sec: int
    stamp_nanosec: int
    frame_id: str
    order: int
    estimated: bool
    link_names: tuple[str, ...]
    phi: np.ndarray  # (L, n, 3, 3)
    a: np.ndarray  # (L, n, 3)
    origin: np.ndarray  # (L, n, 3) fields at the link-frame origins
    pose_origin: np.ndarray  # (L, 3) link-frame origins (world)
    angular_velocity: np.ndarray  # (L, 3)
    angular_acceleration: np.ndarray | None  # (L, 3) or None for n < 2
    max_jerk: np.ndarray  # (L,)  (0 when n < 3)
    point: np.ndarray  # (L, 3)
    limit: np.ndarray  # (L,)  (0: no limit)
    exceeded: np.ndarray  # (L,) bool
    margin: np.ndarray  # (L,)  (inf: no limit; the message layer publishes DBL_MAX)
    max_speed: np.ndarray  # (L,)
    max_acceleration: np.ndarray  # (L,)  (0 when n < 2)
    any_exceeded: bool
    q: np.ndarray  # (dof,) model order
    derivatives: np.ndarray  # (n, dof) model order (estimated or given)


@dataclass(frozen=True)
class Rejection:
    reason: str  # a key of REASONS
    detail: str

    def __str__(self) -> str:
        return f"{self.reason}: {self.detail}"


def _vee(m: np.ndarray) -> np.ndarray:
    """Axial vector of the skew part of m (..., 3, 3) (as kinematics.MotionFields does)."""
    return 0.5 * np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                           m[..., 1, 0] - m[..., 0, 1]], axis=-1)


_VEE_I = np.array([2, 0, 1])
_VEE_J = np.array([1, 2, 0])


def _vee2(m: np.ndarray) -> np.ndarray:
    """:func:`_vee` with one fancy index instead of three slices and a stack (same arithmetic)."""
    return 0.5 * (m[..., _VEE_I, _VEE_J] - m[..., _VEE_J, _VEE_I])


def _as_float_array(field_value) -> np.ndarray:
    if type(field_value) is np.ndarray and field_value.dtype == np.float64 and field_value.ndim == 1:
        return field_value  # DecodedJointJet: already a float64 view of the received bytes
    try:
        if hasattr(field_value, "typecode") and field_value.typecode == "d":
            return np.frombuffer(field_value, dtype=np.float64) if len(field_value) else np.zeros(0)
        return np.asarray(field_value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return np.full(1, np.nan)


class _ModelState:
    """A loaded model with everything derived from it (swapped as one object: atomic)."""

    def __init__(self, model: KinematicModel, source: str, config: HandlerConfig):
        from . import bounds

        self.model = model
        self.source = source
        self.geometry = bounds.prepare_geometry(model, capsule_radius=config.capsule_radius,
                                                missing_mesh="warn")
        self.no_geometry = np.array([n in set(self.geometry.no_geometry) for n in model.link_names])
        self.joint_index = {n: i for i, n in enumerate(model.joint_names)}
        self.link_index = {n: i for i, n in enumerate(model.link_names)}
        self.match_cache: dict[tuple, object] = {}
        self.last_match = None  # (names tuple, result) of the last cached match


class InputHandler:
    """Validate + compute, without ROS.  ``handle_joint_jet(msg)`` / ``handle_joint_state(msg)``
    return an :class:`Output` or a :class:`Rejection`; counters in ``accepted``,
    ``rejected`` (Counter by reason), ``unknown_joints`` (Counter by name)."""

    def __init__(self, model: KinematicModel | None = None, config: HandlerConfig | None = None,
                 source: str = "model"):
        self.config = config or HandlerConfig()
        self.validate_config(self.config, None)
        self._state: _ModelState | None = None
        self.accepted = 0
        self.accepted_by_input = Counter()
        self.rejected: Counter = Counter()
        self.unknown_joints: Counter = Counter()
        self.batch_fallbacks = 0
        # loss accounting (samples that never reached the handler): exact from JointJet.seq gaps,
        # estimated from stamp gaps otherwise (see _GapTracker)
        self.lost_seq = 0
        self.seq_restarts = 0
        self.suspected_lost: Counter = Counter()
        self._seq_last = 0
        self._gaps = {}
        self._last_stamp = {"joint_jet": None, "joint_states": None}
        self._estimator: CausalPolyEstimator | None = None
        self._selection = None  # (indices, names) of the published links
        self._plan_cache = None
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
    def estimator_resets(self) -> int:
        return 0 if self._estimator is None else self._estimator.resets

    @staticmethod
    def validate_config(config: HandlerConfig, model: KinematicModel | None) -> None:
        """Raise ``ValueError`` with a reason if ``config`` is invalid (for ``model``, if given)."""
        if not 1 <= int(config.order) <= MAX_ORDER:
            raise ValueError(f"order must be between 1 and {MAX_ORDER}, got {config.order}")
        jl = float(config.jerk_limit)
        if math.isnan(jl) or jl < 0:
            raise ValueError(f"jerk_limit must be >= 0 (0 or inf: no limit), got {jl}")
        for link, v in config.jerk_limits.items():
            v = float(v)
            if math.isnan(v) or v < 0:
                raise ValueError(f"jerk_limits.{link} must be >= 0 (0: use jerk_limit; inf: none), got {v}")
        if len(set(config.links)) != len(config.links):
            raise ValueError(f"links has duplicates: {list(config.links)}")
        if any(not isinstance(x, str) or not x for x in config.links):
            raise ValueError("links entries must be non-empty link names")
        degree = config.estimator_degree or config.order
        if config.estimator_degree < 0:
            raise ValueError(f"estimator.degree must be >= 0 (0: same as order), got {config.estimator_degree}")
        if config.estimator_window < degree + 1:
            raise ValueError(f"estimator.window ({config.estimator_window}) must be >= degree + 1 ({degree + 1})")
        if not config.estimator_timeout > 0:
            raise ValueError(f"estimator.timeout must be > 0 s, got {config.estimator_timeout}")
        if not config.capsule_radius > 0:
            raise ValueError(f"capsule radius must be > 0, got {config.capsule_radius}")
        if model is not None:
            known = set(model.link_names)
            unknown = [x for x in config.links if x not in known]
            if unknown:
                raise ValueError(f"links {unknown} are not in the robot model; known: {', '.join(model.link_names)}")
            unknown = [x for x in config.jerk_limits if x not in known]
            if unknown:
                raise ValueError(f"jerk_limits for links {unknown} not in the robot model")

    def set_config(self, config: HandlerConfig) -> None:
        """Apply new settings (``ValueError`` if invalid; then nothing changes)."""
        self.validate_config(config, self.model)
        old = self.config
        self.config = config
        self._selection = None
        estimator_keys = ("order", "estimator_window", "estimator_degree", "estimator_timeout",
                          "estimator_use_velocity")
        if any(getattr(old, k) != getattr(config, k) for k in estimator_keys):
            self._estimator = None
        if old.capsule_radius != config.capsule_radius and self._state is not None:
            self._state = _ModelState(self._state.model, self._state.source, config)

    def set_model(self, model: KinematicModel, source: str = "model", config: HandlerConfig | None = None) -> None:
        """Swap the robot model (and optionally the config) atomically; ``ValueError`` if the
        config does not fit the model — then nothing changes."""
        config = self.config if config is None else config
        self.validate_config(config, model)
        state = _ModelState(model, source, config)  # may raise: old model kept
        self.config = config
        self._state = state
        self._selection = None
        self._estimator = None

    def _links(self):
        if self._selection is None:
            st = self._state
            names = self.config.links or st.model.link_names[1:]
            idx = np.array([st.link_index[n] for n in names], dtype=np.intp)
            self._selection = (idx, tuple(names), self._limit_vector(st))
        return self._selection

    def _limit_vector(self, st):
        """Per-link jerk limits (all model links; inf = none) or None when no limit is set.

        Resolved and validated once per configuration by ``bounds.check_limits`` itself (on
        a probe bound), so the per-sample test ``exceeded = max_jerk > limit``, ``margin =
        limit - max_jerk`` uses exactly its semantics without its per-call set-up cost.
        """
        from . import bounds

        g = float(self.config.jerk_limit)
        g = math.inf if g <= 0 else g
        per = {k: float(v) for k, v in self.config.jerk_limits.items() if float(v) > 0}
        if math.isinf(g) and all(math.isinf(v) for v in per.values()):
            return None  # nothing to check
        lim = bounds.Limits(jerk=g, link_jerk=per)
        m = st.model
        probe = bounds.field_bounds(m, m.motion_fields(np.zeros(m.dof), np.zeros((3, m.dof))), orders=(3,),
                                    geometry=st.geometry)
        return np.asarray(bounds.check_limits(probe, lim).limit[3], dtype=float)

    # ------------------------------------------------------------------ inputs
    def _reject(self, reason: str, detail: str) -> Rejection:
        self.rejected[reason] += 1
        return Rejection(reason, detail)

    def _stamp(self, msg):
        try:
            st = msg.header.stamp
            sec, nsec = int(st.sec), int(st.nanosec)
        except (AttributeError, TypeError, ValueError):
            return None
        if not 0 <= nsec < 1_000_000_000:
            return None
        return sec, nsec

    def _match(self, names):
        """Column of every model joint in the message, or a Rejection (cached per name tuple)."""
        st = self._state
        last = st.last_match  # a decoded stream repeats one names tuple object: no hashing then
        if last is not None and last[0] is names:
            return last[1]
        key = tuple(names)
        hit = st.match_cache.get(key)
        if hit is not None:
            if key is names:
                st.last_match = (names, hit)
            return hit
        if len(set(key)) != len(key):
            seen, dup = set(), []
            for n in key:
                if n in seen and n not in dup:
                    dup.append(n)
                seen.add(n)
            res = ("duplicate_joint", f"duplicated joint names {dup[:5]}")
        else:
            pos = {n: i for i, n in enumerate(key)}
            missing = [n for n in st.model.joint_names if n not in pos]
            if missing:
                res = ("missing_joint", f"model joints {missing[:5]} missing from the message "
                                        f"(it names {list(key)[:8]})")
            else:
                cols = np.array([pos[n] for n in st.model.joint_names], dtype=np.intp)
                unknown = tuple(n for n in key if n not in st.joint_index)
                res = (cols, unknown)
        if sum(map(len, key)) <= _MATCH_CACHE_CHARS:  # hostile name lists are not kept
            if len(st.match_cache) > 256:
                st.match_cache.clear()
            st.match_cache[key] = res
            if key is names:
                st.last_match = (names, res)
        return res

    def _common(self, msg, stream: str):
        """Shared checks: names, stamp. Returns (cols, stamp, n_names) or a Rejection."""
        if self._state is None:
            return self._reject("no_model", REASONS["no_model"])
        names = msg.name
        if type(names) is not tuple:  # (a tuple is kept as is: the match cache key)
            try:
                names = tuple(names)
            except TypeError:
                return self._reject("empty", "name is not a list")
        if not names:
            return self._reject("empty", "message has no joint names")
        if len(names) > MAX_JOINT_NAMES:
            return self._reject("too_many_joints", f"{len(names)} names (max {MAX_JOINT_NAMES})")
        stamp = self._stamp(msg)
        if stamp is None:
            return self._reject("bad_stamp", "header.stamp is not a valid time")
        seq = 0
        if stream == "joint_jet":
            try:
                seq = int(getattr(msg, "seq", 0) or 0)
            except (TypeError, ValueError):
                seq = 0
        self._track_loss(stream, seq, stamp)
        m = self._match(names)
        if isinstance(m[0], str):
            return self._reject(m[0], m[1])
        cols, unknown = m
        if unknown:
            self._count_unknown(unknown)
        return cols, stamp, len(names)

    def _count_unknown(self, unknown) -> None:
        counts = self.unknown_joints
        for n in unknown:  # at most MAX_UNKNOWN_NAMES names (each cut to 64 chars) are kept
            n = n if len(n) <= 64 else n[:61] + "..."
            counts[n if n in counts or len(counts) < MAX_UNKNOWN_NAMES else "<other>"] += 1

    def accept_jet(self, stamp, seq: int, unknown) -> None:
        """The bookkeeping of :meth:`handle_joint_jet` for an accepted JointJet whose outputs were
        computed elsewhere (the node's fast path, ``_FastJet``): loss tracking, unknown-name counts,
        accepted counters and the last accepted stamp, exactly as ``handle_joint_jet`` does them."""
        self._track_loss("joint_jet", seq, stamp)
        if unknown:
            self._count_unknown(unknown)
        self.accepted += 1
        self.accepted_by_input["joint_jet"] += 1
        self._last_stamp["joint_jet"] = stamp

    def _track_loss(self, stream: str, seq: int, stamp) -> None:
        """Count samples lost before this one: JointJet ``seq`` gaps (exact) or stamp gaps (estimate)."""
        if stream == "joint_jet":
            if seq > 0:
                last = self._seq_last
                if last and seq > last + 1:
                    self.lost_seq += seq - last - 1
                elif last and seq <= last:  # the publisher restarted (or a second one joined)
                    self.seq_restarts += 1
                self._seq_last = seq
        g = self._gaps.get(stream)
        if g is None:
            g = self._gaps[stream] = _GapTracker(self.config.estimator_timeout * 1e9)
        missing = g.observe(stamp[0] * 1_000_000_000 + stamp[1], count=seq == 0)
        if missing:
            self.suspected_lost[stream] += missing

    @property
    def stream_gaps(self) -> int:
        """Stamp gaps longer than estimator.timeout (pauses, publisher restarts): not counted as loss."""
        return sum(g.gaps for g in self._gaps.values())

    def _check_stamp(self, stream: str, stamp, strict: bool, last=...):
        last = self._last_stamp[stream] if last is ... else last
        if last is not None and (stamp < last or (strict and stamp == last)):
            word = "does not increase" if stamp == last else "goes backwards"
            return self._reject("stamp_backwards", f"{stream} stamp {stamp[0]}.{stamp[1]:09d} {word} "
                                                   f"(last accepted {last[0]}.{last[1]:09d})")
        return None

    def handle_joint_jet(self, msg) -> Output | Rejection:
        """One ``hyperkin_msgs/JointJet`` (exact derivatives)."""
        p = self._prepare_jet(msg)
        if isinstance(p, Rejection):
            return p
        q, jet, stamp = p
        out = self._compute(q, jet, stamp, estimated=False)
        if isinstance(out, Output):
            self._last_stamp["joint_jet"] = stamp
            self.accepted_by_input["joint_jet"] += 1
        return out

    def handle_joint_jets(self, msgs) -> list:
        """Several JointJets in arrival order (a backlog): one result per message, exactly as
        ``[handle_joint_jet(m) for m in msgs]`` would give, but the fields and bounds of the
        valid ones are computed as one batch (about 3x cheaper per sample at 10)."""
        if len(msgs) == 1:
            return [self.handle_joint_jet(msgs[0])]
        results: list = [None] * len(msgs)
        keep = []
        last = self._last_stamp["joint_jet"]
        for i, msg in enumerate(msgs):
            p = self._prepare_jet(msg, last)
            if isinstance(p, Rejection):
                results[i] = p
            else:
                keep.append(i)
                results[i] = p
                last = p[2]  # provisional: a later sample is checked against this one
        if keep:
            q = np.stack([results[i][0] for i in keep])
            d = np.stack([results[i][1] for i in keep])
            stamps = [results[i][2] for i in keep]
            outs = self._compute_batch(q, d, stamps, estimated=False)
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
            pos = _as_float_array(msg.position)
            rows = [_as_float_array(msg.velocity), _as_float_array(msg.acceleration),
                    _as_float_array(msg.jerk)]
            higher = _as_float_array(msg.higher)
        except AttributeError as exc:
            return self._reject("length_mismatch", f"not a JointJet: {exc}")
        if pos.size != k:
            return self._reject("length_mismatch", f"position has {pos.size} entries for {k} names")
        given = 0
        for name, r in zip(("velocity", "acceleration", "jerk"), rows):
            if r.size == 0:
                break
            if r.size != k:
                return self._reject("length_mismatch", f"{name} has {r.size} entries for {k} names")
            given += 1
        if any(r.size for r in rows[given:]) or (higher.size and given < 3):
            return self._reject("length_mismatch", "derivative arrays must be filled in order "
                                "(velocity, acceleration, jerk, higher) without gaps")
        if higher.size % k:
            return self._reject("length_mismatch", f"higher has {higher.size} entries, not a multiple "
                                                   f"of {k} names")
        given += higher.size // k
        if given < n:
            return self._reject("missing_derivatives", f"JointJet has derivatives up to order {given}, "
                                                       f"order is {n}")
        full = np.empty((n + 1, k))  # rows q, q', ..., q^(n) in message order: one test, one gather
        full[0] = pos
        for j in range(min(n, 3)):
            full[j + 1] = rows[j]
        if n > 3:
            full[4:] = higher[:(n - 3) * k].reshape(n - 3, k)
        if not np.isfinite(full).all():
            return self._reject("non_finite", "position or derivatives contain NaN/inf")
        bad = self._check_stamp("joint_jet", stamp, strict=False, last=last)
        if bad is not None:
            return bad
        sel = full[:, cols]
        return sel[0], sel[1:], stamp

    def handle_joint_state(self, msg) -> Output | Rejection:
        """One ``sensor_msgs/JointState``: derivatives estimated (``estimated`` set)."""
        c = self._common(msg, "joint_states")
        if isinstance(c, Rejection):
            return c
        cols, stamp, k = c
        try:
            pos = _as_float_array(msg.position)
            vel = _as_float_array(msg.velocity)
        except AttributeError as exc:
            return self._reject("length_mismatch", f"not a JointState: {exc}")
        if pos.size != k:
            return self._reject("length_mismatch", f"position has {pos.size} entries for {k} names")
        if vel.size not in (0, k):
            return self._reject("length_mismatch", f"velocity has {vel.size} entries for {k} names")
        q = pos[cols]
        dq = vel[cols] if vel.size else None
        if not (np.isfinite(q).all() and (dq is None or np.isfinite(dq).all())):
            return self._reject("non_finite", "position or velocity contains NaN/inf")
        bad = self._check_stamp("joint_states", stamp, strict=True)
        if bad is not None:
            return bad
        cfg = self.config
        if self._estimator is None:
            self._estimator = CausalPolyEstimator(
                self._state.model.dof, cfg.order, window=cfg.estimator_window,
                degree=cfg.estimator_degree or None, timeout=cfg.estimator_timeout,
                use_velocity=cfg.estimator_use_velocity)
        est = self._estimator
        derivs = est.update(stamp[0] * 1_000_000_000 + stamp[1], q, dq)
        self._last_stamp["joint_states"] = stamp  # in the window now, even during warm-up
        if derivs is None:
            return self._reject("estimator_warmup", f"{est.count} of the samples needed in the "
                                                    f"estimator window")
        if not np.isfinite(derivs).all():
            est.reset()
            return self._reject("non_finite_output", "estimated derivatives overflowed")
        out = self._compute(q, derivs, stamp, estimated=True)
        if isinstance(out, Output):
            self.accepted_by_input["joint_states"] += 1
        return out

    # ------------------------------------------------------------------ compute
    def _compute_batch(self, q, derivs, stamps, estimated: bool) -> list:
        """Fields + bounds of N samples at once (q (N, dof), derivs (N, n, dof)); per-sample
        results identical to :meth:`_compute` (same checks, same numbers to rounding)."""
        st = self._state
        model = st.model
        idx, names, limits = self._links()
        nb, n = derivs.shape[0], derivs.shape[1]
        from . import bounds

        plan = self._plan()
        good = None
        try:
            with np.errstate(all="ignore"):
                f = model.motion_fields(q, derivs)
                phi, a = f.phi[:, idx], f.a[:, idx]
                if plan.fused_ok and plan.key[0] is idx:  # the single-sample pass, batched
                    norm, point_sel, origin, t, wd, good = plan.fused_batch(f.phi, f.a, f.pose)
                    w, dw = wd[:, :, 0], (wd[:, :, 1] if n >= 2 else None)
                else:
                    norm_all, point_all, origin_all = self._bounds(st, f, f.phi, f.a, f.pose, n)
                    t = f.pose[:, idx][..., :3, 3]  # (not pose[:, idx, :3, 3]: mixed advanced indexing)
                    origin = (origin_all[:, idx] if origin_all is not None
                              else np.einsum("nljab,nlb->nlja", phi, t) + a)
                    w = _vee(phi[:, :, 0])
                    dw = _vee(phi[:, :, 1]) if n >= 2 else None
                    norm, point_sel = norm_all[:, idx], point_all[:, idx]
        except (ValueError, FloatingPointError, np.linalg.LinAlgError):
            self.batch_fallbacks += 1  # one by one then (each gets its own reason)
            return [self._compute(q[k], derivs[k], stamps[k], estimated) for k in range(nb)]
        nl = len(idx)
        zeros = np.zeros((nb, nl))
        if n >= 3:
            max_jerk, point = norm[..., 2], point_sel[:, :, 2]
            if limits is None:
                lim, margin = zeros, np.full((nb, nl), math.inf)
                exceeded = np.zeros((nb, nl), dtype=bool)
            else:
                lim = np.broadcast_to(limits[idx], (nb, nl))
                with np.errstate(invalid="ignore"):
                    margin = lim - max_jerk
                exceeded = max_jerk > lim
        else:
            max_jerk, point = zeros, t
            lim, margin = zeros, np.full((nb, nl), math.inf)
            exceeded = np.zeros((nb, nl), dtype=bool)
        lim = np.where(np.isfinite(lim), lim, 0.0)
        if st.geometry.no_geometry:
            point = np.where(st.no_geometry[idx][None, :, None], t, point)
        max_speed = norm[..., 0]
        max_acc = norm[..., 1] if n >= 2 else zeros
        if good is not None:  # the compiled pass tested every output for finiteness
            finite = good
        else:
            arrays = (phi, a, origin, t, w, max_jerk, point, max_speed, max_acc) + ((dw,) if dw is not None else ())
            finite = np.ones(nb, dtype=bool)
            for x in arrays:
                finite &= np.isfinite(x.reshape(nb, -1)).all(axis=1)
        out = []
        for k in range(nb):
            if not finite[k]:
                out.append(self._reject("non_finite_output", "fields or bounds are not finite (inputs too large)"))
                continue
            self.accepted += 1
            out.append(Output(stamps[k][0], stamps[k][1], model.root, n, estimated, names, phi[k], a[k],
                              origin[k], t[k], w[k], None if dw is None else dw[k], max_jerk[k], point[k],
                              lim[k], exceeded[k], margin[k], max_speed[k], max_acc[k],
                              bool(exceeded[k].any()), q[k], derivs[k]))
        return out

    @staticmethod
    def _bounds(st, f, phi, a, pose, n):
        """Bounds of orders 1..min(n, 3) of every link, batched (B, L, ...): (norm, point, None).

        :func:`bounds.field_bounds` itself (so the node publishes exactly its numbers and points,
        whichever of its evaluation paths is active)."""
        m = min(n, 3)
        from . import bounds

        b = bounds.field_bounds(st.model, f, orders=tuple(range(1, m + 1)), geometry=st.geometry)
        norm, point = b.max_norm, b.argmax
        if norm.ndim == 2:
            norm, point = norm[None], point[None]
        return norm, point, None

    def _plan(self):
        """Per-configuration constants of :meth:`_compute` (built once per selection/model)."""
        sel_key = self._links()
        plan = self._plan_cache
        if plan is not None and plan.key is sel_key and plan.state is self._state:
            return plan
        self._plan_cache = plan = _Plan(self._state, sel_key, self.config.order)
        return plan

    def _compute(self, q, derivs, stamp, estimated: bool):
        st = self._state
        model = st.model
        plan = self._plan()
        idx, names, limits = plan.key
        sel = plan.sel
        n = derivs.shape[0]
        try:
            with np.errstate(all="ignore"):
                if (plan.direct and type(q) is np.ndarray and type(derivs) is np.ndarray and q.dtype == np.float64
                        and derivs.dtype == np.float64 and q.shape == plan.q_shape
                        and derivs.shape == (n, plan.q_shape[0])):
                    # inputs validated (finite, shapes): KinematicModel.motion_fields minus its checks
                    phi_all, a_all, pose_all = model._evaluate(q[None], derivs[None], n)
                else:
                    f = model.motion_fields(q, derivs)
                    phi_all, a_all, pose_all = f.phi[None], f.a[None], f.pose[None]
                phi, a = phi_all[0, sel], a_all[0, sel]
                fused = plan.fused(phi_all, a_all, pose_all, n) if plan.fused_ok else None
                if fused is not None:  # one compiled pass: bounds, origins, ω, ω̇ and the finite test
                    norm, point_sel, origin, t, wd, good = fused
                    wd = wd[:, :min(n, 2)]
                else:
                    norm, point_sel = plan.bounds(phi_all, a_all, pose_all, n)  # selected links only
                    t = pose_all[0][sel][..., :3, 3]
                    origin = np.einsum("ljab,lb->lja", phi, t) + a
                    # angular velocity (and acceleration): _vee2 of Φ_1 (Φ_2) as two column gathers
                    # of the flattened Φ rows (same arithmetic: 0.5 * (m[i, j] - m[j, i]))
                    flat = phi_all[0].reshape(phi_all.shape[1], -1)[sel]
                    vi, vj = plan.vee_index[min(n, 2)]
                    wd = (0.5 * (flat[:, vi] - flat[:, vj])).reshape(plan.nl, -1, 3)
                w = wd[:, 0]
                dw = wd[:, 1] if n >= 2 else None
                nl = plan.nl
                if n >= 3:
                    max_jerk, point = norm[:, 2], point_sel[:, 2]
                    if limits is None:  # no limit configured anywhere
                        lim, margin = np.zeros(nl), np.full(nl, math.inf)
                        exceeded = np.zeros(nl, dtype=bool)
                    else:  # check_limits semantics (see _limit_vector): equal is not exceeded
                        margin = plan.lim - max_jerk
                        exceeded = max_jerk > plan.lim
                        lim = plan.lim_pub.copy()
                else:  # no jerk field: nothing to bound or check
                    max_jerk, point = np.zeros(nl), t
                    lim = np.zeros(nl)
                    margin = np.full(nl, math.inf)
                    exceeded = np.zeros(nl, dtype=bool)
                if plan.no_geometry is not None and fused is None:  # no body to bound: 0 at the link origin
                    point = np.where(plan.no_geometry, t, point)  # (the fused kernel puts it there itself)
                max_speed = norm[:, 0]
                max_acc = norm[:, 1] if n >= 2 else np.zeros(nl)
                if fused is not None:
                    quick = bool(good[0])
                else:
                    # one cheap test (a sum is finite iff every term is, or it overflowed): the norms
                    # cover max_speed/max_acc/max_jerk, wd both angular vectors
                    red = np.add.reduce
                    quick = math.isfinite(float(red(phi, None)) + float(red(a, None)) + float(red(origin, None))
                                          + float(red(t, None)) + float(red(wd, None)) + float(red(norm, None))
                                          + float(red(point, None)))
        except (ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
            return self._reject("compute_error", str(exc)[:300])
        if not quick:
            arrays = (phi, a, origin, t, w, max_jerk, point, max_speed, max_acc) + ((dw,) if dw is not None else ())
            if not all(np.isfinite(x).all() for x in arrays):
                return self._reject("non_finite_output", "fields or bounds are not finite (inputs too large)")
        self.accepted += 1
        return Output(stamp[0], stamp[1], model.root, n, estimated, names, phi, a, origin, t, w, dw,
                      max_jerk, point, lim, exceeded, margin, max_speed, max_acc, bool(exceeded.any()),
                      q, derivs)


class _Plan:
    """What :meth:`InputHandler._compute` needs per sample that depends only on the model and the
    link selection: index (a slice when contiguous: views, no copies), limits, and the bounds call."""

    def __init__(self, st: _ModelState, key, order: int):
        from . import bounds

        idx, names, limits = key
        self.key, self.state = key, st
        self.nl = len(idx)
        contiguous = self.nl > 0 and np.array_equal(idx, np.arange(idx[0], idx[0] + self.nl))
        self.sel = slice(int(idx[0]), int(idx[0]) + self.nl) if contiguous else idx
        self.q_shape = (st.model.dof,)
        self.direct = hasattr(st.model, "_evaluate")
        if limits is not None:
            self.lim = limits[idx]
            self.lim_pub = np.where(np.isfinite(self.lim), self.lim, 0.0)
        self.no_geometry = st.no_geometry[idx][:, None] if st.geometry.no_geometry else None
        self._st = st
        self._block = None
        # flat column indices of m[i, j] and m[j, i] (see _vee2) for Φ_1 (and Φ_2), rows of 9 n
        self.vee_index = {k: (np.concatenate([9 * j + 3 * _VEE_I + _VEE_J for j in range(k)]),
                              np.concatenate([9 * j + 3 * _VEE_J + _VEE_I for j in range(k)]))
                          for k in (1, 2)}
        # bounds.field_bounds of one sample on orders 1..min(n, 3) is, inside, the compiled kernel
        # of _fast_bounds (numba installed) or bounds._bounds_block (numpy): called directly on the
        # selected links (the argument checks and FieldBounds wrapping cost more than the kernel)
        # once checked to give exactly the same numbers and points as field_bounds on a probe
        # sample — else field_bounds it is.  Each link's bounds are computed on their own, so the
        # selected links' numbers are those of the all-links call.
        self._fast = self._fused = None
        self.fused_ok = False
        try:
            g, m = st.geometry, min(int(order), 3)
            block = getattr(bounds, "_bounds_block", None)
            if block is not None and tuple(st.model.link_names) == g.link_names:
                rng = np.random.default_rng(1)
                model = st.model
                f = model.motion_fields(rng.uniform(-1, 1, model.dof), rng.uniform(-2, 2, (int(order), model.dof)))
                ref = bounds.field_bounds(model, f, orders=tuple(range(1, m + 1)), geometry=g)
                fast = bounds._fast_bounds()
                if fast is not None:
                    verts, start, count = fast.pack_geometry(g)
                    self._fast = (fast._compiled, verts, np.ascontiguousarray(start[idx]),
                                  np.ascontiguousarray(count[idx]), np.arange(m, dtype=np.int64),
                                  np.empty((1, self.nl, m)), np.empty((1, self.nl, m, 3)),
                                  np.empty((1, self.nl, m, 3)))
                else:
                    vh = np.ascontiguousarray(g.vertices_h[self.sel])
                    mask = None if g.mask is None else np.ascontiguousarray(g.mask[self.sel])
                    self._block = (block, vh, mask, m)
                norm, point = self.bounds(f.phi[None], f.a[None], f.pose[None], int(order))
                if not (np.array_equal(norm, ref.max_norm[self.sel]) and np.array_equal(point, ref.argmax[self.sel])):
                    self._block = self._fast = None
                elif self._fast is not None:
                    # the fused per-sample kernel (bounds as above plus origins, ω, ω̇, finite test),
                    # checked on the probe against the bounds and the numpy expressions
                    self._fused = (fast.node_outputs, verts, self._fast[2], self._fast[3],
                                   np.ascontiguousarray(idx, dtype=np.int64), m)
                    got = self.fused(f.phi[None], f.a[None], f.pose[None], int(order))
                    phi, a = f.phi[self.sel], f.a[self.sel]
                    t = f.pose[self.sel][..., :3, 3]
                    origin = np.einsum("ljab,lb->lja", phi, t) + a
                    wd = np.stack([_vee(phi[:, j]) for j in range(min(int(order), 2))], axis=1)
                    pt = np.where(self.no_geometry[..., None], t[:, None], point) if self.no_geometry is not None \
                        else point
                    self.fused_ok = bool(got[5][0] and np.array_equal(got[0], norm)
                                         and np.array_equal(got[1], pt)
                                         and np.allclose(got[2], origin, rtol=0,
                                                         atol=1e-13 * max(1.0, float(np.abs(origin).max())))
                                         and np.array_equal(got[3], t)
                                         and np.array_equal(got[4][:, :wd.shape[1]], wd))
        except Exception:
            self._block = self._fast = None
            self.fused_ok = False

    def fused(self, phi, a, pose, n):
        """The compiled per-sample pass (batch axis 1 in, none out): (norm (S, m), point (S, m, 3)
        — the link origin for links without geometry —, origin (S, n, 3), t (S, 3), wd (S, 2, 3),
        good (1,))."""
        norm, point, origin, t, wd, good = self.fused_batch(phi, a, pose)
        return norm[0], point[0], origin[0], t[0], wd[0], good

    def fused_batch(self, phi, a, pose):
        """:meth:`fused` for a batch (B, L, ...): the same arrays with the batch axis kept."""
        kernel, verts, start, count, sel, m = self._fused
        c = np.ascontiguousarray
        return kernel(c(phi, dtype=float), c(a, dtype=float), c(pose, dtype=float), verts, start, count, sel, m)

    def bounds(self, phi, a, pose, n):
        """Bounds of orders 1..min(n, 3) of the selected links of one sample (batch axis 1 in,
        none out): (L_sel, m), (L_sel, m, 3)."""
        fast = self._fast
        if fast is not None:
            kernel, verts, start, count, ords, norm, point, origin = fast
            sel = self.sel
            c = np.ascontiguousarray
            kernel(c(phi[:, sel], dtype=float), c(a[:, sel], dtype=float), c(pose[:, sel], dtype=float),
                   verts, start, count, ords, norm, point, origin)
            return norm[0].copy(), point[0].copy()
        blk = self._block
        if blk is not None:
            block, vh, mask, m = blk
            sel = self.sel
            phi, a, pose = phi[:, sel], a[:, sel], pose[:, sel]
            if n > m:
                phi, a = phi[:, :, :m], a[:, :, :m]
            norm, point = block(phi, a, pose, vh, mask)
            return norm[0], point[0]
        from .kinematics import MotionFields

        st = self._st
        f = MotionFields(st.model.link_names, n, phi[0], a[0], pose[0])
        norm, point, _ = InputHandler._bounds(st, f, None, None, None, n)
        return norm[0][self.sel], point[0][self.sel]


def _fast_module_available() -> bool:
    from . import _fast_bounds

    return bool(_fast_bounds.AVAILABLE)


_DBL_MAX = sys.float_info.max  # published instead of ±inf (messages.DBL_MAX)
_STAMP_IU = struct.Struct("<iI")
_STAMP_UU = struct.Struct("<II")
_SEQ = struct.Struct("<Q")


class _FastJet:
    """The node's steady state for JointJet: CDR bytes in, both outputs' CDR bytes out.

    Per sample three compiled calls: :func:`hyperkin_ros._fast_bounds._jet_inputs` (the input
    layout's bytes compared, the jet gathered into model order), the POE kernel of
    hyperkin_ros._fast (as KinematicModel.motion_fields) and
    :func:`hyperkin_ros._fast_bounds._jet_outputs` (the fused bounds pass of ``_compute``, the
    limit test, and the doubles and bools written into the RawOutputBuilder templates) — instead
    of the decode → validate → compute → build chain of some forty Python and numpy steps.  It is
    built for one input layout (JointJetDecoder's: frame id, names, array lengths) once the
    general path has accepted a sample of it, with the handler's model state, link plan and output
    templates of that moment; a sample it cannot take as it is (another layout, a stamp before the
    last accepted one, a non-finite input or output) goes the general path, which gives the
    rejection or the output.  The published messages and counters are the general path's
    (test/test_node.py::test_fast_path_publishes_what_the_general_path_publishes)."""

    def __init__(self, handler, plan, layout, raw, cols, unknown):
        from . import _fast, _fast_bounds

        st = handler._state
        n, dof, k = int(handler.config.order), st.model.dof, len(layout.names)
        # first double of each jet row in the message (position, velocity, acceleration, jerk, higher rows)
        first = [layout.slices[i][0] for i in range(4)] + [layout.slices[4][0] + j * k for j in range(max(n - 3, 0))]
        rows = np.array(first[:n + 1], dtype=np.intp)[:, None]
        self.gather = np.ascontiguousarray((rows + np.asarray(cols, dtype=np.intp)[None, :]).ravel(),
                                           dtype=np.int64)  # (n + 1) x dof, model order
        self.finite = np.ascontiguousarray((rows + np.arange(k)[None, :]).ravel(), dtype=np.int64)  # all names
        self.state, self.key, self.layout, self.raw, self.unknown = st, plan.key, layout, raw, unknown
        self.poe = (_fast._compiled, *st.model._fast_args)
        self.inputs = _fast_bounds._jet_inputs_c
        self.idx = np.ascontiguousarray(layout.idx, dtype=np.int64)
        self.vals = np.ascontiguousarray(layout.vals, dtype=np.uint8)
        self.q, self.dq = np.empty((1, dof)), np.empty((1, n, dof))
        nl = len(st.model.link_names)
        self.phi, self.a, self.pose = np.empty((1, nl, n, 3, 3)), np.empty((1, nl, n, 3)), np.empty((1, nl, 4, 4))
        _, verts, start, count, sel, m = plan._fused
        ns = plan.nl
        idx, names, limits = plan.key
        check = limits is not None
        lim = plan.lim if check else np.zeros(ns)
        lim_pub = plan.lim_pub if check else np.zeros(ns)
        f, b = raw._fields, raw._bounds
        self.names = names
        self.bufs = (f["buf"], b["buf"])
        self.out = (f["mv"], b["mv"])
        self.kernel = _fast_bounds._jet_outputs_c
        self.args = (verts, start, count, sel, m, np.ascontiguousarray(lim, dtype=float),
                     np.ascontiguousarray(lim_pub, dtype=float), check, f["view"], np.ascontiguousarray(f["slots"]),
                     b["view"], np.ascontiguousarray(b["slots"]), f["u8"], int(f["flags"][0]), b["u8"],
                     np.ascontiguousarray(b["flags"], dtype=np.int64), np.empty((1, ns, m)), np.empty((1, ns, m, 3)),
                     np.empty((1, ns, n, 3)), np.empty((1, ns, 3)), np.zeros((1, ns, 2, 3)), np.empty(1, np.bool_),
                     _DBL_MAX)
        self.exceeded_at, self.bounds_u8 = np.asarray(b["flags"][:-1], dtype=np.intp), b["u8"]

    def step(self, data: bytes, last):
        """Outputs of one JointJet's CDR ``data`` written into the templates: (stamp, seq, code)
        with code 2 if some link exceeds its limit, else 1; or None (take the general path)."""
        lay = self.layout
        if len(data) != lay.size:
            return None
        stamp = _STAMP_IU.unpack_from(data, 4)
        if stamp[1] >= 1_000_000_000 or (last is not None and stamp < last):
            return None
        d = np.frombuffer(data, "<f8", count=lay.nd, offset=lay.doff)
        if not self.inputs(np.frombuffer(data, np.uint8), self.idx, self.vals, d, self.gather, self.q, self.dq):
            return None
        kernel, ints, floats = self.poe
        kernel(self.q, self.dq, ints, floats, self.phi, self.a, self.pose)
        code = self.kernel(d, self.finite, self.phi, self.a, self.pose, *self.args)
        if not code:
            return None
        for buf in self.bufs:
            _STAMP_UU.pack_into(buf, 4, stamp[0] & 0xFFFFFFFF, stamp[1])
        return stamp, _SEQ.unpack_from(data, lay.seq_at)[0], code

    def exceeded(self) -> list[str]:
        """Names of the links the last step found over their limit."""
        return [nm for nm, e in zip(self.names, self.bounds_u8[self.exceeded_at].tolist()) if e]


# ====================================================================== rclpy plumbing
try:  # the handler above works without ROS; the node needs rclpy
    import rclpy
    from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                    ParameterType, SetParametersResult)
    from rclpy.node import Node
    from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)
except ImportError:  # pragma: no cover
    rclpy = None
    Node = object

_RELIABILITY = {"reliable": "RELIABLE", "best_effort": "BEST_EFFORT"}
_CACHED = ("publish_markers", "marker_max_rate", "marker_time_scale", "warn_throttle")
RUNTIME_PARAMS = ("jerk_limit", "links", "publish_markers", "marker_max_rate", "marker_time_scale", "warn_throttle",
                  "robot_description", "urdf_path")


def _qos(reliability: str, depth: int):
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(depth),
                      reliability=getattr(ReliabilityPolicy, _RELIABILITY[reliability]))


class HyperkinNode(Node):
    """The ``hyperkin`` node (see the module docstring and config/hyperkin.yaml)."""

    def __init__(self, node_name: str = "hyperkin", **kwargs):
        super().__init__(node_name, **kwargs)
        self._declare_parameters()
        p = self._p
        self._warn_last: dict[str, float] = {}
        self._proc_times = deque(maxlen=20_000)
        self._inputs_in_period = 0
        self._period_start = time.monotonic()
        self._published = 0
        self._models_refused = 0
        self._lost_reported = 0
        self._last_over: list[str] = []
        self._raw = None
        self._builders_for = None  # (link names, frame id, order) self._builder/_raw were checked for
        self._raw_markers = None
        self._last_marker = -math.inf
        self.markers_published = 0
        self._jet_sub = None
        self._fast: _FastJet | None = None
        # HYPERKIN_NODE_FAST=0: every JointJet through the general path (A/B benchmarks)
        self._fast_enabled = _fast_module_available() and os.environ.get("HYPERKIN_NODE_FAST", "1") != "0"
        self.fast_published = 0  # samples published through _FastJet
        from .messages import JointJetDecoder

        self._jet_decoder = JointJetDecoder()
        # a batch is published as a burst: keep it within the output history (reliable keep-last
        # writers overwrite unacknowledged samples beyond their depth)
        self._max_batch = max(1, min(p("max_batch"), p("qos.output_depth")))
        self.batches = Counter()  # how many callbacks processed k samples at once
        cfg = HandlerConfig(
            order=p("order"), links=tuple(p("links")), jerk_limit=p("jerk_limit"), jerk_limits={},
            estimator_window=p("estimator.window"), estimator_degree=p("estimator.degree"),
            estimator_timeout=p("estimator.timeout"), estimator_use_velocity=p("estimator.use_velocity"),
            capsule_radius=p("bounds.capsule_radius"))
        self.handler = InputHandler(None, cfg)  # validates cfg (ValueError → refuse to start)
        self._builder = None
        # robot model: robot_description > urdf_path > robot_description_topic > bundled iiwa
        desc, path, topic = p("robot_description"), p("urdf_path"), p("robot_description_topic")
        if desc.strip():
            self._load_model(desc, "robot_description parameter")
        elif path.strip():
            self._load_model(path, f"urdf_path {path}")
        elif not topic.strip():
            from .resources import bundled_urdf

            self._load_model(str(bundled_urdf()), "bundled iiwa7")
        in_qos = _qos(p("qos.input_reliability"), p("qos.input_depth"))
        out_qos = _qos(p("qos.output_reliability"), p("qos.output_depth"))
        from diagnostic_msgs.msg import DiagnosticArray
        from hyperkin_msgs.msg import JerkBoundArray, JointJet, MotionFieldArray
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String
        from visualization_msgs.msg import MarkerArray

        self.pub_fields = self.create_publisher(MotionFieldArray, "~/motion_fields", out_qos)
        self.pub_bounds = self.create_publisher(JerkBoundArray, "~/jerk_bounds", out_qos)
        self.pub_markers = self.create_publisher(MarkerArray, "~/markers", out_qos)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.subs = []
        self.lost = Counter()  # samples the middleware dropped before we saw them (message_lost events)
        for in_topic, mtype, cb, key in ((p("joint_jet_topic"), JointJet, self._on_joint_jet, "joint_jet"),
                                         (p("joint_states_topic"), JointState, self._on_joint_state,
                                          "joint_states")):
            if in_topic:
                # JointJet raw: CDR bytes decoded with numpy (JointJetDecoder), not rclpy's conversion
                self.subs.append(self.create_subscription(mtype, in_topic, cb, in_qos, raw=key == "joint_jet",
                                                          event_callbacks=self._lost_events(key)))
                if key == "joint_jet":
                    self._jet_sub = self.subs[-1]
        if topic.strip() and not desc.strip() and not path.strip():
            latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                                 reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
            self.subs.append(self.create_subscription(String, topic, self._on_robot_description, latched))
            self.get_logger().info(f"waiting for the robot model on {topic}")
        self._cache = {k: self._p(k) for k in _CACHED}  # read per sample: no get_parameter() then
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)
        self.create_timer(p("diagnostics_period"), self._publish_diagnostics)

    # ------------------------------------------------------------------ parameters
    def _p(self, name):
        return self.get_parameter(name).value

    def _declare_parameters(self):
        def d(name, default, desc, ptype, read_only=False, **extra):
            self.declare_parameter(name, default, ParameterDescriptor(
                name=name, type=ptype, description=desc, read_only=read_only, **extra))

        S, I, D, B, SA = (ParameterType.PARAMETER_STRING, ParameterType.PARAMETER_INTEGER,
                          ParameterType.PARAMETER_DOUBLE, ParameterType.PARAMETER_BOOL,
                          ParameterType.PARAMETER_STRING_ARRAY)
        d("robot_description", "", "URDF XML string (highest precedence); changing it at run time "
          "swaps the model (a URDF that does not parse is refused)", S)
        d("urdf_path", "", "path of a URDF file (used when robot_description is empty)", S)
        d("robot_description_topic", "", "std_msgs/String topic (transient local) with the URDF, e.g. "
          "/robot_description; used when robot_description and urdf_path are empty; later "
          "messages replace the model between samples", S, read_only=True)
        d("order", 3, "derivative order n of the fields (1 velocity, 2 +acceleration, 3 +jerk, ...)", I,
          read_only=True, integer_range=[IntegerRange(from_value=1, to_value=MAX_ORDER, step=1)])
        d("joint_jet_topic", "/joint_jet", "hyperkin_msgs/JointJet input ('' disables)", S, read_only=True)
        d("joint_states_topic", "/joint_states", "sensor_msgs/JointState input, derivatives estimated "
          "('' disables)", S, read_only=True)
        self._declare_links()
        d("jerk_limit", 0.0, "global jerk limit of every link, m/s^3 (0 or inf: no limit)", D)
        d("publish_markers", True, "publish ~/markers (visualization_msgs/MarkerArray arrows)", B)
        d("marker_max_rate", 30.0, "maximum ~/markers rate in Hz (RViz needs no more; 0: one per sample)", D)
        d("marker_time_scale", 0.1, "marker arrow length = |d^j o/dt^j| * scale^j (s)", D)
        d("qos.input_reliability", "reliable", "inputs: reliable | best_effort", S, read_only=True)
        d("qos.input_depth", 100, "inputs: keep-last depth", I, read_only=True)
        d("qos.output_reliability", "reliable", "outputs: reliable | best_effort", S, read_only=True)
        d("qos.output_depth", 10, "outputs: keep-last depth", I, read_only=True)
        d("estimator.window", 15, "JointState estimator: samples in the causal polynomial fit", I,
          read_only=True)
        d("estimator.degree", 0, "JointState estimator: polynomial degree (0: same as order)", I,
          read_only=True)
        d("estimator.timeout", 0.1, "JointState estimator: a gap longer than this (s) restarts the window",
          D, read_only=True)
        d("estimator.use_velocity", True, "JointState estimator: fit the message velocities too", B,
          read_only=True)
        d("bounds.capsule_radius", 0.05, "radius (m) of the fallback capsule of links without geometry", D,
          read_only=True)
        d("max_batch", 10, "JointJet samples already queued are taken and computed together, up to "
          "this many (1: one at a time; capped at qos.output_depth)", I, read_only=True,
          integer_range=[IntegerRange(from_value=1, to_value=1000, step=1)])
        d("diagnostics_period", 1.0, "period of /diagnostics (s)", D, read_only=True)
        d("warn_throttle", 1.0, "minimum seconds between two warnings of the same reason", D)
        d("executor", "events", "events (rclpy.experimental.EventsExecutor) | single "
          "(SingleThreadedExecutor); read by main()", S, read_only=True)
        for k in ("qos.input_reliability", "qos.output_reliability"):
            if self._p(k) not in _RELIABILITY:
                raise ValueError(f"{k} must be one of {sorted(_RELIABILITY)}, got {self._p(k)!r}")
        for k in ("qos.input_depth", "qos.output_depth"):
            if self._p(k) < 1:
                raise ValueError(f"{k} must be >= 1, got {self._p(k)}")

    def _lost_events(self, key):
        try:
            from rclpy.event_handler import SubscriptionEventCallbacks
        except ImportError:  # pragma: no cover
            return None

        def on_lost(info):
            self.lost[key] += int(info.total_count_change)

        return SubscriptionEventCallbacks(message_lost=on_lost)

    def _declare_links(self):
        """``links`` as a STRING_ARRAY defaulting to [] (a bare [] would be typed BYTE_ARRAY)."""
        from rclpy.exceptions import InvalidParameterTypeException, ParameterUninitializedException
        from rclpy.parameter import Parameter

        desc = ParameterDescriptor(name="links", type=ParameterType.PARAMETER_STRING_ARRAY,
                                   description="links to publish (empty: every URDF link except the root)")
        override = self._parameter_overrides.get("links")
        if override is not None and override.type_ != Parameter.Type.STRING_ARRAY and not override.value:
            del self._parameter_overrides["links"]  # e.g. `links: []` in YAML: an empty list of any type
        try:
            self.declare_parameter("links", Parameter.Type.STRING_ARRAY, desc)
        except InvalidParameterTypeException as exc:
            raise ValueError(f"parameter links must be a list of link names: {exc}") from None
        try:
            self.get_parameter("links").value
        except ParameterUninitializedException:
            self.set_parameters([Parameter("links", Parameter.Type.STRING_ARRAY, [])])

    def _declare_link_limits(self, model):
        from rcl_interfaces.msg import ParameterDescriptor, ParameterType

        for link in model.link_names:
            name = f"jerk_limits.{link}"
            if not self.has_parameter(name):
                self.declare_parameter(name, 0.0, ParameterDescriptor(
                    name=name, type=ParameterType.PARAMETER_DOUBLE,
                    description=f"jerk limit of link {link}, m/s^3 (0: use jerk_limit; inf: no limit)"))

    def _link_limits(self, model, overrides=None):
        out = {}
        for link in model.link_names:
            name = f"jerk_limits.{link}"
            v = overrides[name] if overrides and name in overrides else self._p(name)
            if float(v) != 0.0:
                out[link] = float(v)
        return out

    def _load_model(self, source: str, label: str) -> None:
        """Load a URDF (path or XML) and swap it in; ValueError if refused (old model kept)."""
        model = KinematicModel.from_urdf(source)
        if model.dof == 0:
            raise ValueError("the URDF has no movable joints")
        self._declare_link_limits(model)
        cfg = replace(self.handler.config, jerk_limits=self._link_limits(model))
        self.handler.set_model(model, label, cfg)
        self._builder = None
        self._warm_up()
        self.get_logger().info(f"robot model from {label}: {len(model.link_names)} links, "
                               f"{model.dof} joints, root {model.root!r}")

    def _warm_up(self):
        """Run the whole pipeline once on a zero sample (not published, not counted), so the
        first real samples do not pay for first-call set-up (output templates, caches): at
        1 kHz a 100 ms hiccup would otherwise overflow the input queue."""
        h = self.handler
        if h.model is None:
            return
        try:
            accepted = h.accepted
            n, dof = h.config.order, h.model.dof
            out = h._compute(np.zeros(dof), np.zeros((n, dof)), (0, 0), False)
            h._compute_batch(np.zeros((2, dof)), np.zeros((2, n, dof)), [(0, 0), (0, 1)], False)
            h.accepted = accepted
            if isinstance(out, Output):
                from .messages import OutputBuilder, RawMarkerBuilder, RawOutputBuilder

                self._builder = OutputBuilder(out.link_names, out.frame_id)
                self._raw = RawOutputBuilder(out.link_names, out.frame_id, out.order)
                if self._raw.ok:
                    self._raw.fields(out), self._raw.bounds(out)
                self._builder.markers(out)
                self._raw_markers = RawMarkerBuilder(out.link_names, out.frame_id, out.order)
                if self._raw_markers.ok:
                    self._raw_markers.markers(out)
                if self._raw.ok and self._fast_enabled and h._plan().fused_ok:  # compile (or load) its kernels now
                    self._warm_fast()
        except Exception as exc:  # only an optimisation
            self.get_logger().warn(f"warm-up failed (harmless): {exc!r}")

    def _warm_fast(self):
        """One zero JointJet through a throw-away :class:`_FastJet` (same argument types as the real
        ones: the kernels' first call compiles or loads them, which must not happen mid-stream)."""
        from rclpy.serialization import serialize_message

        from .messages import JointJetDecoder, joint_jet

        h = self.handler
        dof, n = h.model.dof, h.config.order
        data = bytes(serialize_message(joint_jet(h.model.joint_names, 0, np.zeros(dof), np.zeros((n, dof)))))
        _FastJet(h, h._plan(), JointJetDecoder._parse(data), self._raw, np.arange(dof), ()).step(data, None)

    def _on_robot_description(self, msg):
        try:
            self._load_model(msg.data, f"topic {self._p('robot_description_topic')}")
        except Exception as exc:  # never let a published string take the node down
            self._models_refused += 1
            self.get_logger().error(f"robot_description refused, keeping the previous model: {exc}")

    def _after_set_parameters(self, params):
        for p in params:
            if p.name in _CACHED:
                self._cache[p.name] = p.value

    def _on_set_parameters(self, params):
        changes = {p.name: p.value for p in params}
        cfg = self.handler.config
        try:
            for name, v in changes.items():
                if name in ("jerk_limit",) or name.startswith("jerk_limits."):
                    if v is None or math.isnan(float(v)) or float(v) < 0:
                        raise ValueError(f"{name} must be >= 0, got {v}")
                if name == "marker_max_rate" and not float(v) >= 0:
                    raise ValueError(f"marker_max_rate must be >= 0, got {v}")
                if name == "marker_time_scale" and not float(v) > 0:
                    raise ValueError(f"marker_time_scale must be > 0, got {v}")
                if name == "warn_throttle" and not float(v) >= 0:
                    raise ValueError(f"warn_throttle must be >= 0, got {v}")
            if "jerk_limit" in changes:
                cfg = replace(cfg, jerk_limit=float(changes["jerk_limit"]))
            if "links" in changes:
                cfg = replace(cfg, links=tuple(changes["links"] or ()))
            if any(n.startswith("jerk_limits.") for n in changes) and self.handler.model is not None:
                cfg = replace(cfg, jerk_limits=self._link_limits(self.handler.model, changes))
            if "robot_description" in changes or "urdf_path" in changes:
                desc = changes.get("robot_description", self._p("robot_description"))
                path = changes.get("urdf_path", self._p("urdf_path"))
                src, label = (desc, "robot_description parameter") if desc.strip() else (path, f"urdf_path {path}")
                if src.strip():
                    model = KinematicModel.from_urdf(src)
                    if model.dof == 0:
                        raise ValueError("the URDF has no movable joints")
                    self.handler.validate_config(replace(cfg, jerk_limits={}), model)
                    self._declare_link_limits(model)
                    self.handler.set_model(model, label, replace(cfg, jerk_limits=self._link_limits(model)))
                    self._builder = None
                    self._warm_up()
                    return SetParametersResult(successful=True)
            if cfg is not self.handler.config:
                self.handler.set_config(cfg)
                self._builder = None
        except Exception as exc:
            return SetParametersResult(successful=False, reason=str(exc)[:500])
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ callbacks
    def _warn(self, rej: Rejection):
        now = time.monotonic()
        last = self._warn_last.get(rej.reason, -math.inf)
        if now - last >= self._cache["warn_throttle"]:
            self._warn_last[rej.reason] = now
            total = self.handler.rejected[rej.reason]
            text = f"rejected sample ({rej.reason}, {total} so far): {rej.detail}"
            if rej.reason == "estimator_warmup":
                self.get_logger().info(text)
            else:
                self.get_logger().warn(text)

    def _on_joint_jet(self, msg):
        """One JointJet (CDR bytes from the raw subscription, or a message object), plus whatever
        has queued up behind it (up to max_batch per callback: under a backlog the executor's
        per-callback cost is shared instead of the queue overflowing).  The steady stream goes
        through :class:`_FastJet` one sample at a time; the rest is decoded and computed as a batch."""
        if type(msg) is bytes and self._fast is not None:
            done = 0  # the fast path, one sample after the other, with what queued up meanwhile
            while self._fast is not None and self._fast_jet(msg):
                done += 1
                msg = self._take_jet() if done < self._max_batch else None
                if msg is None:
                    break
            if done:
                self.batches[min(done, 64)] += 1
            if msg is None:
                return
            # msg is for the general path, with what else has queued up
        msgs = [msg]
        while len(msgs) < self._max_batch:
            taken = self._take_jet()
            if taken is None:
                break
            msgs.append(taken)
        decode = self._jet_decoder.decode
        bad = 0
        for i, m in enumerate(msgs):
            if isinstance(m, (bytes, bytearray, memoryview)):
                d = decode(m)
                if d is None:
                    bad += 1
                    self._inputs_in_period += 1
                    self._warn(self.handler._reject("malformed", f"{len(m)} bytes that do not deserialise "
                                                                 "as a hyperkin_msgs/JointJet"))
                msgs[i] = d
        if bad:
            msgs = [m for m in msgs if m is not None]
            if not msgs:
                return
        if len(msgs) == 1:
            outs = self._process(self.handler.handle_joint_jet, msgs[0])
        else:
            outs = self._process(self.handler.handle_joint_jets, msgs, batch=True)
        if self._fast is None and self._fast_enabled and outs and isinstance(outs[-1], Output):
            self._build_fast(msgs[-1])

    def _take_jet(self):
        """The next JointJet waiting in the subscription's queue (CDR bytes), or None."""
        sub = self._jet_sub
        if sub is None:
            return None
        try:  # the drain is an optimisation only
            with sub.handle:
                taken = sub.handle.take_message(sub.msg_type, sub.raw)
        except Exception:
            return None
        return None if taken is None else taken[0]

    def _fast_jet(self, data: bytes) -> bool:
        """One JointJet through :class:`_FastJet` (outputs published, counted as the general path
        counts them); False when the sample must take the general path instead."""
        fj, h = self._fast, self.handler
        if h._state is not fj.state or h._selection is not fj.key or self._raw is not fj.raw:
            self._fast = None  # built on another model, link plan or output templates
            return False
        if self._cache["publish_markers"] and self._markers_due(time.monotonic()):
            return False  # a MarkerArray is due: the general path builds it
        t0 = time.perf_counter()
        try:
            r = fj.step(data, h._last_stamp["joint_jet"])
        except Exception as exc:  # an optimisation only: the general path from now on
            self._fast, self._fast_enabled = None, False
            self.get_logger().warn(f"JointJet fast path disabled: {exc!r}")
            return False
        if r is None:
            return False
        stamp, seq, code = r
        h.accept_jet(stamp, seq, fj.unknown)
        self._inputs_in_period += 1
        bounds, fields = fj.out[1], fj.out[0]
        try:
            self.pub_bounds.publish(bytes(bounds))  # jerk bounds first, as _publish
            self.pub_fields.publish(bytes(fields))
        except Exception as exc:  # as _process: counted, never fatal (the sample is consumed)
            h.rejected["compute_error"] += 1
            self.get_logger().error(f"internal error on a sample (counted as compute_error): {exc!r}")
            return True
        self._published += 1
        self.fast_published += 1
        if code == 2:
            self._last_over = fj.exceeded()
        self._proc_times.append(time.perf_counter() - t0)
        return True

    def _build_fast(self, msg) -> None:
        """The :class:`_FastJet` of the input layout of ``msg``, a JointJet the general path has just
        accepted and published through the raw templates (else nothing is built)."""
        from .messages import DecodedJointJet

        h, raw = self.handler, self._raw
        lay = self._jet_decoder._layout
        plan = h._plan_cache
        if (not isinstance(msg, DecodedJointJet) or lay is None or msg.name is not lay.names or raw is None
                or not raw.ok or plan is None or not plan.fused_ok or not plan.direct
                or plan.key is not h._selection or plan.state is not h._state
                or not raw.matches(plan.key[1], h._state.model.root, h.config.order)):
            return
        match = h._state.match_cache.get(lay.names)
        if match is None or isinstance(match[0], str):
            return
        try:
            self._fast = _FastJet(h, plan, lay, raw, *match)
        except Exception as exc:
            self._fast_enabled = False
            self.get_logger().warn(f"JointJet fast path not available: {exc!r}")

    def _on_joint_state(self, msg):
        self._process(self.handler.handle_joint_state, msg)

    def _process(self, fn, msg, batch=False):
        """The outcomes (Output or Rejection per sample), or None after an internal error."""
        try:
            return self._process_unguarded(fn, msg, batch)
        except Exception as exc:  # never let one sample take the node down
            self.handler.rejected["compute_error"] += 1
            try:
                self.get_logger().error(f"internal error on a sample (counted as compute_error): {exc!r}")
            except Exception:
                pass
        return None

    def _process_unguarded(self, fn, msg, batch):
        t0 = time.perf_counter()
        count = len(msg) if batch else 1
        self._inputs_in_period += count
        self.batches[min(count, 64)] += 1
        try:
            outs = fn(msg) if batch else [fn(msg)]
        except Exception as exc:  # defensive: a handler bug must not kill the node
            outs = [self.handler._reject("compute_error", f"{type(exc).__name__}: {exc}")]
        published = 0
        for out in outs:
            if isinstance(out, Rejection):
                self._warn(out)
            else:
                self._publish(out)
                published += 1
        if published:
            per = (time.perf_counter() - t0) / published
            self._proc_times.extend([per] * published)
        return outs

    def _publish(self, out):
        b, raw = self._builder, self._raw
        key = self._builders_for
        # the handler hands out the same names tuple per selection: an identity test per sample
        if (key is None or key[0] is not out.link_names or key[1] != out.frame_id or key[2] != out.order
                or b is None or raw is None):
            from .messages import OutputBuilder, RawOutputBuilder

            if b is None or not b.matches(out.link_names, out.frame_id):
                b = self._builder = OutputBuilder(out.link_names, out.frame_id)
                self._raw = None
            raw = self._raw
            if raw is None or not raw.matches(out.link_names, out.frame_id, out.order):
                raw = self._raw = RawOutputBuilder(out.link_names, out.frame_id, out.order)
            self._builders_for = (out.link_names, out.frame_id, out.order)
        # jerk bounds first (the safety signal: limit exceeded), then the fields; each publish
        # of the raw bytes costs ~75 us in the middleware here
        if raw.ok:  # CDR bytes straight from numpy (same message, ~5x cheaper than rclpy's conversion)
            self.pub_bounds.publish(raw.bounds(out))
            self.pub_fields.publish(raw.fields(out))
        else:
            fm, bm = b.fill(out)
            self.pub_bounds.publish(bm)
            self.pub_fields.publish(fm)
        if self._cache["publish_markers"]:
            now = time.monotonic()
            if self._markers_due(now):
                self._last_marker = now
                rm = self._raw_markers
                if rm is None or not rm.matches(out.link_names, out.frame_id, out.order):
                    from .messages import RawMarkerBuilder

                    rm = self._raw_markers = RawMarkerBuilder(out.link_names, out.frame_id, out.order)
                if rm.ok:  # CDR bytes: rclpy's conversion of a MarkerArray costs ~1 ms, this ~30 us
                    self.pub_markers.publish(rm.markers(out, self._cache["marker_time_scale"]))
                else:
                    self.pub_markers.publish(b.markers(out, self._cache["marker_time_scale"]))
                self.markers_published += 1
        self._published += 1
        if out.any_exceeded:
            self._last_over = [n for n, e in zip(out.link_names, out.exceeded.tolist()) if e]

    def _markers_due(self, now: float) -> bool:
        """A MarkerArray is due (marker_max_rate) and someone subscribes to ~/markers.  Lazily, as
        image_transport does: nothing is built while no one subscribes (RViz closed); the
        subscriber count is asked at most once per marker period (a check that finds no one counts
        as that period's marker)."""
        rate = self._cache["marker_max_rate"]
        if rate > 0 and now - self._last_marker < 1.0 / rate:
            return False
        if self.pub_markers.get_subscription_count():
            return True
        self._last_marker = now
        return False

    def _p_markers(self):
        return self.get_parameter("publish_markers").value

    def _publish_diagnostics(self):
        from diagnostic_msgs.msg import DiagnosticStatus

        from .messages import diagnostic_array

        now = time.monotonic()
        dt = max(now - self._period_start, 1e-9)
        rate = self._inputs_in_period / dt
        self._inputs_in_period, self._period_start = 0, now
        times = np.array(self._proc_times) * 1e3
        self._proc_times.clear()
        p50, p99 = (np.percentile(times, [50, 99]) if times.size else (0.0, 0.0))
        h = self.handler
        over, self._last_over = self._last_over, []
        values = {"input_rate_hz": f"{rate:.1f}", "processing_p50_ms": f"{p50:.3f}",
                  "processing_p99_ms": f"{p99:.3f}", "accepted": h.accepted, "published": self._published,
                  "markers_published": self.markers_published, "fast_path_published": self.fast_published,
                  "rejected": sum(h.rejected.values())}
        for reason in REASONS:
            values[f"rejected.{reason}"] = h.rejected.get(reason, 0)
        values["links_over_limit"] = ",".join(over)
        middleware = sum(self.lost.values())
        values["inputs_lost_by_middleware"] = middleware
        # losses before the node saw a sample (keep-last queue overflow in a burst, network): exact
        # from JointJet.seq gaps; estimated from stamp gaps for JointState and JointJet without seq
        lost_total = middleware + h.lost_seq
        values["inputs_lost"] = lost_total
        values["inputs_lost.joint_jet_seq"] = h.lost_seq
        values["inputs_suspected_lost.joint_jet"] = h.suspected_lost.get("joint_jet", 0)
        values["inputs_suspected_lost.joint_states"] = h.suspected_lost.get("joint_states", 0)
        values["seq_restarts"] = h.seq_restarts
        values["stream_gaps"] = h.stream_gaps
        suspected = sum(h.suspected_lost.values())
        new_loss = lost_total + suspected - self._lost_reported
        self._lost_reported = lost_total + suspected
        values["largest_batch"] = max(self.batches) if self.batches else 0
        values["unknown_joints"] = ",".join(f"{k}:{v}" for k, v in sorted(h.unknown_joints.items())[:20])
        values["model"] = h.model_source
        values["models_refused"] = self._models_refused
        values["order"] = h.config.order
        values["estimator_resets"] = h.estimator_resets
        bad = sum(v for k, v in h.rejected.items() if k != "estimator_warmup")
        if h.model is None:
            level, message = DiagnosticStatus.WARN, "no robot model yet"
        elif over:
            level, message = DiagnosticStatus.WARN, f"links over their jerk limit: {', '.join(over)}"
        elif new_loss > 0:
            level, message = DiagnosticStatus.WARN, (f"{new_loss} input samples lost (or suspected lost) "
                                                     f"in the last period; {lost_total} lost, {suspected} "
                                                     "suspected in total")
        else:
            level, message = DiagnosticStatus.OK, f"ok ({bad} samples rejected in total)"
        self.pub_diag.publish(diagnostic_array(self.get_clock().now().to_msg(), "hyperkin: motion fields",
                                               h.model_source, int.from_bytes(level, "little")
                                               if isinstance(level, bytes) else int(level),
                                               message, values))


# ====================================================================== main
def make_executor(kind: str, context=None):
    """``events`` → rclpy.experimental.EventsExecutor, ``single`` → SingleThreadedExecutor."""
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor(context=context)
    if kind == "single":
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor(context=context)
    raise ValueError(f"executor must be 'events' or 'single', got {kind!r}")


def spin_until(executor, stop: threading.Event, timeout: float = 0.1) -> None:
    """``spin_once`` loop (EventsExecutor's ``spin()`` runs no callbacks in these wheels)."""
    while not stop.is_set():
        executor.spin_once(timeout_sec=timeout)


def single_threaded_blas() -> bool:
    """Limit numpy's OpenBLAS to one thread (best effort; True if done).  The node's matrices are
    tiny: extra BLAS threads only spin beside the executor and double its CPU on 2 cores."""
    import ctypes
    import glob
    import os

    libs = glob.glob(os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "*openblas*"))
    for lib in libs:
        try:
            handle = ctypes.CDLL(lib)
        except OSError:
            continue
        for name in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                     "openblas_set_num_threads64_", "openblas_set_num_threads"):
            fn = getattr(handle, name, None)
            if fn is not None:
                fn(1)
                return True
    return False


def main(args=None) -> int:
    if os.environ.get("HYPERKIN_BLAS_THREADS", "1") == "1":
        single_threaded_blas()
    rclpy.init(args=args if args is not None else sys.argv, signal_handler_options=_no_signals())
    stop = threading.Event()

    def on_signal(signum, frame):  # our own handler: the EventsExecutor ignores SIGINT/SIGTERM
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    node = None
    code = 0
    try:
        try:
            node = HyperkinNode()
        except Exception as exc:
            print(f"hyperkin_node: refusing to start: {exc}", file=sys.stderr)
            return 1
        executor = make_executor(node.get_parameter("executor").value)
        executor.add_node(node)
        # everything allocated so far (modules, model, templates: ~170k tracked objects) is
        # long-lived: frozen, a full collection no longer walks it (a multi-ms pause otherwise)
        gc.collect()
        gc.freeze()
        node.get_logger().info(f"ready: order {node.handler.config.order}, model {node.handler.model_source}, "
                               f"executor {node.get_parameter('executor').value}")
        spin_until(executor, stop)
        executor.shutdown(timeout_sec=0.5) if hasattr(executor, "shutdown") else None
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.try_shutdown()
    return code


def _no_signals():
    from rclpy.signals import SignalHandlerOptions

    return SignalHandlerOptions.NO


if __name__ == "__main__":
    sys.exit(main())
