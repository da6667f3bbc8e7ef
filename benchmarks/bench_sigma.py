"""Benchmark (not a test): cost and calibration of the pipeline's ``max_jerk_sigma``.

Speed (bundled iiwa 7, order 3, random states, process CPU per sample, rounds alternating):
the compiled ``_sigma_kernel.sigma_pass`` alone, ``link_outputs`` with and without ``sigma``, and
the numpy reference ``jerk_sigma.max_jerk_sigma`` on a small batch.  ``--calib``: on
``bench_estimation``'s issue-15 streams (self-tuned fit), the 2σ coverage and median σ / median
|error| of the worst link with the kernel's σ on every sample and the reference's on every 5th,
and their largest relative difference.

    scripts/env.sh python benchmarks/bench_sigma.py [--batch B] [--rounds R]
    scripts/env.sh python benchmarks/bench_sigma.py --calib [--seconds S]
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

from hyperkin_ros import _sigma_kernel as K  # noqa: E402
from hyperkin_ros import jerk_sigma as JS  # noqa: E402
from hyperkin_ros import pipeline  # noqa: E402
from hyperkin_ros.kinematics import KinematicModel  # noqa: E402
from hyperkin_ros.resources import bundled_urdf  # noqa: E402


def speed(model, batch: int, rounds: int) -> None:
    ws = pipeline.Workspace(model, 3)
    rng = np.random.default_rng(0)
    q = rng.uniform(-1, 1, (batch, model.dof))
    d = rng.uniform(-3, 3, (batch, 3, model.dof))
    sg = rng.uniform(0, 0.5, d.shape)
    f = model.motion_fields(q, d)
    out = pipeline.link_outputs(ws, q, d)
    res = np.empty((batch, len(ws.links)))
    args = (f.phi, f.a, f.pose, d, sg, out.jerk_point, ws.links, *ws._sigma_model, res)
    runs = {
        "sigma_pass": lambda: K.sigma_pass(*args),
        "link_outputs, sigma": lambda: pipeline.link_outputs(ws, q, d, sigma=sg, reuse=True),
        "link_outputs, None": lambda: pipeline.link_outputs(ws, q, d, reuse=True),
    }
    for fn in runs.values():
        fn()
    ts = {k: [] for k in runs}
    for _ in range(rounds):
        for k, fn in runs.items():
            t = time.process_time()
            fn()
            ts[k].append(time.process_time() - t)
    small = slice(0, 200)
    o2 = pipeline.link_outputs(ws, q[small], d[small])
    t = time.process_time()
    ref = JS.max_jerk_sigma(model, q[small], d[small], sg[small], o2, ws.links)
    t_ref = time.process_time() - t
    print(
        f"load {os.getloadavg()[0]:.1f}; batch {batch}, {rounds} alternating rounds, "
        "CPU µs/sample:"
    )
    for k, v in ts.items():
        print(
            f"  {k:22s} median {np.median(v) / batch * 1e6:7.2f}  min {min(v) / batch * 1e6:7.2f}"
        )
    print(f"  {'reference (200)':22s} {t_ref / 200 * 1e6:7.1f}")
    rel = np.max(np.abs(res[small] - ref) / np.maximum(ref, 1e-300))
    print(f"  kernel vs reference: max relative difference {rel:.1e}")


def calib(model, seconds: float) -> None:
    import bench_estimation as BE

    from hyperkin_ros import autofit as A

    sc = BE.Scorer(model)
    cases = [
        ("noisy (issue)", {}),
        ("noisy, no velocity", dict(velocity=False)),
        ("100 Hz noisy", dict(rate=100.0, seconds=6 * seconds)),
        ("500 Hz noisy", dict(rate=500.0)),
        ("0.5 Hz motion", dict(band=(0.4, 0.6))),
        ("5 Hz motion", dict(band=(4.0, 6.0))),
    ]
    print(
        f"{'stream':22s} seed  error %  kernel: cover2σ σ/|e|  reference: cover2σ σ/|e|  max rel"
    )
    for name, kw in cases:
        for seed in (0, 1):
            s = BE.stream(model, seed, **{"seconds": seconds, **kw})
            exact = sc.exact(s)
            est = A.auto_derivatives(s["stamps"], s["q"], 3, dq=s["dq"])
            v = est.valid
            out = pipeline.link_outputs(sc.ws, s["q"][v], est.derivs[v], sigma=est.sigma[v])
            sig = np.zeros(exact.shape)
            sig[v] = out.max_jerk_sigma
            rel, cov, ratio = sc.error(s, exact, est.derivs, v, sig)
            rows = np.flatnonzero(v)[::5]
            o5 = pipeline.link_outputs(sc.ws, s["q"][rows], est.derivs[rows])
            ref = JS.max_jerk_sigma(
                model, s["q"][rows], est.derivs[rows], est.sigma[rows], o5, sc.ws.links
            )
            m5 = np.zeros(len(v), bool)
            m5[rows] = True
            sig5 = np.zeros(exact.shape)
            sig5[rows] = ref
            _, cov5, ratio5 = sc.error(s, exact, est.derivs, m5, sig5)
            diff = np.max(np.abs(sig[rows] - ref) / np.maximum(ref, 1e-300))
            print(
                f"{name:22s} {seed:4d} {rel * 100:8.3f}  {cov:14.3f} {ratio:5.2f}"
                f"  {cov5:17.3f} {ratio5:5.2f}  {diff:7.1e}",
                flush=True,
            )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=20000)
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--calib", action="store_true", help="σ calibration on the issue streams")
    p.add_argument("--seconds", type=float, default=10.0, help="--calib: stream length, s")
    args = p.parse_args()
    model = KinematicModel.from_urdf(bundled_urdf())
    if args.calib:
        calib(model, args.seconds)
    else:
        speed(model, args.batch, args.rounds)


if __name__ == "__main__":
    main()
