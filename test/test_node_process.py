"""The real `hyperkin_node` console script as a subprocess, with a params file, over DDS."""

import os
import signal
import subprocess
import time

os.environ.setdefault("ROS_DOMAIN_ID", str(110 + os.getpid() % 100))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import numpy as np  # noqa: E402
import pytest  # noqa: E402

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from hyperkin_msgs.msg import JerkBoundArray, JointJet, MotionFieldArray  # noqa: E402

from hyperkin_ros.demo import node_command  # noqa: E402
from hyperkin_ros.kinematics import KinematicModel  # noqa: E402
from hyperkin_ros.messages import joint_jet  # noqa: E402
from hyperkin_ros.resources import bundled_urdf  # noqa: E402

PARAMS = """\
hyperkin:
  ros__parameters:
    use_bundled_model: true
    order: 4
    links: [iiwa_link_5, iiwa_link_7]
    jerk_limit: 0.5
    jerk_limits:
      iiwa_link_7: 1000.0
    joint_jet_topic: /{ns}/jet_in
    publish_markers: false
    executor: events
"""


def test_console_script_with_params_file(tmp_path):
    ns = f"proc{os.getpid()}"
    params = tmp_path / "params.yaml"
    params.write_text(PARAMS.format(ns=ns))
    cmd = node_command()
    proc = subprocess.Popen(
        cmd + ["--ros-args", "--params-file", str(params)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("proc_peer", context=ctx)
    got = {"f": [], "b": [], "d": []}
    node.create_subscription(DiagnosticArray, "/diagnostics", got["d"].append, 10)
    node.create_subscription(MotionFieldArray, "/hyperkin/motion_fields", got["f"].append, 10)
    node.create_subscription(JerkBoundArray, "/hyperkin/jerk_bounds", got["b"].append, 10)
    pub = node.create_publisher(JointJet, f"/{ns}/jet_in", 100)
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    model = KinematicModel.from_urdf(str(bundled_urdf()))
    rng = np.random.default_rng(0)
    q, d = rng.uniform(-1, 1, 7), rng.normal(size=(4, 7)) * 3
    try:
        end = time.monotonic() + 120  # (start-up: imports and the compiled kernels' cache)
        while time.monotonic() < end and not (
            pub.get_subscription_count()
            and len(node.get_publishers_info_by_topic("/hyperkin/jerk_bounds"))
        ):
            ex.spin_once(timeout_sec=0.05)
            assert proc.poll() is None, proc.stdout.read()
        time.sleep(0.3)  # let the subscriptions match both ways
        ex.spin_once(timeout_sec=0.05)
        for i in range(3):
            pub.publish(joint_jet(model.joint_names, 10**9 + i, q, d))
        end = time.monotonic() + 30  # (a loaded 2-core machine: seconds, not ms)
        while time.monotonic() < end and (len(got["f"]) < 3 or len(got["b"]) < 3):
            ex.spin_once(timeout_sec=0.05)
        assert len(got["f"]) == 3 and len(got["b"]) == 3
        fm, bm = got["f"][-1], got["b"][-1]
        assert fm.order == 4 and fm.header.frame_id == "iiwa_link_0"
        assert [lm.link for lm in fm.links] == ["iiwa_link_5", "iiwa_link_7"]
        f = model.motion_fields(q, d)
        i7 = model.link_names.index("iiwa_link_7")
        np.testing.assert_allclose(
            np.asarray(fm.links[1].phi), f.phi[i7].reshape(-1), rtol=0, atol=1e-12
        )
        assert [jb.limit for jb in bm.links] == [0.5, 1000.0]
        assert bm.links[0].exceeded == (bm.links[0].max_jerk > 0.5)
        end = time.monotonic() + 5  # /diagnostics at 1 Hz from the node's timer (EventsExecutor)
        while time.monotonic() < end and not any(
            int(dict((kv.key, kv.value) for kv in st.values).get("accepted", 0)) == 3
            for a in got["d"]
            for st in a.status
            if st.name.startswith("hyperkin")
        ):
            ex.spin_once(timeout_sec=0.05)
        status = [st for a in got["d"] for st in a.status if st.name.startswith("hyperkin")]
        assert status, "no /diagnostics from the node"
        values = {kv.key: kv.value for kv in status[-1].values}
        assert values["accepted"] == "3" and values["order"] == "4"
    finally:
        proc.send_signal(signal.SIGINT)  # our own handler: must stop within a few seconds
        try:
            rc = proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = "killed"
        out = proc.stdout.read()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert rc == 0, out
    assert "ready: order 4" in out
