"""A robot's joints split over two JointState publishers, over real DDS into a node process.

The node (``hyperkin_node``, a separate process) subscribes ``js``; this process publishes the
iiwa's joints 1-4 best effort and 5-7 reliable, as two drivers would, at shared stamps, and
collects ``~/motion_fields`` and ``~/jerk_bounds``.  Expected: one output per instant, only after
both halves arrived, equal (1e-12) to what an InputHandler computes from the unsplit stream,
which in turn matches the exact cubic trajectory (its estimator is exact for cubics).  The
default self-tuned estimator at ``estimator.delay`` 0: the split groups and the unsplit
reference both fit at their newest sample with StreamEstimator (before its first tuning).
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("ROS_DOMAIN_ID", str(110 + os.getpid() % 100))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import numpy as np  # noqa: E402
import pytest  # noqa: E402

rclpy = pytest.importorskip("rclpy")
from builtin_interfaces.msg import Time  # noqa: E402
from hyperkin_msgs.msg import JerkBoundArray, MotionFieldArray  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from hyperkin_ros.kinematics import KinematicModel  # noqa: E402
from hyperkin_ros.node import HandlerConfig, InputHandler, Output, make_executor  # noqa: E402
from hyperkin_ros.resources import bundled_urdf  # noqa: E402
from test_node_behaviour import NodeProcess  # noqa: E402

IIWA = KinematicModel.from_urdf(str(bundled_urdf()))
T0 = 1000 * 10**9
MS = 10**6
ARM, WRIST = [0, 1, 2, 3], [4, 5, 6]


def cubic(t_ns, c):
    """q and q' of q(t) = Σ c_k (t - T0)^k at ``t_ns`` (exact)."""
    x = (t_ns - T0) * 1e-9
    return c[0] + c[1] * x + c[2] * x**2 + c[3] * x**3, c[1] + 2 * c[2] * x + 3 * c[3] * x**2


def state(t_ns, cols, q, v):
    m = JointState()
    m.header.stamp = Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9)
    m.name = [IIWA.joint_names[c] for c in cols]
    m.position, m.velocity = [float(q[c]) for c in cols], [float(v[c]) for c in cols]
    return m


def test_two_joint_state_publishers_best_effort_and_reliable_give_one_output_per_instant(
    context, tmp_path
):
    ns = f"split{os.getpid()}"
    proc = NodeProcess(tmp_path, ns, joint_states_topic="js", joint_jet_topic="''")
    peer = rclpy.create_node(f"split_peer{os.getpid()}", namespace="/" + ns, context=context)
    got = {"f": [], "b": []}
    rel = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    be = QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)
    subs = [
        peer.create_subscription(MotionFieldArray, "hyperkin/motion_fields", got["f"].append, rel),
        peer.create_subscription(JerkBoundArray, "hyperkin/jerk_bounds", got["b"].append, rel),
    ]
    arm, wrist = (
        peer.create_publisher(JointState, "js", be),
        peer.create_publisher(JointState, "js", rel),
    )
    ex = make_executor("events", context=context)
    ex.add_node(peer)

    def spin_until(pred, timeout):
        end = time.monotonic() + timeout
        while time.monotonic() < end and not pred():
            ex.spin_once(timeout_sec=0.005)
            assert proc.proc.poll() is None, proc.log()
        return pred()

    try:
        proc.wait_ready()
        assert spin_until(
            lambda: (
                arm.get_subscription_count() >= 1
                and wrist.get_subscription_count() >= 1
                and all(s.get_publisher_count() >= 1 for s in subs)
            ),
            30.0,
        ), "the publishers never matched the node"
        spin_until(lambda: False, 0.3)
        c = np.random.default_rng(3).uniform(-0.5, 0.5, size=(4, 7))
        # the unsplit stream, in process, at delay 0 (split groups fit at their newest sample)
        ref = InputHandler(IIWA, HandlerConfig(order=3, estimator_delay=0.0))
        expected = {}
        n = 72  # (a 500 Hz clock: the self-tuned fit's first 32 samples, 64 ms, are warm-up)
        for i in range(n):
            t = T0 + i * 2 * MS
            q, v = cubic(t, c)
            r = ref.handle_joint_state(state(t, range(7), q, v))
            if isinstance(r, Output):
                expected[t] = r
            before = len(got["f"])
            first, second = (arm, wrist) if i % 2 else (wrist, arm)
            first.publish(state(t, ARM if first is arm else WRIST, q, v))
            if i % 8 == 5:  # half an instant: the node waits for the other half
                spin_until(lambda: False, 0.1)
                assert len(got["f"]) == before, f"output at {t} before its second half"
            second.publish(state(t, WRIST if first is arm else ARM, q, v))
            if t in expected:  # lockstep: this instant's output before the next instant
                assert spin_until(lambda: len(got["f"]) > before and len(got["b"]) > before, 20)
        spin_until(lambda: False, 0.3)  # nothing more may come
    finally:
        ex.remove_node(peer)
        peer.destroy_node()
        proc.close()
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in got["f"]]
    assert stamps == sorted(expected) and len(expected) == n - 32  # one per instant, in order
    assert [m.header.stamp for m in got["b"]] == [m.header.stamp for m in got["f"]]
    for fm, bm, t in zip(got["f"], got["b"], stamps):
        o = expected[t]
        assert fm.estimated and [lm.link for lm in fm.links] == list(o.link_names)
        lin = np.array(
            [
                [
                    [v.x, v.y, v.z]
                    for v in (lm.linear_velocity, lm.linear_acceleration, lm.linear_jerk)
                ]
                for lm in fm.links
            ]
        )
        np.testing.assert_allclose(lin, o.origin, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(
            [lm.phi for lm in fm.links], o.phi.reshape(len(fm.links), -1), rtol=1e-12, atol=1e-12
        )
        np.testing.assert_allclose(
            [jb.max_jerk for jb in bm.links], o.max_jerk, rtol=1e-12, atol=1e-12
        )
        q, v = cubic(t, c)  # the reference is the exact trajectory (cubic: exact fit)
        np.testing.assert_allclose(o.q, q, rtol=0, atol=1e-15)
        np.testing.assert_allclose(o.derivatives[0], v, rtol=0, atol=1e-15)
        x = (t - T0) * 1e-9
        np.testing.assert_allclose(o.derivatives[1], 2 * c[2] + 6 * c[3] * x, rtol=0, atol=1e-8)
        np.testing.assert_allclose(o.derivatives[2], 6 * c[3], rtol=0, atol=1e-5)
