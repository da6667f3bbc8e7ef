"""Faults: publisher restart, estimator gap reset, 10x bursts, invalid parameters mid-stream,
kill -9 and restart from the params file, and a short soak (benchmarks/soak.py).

The node is observed through its public surface only (topics, parameters, its /diagnostics
counters, published every 0.1 s here), never its private state."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("ROS_DOMAIN_ID", str(110 + os.getpid() % 100))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import numpy as np  # noqa: E402
import pytest  # noqa: E402

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from hyperkin_msgs.msg import JerkBoundArray, JointJet, MotionFieldArray  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from hyperkin_ros.demo import node_command  # noqa: E402
from hyperkin_ros.estimator import CausalPolyEstimator, min_samples  # noqa: E402
from hyperkin_ros.kinematics import KinematicModel  # noqa: E402
from hyperkin_ros.messages import joint_jet, ns_to_stamp  # noqa: E402
from hyperkin_ros.node import HyperkinNode, make_executor  # noqa: E402
from hyperkin_ros.resources import bundled_urdf  # noqa: E402

IIWA = KinematicModel.from_urdf(str(bundled_urdf()))
ROOT = Path(__file__).resolve().parent.parent
N = [0]


def _statuses(arrays):
    """(level, message, values) of each hyperkin status on /diagnostics, in arrival order."""
    out = []
    for arr in arrays:
        for st in arr.status:
            if st.name.startswith("hyperkin"):
                level = (
                    st.level if isinstance(st.level, int) else int.from_bytes(st.level, "little")
                )
                out.append((level, st.message, {kv.key: kv.value for kv in st.values}))
    return out


COUNTERS = (
    "accepted",
    "published",
    "rejected",
    "inputs_lost",
    "inputs_lost_by_middleware",
    "inputs_suspected_lost.joint_jet",
    "inputs_suspected_lost.joint_states",
    "estimator_resets",
)


class Rig:
    """A hyperkin node and a (replaceable) publisher peer in this process, one executor."""

    def __init__(self, context, **params):
        N[0] += 1
        self.ctx, self.ns = context, f"/faults{os.getpid()}_{N[0]}"
        over = {
            "use_bundled_model": True,
            "joint_jet_topic": "jet",
            "joint_states_topic": "js",
            "publish_markers": False,
            "warn_throttle": 3600.0,
            "diagnostics_period": 0.1,
            # JointState is best effort by default: the tests count its outputs per input
            # exactly, so the node's subscription is reliable (its QoS override)
            f"qos_overrides.{self.ns}/js.subscription.reliability": "reliable",
            **params,
        }
        self.node = HyperkinNode(
            context=context,
            namespace=self.ns,
            parameter_overrides=[Parameter(k, value=v) for k, v in over.items()],
        )
        self.sink = rclpy.create_node(f"sink{N[0]}", namespace=self.ns, context=context)
        self.got = {"f": [], "b": [], "d": []}
        self.sub_f = self.sink.create_subscription(
            MotionFieldArray, "hyperkin/motion_fields", self.got["f"].append, 1000
        )
        self.sub_b = self.sink.create_subscription(
            JerkBoundArray, "hyperkin/jerk_bounds", self.got["b"].append, 1000
        )
        self.sink.create_subscription(DiagnosticArray, "/diagnostics", self.got["d"].append, 1000)
        self.ex = make_executor("events", context=context)
        self.ex.add_node(self.node)
        self.ex.add_node(self.sink)
        self.peer = None
        self.start_publisher()

    def start_publisher(self):
        N[0] += 1
        self.peer = rclpy.create_node(f"pub{N[0]}", namespace=self.ns, context=self.ctx)
        self.jet = self.peer.create_publisher(JointJet, "jet", 100)
        self.js = self.peer.create_publisher(JointState, "js", 100)
        self.ex.add_node(self.peer)
        assert self.spin_until(
            lambda: (
                self.jet.get_subscription_count()
                and self.js.get_subscription_count()
                and self.sub_b.get_publisher_count()
                and self.sub_f.get_publisher_count()
            )
        )
        (info,) = self.peer.get_subscriptions_info_by_topic(f"{self.ns}/js")
        assert info.qos_profile.reliability.name == "RELIABLE", info.qos_profile

    def kill_publisher(self):
        self.ex.remove_node(self.peer)
        self.peer.destroy_node()
        self.peer = None

    def spin_until(self, pred, timeout=5.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return True
            self.ex.spin_once(timeout_sec=0.005)
        return bool(pred())

    def values(self) -> dict:
        """The node's latest /diagnostics values ({} before the first)."""
        st = _statuses(self.got["d"][-1:])
        return st[-1][2] if st else {}

    def count(self, key: str) -> int:
        return int(self.values().get(key, 0))

    def handled(self):
        """Samples the node has taken (accepted + rejected), as of its latest /diagnostics."""
        return self.count("accepted") + self.count("rejected")

    def settled(self, timeout=20.0) -> dict:
        """The node's /diagnostics values once its counters have stopped changing (the same in
        five statuses in a row, all received after this call)."""
        n0 = len(self.got["d"])

        def still():
            st = _statuses(self.got["d"][n0:])[-5:]
            return len(st) == 5 and len({tuple(v[k] for k in COUNTERS) for _, _, v in st}) == 1

        assert self.spin_until(still, timeout), "the node's counters never settled"
        return self.values()

    def close(self):
        for n in (self.node, self.sink, self.peer):
            if n is not None:
                n.destroy_node()


@pytest.fixture
def rig(context):
    made = []

    def make(**params):
        r = Rig(context, **params)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def _js(stamp_ns, q, dq=None):
    m = JointState()
    m.header.stamp = ns_to_stamp(stamp_ns)
    m.name = list(IIWA.joint_names)
    m.position = [float(x) for x in q]
    if dq is not None:
        m.velocity = [float(x) for x in dq]
    return m


def test_publisher_dies_and_restarts_estimator_resets_across_the_gap(rig):
    """JointState at 1 kHz; the publisher process dies; a new one starts 0.5 s of stamps later
    (> estimator.timeout = 0.1 s).  The window restarts: the first new samples are warm-up, and
    the first new output equals a fresh estimator fed only post-gap samples (no differentiation
    across the gap); the JointJet path resumes with the very first new sample."""
    r = rig(**{"estimator.window": 8, "estimator.timeout": 0.1, "estimator.use_velocity": False})
    t0 = 1_700_000_000 * 10**9
    rng = np.random.default_rng(3)
    q_of = lambda t: 0.3 * np.sin(np.arange(1, 8) * t) + 0.1 * t  # noqa: E731
    sent = 0
    for i in range(30):
        r.js.publish(_js(t0 + i * 10**6, q_of(i * 1e-3)))
        sent += 1
    need = min_samples(3, False)
    assert r.spin_until(lambda: r.handled() == sent and len(r.got["f"]) == sent - (need - 1))
    before = len(r.got["f"])
    assert before >= 1 and r.count("rejected.estimator_warmup") == need - 1
    r.kill_publisher()
    for _ in range(20):
        r.ex.spin_once(timeout_sec=0.005)
    r.start_publisher()
    # 0.5 s gap; the position jumps too (a different trajectory)
    t1 = t0 + 29 * 10**6 + 500 * 10**6
    fresh = CausalPolyEstimator(7, 3, window=8, timeout=0.1, use_velocity=False)
    expect = None
    post = []
    for i in range(10):
        q = q_of(2.0 + i * 1e-3) + rng.normal(scale=1e-3, size=7)
        post.append(q)
        d = fresh.update(t1 + i * 10**6, q)
        expect = d if expect is None and d is not None else expect
        r.js.publish(_js(t1 + i * 10**6, q))
        sent += 1
    assert r.spin_until(
        lambda: r.handled() == sent and len(r.got["f"]) == before + 10 - (need - 1)
    )
    v = r.values()
    assert v["estimator_resets"] == "1"
    assert v["rejected.estimator_warmup"] == str(2 * (need - 1)) and v["rejected"] == str(
        2 * (need - 1)
    )
    first_new = r.got["f"][before]
    assert (first_new.header.stamp.sec, first_new.header.stamp.nanosec) == divmod(
        t1 + (need - 1) * 10**6, 10**9
    )
    f = IIWA.motion_fields(post[need - 1], expect)
    i7 = IIWA.link_names.index("iiwa_link_7")
    np.testing.assert_allclose(
        np.asarray(first_new.links[i7 - 1].phi), f.phi[i7].reshape(-1), rtol=1e-9, atol=1e-9
    )
    # JointJet resumes with the first new sample
    n0 = len(r.got["b"])
    r.jet.publish(joint_jet(IIWA.joint_names, t1 + 10**9, np.zeros(7), np.ones((3, 7))))
    assert r.spin_until(lambda: len(r.got["b"]) == n0 + 1)


def _burst(r, seq: bool, seconds=1.0, rate=10_000):
    """``seconds`` at ``rate`` Hz of JointJet (uniform stamps 1/rate apart, seq 1, 2, ... when
    ``seq``) from the in-process publisher, then one more sample after the burst (so that samples
    lost at the burst's end are followed by a received one).  Returns how many were sent."""
    rng = np.random.default_rng(0)
    msgs = [
        joint_jet(IIWA.joint_names, 0, rng.uniform(-1, 1, 7), rng.normal(size=(3, 7)))
        for _ in range(32)
    ]
    period = 10**9 // rate
    t0 = time.perf_counter()
    sent = 0
    while time.perf_counter() - t0 < seconds:
        due = int((time.perf_counter() - t0) * rate)
        while sent < due:
            m = msgs[sent % 32]
            m.header.stamp = ns_to_stamp(10**9 + sent * period)
            m.seq = sent + 1 if seq else 0
            r.jet.publish(m)
            sent += 1
        r.ex.spin_once(timeout_sec=0.0001)
    r.spin_until(lambda: r.handled() + _lost(r.values()) >= sent, timeout=10)
    for _ in range(50):
        r.ex.spin_once(timeout_sec=0.005)
    n0 = len(r.got["b"])
    last = joint_jet(
        IIWA.joint_names,
        10**9 + sent * period,
        np.zeros(7),
        np.ones((3, 7)),
        seq=sent + 1 if seq else 0,
    )
    r.jet.publish(last)
    sent += 1
    # the node processes the next sample normally
    assert r.spin_until(
        lambda: (
            len(r.got["b"]) > n0
            and r.sub_b.get_publisher_count()
            and r.got["b"][-1].header.stamp.sec == last.header.stamp.sec
            and r.got["b"][-1].header.stamp.nanosec == last.header.stamp.nanosec
        ),
        timeout=10,
    )
    return sent


def _lost(values: dict) -> int:
    """Inputs the node counts as lost or suspected lost (its /diagnostics values)."""
    return sum(
        int(values.get(k, 0))
        for k in (
            "inputs_lost",
            "inputs_suspected_lost.joint_jet",
            "inputs_suspected_lost.joint_states",
        )
    )


def test_burst_10x_rate_losses_counted_never_silent(rig):
    """1 s at 10 kHz (10x the nominal 1 kHz) of JointJet carrying ``seq`` into the node: no crash;
    every sample is accounted for EXACTLY — accepted, rejected, or counted as lost (keep-last
    input queue overflow: the seq gaps; middleware message_lost events) and reported in
    /diagnostics (WARN level when there was loss); every accepted one is published once."""
    r = rig()
    n0 = len(r.got["d"])
    sent = _burst(r, seq=True)
    v = r.settled()
    accepted, rejected, lost_seq = (
        int(v["accepted"]),
        int(v["rejected"]),
        int(v["inputs_lost.joint_jet_seq"]),
    )
    middleware = int(v["inputs_lost_by_middleware"])
    # nothing merely suspected
    assert v["rejected.compute_error"] == "0" and _lost(v) == lost_seq + middleware
    assert int(v["published"]) == accepted  # every accepted sample published (each topic, once)
    # (the in-process sink itself cannot keep up with a 10 kHz burst of outputs: not counted here)
    assert accepted + rejected + lost_seq + middleware == sent, (sent, v)
    assert int(v["inputs_lost"]) == lost_seq + middleware
    if lost_seq + middleware:  # the loss raised the level in the period(s) it happened
        warned = [m for level, m, _ in _statuses(r.got["d"][n0:]) if level == 1]
        assert any("lost" in m for m in warned), warned
    print(
        f"\nburst (seq): sent {sent} in 1 s, accepted {accepted}, "
        f"lost (exact, reported) {lost_seq}, "
        f"middleware {middleware}, largest batch {v['largest_batch']}"
    )


def test_burst_10x_rate_without_seq_losses_estimated_from_stamps(rig):
    """The same burst without ``seq`` (0 = not set, as any JointJet publisher that predates it):
    the missing samples are estimated from the stamp gaps against the median period and reported
    as ``inputs_suspected_lost.joint_jet``.  Tolerance: within 1 % of the samples sent + 10 (exact
    for the uniform stamps used here, except loss among the first 8 samples before a period is
    known).  estimator.timeout (the gap above which a pause, not loss, is assumed) is set to 1 s
    so that a long stall of this shared machine inside the burst still counts as loss."""
    r = rig(**{"estimator.timeout": 1.0})
    sent = _burst(r, seq=False)
    v = r.settled()
    suspected = int(v["inputs_suspected_lost.joint_jet"])
    middleware = int(v["inputs_lost_by_middleware"])
    assert v["inputs_lost.joint_jet_seq"] == "0" and v["published"] == v["accepted"]
    seen = int(v["accepted"]) + int(v["rejected"])
    assert abs(seen + suspected + middleware - sent) <= 0.01 * sent + 10, (
        sent,
        seen,
        suspected,
        middleware,
    )
    print(
        f"\nburst (stamps): sent {sent}, seen {seen}, suspected lost {suspected} "
        f"(true {sent - seen - middleware})"
    )


def test_invalid_parameter_mid_stream_refused_stream_unaffected(rig):
    r = rig(jerk_limit=5.0)
    rng = np.random.default_rng(1)
    sent = 0
    for i in range(200):
        q, d = rng.uniform(-1, 1, 7), rng.normal(size=(3, 7))
        r.jet.publish(joint_jet(IIWA.joint_names, 10**9 + i * 10**6, q, d))
        sent += 1
        if i == 100:
            for name, value in (
                ("jerk_limit", -1.0),
                ("jerk_limit", float("nan")),
                ("links", ["nope"]),
                ("marker_time_scale", -1.0),
                ("order", 5),
                ("robot_description", "<robot"),
            ):
                res = r.node.set_parameters([Parameter(name, value=value)])[0]
                assert not res.successful and res.reason, name
        r.ex.spin_once(timeout_sec=0.0005)
    assert r.spin_until(lambda: len(r.got["b"]) == sent and len(r.got["f"]) == sent)
    v = r.settled()
    assert v["rejected"] == "0" and v["accepted"] == v["published"] == str(sent)
    assert all(jb.limit == 5.0 for bm in r.got["b"] for jb in bm.links)
    assert (
        r.node.get_parameter("jerk_limit").value == 5.0
        and r.node.get_parameter("order").value == 3
    )
    assert v["order"] == "3"


PARAMS = """\
hyperkin:
  ros__parameters:
    use_bundled_model: true
    order: 2
    links: [iiwa_link_3, iiwa_link_7]
    jerk_limit: 7.5
    joint_jet_topic: /{ns}/jet
    publish_markers: false
"""


def test_node_killed_and_restarted_comes_back_with_its_params(tmp_path):
    ns = f"kill{os.getpid()}"
    params = tmp_path / "params.yaml"
    params.write_text(PARAMS.format(ns=ns))
    cmd = node_command() + ["--ros-args", "--params-file", str(params)]
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    peer = rclpy.create_node("kill_peer", context=ctx)
    got = []
    peer.create_subscription(MotionFieldArray, "/hyperkin/motion_fields", got.append, 10)
    pub = peer.create_publisher(JointJet, f"/{ns}/jet", 10)
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(peer)
    results = []
    try:
        for run in range(2):
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            try:
                got.clear()
                end = time.monotonic() + 300  # (minutes when a cold numba cache compiles first)
                k = 0
                # publish until the restarted node answers
                while time.monotonic() < end and not got:
                    pub.publish(
                        joint_jet(IIWA.joint_names, 10**9 + k, np.zeros(7), np.ones((2, 7)))
                    )
                    k += 1
                    ex.spin_once(timeout_sec=0.1)
                    assert proc.poll() is None
                assert got, f"run {run}: no output"
                results.append((got[-1].order, [lm.link for lm in got[-1].links]))
            finally:
                proc.send_signal(signal.SIGKILL)  # killed, not shut down
                proc.wait(timeout=10)
        # wait for the dead node's endpoints to be irrelevant: the second run answered by itself
    finally:
        peer.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert results == [(2, ["iiwa_link_3", "iiwa_link_7"])] * 2


def test_soak_short():
    """benchmarks/soak.py for 20 s at 1 kHz against the real node process (the 10-minute soak:
    ``scripts/env.sh python benchmarks/soak.py --minutes 10``): no leak, no creep, no loss *in the
    node*, on a shared 2-core CI machine that may stall any process at any time.

    Every input carries ``seq``, so the node counts exactly each sample it never received (its
    input queue, keep-last depth 100, overflows when the machine does not run the node for
    ~100 ms); the soak drains until the node's published count and the received counts stop
    changing.  Losses are then counted by where they happened and asserted: nothing lost inside
    the node (every sample it received is published, none rejected), nothing lost after it (the
    output writers, depth 10), and every input loss before it seen and reported by the node in
    /diagnostics (never silent).  A primer (samples until the node answers one) comes first, so
    that the node has a seq to count gaps from.  How many inputs a stall costs is the machine's
    (and the queue depth's, the field issue's): 20 s runs on this machine kept at 100 % CPU by
    other work (and two busy loops) lost 0-4416 of 22 000 there, every one counted by the node.
    Bounds: the backlog worked off to the last sample (none in flight after the drain), RSS
    growth over the steady windows < 16 MB, and no creep of the node's own per-sample
    processing time (its /diagnostics processing_p50_ms, which excludes
    the queueing a loaded machine adds): last < 2 x first + 0.5 ms, and < 2.5 ms.
    The end-to-end latencies and the processing p99 are reported, not bounded (one scheduling
    spike from another process moved a window's p99 from 2 to 70 ms)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        from soak import run_soak
    finally:
        sys.path.pop(0)
    r = run_soak(seconds=20.0, rate=1000.0, window=2.0, warmup=2.0, verbose=False)
    print(f"\nsoak: { {k: v for k, v in r.items() if k != 'windows'} }")
    assert r["node_alive"]
    assert r["node_counters"], "no /diagnostics from the node after the drain"
    assert r["node_rejected"] == 0, r
    assert r["lost_in_node"] == 0, r  # every sample the node received was published
    assert r["lost_after_node"] == 0, r  # and every published one arrived
    # none silent
    assert r["node_inputs_lost"] == r["node_inputs_lost_seq"] == r["lost_before_node"], r
    assert r["lost"] == r["lost_before_node"] >= 0, r
    assert r["received_fields"] == r["received_bounds"] == r["node_published"], r
    assert r["in_flight_after_drain"] == 0, r  # the node worked off its backlog to the last sample
    assert r["rss_end_kb"] - r["rss_start_kb"] < 16 * 1024, r
    steady = [w for w in r["windows"] if not w["warmup"]]
    assert len(steady) >= 5, r
    # the node's own view (its /diagnostics) reaches the peer, and the machine figures that tell
    # a node stall from a machine one are there
    assert r["node_processing_p50_last_ms"] < 2 * r["node_processing_p50_first_ms"] + 0.5, r
    # gross slowness (a node that cannot hold 1 kHz even on a free core); measured 0.07-0.76 ms
    # per sample with both (hyper-threaded) cores busy with other work, ~0.1 ms on a quiet machine
    assert r["node_processing_p50_last_ms"] < 2.5, r
    # (its p99 includes the node being preempted by other processes, 64 ms seen under full load:
    # reported, not bounded; the p50 above bounds the node's own work)
    assert 0.0 < r["node_processing_p50_last_ms"] <= r["node_processing_p99_max_ms"], r
    assert all(0.0 <= w["cpu_busy"] <= 1.0 and 0.0 <= w["cpu_steal"] <= 1.0 for w in steady), r
