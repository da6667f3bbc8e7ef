"""Benchmark (not a test): accuracy, σ calibration and speed of the JointState estimators.

Streams (issue #15), bundled iiwa 7, order 3:
  * true sample times on a periodic clock (rate Hz); positions quantised to 1e-6 rad after
    N(0, 2e-6 rad) noise; velocities with N(0, 1e-3 rad/s) noise;
  * header stamps = true time + N(0, (1 % of the period)²), and 0.2 % of the stamps up to 5 ms
    late (uniform); a late stamp holds back the next ones like a stalled host stamping a
    burst (each stamp at least 1 µs after the previous one, so stamps stay increasing);
  * per joint, 3 sines with log-uniform frequencies in the motion band (default 0.1–2 Hz) and
    random phases, scaled inside 80 % of the iiwa's position range and velocity limit.
Variants: without noise (exact values and stamps), without velocities, 100 / 500 Hz, motion
at 0.5 Hz and 5 Hz (band ±20 %).  Exact per-link ``max_jerk`` from the analytic multi-sine
derivatives through ``pipeline.link_outputs``; the error is the RMS over samples of
(estimated − exact) ``max_jerk`` over that link's RMS exact ``max_jerk``, worst link, mean over
seeds (%).  σ columns: the fraction of samples with |error| ≤ 2σ (worst link) and the median σ
over the median |error| (largest link).

    scripts/env.sh python benchmarks/bench_estimation.py [--seconds S] [--seeds K] [--quick]
    scripts/env.sh python benchmarks/bench_estimation.py --node [--seconds 10] [--seeds 3]

``--node``: the real node over DDS with its default parameters (and with
``estimator.delay:=0``): a publisher process sends each stream's JointStates (its jittered
stamps, noisy positions and velocities) at the stream's rate to a ``hyperkin_node`` process
(bundled iiwa), and this process collects ``~/jerk_bounds``; each output is matched to its
sample by stamp and scored as above (error of all outputs, and without the first second: the
fit before the first tuning), with σ = ``max_jerk_sigma``; ``--pace F`` publishes at F × the
stream's rate (same stamps) when the machine is too loaded for the node to keep up; the
node's JointState input is made reliable by a QoS override (a sample its best-effort input
drops leaves a hole the estimator does not know of).  Targets
(issue 15): ≤ 4 % with the default delay, ≤ 15 % with delay 0; |error| ≤ 2σ in ≥ 90 % of
samples, median σ ≤ 3 × median |error|.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hyperkin_ros import autofit as A  # noqa: E402
from hyperkin_ros import estimator as E  # noqa: E402
from hyperkin_ros.kinematics import KinematicModel  # noqa: E402
from hyperkin_ros.pipeline import Workspace, link_outputs  # noqa: E402
from hyperkin_ros.resources import bundled_urdf  # noqa: E402

T0 = 1_700_000_000 * 10**9
ORDER = 3


def multisine(model, rng, band, n_sines=3):
    """(amplitude, ω, phase, centre) per joint: (dof, k) arrays and (dof,), inside 80 % of the
    position range and the velocity limit."""
    dof = model.dof
    lo, hi = np.log(band[0]), np.log(band[1])
    w = 2 * np.pi * np.exp(rng.uniform(lo, hi, size=(dof, n_sines)))
    u = rng.uniform(0.5, 1.0, size=(dof, n_sines))
    half = 0.5 * (model.upper - model.lower)
    scale = np.minimum(0.8 * half / u.sum(1), 0.8 * model.velocity_limit / (u * w).sum(1))
    amp = u * scale[:, None]
    room = half - amp.sum(1)
    centre = 0.5 * (model.upper + model.lower) + rng.uniform(-0.5, 0.5, dof) * room
    phase = rng.uniform(0, 2 * np.pi, size=(dof, n_sines))
    return amp, w, phase, centre


def jets(params, t, order=ORDER):
    """q (N, dof) and derivatives (N, order, dof) of the multi-sine at times t (s)."""
    amp, w, ph, c = params
    arg = t[:, None, None] * w + ph  # (N, dof, k)

    def d(k):
        return (amp * w**k * np.sin(arg + k * np.pi / 2)).sum(-1)

    return c + d(0), np.stack([d(k) for k in range(1, order + 1)], axis=1)


def stream(model, seed, rate=1000.0, seconds=20.0, band=(0.1, 2.0), noise=True, velocity=True):
    """One stream: dict of stamps (N,) ns, q, dq (or None) as measured, and the exact q, derivs
    at the true sample times."""
    rng = np.random.default_rng(seed)
    params = multisine(model, rng, band)
    n = int(round(seconds * rate))
    period_ns = int(round(1e9 / rate))
    t_true = np.arange(n) * period_ns
    q, d = jets(params, t_true * 1e-9)
    if noise:
        qm = np.round((q + rng.normal(0, 2e-6, q.shape)) / 1e-6) * 1e-6
        dqm = d[:, 0] + rng.normal(0, 1e-3, q.shape)
        st = t_true + rng.normal(0, 0.01 * period_ns, n)
        late = rng.random(n) < 0.002
        st[late] += rng.uniform(0, 5e6, int(late.sum()))
        st = np.round(st).astype(np.int64)
        for i in range(1, n):  # a late stamp holds back the next ones (increasing by >= 1 µs)
            if st[i] <= st[i - 1]:
                st[i] = st[i - 1] + 1000
    else:
        qm, dqm, st = q.copy(), d[:, 0].copy(), t_true.copy()
    return dict(
        stamps=T0 + st, q=qm, dq=dqm if velocity else None, q_exact=q, d_exact=d, rate=rate
    )


class Scorer:
    """Exact max_jerk of a stream once; errors of estimates against it."""

    def __init__(self, model):
        self.model = model
        self.ws = Workspace(model, ORDER)

    def exact(self, s):
        return link_outputs(self.ws, s["q_exact"], s["d_exact"]).max_jerk

    def error(self, s, exact, derivs, valid, sigma=None):
        """(worst-link relative RMS error, worst-link 2σ coverage, largest median σ / median
        |error|) over the valid samples."""
        mj = link_outputs(self.ws, s["q"][valid], derivs[valid]).max_jerk
        ex = exact[valid]
        err = mj - ex
        rel = np.sqrt(np.mean(err**2, 0)) / np.sqrt(np.mean(ex**2, 0))
        if sigma is None:
            return float(rel.max()), None, None
        cover = np.mean(np.abs(err) <= 2 * sigma[valid], axis=0)
        ratio = np.median(sigma[valid], 0) / np.maximum(np.median(np.abs(err), 0), 1e-300)
        return float(rel.max()), float(cover.min()), float(ratio.max())


def offline_fixed(s, window):
    return E.centered_derivatives(s["stamps"], s["q"], ORDER, window=window, dq=s["dq"])


def causal_fixed(s, window):
    est = E.CausalPolyEstimator(s["q"].shape[1], ORDER, window=window)
    n = len(s["stamps"])
    out, valid = np.zeros((n, ORDER, s["q"].shape[1])), np.zeros(n, bool)
    dq = s["dq"]
    for i in range(n):
        r = est.update(s["stamps"][i], s["q"][i], None if dq is None else dq[i])
        if r is not None:
            out[i], valid[i] = r, True
    return out, valid


def auto(s, sc, every=5):
    """The self-tuning fit, with max_jerk σ on every ``every``-th sample (linearisation cost)."""
    est = A.auto_derivatives(s["stamps"], s["q"], ORDER, dq=s["dq"])
    return est.derivs, est.valid, est


def sigma_of(sc, s, est, rows):
    out = link_outputs(sc.ws, s["q"][rows], est.derivs[rows])
    return A.max_jerk_sigma(
        sc.model, s["q"][rows], est.derivs[rows], est.sigma[rows], out, sc.ws.links
    )


def analyze_bag(s, model, tmp):
    """``hyperkin analyze`` defaults on the stream written to an MCAP bag: max_jerk (N, S)."""
    import shutil

    from rosbags.rosbag2 import StoragePlugin, Writer

    from hyperkin_ros import bag as B

    path, csv = Path(tmp) / "in", Path(tmp) / "b.csv"
    shutil.rmtree(path, ignore_errors=True)
    names = list(model.joint_names)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/joint_states", B.JOINT_STATE, typestore=B.typestore())
        for i, st in enumerate(s["stamps"]):
            dq = () if s["dq"] is None else s["dq"][i]
            w.write(c, int(st), B.encode_joint_state(int(st), names, s["q"][i], dq))
    t = time.process_time()
    summ = B.analyze_bag(str(path), csv=str(csv), progress=False)
    cost = time.process_time() - t
    nl = len(model.link_names) - 1
    mj = np.loadtxt(csv, delimiter=",", skiprows=1, usecols=4).reshape(-1, nl)
    return mj, summ, cost


def causal_auto(s, delay):
    """The node's estimator self-tuning (window=None) with ``delay`` s: each estimate is placed
    at the sample it describes; σ of the derivatives beside."""
    dof = s["q"].shape[1]
    est = E.CausalPolyEstimator(dof, ORDER, window=None, delay=delay)
    n = len(s["stamps"])
    out, valid = np.zeros((n, ORDER, dof)), np.zeros(n, bool)
    sig = np.zeros((n, ORDER, dof))
    dq = s["dq"]
    for i in range(n):
        r = est.update(s["stamps"][i], s["q"][i], None if dq is None else dq[i])
        if r is not None and est.sigma is not None:  # (the fixed-window warm-up is not scored)
            k = int(np.searchsorted(s["stamps"], est.estimate_stamp))
            out[k], valid[k], sig[k] = r, True, est.sigma
    return out, valid, sig


def methods(args):
    """name -> f(stream) -> (derivs, valid[, sigma])."""
    m = {
        "analyze, window 15 (old default)": lambda s: offline_fixed(s, 15),
        "analyze, window 101": lambda s: offline_fixed(s, 101),
        "analyze, self-tuned (new default)": "auto",
    }
    if not args.quick:
        m["node causal, window 15 (old default)"] = lambda s: causal_fixed(s, 15)
        m["node causal, window 101"] = lambda s: causal_fixed(s, 101)
        m["node causal, self-tuned, delay 0"] = lambda s: causal_auto(s, 0.0)[:2]
        m["node causal, self-tuned, delay 50 ms"] = lambda s: causal_auto(s, 0.05)[:2]
    return m


def cases(args):
    sec = args.seconds
    base = dict(rate=1000.0, seconds=sec, band=(0.1, 2.0))
    out = [
        ("1 kHz noisy (issue)", base),
        ("1 kHz noisy, no velocity", dict(base, velocity=False)),
        ("1 kHz exact", dict(base, noise=False)),
    ]
    if not args.quick:
        out += [
            ("100 Hz noisy", dict(base, rate=100.0, seconds=max(sec, 60.0))),
            ("500 Hz noisy", dict(base, rate=500.0)),
            ("1 kHz noisy, 0.5 Hz motion", dict(base, band=(0.4, 0.6))),
            ("1 kHz noisy, 5 Hz motion", dict(base, band=(4.0, 6.0))),
        ]
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="offline methods, three cases")
    ap.add_argument("--bag", action="store_true", help="also hyperkin analyze on MCAP bags")
    ap.add_argument(
        "--only", default="", help="methods (--node: streams) whose name contains this text"
    )
    ap.add_argument("--speed", type=float, default=0, help="time the fit on a stream of S s")
    ap.add_argument("--node", action="store_true", help="the node over DDS (see above)")
    ap.add_argument(
        "--pace",
        type=float,
        default=1.0,
        help="--node: publish at this fraction of the stream's rate (stamps unchanged; < 1 "
        "when the machine is too loaded for the node to keep up in real time)",
    )
    args = ap.parse_args()
    model = KinematicModel.from_urdf(bundled_urdf())
    sc = Scorer(model)
    if args.node:
        return node_table(model, sc, args)
    ms = {k: v for k, v in methods(args).items() if args.only in k}
    print(
        f"{'stream':32s} {'method':42s} {'err %':>8s} {'2σ cov':>7s} {'σ/|e|':>6s} {'µs/smp':>7s}"
    )
    for cname, kw in cases(args):
        streams = [stream(model, seed, **kw) for seed in range(args.seeds)]
        exact = [sc.exact(s) for s in streams]
        for mname, f in ms.items():
            errs, covs, ratios, cost = [], [], [], 0.0
            for s, ex in zip(streams, exact):
                t = time.process_time()
                r = auto(s, sc) if f == "auto" else f(s)
                cost += (time.process_time() - t) / len(s["stamps"])
                if f == "auto":
                    rows = np.arange(0, len(s["q"]), 5)  # σ on every 5th sample (its cost)
                    sig = np.zeros_like(ex)
                    sig[rows] = sigma_of(sc, s, r[2], rows)
                    keep = np.zeros(len(ex), bool)
                    keep[rows] = True
                    r = (r[0], r[1] & keep, sig)
                e, c, q = sc.error(s, ex, *r)
                errs.append(e), covs.append(c), ratios.append(q)
            cov = "" if covs[0] is None else f"{min(covs):7.3f}"
            rat = "" if ratios[0] is None else f"{max(ratios):6.2f}"
            print(
                f"{cname:32s} {mname:42s} {100 * np.mean(errs):8.2f} {cov:>7s} {rat:>6s} "
                f"{1e6 * cost / len(streams):7.2f}",
                flush=True,
            )
    if args.bag:
        bag_table(model, sc, args)
    if args.speed:
        speed(model, args.speed)


def bag_table(model, sc, args):
    """``hyperkin analyze`` (defaults) of the 1 kHz issue streams written to bags."""
    import tempfile

    for cname, kw in cases(args)[:2]:
        errs = []
        for seed in range(args.seeds):
            s = stream(model, seed, **kw)
            with tempfile.TemporaryDirectory() as tmp:
                mj, summ, cost = analyze_bag(s, model, tmp)
            ex = sc.exact(s)
            errs.append(np.max(np.sqrt(np.mean((mj - ex) ** 2, 0) / np.mean(ex**2, 0))))
            desc = summ.estimator if hasattr(summ, "estimator") else ""
        print(
            f"{cname:32s} {'hyperkin analyze (bag, defaults)':42s} {100 * np.mean(errs):8.2f}"
            f"   (worst seed {100 * max(errs):.2f} %; {len(s['q']) / cost:,.0f} samples/s) {desc}"
        )


def speed(model, seconds):
    s = stream(model, 0, seconds=seconds)
    n = len(s["q"])
    t = time.process_time()
    A.auto_derivatives(s["stamps"], s["q"], ORDER, dq=s["dq"])
    full = time.process_time() - t
    t = time.process_time()
    A.auto_derivatives(s["stamps"], s["q"], ORDER)
    nov = time.process_time() - t
    print(
        f"self-tuned fit, {n} samples x 7 joints: {1e6 * full / n:.2f} µs/sample with "
        f"velocities, {1e6 * nov / n:.2f} without (process CPU time)"
    )


PUBLISHER = r"""
import sys, time
import numpy as np, rclpy
from builtin_interfaces.msg import Time
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from sensor_msgs.msg import JointState
data = np.load(sys.argv[1])
names = sys.argv[3].split(",")
rclpy.init()
node = rclpy.create_node("bench_estimation_publisher", namespace=sys.argv[2])
pub = node.create_publisher(
    JointState, "joint_states", QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
)
raws = []
for i, st in enumerate(data["stamps"].tolist()):
    m = JointState()
    m.header.stamp = Time(sec=st // 10**9, nanosec=st % 10**9)
    m.name = names
    m.position = data["q"][i].tolist()
    if "dq" in data:
        m.velocity = data["dq"][i].tolist()
    raws.append(serialize_message(m))
end = time.monotonic() + 60
while pub.get_subscription_count() < 1 and time.monotonic() < end:
    time.sleep(0.05)
time.sleep(1.0)
period = 1.0 / (float(data["rate"]) * float(sys.argv[4]))
t0 = time.monotonic()
for k, raw in enumerate(raws):
    wait = t0 + k * period - time.monotonic()
    if wait > 0:
        time.sleep(wait)
    pub.publish(raw)
time.sleep(1.0)
print("published", len(raws), flush=True)
node.destroy_node()
rclpy.shutdown()
"""


def node_run(model, s, delay, tmp, tag, pace=1.0):
    """One stream through a hyperkin_node process over DDS: (index of each output's sample,
    max_jerk (K, S), max_jerk_sigma (K, S), outputs not matching a sample)."""
    import os
    import subprocess

    import rclpy
    from hyperkin_msgs.msg import JerkBoundArray
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.serialization import deserialize_message

    from hyperkin_ros.demo import node_command
    from hyperkin_ros.node import make_executor

    ns = f"/bench_est_{os.getpid()}_{tag}"
    data = Path(tmp) / f"{tag}.npz"
    arrays = dict(stamps=s["stamps"], q=s["q"], rate=s["rate"])
    if s["dq"] is not None:
        arrays["dq"] = s["dq"]
    np.savez(data, **arrays)
    params = ["-p", "use_bundled_model:=true", "-p", "publish_markers:=false"]
    # the JointState input reliable (a QoS override, not an estimator parameter): a loaded
    # machine's best-effort drops would leave holes the uniform time base does not know of
    params += ["-p", f"qos_overrides.{ns}/joint_states.subscription.reliability:=reliable"]
    if delay is not None:
        params += ["-p", f"estimator.delay:={delay}"]
    log = open(Path(tmp) / f"{tag}.log", "w")
    node = subprocess.Popen(
        node_command() + ["--ros-args", "-r", f"__ns:={ns}"] + params,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    node_ros = rclpy.create_node(f"bench_est_sub_{tag}")
    raws = []
    sub = node_ros.create_subscription(
        JerkBoundArray,
        f"{ns}/hyperkin/jerk_bounds",
        raws.append,
        QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE),
        raw=True,
    )
    ex = make_executor("events")
    ex.add_node(node_ros)
    try:
        end = time.monotonic() + 120
        while sub.get_publisher_count() < 1 and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        pub = subprocess.Popen(
            [
                sys.executable,
                "-c",
                PUBLISHER,
                str(data),
                ns,
                ",".join(model.joint_names),
                str(pace),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        n = len(s["stamps"])
        while pub.poll() is None:
            ex.spin_once(timeout_sec=0.01)
        end = time.monotonic() + 10
        while len(raws) < n and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.01)
        if pub.returncode:
            raise SystemExit(f"publisher failed: {pub.stdout.read()}")
    finally:
        ex.remove_node(node_ros)
        node_ros.destroy_node()
        node.send_signal(2)
        try:
            node.wait(timeout=30)
        except subprocess.TimeoutExpired:
            node.kill()
            node.wait()
            tail = (Path(tmp) / f"{tag}.log").read_text().splitlines()[-5:]
            print(f"  (node {tag} did not stop within 30 s of SIGINT: killed; log: {tail})")
        log.close()
    msgs = [deserialize_message(r, JerkBoundArray) for r in raws]
    st = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in msgs], np.int64)
    idx = np.searchsorted(s["stamps"], st)
    ok = (idx < n) & (s["stamps"][np.minimum(idx, n - 1)] == st)
    mj = np.array([[jb.max_jerk for jb in m.links] for m in msgs])
    sg = np.array([[jb.max_jerk_sigma for jb in m.links] for m in msgs])
    return idx[ok], mj[ok], sg[ok], int((~ok).sum())


def node_table(model, sc, args):
    """--node: the default node (and delay 0) over DDS on the 1 kHz issue streams."""
    import tempfile

    import rclpy

    rclpy.init()
    sec = args.seconds if args.seconds != 20.0 else 10.0
    base = dict(rate=1000.0, seconds=sec, band=(0.1, 2.0))
    cases = [
        ("1 kHz noisy (issue)", base),
        ("1 kHz noisy, no velocity", dict(base, velocity=False)),
    ]
    cases = [c for c in cases if args.only in c[0]]  # (--only: streams whose name has it)
    print(
        f"{'stream':28s} {'node':26s} {'err %':>7s} {'w/o 1st s':>9s} {'2σ cov':>7s} "
        f"{'σ/|e|':>6s} {'outputs':>13s}  (published at {args.pace:g} x real time; "
        f"load {os.getloadavg()[0]:.2f})"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for cname, kw in cases:
            for label, delay in (("defaults (delay 0.05 s)", None), ("estimator.delay:=0", 0.0)):
                errs, errs1, covs, ratios, got, sent, bad = [], [], [], [], 0, 0, 0
                for seed in range(args.seeds):
                    s = stream(model, seed, **kw)
                    ex = sc.exact(s)
                    tag = f"{len(errs)}_{seed}_{int(delay is None)}_{int(s['dq'] is None)}"
                    idx, mj, sg, unmatched = node_run(model, s, delay, tmp, tag, args.pace)
                    got, sent, bad = got + len(idx), sent + len(s["stamps"]), bad + unmatched
                    err = mj - ex[idx]
                    e = ex[idx]
                    errs.append(np.max(np.sqrt(np.mean(err**2, 0) / np.mean(e**2, 0))))
                    late = (s["stamps"][idx] - s["stamps"][0]) >= 10**9
                    errs1.append(
                        np.max(np.sqrt(np.mean(err[late] ** 2, 0) / np.mean(e[late] ** 2, 0)))
                    )
                    covs.append(np.min(np.mean(np.abs(err) <= 2 * sg, 0)))
                    ratios.append(
                        np.max(np.median(sg, 0) / np.maximum(np.median(np.abs(err), 0), 1e-300))
                    )
                print(
                    f"{cname:28s} {label:26s} {100 * np.mean(errs):7.2f} "
                    f"{100 * np.mean(errs1):9.2f} {min(covs):7.3f} {max(ratios):6.2f} "
                    f"{got:6d}/{sent:<6d}"
                    + (f" ({bad} unmatched stamps)" if bad else "")
                    + f"  worst seed {100 * max(errs):.2f} %; load {os.getloadavg()[0]:.2f}",
                    flush=True,
                )
    rclpy.shutdown()


if __name__ == "__main__":
    main()
