"""A/B benchmark of ``analyze_bag``: two checkouts of hyperkin_ros side by side in one run, rounds
alternating.

    python benchmarks/bench_bag_ab.py OLD_ROOT [NEW_ROOT] [--seconds 600] [--rounds 2]
        [--kind jet|state|both] [--bags DIR]

OLD_ROOT / NEW_ROOT: directories holding a ``hyperkin_ros`` package (e.g. an export of an
older commit: ``git archive COMMIT hyperkin_ros hyperkin_msgs | tar -x -C /tmp/old``;
NEW_ROOT defaults to this checkout).  Generates a JointState and a JointJet bag once
(600 000 samples each at the default), then analyses each with and without ``--out``
(MCAP) in a fresh process per run (after a 3 s bag of the same kind, which compiles the kernels), A
and B alternating, and prints samples/s per run and the median per configuration, per wall
second and per CPU second (all threads), CPU µs per sample and peak RSS.  JointState bags: the
centred fit with window 15 in both (the estimator is not what is compared), or with
``--default-estimator`` each checkout's default (the self-tuned fit since 014c15b).
"""

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
RUN = """
import json, resource, sys, time
from hyperkin_ros import bag as B
bag, warm, out = sys.argv[1], sys.argv[2], sys.argv[3] or None
# window=15: the same centred fit in both checkouts (newer ones default to a self-tuning fit)
kw = {"window": int(sys.argv[4])} if sys.argv[4] else {}
# compiles the kernels
B.analyze_bag(warm, out=out and out + "_warm", jerk_limit=5.0, progress=False, **kw)
r0 = resource.getrusage(resource.RUSAGE_SELF)
t = time.perf_counter()
s = B.analyze_bag(bag, out=out, jerk_limit=5.0, progress=False, **kw)
wall = time.perf_counter() - t
r1 = resource.getrusage(resource.RUSAGE_SELF)
cpu = r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime
print(json.dumps({"file": B.__file__, "analysed": s.analysed, "wall": wall, "cpu": cpu,
                  "timings": s.timings, "rss_mib": r1.ru_maxrss / 1024}))
"""


def run(root: Path, bag: Path, warm: Path, out: Path | None, window: str = "15") -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = f"{root}{os.pathsep}{env.get('PYTHONPATH', '')}"
    if out is not None:
        shutil.rmtree(out, ignore_errors=True)
        shutil.rmtree(f"{out}_warm", ignore_errors=True)
    p = subprocess.run(
        [sys.executable, "-c", RUN, str(bag), str(warm), str(out or ""), window],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        cwd=tempfile.gettempdir(),
    )
    res = json.loads(p.stdout.strip().splitlines()[-1])
    if not res["file"].startswith(str(root)):
        raise RuntimeError(f"{root}: imported {res['file']}")
    if out is not None:
        shutil.rmtree(out, ignore_errors=True)
        shutil.rmtree(f"{out}_warm", ignore_errors=True)
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("old", type=Path)
    ap.add_argument("new", type=Path, nargs="?", default=HERE.parent)
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument(
        "--kind",
        choices=["jet", "state", "both"],
        default="both",
        help="which bags (default both)",
    )
    ap.add_argument("--bags", type=Path, help="keep (and reuse) the generated bags here")
    ap.add_argument(
        "--default-estimator",
        action="store_true",
        help="JointState: each checkout's default estimator (not window 15)",
    )
    args = ap.parse_args()
    window = "" if args.default_estimator else "15"
    sys.path.insert(0, str(HERE))
    from bench_bag import bag_pair

    tmp = Path(tempfile.mkdtemp(prefix="hyperkin_ab_"))
    try:
        kinds = ("jet", "state") if args.kind == "both" else (args.kind,)
        bags, warm = {}, {}
        for kind in kinds:
            bags[kind], warm[kind] = bag_pair(args.bags or tmp, kind, args.seconds)
        n = int(args.seconds * 1000)
        print(
            f"{n} samples per bag; old = {args.old}, new = {args.new}; "
            f"load average {os.getloadavg()[0]:.2f}"
        )
        results = {}
        for rnd in range(args.rounds):
            for kind, bag in bags.items():
                for with_out in (False, True):
                    order = (
                        (("old", args.old), ("new", args.new))
                        if rnd % 2 == 0
                        else (("new", args.new), ("old", args.old))
                    )
                    for name, root in order:
                        r = run(root, bag, warm[kind], tmp / "out" if with_out else None, window)
                        rate = r["analysed"] / r["wall"]
                        results.setdefault((kind, with_out, name), []).append(rate)
                        results.setdefault((kind, with_out, name, "cpu"), []).append(
                            r["analysed"] / r["cpu"]
                        )
                        stages = ", ".join(f"{k} {v:.2f}" for k, v in r["timings"].items())
                        print(
                            f"round {rnd} {kind:<5} {'--out' if with_out else 'no out':<6} "
                            f"{name}: {rate:>9,.0f} samples/s "
                            f"({r['wall']:.2f} s wall, {r['cpu']:.2f} s CPU = "
                            f"{r['cpu'] / r['analysed'] * 1e6:.2f} us/sample, "
                            f"RSS {r['rss_mib']:.0f} MiB, load {os.getloadavg()[0]:.2f}; "
                            f"{stages})",
                            flush=True,
                        )
        print(
            "\nmedian samples/s (wall)   old        new  new/old |"
            " samples per CPU-second   old        new  new/old"
        )
        for kind in bags:
            for with_out in (False, True):
                o, nw = (statistics.median(results[(kind, with_out, x)]) for x in ("old", "new"))
                oc, nc = (
                    statistics.median(results[(kind, with_out, x, "cpu")]) for x in ("old", "new")
                )
                print(
                    f"{kind:<5} {'--out' if with_out else 'no out':<8} "
                    f"{o:>14,.0f} {nw:>10,.0f} {nw / o:8.2f} |"
                    f" {oc:>32,.0f} {nc:>10,.0f} {nc / oc:8.2f}"
                )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
