"""Benchmark of the hyperkin node over DDS (not a test).

    scripts/env.sh python benchmarks/bench_node.py [--duration 30] [--quick] [--checkout ROOT]

From this process (the driver) JointJet samples are published at 1 kHz to a node
running in another process, and its outputs are received back:

1. floor: a no-op echo node (subscribe JointJet, republish it; EventsExecutor,
   spin_once loop) — the latency any node sits on — and the hyperkin node (bundled
   iiwa, order 3, jerk limit set, markers on at their default 30 Hz,
   rclpy.experimental.EventsExecutor), both started once and measured in alternating
   segments (``--rounds``; the echo gets its input on its own topic, so the one not
   being measured idles): slow swings of the machine's load fall on both alike;
2. the hyperkin node with the SingleThreadedExecutor;
3. the highest sustained rate with zero loss (steps of a few seconds), for the node with
   either executor (where a step loses samples, the node's /diagnostics ``published`` count
   says whether they were lost before or after the node) and for the echo node;
4. the same for JointState input (the issue-15 noisy stream, default estimator parameters:
   self-tuned, delay 0.05 s) beside JointJet (``--states-only``: just this).

Reported: delivered/expected, one-way input→output latency p50/p99 (publish time
stamped into the header → receipt of ~/jerk_bounds in the driver; ~/motion_fields is
subscribed too, so that the node delivers both outputs), the node process's CPU
(utime+stime from /proc over the run), and the max rate.

The driver keeps itself light so that it does not limit what is measured: it
publishes pre-serialised CDR bytes (stamp patched in place) from a thread and
receives raw (undeserialised) bytes, reading the stamp at its fixed offset.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time

import numpy as np

# a private domain, localhost only (set before rclpy loads): parallel runs (other benchmarks or
# tests on this shared machine) never cross-talk; the node subprocesses inherit it
os.environ.setdefault("ROS_DOMAIN_ID", str(150 + os.getpid() % 80))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

from _echo import ECHO, ECHO_INPUT  # noqa: E402  (the no-op echo node, shared with soak.py)


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")


class Driver:
    def __init__(self, fields: bool = True):
        import rclpy
        from hyperkin_msgs.msg import JerkBoundArray, JointJet, MotionFieldArray
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rclpy.serialization import serialize_message

        from hyperkin_ros.kinematics import KinematicModel
        from hyperkin_ros.messages import joint_jet
        from hyperkin_ros.node import make_executor
        from hyperkin_ros.resources import bundled_urdf

        rclpy.init()
        self.rclpy = rclpy
        self.node = rclpy.create_node("bench_driver")
        self.qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.pubs = {
            t: self.node.create_publisher(JointJet, t, self.qos)
            for t in ("/joint_jet", ECHO_INPUT)
        }
        from sensor_msgs.msg import JointState

        self.pubs["/joint_states"] = self.node.create_publisher(
            JointState, "/joint_states", self.qos
        )
        self.pub = self.pubs["/joint_jet"]
        model = KinematicModel.from_urdf(str(bundled_urdf()))
        rng = np.random.default_rng(0)
        q = rng.uniform(model.lower, model.upper) * 0.5
        d = rng.normal(size=(3, 7)) * [[0.5], [1.0], [3.0]]
        self.template = bytearray(serialize_message(joint_jet(model.joint_names, 0, q, d)))
        self.states = _state_templates(model, serialize_message)  # cycled; stamps patched
        self.ex = make_executor("events")
        self.ex.add_node(self.node)
        self.recv = []  # (recv_ns, stamp_ns)
        self.subs = {}
        self.types = {"JerkBoundArray": JerkBoundArray, "JointJet": JointJet}
        # ~/motion_fields has a subscriber too (counted, not timed), as a consumer of the fields
        # would: the node pays for delivering both outputs
        self.fields_got = [0]
        if fields:
            self.node.create_subscription(
                MotionFieldArray,
                "/hyperkin/motion_fields",
                lambda raw: self.fields_got.__setitem__(0, self.fields_got[0] + 1),
                self.qos,
                raw=True,
            )
        # the node's own counters (1 Hz): where samples are lost in the rate search
        from diagnostic_msgs.msg import DiagnosticArray

        self.diag = {}
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)

    def _on_diag(self, msg):
        for st in msg.status:
            if st.name.startswith("hyperkin"):
                self.diag = {kv.key: kv.value for kv in st.values}
                self.diag["_t"] = time.monotonic()

    def node_published(self, timeout=3.0):
        """The node's ``published`` count from its next /diagnostics (None if none arrives)."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            self.ex.spin_once(timeout_sec=0.05)
            if self.diag.get("_t", 0) > t0:
                return int(self.diag["published"])
        return None

    def listen(self, topic: str, type_name: str, keep: bool = False):
        if not keep:
            for s in self.subs.values():
                self.node.destroy_subscription(s)
            self.subs.clear()
        recv = self.recv

        def cb(raw: bytes):
            sec, nsec = np.frombuffer(raw, "<u4", count=2, offset=4)
            recv.append((time.time_ns(), int(sec) * 1_000_000_000 + int(nsec)))

        self.subs[topic] = self.node.create_subscription(
            self.types[type_name], topic, cb, self.qos, raw=True
        )

    def wait_matched(self, topic: str, timeout=30.0, input_topic: str = "/joint_jet") -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.05)
            if self.pubs[input_topic].get_subscription_count() and self.node.count_publishers(
                topic
            ):
                time.sleep(0.5)
                for _ in range(20):
                    self.ex.spin_once(timeout_sec=0.01)
                return True
        return False

    def run(
        self, rate: float, duration: float, drain: float = 2.0, input_topic: str = "/joint_jet"
    ):
        """Publish at ``rate`` for ``duration`` s; returns (sent, received, latencies_ms)."""
        self.recv.clear()
        sent = [0]
        stop = threading.Event()
        bufs = self.states if input_topic == "/joint_states" else [self.template]
        pub = self.pubs[input_topic]

        def publisher():
            period = 1.0 / rate
            t0 = time.monotonic()
            k = 0
            n = int(rate * duration)
            while k < n and not stop.is_set():
                wait = t0 + k * period - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                sec, nsec = divmod(time.time_ns(), 1_000_000_000)
                buf = bufs[k % len(bufs)]
                buf[4:12] = np.array([sec, nsec], "<u4").tobytes()
                pub.publish(bytes(buf))
                k += 1
                sent[0] = k

        th = threading.Thread(target=publisher, daemon=True)
        th.start()
        while th.is_alive():
            self.ex.spin_once(timeout_sec=0.005)
        end = time.monotonic() + drain
        while time.monotonic() < end and len(self.recv) < sent[0]:
            self.ex.spin_once(timeout_sec=0.005)
        lat = np.array([r - s for r, s in self.recv], dtype=float) * 1e-6
        return sent[0], len(self.recv), lat

    def close(self):
        self.node.destroy_node()
        self.rclpy.try_shutdown()


def _state_templates(model, serialize_message, n=2000):
    """JointState CDR messages of the issue-15 stream (bench_estimation.stream: multi-sine
    motion, quantised noisy positions, noisy velocities), cycled by the JointState runs; the
    stamp is the send time (host stamps at the publishing rate)."""
    from sensor_msgs.msg import JointState

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from bench_estimation import stream

    s = stream(model, 0, seconds=n / 1000.0)
    out = []
    for i in range(n):
        m = JointState()
        m.name = list(model.joint_names)
        m.position, m.velocity = s["q"][i].tolist(), s["dq"][i].tolist()
        out.append(bytearray(serialize_message(m)))
    return out


def start(cmd):
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def stop(proc):
    proc.send_signal(2)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def measure(driver, name, cmd, topic, rate, duration):
    proc = start(cmd)
    try:
        driver.listen(topic, "JointJet" if topic.startswith("/echo") else "JerkBoundArray")
        if not driver.wait_matched(topic):
            print(
                f"{name}: did not come up: {proc.stderr.read() if proc.poll() is not None else ''}"
            )
            return None
        driver.run(rate, 1.0)  # 1 s warm-up, not counted (first DDS/Python-path calls)
        c0, w0 = cpu_seconds(proc.pid), time.monotonic()
        sent, got, lat = driver.run(rate, duration)
        cpu = (cpu_seconds(proc.pid) - c0) / (time.monotonic() - w0)
        p50, p99 = np.percentile(lat, [50, 99]) if lat.size else (np.nan, np.nan)
        print(
            f"{name:<34s} {rate:6.0f} Hz x {duration:4.0f} s: delivered {got}/{sent} "
            f"({100.0 * got / max(sent, 1):.2f} %), latency p50 {p50:.3f} ms p99 {p99:.3f} ms, "
            f"CPU {100 * cpu:.0f} %",
            flush=True,
        )
        return {"sent": sent, "got": got, "p50": p50, "p99": p99, "cpu": cpu}
    finally:
        stop(proc)


def interleaved(driver, node_cmd, rounds, seconds, rate=1000):
    """Echo and hyperkin both up, measured in alternating segments (echo, node, echo, node, …):
    the slow swings of this shared machine's load fall on both alike.  The idle one costs
    nothing (no input).  Returns per-kind pooled latencies, per-round p99s and CPU."""
    echo = start([sys.executable, "-c", ECHO, ECHO_INPUT])
    node = start(node_cmd)
    kinds = {
        "echo": (echo, "/echo/jerk_bounds", "JointJet", ECHO_INPUT),
        "node": (node, "/hyperkin/jerk_bounds", "JerkBoundArray", "/joint_jet"),
    }
    try:
        driver.listen("/echo/jerk_bounds", "JointJet")
        driver.listen("/hyperkin/jerk_bounds", "JerkBoundArray", keep=True)
        for kind, (proc, topic, _, inp) in kinds.items():
            if not driver.wait_matched(topic, input_topic=inp):
                print(
                    f"{kind}: did not come up: "
                    f"{proc.stderr.read() if proc.poll() is not None else ''}"
                )
                return None
            driver.run(rate, 1.0, input_topic=inp)  # warm-up, not counted
        res = {
            k: {"lat": [], "p99": [], "sent": 0, "got": 0, "cpu": 0.0, "wall": 0.0} for k in kinds
        }
        for r in range(rounds):
            for kind, (proc, topic, _, inp) in kinds.items():
                c0, w0 = cpu_seconds(proc.pid), time.monotonic()
                sent, got, lat = driver.run(rate, seconds, input_topic=inp)
                d = res[kind]
                d["cpu"] += cpu_seconds(proc.pid) - c0
                d["wall"] += time.monotonic() - w0
                d["sent"] += sent
                d["got"] += got
                d["lat"].append(lat)
                d["p99"].append(np.percentile(lat, 99) if lat.size else np.nan)
            e, n = res["echo"]["p99"][-1], res["node"]["p99"][-1]
            print(
                f"  round {r + 1}/{rounds}: p99 echo {e:.3f} ms, node {n:.3f} ms ({n - e:+.3f})",
                flush=True,
            )
        for d in res.values():
            d["lat"] = np.concatenate(d["lat"])
        return res
    finally:
        stop(node)
        stop(echo)


def max_rate(
    driver,
    cmd,
    topic,
    rates,
    step,
    type_name="JerkBoundArray",
    input_topic="/joint_jet",
    node=True,
):
    """Highest rate of ``rates`` delivered without loss over ``step`` s (``node``: the hyperkin
    node, whose /diagnostics count says whether a loss is on its input or its output side)."""
    proc = start(cmd)
    best = 0
    try:
        driver.listen(topic, type_name)
        if not driver.wait_matched(topic, input_topic=input_topic):
            return 0
        # warm-up, not counted (drained: a cold numba cache compiles the estimator's kernels)
        driver.run(1000, 1.0, drain=120.0, input_topic=input_topic)
        for rate in rates:
            before = driver.node_published() if node else None
            f0 = driver.fields_got[0]
            sent, got, lat = driver.run(rate, step, input_topic=input_topic)
            after = driver.node_published() if node else None
            ok = got == sent
            where = ""
            if not ok and before is not None and after is not None:  # the node's count tells where
                where = (
                    f" (the node published {after - before}, the driver received {got} bounds and "
                    f"{driver.fields_got[0] - f0} fields)"
                )
            print(
                f"  {rate:6.0f} Hz x {step:g} s: delivered {got}/{sent}, p99 "
                f"{np.percentile(lat, 99) if lat.size else float('nan'):.2f} ms "
                f"{'ok' if ok else 'LOSS'}{where}",
                flush=True,
            )
            if not ok:
                break
            best = rate
    finally:
        stop(proc)
    return best


_RUN_NODE = (
    "import runpy, sys; sys.path.insert(0, {root!r}); import hyperkin_ros; "
    "assert hyperkin_ros.__file__.startswith({root!r}), hyperkin_ros.__file__; "
    "runpy.run_module('hyperkin_ros.node', run_name='__main__')"
)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--duration", type=float, default=30.0, help="seconds per 1 kHz run (default 30)"
    )
    p.add_argument("--quick", action="store_true", help="5 s runs, short rate search")
    p.add_argument(
        "--rounds", type=int, default=10, help="alternating echo/node segments (default 10)"
    )
    p.add_argument("--no-rate", action="store_true", help="skip the max-rate search")
    p.add_argument(
        "--states-only",
        action="store_true",
        help="only the max-rate search, JointJet and JointState (default estimator parameters)",
    )
    p.add_argument("--no-single", action="store_true", help="skip the SingleThreadedExecutor runs")
    p.add_argument(
        "--no-fields-subscriber",
        action="store_true",
        help="do not subscribe to ~/motion_fields (the node then delivers ~/jerk_bounds only)",
    )
    p.add_argument(
        "--checkout",
        metavar="ROOT",
        help="run the node of another checkout (e.g. a git worktree of an older commit)",
    )
    p.add_argument(
        "-p",
        dest="params",
        action="append",
        default=[],
        metavar="NAME:=VALUE",
        help="extra node parameter (repeatable), e.g. -p publish_markers:=false",
    )
    args = p.parse_args(argv)
    dur = 5.0 if args.quick else args.duration
    driver = Driver(fields=not args.no_fields_subscriber)
    py = sys.executable
    node = [py, "-m", "hyperkin_ros.node"]
    if args.checkout:  # that checkout's hyperkin_ros first on sys.path (python -m of its node)
        root = os.path.abspath(args.checkout)
        node = [py, "-c", _RUN_NODE.format(root=root)]
        # (a checkout from before use_bundled_model: the bundled iiwa by its path)
        node += ["--ros-args", "-p", f"urdf_path:={root}/config/urdf/iiwa7.urdf"]
    else:
        node += ["--ros-args", "-p", "use_bundled_model:=true"]
    node += ["-p", "jerk_limit:=8.0", "-p", "order:=3"]
    for extra in args.params:
        node += ["-p", extra]
    print(
        f"node of {args.checkout or 'this checkout'}; "
        f"ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')}; {os.cpu_count()} CPUs; "
        f"load {os.getloadavg()[0]:.2f}",
        flush=True,
    )
    try:
        if args.states_only:
            return state_rates(driver, node, args.quick)
        seg = dur / args.rounds
        print(
            f"1 kHz, {args.rounds} rounds of {seg:.1f} s echo then {seg:.1f} s hyperkin "
            "(EventsExecutor), both processes up throughout:",
            flush=True,
        )
        res = interleaved(driver, node + ["-p", "executor:=events"], args.rounds, seg)
        if res:
            for kind, label in (
                ("echo", "echo node (floor, EventsExecutor)"),
                ("node", "hyperkin node, EventsExecutor"),
            ):
                d = res[kind]
                p50, p99 = np.percentile(d["lat"], [50, 99]) if d["lat"].size else (np.nan, np.nan)
                print(
                    f"{label:<34s} delivered {d['got']}/{d['sent']} "
                    f"({100.0 * d['got'] / max(d['sent'], 1):.2f} %), "
                    f"latency p50 {p50:.3f} ms p99 {p99:.3f} ms, "
                    f"CPU {100 * d['cpu'] / max(d['wall'], 1e-9):.0f} %",
                    flush=True,
                )
            diff = np.array(res["node"]["p99"]) - np.array(res["echo"]["p99"])
            pooled = np.percentile(res["node"]["lat"], 99) - np.percentile(res["echo"]["lat"], 99)
            print(
                f"p99 above the echo floor: {pooled:+.3f} ms pooled; "
                f"per round median {np.median(diff):+.3f} ms "
                f"(min {diff.min():+.3f}, max {diff.max():+.3f}); target +0.5 ms"
            )
        if not args.no_single:
            measure(
                driver,
                "hyperkin node, SingleThreadedExecutor",
                node + ["-p", "executor:=single"],
                "/hyperkin/jerk_bounds",
                1000,
                min(dur, 10.0),
            )
        if args.no_rate:
            return
        rates = [1000, 2000, 3000, 4000, 5000, 6000, 8000]
        step = 2.0 if args.quick else 3.0
        for kind in ("events",) if args.no_single else ("events", "single"):
            print(
                f"max sustained rate, {kind} executor (zero loss over {step:g} s steps):",
                flush=True,
            )
            best = max_rate(
                driver, node + ["-p", f"executor:={kind}"], "/hyperkin/jerk_bounds", rates, step
            )
            print(f"  => {best} Hz", flush=True)
        print(
            f"max sustained rate, echo node (one output; zero loss over {step:g} s steps):",
            flush=True,
        )
        best = max_rate(
            driver,
            [py, "-c", ECHO, ECHO_INPUT],
            "/echo/jerk_bounds",
            rates,
            step,
            "JointJet",
            ECHO_INPUT,
            node=False,
        )
        print(f"  => {best} Hz", flush=True)
        state_rates(driver, node, args.quick)
    finally:
        driver.close()


def state_rates(driver, node, quick: bool) -> None:
    """Max zero-loss rate of the JointState path (the issue-15 stream, default estimator: the
    self-tuned fit, delay 0.05 s; its held tail answered by the pause timer within the drain)
    beside the JointJet path, EventsExecutor, alternating kinds per rate step."""
    step = 2.0 if quick else 3.0
    cmd = node + ["-p", "executor:=events", "-p", "publish_markers:=false"]
    print(
        f"max sustained rate, JointJet then JointState (issue-15 stream, default estimator), "
        f"zero loss over {step:g} s steps, markers off; load {os.getloadavg()[0]:.2f}:",
        flush=True,
    )
    rates = [500, 1000, 1500, 2000, 3000, 4000, 5000, 6000, 8000]
    best = {}
    for kind, topic in (("JointJet", "/joint_jet"), ("JointState", "/joint_states")):
        print(f" {kind}:", flush=True)
        best[kind] = max_rate(driver, cmd, "/hyperkin/jerk_bounds", rates, step, input_topic=topic)
        print(f"  => {best[kind]} Hz", flush=True)
    print(
        f"JointState {best['JointState']} Hz, JointJet {best['JointJet']} Hz "
        f"(target JointState >= 3000 Hz); load {os.getloadavg()[0]:.2f}",
        flush=True,
    )


if __name__ == "__main__":
    main()
