"""The node beside a real robot stack (issue 13), over DDS with real publishers: best-effort
/joint_states, incompatible QoS, two robots in two namespaces, time jumps, diagnostics that
say what is wrong, the parameter file in any namespace, start-up errors in one line."""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

os.environ.setdefault("ROS_DOMAIN_ID", str(20 + os.getpid() % 60))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import yaml  # noqa: E402

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from hyperkin_msgs.msg import JerkBoundArray, JointJet, MotionFieldArray  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from hyperkin_ros.demo import node_command  # noqa: E402
from hyperkin_ros.kinematics import KinematicModel  # noqa: E402
from hyperkin_ros.messages import joint_jet, ns_to_stamp  # noqa: E402
from hyperkin_ros.node import HyperkinNode, make_executor  # noqa: E402
from hyperkin_ros.node.params import PARAMETERS  # noqa: E402
from hyperkin_ros.resources import bundled_urdf  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
URDF = ROOT / "test" / "urdf"
IIWA = KinematicModel.from_urdf(str(bundled_urdf()))
COUNT = [0]


class Rig:
    """Hyperkin nodes and one peer node (publishers, recording subscribers) on one executor."""

    def __init__(self, context):
        COUNT[0] += 1
        self.ctx, self.k = context, COUNT[0]
        self.peer = rclpy.create_node(f"field_peer{self.k}", context=context)
        self.ex = make_executor("events", context=context)
        self.ex.add_node(self.peer)
        self.nodes, self.got = [], {}

    def node(self, ns, **params):
        n = HyperkinNode(
            context=self.ctx,
            namespace=ns,
            parameter_overrides=[
                Parameter(k, value=v) for k, v in {"use_bundled_model": True, **params}.items()
            ],
        )
        self.ex.add_node(n)
        self.nodes.append(n)
        return n

    def record(self, mtype, topic, depth=1000):
        box = self.got.setdefault(topic, [])
        self.peer.create_subscription(mtype, topic, box.append, depth)
        return box

    def spin_until(self, pred, timeout=10.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return True
            self.ex.spin_once(timeout_sec=0.01)
        return bool(pred())

    def settle(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.005)

    def status(self, node):
        """The node's next /diagnostics status (published now, after everything before)."""
        box = self.got.setdefault("/diagnostics", [])
        box.clear()
        node.publish_diagnostics()
        name = f"{node.get_name()}: motion fields"
        assert self.spin_until(lambda: any(s.name == name for a in box for s in a.status))
        s = [s for a in box for s in a.status if s.name == name][-1]
        return s, {kv.key: kv.value for kv in s.values}

    def close(self):
        self.ex.shutdown(timeout_sec=0.5)
        for n in self.nodes:
            n.destroy_node()
        self.peer.destroy_node()


@pytest.fixture
def rig(context):
    r = Rig(context)
    r.record(DiagnosticArray, "/diagnostics", 50)
    yield r
    r.close()


def _byte(level) -> int:
    return level if isinstance(level, int) else int.from_bytes(level, "little")


def _level(status) -> int:
    return _byte(status.level)


OK, WARN, ERROR = (
    _byte(x) for x in (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR)
)


def _jet(rng, model):
    return rng.uniform(-1, 1, model.dof), rng.normal(size=(3, model.dof))


def test_best_effort_joint_states_connect_by_default(rig):
    """A best-effort JointState publisher (many drivers and simulators) is answered by default."""
    node = rig.node("/be", publish_markers=False, urdf_path=str(bundled_urdf()))
    out = rig.record(JerkBoundArray, "/be/hyperkin/jerk_bounds")
    pub = rig.peer.create_publisher(
        JointState,
        "/be/joint_states",
        QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT),
    )
    assert rig.spin_until(
        lambda: pub.get_subscription_count() > 0 and node.pub_bounds.get_subscription_count()
    )
    t0 = 10**10
    for i in range(40):
        msg = JointState(name=list(IIWA.joint_names), position=list(0.01 * i * np.ones(7)))
        msg.header.stamp = ns_to_stamp(t0 + i * 10**7)
        pub.publish(msg)
        rig.settle(0.01)
    assert rig.spin_until(lambda: len(out) >= 20)
    assert node.handler.accepted_by_input["joint_states"] == len(out) >= 20
    status, values = rig.status(node)
    assert _level(status) == OK, status.message
    assert values["qos_incompatible"] == ""


def test_incompatible_qos_is_an_error_naming_the_policy(rig):
    """A best-effort JointJet publisher cannot reach the reliable JointJet subscription: DDS does
    not connect them; /diagnostics says ERROR and names RELIABILITY."""
    node = rig.node("/incompat", publish_markers=False)
    pub = rig.peer.create_publisher(
        JointJet,
        "/incompat/joint_jet",
        QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT),
    )
    assert rig.spin_until(lambda: "joint_jet" in node.qos_incompatible, 15)
    status, values = rig.status(node)
    assert _level(status) == ERROR
    assert "incompatible QoS on joint_jet: RELIABILITY" in status.message
    assert values["qos_incompatible"] == "joint_jet:RELIABILITY"
    assert pub.get_subscription_count() == 0


def test_two_robots_in_two_namespaces(rig):
    """Relative default topics: two nodes in /r1 and /r2 with different robots each take their
    own joint_jet and publish under their own namespace, frame ids prefixed by frame_prefix."""
    planar = KinematicModel.from_urdf(str(URDF / "planar_2r.urdf"))
    a = rig.node("/r1", publish_markers=False, frame_prefix="r1/", urdf_path=str(bundled_urdf()))
    b = rig.node(
        "/r2", publish_markers=False, frame_prefix="r2/", urdf_path=str(URDF / "planar_2r.urdf")
    )
    got = {
        ns: rig.record(MotionFieldArray, f"/{ns}/hyperkin/motion_fields") for ns in ("r1", "r2")
    }
    pubs = {
        ns: rig.peer.create_publisher(JointJet, f"/{ns}/joint_jet", 100) for ns in ("r1", "r2")
    }
    assert rig.spin_until(
        lambda: (
            all(p.get_subscription_count() for p in pubs.values())
            and a.pub_fields.get_subscription_count()
            and b.pub_fields.get_subscription_count()
        )
    )
    rng = np.random.default_rng(3)
    sent = {}
    for i in range(5):
        for ns, model in (("r1", IIWA), ("r2", planar)):
            q, d = _jet(rng, model)
            sent.setdefault(ns, []).append((q, d))
            pubs[ns].publish(joint_jet(model.joint_names, 10**9 * (i + 1), q, d))
    assert rig.spin_until(lambda: len(got["r1"]) == len(got["r2"]) == 5)
    for ns, model in (("r1", IIWA), ("r2", planar)):
        for fm, (q, d) in zip(got[ns], sent[ns]):
            assert fm.header.frame_id == f"{ns}/{model.root}"
            assert [lm.link for lm in fm.links] == list(model.link_names[1:])
            f = model.motion_fields(q, d)
            np.testing.assert_array_equal(np.array(fm.links[-1].phi), f.phi[-1].ravel())
    assert a.handler.rejected == b.handler.rejected == {}  # neither saw the other robot's stream


def test_time_jump_back_resets_instead_of_rejecting_forever(rig):
    """A bag played with --loop: after a 2 s jump back every later sample is accepted again (was:
    1000 of 1000 rejected as stamp_backwards); time_jumps counts it."""
    node = rig.node("/jump", publish_markers=False)
    out = rig.record(JerkBoundArray, "/jump/hyperkin/jerk_bounds")
    pub = rig.peer.create_publisher(JointJet, "/jump/joint_jet", 1000)
    assert rig.spin_until(
        lambda: pub.get_subscription_count() and node.pub_bounds.get_subscription_count()
    )
    rng = np.random.default_rng(4)
    stamps = [5 * 10**9 + i * 10**7 for i in range(100)] + [
        3 * 10**9 + i * 10**7 for i in range(100)
    ]
    for i, t in enumerate(stamps):
        pub.publish(joint_jet(IIWA.joint_names, t, *_jet(rng, IIWA), seq=i + 1))
        if i % 20 == 0:
            rig.settle(0.01)
    assert rig.spin_until(lambda: len(out) >= 200)
    rig.settle(0.1)
    assert (
        len(out) == 200
        and [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in out] == stamps
    )
    _, values = rig.status(node)
    assert int(values["time_jumps"]) == 1 and int(values["rejected.stamp_backwards"]) == 0


def test_diagnostics_say_what_is_wrong(rig):
    """All samples of another robot rejected → ERROR naming missing_joint and the model's joints;
    a stream that stops → WARN stale; outputs flowing → OK."""
    node = rig.node("/diag", publish_markers=False, **{"diagnostics.stale_timeout": 0.3})
    status, _ = rig.status(node)
    assert _level(status) == WARN and status.message.startswith("no input yet on /diag/joint_")
    pub = rig.peer.create_publisher(JointState, "/diag/joint_states", 100)
    assert rig.spin_until(lambda: pub.get_subscription_count() > 0)
    ur5 = [
        "shoulder_pan_joint",
        "shoulder_lift_joint",
        "elbow_joint",
        "wrist_1_joint",
        "wrist_2_joint",
        "wrist_3_joint",
    ]
    for i in range(30):
        msg = JointState(name=ur5, position=[0.1] * 6)
        msg.header.stamp = ns_to_stamp(10**9 + i * 10**7)
        pub.publish(msg)
    assert rig.spin_until(lambda: node.handler.rejected["missing_joint"] == 30)
    status, values = rig.status(node)
    assert _level(status) == ERROR
    assert status.message.startswith(
        "all 30 samples rejected: missing_joint (model joints ['iiwa_joint_1'"
    )
    assert status.hardware_id == "iiwa7" and int(values["rejected.missing_joint"]) == 30
    jet = rig.peer.create_publisher(JointJet, "/diag/joint_jet", 100)
    assert rig.spin_until(lambda: jet.get_subscription_count() > 0)
    rng = np.random.default_rng(5)
    for i in range(10):
        jet.publish(joint_jet(IIWA.joint_names, 2 * 10**9 + i * 10**6, *_jet(rng, IIWA)))
    assert rig.spin_until(lambda: node.published == 10)
    status, _ = rig.status(node)
    assert _level(status) == OK and status.message.startswith("ok: 10 outputs")
    rig.settle(0.5)
    status, _ = rig.status(node)
    assert _level(status) == WARN and "no input for" in status.message


def test_parameter_file_applies_in_any_namespace(rig, tmp_path):
    """config/hyperkin.yaml is keyed /** so that it applies whatever the node's name and namespace
    (launch namespace, __ns:=/robot1); a copy with order 2 takes effect in /robot1."""
    doc = yaml.safe_load((ROOT / "config" / "hyperkin.yaml").read_text())
    assert list(doc) == ["/**"]
    doc["/**"]["ros__parameters"]["order"] = 2
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(doc))
    node = HyperkinNode(
        context=rig.ctx, namespace="/robot1", cli_args=["--ros-args", "--params-file", str(path)]
    )
    rig.nodes.append(node)
    assert node.get_parameter("order").value == 2 and node.handler.config.order == 2


def test_config_file_mirrors_the_declared_parameters():
    """Every parameter of node.params.PARAMETERS is in config/hyperkin.yaml with its default."""
    doc = yaml.safe_load((ROOT / "config" / "hyperkin.yaml").read_text())["/**"]["ros__parameters"]

    def lookup(name):
        v = doc
        for part in name.split("."):
            v = v[part]
        return v

    for p in PARAMETERS:
        assert lookup(p.name) == p.default, p.name
    assert doc["links"] == []


@pytest.mark.parametrize(
    "args, words",
    [
        (["-p", "executor:=multi"], "executor must be one of events, single, got 'multi'"),
        (["-p", "qos.input_depth:=0"], "qos.input_depth must be >= 1, got 0"),
        (["--params-file", "/nonexistent/hyperkin.yaml"], "/nonexistent/hyperkin.yaml"),
        (["-p", "urdf_path:=/nonexistent.urdf"], "/nonexistent.urdf"),
    ],
)
def test_start_up_errors_are_one_line(args, words):
    proc = subprocess.run(
        node_command() + ["--ros-args"] + args,
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, ROS_DOMAIN_ID=str(90 + os.getpid() % 9)),
    )
    lines = [x for x in proc.stderr.splitlines() if x.strip()]
    assert proc.returncode == 1, proc.stderr
    assert (
        "Traceback" not in proc.stderr and len([x for x in lines if "refusing to start" in x]) == 1
    ), lines
    assert words in proc.stderr, lines


def test_a_tool_frame_is_bounded_by_its_origin_not_zero(rig):
    """iiwa_link_ee has no geometry and no child joint: its bounds are the fields at its origin
    (bounds.point_radius 0), never 0 for a moving frame (was 0 m/s³ while the origin jerked)."""
    node = rig.node("/ee", publish_markers=False, links=["iiwa_link_ee", "iiwa_link_7"])
    out = rig.record(JerkBoundArray, "/ee/hyperkin/jerk_bounds")
    fields = rig.record(MotionFieldArray, "/ee/hyperkin/motion_fields")
    pub = rig.peer.create_publisher(JointJet, "/ee/joint_jet", 100)
    assert rig.spin_until(
        lambda: pub.get_subscription_count() and node.pub_bounds.get_subscription_count()
    )
    rng = np.random.default_rng(6)
    q, d = _jet(rng, IIWA)
    pub.publish(joint_jet(IIWA.joint_names, 10**9, q, d))
    assert rig.spin_until(lambda: out and fields)
    ee, l7 = out[0].links
    o = IIWA.motion_fields(q, d).origin()[IIWA.link_names.index("iiwa_link_ee")]  # (3, 3): v, a, j
    assert ee.link == "iiwa_link_ee" and ee.max_jerk > 0.1
    assert ee.max_jerk == pytest.approx(np.linalg.norm(o[2]), rel=1e-12)
    assert ee.max_speed == pytest.approx(np.linalg.norm(o[0]), rel=1e-12)
    assert ee.max_acceleration == pytest.approx(np.linalg.norm(o[1]), rel=1e-12)
    lj = fields[0].links[0].linear_jerk
    assert ee.max_jerk == pytest.approx(np.linalg.norm([lj.x, lj.y, lj.z]), rel=1e-12)
    assert l7.max_jerk > 0
