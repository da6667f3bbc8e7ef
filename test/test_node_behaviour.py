"""The node's behaviours that had no test (issue 12, "Untested"), over real DDS without launch.

Every test here talks to the node through its public surface only: topics, parameters
(overrides, ``--ros-args``, ``set_parameters`` / the parameter services), ``/diagnostics``, its
log on stderr, and node processes started with :func:`hyperkin_ros.demo.node_command`; in-process
nodes are built with ``HyperkinNode`` / ``make_executor``.  No private attribute of the node is
read (its internals are being restructured).  Expected numbers come from ``KinematicModel`` and
``hyperkin_ros.bounds`` directly, independent of the node.

Covered: SIGTERM/SIGINT of the process; ``executor: single`` and ``events``; the ``qos.*``
parameters; ``max_batch``; /diagnostics levels, messages and counters; ``~/markers`` contents and
``marker_time_scale``; ``warn_throttle``; a run-time ``urdf_path`` change.
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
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
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from visualization_msgs.msg import Marker, MarkerArray  # noqa: E402

from hyperkin_ros import bounds  # noqa: E402
from hyperkin_ros.demo import node_command  # noqa: E402
from hyperkin_ros.kinematics import KinematicModel  # noqa: E402
from hyperkin_ros.messages import joint_jet  # noqa: E402
from hyperkin_ros.node import HyperkinNode, make_executor  # noqa: E402
from hyperkin_ros.resources import bundled_urdf  # noqa: E402

URDF = Path(__file__).parent / "urdf"
IIWA = KinematicModel.from_urdf(str(bundled_urdf()))
PLANAR = KinematicModel.from_urdf(str(URDF / "planar_2r.urdf"))
N = [0]
BEST_EFFORT = QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)
RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)


def _name(prefix: str) -> str:
    N[0] += 1
    return f"{prefix}{os.getpid()}_{N[0]}"


def _sample(rng, n=3, model=IIWA):
    q = rng.uniform(
        np.where(np.isfinite(model.lower), model.lower, -np.pi),
        np.where(np.isfinite(model.upper), model.upper, np.pi),
    )
    return q, rng.normal(size=(n, model.dof)) * np.array([1.0, 2.0, 5.0, 10.0, 20.0][:n])[:, None]


def _stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def check_outputs(fm, bm, model, q, d, stamp_ns, links=None, limit=0.0, missing_mesh="error"):
    """Every number of one published MotionFieldArray + JerkBoundArray against KinematicModel and
    hyperkin_ros.bounds (1e-12); ``limit``: the jerk limit in force (0 = none); ``missing_mesh``
    "warn": meshes that are not found are the fallback capsules (as the node bounds them)."""
    import warnings

    n = d.shape[0]
    f = model.motion_fields(q, d)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        b = bounds.field_bounds(
            model, f, orders=tuple(range(1, min(n, 3) + 1)), missing_mesh=missing_mesh
        )
    names = list(links or model.link_names[1:])
    for msg in (fm, bm):
        assert msg.header.frame_id == model.root and _stamp_ns(msg) == stamp_ns
    assert fm.order == n and not fm.estimated
    assert [lm.link for lm in fm.links] == names == [jb.link for jb in bm.links]
    origin = f.origin()
    w = f.angular_velocity()

    def close(got, want):
        np.testing.assert_allclose(
            np.asarray(got, float), np.asarray(want, float), rtol=1e-12, atol=1e-12
        )

    for lm, jb in zip(fm.links, bm.links):
        i = model.link_names.index(lm.link)
        close(lm.phi, f.phi[i].reshape(-1))
        close(lm.a, f.a[i].reshape(-1))
        for j, attr in enumerate(("linear_velocity", "linear_acceleration", "linear_jerk")):
            v = getattr(lm, attr)
            close([v.x, v.y, v.z], origin[i, j] if j < n else np.zeros(3))
        v = lm.angular_velocity
        close([v.x, v.y, v.z], w[i])
        close([jb.max_speed], [b.norm(1)[i]])
        if n >= 3:
            close([jb.max_jerk], [b.norm(3)[i]])
            want_exceeded = bool(limit) and math.isfinite(limit) and b.norm(3)[i] > limit
            assert jb.exceeded == want_exceeded, (lm.link, jb.max_jerk, limit)
    assert bm.any_exceeded == any(jb.exceeded for jb in bm.links)


def statuses(got_d):
    """(level, message, values) of every hyperkin status received on /diagnostics, in order."""
    out = []
    for arr in got_d:
        for st in arr.status:
            if st.name.startswith("hyperkin"):
                level = (
                    st.level if isinstance(st.level, int) else int.from_bytes(st.level, "little")
                )
                out.append((level, st.message, {kv.key: kv.value for kv in st.values}))
    return out


class Peer:
    """Publishers of the node's inputs and collecting subscribers of its outputs, in namespace
    ``ns``, on an EventsExecutor (with the in-process node under test on it, when given)."""

    def __init__(self, context, ns, node=None, out_qos=RELIABLE, jet_qos=None):
        self.ns, self.hk = ns, node
        self.node = rclpy.create_node(_name("peer"), namespace=ns, context=context)
        self.got = {"f": [], "b": [], "m": [], "d": []}
        sub = self.node.create_subscription
        self.subs = {
            "f": sub(MotionFieldArray, "hyperkin/motion_fields", self.got["f"].append, out_qos),
            "b": sub(JerkBoundArray, "hyperkin/jerk_bounds", self.got["b"].append, out_qos),
            "m": sub(MarkerArray, "hyperkin/markers", self.got["m"].append, out_qos),
            "d": sub(DiagnosticArray, "/diagnostics", self.got["d"].append, 100),
        }
        self.jet = self.node.create_publisher(JointJet, "jet", jet_qos or QoSProfile(depth=100))
        self.ex = make_executor("events", context=context)
        self.ex.add_node(self.node)
        if node is not None:
            self.ex.add_node(node)

    def spin_until(self, pred, timeout=20.0, proc=None):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return True
            self.ex.spin_once(timeout_sec=0.01)
            if proc is not None:
                assert proc.poll() is None, f"node process exited with {proc.returncode}"
        return bool(pred())

    def settle(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.005)

    def connected(self, timeout=20.0, proc=None, outputs=("f", "b")):
        """Wait until the jet publisher and the output subscriptions have matched the node."""
        ok = self.spin_until(
            lambda: (
                self.jet.get_subscription_count() >= 1
                and all(self.subs[k].get_publisher_count() >= 1 for k in outputs)
            ),
            timeout,
            proc,
        )
        assert ok, "the peer never matched the node's endpoints"
        self.settle(0.2)

    def outputs(self, n, timeout=20.0, proc=None):
        ok = self.spin_until(
            lambda: len(self.got["f"]) >= n and len(self.got["b"]) >= n, timeout, proc
        )
        assert ok, (
            f"expected {n} outputs, got {len(self.got['f'])} fields / {len(self.got['b'])} bounds"
        )

    def diag(self, pred, timeout=20.0, proc=None):
        """The first hyperkin status (level, message, values) for which ``pred(values)`` holds."""
        found = []

        def look():
            found[:] = [s for s in statuses(self.got["d"]) if pred(s[2])][:1]
            return bool(found)

        assert self.spin_until(look, timeout, proc), (
            f"no such /diagnostics status; last: {statuses(self.got['d'])[-1:]}"
        )
        return found[0]

    def close(self):
        """Destroy the peer (and the in-process node); idempotent."""
        for n in (self.hk, self.node):
            if n is not None:
                self.ex.remove_node(n)
                n.destroy_node()
        self.hk = self.node = None


@pytest.fixture
def rig(context):
    """``rig(out_qos=..., jet_qos=..., **parameters)``: an in-process hyperkin node (inputs on
    ``jet``, no JointState input, markers off unless asked) in its own namespace, and its Peer."""
    made = []

    def make(out_qos=RELIABLE, jet_qos=None, connect=True, **params):
        ns = "/" + _name("beh")
        over = {
            "use_bundled_model": True,
            "joint_jet_topic": "jet",
            "joint_states_topic": "",
            "publish_markers": False,
            **params,
        }
        node = HyperkinNode(
            context=context,
            namespace=ns,
            parameter_overrides=[Parameter(k, value=v) for k, v in over.items()],
        )
        p = Peer(context, ns, node, out_qos=out_qos, jet_qos=jet_qos)
        made.append(p)
        if connect:
            p.connected()
        return p

    yield make
    for p in made:
        p.close()


class NodeProcess:
    """``hyperkin_node`` (node_command()) in namespace ``/ns`` with ``-p`` parameters; its stderr
    (the log) goes to a file, read with :meth:`log`."""

    def __init__(self, tmp_path, ns, **params):
        over = {
            "use_bundled_model": "true",
            "joint_jet_topic": "jet",
            "joint_states_topic": "''",
            "publish_markers": "false",
            **params,
        }
        args = ["--ros-args", "-r", f"__ns:=/{ns}"]
        for k, v in over.items():
            args += ["-p", f"{k}:={v}"]
        self.path = tmp_path / f"{ns}.log"
        self._fh = open(self.path, "w")
        env = dict(
            os.environ,
            RCUTILS_COLORIZED_OUTPUT="0",
            RCUTILS_LOGGING_BUFFERED_STREAM="0",
            PYTHONUNBUFFERED="1",
        )
        self.proc = subprocess.Popen(
            node_command() + args,
            stdout=self._fh,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
        )

    def log(self) -> str:
        self._fh.flush()
        return self.path.read_text()

    def wait_ready(self, timeout=300.0):
        # (a cold numba cache compiles the kernels first: minutes)
        end = time.monotonic() + timeout
        while time.monotonic() < end and "ready:" not in self.log():
            assert self.proc.poll() is None, (
                f"node exited with {self.proc.returncode}: {self.log()}"
            )
            time.sleep(0.05)
        assert "ready:" in self.log(), self.log()

    def stop(self, sig=signal.SIGINT, timeout=30.0):
        """(exit code, seconds from the signal to the exit)."""
        t0 = time.monotonic()
        self.proc.send_signal(sig)
        rc = self.proc.wait(timeout=timeout)
        return rc, time.monotonic() - t0

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._fh.close()


@pytest.fixture
def node_process(tmp_path):
    made = []

    def start(ns, **params):
        p = NodeProcess(tmp_path, ns, **params)
        made.append(p)
        return p

    yield start
    for p in made:
        p.close()


# ============================================================ process: signals and executors
@pytest.mark.parametrize(
    "executor, sig",
    [("events", signal.SIGTERM), ("single", signal.SIGINT), ("single", signal.SIGTERM)],
    ids=["events-SIGTERM", "single-SIGINT", "single-SIGTERM"],
)
def test_process_answers_every_sample_once_and_stops_on_signal(
    context, node_process, executor, sig
):
    """The node process with ``executor: events`` and ``single``: K paced JointJets give
    exactly K outputs on each topic (same stamps, same order, numbers = KinematicModel/bounds),
    /diagnostics counts K accepted and K published; then SIGTERM (or SIGINT) stops it within
    5 s with exit code 0 and no traceback.  (events + SIGINT: test_node_process.py.)"""
    ns = _name("sig")
    np_ = node_process(ns, executor=executor, diagnostics_period=0.2)
    np_.wait_ready()
    assert f"executor {executor}" in np_.log()
    peer = Peer(context, f"/{ns}")
    try:
        peer.connected(proc=np_.proc)
        rng = np.random.default_rng(11)
        sent = []
        for k in range(40):
            q, d = _sample(rng)
            stamp = 10**9 + k * 10**6
            peer.jet.publish(joint_jet(IIWA.joint_names, stamp, q, d, seq=k + 1))
            sent.append((stamp, q, d))
            peer.settle(0.004)
        peer.outputs(40, proc=np_.proc)
        peer.settle(0.5)  # nothing more arrives
        assert len(peer.got["f"]) == 40 and len(peer.got["b"]) == 40
        assert (
            [_stamp_ns(m) for m in peer.got["f"]]
            == [s[0] for s in sent]
            == [_stamp_ns(m) for m in peer.got["b"]]
        )
        for fm, bm, (stamp, q, d) in zip(peer.got["f"], peer.got["b"], sent):
            check_outputs(fm, bm, IIWA, q, d, stamp)
        _, _, values = peer.diag(lambda v: v["published"] == "40", proc=np_.proc)
        assert (
            values["accepted"] == "40"
            and values["rejected"] == "0"
            and values["inputs_lost"] == "0"
        )
    finally:
        peer.close()
    rc, took = np_.stop(sig)
    log = np_.log()
    assert rc == 0, log
    assert took < 5.0, f"{sig!r} took {took:.1f} s to stop the node"
    assert "Traceback" not in log, log


# ============================================================ qos.*
def test_qos_input_best_effort_connects_a_best_effort_publisher(rig):
    """qos.input_reliability best_effort: a best-effort JointJet publisher matches the node and
    each of its K samples is answered once."""
    be = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
    p = rig(jet_qos=be, **{"qos.input_reliability": "best_effort"})
    rng = np.random.default_rng(1)
    sent = []
    for k in range(20):
        q, d = _sample(rng)
        p.jet.publish(joint_jet(IIWA.joint_names, 10**9 + k * 10**6, q, d))
        sent.append((10**9 + k * 10**6, q, d))
        p.settle(0.005)
    p.outputs(20)
    p.settle(0.3)
    assert len(p.got["f"]) == 20 and len(p.got["b"]) == 20
    for fm, bm, (stamp, q, d) in zip(p.got["f"], p.got["b"], sent):
        check_outputs(fm, bm, IIWA, q, d, stamp)


def test_qos_input_reliable_default_ignores_a_best_effort_publisher(rig):
    """qos.input_reliability reliable (the default): a best-effort publisher never matches and its
    samples get no output; a reliable publisher on the same topic is answered (the control)."""
    p = rig(diagnostics_period=0.2)
    be_pub = p.node.create_publisher(
        JointJet, "jet", QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
    )
    p.settle(1.0)
    assert be_pub.get_subscription_count() == 0 and p.jet.get_subscription_count() == 1
    rng = np.random.default_rng(2)
    for k in range(20):
        be_pub.publish(joint_jet(IIWA.joint_names, 10**9 + k * 10**6, *_sample(rng)))
        p.settle(0.005)
    p.settle(1.0)
    assert len(p.got["f"]) == 0 and len(p.got["b"]) == 0
    q, d = _sample(rng)
    p.jet.publish(joint_jet(IIWA.joint_names, 5 * 10**9, q, d))
    p.outputs(1)
    check_outputs(p.got["f"][0], p.got["b"][0], IIWA, q, d, 5 * 10**9)
    _, _, values = p.diag(lambda v: v["published"] == "1")
    assert values["accepted"] == "1" and values["rejected"] == "0" and values["inputs_lost"] == "0"


def test_qos_output_best_effort_seen_on_the_output_endpoints(rig):
    """qos.output_reliability best_effort: the node's output writers are best effort in the graph
    (get_publishers_info_by_topic), a reliable subscriber does not match them and a best-effort one
    gets every output; a default node's writers are reliable."""
    p = rig(out_qos=BEST_EFFORT, **{"qos.output_reliability": "best_effort"})
    for topic in ("motion_fields", "jerk_bounds", "markers"):
        infos = p.node.get_publishers_info_by_topic(f"{p.ns}/hyperkin/{topic}")
        assert [i.qos_profile.reliability for i in infos] == [ReliabilityPolicy.BEST_EFFORT], topic
    strict = p.node.create_subscription(
        MotionFieldArray, "hyperkin/motion_fields", lambda m: None, RELIABLE
    )
    p.settle(0.5)
    assert strict.get_publisher_count() == 0 and p.subs["f"].get_publisher_count() == 1
    rng = np.random.default_rng(3)
    for k in range(10):
        p.jet.publish(joint_jet(IIWA.joint_names, 10**9 + k, *_sample(rng)))
        p.settle(0.005)
    p.outputs(10)
    p.settle(0.3)
    assert len(p.got["f"]) == 10 and len(p.got["b"]) == 10
    d = rig()
    infos = d.node.get_publishers_info_by_topic(f"{d.ns}/hyperkin/motion_fields")
    assert [i.qos_profile.reliability for i in infos] == [ReliabilityPolicy.RELIABLE]


def test_qos_depth_below_one_refused_at_start_with_one_line(tmp_path, node_process):
    """qos.input_depth / qos.output_depth < 1: the process refuses to start (exit 1) with one error
    line naming the parameter and its value, and no traceback."""
    cases = [("qos.input_depth", 0), ("qos.output_depth", 0), ("qos.input_depth", -3)]
    procs = [node_process(_name("depth"), **{name: value}) for name, value in cases]  # in parallel
    for (name, value), np_ in zip(cases, procs):
        rc = np_.proc.wait(timeout=120)
        log = np_.log()
        lines = [ln for ln in log.splitlines() if ln.strip()]
        assert rc == 1, log
        assert len(lines) == 1, log
        assert (
            name in lines[0] and f"got {value}" in lines[0] and "refusing to start" in lines[0]
        ), log
        assert "Traceback" not in log


# ============================================================ max_batch
def _run_stream(rig, max_batch, samples, paused):
    """``samples`` through a fresh node with ``max_batch``: published one by one (each answered
    before the next) or, ``paused``, all while the node does not spin (queued behind it), then
    spun.  Returns (fields, bounds, largest_batch from /diagnostics)."""
    p = rig(max_batch=max_batch, diagnostics_period=0.2)
    for k, (stamp, q, d) in enumerate(samples):
        p.jet.publish(joint_jet(IIWA.joint_names, stamp, q, d, seq=k + 1))
        if not paused:
            p.outputs(k + 1)
    if paused:
        time.sleep(0.5)  # the whole burst waits in the node's input queue (depth 100)
    p.outputs(len(samples))
    p.settle(0.3)
    assert len(p.got["f"]) == len(samples) == len(p.got["b"])
    _, _, values = p.diag(lambda v: v["published"] == str(len(samples)))
    assert values["accepted"] == str(len(samples)) and values["inputs_lost"] == "0"
    p.close()  # (no other node's /diagnostics in the next run)
    return p.got["f"], p.got["b"], int(values["largest_batch"])


def test_max_batch_burst_outputs_equal_one_by_one_outputs(rig):
    """A burst of 30 JointJets queued behind a node that does not spin: with max_batch 10 the node
    takes them 10 at a time (largest_batch 10), with max_batch 1 one at a time (largest_batch 1);
    both publish exactly the messages that 30 samples published one by one give, and each output
    equals KinematicModel/bounds."""
    rng = np.random.default_rng(4)
    samples = [(10**9 + k * 10**6, *_sample(rng)) for k in range(30)]
    one_f, one_b, _ = _run_stream(rig, 10, samples, paused=False)
    b1_f, b1_b, largest1 = _run_stream(rig, 1, samples, paused=True)
    b10_f, b10_b, largest10 = _run_stream(rig, 10, samples, paused=True)
    assert (largest1, largest10) == (1, 10)
    assert b1_f == one_f and b10_f == one_f  # deserialised messages, field by field
    assert b1_b == one_b and b10_b == one_b
    for fm, bm, (stamp, q, d) in zip(b10_f, b10_b, samples):
        check_outputs(fm, bm, IIWA, q, d, stamp)


# ============================================================ /diagnostics
BAD = {  # reason -> how many samples of it the test sends
    "missing_joint": 3,
    "non_finite": 2,
    "stamp_backwards": 1,
    "missing_derivatives": 2,
    "duplicate_joint": 1,
    "length_mismatch": 1,
    "empty": 1,
    "bad_stamp": 1,
}


def _bad_jet(reason, stamp):
    names, q, d = list(IIWA.joint_names), np.zeros(7), np.ones((3, 7))
    if reason == "missing_joint":
        return joint_jet(names[:-1], stamp, q[:-1], d[:, :-1])
    if reason == "non_finite":
        return joint_jet(names, stamp, np.r_[np.nan, q[1:]], d)
    if reason == "stamp_backwards":
        # 5 ms before the last good sample (a reordering, not a time jump)
        return joint_jet(names, 10**9 + 6 * 10**6, q, d)
    if reason == "missing_derivatives":
        return joint_jet(names, stamp, q, d[:2])
    if reason == "duplicate_joint":
        return joint_jet(names[:-1] + names[:1], stamp, q, d)
    if reason == "length_mismatch":
        m = joint_jet(names, stamp, q, d)
        m.position = m.position[:-1]
        return m
    if reason == "empty":
        m = JointJet()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp, 10**9)
        return m
    if reason == "bad_stamp":
        m = joint_jet(names, stamp, q, d)
        m.header.stamp.nanosec = 1_500_000_000
        return m
    raise AssertionError(reason)


def test_diagnostics_ok_counts_and_jerk_limit_warning(rig):
    """OK while outputs flow; the counters equal what the test caused (accepted, published,
    rejected and rejected.<reason> for eight reasons), ERROR "all N samples rejected" for a period
    of rejections only; WARN naming exactly the links over their jerk limit after a sample
    exceeds it (limits chosen so that some links exceed and some do not); OK again for the next
    sample within its limits."""
    p = rig(diagnostics_period=0.2)
    rng = np.random.default_rng(6)
    k = 0
    for k in range(12):
        p.jet.publish(joint_jet(IIWA.joint_names, 10**9 + k * 10**6, *_sample(rng)))
        p.settle(0.003)
    p.outputs(12)
    level, message, values = p.diag(lambda v: v["published"] == "12")
    assert level == 0 and message.startswith("ok"), message
    assert (
        values["accepted"] == "12"
        and values["rejected"] == "0"
        and values["links_over_limit"] == ""
    )
    stamp = 2 * 10**9
    for reason, count in BAD.items():
        for _ in range(count):  # (stamps 1 ms apart, as the good ones: no gap to count as loss)
            stamp += 10**6 if reason != "stamp_backwards" else 0
            p.jet.publish(_bad_jet(reason, stamp))
            p.settle(0.003)
    total = sum(BAD.values())
    level, message, values = p.diag(lambda v: v["rejected"] == str(total))
    assert level == 2 and re.match(r"all \d+ samples rejected: \w+", message), message
    assert values["accepted"] == "12" and values["published"] == "12"
    for reason in BAD:
        assert values[f"rejected.{reason}"] == str(BAD[reason]), (reason, values)
    assert sum(int(v) for key, v in values.items() if key.startswith("rejected.")) == total
    assert len(p.got["f"]) == 12
    # jerk limits: every link over 1e-9 except iiwa_link_7 (no limit) and iiwa_link_6 (huge limit)
    for name, value in (
        ("jerk_limit", 1e-9),
        ("jerk_limits.iiwa_link_7", math.inf),
        ("jerk_limits.iiwa_link_6", 1e12),
    ):
        assert p.hk.set_parameters([Parameter(name, value=value)])[0].successful, name
    q, d = _sample(rng)
    p.jet.publish(joint_jet(IIWA.joint_names, stamp + 10**6, q, d))
    p.outputs(13)
    b = bounds.field_bounds(IIWA, IIWA.motion_fields(q, d), orders=(1, 2, 3))
    limits = {"iiwa_link_7": math.inf, "iiwa_link_6": 1e12}
    over = [n for i, n in enumerate(IIWA.link_names) if i and b.norm(3)[i] > limits.get(n, 1e-9)]
    assert len(over) >= 4 and "iiwa_link_6" not in over and "iiwa_link_7" not in over, over
    assert [jb.link for jb in p.got["b"][-1].links if jb.exceeded] == over
    level, message, values = p.diag(lambda v: v["published"] == "13")
    assert level == 1 and message == "links over their jerk limit: " + ", ".join(over), message
    assert values["links_over_limit"] == ",".join(over)
    # no limits again
    for name in ("jerk_limit", "jerk_limits.iiwa_link_7", "jerk_limits.iiwa_link_6"):
        assert p.hk.set_parameters([Parameter(name, value=0.0)])[0].successful, name
    p.jet.publish(joint_jet(IIWA.joint_names, stamp + 2 * 10**6, *_sample(rng)))
    p.outputs(14)
    level, message, values = p.diag(lambda v: v["published"] == "14")
    assert level == 0 and message.startswith("ok") and values["links_over_limit"] == "", message


def test_diagnostics_error_no_robot_model_while_the_topic_is_silent(rig):
    """robot_description_topic set and nothing published on it: ERROR "no robot model: waiting
    for robot_description on <topic>" (issue 13: ERROR, was WARN), and every JointJet is
    rejected as no_model (counted, nothing published)."""
    p = rig(
        connect=False,
        diagnostics_period=0.2,
        use_bundled_model=False,
        robot_description_topic="robot_description_silent",
    )
    p.connected()
    for k in range(4):
        p.jet.publish(joint_jet(IIWA.joint_names, 10**9 + k, np.zeros(7), np.ones((3, 7))))
        p.settle(0.003)
    level, message, values = p.diag(lambda v: v["rejected"] == "4")
    assert (
        level == 2
        and message.startswith("no robot model")
        and "robot_description_silent" in message
    ), message
    assert (
        values["rejected.no_model"] == "4"
        and values["accepted"] == "0"
        and values["published"] == "0"
    )
    p.settle(0.3)
    assert p.got["f"] == [] and p.got["b"] == []


# ============================================================ ~/markers
@pytest.mark.parametrize("order", [2, 3, 5])
def test_markers_contents_and_marker_time_scale(rig, order):
    """~/markers (marker_max_rate 0: one MarkerArray per sample): one ARROW per link and order
    j <= min(order, 3), from the link origin (KinematicModel pose) to origin + (d^j o/dt^j) *
    marker_time_scale^j (1e-9); marker_time_scale changed at run time (0.1 -> 0.25) scales the
    arrow of order j by 2.5^j for the same sample."""
    p = rig(connect=False, order=order, publish_markers=True, marker_max_rate=0.0)
    p.connected(outputs=("f", "b", "m"))
    rng = np.random.default_rng(7 + order)
    q, d = _sample(rng, order)
    links = IIWA.link_names[1:]
    kinds = min(order, 3)
    f = IIWA.motion_fields(q, d)
    start, field = f.pose[:, :3, 3], f.origin()

    def arrows(scale, stamp):
        p.jet.publish(joint_jet(IIWA.joint_names, stamp, q, d))
        assert p.spin_until(
            lambda: any(_stamp_ns(ma.markers[0]) == stamp for ma in p.got["m"] if ma.markers)
        )
        ma = [ma for ma in p.got["m"] if ma.markers and _stamp_ns(ma.markers[0]) == stamp][0]
        assert len(ma.markers) == kinds * len(links)
        seen, out = set(), {}
        for m in ma.markers:
            assert m.type == Marker.ARROW and m.action == Marker.ADD
            assert m.header.frame_id == IIWA.root and _stamp_ns(m) == stamp
            kind = m.ns.rsplit("/", 1)[-1]
            j = ("velocity", "acceleration", "jerk").index(kind)
            i = IIWA.link_names.index(m.text)
            seen.add((j, m.text))
            p0 = np.array([m.points[0].x, m.points[0].y, m.points[0].z])
            p1 = np.array([m.points[1].x, m.points[1].y, m.points[1].z])
            np.testing.assert_allclose(p0, start[i], rtol=0, atol=1e-9)
            np.testing.assert_allclose(
                p1, start[i] + field[i, j] * scale ** (j + 1), rtol=0, atol=1e-9
            )
            out[(j, m.text)] = p1 - p0
        assert seen == {(j, n) for j in range(kinds) for n in links}
        return out

    before = arrows(0.1, 10**9)
    assert p.hk.set_parameters([Parameter("marker_time_scale", value=0.25)])[0].successful
    after = arrows(0.25, 2 * 10**9)
    for (j, link), v in before.items():
        np.testing.assert_allclose(
            np.linalg.norm(after[(j, link)]),
            np.linalg.norm(v) * 2.5 ** (j + 1),
            rtol=1e-9,
            atol=1e-12,
        )


# ============================================================ warn_throttle
def test_warn_throttle_limits_warnings_per_reason(context, node_process):
    """N rejected samples (missing_joint) spread over T seconds, warn_throttle 0.5 s: at most
    ceil(T / 0.5) + 1 warnings of that reason on the node's stderr (and at least 2: it does warn);
    warn_throttle set to 0 at run time (parameter service): every one of the next M warns."""
    from rclpy.parameter_client import AsyncParameterClient

    ns = _name("thr")
    np_ = node_process(ns, warn_throttle=0.5, diagnostics_period=0.2)
    np_.wait_ready()
    peer = Peer(context, f"/{ns}")
    names = list(IIWA.joint_names[:-1])

    def warnings():
        return len(re.findall(r"\[WARN\][^\n]*missing_joint", np_.log()))

    try:
        peer.connected(proc=np_.proc)
        n1, n2 = 60, 10
        t0 = time.monotonic()
        for k in range(n1):
            peer.jet.publish(joint_jet(names, 10**9 + k * 10**6, np.zeros(6), np.ones((3, 6))))
            peer.settle(0.05)
        peer.diag(lambda v: v["rejected.missing_joint"] == str(n1), proc=np_.proc)
        span = time.monotonic() - t0  # >= the span over which the node received them
        first = warnings()
        assert 2 <= first <= math.ceil(span / 0.5) + 1, (first, span)
        client = AsyncParameterClient(peer.node, f"/{ns}/hyperkin")
        assert client.wait_for_services(timeout_sec=20.0)
        fut = client.set_parameters([Parameter("warn_throttle", value=0.0)])
        assert peer.spin_until(fut.done) and fut.result().results[0].successful
        for k in range(n2):
            peer.jet.publish(joint_jet(names, 5 * 10**9 + k * 10**6, np.zeros(6), np.ones((3, 6))))
            peer.settle(0.01)
        peer.diag(lambda v: v["rejected.missing_joint"] == str(n1 + n2), proc=np_.proc)
    finally:
        peer.close()
    rc, _ = np_.stop(signal.SIGINT)
    assert rc == 0
    assert warnings() == first + n2, np_.log()[-3000:]


# ============================================================ run-time urdf_path
def test_urdf_path_at_run_time_swaps_the_model_and_refuses_bad_paths(rig):
    """urdf_path set at run time: the next outputs are the new robot's (planar_2r: its links, its
    root, its numbers); a sample of the old robot is then rejected (missing_joint).  A path that
    does not exist and a file that is not XML are refused with a reason naming the problem, and
    the loaded model stays."""
    p = rig(diagnostics_period=0.2)
    rng = np.random.default_rng(8)
    q, d = _sample(rng)
    p.jet.publish(joint_jet(IIWA.joint_names, 10**9, q, d))
    p.outputs(1)
    check_outputs(p.got["f"][0], p.got["b"][0], IIWA, q, d, 10**9)
    path = str(URDF / "planar_2r.urdf")
    assert p.hk.set_parameters([Parameter("urdf_path", value=path)])[0].successful
    q2, d2 = _sample(rng, model=PLANAR)
    p.jet.publish(joint_jet(PLANAR.joint_names, 2 * 10**9, q2, d2))
    p.outputs(2)
    check_outputs(p.got["f"][1], p.got["b"][1], PLANAR, q2, d2, 2 * 10**9)
    p.jet.publish(joint_jet(IIWA.joint_names, 3 * 10**9, q, d))  # the old robot's joints
    _, _, values = p.diag(lambda v: v["rejected.missing_joint"] == "1")
    assert values["published"] == "2" and path in values["model"], values
    for bad, words in (
        ("/nonexistent/robot.urdf", "not found"),
        (str(URDF / "broken_not_xml.urdf"), "XML"),
    ):
        r = p.hk.set_parameters([Parameter("urdf_path", value=bad)])[0]
        assert not r.successful and words in r.reason and bad in r.reason, r.reason
        assert p.hk.get_parameter("urdf_path").value == path
    p.jet.publish(joint_jet(PLANAR.joint_names, 4 * 10**9, q2, d2))
    p.outputs(3)
    check_outputs(p.got["f"][2], p.got["b"][2], PLANAR, q2, d2, 4 * 10**9)
    p.settle(0.2)
    assert len(p.got["f"]) == 3


def test_diagnostics_keep_coming_while_the_node_is_flooded(context, node_process):
    """A JointJet flood far above any node's capacity (as fast as this process can publish, about
    10-20 kHz, for 4 s, every sample valid): the node must keep publishing /diagnostics about once
    per diagnostics_period (0.5 s), since overload is exactly when they matter.  The gaps are read
    from the statuses' own header stamps (the node's clock when it published them), so a slow
    receiver here cannot cause them."""
    import struct

    from rclpy.serialization import serialize_message

    ns = _name("flood")
    np_ = node_process(ns, diagnostics_period=0.5)
    np_.wait_ready()
    peer = Peer(context, f"/{ns}")
    # keep the peer light: no output subscriptions
    peer.node.destroy_subscription(peer.subs.pop("f"))
    peer.node.destroy_subscription(peer.subs.pop("b"))
    try:
        peer.connected(proc=np_.proc, outputs=())
        rng = np.random.default_rng(12)
        data = [
            bytearray(serialize_message(joint_jet(IIWA.joint_names, 0, *_sample(rng))))
            for _ in range(64)
        ]
        raw = peer.node.create_publisher(JointJet, "jet", 1000)
        peer.settle(1.0)
        n0 = len(peer.got["d"])
        t0 = time.time()
        k = 0
        while time.time() - t0 < 4.0:
            m = data[k % 64]
            struct.pack_into("<iI", m, 4, *divmod(10**9 + k * 10**5, 10**9))  # stamps 0.1 ms apart
            raw.publish(bytes(m))
            k += 1
            if k % 50 == 0:
                peer.ex.spin_once(timeout_sec=0)
        t1 = time.time()
        peer.settle(4.0)
        stamps = sorted(
            a.header.stamp.sec + a.header.stamp.nanosec * 1e-9
            for a in peer.got["d"][n0:]
            if any(st.name.startswith("hyperkin") for st in a.status)
        )
        during = [t for t in stamps if t0 <= t <= t1]
        gaps = np.diff([t0] + during + [t1])
        print(
            f"\nflood: {k} samples in {t1 - t0:.1f} s, "
            f"{len(during)} statuses published during it, "
            f"max gap {gaps.max():.2f} s"
        )
        assert gaps.max() < 1.5, (k, len(during), gaps.max())
    finally:
        peer.close()
