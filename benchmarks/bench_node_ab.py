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


def run(checkout: str, samples: int) -> dict:
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    out = subprocess.run(
        [sys.executable, "-c", CHILD, os.path.abspath(checkout), str(samples)],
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
    ap.add_argument("--other", required=True, help="the other checkout (its root directory)")
    ap.add_argument("--samples", type=int, default=3000)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args(argv)
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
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


if __name__ == "__main__":
    sys.exit(main())
