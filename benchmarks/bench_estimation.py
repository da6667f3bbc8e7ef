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
"""

from __future__ import annotations

import argparse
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
    ap.add_argument("--only", default="", help="methods whose name contains this text")
    ap.add_argument("--speed", type=float, default=0, help="time the fit on a stream of S s")
    args = ap.parse_args()
    model = KinematicModel.from_urdf(bundled_urdf())
    sc = Scorer(model)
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


if __name__ == "__main__":
    main()
