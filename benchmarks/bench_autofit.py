"""Benchmark (not a test): CPU time of the self-tuned centred fit (``autofit.auto_derivatives``)
per sample, this tree against an old one side by side in one process, alternating.

Streams of ``bench_estimation.stream`` (issue #15: bundled iiwa, 7 joints, order 3, 1 kHz,
noise, jitter, late stamps), with and without velocities, one segment each.  The old code is
``hyperkin_ros/autofit.py`` of ``--old`` (e.g. a ``git worktree add /tmp/x <commit>``) loaded
as a separate module beside this tree's package; each round runs old then new (then the
numpy path of the new one with ``--numpy``) on the same arrays, process CPU time
(``time.process_time``).  Prints the median and best µs per sample and the old/new ratio of
the medians; ``--stages``: the new code's time base / tuning / FIR / edge split.

    scripts/env.sh python benchmarks/bench_autofit.py --old /tmp/old --seconds 600,20

``--bag BAG``: instead, the estimate stage of ``hyperkin analyze`` (default options: the
self-tuned fit) on a JointState bag, e.g. one kept by ``bench_bag.py --bags DIR``: each round
runs a fresh process per tree (old, then this one), which decodes the bag's chunks first and
then times the screen and derivative step over them (process CPU; peak RSS of the process).

    scripts/env.sh python benchmarks/bench_autofit.py --old /tmp/old --bag DIR/state_600/in
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if "--child" not in sys.argv:  # (a child imports the tree it measures)
    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(ROOT / "benchmarks"))

    import bench_estimation as BE

    from hyperkin_ros import _autofit_kernel as K
    from hyperkin_ros import autofit as A
    from hyperkin_ros.kinematics import KinematicModel
    from hyperkin_ros.resources import bundled_urdf


def load_old(tree: str):
    """The autofit module of another tree, importing the rest from this package."""
    spec = importlib.util.spec_from_file_location(
        "hyperkin_ros._old_autofit", Path(tree) / "hyperkin_ros" / "autofit.py"
    )
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def cpu(f):
    t = time.process_time()
    f()
    return time.process_time() - t


def stages(s):
    """The new code's CPU split of one call (µs per sample)."""
    names = ("time_base", "tune", "_centred_taps", "_fir", "_edges")
    acc = dict.fromkeys(names, 0.0)
    saved = {k: getattr(A, k) for k in names}

    def timed(k, f):
        @functools.wraps(f)
        def g(*a, **kw):
            t = time.process_time()
            r = f(*a, **kw)
            acc[k] += time.process_time() - t
            return r

        return g

    for k in names:
        setattr(A, k, timed(k, saved[k]))
    try:
        total = cpu(lambda: A.auto_derivatives(s["stamps"], s["q"], 3, dq=s["dq"]))
    finally:
        for k, f in saved.items():
            setattr(A, k, f)
    n = len(s["q"])
    parts = ", ".join(f"{k.strip('_')} {1e6 * v / n:.2f}" for k, v in acc.items())
    return f"total {1e6 * total / n:.2f}: {parts}"


def stage_child(tree, bag):
    """In a fresh process with ``tree`` first on the path: decode the bag's chunks, then time
    the screen and derivative step over them; prints a JSON line."""
    sys.path.insert(0, tree)
    from hyperkin_ros.bag.options import AnalyzeOptions
    from hyperkin_ros.bag.steps import Analysis

    an = Analysis(bag, AnalyzeOptions())
    try:
        chunks = list(an.chunks())
        n = sum(len(c.stamps) for c in chunks)
        skip = an.summary.skip
        t = time.process_time()
        rows = 0
        for ch in chunks:
            for b in an.derivatives.feed(an.screen(ch, skip), skip):
                rows += len(b.t)
        for b in an.derivatives.finish(skip):
            rows += len(b.t)
        cpu = time.process_time() - t
    finally:
        an.close(ok=True)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(dict(n=n, rows=rows, cpu=cpu, rss=rss, estimator=an.summary.estimator)))


def bag_stage(args):
    trees = ([("old", args.old)] if args.old else []) + [("new", str(ROOT))]
    res = {k: [] for k, _ in trees}
    print(f"load average {os.getloadavg()[0]:.2f} (2 cores shared)")
    for r in range(args.rounds):
        for name, tree in trees:
            out = (
                subprocess.run(
                    [sys.executable, __file__, "--child", tree, "--bag", args.bag],
                    capture_output=True,
                    text=True,
                    check=True,
                )
                .stdout.strip()
                .splitlines()[-1]
            )
            d = json.loads(out)
            res[name].append(d)
            print(
                f"round {r + 1} {name}: {d['n']} samples, {d['rows']} out, estimate stage "
                f"{1e6 * d['cpu'] / d['n']:.2f} µs/sample CPU, peak RSS {d['rss']:.0f} MiB "
                f"({d['estimator']}); load {os.getloadavg()[0]:.2f}",
                flush=True,
            )
    med = {k: float(np.median([1e6 * d["cpu"] / d["n"] for d in v])) for k, v in res.items()}
    line = ", ".join(f"{k} {v:.2f}" for k, v in med.items())
    ratio = f"; old/new {med['old'] / med['new']:.2f}x" if "old" in med else ""
    print(f"median µs/sample CPU: {line}{ratio}")


def main():
    if "--child" in sys.argv:
        ap = argparse.ArgumentParser()
        ap.add_argument("--child")
        ap.add_argument("--bag")
        a = ap.parse_args()
        stage_child(a.child, a.bag)
        return
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", help="a tree with the old hyperkin_ros/autofit.py")
    ap.add_argument("--seconds", default="600,20", help="stream lengths, s (comma separated)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--numpy", action="store_true", help="also the new numpy path")
    ap.add_argument("--stages", action="store_true", help="the new code's split")
    ap.add_argument("--bag", help="time the estimate stage of analyze on this JointState bag")
    args = ap.parse_args()
    if args.bag:
        bag_stage(args)
        return
    old = load_old(args.old) if args.old else None
    model = KinematicModel.from_urdf(bundled_urdf())
    print(
        f"load average {os.getloadavg()[0]:.2f} (2 cores shared); compiled kernels {K.AVAILABLE}"
    )
    for sec in (float(x) for x in args.seconds.split(",")):
        for vel in (True, False):
            s = BE.stream(model, 0, seconds=sec, velocity=vel)
            n = len(s["q"])
            runs = {"new": lambda: A.auto_derivatives(s["stamps"], s["q"], 3, dq=s["dq"])}
            if old is not None:
                runs["old"] = lambda: old.auto_derivatives(s["stamps"], s["q"], 3, dq=s["dq"])
            if args.numpy and K.AVAILABLE:

                def numpy_path():
                    K.AVAILABLE = False
                    try:
                        A.auto_derivatives(s["stamps"], s["q"], 3, dq=s["dq"])
                    finally:
                        K.AVAILABLE = True

                runs["new numpy"] = numpy_path
            for f in runs.values():  # warm-up (compilation, FFT plans)
                f()
            times = {k: [] for k in runs}
            for _ in range(args.rounds):
                for k in sorted(runs, key=lambda x: x != "old"):
                    times[k].append(cpu(runs[k]) / n * 1e6)
            med = {k: float(np.median(v)) for k, v in times.items()}
            line = ", ".join(f"{k} {med[k]:.2f} (best {min(times[k]):.2f})" for k in times)
            if old is not None:
                line += f"; old/new {med['old'] / med['new']:.2f}x"
            print(
                f"{sec:5.0f} s, {n:7d} samples, {'with' if vel else 'without'} velocities: "
                f"µs/sample CPU median of {args.rounds}: {line}; load {os.getloadavg()[0]:.2f}",
                flush=True,
            )
            if args.stages:
                print("   new split (µs/sample):", stages(s))


if __name__ == "__main__":
    main()
