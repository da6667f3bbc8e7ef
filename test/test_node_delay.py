"""The node's JointState path with ``estimator.delay`` and σ, in process (InputHandler, fast) and
over DDS into a real ``hyperkin_node`` process.

Every accepted JointState sample gets exactly one output, stamped with its own stamp and
describing that instant (compared with the model's exact fields of a known cubic there); with
delay > 0 it is returned once samples ``delay`` after it have arrived; the samples still held
are answered by the one-sided fit on a pause (the node's timer), a parameter or model change and
a time jump.  ``max_jerk_sigma`` > 0 for noisy JointStates, = 0 for JointJets; bad estimator
parameters are refused with their reason.
"""

from __future__ import annotations

import itertools
import math
import os
import subprocess
import time
from math import factorial

os.environ.setdefault("ROS_DOMAIN_ID", str(110 + os.getpid() % 100))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from hyperkin_ros import bounds  # noqa: E402
from hyperkin_ros.kinematics import KinematicModel  # noqa: E402
from hyperkin_ros.node import HandlerConfig, InputHandler, Output  # noqa: E402
from hyperkin_ros.resources import bundled_urdf  # noqa: E402

IIWA = KinematicModel.from_urdf(str(bundled_urdf()))
T0 = 1_700_000_000 * 10**9
MS = 10**6
COEF = np.random.default_rng(21).uniform(-0.3, 0.3, size=(4, 7))  # a cubic per joint


def cubic(t_ns, k=0):
    """k-th derivative of the cubic at t_ns (s from T0)."""
    x = (t_ns - T0) * 1e-9
    return sum(COEF[j] * x ** (j - k) * factorial(j) / factorial(j - k) for j in range(k, 4))


class _O:
    pass


def js(t_ns, q, v=()):
    """A duck-typed sensor_msgs/JointState of every iiwa joint."""
    m = _O()
    m.header, m.header.stamp = _O(), _O()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(t_ns), 10**9)
    m.name, m.position, m.velocity = tuple(IIWA.joint_names), list(q), list(v)
    return m


def stamp_of(o) -> int:
    return o.stamp_sec * 10**9 + o.stamp_nanosec


def exact_check(o, rtol=1e-6):
    """The output stamped t describes the instant t: its inputs are the cubic's jet at t and its
    max_jerk the model's (KinematicModel + bounds, independent of the pipeline) there."""
    t = stamp_of(o)
    q, d = cubic(t), np.array([cubic(t, k) for k in (1, 2, 3)])
    np.testing.assert_allclose(o.q, q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(o.derivatives, d, rtol=rtol, atol=rtol)
    f = IIWA.motion_fields(q, d)
    b = bounds.field_bounds(IIWA, f, orders=(1, 2, 3))
    np.testing.assert_allclose(o.max_jerk, b.max_norm[1:, 2], rtol=rtol, atol=rtol)


def feed(h, stamps, noise=None):
    """Every sample through the handler: [(push index, result)]."""
    out = []
    for i, s in enumerate(stamps):
        q, v = cubic(s), cubic(s, 1)
        if noise is not None:
            q = q + noise.normal(0, 2e-6, 7)
            v = v + noise.normal(0, 1e-3, 7)
        out += [(i, r) for r in h.handle_joint_state_merged(js(s, q, v))]
    return out


def test_delay_stamps_each_sample_with_its_own_instant_once():
    """Default config (self-tuned, delay 0.05 s) at 1 kHz: the results of push i are samples at
    least `delay` older; after the flush, exactly one result per input, in stamp order, each
    the exact cubic's at its own stamp; 50 were held before the flush."""
    h = InputHandler(IIWA, HandlerConfig(order=3))
    assert h.config.estimator_window == 0 and h.config.estimator_delay == 0.05
    stamps = T0 + np.arange(300) * MS
    got = feed(h, stamps)
    for i, r in got:
        assert stamps[i] - stamp_of(r) >= 50 * MS - 1, "published before delay of later data"
    assert h.held == 50 and len(got) == 250
    tail = h.flush_joint_states()
    assert h.held == 0 and h.flushed == 50 and len(tail) == 50
    outs = [r for _, r in got] + tail
    assert all(isinstance(o, Output) and o.estimated for o in outs)
    assert [stamp_of(o) for o in outs] == stamps.tolist()  # one each, in order, own stamps
    for o in outs:
        exact_check(o)
    assert h.flush_joint_states() == [] and h.accepted == 300  # none twice


def test_delay_zero_answers_at_once():
    h = InputHandler(IIWA, HandlerConfig(order=3, estimator_delay=0.0))
    stamps = T0 + np.arange(100) * MS
    got = feed(h, stamps)
    assert h.held == 0 and all(stamp_of(r) == stamps[i] for i, r in got if isinstance(r, Output))
    assert len(got) == 100  # (warm-up rejections included: one result per sample)
    for _, r in got:
        if isinstance(r, Output):
            exact_check(r)


@pytest.mark.parametrize("change", [{"order": 4}, {"order": 2}])
def test_held_samples_answered_with_their_own_order_when_the_order_changes(change):
    """An order change restarts the estimator: the held samples are answered first, with the
    order (and workspace) they came with — Outputs exact for the cubic, not compute_error."""
    h = InputHandler(IIWA, HandlerConfig(order=3))
    stamps = T0 + np.arange(120) * MS
    outs = [r for _, r in feed(h, stamps)]
    assert h.held == 50
    h.set_config(HandlerConfig(**change))
    outs += h.take_flushed()
    assert all(isinstance(o, Output) for o in outs), [o for o in outs if not isinstance(o, Output)]
    assert [stamp_of(o) for o in outs] == stamps.tolist() and h.held == 0
    for o in outs[-50:]:
        assert o.order == 3
        exact_check(o)
    assert h.rejected["compute_error"] == 0


@pytest.mark.parametrize("how", ["config", "model", "time_jump", "gap"])
def test_held_samples_flushed_on_change_jump_and_gap(how):
    """A parameter change, a model swap, a time jump and a stamp gap longer than
    estimator.timeout each answer the held samples (one-sided, exact for the cubic) before
    anything else: none unanswered, none twice."""
    h = InputHandler(IIWA, HandlerConfig(order=3))
    stamps = T0 + np.arange(120) * MS
    outs = [r for _, r in feed(h, stamps)]
    held = h.held
    assert held == 50
    if how == "config":
        h.set_config(HandlerConfig(order=3, estimator_delay=0.02))
        outs += h.take_flushed()
    elif how == "model":
        h.set_model(IIWA, "again")
        outs += h.take_flushed()
    elif how == "time_jump":
        outs += h.handle_joint_state_merged(js(T0 - 5 * 10**9, cubic(T0)))
        assert h.time_jumps == 1
    else:
        outs += h.handle_joint_state_merged(js(stamps[-1] + 200 * MS, cubic(stamps[-1])))
    assert h.flushed == held
    answered = [o for o in outs if isinstance(o, Output)]
    assert [stamp_of(o) for o in answered[:120]] == stamps.tolist()
    for o in answered[:120]:
        exact_check(o)
    assert len(answered) == 120 or how in ("time_jump", "gap")  # (the new sample: warm-up)
    assert h.flush_joint_states() == [] or how in ("time_jump", "gap")


def test_sigma_positive_for_noisy_states_zero_for_jets():
    rng = np.random.default_rng(3)
    h = InputHandler(IIWA, HandlerConfig(order=3))
    stamps = T0 + np.arange(400) * MS
    outs = [r for _, r in feed(h, stamps, noise=rng)] + h.flush_joint_states()
    assert len(outs) == 400 and all(isinstance(o, Output) for o in outs)
    sig = np.array([o.max_jerk_sigma for o in outs])
    assert np.isfinite(sig).all() and (sig > 0).all()
    jet = _O()
    jet.header, jet.header.stamp = _O(), _O()
    jet.header.stamp.sec, jet.header.stamp.nanosec = 5, 0
    jet.name, jet.position = list(IIWA.joint_names), list(cubic(T0))
    jet.velocity, jet.acceleration, jet.jerk, jet.higher = (
        list(cubic(T0, 1)),
        list(cubic(T0, 2)),
        list(cubic(T0, 3)),
        [],
    )
    o = h.handle_joint_jet(jet)
    assert isinstance(o, Output) and not o.estimated and (o.max_jerk_sigma == 0).all()


def test_limit_confidence_reaches_the_workspace():
    h = InputHandler(IIWA, HandlerConfig(order=3, limit_confidence=2.0, jerk_limit=1.0))
    assert h.workspace.limit_confidence == 2.0


@pytest.mark.parametrize(
    "field, value, words",
    [
        ("estimator_delay", -0.01, "estimator.delay must be finite and >= 0"),
        ("estimator_delay", math.nan, "estimator.delay"),
        ("estimator_delay", math.inf, "estimator.delay"),
        ("estimator_time_base", "periodic", "estimator.time_base must be one of"),
        ("limit_confidence", -1.0, "limit_confidence must be finite and >= 0"),
        ("limit_confidence", math.inf, "limit_confidence"),
        ("estimator_window", 2, "estimator.window (2) must be 0 (self-tuned) or >= degree + 1"),
        ("estimator_window", -1, "estimator.window must be an integer >= 0"),
        ("estimator_degree", 4, "estimator.degree 4 needs a fixed estimator.window"),
        ("estimator_timeout", 0.0, "estimator.timeout must be finite and > 0"),
    ],
)
def test_bad_estimator_settings_refused_with_a_reason(field, value, words):
    with pytest.raises(ValueError) as exc:
        InputHandler(IIWA, HandlerConfig(order=3, **{field: value}))
    assert words in str(exc.value)
    h = InputHandler(IIWA, HandlerConfig(order=3))
    with pytest.raises(ValueError):
        h.set_config(HandlerConfig(order=3, **{field: value}))
    assert h.config == HandlerConfig(order=3)  # refused: nothing changed


# ----------------------------------------------------------------------------- over DDS
rclpy = pytest.importorskip("rclpy")


_NODE_IDS = itertools.count()


@pytest.fixture
def dds(context, tmp_path):
    """A hyperkin_node process (namespace of its own, JointState on ``js``, JointJet on ``jet``)
    and a peer: publishers, reliable collecting subscribers, a parameter client."""
    from hyperkin_msgs.msg import JerkBoundArray, JointJet, MotionFieldArray
    from rcl_interfaces.srv import SetParameters
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from test_node_behaviour import NodeProcess

    from hyperkin_ros.node import make_executor

    made = []

    def start(**params):
        ns = f"delay{os.getpid()}_{next(_NODE_IDS)}"  # (unique per process: no stale peer)
        # JointState is best effort by default: under load DDS may drop some of a burst, and
        # these tests count outputs per input exactly, so the node's subscription is made
        # reliable through its QoS override (the documented way, README "QoS")
        params.setdefault(f"qos_overrides./{ns}/js.subscription.reliability", "reliable")
        proc = NodeProcess(tmp_path, ns, joint_states_topic="js", **params)
        peer = rclpy.create_node("delay_peer", namespace="/" + ns, context=context)
        rel = QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE)
        r = _O()
        r.proc, r.peer, r.got = proc, peer, {"f": [], "b": []}
        r.subs = [
            peer.create_subscription(
                MotionFieldArray, "hyperkin/motion_fields", r.got["f"].append, rel
            ),
            peer.create_subscription(
                JerkBoundArray, "hyperkin/jerk_bounds", r.got["b"].append, rel
            ),
        ]
        r.js = peer.create_publisher(JointState, "js", rel)
        r.jet = peer.create_publisher(JointJet, "jet", rel)
        r.params = peer.create_client(SetParameters, "hyperkin/set_parameters")
        r.ex = make_executor("events", context=context)
        r.ex.add_node(peer)
        made.append(r)

        def spin_until(pred, timeout):
            end = time.monotonic() + timeout
            while time.monotonic() < end and not pred():
                r.ex.spin_once(timeout_sec=0.005)
                assert proc.proc.poll() is None, proc.log()
            return pred()

        r.spin_until = spin_until
        proc.wait_ready()
        assert spin_until(
            lambda: (
                r.js.get_subscription_count() >= 1
                and r.jet.get_subscription_count() >= 1
                and all(s.get_publisher_count() >= 1 for s in r.subs)
                and r.params.service_is_ready()
            ),
            30.0,
        ), "the peer never matched the node"
        infos = [i for i in peer.get_subscriptions_info_by_topic(f"/{ns}/js")]
        assert len(infos) == 1, infos
        want = params[f"qos_overrides./{ns}/js.subscription.reliability"]
        assert infos[0].qos_profile.reliability.name.lower() == want, infos[0].qos_profile
        return r

    yield start
    for r in made:
        r.ex.remove_node(r.peer)
        r.peer.destroy_node()
        r.proc.close()


def _set(r, **values):
    """Set node parameters through its parameter service: [(successful, reason)]."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    req = SetParameters.Request()
    req.parameters = [
        Parameter(k.replace("__", "."), value=v).to_parameter_msg() for k, v in values.items()
    ]
    fut = r.params.call_async(req)
    assert r.spin_until(fut.done, 20.0), "no answer from the parameter service"
    return [(x.successful, x.reason) for x in fut.result().results]


def _state_msg(t_ns, q, v):
    from builtin_interfaces.msg import Time
    from sensor_msgs.msg import JointState

    m = JointState()
    m.header.stamp = Time(sec=int(t_ns // 10**9), nanosec=int(t_ns % 10**9))
    m.name = list(IIWA.joint_names)
    m.position, m.velocity = [float(x) for x in q], [float(x) for x in v]
    return m


def _stamps(msgs):
    return [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs]


def test_node_delay_flush_on_pause_and_parameter_change(dds):
    """Defaults but estimator.timeout 30 s: of 120 samples the last 50 stay held (no output)
    until an estimator parameter changes (estimator.timeout:=0.1) answers them; 120 more, then a
    pause: the node's timer answers the held ones without a new message.  Every output stamped
    with its input's stamp, once, in order, describing that instant (the exact cubic's
    max_jerk there to 1e-6), with finite max_jerk_sigma >= 0."""
    r = dds(**{"estimator.timeout": "30.0"})  # (no pause flush in phase 1)
    first = T0 + np.arange(120) * MS
    for s in first:
        r.js.publish(_state_msg(s, cubic(s), cubic(s, 1)))
        time.sleep(0.0005)
    assert r.spin_until(lambda: len(r.got["b"]) >= 70, 60.0)
    r.spin_until(lambda: False, 0.5)  # no more come: 50 held (delay 0.05 s at 1 kHz)
    assert len(r.got["f"]) == len(r.got["b"]) == 70
    assert _set(r, estimator__timeout=0.1) == [(True, "")]
    assert r.spin_until(lambda: len(r.got["b"]) >= 120 and len(r.got["f"]) >= 120, 20.0)
    second = first[-1] + 1000 * MS + np.arange(120) * MS  # (after a gap: a new window)
    for s in second:
        r.js.publish(_state_msg(s, cubic(s), cubic(s, 1)))
        time.sleep(0.0005)
    assert r.spin_until(lambda: len(r.got["b"]) >= 240 and len(r.got["f"]) >= 240, 20.0)
    r.spin_until(lambda: False, 0.3)
    want = first.tolist() + second.tolist()
    assert _stamps(r.got["f"]) == want and _stamps(r.got["b"]) == want
    for m in r.got["b"]:
        t = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
        q, d = cubic(t), np.array([cubic(t, k) for k in (1, 2, 3)])
        b = bounds.field_bounds(IIWA, IIWA.motion_fields(q, d), orders=(1, 2, 3))
        got = np.array([jb.max_jerk for jb in m.links])
        np.testing.assert_allclose(got, b.max_norm[1:, 2], rtol=1e-6, atol=1e-6)
        sig = np.array([jb.max_jerk_sigma for jb in m.links])
        assert np.isfinite(sig).all() and (sig >= 0).all()
    assert all(m.estimated for m in r.got["f"])


def test_node_sigma_noisy_states_and_jets_and_bad_parameters(dds):
    """Noisy JointStates: max_jerk_sigma > 0; JointJets: exactly 0.  Bad estimator parameters:
    the parameter service answers successful=False with the reason, and the stream goes on."""
    from hyperkin_ros.messages import joint_jet

    r = dds()
    rng = np.random.default_rng(4)
    stamps = T0 + np.arange(200) * MS
    for s in stamps:
        q = cubic(s) + rng.normal(0, 2e-6, 7)
        r.js.publish(_state_msg(s, q, cubic(s, 1) + rng.normal(0, 1e-3, 7)))
        time.sleep(0.0005)
    assert r.spin_until(lambda: len(r.got["b"]) >= 200, 60.0)  # (the tail by the pause timer)
    sig = np.array([[jb.max_jerk_sigma for jb in m.links] for m in r.got["b"]])
    assert (sig > 0).all()
    for bad, words in (
        ({"estimator__delay": -0.5}, "estimator.delay must be finite and >= 0"),
        ({"estimator__time_base": "periodic"}, "estimator.time_base must be one of"),
        ({"limit_confidence": float("nan")}, "limit_confidence must be finite and >= 0"),
        ({"estimator__window": 2}, "estimator.window (2) must be 0 (self-tuned)"),
        ({"estimator__degree": 5}, "needs a fixed estimator.window"),
    ):
        ((ok, reason),) = _set(r, **bad)
        assert not ok and words in reason, (bad, reason)
    n = len(r.got["b"])
    t = int(stamps[-1] + 10 * MS)
    jet = joint_jet(IIWA.joint_names, t, cubic(t), np.array([cubic(t, k) for k in (1, 2, 3)]))
    r.jet.publish(jet)
    assert r.spin_until(lambda: len(r.got["b"]) > n, 20.0)
    assert all(jb.max_jerk_sigma == 0.0 for jb in r.got["b"][-1].links)


def test_node_publishes_held_states_that_a_joint_jet_time_jump_answered(dds):
    """A JointJet 5 s before the last one is a time jump: the 50 held JointState samples
    are answered one-sided and published at once (with estimator.timeout 30 s no pause timer
    would; they used to wait in the handler for the next JointState), before the jet's own
    output."""
    from hyperkin_ros.messages import joint_jet

    def jet(t):
        t = int(t)
        return joint_jet(IIWA.joint_names, t, cubic(t), np.array([cubic(t, k) for k in (1, 2, 3)]))

    r = dds(**{"estimator.timeout": "30.0"})
    stamps = T0 + np.arange(120) * MS
    r.jet.publish(jet(T0 - MS))  # (the JointJet stream's last stamp)
    assert r.spin_until(lambda: len(r.got["b"]) >= 1, 20.0)
    for s in stamps:
        r.js.publish(_state_msg(s, cubic(s), cubic(s, 1)))
        time.sleep(0.0005)
    assert r.spin_until(lambda: len(r.got["b"]) >= 71, 60.0)
    r.spin_until(lambda: False, 0.5)
    assert len(r.got["b"]) == 71  # 50 held (delay 0.05 s at 1 kHz)
    r.jet.publish(jet(T0 - 5000 * MS))
    assert r.spin_until(lambda: len(r.got["b"]) >= 122 and len(r.got["f"]) >= 122, 20.0)
    r.spin_until(lambda: False, 0.3)
    want = [T0 - MS] + stamps.tolist() + [T0 - 5000 * MS]
    assert _stamps(r.got["b"]) == want and _stamps(r.got["f"]) == want


def test_node_pause_timer_counts_from_the_last_accepted_state(dds):
    """Rejected JointStates (NaN positions, every 20 ms) after 120 good ones are no samples:
    the pause timer answers the 50 held ones 0.1 s (estimator.timeout) after the last good one
    while the rejected ones keep coming (it used to count from the last message of any kind,
    so a stream of bad messages held them for as long as it lasted)."""
    r = dds()
    stamps = T0 + np.arange(120) * MS
    for s in stamps:
        r.js.publish(_state_msg(s, cubic(s), cubic(s, 1)))
        time.sleep(0.0005)
    assert r.spin_until(lambda: len(r.got["b"]) >= 70, 60.0)
    bad = np.full(7, np.nan)
    end, t = time.monotonic() + 3.0, int(stamps[-1])
    while time.monotonic() < end and len(r.got["b"]) < 120:
        t += 20 * MS
        r.js.publish(_state_msg(t, bad, bad))
        r.spin_until(lambda: False, 0.02)
    assert _stamps(r.got["b"]) == stamps.tolist()


def test_node_refuses_to_start_with_a_bad_estimator_parameter(tmp_path):
    from hyperkin_ros.demo import node_command

    for arg, words in (
        ("estimator.delay:=-1.0", "estimator.delay must be finite and >= 0"),
        ("estimator.time_base:=sometimes", "estimator.time_base must be one of"),
        ("limit_confidence:=-2.0", "limit_confidence must be finite and >= 0"),
    ):
        p = subprocess.run(
            node_command() + ["--ros-args", "-p", "use_bundled_model:=true", "-p", arg],
            capture_output=True,
            text=True,
            timeout=120,
        )
        lines = [x for x in p.stderr.splitlines() if x.strip()]
        assert p.returncode == 1 and len(lines) == 1 and words in lines[0], p.stderr
