"""CLI verb ``hyperkin envelope``: the worst-case envelope of every link under joint limits,
and the time scale that keeps a Cartesian jerk budget.

    hyperkin envelope [--urdf U] --limits joint_limits.yaml [--links L ...] [--order 3]
                      [--gap 0.05] [--time-limit S] [--json OUT]
                      [--budget V | --link-budget LINK=V ...] [--write-limits OUT.yaml]

stdout: one table row per link and order (upper, lower, gap, the dominant joint), then the
time scale when budgets are given. stderr: progress (one updating line on a terminal,
nothing otherwise) and one final line. Exit status: 0 when the search stopped at --gap or
at --time-limit (``upper`` is rigorous either way; the JSON's ``"stopped"`` and the final
line say which), 2 for bad input (one line, nothing run), 130 on Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

__all__ = ["register"]

ORDER_NAMES = {1: "speed", 2: "acceleration", 3: "jerk"}
BUDGET_ORDER = 3  # --budget and --link-budget are jerk budgets, m/s³


def register(sub) -> None:
    p = sub.add_parser(
        "envelope",
        help="worst-case speed/acceleration/jerk of every link under joint limits "
        "(rigorous upper bound, witness state), and the time scale that keeps a jerk budget",
    )
    p.add_argument("--urdf", help="URDF file (default: the bundled KUKA LBR iiwa 7 R800)")
    p.add_argument(
        "--limits",
        required=True,
        metavar="YAML",
        help="ros2_control / MoveIt joint_limits.yaml (every joint needs max_acceleration "
        "and max_jerk; positions and velocities default to the URDF's)",
    )
    p.add_argument(
        "--links",
        nargs="+",
        metavar="LINK",
        help="links to bound (space or comma separated; default: every link a joint moves, "
        "or only the --link-budget links when those are given)",
    )
    p.add_argument("--order", type=int, default=3, help="highest order: 1..3 (default 3, jerk)")
    p.add_argument(
        "--gap",
        type=float,
        default=0.05,
        help="stop when every (upper - lower) / upper is at most this (default 0.05)",
    )
    p.add_argument("--time-limit", type=float, metavar="S", help="stop after S seconds")
    p.add_argument(
        "--missing-mesh",
        choices=("error", "warn"),
        default="error",
        help="a mesh file that cannot be found: 'error' (default) or 'warn' (bound over the "
        "link's fallback capsule instead, not over the mesh; package:// URIs are looked up "
        "in AMENT_PREFIX_PATH and ROS_PACKAGE_PATH)",
    )
    p.add_argument("--json", metavar="OUT", help="write the envelope as JSON to OUT")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument(
        "--budget", type=float, metavar="V", help="jerk budget of every link, m/s^3"
    )
    budget.add_argument(
        "--link-budget",
        action="append",
        type=_link_budget,
        metavar="LINK=V",
        help="jerk budget of one link, m/s^3 (repeatable)",
    )
    p.add_argument(
        "--write-limits",
        metavar="OUT.yaml",
        help="write the time-scaled joint_limits.yaml that keeps the budget (needs a budget)",
    )
    p.set_defaults(run=_cmd_envelope)


def _link_budget(text: str) -> tuple[str, float]:
    link, sep, value = text.rpartition("=")
    try:
        number = float(value)
    except ValueError:
        number = None
    if not sep or not link or number is None:
        raise argparse.ArgumentTypeError(f"expected LINK=V (e.g. tool0=20), got {text!r}")
    return link, number


# ----------------------------------------------------------------------------- checks


def _check_options(args) -> None:
    """Option values and combinations, before anything is loaded (ValueError, one line)."""
    if not 1 <= args.order <= 3:
        raise ValueError(
            f"--order must be 1..3 (the limits give velocity, acceleration and jerk), "
            f"got {args.order}"
        )
    if not (math.isfinite(args.gap) and 0 < args.gap < 1):
        raise ValueError(f"--gap must be between 0 and 1 (a fraction of upper), got {args.gap}")
    if args.time_limit is not None and not (
        math.isfinite(args.time_limit) and args.time_limit > 0
    ):
        raise ValueError(f"--time-limit must be a number of seconds > 0, got {args.time_limit}")
    budgets = [("--budget", args.budget)] if args.budget is not None else []
    budgets += [(f"--link-budget {link}", v) for link, v in args.link_budget or []]
    seen = set()
    for link, _ in args.link_budget or []:
        if link in seen:
            raise ValueError(f"--link-budget {link} given twice")
        seen.add(link)
    for what, value in budgets:
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{what} must be a jerk in m/s^3 > 0, got {value}")
    if budgets and args.order < BUDGET_ORDER:
        raise ValueError(f"a budget is a jerk (m/s^3): it needs --order 3, not {args.order}")
    if args.write_limits and not budgets:
        raise ValueError(
            "--write-limits needs --budget or --link-budget (the scale comes from it)"
        )
    for option, path in (("--json", args.json), ("--write-limits", args.write_limits)):
        if path:
            _check_writable(option, path)


def _check_writable(option: str, path: str) -> None:
    """Fail before the search, not after it, when an output cannot be written."""
    if os.path.isdir(path):
        raise ValueError(f"{option} {path!r} is a directory")
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise ValueError(f"{option} {path!r}: directory {parent!r} does not exist")
    if not os.access(parent, os.W_OK):
        raise ValueError(f"{option} {path!r}: directory {parent!r} is not writable")


def _selected_links(args, model) -> list[str] | None:
    """The links to search (None: the search's default, every link)."""
    known = set(model.link_names)
    links = None
    if args.links:
        links = list(dict.fromkeys(n for item in args.links for n in item.split(",") if n))
        if not links:
            raise ValueError("--links: no link names given")
        for name in links:
            if name not in known:
                raise ValueError(
                    f"--links: unknown link {name!r} (links: {', '.join(model.link_names)})"
                )
    for name, _ in args.link_budget or []:
        if name not in known:
            raise ValueError(
                f"--link-budget: unknown link {name!r} (links: {', '.join(model.link_names)})"
            )
        if links is not None and name not in links:
            raise ValueError(f"--link-budget: link {name!r} is not among --links")
    if links is None and args.link_budget:
        links = list(dict.fromkeys(name for name, _ in args.link_budget))
    return links


# ----------------------------------------------------------------------------- output


class _Progress:
    """The search's progress on stderr: one updating line on a terminal, nothing otherwise."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.shown = False

    def __call__(self, info: dict) -> None:
        if not self.tty:
            return
        name = ORDER_NAMES.get(info.get("order"), f"order {info.get('order')}")
        line = (
            f"envelope  {info.get('link')} {name}  upper {info.get('upper', math.nan):.6g}  "
            f"lower {info.get('lower', math.nan):.6g}  gap {100 * info.get('gap', math.nan):.1f} %"
            f"  boxes {info.get('boxes', 0)}  {info.get('elapsed', 0.0):.1f} s"
        )
        self.stream.write("\r\x1b[K" + line[:200])
        self.stream.flush()
        self.shown = True

    def close(self) -> None:
        if self.shown:
            self.stream.write("\r\x1b[K")
            self.stream.flush()


def _table(envelope, joint_names) -> list[str]:
    from .scaling import dominant_joint

    width = max([len("link")] + [len(link) for link in envelope.links])
    rows = [
        f"{'link':<{width}}  {'order':<12} {'upper':>13} {'lower':>13} {'gap':>8}  "
        f"{'unit':<6} dominant joint"
    ]
    for link, orders in envelope.links.items():
        for j in sorted(orders):
            o = orders[j]
            gap = f"{100 * o.gap:7.2f}%" if math.isfinite(o.gap) else f"{'-':>8}"
            rows.append(
                f"{link:<{width}}  {ORDER_NAMES.get(j, f'order {j}'):<12} {o.upper:13.6g} "
                f"{o.lower:13.6g} {gap}  {f'm/s^{j}' if j > 1 else 'm/s':<6} "
                f"{dominant_joint(o, joint_names) or '-'}"
            )
    return rows


def _limits_json(limits) -> dict:
    return {
        "lower": [float(v) for v in limits.lower],
        "upper": [float(v) for v in limits.upper],
        "velocity": [float(v) for v in limits.velocity],
        "acceleration": [float(v) for v in limits.acceleration],
        "jerk": [float(v) for v in limits.jerk],
    }


def _envelope_json(envelope, limits, scale) -> dict:
    data = envelope.as_json()
    if isinstance(data, str):
        data = json.loads(data)
    data = dict(data)
    data["limits"] = _limits_json(limits)
    if scale is not None:
        data["scale"] = scale
    return data


def _write_json(path: str, data: dict) -> None:
    try:
        text = json.dumps(data, indent=1, allow_nan=False)
    except ValueError as exc:
        raise ValueError(f"--json: the envelope has a non-finite number ({exc})") from None
    try:
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(text + "\n")
    except OSError as exc:
        raise ValueError(f"--json: cannot write {path!r}: {exc}") from None


# ----------------------------------------------------------------------------- the verb


def _search():
    """The envelope search, :func:`hyperkin_ros.envelope.search.envelope` (a function, so the
    tests can put a stand-in in its place)."""
    from .search import envelope

    return envelope


def _scale_report(envelope, limits, args):
    """(scale JSON, scaled limits, stdout lines) for the budgets given, else (None, None, [])."""
    from .scaling import budget_scale

    budgets = args.budget if args.budget is not None else dict(args.link_budget)
    s, link = budget_scale(envelope, budgets, order=BUDGET_ORDER)
    scaled = limits.scaled(s)
    upper = float(envelope.links[link][BUDGET_ORDER].upper)
    budget = budgets if not isinstance(budgets, dict) else budgets[link]
    lines = [
        f"time scale s = {s!r}: limits (s*v, s^2*a, s^3*j) keep every jerk budget; "
        f"limiting link {link} (upper {upper:.6g} m/s^3 x s^3 = {upper * s**3:.6g} "
        f"<= budget {budget:.6g} m/s^3)"
    ]
    if s >= 1:
        lines.append(f"s >= 1: the joint limits could be raised by this factor ({s:.6g})")
    scale = {
        "s": s,
        "limiting_link": link,
        "order": BUDGET_ORDER,
        "budgets": budgets if isinstance(budgets, dict) else dict.fromkeys(envelope.links, budget),
        "limits": _limits_json(scaled),
    }
    return scale, scaled, lines


def _note_velocity_above_urdf(scaled, model) -> None:
    above = [
        name
        for name, v, urdf in zip(scaled.joint_names, scaled.velocity, model.velocity_limit)
        if v > urdf
    ]
    if above:
        print(
            f"hyperkin envelope: note: the written max_velocity exceeds the URDF's for "
            f"{', '.join(above)}",
            file=sys.stderr,
        )


def _cmd_envelope(args) -> int:
    from ..bounds import prepare_geometry
    from ..kinematics import KinematicModel
    from ..resources import bundled_urdf
    from .limits import read_joint_limits, write_joint_limits

    _check_options(args)
    model = KinematicModel.from_urdf(args.urdf or str(bundled_urdf()))
    limits = read_joint_limits(args.limits, model)
    links = _selected_links(args, model)
    geometry = prepare_geometry(model, missing_mesh=args.missing_mesh)
    search = _search()
    progress = _Progress()
    start = time.monotonic()
    try:
        env = search(
            model,
            limits,
            links=links,
            order=args.order,
            gap=args.gap,
            time_limit=args.time_limit,
            progress=progress,
            geometry=geometry,
        )
    finally:
        progress.close()
    lines = _table(env, list(model.joint_names))
    scale, scaled, scale_lines = (None, None, [])
    if args.budget is not None or args.link_budget:
        scale, scaled, scale_lines = _scale_report(env, limits, args)
    print("\n".join(lines + scale_lines))
    if args.json:
        _write_json(args.json, _envelope_json(env, limits, scale))
    if args.write_limits:
        write_joint_limits(
            scaled,
            args.write_limits,
            comment=(
                f"hyperkin envelope: {args.limits} time-scaled by s = {scale['s']!r} "
                f"(velocity x s, acceleration x s^2, jerk x s^3), limiting link "
                f"{scale['limiting_link']}"
            ),
        )
        _note_velocity_above_urdf(scaled, model)
    gaps = [o.gap for orders in env.links.values() for o in orders.values()]
    worst = max((g for g in gaps if math.isfinite(g)), default=0.0)
    stopped = "the gap" if env.stopped == "gap" else "the time limit"
    print(
        f"hyperkin envelope: {len(env.links)} links, order {env.order}, stopped at {stopped} "
        f"(largest gap {100 * worst:.2f} %, asked {100 * args.gap:.2f} %) after "
        f"{time.monotonic() - start:.1f} s",
        file=sys.stderr,
    )
    return 0
