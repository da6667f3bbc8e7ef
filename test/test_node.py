"""The hyperkin node in-process over DDS (plain rclpy, no launch).

Each test module gets its own rclpy Context; the process uses a private ROS domain
(set by `make test`, or chosen here from the PID) with localhost-only discovery.
"""

import os
import time
from pathlib import Path

os.environ.setdefault("ROS_DOMAIN_ID", str(110 + os.getpid() % 100))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import numpy as np  # noqa: E402
import pytest  # noqa: E402

rclpy = pytest.importorskip("rclpy")
from conftest import twin_nodes  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from hyperkin_msgs.msg import JerkBoundArray, JointJet, MotionFieldArray  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402
from visualization_msgs.msg import Marker, MarkerArray  # noqa: E402

from hyperkin_ros import bounds  # noqa: E402
from hyperkin_ros.kinematics import KinematicModel  # noqa: E402
from hyperkin_ros.messages import joint_jet, ns_to_stamp  # noqa: E402
from hyperkin_ros.node import HyperkinNode, make_executor  # noqa: E402
from hyperkin_ros.resources import bundled_urdf  # noqa: E402

URDF = Path(__file__).parent / "urdf"
IIWA = KinematicModel.from_urdf(str(bundled_urdf()))
COUNT = [0]


class Harness:
    """A hyperkin node + a peer node (publishers, collecting subscribers) on one executor."""

    def __init__(self, context, overrides=(), ns=None):
        COUNT[0] += 1
        self.ns = ns or f"/t{COUNT[0]}"  # every harness in its own namespace: no cross-talk
        overrides = [
            ("use_bundled_model", True),
            ("joint_jet_topic", "joint_jet"),
            ("joint_states_topic", "joint_states"),
        ] + list(overrides)
        self.node = HyperkinNode(
            context=context,
            namespace=self.ns,
            parameter_overrides=[Parameter(k, value=v) for k, v in overrides],
        )
        self.peer = rclpy.create_node(f"peer{COUNT[0]}", namespace=self.ns, context=context)
        self.got = {"fields": [], "bounds": [], "markers": [], "diag": []}
        sub = self.peer.create_subscription
        sub(MotionFieldArray, "hyperkin/motion_fields", self.got["fields"].append, 100)
        sub(JerkBoundArray, "hyperkin/jerk_bounds", self.got["bounds"].append, 100)
        sub(MarkerArray, "hyperkin/markers", self.got["markers"].append, 100)
        sub(DiagnosticArray, "/diagnostics", self.got["diag"].append, 10)
        self.jet = self.peer.create_publisher(JointJet, "joint_jet", 100)
        self.js = self.peer.create_publisher(JointState, "joint_states", 100)
        self.ex = make_executor("events", context=context)
        self.ex.add_node(self.node)
        self.ex.add_node(self.peer)
        matched = self.spin_until(  # (discovery can take seconds on a loaded machine)
            lambda: (
                self.jet.get_subscription_count()
                and self.js.get_subscription_count()
                and self.node.pub_bounds.get_subscription_count()
                and self.node.pub_fields.get_subscription_count()
                and self.node.pub_markers.get_subscription_count()
            ),
            20,
        )
        assert matched, "the peer and the node did not match within 20 s"

    def spin_until(self, pred, timeout=5.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return True
            self.ex.spin_once(timeout_sec=0.01)
        return bool(pred())

    def settle(self, seconds=0.05):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.005)

    def wait_outputs(self, n, timeout=5.0):
        ok = self.spin_until(
            lambda: len(self.got["fields"]) >= n and len(self.got["bounds"]) >= n, timeout
        )
        assert ok, f"expected {n} outputs, got {len(self.got['fields'])}/{len(self.got['bounds'])}"

    def close(self):
        self.ex.shutdown(timeout_sec=0.5) if hasattr(self.ex, "shutdown") else None
        self.node.destroy_node()
        self.peer.destroy_node()


@pytest.fixture
def make(context):
    made = []

    def factory(**overrides):
        h = Harness(context, overrides=list(overrides.items()))
        made.append(h)
        return h

    yield factory
    for h in made:
        h.close()


def random_jet(rng, n, model=IIWA):
    # (a joint without limits, continuous or prismatic, is drawn in [-pi, pi])
    q = rng.uniform(
        np.where(np.isfinite(model.lower), model.lower, -np.pi),
        np.where(np.isfinite(model.upper), model.upper, np.pi),
    )
    d = rng.normal(size=(n, model.dof)) * np.array([1.0, 2.0, 5.0, 10.0, 20.0, 40.0][:n])[:, None]
    return q, d


def check_against_model(
    fm, bm, q, d, stamp_ns, model=IIWA, links=None, estimated=False, rtol=0.0, atol=1e-12
):
    """Compare every published number with KinematicModel / bounds (1e-12 by default)."""
    n = d.shape[0]
    f = model.motion_fields(q, d)
    b = bounds.field_bounds(model, f, orders=tuple(range(1, min(n, 3) + 1)))
    names = links or model.link_names[1:]
    sec, nsec = divmod(stamp_ns, 10**9)
    for msg in (fm, bm):
        assert msg.header.frame_id == model.root
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (sec, nsec)
    assert fm.order == n and fm.estimated is estimated
    assert [lm.link for lm in fm.links] == list(names) == [jb.link for jb in bm.links]
    origin = f.origin()
    w = f.angular_velocity()
    dw = f.angular_acceleration() if n >= 2 else np.zeros_like(w)

    def close(got, want):
        np.testing.assert_allclose(
            np.asarray(got, float), np.asarray(want, float), rtol=rtol, atol=atol
        )

    for lm, jb in zip(fm.links, bm.links):
        i = model.link_names.index(lm.link)
        close(lm.phi, f.phi[i].reshape(-1))
        close(lm.a, f.a[i].reshape(-1))
        for j, attr in enumerate(("linear_velocity", "linear_acceleration", "linear_jerk")):
            v = getattr(lm, attr)
            close([v.x, v.y, v.z], origin[i, j] if j < n else np.zeros(3))
        for attr, want in (("angular_velocity", w[i]), ("angular_acceleration", dw[i])):
            v = getattr(lm, attr)
            close([v.x, v.y, v.z], want)
        close([jb.max_speed], [b.norm(1)[i]])
        if n >= 2:
            close([jb.max_acceleration], [b.norm(2)[i]])
        if n >= 3:
            close([jb.max_jerk], [b.norm(3)[i]])
            p = [jb.point.x, jb.point.y, jb.point.z]
            if lm.link in b.no_geometry:  # nothing to bound: 0 at the link origin
                close(p, f.pose[i, :3, 3])
            elif rtol == 0:
                close(p, b.point(3)[i])
            elif (
                lm.link not in b.no_geometry
            ):  # near-ties between vertices may pick another maximiser: check it is one
                close([np.linalg.norm(f.at(lm.link, p)[2])], [b.norm(3)[i]])
        else:
            assert jb.max_jerk == 0.0 and not jb.exceeded
        for x in (
            jb.max_jerk,
            jb.limit,
            jb.margin,
            jb.max_speed,
            jb.max_acceleration,
            jb.point.x,
            jb.point.y,
            jb.point.z,
        ):
            assert np.isfinite(x)
    assert bm.any_exceeded == any(jb.exceeded for jb in bm.links)


@pytest.mark.parametrize("order", [1, 3, 5])
def test_joint_jet_fields_match_model(make, order):
    h = make(order=order, marker_max_rate=0.0)
    rng = np.random.default_rng(order)
    samples = []
    for i in range(4):
        q, d = random_jet(rng, order)
        stamp = 1_700_000_000 * 10**9 + i * 1_000_123
        names = list(IIWA.joint_names)
        perm = rng.permutation(len(names))  # any joint order, plus a joint the model does not know
        msg = joint_jet(
            [names[k] for k in perm] + ["gripper_finger"],
            stamp,
            np.r_[q[perm], 0.02],
            np.c_[d[:, perm], np.zeros(order)],
        )
        samples.append((q, d, stamp))
        h.jet.publish(msg)
    h.wait_outputs(4)
    h.spin_until(lambda: len(h.got["markers"]) >= 4)  # (published after the two outputs)
    h.settle()
    assert len(h.got["fields"]) == len(h.got["bounds"]) == 4  # exactly one output per input
    assert len(h.got["markers"]) == 4
    for (q, d, stamp), fm, bm in zip(samples, h.got["fields"], h.got["bounds"]):
        check_against_model(fm, bm, q, d, stamp)
    assert h.node.handler.unknown_joints["gripper_finger"] == 4
    assert sum(h.node.handler.rejected.values()) == 0


def test_markers_are_built_only_while_someone_subscribes(make):
    """~/markers is lazy (as image_transport is): with no subscriber nothing is built or
    published; once one subscribes, every sample (marker_max_rate 0) gets its MarkerArray."""
    h = make(order=3, marker_max_rate=0.0)
    h.peer.destroy_subscription(
        [s for s in h.peer.subscriptions if s.topic_name.endswith("/markers")][0]
    )
    assert h.spin_until(lambda: h.node.pub_markers.get_subscription_count() == 0)
    rng = np.random.default_rng(5)
    for i in range(3):
        h.jet.publish(joint_jet(IIWA.joint_names, 1000 + i, *random_jet(rng, 3)))
    h.wait_outputs(3)
    assert h.node.markers_published == 0 and h.node.handler.accepted == 3
    got = []
    h.peer.create_subscription(MarkerArray, "hyperkin/markers", got.append, 100)
    assert h.spin_until(lambda: h.node.pub_markers.get_subscription_count() == 1)
    for i in range(2):
        h.jet.publish(joint_jet(IIWA.joint_names, 2000 + i, *random_jet(rng, 3)))
    h.wait_outputs(5)
    assert h.spin_until(lambda: len(got) == 2) and h.node.markers_published == 2
    assert len(got[0].markers) == 3 * len(IIWA.link_names[1:])


def test_limits_links_and_markers_at_run_time(make):
    h = make(order=3, jerk_limit=1.0, marker_max_rate=0.0)
    rng = np.random.default_rng(3)
    q, d = random_jet(rng, 3)
    h.jet.publish(joint_jet(IIWA.joint_names, 1000, q, d))
    h.wait_outputs(1)
    bm = h.got["bounds"][-1]
    for jb in bm.links:
        assert jb.limit == 1.0 and jb.exceeded == (jb.max_jerk > 1.0)
        assert jb.margin == pytest.approx(1.0 - jb.max_jerk, abs=1e-12)
    assert bm.any_exceeded
    # invalid values are refused with a reason, valid ones apply to the next sample
    bad = [
        ("jerk_limit", -2.0),
        ("links", ["no_such_link"]),
        ("links", ["iiwa_link_7", "iiwa_link_7"]),
        ("jerk_limits.iiwa_link_7", float("nan")),
        ("marker_time_scale", 0.0),
    ]
    for name, value in bad:
        r = h.node.set_parameters([Parameter(name, value=value)])[0]
        assert not r.successful and r.reason, (name, r)
    assert h.node.set_parameters([Parameter("order", value=4)])[0].successful is False  # read-only
    for name, value in [
        ("jerk_limit", 0.0),
        ("jerk_limits.iiwa_link_7", 1e6),
        ("jerk_limits.iiwa_link_6", 1e-3),
        ("links", ["iiwa_link_6", "iiwa_link_7"]),
        ("publish_markers", False),
    ]:
        assert h.node.set_parameters([Parameter(name, value=value)])[0].successful, name
    h.jet.publish(joint_jet(IIWA.joint_names, 2000, q, d))
    h.wait_outputs(2)
    h.settle()
    fm, bm = h.got["fields"][-1], h.got["bounds"][-1]
    check_against_model(fm, bm, q, d, 2000, links=["iiwa_link_6", "iiwa_link_7"])
    j6, j7 = bm.links
    assert (j6.limit, j7.limit) == (1e-3, 1e6) and j6.exceeded and not j7.exceeded
    # markers disabled for the second sample: the arrows of the first, then one DELETEALL that
    # clears them from RViz; arrows carry a lifetime of a few marker periods (a dead node's vanish)
    assert len(h.got["markers"]) == 2
    arrows, cleared = h.got["markers"]
    assert [m.action for m in cleared.markers] == [Marker.DELETEALL]
    assert {m.action for m in arrows.markers} == {Marker.ADD}
    lifetime = {m.lifetime.sec + m.lifetime.nanosec * 1e-9 for m in arrows.markers}
    assert len(lifetime) == 1 and lifetime.pop() == pytest.approx(h.node.marker_lifetime())
    assert 0 < h.node.marker_lifetime() <= 1.0


def _bad_jets():
    names = list(IIWA.joint_names)
    q, d = np.zeros(7), np.ones((3, 7))

    def jet(**kw):
        m = joint_jet(names, 5 * 10**9, q, d)
        for k, v in kw.items():
            setattr(m, k, v)
        return m

    nan_q = q.copy()
    nan_q[2] = np.nan
    return [
        ("length_mismatch", jet(position=[0.0] * 6)),
        ("length_mismatch", jet(acceleration=[0.0] * 8)),
        ("length_mismatch", jet(acceleration=[], jerk=[1.0] * 7)),
        ("missing_derivatives", jet(jerk=[])),
        ("non_finite", jet(position=list(nan_q))),
        ("non_finite", jet(velocity=[float("inf")] + [0.0] * 6)),
        ("missing_joint", jet(name=names[:6] + ["other"])),
        ("duplicate_joint", jet(name=names[:6] + [names[0]])),
        ("empty", JointJet()),
        ("non_finite_output", jet(velocity=[1e300] * 7, acceleration=[1e300] * 7)),
    ]


def test_bad_joint_jets_rejected_then_next_good_processed(make):
    h = make(order=3)
    handler = h.node.handler
    rng = np.random.default_rng(11)
    stamp = 10 * 10**9
    n_out = 0
    for reason, bad in _bad_jets():
        before = handler.rejected[reason]
        stamp += 10**6
        bad.header.stamp = ns_to_stamp(stamp)  # same stamp as the good one after it (allowed)
        h.jet.publish(bad)
        q, d = random_jet(rng, 3)
        h.jet.publish(joint_jet(IIWA.joint_names, stamp, q, d))
        n_out += 1
        h.wait_outputs(n_out)
        h.settle(0.02)
        assert handler.rejected[reason] == before + 1, reason
        assert len(h.got["fields"]) == len(h.got["bounds"]) == n_out, (
            reason
        )  # nothing for the bad one
        check_against_model(h.got["fields"][-1], h.got["bounds"][-1], q, d, stamp)
    # stamps going backwards
    before = handler.rejected["stamp_backwards"]
    h.jet.publish(joint_jet(IIWA.joint_names, stamp - 10**6, q, d))
    h.jet.publish(joint_jet(IIWA.joint_names, stamp + 10**6, q, d))
    h.wait_outputs(n_out + 1)
    h.settle(0.02)
    assert handler.rejected["stamp_backwards"] == before + 1 and len(h.got["fields"]) == n_out + 1
    # /diagnostics carries the counters (a status published after all of the above)
    from collections import Counter

    want = Counter(reason for reason, _ in _bad_jets())
    want["stamp_backwards"] += 1
    h.got["diag"].clear()
    h.node.publish_diagnostics()
    assert h.spin_until(
        lambda: any(s.name.startswith("hyperkin") for a in h.got["diag"] for s in a.status)
    )
    status = [s for a in h.got["diag"] for s in a.status if s.name.startswith("hyperkin")][-1]
    values = {kv.key: kv.value for kv in status.values}
    for reason, count in want.items():
        assert int(values[f"rejected.{reason}"]) == count, reason
    assert int(values["rejected"]) == sum(want.values())
    assert int(values["accepted"]) == int(values["published"]) == n_out + 1
    assert values["links_over_limit"] == "" and int(values["inputs_lost"]) == 0
    assert 0.0 <= float(values["processing_p50_ms"]) <= float(values["processing_p99_ms"]) < 1000.0
    assert float(values["input_rate_hz"]) >= 0.0 and values["model"] == "bundled iiwa7"


def _poly_traj(rng, dof, degree=3):
    coef = rng.normal(size=(degree + 1, dof)) * np.array([1.0, 0.5, 0.5, 0.5])[: degree + 1, None]
    from math import factorial

    def at(t, k=0):
        return sum(
            coef[j] * t ** (j - k) * factorial(j) / factorial(j - k) for j in range(k, degree + 1)
        )

    return at


@pytest.mark.parametrize("with_velocity", [False, True])
def test_joint_states_estimated_on_polynomial_at_irregular_stamps(make, with_velocity):
    h = make(order=3, **{"estimator.window": 12})
    rng = np.random.default_rng(5 + with_velocity)
    at = _poly_traj(rng, IIWA.dof)
    t0 = 1_700_000_000 * 10**9
    stamps = t0 + np.cumsum(rng.integers(600_000, 1_400_000, size=40))
    warm = (
        3 if with_velocity else 3
    )  # min samples: degree + 1 = 4 (pos), 2 (pos + vel) → rejected before
    for s in stamps:
        t = (s - t0) * 1e-9
        msg = JointState()
        msg.header.stamp = ns_to_stamp(int(s))
        msg.name = list(IIWA.joint_names) + ["gripper"]
        msg.position = list(at(t)) + [0.0]
        if with_velocity:
            msg.velocity = list(at(t, 1)) + [0.0]
        h.js.publish(msg)
    need = 4 if not with_velocity else 2
    n_expected = len(stamps) - (need - 1)
    h.wait_outputs(n_expected)
    h.settle(0.05)
    assert len(h.got["fields"]) == n_expected
    assert h.node.handler.rejected["estimator_warmup"] == need - 1
    del warm
    # Stated tolerance: derivatives come from a degree-3 fit of a cubic (exact up to rounding
    # amplified by ~(2/h)^3, h ≈ 10 ms): compare at 1e-6 relative + 1e-6 absolute.
    for s, fm, bm in list(zip(stamps[need - 1 :], h.got["fields"], h.got["bounds"]))[12:]:
        t = (s - t0) * 1e-9
        d = np.array([at(t, k) for k in (1, 2, 3)])
        check_against_model(fm, bm, at(t), d, int(s), estimated=True, rtol=1e-6, atol=1e-6)


def test_joint_state_bad_inputs(make):
    h = make(order=2, **{"estimator.window": 6})
    handler = h.node.handler
    names = list(IIWA.joint_names)
    t = [10**9]

    def js(pos=None, vel=None, name=None, dt=10**6):
        t[0] += dt
        m = JointState()
        m.header.stamp = ns_to_stamp(t[0])
        m.name = names if name is None else name
        m.position = [0.1 * t[0] * 1e-9] * 7 if pos is None else pos
        m.velocity = [] if vel is None else vel
        return m

    for _ in range(3):
        h.js.publish(js())
    h.wait_outputs(1)
    n = len(h.got["fields"])
    cases = [
        ("length_mismatch", js(pos=[0.0] * 5)),
        ("length_mismatch", js(vel=[0.0] * 3)),
        ("non_finite", js(pos=[float("nan")] * 7)),
        ("missing_joint", js(name=[f"x{i}" for i in range(7)])),  # (a part: merged)
        ("duplicate_joint", js(name=names[:-1] + names[:1])),
        ("empty", JointState()),
        ("stamp_backwards", js(dt=-5 * 10**6)),
        ("stamp_backwards", js(dt=0)),
    ]
    t[0] += 10 * 10**6  # later than every bad stamp
    for reason, bad in cases:
        before = handler.rejected[reason]
        h.js.publish(bad)
        h.js.publish(js())
        n += 1
        h.wait_outputs(n)
        h.settle(0.02)
        assert handler.rejected[reason] == before + 1, reason
        assert len(h.got["fields"]) == n, reason
        assert h.got["fields"][-1].estimated


def test_robot_description_topic_swaps_model_and_refuses_bad_ones(make, context):
    h = make(robot_description_topic="robot_description", use_bundled_model=False)
    latched = QoSProfile(
        depth=1,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )
    pub = h.peer.create_publisher(String, "robot_description", latched)
    assert h.node.handler.model is None
    h.jet.publish(joint_jet(IIWA.joint_names, 1, np.zeros(7), np.zeros((3, 7))))
    assert h.spin_until(lambda: h.node.handler.rejected["no_model"] == 1)
    planar_xml = (URDF / "planar_2r.urdf").read_text()
    pub.publish(String(data=planar_xml))
    assert h.spin_until(lambda: h.node.handler.model is not None)
    planar = h.node.handler.model
    assert planar.joint_names == ("joint1", "joint2")
    q, d = np.array([0.3, -0.4]), np.array([[0.5, 1.0], [0.1, 0.2], [3.0, -1.0]])
    h.jet.publish(joint_jet(planar.joint_names, 2, q, d))
    h.wait_outputs(1)
    check_against_model(h.got["fields"][-1], h.got["bounds"][-1], q, d, 2, model=planar)
    texts = [
        (URDF / b).read_text()
        for b in ("broken_not_xml.urdf", "broken_cycle.urdf", "broken_xxe.urdf")
    ]
    for k, text in enumerate(texts + ["<robot name='empty'/>"]):
        pub.publish(String(data=text))  # (keep-last 1 on the latched topic: one at a time)
        assert h.spin_until(lambda: h.node.models_refused == k + 1), (k, h.node.models_refused)
    assert h.node.handler.model is planar  # old model kept
    h.jet.publish(joint_jet(planar.joint_names, 3, q, d))
    h.wait_outputs(2)
    # the robot_description parameter: a bad URDF is refused, a good one swaps atomically
    r = h.node.set_parameters([Parameter("robot_description", value="<robot name='x'><link")])[0]
    assert not r.successful and "URDF" in r.reason
    assert h.node.set_parameters([Parameter("jerk_limits.link2", value=5.0)])[0].successful
    assert h.node.handler.config.jerk_limits == {"link2": 5.0}
    r = h.node.set_parameters([Parameter("robot_description", value=bundled_urdf().read_text())])[
        0
    ]
    assert r.successful, r.reason
    assert h.node.handler.model.joint_names == IIWA.joint_names
    assert h.node.handler.config.jerk_limits == {}  # the planar link's limit does not carry over
    q7, d7 = random_jet(np.random.default_rng(1), 3)
    h.jet.publish(joint_jet(IIWA.joint_names, 4, q7, d7))
    h.wait_outputs(3)
    check_against_model(h.got["fields"][-1], h.got["bounds"][-1], q7, d7, 4)


# ------------------------------------------ the steady JointJet stream (jet_input.SteadyJetReader)
def _raw(names, stamp_ns, q, d, seq=0, frame_id=""):
    from rclpy.serialization import serialize_message

    return bytes(serialize_message(joint_jet(names, stamp_ns, q, d, frame_id=frame_id, seq=seq)))


@pytest.mark.parametrize("order", [1, 2, 3, 5])
def test_steady_stream_takes_the_steady_reader_and_matches_model(make, order):
    """A stream of one layout (permuted names + an unknown joint) goes through the steady reader
    after its first sample; every output still equals KinematicModel / bounds to 1e-12, limits
    included."""
    h = make(order=order, publish_markers=False, jerk_limit=4.0)
    rng = np.random.default_rng(20 + order)
    names = list(IIWA.joint_names)
    perm = rng.permutation(7)
    samples = []
    for i in range(42):
        q, d = random_jet(rng, order)
        d *= 0.2 if i % 3 else 2.0  # some samples under, some over the limit
        stamp = 1_700_000_000 * 10**9 + i * 1_000_003
        samples.append((q, d, stamp))
        h.jet.publish(
            joint_jet(
                [names[k] for k in perm] + ["gripper"],
                stamp,
                np.r_[q[perm], 0.1],
                np.c_[d[:, perm], np.ones(order)],
                seq=i + 1,
            )
        )
        if i < 12:  # paced, as a robot's stream (a first burst is drained as a batch instead) ...
            h.wait_outputs(i + 1)
    h.wait_outputs(42)  # ... then a burst of 30, drained by the steady reader
    h.settle()
    assert len(h.got["fields"]) == len(h.got["bounds"]) == 42
    assert h.node.steady_samples == 41  # all but the first, whose acceptance builds the reader
    for (q, d, stamp), fm, bm in zip(samples, h.got["fields"], h.got["bounds"]):
        check_against_model(fm, bm, q, d, stamp)
        if order >= 3:
            for jb in bm.links:
                assert jb.limit == 4.0 and jb.exceeded == (jb.max_jerk > 4.0)
    if order >= 3:
        assert any(bm.any_exceeded for bm in h.got["bounds"]) and not all(
            bm.any_exceeded for bm in h.got["bounds"]
        )
    handler = h.node.handler
    assert (
        handler.unknown_joints["gripper"] == 42
        and handler.accepted == 42
        and handler.lost_seq == 0
    )


def _adversarial_stream(rng, order, model=IIWA):
    """(label, CDR bytes or a parameter change) of a JointJet stream that keeps leaving and
    re-entering the steady reader's conditions."""
    names = list(model.joint_names)
    perm = rng.permutation(len(names))
    lay_a = [names[k] for k in perm] + ["gripper"]  # the main layout

    t = 5 * 10**9
    seq = 0
    out = []

    def jet(
        layout=lay_a, scale=1.0, dt=10**6, q=None, d=None, seq_step=1, frame_id="", patch=None
    ):
        nonlocal t, seq
        t += dt
        seq += seq_step
        qq, dd = random_jet(rng, order, model) if q is None else (q, d)
        dd = dd * scale
        if layout is lay_a:
            qm, dm = np.r_[qq[perm], 0.3], np.c_[dd[:, perm], rng.normal(size=order)]
        else:
            col = [layout.index(nm) for nm in names]
            qm, dm = np.zeros(len(layout)), np.zeros((order, len(layout)))
            qm[col], dm[:, col] = qq, dd
        data = bytearray(_raw(layout, t, qm, dm, seq=max(seq, 0), frame_id=frame_id))
        if patch:
            patch(data)
        return bytes(data)

    for i in range(6):
        out.append(("good", jet(scale=0.1 if i % 2 else 3.0)))
    out.append(("equal stamp", jet(dt=0)))
    out.append(("backwards", jet(dt=-5 * 10**5)))
    out.append(("good", jet(dt=10**6)))
    q, d = random_jet(rng, order, model)
    q[1] = np.nan
    out.append(("nan joint", jet(q=q, d=d)))
    q, d = random_jet(rng, order, model)
    d[-1, 0] = np.inf
    out.append(("inf derivative", jet(q=q, d=d)))
    out.append(
        (
            "nan unknown joint",
            jet(
                patch=lambda b: b.__setitem__(
                    slice(*_unknown_position_slot(bytes(b), len(lay_a))),
                    np.array([np.nan]).tobytes(),
                )
            ),
        )
    )
    out.append(("good", jet()))
    out.append(("overflow", jet(scale=1e300)))
    out.append(("seq gap", jet(seq_step=5)))
    out.append(("seq restart", jet(seq_step=-20)))
    out.append(("long pause", jet(dt=3 * 10**9)))
    out.append(
        (
            "bad nanosec",
            jet(
                patch=lambda b: b.__setitem__(slice(8, 12), (1_500_000_000).to_bytes(4, "little"))
            ),
        )
    )
    out.append(("other layout", jet(layout=names)))
    out.append(("back to the main layout", jet()))
    out.append(("another frame_id", jet(frame_id="world")))
    out.append(("good", jet()))
    out.append(("param", ("jerk_limit", 0.5)))
    out.append(("good", jet()))
    out.append(("param", ("links", [model.link_names[-1], model.link_names[2]])))
    out.append(("good", jet()))
    out.append(("good", jet(scale=5.0)))
    out.append(("param", (f"jerk_limits.{model.link_names[-1]}", float("inf"))))
    out.append(("good", jet(scale=5.0)))
    out.append(("param", ("links", [])))
    out.append(("param", ("jerk_limit", 0.0)))
    for _ in range(3):
        out.append(("good", jet()))
    return out


def _unknown_position_slot(data: bytes, k: int):
    """Byte range of position[k - 1] (the unknown joint's position) in a JointJet's CDR."""
    from hyperkin_ros.wire import joint_layout

    lay = joint_layout(data, "JointJet")
    at = lay.doff + 8 * (lay.arrays["position"][0] + k - 1)
    return at, at + 8


@pytest.mark.parametrize(
    "order, urdf",
    [
        (1, None),
        (3, None),
        (5, None),
        (3, "prismatic_rpy.urdf"),
        (2, "dual_arm.urdf"),
        (3, "panda_like.urdf"),
        (4, "primitives.urdf"),
    ],
)
def test_steady_reader_publishes_what_the_general_checks_publish(context, order, urdf):
    """Two nodes take the same CDR stream, one with the steady reader and one without: the
    messages (deserialised), /diagnostics counters and loss accounting are the same, sample by
    sample, through rejections, layout changes, seq gaps and restarts and parameter changes."""
    from rclpy.serialization import deserialize_message

    model = IIWA if urdf is None else KinematicModel.from_urdf(str(URDF / urdf))
    extra = [] if urdf is None else [Parameter("urdf_path", value=str(URDF / urdf))]
    nodes, got = [], []
    for k, fast in enumerate((True, False)):
        node = HyperkinNode(
            context=context,
            namespace=f"/fastab{order}{k}{(urdf or 'iiwa').split('.')[0]}",
            parameter_overrides=[
                Parameter("use_bundled_model", value=True),
                Parameter("order", value=order),
                Parameter("jerk_limit", value=3.0),
                Parameter("joint_jet_topic", value="unused_in"),
                # (no /diagnostics in the run: it resets last_over and the period counters
                # whenever a node's period is due, at different samples for the two nodes)
                Parameter("diagnostics_period", value=3600.0),
            ]
            + extra,
        )
        assert node.handler.model.joint_names == model.joint_names
        node.use_steady_reader = fast
        sink = []
        node.pub_bounds.publish = lambda b, s=sink: s.append((JerkBoundArray, b))
        node.pub_fields.publish = lambda b, s=sink: s.append((MotionFieldArray, b))
        nodes.append(node)
        got.append(sink)
    fast, general = nodes
    rng = np.random.default_rng(order)
    stream = _adversarial_stream(rng, order, model)
    try:
        for label, item in stream:
            for node in nodes:
                if label == "param":
                    param = (
                        Parameter(item[0], Parameter.Type.STRING_ARRAY, item[1])
                        if isinstance(item[1], list)
                        else Parameter(item[0], value=item[1])
                    )
                    assert node.set_parameters([param])[0].successful, item
                else:
                    node._on_joint_jet(item)
            assert len(got[0]) == len(got[1]), label
            for (ta, a), (tb, b) in zip(got[0][-2:], got[1][-2:]):
                assert ta is tb and deserialize_message(a, ta) == deserialize_message(b, tb), label
            ha, hb = fast.handler, general.handler
            state = lambda node, h: (  # noqa: E731
                h.accepted,
                dict(h.rejected),
                dict(h.unknown_joints),
                h.lost_seq,
                h.seq_restarts,
                dict(h.suspected_lost),
                h.stream_gaps,
                h.last_jet_stamp,
                dict(h.accepted_by_input),
                node.published,
                node.last_over,
                node.inputs_in_period,
            )
            assert state(fast, ha) == state(general, hb), label
        assert general.steady_samples == 0
        assert (
            fast.steady_samples >= len([x for x in stream if x[0] == "good"]) // 2
        )  # really exercised
        assert (
            fast.handler.rejected["stamp_backwards"] == 1
            and fast.handler.rejected["non_finite"] == 3
        )
        assert (
            fast.handler.lost_seq == 4
            and fast.handler.seq_restarts == 1
            and fast.handler.stream_gaps == 1
        )
        assert (
            fast.handler.rejected["bad_stamp"] == 1
            and fast.handler.rejected["non_finite_output"] == 1
        )
    finally:
        for node in nodes:
            node.destroy_node()


def test_marker_subscriber_count_is_asked_once_per_marker_period(context):
    """With no ~/markers subscriber the count is asked at most once per marker period (not per
    sample); a subscriber that appears gets a MarkerArray from the next period on."""
    node = HyperkinNode(
        context=context,
        namespace="/markerdue",
        parameter_overrides=[
            Parameter("use_bundled_model", value=True),
            Parameter("marker_max_rate", value=20.0),
        ],
    )
    try:
        subs, asked = [0], [0]

        def count():
            asked[0] += 1
            return subs[0]

        node.pub_markers.get_subscription_count = count
        due = [t for t in np.arange(0.0, 1.0, 0.001) if node.markers_due(t)]
        assert due == [] and 19 <= asked[0] <= 21  # 1000 samples at 1 kHz, 20 Hz markers
        subs[0] = 1
        t0 = 1.0
        first = next(t for t in np.arange(t0, t0 + 0.2, 0.001) if node.markers_due(t))
        assert first - t0 <= 0.05 + 1e-9  # within one marker period
    finally:
        node.destroy_node()


@pytest.mark.parametrize(
    "order, urdf, links",
    [
        (3, None, []),
        (1, None, ["iiwa_link_7", "iiwa_link_2"]),  # not one slice of the model's links
        (5, None, ["iiwa_link_3", "iiwa_link_4", "iiwa_link_ee"]),
        (2, "dual_arm.urdf", []),
        (3, "prismatic_rpy.urdf", ["tool", "l1"]),
        (4, "primitives.urdf", []),
    ],
)
def test_steady_step_bytes_equal_general_path_bytes(context, order, urdf, links):
    """The steady step (node.steady: one compiled call per JointJet) and the general path
    (decode, checks, link_outputs, OutputWriter) publish byte-identical JerkBoundArray and
    MotionFieldArray messages for the same stream — over and under the jerk limit, permuted
    names with an unknown joint, a non-contiguous link selection — and both equal the messages
    built from link_outputs directly; with compiled code on, the steady node used the compiled
    entry for all but the first sample."""
    from hyperkin_ros.node.outputs import OutputWriter
    from hyperkin_ros.pipeline import Workspace, link_outputs

    model = IIWA if urdf is None else KinematicModel.from_urdf(str(URDF / urdf))
    extra = [] if urdf is None else [Parameter("urdf_path", value=str(URDF / urdf))]
    if links:
        extra.append(Parameter("links", Parameter.Type.STRING_ARRAY, links))
    nodes, got = twin_nodes(
        context,
        f"/stepab{order}{len(links)}{(urdf or 'iiwa').split('.')[0]}",
        [Parameter("order", value=order), Parameter("jerk_limit", value=4.0)] + extra,
    )
    fast, general = nodes
    names = list(model.joint_names)
    rng = np.random.default_rng(order + 10 * len(links))
    perm = rng.permutation(len(names))
    ws = Workspace(model, order, links or None, 4.0)
    writer = OutputWriter(ws.link_names, model.root, order)
    n_msgs, expected = 40, []
    try:
        for i in range(n_msgs):
            q, d = random_jet(rng, order, model)
            d = d * (0.05 if i % 3 else 2.0)  # some samples over the limit, most not
            stamp = 10**9 + i * 10**6
            raw = _raw(
                [names[j] for j in perm] + ["gripper"],
                stamp,
                np.r_[q[perm], 0.1],
                np.c_[d[:, perm], np.ones(order)],
                seq=i + 1,
            )
            for node in nodes:
                node._on_joint_jet(raw)
            lo = link_outputs(ws, q, d)
            expected.append(
                ("bounds", writer.bounds.messages(writer.bounds.encode(lo, [stamp]))[0])
            )
            expected.append(
                ("fields", writer.fields.messages(writer.fields.encode(lo, [stamp], 0))[0])
            )
        assert len(got[0]) == len(got[1]) == 2 * n_msgs
        assert got[0] == got[1]  # byte for byte, sample by sample, bounds first
        assert got[0] == expected
        from rclpy.serialization import deserialize_message

        from hyperkin_msgs.msg import JerkBoundArray

        sig = [
            jb.max_jerk_sigma
            for t, b in got[0]
            if t == "bounds"
            for jb in deserialize_message(b, JerkBoundArray).links
        ]
        assert sig and set(sig) == {0.0}  # exact JointJet input: max_jerk_sigma 0
        flags = {b[-1] for t, b in got[0] if t == "bounds"}  # any_exceeded of each sample
        assert flags == ({0, 1} if order >= 3 else {0})  # (no jerk below order 3: no limit)
        assert fast.steady_samples == n_msgs - 1 and general.steady_samples == 0
        assert fast.handler.accepted == general.handler.accepted == n_msgs
        step = fast._reader.step
        from hyperkin_ros._jit import AVAILABLE

        assert (step._call is not None) == AVAILABLE
    finally:
        for node in nodes:
            node.destroy_node()


def test_steady_step_failure_falls_back_to_the_general_path(context, monkeypatch):
    """A steady step that raises (not expected: an optimisation only) is switched off with one
    warning; that message and the following ones take the general path, all published, none
    counted as an error."""
    from hyperkin_ros.node import steady

    node = HyperkinNode(
        context=context,
        namespace="/stepfail",
        parameter_overrides=[
            Parameter("use_bundled_model", value=True),
            Parameter("publish_markers", value=False),
            Parameter("joint_jet_topic", value="unused_in"),
            Parameter("diagnostics_period", value=3600.0),
        ],
    )
    sink = []
    node.pub_bounds.publish = lambda b: sink.append(b)
    node.pub_fields.publish = lambda b: sink.append(b)
    calls = [0]

    def broken(self, raw, last):
        calls[0] += 1
        raise RuntimeError("broken step")

    monkeypatch.setattr(steady.SteadyStep, "step", broken)
    rng = np.random.default_rng(5)
    try:
        for i in range(5):
            q, d = random_jet(rng, 3)
            node._on_joint_jet(_raw(IIWA.joint_names, 10**9 + i * 10**6, q, d, seq=i + 1))
        assert calls[0] == 1  # tried once, on the 2nd message, then off
        assert node.handler.accepted == 5 and node.published == 5 and len(sink) == 10
        assert node.handler.rejected["compute_error"] == 0 and node.steady_samples == 0
        assert not node.use_steady_reader
    finally:
        node.destroy_node()
