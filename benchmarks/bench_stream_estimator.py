"""Benchmark (not a test): the node's streaming estimator, StreamEstimator, against the
CausalPolyEstimator it replaces — speed per push side by side in one process, and accuracy
and σ calibration on the issue-15 streams (benchmarks/bench_estimation.py's generator).

Speed (``--speed``): one issue stream (1 kHz, 7 joints, order 3, velocities); the estimators
take the same samples in alternating blocks of ``--block`` pushes, each block timed by the
thread's CPU clock (so other processes' load counts little) and every push by the wall clock
(worst single push, p99).  Retunes included (amortised): the stream is long enough for several.

Accuracy (``--accuracy``): per seed, the worst link's RMS ``max_jerk`` error over its RMS exact
value (%), scored on the samples after the first 1100 (past the 1024-sample tuning, as the
earlier table scored only tuned estimates), mean over seeds; per derivative and joint the
fraction with |error| ≤ 2σ (worst pair) and the median σ over the median |error| (largest
pair, and smallest).  With ``--jerk-sigma`` also max_jerk's σ (autofit.max_jerk_sigma of the
derivative σ, every 10th sample; slow).

    scripts/env.sh python benchmarks/bench_stream_estimator.py [--speed] [--accuracy]
        [--seconds S] [--seeds K] [--block B] [--cases TEXT] [--no-old] [--jerk-sigma]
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
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_estimation as BE  # noqa: E402

from hyperkin_ros import autofit as A  # noqa: E402
from hyperkin_ros.estimator import CausalPolyEstimator, StreamEstimator  # noqa: E402
from hyperkin_ros.kinematics import KinematicModel  # noqa: E402
from hyperkin_ros.pipeline import Workspace, link_outputs  # noqa: E402
from hyperkin_ros.resources import bundled_urdf  # noqa: E402

ORDER = 3
SKIP = 1100


def speed(model, args):
    s = BE.stream(model, 0, seconds=args.seconds)
    st, q, dq = s["stamps"], s["q"], s["dq"]
    n = len(st)
    makers = {
        "old CausalPolyEstimator window 15": lambda: CausalPolyEstimator(7, ORDER, window=15),
        "StreamEstimator window 15": lambda: StreamEstimator(7, ORDER, window=15),
        "StreamEstimator self-tuned, delay 0": lambda: StreamEstimator(7, ORDER),
        "StreamEstimator self-tuned, delay 50 ms": lambda: StreamEstimator(7, ORDER, delay=0.05),
    }
    ests = {k: f() for k, f in makers.items()}
    calls = {
        k: (e.update if isinstance(e, CausalPolyEstimator) else e.push) for k, e in ests.items()
    }
    cpu = {k: 0.0 for k in ests}
    late = {k: 0.0 for k in ests}  # CPU of the blocks past the first 5 000 pushes (4 tunings)
    walls = {k: np.zeros(n) for k in ests}
    for b0 in range(0, n, args.block):
        b1 = min(n, b0 + args.block)
        for k, call in calls.items():
            w = walls[k]
            c0 = time.thread_time()
            for i in range(b0, b1):
                t0 = time.perf_counter()
                call(int(st[i]), q[i], dq[i])
                w[i] = time.perf_counter() - t0
            cpu[k] += time.thread_time() - c0
            if b0 >= 5000:
                late[k] += time.thread_time() - c0
    ref = cpu["old CausalPolyEstimator window 15"]
    print(f"{n} pushes each, blocks of {args.block}, alternating; load {os.getloadavg()[0]:.1f}")
    print(
        f"{'estimator':46s} {'CPU µs/push':>11s} {'old/new':>8s} {'p50 wall':>9s} "
        f"{'':8s} {'':9s} {'':12s} {'CPU after 5000':>15s}"
    )
    print(
        f"{'':46s} {'':>11s} {'':>8s} {'µs':>9s} {'p99 µs':>8s} {'worst ms':>9s} "
        f"{'(first 10 %)':>12s}"
    )
    for k in ests:
        w = walls[k][n // 10 :]  # past the warm-up (the first tunings)
        print(
            f"{k:46s} {1e6 * cpu[k] / n:11.2f} {ref / cpu[k]:8.1f} {1e6 * np.median(w):9.2f} "
            f"{1e6 * np.percentile(w, 99):8.1f} {1e3 * w.max():9.2f} "
            f"{1e3 * walls[k][: n // 10].max():12.2f} {1e6 * late[k] / max(n - 5000, 1):15.2f}"
        )
    e = ests["StreamEstimator self-tuned, delay 0"]
    print(f"(self-tuned: compiled={e.compiled}, tuned window length {e.tuning.length} samples)")


def run_stream(s, est):
    """Push a stream; derivs, σ (N, n, dof) at each answered sample's index, answered mask."""
    n, dof = s["q"].shape
    out, sig, got = np.zeros((n, ORDER, dof)), np.zeros((n, ORDER, dof)), np.zeros(n, bool)
    stamps, dq = s["stamps"], s["dq"]
    for i in range(n):
        r = est.push(int(stamps[i]), s["q"][i], None if dq is None else dq[i])
        if len(r):
            k = np.searchsorted(stamps, r.stamps)
            assert not got[k].any() and np.array_equal(stamps[k], r.stamps)
            out[k], sig[k], got[k] = r.derivs, r.sigma, True
    r = est.flush()
    k = np.searchsorted(stamps, r.stamps)
    out[k], sig[k], got[k] = r.derivs, r.sigma, True
    return out, sig, got


def accuracy(model, args):
    ws = Workspace(model, ORDER)
    cases = [
        ("1 kHz noisy (issue)", dict(seconds=args.seconds)),
        ("1 kHz noisy, no velocity", dict(seconds=args.seconds, velocity=False)),
        ("1 kHz exact", dict(seconds=args.seconds, noise=False)),
        ("100 Hz noisy", dict(rate=100.0, seconds=max(args.seconds, 60.0))),
        ("500 Hz noisy", dict(rate=500.0, seconds=args.seconds)),
        ("1 kHz noisy, 0.5 Hz motion", dict(seconds=args.seconds, band=(0.4, 0.6))),
        ("1 kHz noisy, 5 Hz motion", dict(seconds=args.seconds, band=(4.0, 6.0))),
    ]
    if args.cases:
        cases = [c for c in cases if any(x in c[0] for x in args.cases.split(","))]
    print(
        f"{'stream':28s} {'estimator':30s} {'err %':>7s} {'worst':>7s} {'2σ cov':>7s} "
        f"{'σ/|e| max':>9s} {'min':>5s}" + ("  mj 2σ cov, σ/|e|" if args.jerk_sigma else "")
    )
    for cname, kw in cases:
        streams = [BE.stream(model, seed, **kw) for seed in range(args.seeds)]
        exact = [link_outputs(ws, s["q_exact"], s["d_exact"]).max_jerk for s in streams]
        for ename, make in (
            ("self-tuned, delay 0", lambda: StreamEstimator(7, ORDER)),
            ("self-tuned, delay 50 ms", lambda: StreamEstimator(7, ORDER, delay=0.05)),
            ("old causal self-tuned, delay 0", "old0"),
            ("old causal self-tuned, 50 ms", "old50"),
        ):
            if args.no_old and isinstance(make, str):
                continue
            errs, covs, rmax, rmin, mj = [], [], [], [], []
            for s, ex in zip(streams, exact):
                if isinstance(make, str):
                    out, got, sig = BE.causal_auto(s, 0.0 if make == "old0" else 0.05)
                else:
                    out, sig, got = run_stream(s, make())
                v = got.copy()
                skip = SKIP if s["rate"] >= 500 else SKIP // 10
                v[:skip] = False
                lo = link_outputs(ws, s["q"][v], out[v])
                err = lo.max_jerk - ex[v]
                errs.append(np.max(np.sqrt(np.mean(err**2, 0) / np.mean(ex[v] ** 2, 0))))
                de = out[v] - s["d_exact"][v]
                covs.append(np.mean(np.abs(de) <= 2 * sig[v], axis=0).min())
                ratio = np.median(sig[v], 0) / np.maximum(np.median(np.abs(de), 0), 1e-300)
                rmax.append(ratio.max())
                rmin.append(ratio.min())
                if args.jerk_sigma:
                    rows = np.flatnonzero(v)[::10]
                    lo2 = link_outputs(ws, s["q"][rows], out[rows])
                    ms = A.max_jerk_sigma(model, s["q"][rows], out[rows], sig[rows], lo2, ws.links)
                    e2 = lo2.max_jerk - ex[rows]
                    mj.append(
                        (
                            np.mean(np.abs(e2) <= 2 * ms, 0).min(),
                            (np.median(ms, 0) / np.median(np.abs(e2), 0)).max(),
                        )
                    )
            extra = ""
            if mj:
                extra = f"  {min(x[0] for x in mj):.3f}, {max(x[1] for x in mj):.2f}"
            print(
                f"{cname:28s} {ename:30s} {100 * np.mean(errs):7.2f} {100 * max(errs):7.2f} "
                f"{min(covs):7.3f} {max(rmax):9.2f} {min(rmin):5.2f}{extra}",
                flush=True,
            )


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speed", action="store_true")
    ap.add_argument("--accuracy", action="store_true")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--block", type=int, default=500)
    ap.add_argument("--cases", default="", help="comma-separated parts of case names")
    ap.add_argument("--no-old", action="store_true", help="accuracy: skip the old estimator")
    ap.add_argument("--jerk-sigma", action="store_true")
    args = ap.parse_args()
    model = KinematicModel.from_urdf(bundled_urdf())
    if args.speed or not args.accuracy:
        speed(model, args)
    if args.accuracy:
        accuracy(model, args)


if __name__ == "__main__":
    main()
