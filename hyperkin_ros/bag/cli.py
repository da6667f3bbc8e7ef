"""CLI verbs for recorded runs: ``hyperkin analyze``, ``hyperkin replay``,
``hyperkin check-trajectory``.

Argument parsing and printing only; the work is in :mod:`.analyze`, :mod:`.replay` and
:mod:`.check`.

``hyperkin_ros.cli`` calls :func:`register` with its sub-parsers.  User
mistakes raise ``ValueError`` (one stderr line, exit status 2); ``analyze`` exits 3 when a
damaged bag has nothing that could be analysed.
``check-trajectory`` exits 1 when a limit is exceeded, 0 otherwise.
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

__all__ = ["register"]


def _link_limit(text: str) -> tuple[str, float]:
    link, sep, value = text.partition("=")
    try:
        if not sep or not link:
            raise ValueError
        return link, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LINK=M_PER_S3, got {text!r}") from None


def _common(p, order_help="derivative order n (default 3)"):
    p.add_argument("--urdf", help="URDF file (default: the bundled KUKA LBR iiwa 7 R800)")
    p.add_argument("--order", type=int, default=3, help=order_help)
    p.add_argument(
        "--jerk-limit",
        type=float,
        default=0.0,
        help="jerk limit for every link, m/s^3 (0 or inf: none; the node's jerk_limit)",
    )
    p.add_argument(
        "--link-limit",
        type=_link_limit,
        action="append",
        default=[],
        metavar="LINK=V",
        help="per-link jerk limit, m/s^3 (repeatable; 0: use --jerk-limit, inf: none)",
    )
    p.add_argument(
        "--links", nargs="+", default=None, help="links to report (default: all but the root)"
    )


def analysis_arguments(p, storage_help: str) -> None:
    """The options of one bag's analysis, shared by ``analyze`` and ``fleet`` (defaults:
    :class:`~.options.AnalyzeOptions`'), so a fleet analyses each bag as ``analyze`` does."""
    from .options import AnalyzeOptions

    defaults = AnalyzeOptions()
    p.add_argument("--topic", help="JointState / JointJet topic (default: the bag's joint topic)")
    _common(p)
    p.add_argument(
        "--storage", choices=["mcap", "sqlite3"], default=defaults.storage, help=storage_help
    )
    p.add_argument(
        "--no-fields", action="store_true", help="only the JerkBoundArray topic in the output bag"
    )
    p.add_argument(
        "--causal",
        action="store_true",
        help="estimate JointState derivatives with the node's causal estimator "
        "(default: the offline centred fit)",
    )
    p.add_argument(
        "--window",
        type=int,
        default=defaults.window,
        help="fixed estimator window, samples (default: self-tuned per joint; --causal: 15)",
    )
    p.add_argument(
        "--degree", type=int, default=0, help="estimator polynomial degree (0: the order)"
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=defaults.timeout,
        help="stamp gap that restarts the estimator, s",
    )
    p.add_argument(
        "--no-velocity", action="store_true", help="ignore JointState velocities in the fit"
    )
    p.add_argument(
        "--limit-confidence",
        type=float,
        default=defaults.limit_confidence,
        metavar="K",
        help="a link exceeds its jerk limit when max_jerk - K*max_jerk_sigma > limit "
        "(default 0: max_jerk itself; 2: exceeded for sure at ~2 sigma; exact JointJet input "
        "has sigma 0)",
    )


def analysis_options(args, **outputs):
    """:class:`~.options.AnalyzeOptions` from :func:`analysis_arguments`' values plus the
    caller's output settings (``out``, ``csv``, …)."""
    from .options import AnalyzeOptions

    return AnalyzeOptions(
        topic=args.topic,
        order=args.order,
        urdf=args.urdf,
        storage=args.storage,
        causal=args.causal,
        window=args.window,
        degree=args.degree or None,
        timeout=args.timeout,
        use_velocity=not args.no_velocity,
        jerk_limit=args.jerk_limit,
        link_jerk=_limits(args),
        limit_confidence=args.limit_confidence,
        write_fields=not args.no_fields,
        links=tuple(args.links or ()),
        **outputs,
    )


def register(sub) -> None:
    p = sub.add_parser(
        "analyze",
        help="motion fields and jerk bounds of a recorded bag (no ROS needed)",
        epilog="A truncated or corrupt MCAP is analysed up to the damage and reported on stderr "
        "('truncated at byte B: analysed N messages up to t = T s; M bytes unreadable'). "
        "Exit status: 0 analysed (also a salvaged part of a damaged bag), 2 a usage or input "
        "error, 3 a damaged bag of which nothing could be analysed.",
    )
    p.add_argument(
        "bag",
        help="rosbag2 directory (MCAP or sqlite3), a bare .mcap file, or a directory of .mcap "
        "files without metadata.yaml",
    )
    analysis_arguments(p, storage_help="storage of --out (default mcap)")
    p.add_argument(
        "--out", help="write a rosbag2 bag with MotionFieldArray and JerkBoundArray topics"
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out bag")
    p.add_argument("--csv", help="CSV with one row per sample and link")
    p.add_argument("--plot", help="PNG plot of the per-link jerk bound against time")
    p.add_argument(
        "--report", help="self-contained HTML report: plots over time and the links ranked"
    )
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="progress bar on stderr (default: on a terminal for long bags)",
    )
    p.set_defaults(run=_cmd_analyze)

    p = sub.add_parser(
        "replay", help="publish a bag's joint topic over ROS 2 at the recorded timing"
    )
    p.add_argument("bag")
    p.add_argument("--topic", help="joint topic to replay (default: the bag's joint topic)")
    p.add_argument("--rate", type=float, default=1.0, help="time scale (2 = twice as fast)")
    p.add_argument("--remap", help="publish on this topic instead")
    p.add_argument(
        "--wait-subscribers", type=int, default=0, help="wait for N subscribers before starting"
    )
    p.add_argument(
        "--clock",
        type=float,
        nargs="?",
        const=40.0,
        default=0.0,
        metavar="HZ",
        help="publish the bag's time on /clock at HZ (default 40) for nodes with use_sim_time",
    )
    p.add_argument(
        "--loop", action="store_true", help="play the bag again and again (until Ctrl-C)"
    )
    p.set_defaults(run=_cmd_replay)

    p = sub.add_parser(
        "check-trajectory",
        help="jerk bounds along a JointTrajectory interpolated like joint_trajectory_controller",
    )
    p.add_argument("file", help="JointTrajectory as YAML/JSON, or a bag directory (with --topic)")
    p.add_argument("--topic", help="JointTrajectory topic when FILE is a bag")
    p.add_argument(
        "--index", type=int, default=0, help="which message of the topic (default: the first)"
    )
    p.add_argument("--rate", type=float, default=1000.0, help="evaluation rate, Hz (default 1000)")
    _common(p)
    p.set_defaults(run=_cmd_check_trajectory)


def _limits(args):
    for link, v in args.link_limit:
        if math.isnan(v) or v < 0:
            raise ValueError(f"--link-limit {link}: must be >= 0, got {v}")
    if math.isnan(args.jerk_limit) or args.jerk_limit < 0:
        raise ValueError(f"--jerk-limit must be >= 0 (0 or inf: none), got {args.jerk_limit}")
    return dict(args.link_limit)


def _cmd_analyze(args) -> int:
    from .analyze import analyze_bag

    opts = analysis_options(
        args,
        out=args.out,
        csv=args.csv,
        plot=args.plot,
        report=args.report,
        progress=args.progress,
        overwrite=args.overwrite,
    )
    from .reading import EXIT_DAMAGED, DamagedBag

    try:
        summary = analyze_bag(args.bag, opts)
    except DamagedBag as exc:
        print(f"hyperkin analyze: error: {exc}", file=sys.stderr)
        return EXIT_DAMAGED
    for line in summary.damage:
        print(f"hyperkin analyze: warning: {line}", file=sys.stderr)
    print(summary.table())
    for kind, path in summary.outputs.items():
        print(f"wrote {kind}: {path}")
    return 0


def _cmd_replay(args) -> int:
    import signal

    from .replay import replay_bag

    def stop(signum, frame):  # SIGTERM ends a --loop replay like Ctrl-C: with its summary
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    replay_bag(
        args.bag,
        topic=args.topic,
        rate=args.rate,
        out_topic=args.remap,
        wait_subscribers=args.wait_subscribers,
        clock=args.clock,
        loop=args.loop,
    )
    return 0


def _cmd_check_trajectory(args) -> int:
    from pathlib import Path

    from ..trajectory import load_trajectory
    from .check import check_trajectory, trajectory_from_bag

    p = Path(args.file)
    if p.is_dir() or args.topic:
        traj = trajectory_from_bag(args.file, args.topic, args.index)
    else:
        traj = load_trajectory(args.file)
    res = check_trajectory(
        traj,
        urdf=args.urdf,
        rate=args.rate,
        order=args.order,
        jerk_limit=args.jerk_limit,
        link_jerk=_limits(args),
        links=args.links,
    )
    print(
        f"{len(traj.times)} points, {res.kind} interpolation, "
        f"{traj.times[-1] - traj.times[0]:.3f} s, "
        f"sampled at {args.rate:g} Hz ({len(res.t)} samples)"
    )
    if res.ignored_joints:
        print(f"ignored joints not in the URDF: {', '.join(res.ignored_joints)}")
    print(f"{'link':<22}{'max jerk':>12}{'@t [s]':>10}{'limit':>10}  exceeded")
    for i, name in enumerate(res.link_names):
        k = int(np.argmax(res.max_jerk[:, i]))
        lim = res.limit[i]
        rng = res.ranges.get(name, [])
        print(
            f"{name:<22}{res.max_jerk[k, i]:12.4g}{res.t[k]:10.3f}"
            f"{(f'{lim:.4g}' if math.isfinite(lim) else 'none'):>10}  "
            + (", ".join(f"{a:.3f}-{b:.3f} s (peak {pk:.4g})" for a, b, pk in rng[:5]) or "-")
            + (f" ... {len(rng) - 5} more" if len(rng) > 5 else "")
        )
    if res.any_exceeded:
        print("LIMITS EXCEEDED", file=sys.stderr)
        return 1
    print("within limits")
    return 0
