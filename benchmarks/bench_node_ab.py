"""The node's per-sample cost in-process, this checkout against another one, side by side (not a
test).

  scripts/env.sh python benchmarks/bench_node_ab.py --other /path/to/old/checkout [--samples 3000]

Each checkout runs in fresh processes (its own ``hyperkin_ros`` first on sys.path), alternating,
``--rounds`` times: a HyperkinNode (bundled iiwa, order 3, jerk limit set, markers off, no
subscribers) gets a steady JointJet stream of CDR bytes through its JointJet callback, first
back to back (hot caches), then with 1 ms pauses (what a 1 kHz robot stream leaves the caches
like); the script prints the median µs per sample of each checkout and their ratio, in
wall-clock time and in the callback thread's CPU time (``time.thread_time``: what a loaded
machine inflates least).  The checkout's own ``hyperkin_msgs`` build is not needed: both use
this venv's.

  scripts/env.sh python benchmarks/bench_node_ab.py --states [--samples 3000] [--other ROOT]

``--states``: the JointState path against the JointJet fast path in one process (each checkout
in its own), blocks of 250 samples alternating, 1 ms apart: a HyperkinNode with the default
estimator parameters (self-tuned, ``estimator.delay`` 0.05 s) gets the issue-15 noisy 1 kHz
stream (bench_estimation.stream) through its JointState callback as CDR bytes (the node's raw
subscription; a checkout whose subscription is typed gets rclpy's deserialisation first, timed
with it); the JointJets as above.  Printed: the
mean and p50/p99 µs per sample (wall and thread CPU) of each path and the difference
(issue 15's target: JointState ≤ JointJet + 30 µs).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

CHILD = r"""
import json, os, sys, time
sys.path.insert(0, sys.argv[1])
os.environ["ROS_DOMAIN_ID"] = str(150 + os.getpid() % 50)
import numpy as np, rclpy
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
import hyperkin_ros
assert hyperkin_ros.__file__.startswith(sys.argv[1]), hyperkin_ros.__file__
from hyperkin_ros.node import HyperkinNode
from hyperkin_ros.messages import joint_jet
n_samples = int(sys.argv[2])
rclpy.init()
# urdf_path: the bundled iiwa in both checkouts (older ones do not know use_bundled_model)
urdf = os.path.join(sys.argv[1], "config", "urdf", "iiwa7.urdf")
node = HyperkinNode(parameter_overrides=[Parameter("urdf_path", value=urdf),
                                         Parameter("jerk_limit", value=5.0),
                                         Parameter("publish_markers", value=False),
                                         Parameter("joint_jet_topic", value="ab_unused")])
model = node.handler.model
rng = np.random.default_rng(0)
raws = [bytes(serialize_message(joint_jet(model.joint_names, 10**9 + i * 10**6,
                                          rng.uniform(-1, 1, 7), rng.normal(size=(3, 7)),
                                          seq=i + 1)))
        for i in range(2 * n_samples + 50)]
cb = node._on_joint_jet
for r in raws[:50]:
    cb(r)
cpu = time.thread_time
t, c = time.perf_counter(), cpu()
for r in raws[50:50 + n_samples]:
    cb(r)
hot, hot_cpu = (time.perf_counter() - t) / n_samples, (cpu() - c) / n_samples
paced, paced_cpu = [], []
for r in raws[50 + n_samples:]:
    t0, c0 = time.perf_counter(), cpu()
    cb(r)
    paced_cpu.append(cpu() - c0)
    paced.append(time.perf_counter() - t0)
    while time.perf_counter() - t0 < 1e-3:
        pass
print(json.dumps({"hot": hot * 1e6, "paced_p50": float(np.percentile(paced, 50)) * 1e6,
                  "paced_p99": float(np.percentile(paced, 99)) * 1e6,
                  "hot_cpu": hot_cpu * 1e6,
                  "paced_cpu_p50": float(np.percentile(paced_cpu, 50)) * 1e6,
                  "paced_cpu_p99": float(np.percentile(paced_cpu, 99)) * 1e6,
                  "accepted": node.handler.accepted}))
node.destroy_node()
rclpy.shutdown()
"""


CHILD_STATES = r"""
import json, os, sys, time
sys.path.insert(0, sys.argv[1])
sys.path.insert(0, os.path.join(sys.argv[3], "benchmarks"))
os.environ["ROS_DOMAIN_ID"] = str(150 + os.getpid() % 50)
import numpy as np, rclpy
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
import hyperkin_ros
assert hyperkin_ros.__file__.startswith(sys.argv[1]), hyperkin_ros.__file__
from hyperkin_ros.node import HyperkinNode
from hyperkin_ros.messages import joint_jet, ns_to_stamp
from bench_estimation import stream
n_samples = int(sys.argv[2])
rclpy.init()
urdf = os.path.join(sys.argv[1], "config", "urdf", "iiwa7.urdf")
node = HyperkinNode(parameter_overrides=[Parameter("urdf_path", value=urdf),
                                         Parameter("jerk_limit", value=5.0),
                                         Parameter("publish_markers", value=False),
                                         Parameter("joint_jet_topic", value="ab_unused"),
                                         Parameter("joint_states_topic", value="ab_unused_js")])
model = node.handler.model
rng = np.random.default_rng(0)
warm = 1200
n = warm + n_samples
jets = [bytes(serialize_message(joint_jet(model.joint_names, 10**9 + i * 10**6,
                                          rng.uniform(-1, 1, 7), rng.normal(size=(3, 7)),
                                          seq=i + 1)))
        for i in range(n)]
s = stream(model, 0, seconds=n / 1000.0)
states = []
for i in range(n):
    m = JointState()
    m.header.stamp = ns_to_stamp(int(s["stamps"][i]))
    m.name = list(model.joint_names)
    m.position, m.velocity = s["q"][i].tolist(), s["dq"][i].tolist()
    states.append(bytes(serialize_message(m)))
on_jet, on_state = node._on_joint_jet, node._on_joint_state
if getattr(node, "_state_decoder", None) is not None:  # a raw JointState subscription
    state = on_state
else:  # (rclpy's deserialisation, as the executor does for a typed subscription)
    def state(raw):
        on_state(deserialize_message(raw, JointState))
for i in range(warm):  # (the estimator's first tunings at 64, 256 and 1024 samples)
    on_jet(jets[i]); state(states[i])
cpu = time.thread_time
times = {"jet": [], "state": []}
block = 250
for b0 in range(warm, n, block):
    for kind, fn, raws in (("jet", on_jet, jets), ("state", state, states)):
        for r in raws[b0:b0 + block]:
            t0, c0 = time.perf_counter(), cpu()
            fn(r)
            c1, t1 = cpu(), time.perf_counter()
            times[kind].append((t1 - t0, c1 - c0))
            while time.perf_counter() - t0 < 1e-3:
                pass
out = {"accepted": node.handler.accepted, "held": node.handler.held}
for kind, v in times.items():
    a = np.array(v) * 1e6
    for j, clock in enumerate(("wall", "cpu")):
        out[f"{kind}_{clock}_mean"] = float(a[:, j].mean())
        out[f"{kind}_{clock}_p50"] = float(np.percentile(a[:, j], 50))
        out[f"{kind}_{clock}_p99"] = float(np.percentile(a[:, j], 99))
print(json.dumps(out))
node.destroy_node()
rclpy.shutdown()
"""


def run(checkout: str, samples: int, child: str = CHILD) -> dict:
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run(
        [sys.executable, "-c", child, os.path.abspath(checkout), str(samples), here],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    if out.returncode:
        raise SystemExit(f"{checkout}: {out.stderr.strip().splitlines()[-1]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--other", help="the other checkout (its root directory)")
    ap.add_argument("--samples", type=int, default=3000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument(
        "--states", action="store_true", help="JointState path vs JointJet fast path (see above)"
    )
    args = ap.parse_args(argv)
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if args.states:
        return states(here, args)
    if not args.other:
        ap.error("--other is needed (or --states)")
    res = {"this": [], "other": []}
    for _ in range(args.rounds):
        for key, path in (("other", args.other), ("this", here)):
            res[key].append(run(path, args.samples))
    print(
        f"per JointJet sample in the node's callback (µs, median of {args.rounds} rounds, "
        f"{args.samples} samples each; {time.strftime('%Y-%m-%d %H:%M')})"
    )
    keys = ("hot", "paced_p50", "paced_p99", "hot_cpu", "paced_cpu_p50", "paced_cpu_p99")
    print(
        f"{'':14s} {'hot':>8s} {'1 ms apart p50':>15s} {'p99':>8s} | thread CPU: "
        f"{'hot':>8s} {'1 ms apart p50':>15s} {'p99':>8s}"
    )
    med = {}
    for key in ("other", "this"):
        rows = res[key]
        med[key] = {k: sorted(r[k] for r in rows)[len(rows) // 2] for k in keys}
        m = [med[key][k] for k in keys]
        print(
            f"{key:14s} {m[0]:8.1f} {m[1]:15.1f} {m[2]:8.1f} |             "
            f"{m[3]:8.1f} {m[4]:15.1f} {m[5]:8.1f}"
        )
    print(
        "this / other:  " + "  ".join(f"{k} {med['this'][k] / med['other'][k]:.2f}x" for k in keys)
    )
    print(f"load average {os.getloadavg()[0]:.2f}")
    return 0


def states(here: str, args) -> int:
    """--states: per checkout, the median over rounds of each figure of CHILD_STATES."""
    paths = [("this", here)] + ([("other", args.other)] if args.other else [])
    res = {k: [] for k, _ in paths}
    for _ in range(args.rounds):
        for key, path in paths:
            res[key].append(run(path, args.samples, CHILD_STATES))
    print(
        f"per sample in the node's callbacks, 1 ms apart, alternating blocks of 250 (µs, median "
        f"of {args.rounds} rounds of {args.samples} samples each; "
        f"{time.strftime('%Y-%m-%d %H:%M')}; JointState: from CDR bytes)"
    )
    print(
        f"{'':22s} {'mean':>8s} {'p50':>8s} {'p99':>8s} | CPU {'mean':>8s} {'p50':>8s} {'p99':>8s}"
    )
    for key, _ in paths:
        rows = res[key]
        med = {k: sorted(r[k] for r in rows)[len(rows) // 2] for k in rows[0]}
        for kind, label in (("jet", "JointJet"), ("state", "JointState")):
            v = [med[f"{kind}_{c}_{s}"] for c in ("wall", "cpu") for s in ("mean", "p50", "p99")]
            print(
                f"{key + ' ' + label:22s} {v[0]:8.1f} {v[1]:8.1f} {v[2]:8.1f} |     "
                f"{v[3]:8.1f} {v[4]:8.1f} {v[5]:8.1f}"
            )
        d = {c: med[f"state_{c}_mean"] - med[f"jet_{c}_mean"] for c in ("wall", "cpu")}
        print(
            f"{key}: JointState - JointJet, mean: wall {d['wall']:+.1f} µs, thread CPU "
            f"{d['cpu']:+.1f} µs (target <= +30 µs); accepted {med['accepted']:.0f}, "
            f"held at the end {med['held']:.0f}"
        )
    print(f"load average {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
