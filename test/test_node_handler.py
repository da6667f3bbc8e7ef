"""The node's pure-python InputHandler and the message adapter, without DDS (fast)."""

import math

import numpy as np
import pytest

from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.node import REASONS, HandlerConfig, InputHandler, Output, Rejection
from hyperkin_ros.resources import bundled_urdf
from hyperkin_ros.wire import JointJetLayout

IIWA = KinematicModel.from_urdf(str(bundled_urdf()))
messages = pytest.importorskip("hyperkin_ros.messages")


class Stamp:
    def __init__(self, sec, nanosec):
        self.sec, self.nanosec = sec, nanosec


class Header:
    def __init__(self, sec=0, nanosec=0):
        self.stamp = Stamp(sec, nanosec)


class Jet:  # duck-typed JointJet: the handler needs no ROS message classes
    def __init__(
        self, name, position, velocity=(), acceleration=(), jerk=(), higher=(), sec=1, nanosec=0
    ):
        self.header = Header(sec, nanosec)
        self.name, self.position, self.velocity = list(name), list(position), list(velocity)
        self.acceleration, self.jerk, self.higher = list(acceleration), list(jerk), list(higher)


def test_handler_accepts_duck_typed_and_matches_model():
    h = InputHandler(IIWA, HandlerConfig(order=3))
    rng = np.random.default_rng(0)
    q, d = rng.normal(size=7), rng.normal(size=(3, 7))
    out = h.handle_joint_jet(Jet(IIWA.joint_names, q, *d))
    assert isinstance(out, Output)
    f = IIWA.motion_fields(q, d)
    np.testing.assert_array_equal(out.phi, f.phi[1:])
    np.testing.assert_allclose(out.origin, f.origin()[1:], rtol=0, atol=1e-12)
    assert out.link_names == IIWA.link_names[1:] and out.frame_id == IIWA.root


def test_config_validation_reasons():
    for bad in (
        HandlerConfig(order=0),
        HandlerConfig(jerk_limit=-1),
        HandlerConfig(jerk_limit=math.nan),
        HandlerConfig(links=("a", "a")),
        HandlerConfig(estimator_window=2),
        HandlerConfig(jerk_limits={"iiwa_link_1": -3.0}),
    ):
        with pytest.raises(ValueError):
            InputHandler(IIWA, bad)
    h = InputHandler(IIWA)
    with pytest.raises(ValueError, match="not in the robot model"):
        h.set_config(HandlerConfig(links=("nope",)))
    assert h.config == HandlerConfig()


def test_fuzz_handler_invariants():
    """Random junk: never raises, a named reason for every rejection, outputs always finite."""
    rng = np.random.default_rng(42)
    h = InputHandler(IIWA, HandlerConfig(order=3, jerk_limit=10.0))
    names = list(IIWA.joint_names)
    pool = [0.0, -0.0, 1.0, 1e-320, 1e308, -1e308, math.nan, math.inf, -math.inf, 3.0]
    accepted = 0
    for i in range(3000):
        k = int(rng.integers(0, 10))
        nm = (
            [names[j % 7] if rng.random() < 0.9 else f"x{j}" for j in rng.permutation(k)]
            if k
            else []
        )
        if rng.random() < 0.5:
            nm = list(rng.permutation(names)) + (["extra"] if rng.random() < 0.3 else [])
        ln = len(nm)

        def arr(p_empty=0.1):
            if rng.random() < p_empty:
                return []
            m = ln if rng.random() < 0.9 else int(rng.integers(0, 12))
            return [
                float(pool[int(rng.integers(0, len(pool)))]) if rng.random() < 0.05 else float(x)
                for x in rng.normal(size=m)
            ]

        msg = Jet(
            nm,
            arr(0.02),
            arr(),
            arr(),
            arr(),
            arr(0.7),
            sec=int(rng.integers(-5, 5)) + i,
            nanosec=int(rng.integers(0, 10**9)) if rng.random() < 0.98 else 10**9 + 5,
        )
        out = h.handle_joint_jet(msg)
        if isinstance(out, Rejection):
            assert out.reason in REASONS
        else:
            accepted += 1
            for x in (
                out.phi,
                out.a,
                out.origin,
                out.max_jerk,
                out.point,
                out.limit,
                out.max_speed,
                out.max_acceleration,
            ):
                assert np.isfinite(x).all()
    assert accepted > 50 and sum(h.rejected.values()) + accepted == 3000


@pytest.mark.parametrize("order", [1, 2, 3, 5])
def test_raw_cdr_equals_rclpy_serialisation(order):
    from hyperkin_msgs.msg import JerkBoundArray, MotionFieldArray
    from rclpy.serialization import deserialize_message

    h = InputHandler(
        IIWA, HandlerConfig(order=order, jerk_limit=2.0, links=("iiwa_link_7", "iiwa_link_2"))
    )
    rng = np.random.default_rng(order)
    out = h.handle_joint_jet(
        Jet(
            IIWA.joint_names,
            rng.normal(size=7),
            *rng.normal(size=(order, 7))[:3],
            higher=rng.normal(size=(order, 7))[3:].ravel(),
            sec=123,
            nanosec=456789,
        )
    )
    out.estimated = True
    ob = messages.OutputBuilder(out.link_names, out.frame_id)
    fm, bm = ob.fill(out)
    fields, bounds = _published_bytes(out)
    assert deserialize_message(fields, MotionFieldArray) == fm
    assert deserialize_message(bounds, JerkBoundArray) == bm
    assert fm.estimated and fm.header.stamp.nanosec == 456789


def test_estimated_sigma_in_raw_cdr_and_rclpy_messages():
    """A noisy JointState stream (self-tuned fit, delay flushed): max_jerk_sigma > 0 reaches both
    the published bytes and OutputBuilder's rclpy messages, equal to the Output's σ."""
    from hyperkin_msgs.msg import JerkBoundArray
    from rclpy.serialization import deserialize_message

    class _O:
        pass

    h = InputHandler(IIWA, HandlerConfig(order=3))
    rng = np.random.default_rng(7)
    outs = []
    for i in range(400):
        t = 10**9 + i * 10**6
        m = _O()
        m.header, m.header.stamp = _O(), _O()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(t, 10**9)
        x = i * 1e-3
        m.name = tuple(IIWA.joint_names)
        m.position = list(0.3 * np.sin(2 * x + np.arange(7)) + rng.normal(0, 2e-6, 7))
        m.velocity = list(0.6 * np.cos(2 * x + np.arange(7)) + rng.normal(0, 1e-3, 7))
        outs += [o for o in h.handle_joint_state_merged(m) if isinstance(o, Output)]
    outs += h.flush_joint_states()
    out = outs[-100]
    assert out.estimated and np.all(out.max_jerk_sigma > 0)
    bm = messages.OutputBuilder(out.link_names, out.frame_id).fill(out)[1]
    sent = deserialize_message(_published_bytes(out)[1], JerkBoundArray)
    assert sent == bm
    assert [b.max_jerk_sigma for b in bm.links] == out.max_jerk_sigma.tolist()


def _published_bytes(out):
    """The bytes the node publishes for an Output (node.outputs.OutputWriter): fields, bounds."""
    from hyperkin_ros.node.outputs import OutputWriter

    sent = {}

    class Pub:
        def __init__(self, key):
            self.key = key

        def publish(self, data):
            sent[self.key] = data

    assert (
        OutputWriter(out.link_names, out.frame_id, out.order).write(
            [out], Pub("bounds"), Pub("fields")
        )
        == 1
    )
    return sent["fields"], sent["bounds"]


@pytest.mark.parametrize("order", [1, 2, 3, 5])
def test_raw_cdr_refilled_in_place_stays_exact(order):
    """Consecutive samples (limit exceeded or not, estimated or not, no limit → margin inf) each
    publish bytes equal to rclpy's serialisation of OutputBuilder's messages."""
    from hyperkin_msgs.msg import JerkBoundArray, MotionFieldArray
    from rclpy.serialization import deserialize_message

    for cfg in (
        HandlerConfig(order=order),
        HandlerConfig(
            order=order, jerk_limit=3.0, links=("iiwa_link_3", "iiwa_link_7", "iiwa_link_1")
        ),
    ):
        h = InputHandler(IIWA, cfg)
        rng = np.random.default_rng(10 + order)
        ob = None
        for k in range(6):
            s = 0.2 if k % 2 else 3.0  # alternate under / over the limit
            out = h.handle_joint_jet(
                Jet(
                    IIWA.joint_names,
                    rng.normal(size=7),
                    *(s * rng.normal(size=(order, 7)))[:3],
                    higher=(s * rng.normal(size=(order, 7)))[3:].ravel(),
                    sec=50 + k,
                    nanosec=1000 + k,
                )
            )
            assert isinstance(out, Output), out
            out.estimated = bool(k % 3 == 1)
            ob = ob or messages.OutputBuilder(out.link_names, out.frame_id)
            fm, bm = ob.fill(out)
            fields, bounds = _published_bytes(out)
            assert deserialize_message(fields, MotionFieldArray) == fm
            assert deserialize_message(bounds, JerkBoundArray) == bm


@pytest.mark.parametrize("order", [1, 2, 3, 5])
def test_raw_markers_equal_rclpy_serialisation(order):
    from rclpy.serialization import deserialize_message, serialize_message
    from visualization_msgs.msg import MarkerArray

    for links in ((), ("iiwa_link_7", "iiwa_link_2")):
        h = InputHandler(IIWA, HandlerConfig(order=order, links=links))
        rng = np.random.default_rng(order)
        ob = rb = None
        for k in range(3):  # the template is refilled in place: every sample must be complete
            out = h.handle_joint_jet(
                Jet(
                    IIWA.joint_names,
                    rng.normal(size=7),
                    *rng.normal(size=(order, 7))[:3],
                    higher=rng.normal(size=(order, 7))[3:].ravel(),
                    sec=100 + k,
                    nanosec=456789 + k,
                )
            )
            ob = ob or messages.OutputBuilder(out.link_names, out.frame_id)
            rb = rb or messages.RawMarkerBuilder(out.link_names, out.frame_id, order)
            assert rb.ok and rb.matches(out.link_names, out.frame_id, order)
            for scale in (0.1, 0.37):
                want = ob.markers(out, scale)
                assert len(want.markers) == min(order, 3) * len(out.link_names)
                # (compared after a round trip: colours are float32 on the wire)
                assert deserialize_message(
                    rb.markers(out, scale), MarkerArray
                ) == deserialize_message(serialize_message(want), MarkerArray)
                got = deserialize_message(rb.markers(out, scale), MarkerArray)
                assert all(
                    (m.header.stamp.sec, m.header.stamp.nanosec) == (100 + k, 456789 + k)
                    for m in got.markers
                )


def test_limits_follow_bounds_check_limits():
    from hyperkin_ros import bounds

    per = {
        "iiwa_link_7": 3.0,
        "iiwa_link_3": math.inf,
        "iiwa_link_5": 0.0,
    }  # 0: inherit the global 1.5
    h = InputHandler(IIWA, HandlerConfig(order=3, jerk_limit=1.5, jerk_limits=per))
    rng = np.random.default_rng(9)
    for _ in range(20):
        q, d = rng.normal(size=7), rng.normal(size=(3, 7)) * 2
        out = h.handle_joint_jet(Jet(IIWA.joint_names, q, *d, sec=_ + 1))
        f = IIWA.motion_fields(q, d)
        chk = bounds.check_limits(
            bounds.field_bounds(IIWA, f),
            bounds.Limits(jerk=1.5, link_jerk={"iiwa_link_7": 3.0, "iiwa_link_3": math.inf}),
        )
        np.testing.assert_array_equal(out.exceeded, chk.exceeded[1:])
        np.testing.assert_allclose(out.margin, chk.margin[1:], rtol=0, atol=1e-12)
        assert out.any_exceeded == bool(chk.exceeded[1:].any())
        lim = dict(zip(out.link_names, out.limit))
        assert (
            lim["iiwa_link_7"] == 3.0 and lim["iiwa_link_3"] == 0.0 and lim["iiwa_link_5"] == 1.5
        )


def test_raw_joint_jet_encoder():
    from hyperkin_msgs.msg import JointJet
    from rclpy.serialization import deserialize_message

    rng = np.random.default_rng(1)
    for order in (1, 3, 6):
        enc = JointJetLayout(IIWA.joint_names, order)
        q, d = rng.normal(size=7), rng.normal(size=(order, 7))
        got = deserialize_message(enc.encode(1_700_000_000_123_456_789, q, d), JointJet)
        assert got == messages.joint_jet(IIWA.joint_names, 1_700_000_000_123_456_789, q, d)


def test_batch_equals_one_by_one():
    """handle_joint_jets (the node's backlog path) gives exactly the per-message results."""
    rng = np.random.default_rng(3)
    names = list(IIWA.joint_names)
    msgs = []
    for i in range(12):
        q, d = rng.normal(size=7), rng.normal(size=(3, 7))
        m = Jet(names, q, *d, sec=10 + i)
        if i == 3:
            m.position[2] = math.nan  # invalid
        if i == 5:  # backwards by 0.5 s (less than time_jump_reset: a bad sample, not a time jump)
            m.header.stamp.sec, m.header.stamp.nanosec = 13, 500_000_000
        if i == 7:
            m.velocity = [1e300] * 7  # overflows in the fields
            m.acceleration = [1e300] * 7
        msgs.append(m)
    for order_cfg in (
        HandlerConfig(order=3, jerk_limit=2.0),
        HandlerConfig(order=3),
        HandlerConfig(order=2, links=("iiwa_link_ee", "iiwa_link_3")),
    ):
        a, b = InputHandler(IIWA, order_cfg), InputHandler(IIWA, order_cfg)
        one = [a.handle_joint_jet(m) for m in msgs]
        many = b.handle_joint_jets(msgs)
        assert [type(x) for x in one] == [type(x) for x in many]
        assert a.rejected == b.rejected and a.accepted == b.accepted == 9
        assert (
            len({id(y.batch) for y in many if isinstance(y, Output)}) == 1
        )  # really computed as one batch
        for x, y in zip(one, many):
            if isinstance(x, Rejection):
                assert x.reason == y.reason
                continue
            for name in (
                "phi",
                "a",
                "origin",
                "max_jerk",
                "point",
                "limit",
                "margin",
                "max_speed",
                "max_acceleration",
                "angular_velocity",
                "angular_acceleration",
            ):
                np.testing.assert_allclose(
                    getattr(y, name), getattr(x, name), rtol=1e-12, atol=1e-12
                )
            assert (x.stamp_sec, x.exceeded.tolist(), x.any_exceeded) == (
                y.stamp_sec,
                y.exceeded.tolist(),
                y.any_exceeded,
            )


def test_batch_of_one_valid_sample():
    rng = np.random.default_rng(4)
    q, d = rng.normal(size=7), rng.normal(size=(3, 7))
    h = InputHandler(IIWA, HandlerConfig(order=3))
    bad, good = Jet(IIWA.joint_names[:3], [0.0] * 3), Jet(IIWA.joint_names, q, *d)
    r = h.handle_joint_jets([bad, good])
    ref = InputHandler(IIWA, HandlerConfig(order=3)).handle_joint_jet(good)
    assert isinstance(r[0], Rejection) and isinstance(r[1], Output)
    for name in ("phi", "origin", "pose_origin", "point", "max_jerk"):
        np.testing.assert_allclose(getattr(r[1], name), getattr(ref, name), rtol=0, atol=1e-12)


def test_raw_joint_jet_encoder_seq():
    from hyperkin_msgs.msg import JointJet
    from rclpy.serialization import deserialize_message

    enc = JointJetLayout(IIWA.joint_names, 3)
    for seq in (0, 1, 2**64 - 1):
        got = deserialize_message(
            enc.encode(5 * 10**9, np.zeros(7), np.ones((3, 7)), seq=seq), JointJet
        )
        assert got.seq == seq


def test_joint_jet_decoder_equals_rclpy():
    """The raw-subscription decoder gives the fields rclpy's deserialisation gives (orders 1..6,
    names, seq), through the cached layout after the first message; bytes that are not a JointJet
    give None (the node rejects them as 'malformed')."""
    from hyperkin_msgs.msg import JointJet
    from rclpy.serialization import deserialize_message, serialize_message

    rng = np.random.default_rng(7)
    from hyperkin_ros.node.jet_input import JointJetDecoder

    dec = JointJetDecoder()
    fields = ("position", "velocity", "acceleration", "jerk", "higher")
    for names in (list(IIWA.joint_names), ["ä", "", "x" * 33], ["j"]):
        for order in (1, 2, 3, 4, 6):
            for k in range(3):
                msg = messages.joint_jet(
                    names,
                    int(rng.integers(0, 2**62)),
                    rng.normal(size=len(names)),
                    rng.normal(size=(order, len(names))),
                    frame_id="w" * order,
                    seq=k * 1000,
                )
                raw = bytes(serialize_message(msg))
                got, ref = dec.decode(raw), deserialize_message(raw, JointJet)
                assert tuple(got.name) == tuple(ref.name) and got.seq == ref.seq
                assert (got.header.stamp.sec, got.header.stamp.nanosec) == (
                    ref.header.stamp.sec,
                    ref.header.stamp.nanosec,
                )
                for f in fields:
                    np.testing.assert_array_equal(
                        np.asarray(getattr(got, f), float), np.asarray(getattr(ref, f))
                    )
    assert dec.cached > 0 and dec.parsed < dec.cached
    good = bytes(serialize_message(messages.joint_jet(["a"], 0, [1.0], [[2.0]])))
    for bad in (
        b"",
        b"\x00\x01\x00\x00",
        good[: len(good) // 2],
        b"\x00\x01\x00\x00" + b"\xff" * 40,
    ):
        assert dec.decode(bad) is None


def test_joint_state_decoder_equals_rclpy():
    """The node's raw JointState subscription reads the fields rclpy's deserialisation gives
    (names, stamp, frame id, position / velocity / effort of any lengths, NaN kept), through the
    cached layout after the first message; bytes that are not a JointState give None; and the
    handler's result from the decoded message equals its result from rclpy's message."""
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import JointState

    from hyperkin_ros.node.jet_input import JointStateDecoder

    rng = np.random.default_rng(8)
    dec = JointStateDecoder()
    fields = ("position", "velocity", "effort")
    for names in (list(IIWA.joint_names), ["ä", "", "x" * 33], ["j"]):
        for lens in ((1, 1, 0), (1, 0, 0), (1, 1, 1), (0, 0, 0)):
            for k in range(3):
                msg = JointState()
                msg.header.stamp.sec, msg.header.stamp.nanosec = k + 5, int(rng.integers(0, 10**9))
                msg.header.frame_id = "f" * sum(lens)
                msg.name = names
                for f, n in zip(fields, lens):
                    v = rng.normal(size=n * len(names))
                    if k == 2 and v.size:
                        v[0] = np.nan
                    setattr(msg, f, v.tolist())
                raw = bytes(serialize_message(msg))
                got, ref = dec.decode(raw), deserialize_message(raw, JointState)
                assert tuple(got.name) == tuple(ref.name)
                assert got.header.frame_id == ref.header.frame_id
                assert (got.header.stamp.sec, got.header.stamp.nanosec) == (
                    ref.header.stamp.sec,
                    ref.header.stamp.nanosec,
                )
                for f in fields:
                    np.testing.assert_array_equal(
                        np.asarray(getattr(got, f), float), np.asarray(getattr(ref, f))
                    )
    assert dec.cached > 0 and dec.parsed < dec.cached
    good = JointState(name=["a"], position=[1.0])
    good = bytes(serialize_message(good))
    for bad in (
        b"",
        b"\x00\x01\x00\x00",
        good[: len(good) // 2],
        b"\x00\x01\x00\x00" + b"\xff" * 40,
    ):
        assert dec.decode(bad) is None
    cfg = HandlerConfig(order=3, estimator_delay=0.0)
    a, b = InputHandler(IIWA, cfg), InputHandler(IIWA, cfg)
    for i in range(90):  # (a 1 kHz clock: the first 63 are the self-tuned fit's warm-up)
        msg = JointState(
            name=list(IIWA.joint_names), position=(0.01 * i + rng.normal(size=7) * 1e-3).tolist()
        )
        msg.header.stamp.sec, msg.header.stamp.nanosec = 1, i * 10**6
        raw = bytes(serialize_message(msg))
        ra = a.handle_joint_state(dec.decode(raw))
        rb = b.handle_joint_state(deserialize_message(raw, JointState))
        assert type(ra) is type(rb)
        if isinstance(ra, Output):
            np.testing.assert_array_equal(ra.max_jerk, rb.max_jerk)
            np.testing.assert_array_equal(ra.derivatives, rb.derivatives)
    assert a.accepted == b.accepted > 20


class JS:  # duck-typed JointState
    def __init__(self, stamp_ns, q):
        self.header = Header(*divmod(stamp_ns, 10**9))
        self.name, self.position, self.velocity = list(IIWA.joint_names), list(q), []


def test_loss_accounting_seq_exact_and_stamp_estimate():
    """seq gaps count exactly (a seq that does not increase is a restart, not loss); without seq,
    stamp gaps against the median period estimate the missing samples (exact for uniform stamps,
    within 2 % + 2 under ±10 % jitter); a gap longer than estimator.timeout is a pause
    (stream_gaps)
    and the JointState estimator resets across it."""
    rng = np.random.default_rng(5)
    h = InputHandler(IIWA, HandlerConfig(order=3, estimator_timeout=0.1))
    q, d = rng.uniform(-1, 1, 7), rng.normal(size=(3, 7))
    keep = rng.random(2000) > 0.3
    keep[:10] = True
    for i in np.flatnonzero(keep):  # seq 1..2000, 30 % dropped
        m = Jet(IIWA.joint_names, q, *d, sec=1, nanosec=int(i) * 100_000)
        m.seq = int(i) + 1
        assert isinstance(h.handle_joint_jet(m), Output)
    assert h.lost_seq == int((~keep).sum()) - 0 and sum(h.suspected_lost.values()) == 0
    m = Jet(IIWA.joint_names, q, *d, sec=2)
    m.seq = 1  # publisher restart
    h.handle_joint_jet(m)
    assert h.seq_restarts == 1 and h.lost_seq == int((~keep).sum())
    # JointState at 1 kHz, uniform stamps: exact
    h = InputHandler(IIWA, HandlerConfig(order=3, estimator_timeout=0.1))
    t0 = 10**9
    for i in np.flatnonzero(keep):
        h.handle_joint_state(JS(t0 + int(i) * 10**6, q))
    assert h.suspected_lost["joint_states"] == int((~keep[: np.flatnonzero(keep)[-1]]).sum())
    # jittered stamps: an estimate
    h = InputHandler(IIWA, HandlerConfig(order=3, estimator_timeout=0.1))
    stamps = t0 + (np.arange(2000) * 1e6 + rng.uniform(-1e5, 1e5, 2000)).astype(np.int64)
    for i in np.flatnonzero(keep):
        h.handle_joint_state(JS(int(stamps[i]), q))
    true = int((~keep[: np.flatnonzero(keep)[-1]]).sum())
    assert abs(h.suspected_lost["joint_states"] - true) <= 0.02 * true + 2, (
        h.suspected_lost,
        true,
    )
    # a long pause: not loss, and the estimator window restarts
    resets, before = h.estimator_resets, h.suspected_lost["joint_states"]
    h.handle_joint_state(JS(int(stamps[-1]) + 5 * 10**8, q))
    assert (
        h.stream_gaps == 1
        and h.suspected_lost["joint_states"] == before
        and h.estimator_resets == resets + 1
    )


@pytest.mark.parametrize("stream", ["joint_jet", "joint_states"])
def test_time_jump_back_restarts_the_stream(stream):
    """A stamp more than time_jump_reset before the last accepted one (a bag played with --loop, a
    simulation reset) is a time jump: the stream state restarts (estimator window, stamps, loss
    trackers), time_jumps counts it, and the samples after it are accepted; a smaller step back
    stays a stamp_backwards rejection."""
    rng = np.random.default_rng(8)
    h = InputHandler(IIWA, HandlerConfig(order=3, estimator_window=8, time_jump_reset=1.0))
    q, d = rng.uniform(-1, 1, 7), rng.normal(size=(3, 7))

    def send(t_ns):
        if stream == "joint_jet":
            return h.handle_joint_jet(
                Jet(IIWA.joint_names, q, *d, sec=t_ns // 10**9, nanosec=t_ns % 10**9)
            )
        return h.handle_joint_state(JS(t_ns, q))

    t0 = 100 * 10**9
    outs = [send(t0 + k * 10**7) for k in range(20)]
    assert isinstance(outs[-1], Output)
    last = t0 + 19 * 10**7
    small = send(last - 5 * 10**8)  # 0.5 s back: rejected
    assert isinstance(small, Rejection) and small.reason == "stamp_backwards" and h.time_jumps == 0
    resets = h.estimator_resets
    after = [
        send(last - 2 * 10**9 + k * 10**7) for k in range(20)
    ]  # 2 s back: a jump, then a stream
    assert h.time_jumps == 1 and "before the last accepted" in h.last_time_jump
    assert h.rejected["stamp_backwards"] == 1
    if stream == "joint_jet":
        assert all(isinstance(o, Output) for o in after)
    else:  # the window starts over: warm-up rejections, then outputs again
        assert [type(o) for o in after[:3]] == [Rejection] * 3 and all(
            isinstance(o, Output) for o in after[8:]
        )
        assert all(o.reason == "estimator_warmup" for o in after if isinstance(o, Rejection))
    assert h.estimator_resets == resets  # (the restart is the jump's, not a timeout's)
    assert sum(h.suspected_lost.values()) == 0 and h.lost_seq == 0
