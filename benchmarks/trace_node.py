"""Where a sample's latency goes inside the running node (not a test).

    scripts/env.sh python benchmarks/trace_node.py [--seconds 20] [-p NAME:=VALUE ...]

Starts ``hyperkin_node`` in a subprocess with thin timing wrappers around its JointJet
callback, the handler's compute step and the output writer (this file, re-run with
``--as-node``), drives it at 1 kHz from this process (bench_node's driver, which also
subscribes to ``~/motion_fields``), and joins the node's timestamps with the driver's
receive times by header stamp:

* in: header stamp (the driver's send time) → the node's callback starts;
* handler: callback start → publishing starts (decode, validation, the pipeline);
* publish: both outputs (and markers, when someone subscribes); for the steady JointJet step
  (``node.steady``), from the end of its compiled call to the end of the callback;
* end-to-end: stamp → ``~/jerk_bounds`` received by the driver;

each as p50/p90/p99 (µs), plus ``InputHandler.compute`` or the steady step's wall and thread-CPU
time, the means of the slowest 1 % end to end, and the garbage collections since the first
sample.  The wrappers append one tuple per sample to lists, which is what they cost.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np


def as_node(out_dir: str, ros_args: list[str]) -> int:
    """The node with timing wrappers; writes its records to ``out_dir`` at exit."""
    import atexit
    import gc

    import hyperkin_ros.node as N
    from hyperkin_ros.node.node import HyperkinNode
    from hyperkin_ros.node.outputs import OutputWriter
    from hyperkin_ros.node.steady import SteadyStep

    cb, pub, hand, gc_first = [], [], [], []
    on_jet, write, compute = HyperkinNode._on_joint_jet, OutputWriter.write, N.InputHandler.compute
    step, stepped = SteadyStep.step, {}

    def on_jet_timed(self, msg):
        if not gc_first:
            gc_first.append([d["collections"] for d in gc.get_stats()])
        t0 = time.time_ns()
        on_jet(self, msg)
        t1 = time.time_ns()
        if isinstance(msg, (bytes, bytearray)):
            sec, nsec = np.frombuffer(msg, "<u4", count=2, offset=4)
            s = int(sec) * 1_000_000_000 + int(nsec)
            cb.append((s, t0, t1))
            if s in stepped:  # the steady step: publishing (and bookkeeping) until the end
                pub.append((s, stepped.pop(s), t1))

    def write_timed(self, outs, pub_bounds, pub_fields):
        t0 = time.time_ns()
        n = write(self, outs, pub_bounds, pub_fields)
        t1 = time.time_ns()
        pub.extend((o.stamp_sec * 1_000_000_000 + o.stamp_nanosec, t0, t1) for o in outs)
        return n

    def compute_timed(self, q, derivs, stamps, estimated, reuse=False):
        t0, c0 = time.time_ns(), time.thread_time_ns()
        r = compute(self, q, derivs, stamps, estimated, reuse)
        hand.append((time.time_ns() - t0, time.thread_time_ns() - c0))
        return r

    def step_timed(self, raw, last):  # the steady JointJet path: one compiled call
        t0, c0 = time.time_ns(), time.thread_time_ns()
        r = step(self, raw, last)
        t1 = time.time_ns()
        hand.append((t1 - t0, time.thread_time_ns() - c0))
        if r is not None:
            stepped[r[0][0] * 1_000_000_000 + r[0][1]] = t1
        return r

    HyperkinNode._on_joint_jet, OutputWriter.write, N.InputHandler.compute = (
        on_jet_timed,
        write_timed,
        compute_timed,
    )
    SteadyStep.step = step_timed

    def dump():
        gc_now = [d["collections"] for d in gc.get_stats()]
        np.savez(
            os.path.join(out_dir, "node.npz"),
            cb=np.array(cb, np.int64).reshape(-1, 3),
            pub=np.array(pub, np.int64).reshape(-1, 3),
            hand=np.array(hand, np.int64).reshape(-1, 2),
            gc=np.array([b - a for a, b in zip(gc_first[0], gc_now)] if gc_first else [0, 0, 0]),
        )

    atexit.register(dump)
    sys.argv = ["hyperkin_node", "--ros-args"] + ros_args
    return N.main()


def pct(x) -> str:
    return " ".join(f"{np.percentile(x, q):11.1f}" for q in (50, 90, 99))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("-p", dest="params", action="append", default=[], metavar="NAME:=VALUE")
    ap.add_argument("--as-node", metavar="DIR", help=argparse.SUPPRESS)
    args, rest = ap.parse_known_args(argv)
    if args.as_node:  # (the node's own -p arguments were parsed into args.params)
        return as_node(args.as_node, [x for p in args.params for x in ("-p", p)] + rest)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import bench_node as B  # sets the private ROS domain before rclpy loads

    out = tempfile.mkdtemp(prefix="hyperkin_trace_")
    params = ["-p", "use_bundled_model:=true", "-p", "jerk_limit:=8.0", "-p", "order:=3"]
    params += ["-p", "executor:=events"]
    for p in args.params:
        params += ["-p", p]
    driver = B.Driver()
    proc = B.start([sys.executable, os.path.abspath(__file__), "--as-node", out] + params)
    try:
        driver.listen("/hyperkin/jerk_bounds", "JerkBoundArray")
        if not driver.wait_matched("/hyperkin/jerk_bounds"):
            print("the node did not come up")
            return 1
        driver.run(1000, 1.0)  # warm-up
        sent, got, _ = driver.run(1000, args.seconds)
        recv = np.array(driver.recv, np.int64)
    finally:
        B.stop(proc)
        driver.close()
    rec = np.load(os.path.join(out, "node.npz"))
    s2r = dict(zip(recv[:, 1].tolist(), recv[:, 0].tolist()))
    s2p = {s: (a, b) for s, a, b in rec["pub"].tolist()}
    rows = [
        (t0 - s, s2p[s][0] - t0, s2p[s][1] - s2p[s][0], s2r[s] - s)
        for s, t0, _ in rec["cb"].tolist()
        if s in s2r and s in s2p
    ]
    r = np.array(rows, float) * 1e-3
    print(f"1 kHz for {args.seconds:g} s: delivered {got}/{sent}, {len(r)} samples joined")
    print(f"{'(µs)':34s} {'p50':>11s} {'p90':>11s} {'p99':>11s}")
    for i, name in enumerate(
        [
            "in (stamp -> callback)",
            "handler (callback -> publishing)",
            "publish (both outputs)",
            "end-to-end (-> ~/jerk_bounds)",
        ]
    ):
        print(f"{name:34s} {pct(r[:, i])}")
    h = rec["hand"] * 1e-3
    # InputHandler.compute (the pipeline call and the Output rows) or the steady step, per call
    if len(h) > 10:
        print(f"{'pipeline call wall':34s} {pct(h[:, 0])}")
        print(f"{'pipeline call thread CPU':34s} {pct(h[:, 1])}")
    tail = r[:, 3] > np.percentile(r[:, 3], 99)
    print(
        "slowest 1 % end to end, means: in {:.0f}, handler {:.0f}, publish {:.0f}, "
        "end-to-end {:.0f} µs".format(*r[tail].mean(axis=0))
    )
    print(
        f"garbage collections since the first sample (gen 0, 1, 2): {rec['gc'].tolist()} "
        "(the wrappers' own records cause most of them)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
