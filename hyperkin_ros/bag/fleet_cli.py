"""CLI verb ``hyperkin fleet``: argument parsing and printing; the work is in :mod:`.fleet`.

Exit status: 0 when every bag was analysed, 1 when some could not be (their rows carry the
error; the others are written), 2 for a usage mistake (one line on stderr, nothing run).
"""

from __future__ import annotations

import argparse
import math

from .cli import analysis_arguments, analysis_options

__all__ = ["register"]


def register(sub) -> None:
    p = sub.add_parser(
        "fleet", help="analyse every bag under some paths on Dask, one task per bag, one summary"
    )
    p.add_argument(
        "paths",
        nargs="+",
        metavar="PATH",
        help="rosbag2 directories, .mcap files, or directories searched for them",
    )
    p.add_argument("--out", required=True, help="output directory: DIR/<bag>/, DIR/summary.csv")
    p.add_argument("--scheduler", help="address of a running Dask scheduler, e.g. tcp://host:8786")
    p.add_argument(
        "--workers",
        type=int,
        help="worker processes of the local cluster (default: one per CPU; not with --scheduler)",
    )
    analysis_arguments(p, storage_help="storage of the output bags (default mcap)")
    p.add_argument("--no-bag", action="store_true", help="no output bag (DIR/<bag>/fields/)")
    p.add_argument("--csv", action="store_true", help="DIR/<bag>/bounds.csv per sample and link")
    p.add_argument("--plot", action="store_true", help="DIR/<bag>/jerk.png")
    p.add_argument(
        "--no-report", action="store_true", help="no HTML reports (DIR/report.html, DIR/<bag>/)"
    )
    p.add_argument("--overwrite", action="store_true", help="replace results of an earlier fleet")
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="bags done and samples/s on stderr (default on)",
    )
    p.set_defaults(run=_cmd_fleet)


def _cmd_fleet(args) -> int:
    from .fleet import run_fleet

    if args.scheduler and args.workers is not None:
        raise ValueError("--workers starts a local cluster; with --scheduler the cluster is yours")
    opts = analysis_options(args)
    wanted = (not args.no_bag, args.csv, args.plot, not args.no_report)
    files = [f for f, on in zip(("bag", "csv", "plot", "report"), wanted) if on]
    res = run_fleet(
        args.paths,
        args.out,
        opts,
        scheduler=args.scheduler,
        workers=args.workers,
        files=files,
        overwrite=args.overwrite,
        progress=args.progress,
    )
    print(table(res))
    for kind, path in res.outputs.items():
        print(f"wrote {kind}: {path}")
    return 1 if res.failed else 0


def table(res) -> str:
    """One line per bag: samples, duration, the link of the highest jerk bound, the longest time a
    link spent over its limit."""
    head = (
        f"{'bag':<24}{'samples':>10}{'duration':>10}  {'peak link':<16}{'max jerk':>10}"
        f"{'over [s]':>10}  status"
    )
    lines = [head, "-" * len(head)]
    for b in res.bags:
        if b["status"] == "error":
            lines.append(
                f"{b['name']:<24}{'':>10}{'':>10}  {'':<16}{'':>10}{'':>10}  error: "
                + b["rows"][0]["error"]
            )
            continue
        rows = b["rows"]
        top = max(rows, key=lambda r: r["max_jerk"]) if rows else None
        over = max((r["seconds_over_limit"] for r in rows), default=0.0)
        lines.append(
            f"{b['name']:<24}{b['samples']:>10}{(rows[0]['duration_s'] if rows else 0):>9.2f}s  "
            f"{(top['link'] if top else '-'):<16}{(top['max_jerk'] if top else math.nan):>10.4g}"
            f"{over:>10.3f}  {b['status']}"
            + (f": {rows[0]['error']}" if b["status"] == "damaged" else "")
        )
    ok = len(res.bags) - len(res.failed)
    lines.append(
        f"{ok} of {len(res.bags)} bags analysed, {res.samples:,} samples in {res.seconds:.1f} s "
        f"({res.samples / max(res.seconds, 1e-9):,.0f} samples/s) "
        f"on {res.workers} worker{'s' if res.workers != 1 else ''}"
    )
    return "\n".join(lines)
