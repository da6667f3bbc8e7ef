"""``hyperkin replay --clock --loop`` over real DDS: /clock follows the bag's time at the replay
rate and jumps back at each loop; a node with ``use_sim_time`` counts the jump and keeps
publishing (no ``stamp_backwards`` flood).

The bag: 400 JointState messages at 200 Hz (span 1.995 s, more than the node's default
``time_jump_reset`` of 1 s), written by rosbags (MCAP), replayed at rate 2 (one loop per
~1 s of wall time) with /clock at 100 Hz, as a separate process.
"""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from hyperkin_ros import bag as B
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf

rclpy = pytest.importorskip("rclpy")

from hyperkin_msgs.msg import JerkBoundArray  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402

from hyperkin_ros.node import HyperkinNode, make_executor  # noqa: E402

T0 = 1_700_000_000_000_000_000
N, PERIOD = 400, 5_000_000  # 200 Hz
RATE, CLOCK_HZ = 2.0, 100.0
NS = "/h4replay"


def write_bag(path):
    names = KinematicModel.from_urdf(bundled_urdf()).joint_names
    stamps = T0 + np.arange(N, dtype=np.int64) * PERIOD
    s = (stamps - T0) * 1e-9
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/joint_states", B.JOINT_STATE, typestore=B.typestore())
        for i, t in enumerate(stamps):
            q = 0.3 * np.sin(2.0 * s[i] + np.arange(7) * 0.4)
            w.write(c, int(t), B.encode_joint_state(int(t), names, q))
    return stamps


@pytest.fixture
def setup(context, tmp_path):
    stamps = write_bag(tmp_path / "loop")
    node = HyperkinNode(
        context=context,
        namespace=NS,
        parameter_overrides=[
            Parameter("use_sim_time", value=True),
            Parameter("use_bundled_model", value=True),
        ],
    )
    peer = rclpy.create_node("h4_replay_peer", namespace=NS, context=context)
    got = {"clock": [], "bounds": []}
    peer.create_subscription(
        Clock,
        "/clock",
        lambda m: got["clock"].append(m.clock.sec * 10**9 + m.clock.nanosec),
        QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE),  # every tick
    )
    peer.create_subscription(
        JerkBoundArray,
        "hyperkin/jerk_bounds",
        lambda m: got["bounds"].append(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec),
        1000,
    )
    ex = make_executor("events", context=context)
    ex.add_node(node)
    ex.add_node(peer)
    yield tmp_path / "loop", stamps, node, ex, got
    ex.shutdown(timeout_sec=0.5)
    node.destroy_node()
    peer.destroy_node()


def jumps(values):
    """Indices k where values[k] < values[k - 1]."""
    v = np.asarray(values, dtype=np.int64)
    return (np.flatnonzero(np.diff(v) < 0) + 1).tolist()


def test_clock_and_loop_reset_the_node(setup):
    bag, stamps, node, ex, got = setup
    proc = subprocess.Popen(
        [sys.executable, "-m", "hyperkin_ros.cli", "replay", str(bag), "--remap",
         f"{NS}/joint_states", "--rate", str(RATE), "--clock", str(CLOCK_HZ), "--loop",
         "--wait-subscribers", "1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=dict(os.environ),
    )  # fmt: skip
    try:
        end = time.monotonic() + 30
        # until the third loop has begun (two jumps back) and outputs of the second loop came
        while time.monotonic() < end and len(jumps(got["clock"])) < 2:
            ex.spin_once(timeout_sec=0.01)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
        quiet = time.monotonic() + 1.0  # the node's backlog: until no output for 1 s
        while time.monotonic() < min(quiet, end + 10):
            n = len(got["bounds"])
            ex.spin_once(timeout_sec=0.01)
            if len(got["bounds"]) != n:
                quiet = time.monotonic() + 1.0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert err == ""
    assert out.startswith("replayed ") and "loops, /clock at 100 Hz)" in out, out
    clock = np.array(got["clock"], dtype=np.int64)
    k = jumps(clock)
    assert len(k) >= 2, clock
    # each loop starts at the bag's first time, exactly, after a value near its last one
    for i in k:
        assert clock[i] == stamps[0]
        tick = RATE / CLOCK_HZ * 1e9  # bag ns between two ticks
        assert stamps[-1] - tick - 1e6 <= clock[i - 1] <= stamps[-1] + 0.5e9, clock[i - 1] - T0
    # within a loop: /clock ticks at CLOCK_HZ (of the replay's wall time), each tick RATE / HZ
    # of bag time later (the median: robust to a stall of the loaded machine)
    step = np.median(np.diff(clock[k[0] : k[1]]))
    assert abs(step - tick) < 0.1 * tick, step
    ticks = k[1] - k[0]
    expected = (stamps[-1] - stamps[0]) * 1e-9 / RATE * CLOCK_HZ  # 99.75
    assert 0.85 * expected <= ticks <= expected + 2, ticks
    # the node: every loop's jump back is a time jump, never a stream of stamp_backwards
    h = node.handler
    assert h.time_jumps >= 2, h.time_jumps
    assert h.rejected["stamp_backwards"] == 0, dict(h.rejected)
    b = np.array(got["bounds"], dtype=np.int64)
    starts = jumps(b)
    assert len(starts) >= 1, "no output after the first loop"
    second = b[starts[0] : starts[1] if len(starts) > 1 else len(b)]
    assert second[0] - stamps[0] < 0.2e9  # resumed within 0.2 s of bag time after the jump
    assert len(second) >= 0.9 * N, (len(second), dict(h.rejected))  # warm-up at most 10 %
    assert np.all(np.diff(second) == PERIOD)  # one output per sample, in order
