"""Benchmark: ``hyperkin fleet`` scaling -- one fleet of JointJet bags on 1 and on N workers.

Target (issue #16): 8 bags of the 600 000-sample JointJet benchmark on ``--workers 2`` of a
2-core machine >= 1.6x one worker's throughput; peak RSS per worker < 1 GiB.  Each run starts a
LocalCluster (processes, one thread each), warms every worker up on a small bag (imports, the
compiled kernels' cache) and then times :func:`hyperkin_ros.bag.fleet.run_fleet` through the
cluster's scheduler address, so the numbers are steady-state analysis, not process start-up.
Worker counts alternate within each round (the machine is shared: the load is printed).

    python benchmarks/bench_fleet.py [--seconds 600] [--bags 8] [--workers 1,2] [--rounds 1]
                                     [--outputs none|bag] [--keep DIR]
"""

import argparse
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path

from bench_bag import generate

from hyperkin_ros import bag as B
from hyperkin_ros.bag.fleet import run_fleet


def warm_up(small_bag: str) -> int:
    """Run on every worker before timing: one small analysis (imports, compiled kernels)."""
    B.analyze_bag(small_bag, jerk_limit=5.0, progress=False)
    return os.getpid()


def one_run(bags: Path, out: Path, workers: int, files, small: Path) -> dict:
    from distributed import Client, LocalCluster

    with (
        LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",
            silence_logs=logging.ERROR,
        ) as cluster,
        Client(cluster) as client,
    ):
        client.run(warm_up, str(small))
        load0 = os.getloadavg()[0]
        t = time.perf_counter()
        res = run_fleet(
            [bags],
            out,
            B.AnalyzeOptions(jerk_limit=5.0),
            scheduler=cluster.scheduler_address,
            files=files,
            overwrite=True,
            progress=False,
        )
        wall = time.perf_counter() - t
        load1 = os.getloadavg()[0]
    assert not res.failed, res.failed
    rss = {}
    for b in res.bags:
        rss[b["pid"]] = max(rss.get(b["pid"], 0), b["peak_rss"])
    return dict(
        workers=res.workers,
        wall=wall,
        samples=res.samples,
        cpu=sum(b["cpu_seconds"] for b in res.bags),
        rss=max(rss.values()) / 2**20,
        load=(load0, load1),
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=600.0, help="length of each bag at 1 kHz")
    ap.add_argument("--bags", type=int, default=8)
    ap.add_argument("--workers", default="1,2", help="worker counts to compare, e.g. 1,2")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--outputs", choices=["none", "bag"], default="none")
    ap.add_argument("--keep", help="keep the bags in this directory")
    args = ap.parse_args()
    counts = [int(x) for x in args.workers.split(",")]
    files = ("bag",) if args.outputs == "bag" else ()
    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="hyperkin_fleet_"))
    bags = tmp / "bags"
    try:
        if not bags.is_dir():
            t = time.perf_counter()
            n = generate(tmp / "first", args.seconds, kind="jet")
            bags.mkdir(parents=True)
            for i in range(args.bags):  # the same recording under n names: equal work per task
                shutil.copytree(tmp / "first", bags / f"jet{i}")
            generate(tmp / "small", 2.0, kind="jet")
            print(f"generated {args.bags} bags of {n} JointJet samples in "
                  f"{time.perf_counter() - t:.1f} s")  # fmt: skip
        runs = []
        for r in range(args.rounds):
            for w in counts:
                runs.append(one_run(bags, tmp / f"out{w}", w, files, tmp / "small"))
                x = runs[-1]
                print(
                    f"round {r + 1}: {x['workers']} workers: {x['samples']} samples in "
                    f"{x['wall']:.1f} s = {x['samples'] / x['wall']:,.0f} samples/s; "
                    f"{x['samples'] / x['cpu']:,.0f} samples per worker CPU-second; peak RSS per "
                    f"worker {x['rss']:.0f} MiB; load {x['load'][0]:.1f} -> {x['load'][1]:.1f}",
                    flush=True,
                )
        print(f"\nside by side (outputs: {args.outputs}; {os.cpu_count()} CPUs):")
        print(f"{'workers':>8}{'samples/s':>12}{'x 1 worker':>12}{'peak RSS MiB':>14}{'load':>12}")
        for w in counts:
            mine = [x for x in runs if x["workers"] == w]
            rate = sum(x["samples"] for x in mine) / sum(x["wall"] for x in mine)
            base = [x for x in runs if x["workers"] == counts[0]]
            rate0 = sum(x["samples"] for x in base) / sum(x["wall"] for x in base)
            loads = ", ".join(f"{x['load'][0]:.1f}-{x['load'][1]:.1f}" for x in mine)
            print(
                f"{w:>8}{rate:>12,.0f}{rate / rate0:>12.2f}"
                f"{max(x['rss'] for x in mine):>14.0f}{loads:>12}"
            )
        print("targets: 2 workers >= 1.60 x 1 worker on 2 cores; peak RSS per worker < 1024 MiB")
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
