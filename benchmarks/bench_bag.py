"""Benchmark: analyze generated 10-minute 1 kHz bags (600 000 samples) of the iiwa end to end.

Targets (issues 15 and 16, samples/s of wall-clock time on this machine, bundled iiwa, order 3,
default options): JointJet >= 300 000 without --out and >= 150 000 with --out (MCAP);
JointState >= 200 000 without and >= 100 000 with; peak RSS < 1 GiB.  Each configuration runs
in a fresh process (after a 3 s bag of the same kind, which loads the compiled kernels), so its
peak RSS is its own; prints one row per configuration, JointJet and JointState side by side,
and the per-stage wall times.

    python benchmarks/bench_bag.py [SECONDS] [--kind state|jet|both] [--no-out | --out-only]
        [--bags DIR]

``--bags DIR``: keep the generated bags there and reuse them on the next run.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from hyperkin_ros import bag as B
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf

TARGETS = {("jet", False): 300_000, ("jet", True): 150_000}
TARGETS.update({("state", False): 200_000, ("state", True): 100_000})
RSS_TARGET_MIB = 1024
_KIND = {"jet": "JointJet", "state": "JointState"}

RUN = """
import json, os, resource, sys, time
from hyperkin_ros import bag as B
bag, warm, out = sys.argv[1], sys.argv[2], sys.argv[3] or None
B.analyze_bag(warm, out=out and out + "_warm", jerk_limit=5.0, progress=False)
load = os.getloadavg()[0]
r0 = resource.getrusage(resource.RUSAGE_SELF)
t = time.perf_counter()
s = B.analyze_bag(bag, out=out, jerk_limit=5.0, progress=False)
wall = time.perf_counter() - t
r1 = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"analysed": s.analysed, "wall": wall, "user": r1.ru_utime - r0.ru_utime,
                  "system": r1.ru_stime - r0.ru_stime, "rss_mib": r1.ru_maxrss / 1024,
                  "load": load, "timings": s.timings}))
"""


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


def bag_pair(d: Path, kind: str, seconds: float) -> tuple[Path, Path]:
    """(benchmark bag, 3 s warm-up bag) of ``kind`` in ``d``, generated when missing."""
    bag, warm = d / f"{kind}_{seconds:g}s", d / f"{kind}_warm"
    for p, s in ((bag, seconds), (warm, 3.0)):
        if not (p / "metadata.yaml").is_file():
            shutil.rmtree(p, ignore_errors=True)
            generate(p, s, kind=kind)
    return bag, warm


def run(bag: Path, warm: Path, out: Path | None, root: Path | None = None) -> dict:
    """One analysis in a fresh process (``root``: the checkout to import, default this one)."""
    env = dict(os.environ)
    if root is not None:
        env["PYTHONPATH"] = f"{root}{os.pathsep}{env.get('PYTHONPATH', '')}"
    for p in (out, out and Path(f"{out}_warm")):
        if p is not None:
            shutil.rmtree(p, ignore_errors=True)
    try:
        p = subprocess.run(
            [sys.executable, "-c", RUN, str(bag), str(warm), str(out or "")],
            env=env,
            capture_output=True,
            text=True,
            check=True,
            cwd=tempfile.gettempdir(),
        )
    finally:
        for q in (out, out and Path(f"{out}_warm")):
            if q is not None:
                shutil.rmtree(q, ignore_errors=True)
    return json.loads(p.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("seconds", nargs="?", type=float, default=600.0)
    ap.add_argument("--kind", choices=["state", "jet", "both"], default="both")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--no-out", action="store_true", help="only without an output bag")
    g.add_argument("--out-only", action="store_true", help="only with an output bag")
    ap.add_argument("--bags", type=Path, help="keep (and reuse) the generated bags here")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="hyperkin_bench_"))
    bags = args.bags or tmp
    bags.mkdir(parents=True, exist_ok=True)
    kinds = ("jet", "state") if args.kind == "both" else (args.kind,)
    outs = (False,) if args.no_out else (True,) if args.out_only else (False, True)
    rows = []
    try:
        for kind in kinds:
            bag, warm = bag_pair(bags, kind, args.seconds)
            for with_out in outs:
                r = run(bag, warm, tmp / "out" if with_out else None)
                r["kind"], r["out"] = kind, with_out
                rows.append(r)
                stages = ", ".join(f"{k} {v:.2f}" for k, v in r["timings"].items())
                print(
                    f"{_KIND[kind]:<10} {'--out' if with_out else 'no out':<6} "
                    f"{r['analysed'] / r['wall']:>9,.0f} samples/s; stage wall s: {stages}",
                    flush=True,
                )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(
        f"\n{'bag':<10} {'output':<7} {'samples':>8} {'wall s':>7} {'samples/s':>10} "
        f"{'target':>8} {'met':>4} {'CPU s':>6} {'/CPU-s':>8} {'RSS MiB':>8} {'load':>5}"
    )
    for r in rows:
        rate = r["analysed"] / r["wall"]
        cpu = r["user"] + r["system"]
        target = TARGETS[(r["kind"], r["out"])]
        met = "yes" if rate >= target and r["rss_mib"] < RSS_TARGET_MIB else "NO"
        print(
            f"{_KIND[r['kind']]:<10} {'--out' if r['out'] else 'none':<7} {r['analysed']:>8} "
            f"{r['wall']:>7.2f} {rate:>10,.0f} {target:>8,} {met:>4} {cpu:>6.2f} "
            f"{r['analysed'] / cpu:>8,.0f} {r['rss_mib']:>8.0f} {r['load']:>5.2f}"
        )
    print(
        f"({os.cpu_count()} cores; 'load': the 1-minute load average when the run started — "
        "other processes share the machine; CPU s: all threads of the process)"
    )


if __name__ == "__main__":
    main()
