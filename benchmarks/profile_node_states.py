"""Where a JointState sample's CPU goes in the node's callback, in-process (not a test).

  scripts/env.sh python benchmarks/profile_node_states.py [--samples 1500] [--cprofile 25]

A HyperkinNode (bundled iiwa, order 3, jerk limit 5, markers off, default estimator:
self-tuned, ``estimator.delay`` 0.05 s) gets the issue-15 noisy 1 kHz stream
(bench_estimation.stream) as CDR bytes through its JointState callback, 1 200 samples of
warm-up (the estimator's first tunings) and then ``--samples`` timed ones; printed: the thread
CPU µs per sample of the whole callback (how many samples took the step's one compiled call,
``SteadyStateStep.fused``), and of the step's three-call form's parts called one
by one on a second node fed the same stream (``SteadyStateStep.read``,
``InputHandler.estimate_joint_state`` — of which ``StreamEstimator.push`` and its compiled
kernel are timed on a twin estimator —, ``SteadyStateStep.answer``, the two publishes) beside
the JointJet callback and its compiled step (``node.steady.SteadyStep.step``).  ``--cprofile
N``: also cProfile's top N functions (by own time) of the JointState callback.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def _states(model, seed: int, n: int, start_ns: int | None = None) -> list[bytes]:
    from bench_estimation import stream
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    from hyperkin_ros.messages import ns_to_stamp

    s = stream(model, seed, seconds=n / 1000.0)
    off = 0 if start_ns is None else start_ns - int(s["stamps"][0])
    out = []
    for i in range(n):
        m = JointState()
        m.header.stamp = ns_to_stamp(int(s["stamps"][i]) + off)
        m.name = list(model.joint_names)
        m.position, m.velocity = s["q"][i].tolist(), s["dq"][i].tolist()
        out.append(bytes(serialize_message(m)))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=1500)
    ap.add_argument("--cprofile", type=int, default=0, metavar="N")
    args = ap.parse_args(argv)
    os.environ.setdefault("ROS_DOMAIN_ID", str(150 + os.getpid() % 50))
    import numpy as np
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.serialization import serialize_message

    from hyperkin_ros.messages import joint_jet
    from hyperkin_ros.node import HyperkinNode
    from hyperkin_ros.node.handler import stream_estimator

    rclpy.init()
    node, twin_node = (
        HyperkinNode(
            namespace=f"/prof{k}",
            parameter_overrides=[
                Parameter("use_bundled_model", value=True),
                Parameter("jerk_limit", value=5.0),
                Parameter("publish_markers", value=False),
                Parameter("joint_jet_topic", value="prof_unused"),
                Parameter("joint_states_topic", value="prof_unused_js"),
            ],
        )
        for k in range(2)
    )
    model, h = twin_node.handler.model, twin_node.handler
    warm, n = 1200, 1200 + args.samples
    states = _states(model, 0, n)
    rng = np.random.default_rng(0)
    jets = [
        bytes(
            serialize_message(
                joint_jet(
                    model.joint_names,
                    10**9 + i * 10**6,
                    rng.uniform(-1, 1, 7),
                    rng.normal(size=(3, 7)),
                    seq=i + 1,
                )
            )
        )
        for i in range(n)
    ]
    twin = stream_estimator(h.config, model.dof)  # (push timed on its own, same samples)
    dec = node._state_decoder
    cpu = time.thread_time_ns
    for i in range(warm):
        node._on_joint_state(states[i])
        node._on_joint_jet(jets[i])
        twin_node._on_joint_state(states[i])
        m = dec.decode(states[i])
        twin.push(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, m.position, m.velocity)
    t = {k: 0 for k in ("state", "jet")}
    for i in range(warm, n):
        c0 = cpu()
        node._on_joint_state(states[i])
        c1 = cpu()
        node._on_joint_jet(jets[i])
        t["state"] += c1 - c0
        t["jet"] += cpu() - c1
    step, jstep = twin_node._state_step, node._reader.step if node._reader else None
    print(
        f"per sample, thread CPU µs, {args.samples} samples 1 kHz stream; load "
        f"{os.getloadavg()[0]:.2f}; steady JointState step "
        f"{'on' if step is not None else 'OFF'} ({node.steady_state_samples} samples, "
        f"{node.fused_state_samples} in its one compiled call)"
    )
    print(f"  JointState callback  {t['state'] / 1e3 / args.samples:8.1f}")
    print(f"  JointJet callback    {t['jet'] / 1e3 / args.samples:8.1f}")
    if step is not None and jstep is not None:
        parts = {k: 0 for k in ("read", "estimate", "answer", "publish")}
        k = 0
        for r in states[warm:]:  # (twin_node: the same samples, its parts one by one)
            c0 = cpu()
            st = step.read(r)
            c1 = cpu()
            res, a = h.estimate_joint_state(
                st[0] * 1_000_000_000 + st[1], step.q, step.dq_or_none, step.unknown
            )
            c2 = cpu()
            if a is None or len(a.stamps) != 1:
                continue
            step.answer(int(a.stamps[0]), a.q, a.derivs, a.sigma)
            c3 = cpu()
            twin_node.pub_bounds.publish(step.bview.tobytes())
            twin_node.pub_fields.publish(step.fview.tobytes())
            c4 = cpu()
            h.joint_states_computed((True,))
            for key, d in zip(parts, (c1 - c0, c2 - c1, c3 - c2, c4 - c3)):
                parts[key] += d
            k += 1
        for key, v in parts.items():
            print(f"    {key:18s} {v / 1e3 / max(k, 1):8.1f}")
        samples = []
        for i in range(warm, n):
            m = dec.decode(states[i])
            t_ns = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
            samples.append((t_ns, np.array(m.position), np.array(m.velocity)))
        c0 = cpu()
        for t_ns, q, dq in samples:
            twin.push(t_ns, q, dq)
        c1 = cpu()
        print(f"    (StreamEstimator.push alone {(c1 - c0) / 1e3 / args.samples:8.1f})")
        last = None
        c0 = cpu()
        for r in jets[warm:]:
            jstep.step(r, last)
        print(f"  JointJet compiled step {(cpu() - c0) / 1e3 / args.samples:6.1f}")
    if args.cprofile:
        import cProfile
        import pstats

        more = _states(model, 2, n, int(h._last_stamp["joint_states"][0] * 10**9) + 10**9)
        for r in more[:warm]:
            node._on_joint_state(r)
        prof = cProfile.Profile()
        prof.enable()
        for r in more[warm:]:
            node._on_joint_state(r)
        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(args.cprofile)
    node.destroy_node()
    twin_node.destroy_node()
    rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
