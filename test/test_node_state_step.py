"""InputHandler.estimate_joint_state, the JointState step interface (for the node's compiled
steady JointState path): a model-ordered sample through the handler's estimator and
bookkeeping, its answers computed by the caller, equal to the general path's outputs and
counters on the same stream — warm-up, a delay, a gap, a stamp that does not increase, NaN, a
time jump back, unknown names and a final flush included."""

import sys
from pathlib import Path

import numpy as np
import pytest

from hyperkin_ros._jit import AVAILABLE
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.node import HandlerConfig, InputHandler, Output, Rejection
from hyperkin_ros.pipeline import link_outputs
from hyperkin_ros.resources import bundled_urdf

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_estimation as BE  # noqa: E402

IIWA = KinematicModel.from_urdf(str(bundled_urdf()))
PERM = np.array([3, 0, 6, 1, 5, 2, 4])  # message order: the model's joints permuted


class JS:
    """A duck-typed JointState naming the model's joints in PERM order and one unknown."""

    def __init__(self, t_ns, q, dq):
        sec, nsec = divmod(int(t_ns), 10**9)
        self.header = type("H", (), {"stamp": type("S", (), {"sec": sec, "nanosec": nsec})})
        self.name = [IIWA.joint_names[c] for c in PERM] + ["gripper"]
        self.position = np.append(q[PERM], 0.0)
        self.velocity = np.append(dq[PERM], 0.0) if dq is not None else np.zeros(0)


def stream(velocity):
    """The issue's noisy 1 kHz stream (0.6 s) with a gap > timeout at sample 300, a repeated
    stamp at 350, NaN at 360, a time jump back (2 s) at 450."""
    s = BE.stream(IIWA, 8, seconds=0.6, velocity=velocity)
    t, q = s["stamps"].copy(), s["q"].copy()
    dq = None if s["dq"] is None else s["dq"].copy()
    t[300:] += 150_000_000
    t[350] = t[349]
    q[360, 2] = np.nan
    t[450:] -= 2_000_000_000
    return t, q, dq


def general(h, t, q, dq):
    return h.handle_joint_state_merged(JS(t, q, dq))


def stepped(h, t, q, dq):
    """The caller of the step interface: decode (here: the model-order gather), push, compute
    the answers through the pipeline, report their finiteness; the results in order."""
    res, a = h.estimate_joint_state(t, q, dq, unknown=("gripper",))
    out = [("rej", r.reason) if isinstance(r, Rejection) else ("out", r) for r in res]
    if a is not None:
        lo = link_outputs(h.workspace, a.q, a.derivs, sigma=a.sigma)
        h.joint_states_computed(lo.finite)
        for b, st in enumerate(a.stamps):
            out.append(("ans", int(st), a.q[b].copy(), a.derivs[b].copy(), lo.max_jerk[b].copy()))
            out[-1] += (lo.max_jerk_sigma[b].copy(),)
    return out


@pytest.mark.parametrize("delay", [0.0, 0.02])
@pytest.mark.parametrize("velocity", [True, False])
def test_step_interface_equals_the_general_path(delay, velocity):
    cfg = HandlerConfig(order=3, estimator_delay=delay)
    g, s = InputHandler(IIWA, cfg), InputHandler(IIWA, cfg)
    t, q, dq = stream(velocity)
    outs_g, outs_s = [], []
    for i in range(len(t)):
        d = None if dq is None else dq[i]
        outs_g += general(g, t[i], q[i], d)
        outs_s += stepped(s, t[i], q[i], d)
        assert (g.held, g._last_stamp, g.flushed) == (s.held, s._last_stamp, s.flushed), i
    outs_g += g.flush_joint_states()
    outs_s += [
        ("out", r) if isinstance(r, Output) else ("rej", r.reason) for r in s.flush_joint_states()
    ]
    # the same outputs in the same stamp order, the same rejections
    og = [r for r in outs_g if isinstance(r, Output)]
    os_ = [r for r in outs_s if r[0] != "rej"]
    assert len(og) == len(os_) > 400
    for o, r in zip(og, os_):
        stamp = o.stamp_sec * 10**9 + o.stamp_nanosec
        if r[0] == "out":  # (a flush's outputs come computed)
            r = (
                "ans",
                r[1].stamp_sec * 10**9 + r[1].stamp_nanosec,
                r[1].q,
                r[1].derivatives,
                r[1].max_jerk,
                r[1].max_jerk_sigma,
            )
        assert r[1] == stamp
        np.testing.assert_array_equal(r[2], o.q)
        np.testing.assert_array_equal(r[3], o.derivatives)
        np.testing.assert_array_equal(r[4], o.max_jerk)
        np.testing.assert_array_equal(r[5], o.max_jerk_sigma)
    assert [r.reason for r in outs_g if isinstance(r, Rejection)] == [
        r[1] for r in outs_s if r[0] == "rej"
    ]
    for attr in (
        "accepted",
        "accepted_by_input",
        "rejected",
        "unknown_joints",
        "flushed",
        "time_jumps",
        "lost_seq",
        "suspected_lost",
        "stream_gaps",
        "estimator_resets",
    ):
        assert getattr(g, attr) == getattr(s, attr), attr
    assert g.rejected["stamp_backwards"] == 1 and g.rejected["non_finite"] == 1
    assert g.time_jumps == 1 and g.estimator_resets >= 2
    assert g.last_state_arrival > -np.inf and s.last_state_arrival > -np.inf


def test_step_interface_refusals_and_the_merged_stream():
    """No model, a wrong shape: one rejection each (no exception); once the stream is split
    (merged), the step answers through the merger: Outputs in ``results``, no answers."""
    h = InputHandler(None, HandlerConfig(order=3, estimator_delay=0.0))
    (r,), a = h.estimate_joint_state(10**9, np.zeros(7), None)
    assert r.reason == "no_model" and a is None
    h.set_model(IIWA)
    (r,), a = h.estimate_joint_state(10**9, np.zeros(6), None)
    assert r.reason == "length_mismatch" and a is None
    (r,), a = h.estimate_joint_state(10**9, np.zeros(7), np.zeros(3))
    assert r.reason == "length_mismatch" and a is None
    t0 = 10**9
    part = type("M", (), {})()
    part.header = type("H", (), {"stamp": type("S", (), {"sec": 0, "nanosec": 999_000_000})})
    part.name, part.position, part.velocity = list(IIWA.joint_names[:3]), np.zeros(3), []
    h.handle_joint_state_merged(part)  # a partial message: the merger takes over
    assert h._merge is not None
    results = []
    for i in range(80):  # (past the 63-sample warm-up)
        res, a = h.estimate_joint_state(t0 + i * 10**6, np.full(7, 1e-3 * i), None)
        assert a is None
        results += res
    assert sum(isinstance(r, Output) for r in results) == 80 - 63


def _cdr(t_ns, q, dq) -> bytes:
    """The CDR bytes of :class:`JS`'s message (as the node receives them)."""
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    from hyperkin_ros.messages import ns_to_stamp

    js, m = JS(t_ns, q, dq), JointState()
    m.header.stamp = ns_to_stamp(int(t_ns))
    m.name, m.position, m.velocity = js.name, js.position.tolist(), js.velocity.tolist()
    return bytes(serialize_message(m))


def _rows(results) -> list:
    """Results as comparable rows: ("rej", reason) or ("ans", stamp ns, q, derivatives,
    max_jerk, σ) (lists)."""
    out = []
    for r in results:
        if isinstance(r, tuple) and r[0] == "out":
            r = r[1]
        if isinstance(r, Rejection):
            out.append(("rej", r.reason))
        elif isinstance(r, Output):
            stamp = r.stamp_sec * 10**9 + r.stamp_nanosec
            out.append(("ans", stamp, r.q, r.derivatives, r.max_jerk, r.max_jerk_sigma))
        else:
            out.append(r)
    return [tuple(x.tolist() if isinstance(x, np.ndarray) else x for x in r) for r in out]


def _fused(h, step, raw):
    """SteadyStateStep.fused + InputHandler.steady_state_pushed, as the node calls them: the
    results (as :func:`stepped`'s), or None (not taken)."""
    r = step.fused(raw, h)
    if r is None:
        return None
    stamp, t_ns, k, code = r
    taken = h.steady_state_pushed(stamp, t_ns, step.unknown, k, (code != 3) if code else None)
    if type(taken) is not int:
        res, a = taken
        return res + (h._computed([], a) if a is not None else [])
    if code == step.NOT_FINITE:
        return [("rej", "non_finite_output")]
    lo, a = step.result, h._estimator.answers(1)
    return [("ans", taken, a.q[0], a.derivs[0], lo.max_jerk[0], lo.max_jerk_sigma[0])]


@pytest.mark.skipif(not AVAILABLE, reason="the fused JointState step needs compiled code")
@pytest.mark.parametrize("delay", [0.0, 0.02])
@pytest.mark.parametrize("velocity", [True, False])
def test_fused_step_bookkeeping_equals_the_general_path(delay, velocity):
    """The node's order of calls on CDR bytes — SteadyStateStep.fused and
    InputHandler.steady_state_pushed when the estimator is steady, else the step interface
    (read, estimate_joint_state), else the general path (a new step once it took a sample)
    — on the stream above (gap, repeated stamp, NaN, time jump, unknown name, the tunings at
    64, 128 and 256 samples): the same outputs (stamps, q, derivatives, max_jerk, σ) and
    rejections as the general path, and the same counters after every sample; most samples
    taken in the one compiled call."""
    from hyperkin_ros.node.jet_input import JointStateDecoder
    from hyperkin_ros.node.outputs import OutputWriter
    from hyperkin_ros.node.steady_states import SteadyStateStep

    cfg = HandlerConfig(order=3, estimator_delay=delay, jerk_limit=0.5)
    g, s = InputHandler(IIWA, cfg), InputHandler(IIWA, cfg)
    writer = OutputWriter(s.workspace.link_names, s.frame_id, s.workspace.order)
    dec, step, fused = JointStateDecoder(), None, 0
    t, q, dq = stream(velocity)
    for i in range(len(t)):
        d = None if dq is None else dq[i]
        want = general(g, t[i], q[i], d)
        raw = _cdr(t[i], q[i], d)
        got = _fused(s, step, raw) if step is not None else None
        fused += got is not None
        if got is None and step is not None and step.read(raw) is not None:
            got = stepped(s, int(t[i]), step.q, step.dq_or_none)
        elif got is None:
            got = s.handle_joint_state_merged(dec.decode(raw))
            if s._last_stamp["joint_states"] == divmod(int(t[i]), 10**9):  # taken
                step = SteadyStateStep.for_message(s, writer, dec.decode(raw))
        assert _rows(got) == _rows(want), i
        counters = ("held", "_last_stamp", "flushed", "accepted", "rejected", "unknown_joints")
        assert [getattr(g, k) for k in counters] == [getattr(s, k) for k in counters], i
    for attr in ("accepted_by_input", "suspected_lost", "stream_gaps", "time_jumps"):
        assert getattr(g, attr) == getattr(s, attr), attr
    assert g.estimator_resets == s.estimator_resets
    assert fused > 300
