"""The steady JointState step (node.steady_states) publishes what the general path publishes.

Two in-process nodes get the same JointState CDR bytes through their JointState callback, one
with the steady steps on and one with them off (``use_steady_reader``); their published bytes
are compared sample by sample, with the self-tuned estimator at a delay and at delay 0, σ in
the bounds, a limit confidence, a link selection, permuted names with an unknown joint, and the
fallbacks in the stream: another name order, NaN, a message without velocities, a gap longer
than estimator.timeout, a stamp that does not increase, a time jump back, a final flush.
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from conftest import twin_nodes  # noqa: E402
from hyperkin_msgs.msg import JerkBoundArray  # noqa: E402
from hyperkin_ros._jit import AVAILABLE  # noqa: E402
from hyperkin_ros.kinematics import KinematicModel  # noqa: E402
from hyperkin_ros.messages import ns_to_stamp  # noqa: E402
from hyperkin_ros.resources import bundled_urdf  # noqa: E402

IIWA = KinematicModel.from_urdf(str(bundled_urdf()))
NAMES = list(IIWA.joint_names)


def _state(names, stamp_ns, q, dq=None):
    m = JointState()
    m.header.stamp = ns_to_stamp(int(stamp_ns))
    m.name = list(names)
    m.position = [float(x) for x in q]
    if dq is not None:
        m.velocity = [float(x) for x in dq]
    return bytes(serialize_message(m))


def _stream(seed: int, n: int = 700, velocity: bool = True):
    """(raw bytes, kind) of a noisy 1 kHz stream with the fallbacks of the module docstring;
    names permuted, with an unknown joint (its value NaN: not a model joint, not checked).
    ``velocity`` False: no message has velocities but the one at 340 (the other layout)."""
    rng = np.random.default_rng(seed)
    perm = rng.permutation(7)
    names = [NAMES[j] for j in perm] + ["gripper"]
    amp, freq, ph = rng.uniform(0.2, 0.8, 7), rng.uniform(0.3, 2.0, 7), rng.uniform(0, 6, 7)
    out, t = [], 5 * 10**9
    for i in range(n):
        prev = t
        t += 10**6 + int(rng.integers(-10_000, 10_000))  # 1 % jitter
        if i == 450:
            t += 200_000_000  # a gap longer than estimator.timeout: held samples flushed
        s = (t - 5 * 10**9) * 1e-9
        q = amp * np.sin(2 * np.pi * freq * s + ph) + rng.normal(0, 2e-6, 7)
        dq = amp * 2 * np.pi * freq * np.cos(2 * np.pi * freq * s + ph) + rng.normal(0, 1e-3, 7)
        qm, dm = np.r_[q[perm], np.nan], np.r_[dq[perm], 0.0]
        dm = dm if velocity else None
        kind = "steady"
        if i in (300, 301):  # another name order (another layout), then back
            kind = "layout"
            out.append((_state(NAMES, t, q, dq), kind))
            continue
        if i == 320:
            kind, qm = "nan", qm.copy()
            qm[2] = np.nan
        if i == 340:  # velocities that go (or come): the estimator restarts, then again
            vel = None if velocity else np.r_[dq[perm], 0.0]
            out.append((_state(names, t, qm, vel), "no_velocity"))
            continue
        if i == 360:  # the last stamp again: stamp_backwards
            out.append((_state(names, prev, qm, dm), "backwards"))
            t = prev
            continue
        if i == 370:  # 0.5 ms back (less than time_jump_reset): stamp_backwards
            out.append((_state(names, prev - 500_000, qm, dm), "backwards"))
            t = prev
            continue
        if i == 380:  # finite but huge: derivatives that overflow, outputs that are not finite
            kind, qm = "huge", qm.copy()
            qm[0] = 1e300
        if i == 600:
            t -= 3 * 10**9  # a time jump back (time_jump_reset 1 s): the stream restarts
        out.append((_state(names, t, qm, dm), kind))
    return out


def _nodes(context, tag, params):
    return twin_nodes(
        context, f"/steadystates{tag}", [Parameter("jerk_limit", value=0.5)] + list(params)
    )


def _counters(node):
    h = node.handler
    return (
        h.accepted,
        dict(h.accepted_by_input),
        dict(h.rejected),
        dict(h.unknown_joints),
        h.suspected_lost,
        h.stream_gaps,
        h.time_jumps,
        h.flushed,
        h.held,
        h.estimator_resets,
        h._last_stamp,
        node.published,
        node.inputs_in_period,
        dict(node.batches),
        node.last_over,
    )


@pytest.mark.skipif(not AVAILABLE, reason="the steady JointState step needs compiled code")
@pytest.mark.parametrize(
    "tag, params",
    [
        ("delay", []),  # the defaults: self-tuned, estimator.delay 0.05 s
        ("delay0", [Parameter("estimator.delay", value=0.0)]),
        ("delay20", [Parameter("estimator.delay", value=0.02)]),
        ("novel", []),  # (no velocities)
        ("novel0", [Parameter("estimator.delay", value=0.0)]),
        (
            "conf",
            [
                Parameter("limit_confidence", value=2.0),
                Parameter("links", Parameter.Type.STRING_ARRAY, ["iiwa_link_7", "iiwa_link_2"]),
            ],
        ),
        ("window", [Parameter("estimator.window", value=15)]),
    ],
)
def test_steady_state_step_bytes_equal_general_path_bytes(context, tag, params):
    """Byte-identical JerkBoundArray and MotionFieldArray messages, in the same order, and the
    same handler and node counters after every message, with the steady JointState step on
    and off; the steady node took nearly every message through the step, and with the
    self-tuned estimator most in its one compiled call (not: a retune under way, warm-up
    boundaries, the fallbacks); σ > 0 in the bounds (the self-tuned fit)."""
    (fast, general), (got_fast, got_general) = _nodes(context, tag, params)
    stream = _stream(len(tag), velocity=not tag.startswith("novel"))
    try:
        for i, (raw, _) in enumerate(stream):
            for node in (fast, general):
                node._on_joint_state(raw)
            assert _counters(fast) == _counters(general), i
            assert len(got_fast) == len(got_general), i
        for node in (fast, general):  # the held samples: the pause timer's flush
            node._guarded(
                lambda _, n=node: n._finish(
                    n.handler.flush_joint_states(), 0, time.perf_counter()
                ),
                None,
            )
        assert got_fast == got_general  # byte for byte, sample by sample, bounds first
        assert _counters(fast) == _counters(general)
        h = fast.handler
        assert h.held == 0 and h.rejected["compute_error"] == 0
        assert h.rejected["non_finite"] == 1 and h.rejected["stamp_backwards"] == 2
        assert h.rejected["non_finite_output"] >= 1  # (380: huge)
        assert h.time_jumps == 1 and (h.flushed > 0) == (tag not in ("delay0", "novel0", "window"))
        assert fast.published == h.accepted > 450 and len(got_fast) == 2 * fast.published
        # (the general path: the first message, 300, 302 and 341 (a new layout: the step is
        # rebuilt after each), 320 (NaN), 340 (velocities that go or come))
        assert fast.steady_state_samples == len(stream) - 6 and general.steady_state_samples == 0
        assert general.fused_state_samples == 0
        if tag == "window":  # (a fixed window: the estimator is not the StreamEstimator)
            assert fast.fused_state_samples == 0
        else:
            print(f"\n{tag}: {fast.fused_state_samples} of {len(stream)} in one compiled call")
            assert fast.fused_state_samples > 300
        sig = [
            jb.max_jerk_sigma
            for t, b in got_fast
            if t == "bounds"
            for jb in deserialize_message(b, JerkBoundArray).links
        ]
        if tag != "window":  # (a fixed-window fit gives no σ)
            assert max(sig) > 0.0
        if tag == "conf":
            assert {b[-1] for t, b in got_fast if t == "bounds"} == {0, 1}  # over, and not
    finally:
        for node in (fast, general):
            node.destroy_node()


@pytest.mark.skipif(not AVAILABLE, reason="the steady JointState step needs compiled code")
@pytest.mark.parametrize("method", ["answer", "fused"])
def test_steady_state_step_failure_falls_back_to_the_general_path(context, monkeypatch, method):
    """A step that raises (not expected: its one compiled call, or the answer of its
    three-call form) warns once and hands the stream to the general path: the outputs keep
    coming, every accepted sample answered once."""
    from hyperkin_ros.node import steady_states

    (fast, _), (got, _) = _nodes(
        context, f"fail{method}", [Parameter("estimator.delay", value=0.0)]
    )
    stream = [raw for raw, kind in _stream(3, 200) if kind == "steady"]
    try:
        for raw in stream[:100]:
            fast._on_joint_state(raw)
        assert fast.steady_state_samples > 30
        before = fast.published

        def boom(*args):
            raise RuntimeError("injected")

        monkeypatch.setattr(steady_states.SteadyStateStep, method, boom)
        for raw in stream[100:]:
            fast._on_joint_state(raw)
        assert not fast.use_steady_reader and fast._state_step is None
        assert fast.handler.rejected["compute_error"] == 0
        assert fast.published == fast.handler.accepted and fast.published > before + 90
    finally:
        fast.destroy_node()


class _Sink:
    def __init__(self):
        self.got = []

    def publish(self, b):
        self.got.append(bytes(b))


@pytest.mark.skipif(not AVAILABLE, reason="the steady JointState step needs compiled code")
@pytest.mark.parametrize(
    "order, confidence, links",
    [(3, 0.0, ()), (3, 2.0, ("iiwa_link_7", "iiwa_link_3")), (2, 0.0, ()), (4, 1.0, ())],
)
def test_answer_step_bytes_equal_compute_and_writer(order, confidence, links):
    """SteadyStateStep.answer on random answers (σ as large as the derivatives, so that the
    limit test at limit_confidence decides many samples) encodes the bytes that
    InputHandler.compute + OutputWriter.write publish, over and under the limit; a later
    link_outputs without σ on the same reused arrays gives σ 0."""
    from hyperkin_ros.node.handler import HandlerConfig, InputHandler
    from hyperkin_ros.node.outputs import OutputWriter
    from hyperkin_ros.node.steady_states import SteadyStateStep
    from hyperkin_ros.pipeline import link_outputs

    cfg = HandlerConfig(order=order, jerk_limit=8.0, limit_confidence=confidence, links=links)
    h = InputHandler(IIWA, cfg)
    ws = h.workspace
    writer = OutputWriter(ws.link_names, h.frame_id, ws.order)

    class Layout:  # (answer() does not read the layout)
        arrays = {"position": (0, 7), "velocity": (7, 7)}
        doff, nd = 0, 14
        idx, vals = np.zeros(0, np.int64), np.zeros(0, np.uint8)

    step = SteadyStateStep(Layout, np.arange(7), (), True, h._state, writer)
    rng = np.random.default_rng(order + int(10 * confidence))
    codes = []
    for i in range(120):
        q = rng.uniform(-2, 2, (1, 7))
        d = rng.normal(0, 2, (1, order, 7))
        sig = np.abs(rng.normal(0, 1, (1, order, 7)))
        t = 10**9 + i * 10**6
        bounds, fields = _Sink(), _Sink()
        writer.write(
            h.compute(q.copy(), d.copy(), [divmod(t, 10**9)], True, sigma=sig), bounds, fields
        )
        codes.append(step.answer(t, q, d, sig))
        assert bounds.got == [step.bview.tobytes()] and fields.got == [step.fview.tobytes()]
        if i % 40 == 0:  # strided and Fortran-ordered answers: the same bytes
            wide = np.zeros((1, order, 14))
            wide[:, :, ::2] = d
            for args in ((q, wide[:, :, ::2], sig), (q, d, np.asfortranarray(sig))):
                step.answer(t, *args)
                assert step.bview.tobytes() == bounds.got[0]
                assert step.fview.tobytes() == fields.got[0]
    if order >= 3:
        assert set(codes) == {SteadyStateStep.OK, SteadyStateStep.OVER}
        assert step.result.max_jerk_sigma.max() > 0
    # the workspace's reused arrays, which the step wrote σ into: zero σ for exact input
    lo = link_outputs(ws, q, d, reuse=True)
    assert lo.max_jerk_sigma is step.result.max_jerk_sigma and not lo.max_jerk_sigma.any()


def _outcome(res) -> list:
    """Results as comparable tuples: (reason) or (stamp, bounds bytes, fields bytes)."""
    from hyperkin_ros.node import Output
    from hyperkin_ros.node.outputs import OutputWriter

    out = []
    for r in res:
        if isinstance(r, Output):
            w, b, f = OutputWriter(r.link_names, r.frame_id, r.order), _Sink(), _Sink()
            w.write([r], b, f)
            out.append(((r.stamp_sec, r.stamp_nanosec), b.got, f.got))
        else:
            out.append(r.reason)
    return out


@pytest.mark.skipif(not AVAILABLE, reason="the fused JointState step needs compiled code")
@pytest.mark.parametrize(
    "delay, spoil",
    [(0.0, "expect"), (0.02, "expect"), (0.0, "nheld"), (0.02, "nheld"), (0.0, "overflow")],
)
def test_fused_step_encodes_only_the_expected_finite_answer(delay, spoil):
    """SteadyStateStep.fused on a handler in its steady state: a wrong expectation of the
    answered stamp (``expect``) or of the samples held after it (``nheld``), or an answer that
    is not finite (a finite position of 1e200 in the polynomial fit of irregular stamps: its
    σ overflows), and the last sample is pushed but nothing encoded
    (code 0, k samples answered); InputHandler.steady_state_pushed then gives what the
    general path gives for the same sample on a twin handler (outputs, rejections, held,
    counters); the next sample is taken steady again (code OK / OVER)."""
    from hyperkin_ros.node.handler import HandlerConfig, InputHandler
    from hyperkin_ros.node.jet_input import JointStateDecoder
    from hyperkin_ros.node.outputs import OutputWriter
    from hyperkin_ros.node.steady_states import SteadyStateStep

    cfg = HandlerConfig(order=3, jerk_limit=0.5, estimator_delay=delay)
    s, g = InputHandler(IIWA, cfg), InputHandler(IIWA, cfg)
    dec = JointStateDecoder()
    rng = np.random.default_rng(int(delay * 100))
    raws = []
    for i in range(400):
        t = 5 * 10**9 + i * 10**6
        if spoil == "overflow":  # (irregular stamps: no tuning, the 15-sample polynomial fit)
            t += int(rng.integers(-400_000, 400_000))
        x = 1e-3 * i
        q, dq = 0.3 * np.sin(x + np.arange(7)), 0.3 * np.cos(x + np.arange(7))
        q = q + rng.normal(0, 1e-6, 7)
        if spoil == "overflow" and i == 399:
            q[3] = 1e200  # (derivatives finite, σ from the squared residuals not)
        raws.append(_state(NAMES, t, q, dq))
    for raw in raws[:350]:  # (past the tunings at 64, 128 and 256 samples and their work)
        s.handle_joint_state_merged(dec.decode(raw))
        g.handle_joint_state_merged(dec.decode(raw))
    ws = s.workspace
    step = SteadyStateStep.for_message(
        s, OutputWriter(ws.link_names, s.frame_id, ws.order), dec.decode(raws[0])
    )
    codes = []
    for raw in raws[350:]:
        due = InputHandler.steady_state_due(s)  # (the real one: patched below)
        assert due is not None
        last, timeout, expect, nheld, kbuf = due
        if raw is raws[-1]:
            if spoil == "expect":
                due = (last, timeout, expect + 1 if nheld else last, max(nheld, 1), kbuf)
            elif spoil == "nheld":
                due = (last, timeout, expect, nheld + 1, kbuf)
        s.steady_state_due = lambda due=due: due
        stamp, t, k, code = step.fused(raw, s)
        codes.append(code)
        a = s._estimator.answers(k)
        finite = bool(np.isfinite(a.derivs).all() and np.isfinite(a.sigma).all())
        taken = s.steady_state_pushed(stamp, t, (), k, (code != 3) if code else None)
        want = _outcome(g.handle_joint_state_merged(dec.decode(raw)))
        if code:
            steady = (divmod(taken, 10**9), [step.bview.tobytes()], [step.fview.tobytes()])
            assert want == (["non_finite_output"] if code == step.NOT_FINITE else [steady])
            continue
        res, a = taken
        got = _outcome(res + (s._computed([], a) if a is not None else []))
        assert got == want and (k, len(want)) == (1, 1)
        assert finite == (spoil != "overflow")
    ok = {SteadyStateStep.OK, SteadyStateStep.OVER}
    assert len(codes) == 50 and set(codes[:-1]) <= ok and codes[-1] == 0
    for attr in ("accepted", "accepted_by_input", "rejected", "held", "estimator_resets"):
        assert getattr(s, attr) == getattr(g, attr), attr
    assert s._held == g._held and s._last_stamp == g._last_stamp
