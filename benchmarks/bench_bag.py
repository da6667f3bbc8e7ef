"""Benchmark: analyze a generated 10-minute 1 kHz bag (600 000 samples) of the iiwa end to end.

Targets: >= 100 000 samples/s for JointState with --out (read, estimate, fields, bounds,
write) and peak RSS < 1 GiB.  Prints the per-stage breakdown.

    python benchmarks/bench_bag.py [SECONDS] [--kind state|jet] [--no-out] [--keep DIR]
"""

import argparse
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from hyperkin_ros import bag as B
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf


def generate(path, seconds, rate=1000, kind="state"):
    """A multi-sine JointState (q, dq) or JointJet (q, dq, ddq, dddq) MCAP bag; returns the sample
    count."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    model = KinematicModel.from_urdf(bundled_urdf())
    names = list(model.joint_names)
    n = int(seconds * rate)
    t0 = 1_700_000_000_000_000_000
    jet = kind == "jet"
    if jet:
        template = B.encode_joint_jet(t0, names, np.zeros(7), np.zeros((3, 7)))
    else:
        template = B.encode_joint_state(t0, names, np.zeros(7), np.zeros(7))
    # fast generation: patch stamps and values into the serialised template
    lay = B.make_layout(template, B.JOINT_JET if jet else B.JOINT_STATE)
    offsets = [off for off, cnt in lay.arrays if cnt]
    A, w, ph = np.linspace(0.3, 0.6, 7), np.linspace(1.0, 2.2, 7), np.arange(7) * 0.3
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as wr:
        c = wr.add_connection(
            "/joint_jet" if jet else "/joint_states",
            B.JOINT_JET if jet else B.JOINT_STATE,
            typestore=B.typestore(),
        )
        for s0 in range(0, n, 50000):
            k = np.arange(s0, min(n, s0 + 50000))
            t = t0 + k * (10**9 // rate)
            s = (k / rate)[:, None]
            buf = np.tile(np.frombuffer(template, np.uint8), (len(k), 1))
            buf[:, 4:8] = (t // 10**9).astype("<i4").view(np.uint8).reshape(-1, 4)
            buf[:, 8:12] = (t % 10**9).astype("<u4").view(np.uint8).reshape(-1, 4)
            for j, off in enumerate(
                offsets
            ):  # q, dq (, ddq, dddq): the j-th derivative of the multisine
                v = A * w**j * np.sin(w * s + ph + j * np.pi / 2)
                buf[:, off : off + 56] = v.view(np.uint8).reshape(-1, 56)
            for ti, row in zip(t.tolist(), buf):
                wr.write(c, ti, row.tobytes())
    return n


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("seconds", nargs="?", type=float, default=600.0)
    ap.add_argument("--kind", choices=["state", "jet"], default="state")
    ap.add_argument("--no-out", action="store_true", help="no output bag (summary only)")
    ap.add_argument("--keep", help="keep the bags in this directory")
    args = ap.parse_args()
    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="hyperkin_bench_"))
    tmp.mkdir(parents=True, exist_ok=True)
    try:
        t = time.perf_counter()
        n = generate(tmp / "in", args.seconds, kind=args.kind)
        print(
            f"generated {n} {'JointJet' if args.kind == 'jet' else 'JointState'} samples "
            f"in {time.perf_counter() - t:.1f} s"
        )
        load = os.getloadavg()[0]
        r0 = resource.getrusage(resource.RUSAGE_SELF)
        t = time.perf_counter()
        out = None if args.no_out else str(tmp / "out")
        s = B.analyze_bag(tmp / "in", out=out, jerk_limit=5.0, progress=False)
        wall = time.perf_counter() - t
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        cpu_u, cpu_s = r1.ru_utime - r0.ru_utime, r1.ru_stime - r0.ru_stime
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB -> MiB
        print(s.table().splitlines()[-1])
        print(
            f"analyze end to end: {s.analysed} samples in {wall:.2f} s = "
            f"{s.analysed / wall:,.0f} samples/s "
            f"(target >= 100,000)"
        )
        print(f"peak RSS {rss:.0f} MiB (target < 1024)")
        print(
            f"CPU {cpu_u:.2f} s user + {cpu_s:.2f} s system over {wall:.2f} s wall "
            f"on {os.cpu_count()} cores "
            f"(load average before the run {load:.2f}: other processes share the machine)"
        )
        print(
            "  stage wall times (read/estimate on the main thread overlap links/write of the "
            "previous batch on the stage thread, so they add up to more than the wall time):"
        )
        for k, v in s.timings.items():
            print(
                f"  {k:<9}{v:8.2f} s  {100 * v / wall:5.1f} %  "
                f"{s.analysed / max(v, 1e-9):>12,.0f} samples/s"
            )
        if out:
            size = sum(f.stat().st_size for f in (tmp / "out").iterdir()) / 2**20
            print(f"output bag {size:.0f} MiB")
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
