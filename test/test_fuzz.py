"""Property-based fuzzing of the node's input handling (hypothesis).

Generated ``hyperkin_msgs/JointJet`` and ``sensor_msgs/JointState`` messages (real
rosidl message objects) with random lengths, names (unicode, empty, duplicated,
missing, unknown), NaN / ±inf / subnormal / ±1e308 values, missing or gapped
derivative arrays, and stamps in any order (equal, backwards, zero, negative,
nanosec >= 1e9, gaps longer than the estimator timeout) are fed

* to :class:`hyperkin_ros.node.InputHandler` directly (fast; every accepted
  output is also turned into the published messages with ``OutputBuilder``),
* to a real :class:`HyperkinNode`'s subscription callbacks with its publishers
  replaced by recorders (one output per topic per accepted sample), and
* for a small sample, over real DDS.

Invariants, checked against an independent oracle that models the message
contract of issue 4 (which reasons apply to a message, the stamp rules, the
estimator's warm-up/reset window):

1. no exception escapes;
2. every output (handler arrays and every float of the built messages) is finite;
3. a valid message yields exactly one output (per topic, at node level); a JointState naming a
   part of the model's joints is merged (``merge_oracle.MergeOracle``): it yields one result
   per instant it closes (none, one or two), each with an outcome the merge rule allows;
4. an invalid one yields none, and exactly one rejection counted under a named
   reason (a key of ``REASONS``) that truly applies to it.

Size of the run: ``HYPERKIN_FUZZ_EXAMPLES`` = number of fuzzed messages ("cases")
for the handler test (default 12 000 in CI, well under 60 s; use >= 100 000 for
the long run, e.g. ``HYPERKIN_FUZZ_EXAMPLES=100000 scripts/env.sh python -m
pytest test/test_fuzz.py -q -s``).  The counts are printed with ``-s``.
"""

from __future__ import annotations

import math
import os
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("ROS_DOMAIN_ID", str(110 + os.getpid() % 100))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

rclpy = pytest.importorskip("rclpy")
from builtin_interfaces.msg import Time  # noqa: E402
from hyperkin_msgs.msg import JerkBoundArray, JointJet, MotionFieldArray  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from visualization_msgs.msg import MarkerArray  # noqa: E402

from hyperkin_ros.estimator import min_samples  # noqa: E402
from hyperkin_ros.kinematics import KinematicModel  # noqa: E402
from hyperkin_ros.messages import OutputBuilder, f64  # noqa: E402
from hyperkin_ros.node import (  # noqa: E402
    MAX_JOINT_NAMES,
    REASONS,
    HandlerConfig,
    InputHandler,
    Output,
    Rejection,
)
from hyperkin_ros.resources import bundled_urdf  # noqa: E402
from merge_oracle import MergeOracle  # noqa: E402

URDF = Path(__file__).parent / "urdf"
MODELS = {
    "iiwa": KinematicModel.from_urdf(str(bundled_urdf())),
    "prismatic": KinematicModel.from_urdf(URDF / "prismatic_rpy.urdf"),
}

CASES = int(os.environ.get("HYPERKIN_FUZZ_EXAMPLES", "12000"))
MSGS_PER_EXAMPLE = 8  # every example is a stream of this many messages into a fresh handler
STATS = {
    "handler_cases": 0,
    "handler_accepted": 0,
    "handler_rejected": 0,
    "node_cases": 0,
    "dds_cases": 0,
    "steady_reader_cases": 0,
    "reasons": {},
}

SPECIAL = [math.nan, -math.nan, math.inf, -math.inf]
HUGE = [1e308, -1e308, 1.7976931348623157e308, 1e200, -1e155]
TINY = [5e-324, -5e-324, 2.2250738585072014e-308, 1e-310, 0.0, -0.0]
HUGE_ABS = (
    1e100  # a message with a used value above this may overflow the fields (non_finite_output)
)


# ============================================================================ generation
def _stamp_strategy():
    """(mode, a, b): how the next stamp relates to the previous one."""
    return _STAMPS


_STAMPS = st.one_of(
    st.tuples(st.just("step"), st.integers(1, 2_000_000), st.just(0)),  # 1 ns .. 2 ms
    st.tuples(
        st.just("step"), st.integers(2_000_000, 400_000_000), st.just(0)
    ),  # up to 0.4 s (gaps)
    st.tuples(st.just("same"), st.just(0), st.just(0)),
    st.tuples(st.just("back"), st.integers(1, 10**9), st.just(0)),
    st.tuples(st.just("zero"), st.just(0), st.just(0)),
    st.tuples(st.just("abs"), st.integers(-(2**31), 2**31 - 1), st.integers(0, 2**32 - 1)),
)


def _apply_stamp(prev_ns: int, mode) -> tuple[int, int, int]:
    """(sec, nanosec, new prev_ns) within the int32/uint32 ranges of builtin_interfaces/Time."""
    kind, a, b = mode
    if kind == "abs":
        sec, nsec = a, b
        ns = sec * 10**9 + min(nsec, 10**9 - 1)
        return sec, nsec, ns
    ns = {"step": prev_ns + a, "same": prev_ns, "back": prev_ns - a, "zero": 0}[kind]
    ns = max(min(ns, (2**31 - 1) * 10**9), -(2**31) * 10**9)
    sec, nsec = divmod(ns, 10**9)
    return sec, nsec, ns


# strange names (unicode, empty, whitespace, NUL, near-misses of real joint names); hypothesis
# adds arbitrary text on top
NAME_POOL = [
    "",
    " ",
    "gripper_finger",
    "iiwa_joint_1 ",
    "IIWA_JOINT_1",
    "j1_rev\x00",
    "ĵ1_rev",
    "😀",
    "名前",
    "\u202eiiwa_joint_2",
    "a" * 300,
    "\t",
    "iiwa_joint_",
    "j2_prism\n",
]
_text_name = st.text(max_size=10)
_value = st.one_of(st.sampled_from(SPECIAL), st.sampled_from(HUGE), st.sampled_from(TINY))
_corruptions = st.lists(st.tuples(st.integers(0, 4), st.integers(0, 10**6), _value), max_size=3)


def _names(draw, rng, model, mode):
    """Joint names: the model's (any order) with mutations, or something unrelated."""
    base = [model.joint_names[i] for i in rng.permutation(model.dof)]
    extra = [
        NAME_POOL[i]
        for i in rng.choice(len(NAME_POOL), size=int(rng.integers(1, 4)), replace=False)
    ]
    if mode == "extra_text":
        extra.append(draw(_text_name))
    if mode == "empty":
        return []
    if mode == "split":  # one of two halves of the joints (merged with the other half's messages)
        half = (model.dof + 1) // 2
        part = list(model.joint_names[:half] if rng.random() < 0.5 else model.joint_names[half:])
        return [part[i] for i in rng.permutation(len(part))] + extra[: int(rng.integers(0, 2))]
    if mode == "random":
        return extra
    if mode in ("extra", "extra_text"):
        for name in extra:
            base.insert(int(rng.integers(0, len(base) + 1)), name)
    elif mode == "drop":
        del base[int(rng.integers(0, len(base)))]
    elif mode == "dup":
        pick = base + ["gripper"]
        name = pick[int(rng.integers(0, len(pick)))]
        base.insert(int(rng.integers(0, len(base) + 1)), name)
        if name == "gripper":
            base.append(name)
    return base


NAME_MODES = ["ok", "extra", "extra_text", "drop", "dup", "random", "empty"]
LENGTH_MODES = ["ok", "minus", "plus", "zero", "random"]


def _length(rng, k, mode):
    return {
        "ok": k,
        "minus": max(k - 1, 0),
        "plus": k + 1,
        "zero": 0,
        "random": int(rng.integers(0, 2 * k + 3)),
    }[mode]


@st.composite
def message(draw, kind, model, order):
    """One JointJet / JointState: clean (half the time) or with a few mutations; numbers from a
    hypothesis-drawn numpy seed, special values placed by hypothesis (so they shrink)."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    clean = draw(st.booleans())
    if clean:  # valid names, in any order, sometimes with unknown extra joints or split in two
        u = rng.random()
        name_mode = "split" if kind == "state" and u < 0.3 else "extra" if u < 0.5 else "ok"
    else:
        name_mode = draw(st.sampled_from(NAME_MODES))
    names = _names(draw, rng, model, name_mode)
    k = len(names)
    len_mode = "ok" if clean else draw(st.sampled_from(LENGTH_MODES * 3 + ["ok"] * 6))
    if kind == "jet":
        given = (
            order
            if clean
            else draw(
                st.sampled_from(
                    [order] * 4
                    + [max(order - 1, 0), order + 1, order + 2, 0, int(rng.integers(0, 7))]
                )
            )
        )
        lens = (
            [_length(rng, k, len_mode)]
            + [k if j < given else 0 for j in range(3)]
            + [max(given - 3, 0) * k]
        )
        if (
            not clean and draw(st.integers(0, 4)) == 0
        ):  # structural mutation of one derivative array
            i = draw(st.integers(1, 4))
            lens[i] = draw(st.sampled_from([0, max(lens[i] - 1, 0), lens[i] + 1, k]))
    else:
        lens = [
            _length(rng, k, len_mode),
            k if rng.random() < 0.6 else 0,
            int(rng.choice([0, k, 3])),
        ]
        if not clean and draw(st.integers(0, 4)) == 0:
            lens[1] = _length(rng, k, draw(st.sampled_from(LENGTH_MODES)))
    arrays = [rng.uniform(-3, 3, size=n) for n in lens]
    if rng.random() < 0.3:  # large but sane magnitudes
        arrays = [x * 10.0 ** rng.integers(0, 4) for x in arrays]
    edits = (
        draw(_corruptions)
        if not clean
        else [
            (ai, sel, v)
            for ai, sel, v in draw(
                st.lists(
                    st.tuples(st.integers(0, 4), st.integers(0, 10**6), st.sampled_from(TINY)),
                    max_size=2,
                )
            )
        ]
    )
    for ai, sel, v in edits:
        if ai < len(arrays) and arrays[ai].size:
            arrays[ai][sel % arrays[ai].size] = v
    if kind == "jet":
        msg = JointJet()
        msg.position, msg.velocity, msg.acceleration, msg.jerk, msg.higher = (
            f64(x) for x in arrays
        )
    else:
        msg = JointState()
        msg.position, msg.velocity, msg.effort = (f64(x) for x in arrays)
    msg.name = names
    msg.header.frame_id = NAME_POOL[int(rng.integers(0, len(NAME_POOL)))]
    return msg, clean


@st.composite
def stream(draw, with_jet=True, with_state=True, length=MSGS_PER_EXAMPLE, fixed=None):
    """(model key, HandlerConfig, [(kind, message)]): one stream into a fresh handler."""
    if fixed is not None:
        model_key, cfg = fixed
        order = cfg.order
    else:
        model_key = draw(st.sampled_from(sorted(MODELS)))
        order = draw(st.sampled_from([1, 2, 3, 3, 3, 4, 5]))
        degree = draw(st.sampled_from([0, 0, 0, 1, 2, 3]))
        cfg = HandlerConfig(
            order=order,
            estimator_window=draw(st.integers(max(degree, order) + 1, 8)),
            estimator_degree=degree,
            estimator_timeout=draw(st.sampled_from([0.01, 0.1])),
            estimator_use_velocity=draw(st.booleans()),
            jerk_limit=draw(st.sampled_from([0.0, 1.0, math.inf])),
        )
    model = MODELS[model_key]
    kinds = [k for k, on in (("jet", with_jet), ("state", with_state)) if on]
    msgs = []
    prev = draw(st.integers(0, 2_000_000_000)) * 10**9
    for _ in range(length):
        kind = draw(st.sampled_from(kinds))
        msg, clean = draw(message(kind, model, order))
        mode = (
            ("step", draw(st.integers(100_000, 3_000_000)), 0)
            if clean
            else draw(_stamp_strategy())
        )
        if clean and kind == "state" and draw(st.integers(0, 2)) == 0:
            mode = ("same", 0, 0)  # (joint groups published together share a stamp)
        sec, nsec, prev = _apply_stamp(prev, mode)
        msg.header.stamp = Time(sec=sec, nanosec=nsec)
        msgs.append((kind, msg))
    return model_key, cfg, msgs


# ============================================================================ oracle
def _arr(x) -> np.ndarray:
    return np.frombuffer(x, dtype=np.float64) if len(x) else np.zeros(0)


class Oracle:
    """Independent model of the contract: which reasons apply; stamps; the estimator window;
    JointStates naming a part of the model's joints are merged (:class:`MergeOracle`, from the
    first one on: then every JointState goes through the merger)."""

    def __init__(self, model: KinematicModel, cfg: HandlerConfig):
        self.model, self.cfg = model, cfg
        self.merge: MergeOracle | None = None
        self.present: list = []  # model columns the last message names
        self.last = {"jet": None, "state": None}
        self.win_n, self.win_last, self.win_dq, self.win_huge = 0, None, True, 0
        self.degree = cfg.estimator_degree or cfg.order
        self.timeout_ns = int(round(cfg.estimator_timeout * 1e9))

    def _names(self, msg, reasons, kind):
        names = list(msg.name)
        if not names:
            reasons.add("empty")
            return None
        if len(names) > MAX_JOINT_NAMES:
            reasons.add("too_many_joints")
            return None
        if len(set(names)) != len(names):
            reasons.add("duplicate_joint")
        self.present = [c for c, j in enumerate(self.model.joint_names) if j in names]
        if not self.present or (kind == "jet" and len(self.present) < self.model.dof):
            reasons.add("missing_joint")  # (a JointState with a part of them is merged)
        return names

    def _time_jump(self, stamp, last) -> bool:
        """A stamp more than time_jump_reset before the stream's last accepted one: both streams'
        last stamps and the estimator window restart (the handler's time jump)."""
        if stamp is None or last is None:
            return False
        back = (last[0] - stamp[0]) + (last[1] - stamp[1]) * 1e-9
        if back <= self.cfg.time_jump_reset:
            return False
        self._restart()
        return True

    def _restart(self):
        self.last = {"jet": None, "state": None}
        self.win_n, self.win_huge = 0, 0
        if self.merge is not None:
            self.merge.reset()

    @staticmethod
    def _stamp(msg, reasons):
        s = msg.header.stamp
        if not 0 <= s.nanosec < 10**9:
            reasons.add("bad_stamp")
            return None
        return (s.sec, s.nanosec)

    def expect(self, kind, msg):
        """(reasons, outcome): reasons non-empty → must be rejected with one of them; else outcome
        is a set of allowed results among {"accept", "estimator_warmup", "non_finite_output"}."""
        reasons: set[str] = set()
        names = self._names(msg, reasons, kind)
        stamp = self._stamp(msg, reasons)
        if names is None:
            return reasons, None
        k = len(names)
        pos = _arr(msg.position)
        n = self.cfg.order
        huge = False
        if kind == "jet":
            rows = [_arr(msg.velocity), _arr(msg.acceleration), _arr(msg.jerk)]
            higher = _arr(msg.higher)
            ok = pos.size == k
            sizes = [r.size for r in rows]
            given = 0
            while given < 3 and sizes[given]:
                given += 1
            if (
                any(s != k for s in sizes[:given])
                or any(sizes[given:])
                or (higher.size and given < 3)
                or higher.size % k
            ):
                ok = False
            if not ok:
                reasons.add("length_mismatch")
            elif given + higher.size // k < n:
                reasons.add("missing_derivatives")
            else:
                used = np.concatenate([pos] + rows[: min(n, 3)] + [higher[: max(n - 3, 0) * k]])
                if not np.isfinite(used).all():
                    reasons.add("non_finite")
                huge = bool(np.any(np.abs(used[np.isfinite(used)]) > HUGE_ABS))
            if not reasons and self._time_jump(stamp, self.last["jet"]):
                pass  # a jump back: the stream state restarts, the sample is taken
            elif stamp is not None and self.last["jet"] is not None and stamp < self.last["jet"]:
                reasons.add("stamp_backwards")
            if reasons:
                return reasons, None
            return reasons, {"accept", "non_finite_output"} if huge else {"accept"}
        vel = _arr(msg.velocity)
        if pos.size != k or vel.size not in (0, k):
            reasons.add("length_mismatch")
        elif not ({"duplicate_joint", "missing_joint"} & reasons):
            cols = [names.index(self.model.joint_names[c]) for c in self.present]
            used = np.concatenate([pos[cols], vel[cols] if vel.size else np.zeros(0)])
            if not np.isfinite(used).all():
                reasons.add("non_finite")
            huge = bool(np.any(np.abs(used[np.isfinite(used)]) > HUGE_ABS))
            if len(cols) < self.model.dof and self.merge is None and reasons <= {"non_finite"}:
                self.merge = MergeOracle(self.model.dof, self.cfg)  # (made before that check)
                if self.last["state"] is not None:  # it takes over the single-message window
                    s = self.last["state"]
                    self.merge.adopt(
                        self.win_n,
                        self.win_dq,
                        self.win_huge,
                        s[0] * 10**9 + s[1],
                        self.timeout_ns,
                    )
        if self.merge is not None and not ({"duplicate_joint", "missing_joint"} & reasons):
            return self._merged(reasons, stamp, vel, huge)
        if not reasons and self._time_jump(stamp, self.last["state"]):
            pass  # a jump back: the stream state restarts, the sample is taken
        elif stamp is not None and self.last["state"] is not None and stamp <= self.last["state"]:
            reasons.add("stamp_backwards")
        if reasons:
            return reasons, None
        # the sample enters the estimator window
        ns = stamp[0] * 10**9 + stamp[1]
        use_dq = self.cfg.estimator_use_velocity and vel.size > 0
        if self.win_n and ns - self.win_last > self.timeout_ns:
            self.win_n = 0
        if self.win_n and use_dq != self.win_dq:
            self.win_n = 0
        if self.win_n == 0:
            self.win_dq = use_dq
            self.win_huge = 0
        self.win_n = min(self.win_n + 1, self.cfg.estimator_window)
        self.win_last = ns
        self.last["state"] = stamp
        # a huge sample can overflow the fit for as long as it stays in the window (W samples)
        self.win_huge = self.cfg.estimator_window if huge else max(self.win_huge - 1, 0)
        if self.win_n < min_samples(self.degree, self.win_dq):
            return reasons, {"estimator_warmup"}
        return reasons, {"accept", "non_finite_output"} if self.win_huge else {"accept"}

    def _merged(self, reasons, stamp, vel, huge):
        """A JointState through the merger: (reasons, None) or (set(), [(stamp, outcomes)])."""
        if reasons:
            return reasons, None
        m, t = self.merge, stamp[0] * 10**9 + stamp[1]
        if m.newest is not None and (m.newest - t) * 1e-9 > self.cfg.time_jump_reset:
            self._restart()  # a time jump back from the newest stamp of any group
        if m.backwards(self.present, t):
            return {"stamp_backwards"}, None
        use_dq = self.cfg.estimator_use_velocity and vel.size > 0
        return set(), m.add(self.present, t, use_dq, huge)

    def expect_all(self, kind, msg):
        """[(reasons, outcome, stamp)]: one entry per result the message gives (JointJet: one;
        merged JointStates: one per instant it closes, maybe none), as for :meth:`expect`."""
        reasons, outcome = self.expect(kind, msg)
        if reasons or not isinstance(outcome, list):
            s = msg.header.stamp
            return [(reasons, outcome, (s.sec, s.nanosec))]
        return [(set(), outs, divmod(t, 10**9)) for t, outs in outcome]

    def observed(self, kind, msg, accepted: bool, reason, handler):
        if accepted and kind == "jet":
            s = msg.header.stamp
            self.last["jet"] = (s.sec, s.nanosec)
        if self.merge is not None:
            self.merge.sync(handler)
            return
        if not accepted and reason == "non_finite_output" and kind == "state":
            est = handler._estimator  # the estimator resets itself after an overflow of its fit
            # (a reset by a time jump keeps the object: its count is 0 then too)
            self.win_n = 0 if est is None else est.count
            if self.win_n == 0:
                self.win_huge = 0


# ============================================================================ checks
def _all_finite_msg(fm, bm, markers):
    vals = []
    for lm in fm.links:
        vals += list(lm.phi) + list(lm.a)
        for v in (
            lm.linear_velocity,
            lm.linear_acceleration,
            lm.linear_jerk,
            lm.angular_velocity,
            lm.angular_acceleration,
        ):
            vals += [v.x, v.y, v.z]
    for jb in bm.links:
        vals += [
            jb.max_jerk,
            jb.limit,
            jb.margin,
            jb.max_speed,
            jb.max_acceleration,
            jb.point.x,
            jb.point.y,
            jb.point.z,
        ]
    if markers is not None:
        for m in markers.markers:
            vals += [c for p in m.points for c in (p.x, p.y, p.z)]
    return bool(np.isfinite(np.asarray(vals, dtype=float)).all())


def check_output(out: Output, kind, stamp, cfg: HandlerConfig, model: KinematicModel):
    arrays = [
        out.phi,
        out.a,
        out.origin,
        out.pose_origin,
        out.angular_velocity,
        out.max_jerk,
        out.point,
        out.limit,
        out.max_speed,
        out.max_acceleration,
        out.q,
        out.derivatives,
    ]
    if out.angular_acceleration is not None:
        arrays.append(out.angular_acceleration)
    for a in arrays:
        assert np.isfinite(a).all(), "non-finite number in an accepted output"
    assert not np.isnan(out.margin).any()
    assert (out.stamp_sec, out.stamp_nanosec) == stamp
    assert out.order == cfg.order and out.estimated == (kind == "state")
    assert out.frame_id == model.root and out.link_names == tuple(model.link_names[1:])
    b = OutputBuilder(out.link_names, out.frame_id)
    fm, bm = b.fill(out)
    assert _all_finite_msg(fm, bm, b.markers(out, 0.1)), "non-finite number in a published message"


def run_stream(model_key, cfg, msgs, stats_key="handler"):
    model = MODELS[model_key]
    h = InputHandler(model, cfg)
    oracle = Oracle(model, cfg)
    for kind, msg in msgs:
        expected = oracle.expect_all(kind, msg)
        before_rej, before_acc = sum(h.rejected.values()), h.accepted
        results = (  # must not raise
            [h.handle_joint_jet(msg)] if kind == "jet" else h.handle_joint_state_merged(msg)
        )
        n_acc = sum(isinstance(r, Output) for r in results)
        last = results[-1] if results else None
        oracle.observed(kind, msg, isinstance(last, Output), getattr(last, "reason", None), h)
        STATS[f"{stats_key}_cases"] += 1
        assert len(results) == len(expected), (kind, results, expected)
        assert h.accepted == before_acc + n_acc
        assert sum(h.rejected.values()) == before_rej + len(results) - n_acc
        for result, (reasons, outcome, stamp) in zip(results, expected):
            if isinstance(result, Output):
                STATS[f"{stats_key}_accepted"] = STATS.get(f"{stats_key}_accepted", 0) + 1
                assert not reasons and "accept" in outcome, (kind, reasons, outcome)
                check_output(result, kind, stamp, cfg, model)
                continue
            assert isinstance(result, Rejection), type(result)
            STATS[f"{stats_key}_rejected"] = STATS.get(f"{stats_key}_rejected", 0) + 1
            STATS["reasons"][result.reason] = STATS["reasons"].get(result.reason, 0) + 1
            assert result.reason in REASONS and isinstance(result.detail, str) and result.detail
            if reasons:
                assert result.reason in reasons, (kind, result, reasons)
            else:
                assert result.reason in outcome and result.reason != "accept", (
                    kind,
                    result,
                    outcome,
                )
    assert h.rejected["compute_error"] == 0
    return h


NODE_SETTINGS = dict(
    deadline=None,
    database=None,
    derandomize=True,  # the node-level fuzz tests
    suppress_health_check=[
        HealthCheck.too_slow,
        HealthCheck.data_too_large,
        HealthCheck.function_scoped_fixture,
    ],
)
PROFILE = settings(
    max_examples=max(1, -(-CASES // MSGS_PER_EXAMPLE)),
    deadline=None,
    database=None,
    derandomize="HYPERKIN_FUZZ_EXAMPLES" not in os.environ,
    suppress_health_check=[
        HealthCheck.too_slow,
        HealthCheck.data_too_large,
        HealthCheck.filter_too_much,
    ],
)


# ============================================================================ handler
@PROFILE
@given(stream())
def test_fuzz_handler(case):
    run_stream(*case)


def test_fuzz_case_count():
    """The handler fuzz above ran at least the configured number of cases (>= 10^4 in CI)."""
    if STATS["handler_cases"] == 0:  # run on its own (-k): run the fuzz here
        test_fuzz_handler()
    print(f"\nfuzz: {STATS}")
    assert STATS["handler_cases"] >= min(CASES, 10_000)
    # both paths were exercised substantially
    assert STATS["handler_accepted"] >= 0.1 * STATS["handler_cases"]
    assert STATS["handler_rejected"] >= 0.2 * STATS["handler_cases"]
    for reason in (
        "empty",
        "length_mismatch",
        "missing_derivatives",
        "non_finite",
        "missing_joint",
        "duplicate_joint",
        "bad_stamp",
        "stamp_backwards",
        "estimator_warmup",
    ):
        assert STATS["reasons"].get(reason, 0) > 0, reason


def test_too_many_names_and_long_names_bounded():
    """> MAX_JOINT_NAMES names: refused by count, fast; megabyte-long names: bounded work."""
    model = MODELS["iiwa"]
    h = InputHandler(model, HandlerConfig(order=1))
    msg = JointJet()
    msg.name = [f"j{i}" for i in range(MAX_JOINT_NAMES + 1)]
    msg.position = f64(np.zeros(MAX_JOINT_NAMES + 1))
    t0 = time.perf_counter()
    r = h.handle_joint_jet(msg)
    assert isinstance(r, Rejection) and r.reason == "too_many_joints"
    msg = JointJet()
    msg.name = list(model.joint_names) + ["x" * 1_000_000, "é" * 500_000]
    msg.position, msg.velocity = f64(np.zeros(9)), f64(np.ones(9))
    assert isinstance(h.handle_joint_jet(msg), Output)
    assert time.perf_counter() - t0 < 1.0


def test_unknown_name_bookkeeping_is_bounded():
    """A publisher sending ever-new unknown joint names (or ever-new name lists) must not grow
    the handler's memory without bound (diagnostic counters and the name-match cache)."""
    import tracemalloc

    model = MODELS["iiwa"]
    h = InputHandler(model, HandlerConfig(order=1))
    base = list(model.joint_names)
    q, dq = f64(np.zeros(len(base) + 50)), f64(np.ones(len(base) + 50))

    def msg(i):
        m = JointJet()
        m.name = base + [f"stranger_{i}_{j}_" + "y" * 200 for j in range(50)]
        m.position, m.velocity = q, dq
        m.header.stamp = Time(sec=1, nanosec=i)
        return m

    for i in range(200):  # warm up: fill the caches to their steady state
        assert isinstance(h.handle_joint_jet(msg(i)), Output)
    tracemalloc.start()
    try:
        start = tracemalloc.get_traced_memory()[0]
        for i in range(200, 2200):
            assert isinstance(h.handle_joint_jet(msg(i)), Output)
        grown = tracemalloc.get_traced_memory()[0] - start
    finally:
        tracemalloc.stop()
    assert h.accepted == 2200
    # 2000 messages × 50 new names × ~250 B = 25 MB if every name were kept
    assert grown < 2_000_000, f"handler memory grew by {grown / 1e6:.1f} MB over 2000 messages"
    assert len(h.unknown_joints) <= 1000


# ============================================================================ node (callbacks)
class Recorder:
    """Stands in for an rclpy publisher: records what the node publishes."""

    def __init__(self, msg_type):
        self.msg_type, self.count, self.last = msg_type, 0, None

    def publish(self, msg):
        if isinstance(
            msg, (bytes, bytearray, memoryview)
        ):  # publish(serialised bytes) is allowed too
            from rclpy.serialization import deserialize_message

            msg = deserialize_message(bytes(msg), self.msg_type)
        self.count += 1
        self.last = msg

    def get_subscription_count(self):
        return 1


def node_step(node, oracle, kind, msg, send):
    """Feed one message through ``send(kind, msg, n)`` (callback or DDS; ``n`` results expected)
    and check the outcomes by the node's counters; returns (accepted count, stamp of the last
    accepted one or None)."""
    h = node.handler
    expected = oracle.expect_all(kind, msg)
    before = dict(h.rejected)
    acc0 = h.accepted
    send(kind, msg, len(expected))
    assert h.rejected["compute_error"] == 0, "an exception was caught by the node's guard"
    grew = Counter({r: v - before.get(r, 0) for r, v in h.rejected.items()})
    grew = +grew
    accepted = h.accepted - acc0
    assert accepted + sum(grew.values()) == len(expected), (accepted, grew, expected)
    last_ok = None
    for reasons, outcome, stamp in expected:  # each result's reason allowed by some slot
        if not reasons and "accept" in outcome:
            last_ok = stamp
    allowed = set().union(*[r or o for r, o, _ in expected]) if expected else set()
    assert set(grew) <= allowed, (kind, grew, expected)
    if accepted:
        assert any(not r and "accept" in o for r, o, _ in expected), (kind, expected)
    if len(expected) == 1:  # one result: exactly its slot
        reasons, outcome, _ = expected[0]
        reason = next(iter(grew)) if grew else None
        if reasons:
            assert reason in reasons, (kind, reason, reasons)
        else:
            assert (reason or "accept") in outcome, (kind, reason, outcome)
    last = "accept" if accepted else (next(iter(grew)) if grew else None)
    oracle.observed(kind, msg, last == "accept", None if last == "accept" else last, h)
    return accepted, (last_ok if accepted else None)


def _node_cfg(node, cfg):
    from dataclasses import replace

    return replace(
        cfg, jerk_limit=node.handler.config.jerk_limit, jerk_limits=node.handler.config.jerk_limits
    )


def _recorded_node(context, namespace, model_key, order, **params):
    """A HyperkinNode on MODELS[model_key] at ``order`` (warnings throttled away), its publishers
    replaced by recorders; ``params``: more parameter overrides."""
    from rclpy.parameter import Parameter

    from hyperkin_ros.node import HyperkinNode

    params = {"use_bundled_model": True, "order": order, "warn_throttle": 3600.0, **params}
    if model_key != "iiwa":
        params["urdf_path"] = str(URDF / "prismatic_rpy.urdf")
    node = HyperkinNode(
        context=context,
        namespace=namespace,
        parameter_overrides=[Parameter(k, value=v) for k, v in params.items()],
    )
    node.pub_fields = Recorder(MotionFieldArray)
    node.pub_bounds = Recorder(JerkBoundArray)
    node.pub_markers = Recorder(MarkerArray)
    return node


@pytest.fixture(scope="module")
def nodes(context):
    """One HyperkinNode per (model, order), publishers replaced by recorders."""
    made = {}

    def get(model_key, order):
        key = (model_key, order)
        if key not in made:  # markers: one per sample, not throttled
            made[key] = _recorded_node(
                context,
                f"/fuzz_{model_key}_{order}",
                model_key,
                order,
                joint_jet_topic="fz_jet",
                joint_states_topic="fz_js",
                marker_max_rate=0.0,
            )
        return made[key]

    yield get
    for node in made.values():
        node.destroy_node()


@settings(max_examples=150, **NODE_SETTINGS)
@given(case=stream())
def test_fuzz_node_callbacks(nodes, case):
    """Through the node's subscription callbacks: one publish on each of the three output
    topics per accepted sample, none for a rejected one, every published number finite."""
    model_key, cfg, msgs = case
    node = nodes(model_key, cfg.order)
    model = MODELS[model_key]
    cfg = _node_cfg(node, cfg)
    node.handler = InputHandler(model, cfg, source=node.handler.model_source)  # fresh stream state
    oracle = Oracle(model, cfg)
    pubs = (node.pub_fields, node.pub_bounds, node.pub_markers)

    def send(kind, msg, _n):
        (node._on_joint_jet if kind == "jet" else node._on_joint_state)(msg)

    for kind, msg in msgs:
        counts = [p.count for p in pubs]
        accepted, stamp = node_step(node, oracle, kind, msg, send)
        STATS["node_cases"] += 1
        assert [p.count - c for p, c in zip(pubs, counts)] == [accepted] * 3
        if accepted:
            assert _all_finite_msg(*(p.last for p in pubs))
            for p in (node.pub_fields, node.pub_bounds):
                assert (p.last.header.stamp.sec, p.last.header.stamp.nanosec) == stamp


# ====================================================================== the steady JointJet stream
@st.composite
def layout_stream(draw, length=24):
    """(model key, order, [CDR bytes]): JointJets that mostly share one layout (names, lengths,
    frame id) — what the node's steady-stream reader takes — with fuzzed values and stamps, and
    now and then
    another layout. The first two are clean, so that the reader is built and used."""
    from rclpy.serialization import serialize_message

    model_key = draw(st.sampled_from(sorted(MODELS)))
    order = draw(st.sampled_from([1, 2, 3, 3, 4, 5]))
    model = MODELS[model_key]
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    names = [model.joint_names[i] for i in rng.permutation(model.dof)]
    if draw(st.booleans()):
        names.insert(int(rng.integers(0, len(names) + 1)), "gripper")
    frame = NAME_POOL[int(rng.integers(0, len(NAME_POOL)))]
    prev = draw(st.integers(0, 2_000_000_000)) * 10**9
    out = []
    for i in range(length):
        layout = names
        if (
            i >= 2 and draw(st.integers(0, 11)) == 0
        ):  # another layout: a name more or less, swapped
            layout = draw(st.sampled_from([names + ["extra"], names[:-1], names[::-1]]))
        k = len(layout)
        arrays = [rng.uniform(-3, 3, k) for _ in range(1 + min(order, 3))]
        arrays += [np.zeros(0)] * (3 - min(order, 3)) + [rng.uniform(-3, 3, max(order - 3, 0) * k)]
        if rng.random() < 0.3:
            arrays = [x * 10.0 ** rng.integers(0, 4) for x in arrays]
        if i >= 2:
            for ai, at, v in draw(
                st.lists(st.tuples(st.integers(0, 4), st.integers(0, 10**6), _value), max_size=2)
            ):
                if arrays[ai].size and draw(st.integers(0, 3)) == 0:
                    arrays[ai][at % arrays[ai].size] = v
        msg = JointJet()
        msg.position, msg.velocity, msg.acceleration, msg.jerk, msg.higher = (
            f64(x) for x in arrays
        )
        msg.name = layout
        msg.header.frame_id = frame
        msg.seq = i + 1 if draw(st.integers(0, 7)) else int(draw(st.integers(0, 40)))
        mode = (
            ("step", 1_000_000, 0)
            if i < 2
            else draw(
                st.one_of(
                    st.tuples(st.just("step"), st.integers(100_000, 3_000_000), st.just(0)),
                    _stamp_strategy(),
                )
            )
        )
        sec, nsec, prev = _apply_stamp(prev, mode)
        msg.header.stamp = Time(sec=sec, nanosec=nsec)
        out.append(bytes(serialize_message(msg)))
    return model_key, order, out


@pytest.fixture(scope="module")
def node_pairs(context):
    """Per (model, order) two HyperkinNodes, with and without the steady-stream reader (markers
    off), publishers replaced by recorders."""
    made = {}

    def get(model_key, order):
        key = (model_key, order)
        if key not in made:
            pair = []
            for fast in (True, False):
                node = _recorded_node(
                    context,
                    f"/fp_{model_key}_{order}_{int(fast)}",
                    model_key,
                    order,
                    joint_jet_topic="fp_jet",
                    joint_states_topic="",
                    publish_markers=False,
                    jerk_limit=2.0,
                    # (no /diagnostics: it resets last_over when a node's period is due)
                    diagnostics_period=3600.0,
                )
                node.use_steady_reader = fast
                pair.append(node)
            made[key] = pair
        return made[key]

    yield get
    for pair in made.values():
        for node in pair:
            node.destroy_node()


@settings(max_examples=120, **NODE_SETTINGS)
@given(case=layout_stream())
def test_fuzz_steady_reader_equals_general_checks(node_pairs, case):
    """The same CDR stream into a node with the steady-stream reader and one without: after every
    message the same outcome (accepted, or rejected under the same reason), the same published
    messages and the same loss and unknown-name accounting; and the reader really took part."""
    from hyperkin_ros.node.jet_input import JointJetDecoder

    model_key, order, msgs = case
    fast, general = node_pairs(model_key, order)
    for node in (fast, general):  # fresh stream state
        node.handler = InputHandler(
            MODELS[model_key], node.handler.config, source=node.handler.model_source
        )
        node._reader, node._decoder = None, JointJetDecoder()
    used = fast.steady_samples
    for data in msgs:
        fast._on_joint_jet(data)
        general._on_joint_jet(data)
        a, b = fast.handler, general.handler
        assert (
            a.accepted,
            dict(a.rejected),
            a.lost_seq,
            a.seq_restarts,
            dict(a.suspected_lost),
            a.stream_gaps,
            dict(a.unknown_joints),
            a.last_jet_stamp,
        ) == (
            b.accepted,
            dict(b.rejected),
            b.lost_seq,
            b.seq_restarts,
            dict(b.suspected_lost),
            b.stream_gaps,
            dict(b.unknown_joints),
            b.last_jet_stamp,
        )
        for pa, pb in (
            (fast.pub_fields, general.pub_fields),
            (fast.pub_bounds, general.pub_bounds),
        ):
            assert pa.count == pb.count and pa.last == pb.last
        assert fast.last_over == general.last_over and fast.handler.rejected["compute_error"] == 0
    STATS["steady_reader_cases"] += len(msgs)
    assert fast.steady_samples >= used + 1  # (the 2nd message at least)
    assert general.steady_samples == 0


# ============================================================================ over DDS
@pytest.fixture(scope="module")
def dds(context):
    """A real HyperkinNode (iiwa, order 3, defaults) and a peer in this process, over DDS."""
    from rclpy.parameter import Parameter

    from hyperkin_ros.node import HyperkinNode, make_executor

    ns = f"/fuzzdds{os.getpid()}"
    node = HyperkinNode(
        context=context,
        namespace=ns,
        parameter_overrides=[
            Parameter("use_bundled_model", value=True),
            Parameter("joint_jet_topic", value="jet"),
            Parameter("joint_states_topic", value="js"),
            Parameter("warn_throttle", value=3600.0),
            Parameter("marker_max_rate", value=0.0),
        ],
    )
    peer = rclpy.create_node("fuzz_peer", namespace=ns, context=context)
    got = {"f": [], "b": [], "m": []}
    peer.create_subscription(MotionFieldArray, "hyperkin/motion_fields", got["f"].append, 1000)
    peer.create_subscription(JerkBoundArray, "hyperkin/jerk_bounds", got["b"].append, 1000)
    peer.create_subscription(MarkerArray, "hyperkin/markers", got["m"].append, 1000)
    pubs = {
        "jet": peer.create_publisher(JointJet, "jet", 1000),
        "state": peer.create_publisher(JointState, "js", 1000),
    }
    ex = make_executor("events", context=context)
    ex.add_node(node)
    ex.add_node(peer)
    end = time.monotonic() + 10
    while time.monotonic() < end and not (
        all(p.get_subscription_count() for p in pubs.values())
        and node.pub_fields.get_subscription_count()
        and node.pub_bounds.get_subscription_count()
        and node.pub_markers.get_subscription_count()
    ):
        ex.spin_once(timeout_sec=0.01)
    yield node, pubs, got, ex
    node.destroy_node()
    peer.destroy_node()


# iiwa, order 3, timeout 0.1 s, velocity fitted: the node's defaults but for the estimator's
# fixed 15-sample causal window, which the oracle models (the default self-tuned fit with its
# 0.05 s delay answers samples later; test_node_delay.py checks that path against exact streams)
DDS_CFG = HandlerConfig(estimator_window=15)


@settings(max_examples=40, **NODE_SETTINGS)
@given(case=stream(fixed=("iiwa", DDS_CFG)))
def test_fuzz_sample_over_dds(dds, case):
    """A sample of the fuzzed streams published over real DDS (CDR round trip, the node's own
    executor): each message is handled exactly once with the oracle's outcome, and the peer
    receives exactly one message per output topic per accepted sample, all finite."""
    node, pubs, got, ex = dds
    _, cfg, msgs = case
    node.handler = InputHandler(
        MODELS["iiwa"], _node_cfg(node, cfg), source=node.handler.model_source
    )
    oracle = Oracle(MODELS["iiwa"], node.handler.config)
    for v in got.values():
        v.clear()

    def send(kind, msg, n):
        h = node.handler
        total = h.accepted + sum(h.rejected.values())
        inputs = node.inputs_in_period
        pubs[kind].publish(msg)
        end = time.monotonic() + 5
        while time.monotonic() < end and (
            h.accepted + sum(h.rejected.values()) < total + n
            or (n == 0 and node.inputs_in_period == inputs)  # (a message that closes nothing)
        ):
            ex.spin_once(timeout_sec=0.005)

    accepted = 0
    for kind, msg in msgs:
        accepted += node_step(node, oracle, kind, msg, send)[0]
        STATS["dds_cases"] += 1
    end = time.monotonic() + 5
    while time.monotonic() < end and min(len(v) for v in got.values()) < accepted:
        ex.spin_once(timeout_sec=0.005)
    for _ in range(5):
        ex.spin_once(timeout_sec=0.005)
    assert [len(v) for v in got.values()] == [accepted] * 3
    for fm, bm, mk in zip(got["f"], got["b"], got["m"]):
        assert _all_finite_msg(fm, bm, mk)
