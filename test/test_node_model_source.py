"""Where the node's robot model comes from (issue 13), over real DDS without launch.

The default follows ``robot_description`` (relative, transient local) as robot_state_publisher
and ros2_control do.  A separate publisher process (:class:`DescriptionPublisher`) publishes a
UR5-like URDF whose ``package://`` meshes cannot be resolved, before and after the node starts;
its JointJet/JointState streams give outputs with the UR5's links and numbers (KinematicModel
and hyperkin_ros.bounds with the fallback capsules); a bad URDF published later is refused and
the old model kept; ``robot_description_timeout`` falls back to the bundled iiwa with a WARN
(``0``: waits forever, diagnostics ERROR), and a description arriving later replaces it.

Every node under test has a name of its own: /diagnostics is one global topic on which other
test nodes of the domain publish "hyperkin..." statuses too, so :func:`_status` takes only
the status "<that name>: motion fields" (README "Diagnostics").
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("ROS_DOMAIN_ID", str(110 + os.getpid() % 100))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import numpy as np  # noqa: E402
import pytest  # noqa: E402

rclpy = pytest.importorskip("rclpy")
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

import test_node_behaviour  # noqa: E402
from hyperkin_ros.demo import node_command  # noqa: E402
from hyperkin_ros.kinematics import KinematicModel  # noqa: E402
from hyperkin_ros.messages import joint_jet  # noqa: E402
from hyperkin_ros.node import HyperkinNode  # noqa: E402
from test_node_behaviour import (  # noqa: E402
    IIWA,
    NodeProcess,
    Peer,
    _name,
    _sample,
    check_outputs,
)

URDF = Path(__file__).parent / "urdf"
UR5_PATH = URDF / "ur5_like.urdf"
UR5 = KinematicModel.from_urdf(str(UR5_PATH))

PUBLISHER = r"""
import sys
import rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

rclpy.init()
node = rclpy.create_node("description_publisher")
latched = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
pub = node.create_publisher(String, sys.argv[1], latched)
print("up", flush=True)
for line in sys.stdin:  # one file path per line; its text is published (DDS serves late joiners)
    with open(line.strip()) as fh:
        pub.publish(String(data=fh.read()))
    print("published", flush=True)
"""


class DescriptionPublisher:
    """A separate process that publishes URDF files on ``topic`` (transient local, reliable,
    depth 1: what robot_state_publisher offers), one per :meth:`publish`."""

    def __init__(self, topic: str):
        self.proc = subprocess.Popen(
            [sys.executable, "-c", PUBLISHER, topic],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout.readline().strip() == "up"

    def publish(self, path) -> None:
        self.proc.stdin.write(f"{path}\n")
        self.proc.stdin.flush()
        assert self.proc.stdout.readline().strip() == "published"

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            self.proc.wait(timeout=20)


@pytest.fixture
def publishers():
    made = []

    def start(topic):
        made.append(DescriptionPublisher(topic))
        return made[-1]

    yield start
    for p in made:
        p.close()


def _named(name: str) -> list[str]:
    """ROS arguments that name the node ``name`` and keep its outputs where Peer listens
    (``<ns>/hyperkin/...``: the node's private topics follow its name)."""
    args = ["--ros-args", "-r", f"__node:={name}"]
    for topic in ("motion_fields", "jerk_bounds", "markers"):
        args += ["-r", f"~/{topic}:=hyperkin/{topic}"]
    return args


def _node(context, ns, name, **params):
    """An in-process node named ``name`` in namespace ``ns``."""
    over = {
        "joint_jet_topic": "jet",
        "joint_states_topic": "js",
        "publish_markers": False,
        "diagnostics_period": 0.2,
        # JointState is best effort by default: under load DDS may drop some of a burst, and
        # the tests count outputs per input exactly (README "QoS": the override)
        f"qos_overrides.{ns}/js.subscription.reliability": "reliable",
        **params,
    }
    return HyperkinNode(
        context=context,
        cli_args=_named(name),
        namespace=ns,
        parameter_overrides=[Parameter(k, value=v) for k, v in over.items()],
    )


def _status(peer, name, pred, timeout=20.0, proc=None):
    """The first DiagnosticStatus on /diagnostics of the node named ``name`` (status
    "<name>: motion fields") for which ``pred(status, values)``."""
    found, want = [], f"{name}: motion fields"

    def look():
        for arr in peer.got["d"]:
            for st in arr.status:
                if st.name == want:
                    values = {kv.key: kv.value for kv in st.values}
                    if pred(st, values):
                        found.append((st, values))
                        return True
        return False

    assert peer.spin_until(look, timeout, proc), "no such /diagnostics status"
    return found[0]


def _level(st) -> int:
    return st.level if isinstance(st.level, int) else int.from_bytes(st.level, "little")


def _ur5_jet_answered(peer, stamp, count):
    """One UR5 JointJet at ``stamp``: the ``count``-th output has the UR5's links and numbers."""
    q, d = _sample(np.random.default_rng(stamp % 1000), model=UR5)
    peer.jet.publish(joint_jet(UR5.joint_names, stamp, q, d))
    peer.outputs(count)
    fm, bm = peer.got["f"][count - 1], peer.got["b"][count - 1]
    assert [lm.link for lm in fm.links] == list(UR5.link_names[1:])
    check_outputs(fm, bm, UR5, q, d, stamp, missing_mesh="warn")
    # the capsules contain the link origins: each jerk bound >= |jerk of the origin|
    origin_jerk = np.linalg.norm(UR5.motion_fields(q, d).origin()[1:, 2], axis=1)
    assert all(jb.max_jerk >= j for jb, j in zip(bm.links, origin_jerk))


def test_description_published_before_the_node_starts(context, publishers):
    """robot_description published (transient local, by another process) before a node with
    default model parameters (but a long timeout) starts: the node takes it (diagnostics name
    the topic as the source, hardware_id the URDF's robot name, status name "<node name>:
    motion fields"), and the UR5's JointJet and JointState streams give outputs with its links:
    every one of 120 JointStates (past the 64-sample warm-up and the 50 held for the default
    delay, the last answered by the pause timer) once, in stamp order."""
    ns = "/" + _name("before")
    pub = publishers(f"{ns}/robot_description")
    pub.publish(UR5_PATH)
    # (the default 2 s fallback would race DDS discovery on a loaded 2-core machine)
    name = _name("hk")
    node = _node(context, ns, name, robot_description_timeout=60.0)
    peer = Peer(context, ns, node)
    try:
        peer.connected()
        t0 = time.monotonic()
        st, values = _status(peer, name, lambda st, v: v["model"] != "none")
        print(f"\nmodel after {time.monotonic() - t0:.2f} s: {values['model']}")
        assert values["model"] == f"robot_description topic {ns}/robot_description"
        assert st.name == f"{name}: motion fields" and st.hardware_id == "ur5_like"
        _ur5_jet_answered(peer, 10**9, 1)
        # JointState: a cubic in time per joint (the estimator is exact for it), reliable
        js = peer.node.create_publisher(JointState, "js", QoSProfile(depth=200))
        assert peer.spin_until(lambda: js.get_subscription_count() == 1)
        (info,) = peer.node.get_subscriptions_info_by_topic(f"{ns}/js")
        assert info.qos_profile.reliability.name == "RELIABLE", info.qos_profile
        rng = np.random.default_rng(5)
        c = rng.normal(size=(4, UR5.dof)) * np.array([[0.5], [0.4], [0.3], [0.2]])
        for k in range(120):
            t = k * 1e-3
            q = c[0] + c[1] * t + c[2] * t**2 / 2 + c[3] * t**3 / 6
            v = c[1] + c[2] * t + c[3] * t**2 / 2
            m = JointState(name=list(UR5.joint_names), position=q.tolist(), velocity=v.tolist())
            m.header.stamp.sec, m.header.stamp.nanosec = 2, k * 10**6
            js.publish(m)
            peer.settle(0.002)
        assert peer.spin_until(lambda: len(peer.got["f"]) >= 1 + 120)
        peer.settle(0.3)
        est = peer.got["f"][1:]
        assert all(m.estimated for m in est)
        assert [(m.header.stamp.sec, m.header.stamp.nanosec) for m in est] == [
            (2, k * 10**6) for k in range(120)
        ]
        assert all([lm.link for lm in m.links] == list(UR5.link_names[1:]) for m in est)
        del peer.got["d"][:]  # the statuses of the period after the stream
        st, values = _status(peer, name, lambda st, v: True)
        assert _level(st) == 0 and st.message.startswith("ok: "), st.message
        assert values["published"] == str(len(peer.got["f"])) and values["rejected"] == str(
            int(values["rejected.estimator_warmup"])
        ), values
    finally:
        peer.close()


def test_description_after_start_waits_forever_then_refuses_bad_ones(
    context, publishers, tmp_path
):
    """robot_description_timeout 0 and nothing published: no fallback, diagnostics ERROR "no
    robot model: waiting for robot_description on <topic> (...)" for longer than the default
    timeout, samples rejected no_model.  Then the UR5 published: its outputs.  Then a URDF that
    is not a tree and one whose mesh is a (sparse) 3 GB file: both refused (models_refused, the
    reason naming the file and the cap), the UR5 kept and still answered."""
    ns = "/" + _name("after")
    name = _name("hk")
    node = _node(context, ns, name, robot_description_timeout=0.0)
    peer = Peer(context, ns, node)
    try:
        peer.connected()
        peer.jet.publish(joint_jet(IIWA.joint_names, 10**9, *_sample(np.random.default_rng(1))))
        t0 = time.monotonic()
        st, values = _status(peer, name, lambda st, v: v["rejected.no_model"] == "1")
        peer.settle(max(0.0, 2.5 - (time.monotonic() - t0)))  # past the default 2 s timeout
        n0 = len(peer.got["d"])
        st, values = _status(peer, name, lambda st, v: True and len(peer.got["d"]) > n0)
        assert _level(st) == 2 and st.message == (
            f"no robot model: waiting for robot_description on {ns}/robot_description "
            "(robot_description_timeout 0: no fallback)"
        ), st.message
        assert values["model"] == "none" and st.hardware_id == "none"
        assert peer.got["f"] == []
        pub = publishers(f"{ns}/robot_description")
        pub.publish(UR5_PATH)
        _status(peer, name, lambda st, v: v["model"] != "none")
        _ur5_jet_answered(peer, 2 * 10**9, 1)
        pub.publish(URDF / "broken_cycle.urdf")
        st, values = _status(peer, name, lambda st, v: v["models_refused"] == "1")
        assert "cycle" in values["model_refused_reason"].lower(), values
        big = tmp_path / "huge.stl"
        with open(big, "wb") as fh:
            fh.truncate(3 * 2**30)  # sparse: nothing written
        hostile = tmp_path / "hostile.urdf"
        hostile.write_text(
            UR5_PATH.read_text().replace(
                "package://ur_description/meshes/ur5/collision/forearm.stl", f"file://{big}"
            )
        )
        pub.publish(hostile)
        st, values = _status(peer, name, lambda st, v: v["models_refused"] == "2")
        reason = values["model_refused_reason"]
        assert str(big) in reason and "3221225472 bytes" in reason, reason
        assert "over the cap of 67108864 bytes (64 MiB)" in reason, reason
        assert values["model"] == f"robot_description topic {ns}/robot_description"
        _ur5_jet_answered(peer, 3 * 10**9, 2)
    finally:
        peer.close()


def test_timeout_falls_back_to_the_bundled_model_then_a_description_replaces_it(
    context, publishers, tmp_path, monkeypatch
):
    """The node process with default model parameters and robot_description_timeout 1 s, no
    description: after ~1 s a WARN in its log says it uses the bundled iiwa7, diagnostics name
    that source, iiwa samples are answered; a UR5 description published later replaces it."""
    ns, name = _name("fallback"), _name("hk")
    # (NodeProcess adds a --ros-args section of its own after these)
    monkeypatch.setattr(test_node_behaviour, "node_command", lambda: node_command() + _named(name))
    np_ = NodeProcess(
        tmp_path,
        ns,
        use_bundled_model="false",
        robot_description_timeout=1.0,
        diagnostics_period=0.2,
    )
    peer = Peer(context, f"/{ns}")
    try:
        np_.wait_ready()
        peer.connected(proc=np_.proc)
        st, values = _status(peer, name, lambda st, v: v["model"] != "none", proc=np_.proc)
        assert values["model"] == "bundled iiwa7 (fallback: no robot_description within 1 s)"
        assert st.hardware_id == "iiwa7"
        warn = [ln for ln in np_.log().splitlines() if "using the bundled iiwa7" in ln]
        assert len(warn) == 1 and "[WARN]" in warn[0], np_.log()
        assert f"no robot_description on /{ns}/robot_description within 1 s" in warn[0]
        q, d = _sample(np.random.default_rng(2))
        peer.jet.publish(joint_jet(IIWA.joint_names, 10**9, q, d))
        peer.outputs(1, proc=np_.proc)
        check_outputs(peer.got["f"][0], peer.got["b"][0], IIWA, q, d, 10**9)
        pub = publishers(f"/{ns}/robot_description")
        pub.publish(UR5_PATH)
        _status(peer, name, lambda st, v: v["model"].startswith("robot_description topic"))
        _ur5_jet_answered(peer, 2 * 10**9, 2)
        log = np_.log()
        assert (
            "6 mesh(es) not found, bounded with the fallback capsule (bounds.capsule_radius) "
            "instead: base_link (package://ur_description/meshes/ur5/collision/base.stl), "
            "shoulder_link (" in log
        ), log
    finally:
        peer.close()
        np_.close()


def test_description_subscription_qos_and_when_there_is_none(context):
    """In the graph: a default node subscribes <ns>/robot_description reliable and transient
    local (what robot_state_publisher offers; history and depth are not in DDS discovery data);
    with use_bundled_model, urdf_path or robot_description_topic "" it does not subscribe."""
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    peer = rclpy.create_node(_name("graph"), context=context)
    cases = [
        ({}, 1),
        ({"use_bundled_model": True}, 0),
        ({"urdf_path": str(UR5_PATH)}, 0),
        ({"robot_description_topic": ""}, 0),
    ]
    nodes = []
    try:
        for params, want in cases:
            ns = "/" + _name("graph")
            nodes.append(_node(context, ns, _name("hk"), **params))
            topic = f"{ns}/robot_description"
            end = time.monotonic() + 10
            infos = []
            while time.monotonic() < end:
                infos = peer.get_subscriptions_info_by_topic(topic)
                if len(infos) >= want and (want or time.monotonic() > end - 8):
                    break
                time.sleep(0.05)
            assert len(infos) == want, (params, infos)
            for info in infos:
                qos = info.qos_profile
                assert qos.reliability == ReliabilityPolicy.RELIABLE
                assert qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
    finally:
        for n in nodes:
            n.destroy_node()
        peer.destroy_node()
