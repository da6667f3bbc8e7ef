"""``hyperkin_demo``: the node live on the bundled iiwa 7 with a synthetic 1 kHz trajectory.

Starts ``hyperkin_node`` (a separate process, bundled iiwa), publishes a smooth
multi-sine joint trajectory as ``JointJet`` at 1 kHz with exact analytic
derivatives (inside the iiwa joint position and velocity limits), listens to
``/hyperkin/jerk_bounds``, prints one summary line per second (output rate,
input→output latency, the link with the largest jerk bound and its value) and
writes a PNG plot of every link's jerk bound over time.

    hyperkin_demo [--duration 10] [--rate 1000] [--jerk-limit 20] [--plot out/hyperkin_demo.png]
"""

from __future__ import annotations

import argparse
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from .kinematics import KinematicModel
from .resources import bundled_urdf


class MultiSine:
    """q_i(t) = c_i + Σ_k A_ik sin(ω_ik t + φ_ik), with exact derivatives of any order.

    Amplitudes are scaled so that Σ_k |A_ik| ≤ ``margin`` × half the joint range and
    Σ_k |A_ik| ω_ik ≤ ``margin`` × the velocity limit: the trajectory stays inside
    both limits for all t.
    """

    def __init__(
        self,
        lower,
        upper,
        vmax,
        *,
        sines: int = 3,
        seed: int = 0,
        margin: float = 0.8,
        freq_range=(0.15, 0.8),
    ):
        rng = np.random.default_rng(seed)
        lower, upper, vmax = (np.asarray(x, float) for x in (lower, upper, vmax))
        lower = np.where(np.isfinite(lower), lower, -np.pi)
        upper = np.where(np.isfinite(upper), upper, np.pi)
        vmax = np.where(np.isfinite(vmax), vmax, 2.0)
        dof = lower.size
        self.c = 0.5 * (lower + upper)
        self.w = 2 * np.pi * rng.uniform(*freq_range, size=(dof, sines))
        self.phase = rng.uniform(0, 2 * np.pi, size=(dof, sines))
        amp = rng.uniform(0.3, 1.0, size=(dof, sines))
        half = 0.5 * (upper - lower)
        s_pos = margin * half / amp.sum(axis=1)
        s_vel = margin * vmax / (amp * self.w).sum(axis=1)
        self.amp = amp * np.minimum(s_pos, s_vel)[:, None]

    def jet(self, t: float, order: int):
        """q (dof,) and derivatives (order, dof) at time t (s)."""
        j = np.arange(order + 1)[:, None, None]
        arg = self.w[None] * t + self.phase[None] + j * (np.pi / 2)
        terms = self.amp[None] * self.w[None] ** j * np.sin(arg)  # (order+1, dof, sines)
        d = terms.sum(axis=-1)
        return self.c + d[0], d[1:]


def node_command() -> list[str]:
    """The command that starts the node: the ``hyperkin_node`` console script when it is on PATH
    (what ``ros2 run hyperkin_ros hyperkin_node`` runs), else ``python -m hyperkin_ros.node``."""
    exe = shutil.which("hyperkin_node")
    return [exe] if exe else [sys.executable, "-m", "hyperkin_ros.node"]


def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """Stop a child process like Ctrl-C: SIGINT, wait up to ``timeout`` s, else SIGKILL (and
    reap it)."""
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _parse(argv):
    p = argparse.ArgumentParser(prog="hyperkin_demo", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--duration", type=float, default=10.0, help="seconds of trajectory (default 10)"
    )
    p.add_argument("--rate", type=float, default=1000.0, help="JointJet rate in Hz (default 1000)")
    p.add_argument("--order", type=int, default=3, help="derivative order (default 3)")
    p.add_argument(
        "--jerk-limit", type=float, default=20.0, help="global jerk limit m/s^3 (default 20)"
    )
    p.add_argument(
        "--plot", default="out/hyperkin_demo.png", help="PNG path (default out/hyperkin_demo.png)"
    )
    p.add_argument(
        "--executor", default="events", choices=["events", "single"], help="node executor"
    )
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = _parse(sys.argv[1:] if argv is None else argv)
    import rclpy
    from hyperkin_msgs.msg import JerkBoundArray, JointJet
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from .wire import JointJetLayout
    from .node import make_executor

    model = KinematicModel.from_urdf(str(bundled_urdf()))
    traj = MultiSine(model.lower, model.upper, model.velocity_limit, seed=args.seed)
    # the trajectory really is inside the limits (checked on a dense grid)
    tt = np.linspace(0, args.duration, 2001)
    qs = np.array([traj.jet(t, 1)[0] for t in tt])
    vs = np.array([traj.jet(t, 1)[1][0] for t in tt])
    assert np.all(qs >= model.lower) and np.all(qs <= model.upper)
    assert np.all(np.abs(vs) <= model.velocity_limit)

    node_cmd = node_command() + [
        "--ros-args",
        "-p",
        "use_bundled_model:=true",  # (the default follows robot_description)
        "-p",
        f"order:={args.order}",
        "-p",
        f"jerk_limit:={args.jerk_limit}",
        "-p",
        f"executor:={args.executor}",
        "-p",
        "publish_markers:=true",
    ]
    proc = subprocess.Popen(node_cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log_lines: list[str] = []
    threading.Thread(
        target=lambda: [log_lines.append(x) for x in proc.stdout], daemon=True
    ).start()

    rclpy.init()
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *a: stop.set())
    signal.signal(signal.SIGTERM, lambda *a: stop.set())
    node = rclpy.create_node("hyperkin_demo")
    # 1 s of samples at 1 kHz each way (the node's own depths are 500): a stall of this
    # process must not drop samples in its own queues and be counted against the node
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    pub = node.create_publisher(JointJet, "/joint_jet", qos)
    received = []  # (recv_ns, stamp_ns, max_jerk (L,), any_exceeded)
    link_names: list[str] = []

    def on_bounds(msg):
        now = time.time_ns()
        if not link_names:
            link_names.extend(jb.link for jb in msg.links)
        received.append(
            (
                now,
                msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec,
                [jb.max_jerk for jb in msg.links],
                msg.any_exceeded,
            )
        )

    node.create_subscription(JerkBoundArray, "/hyperkin/jerk_bounds", on_bounds, qos)
    ex = make_executor("events")
    ex.add_node(node)
    code = 0
    try:
        t_end = time.monotonic() + 30
        while not stop.is_set() and time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.05)
            if proc.poll() is not None:
                print(
                    "hyperkin_demo: the node exited early:\n" + "".join(log_lines), file=sys.stderr
                )
                return 1
            if pub.get_subscription_count() and node.count_publishers("/hyperkin/jerk_bounds"):
                break
        time.sleep(0.5)  # let both matches complete
        print(
            f"hyperkin_demo: node up (bundled iiwa7, order {args.order}, "
            f"jerk limit {args.jerk_limit} m/s^3, {args.executor} executor); "
            f"publishing JointJet at {args.rate:g} Hz for {args.duration:g} s",
            flush=True,
        )
        sent = [0]
        # CDR from numpy: keeps this process light
        encoder = JointJetLayout(model.joint_names, args.order)

        def publisher():
            period = 1.0 / args.rate
            t0 = time.monotonic()
            k = 0
            while not stop.is_set():
                t = k * period
                if t > args.duration:
                    break
                wait = t0 + t - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                q, d = traj.jet(t, args.order)
                # seq: the node counts gaps exactly
                pub.publish(encoder.encode(time.time_ns(), q, d, seq=k + 1))
                k += 1
                sent[0] = k

        th = threading.Thread(target=publisher, daemon=True)
        start = time.monotonic()
        th.start()
        next_report, seen = start + 1.0, 0
        while not stop.is_set() and (th.is_alive() or len(received) < sent[0]):
            ex.spin_once(timeout_sec=0.01)
            now = time.monotonic()
            if not th.is_alive() and now - start > args.duration + 3:
                break  # drain at most 3 s after the last sample
            if now >= next_report:
                chunk = received[seen:]
                seen = len(received)
                if chunk:
                    lat = np.array([r - s for r, s, _, _ in chunk]) * 1e-6
                    mj = np.array([m for _, _, m, _ in chunk])
                    (li,) = np.unravel_index(np.argmax(mj.max(axis=0)), mj.shape[1:])
                    over = sum(1 for *_, e in chunk if e)
                    print(
                        f"t={now - start:5.1f}s  rate {len(chunk):5d} Hz  latency p50 "
                        f"{np.percentile(lat, 50):.2f} ms p99 {np.percentile(lat, 99):.2f} ms  "
                        f"max jerk bound {link_names[li]} {mj[:, li].max():8.3f} m/s^3  "
                        f"over limit in {over} samples",
                        flush=True,
                    )
                else:
                    print(f"t={now - start:5.1f}s  rate     0 Hz (no output yet)", flush=True)
                next_report += 1.0
        th.join(timeout=1)
        n_sent, n_recv = sent[0], len(received)
        lat = np.array([r - s for r, s, _, _ in received]) * 1e-6 if received else np.zeros(1)
        print(
            f"hyperkin_demo: sent {n_sent}, received {n_recv} "
            f"({100.0 * n_recv / max(n_sent, 1):.2f} %), "
            f"latency p50 {np.percentile(lat, 50):.2f} ms p99 {np.percentile(lat, 99):.2f} ms",
            flush=True,
        )
        if n_recv == 0:
            code = 1
        else:
            path = Path(args.plot)
            _plot(path, received, link_names, args.jerk_limit)
            print(f"hyperkin_demo: plot written to {path}")
    finally:
        stop_process(proc)
        node.destroy_node()
        rclpy.try_shutdown()
    return code


def _plot(path: Path, received, link_names, limit):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t0 = received[0][1]
    t = (np.array([s for _, s, _, _ in received]) - t0) * 1e-9
    mj = np.array([m for _, _, m, _ in received])
    fig, ax = plt.subplots(figsize=(10, 5), dpi=110)
    for i, name in enumerate(link_names):
        ax.plot(t, mj[:, i], lw=1.0, label=name)
    if limit and np.isfinite(limit) and limit > 0:
        ax.axhline(limit, color="k", ls="--", lw=1, label=f"limit {limit:g}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("max jerk over link geometry (m/s³)")
    ax.set_title("hyperkin: per-link jerk bounds, iiwa 7, synthetic multi-sine at 1 kHz")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
