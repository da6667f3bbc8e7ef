"""Benchmark of the worst-case envelope search (issue 17): gap against time, per link.

    scripts/env.sh python benchmarks/bench_envelope.py --robot iiwa --time-limit 600
    scripts/env.sh python benchmarks/bench_envelope.py --robot panda --limits franka
    scripts/env.sh python benchmarks/bench_envelope.py --robot iiwa --limits planner

Prints the worst gap over every link and order at 10, 30, 60, 120, 300, 600 s (those within
--time-limit), then per link and order: upper, lower, gap, boxes.  Target: gap <= 10 % for
every link within 10 minutes on a 2-core machine.

Limits (position and velocity from the URDF; acceleration and jerk chosen here):
- ``franka``: Franka Emika's published Panda limits, q̈ max 15, 7.5, 10, 12.5, 15, 20, 20
  rad/s², q⃛ max 7500, 3750, 5000, 6250, 7500, 10000, 10000 rad/s³ (the panda_like finger:
  1 m/s², 10 m/s³).  For the iiwa (KUKA publishes no q̈/q⃛ limits) the same set: a 7-DoF arm
  of the same size class and similar velocity limits (1.71-3.14 against 2.18-2.61 rad/s).
- ``planner``: a stricter, planner-style set (MoveIt / Ruckig-like): 5 rad/s², 50 rad/s³ on
  every joint (finger 1 m/s², 10 m/s³).
- ``--limits-yaml FILE``: a joint_limits.yaml (read_joint_limits), e.g. the iiwa's own
  config/iiwa7_joint_limits.yaml (measured accelerations 8.57-15.72 rad/s², Larsen 2019 as in
  Drake's iiwa_description; jerk 10/s x those).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from hyperkin_ros.envelope import JointLimits, envelope  # noqa: E402
from hyperkin_ros.kinematics import KinematicModel  # noqa: E402
from hyperkin_ros.resources import bundled_urdf  # noqa: E402

FRANKA_ACC = np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
FRANKA_JERK = np.array([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0])
CHECKPOINTS = (10, 30, 60, 120, 300, 600)


def robot_model(name: str) -> KinematicModel:
    if name == "iiwa":
        return KinematicModel.from_urdf(bundled_urdf())
    if name == "panda":
        return KinematicModel.from_urdf(
            os.path.join(HERE, "..", "test", "urdf", "panda_like.urdf")
        )
    raise SystemExit(f"bench_envelope: unknown robot {name!r} (iiwa or panda)")


def robot_limits(model: KinematicModel, kind: str) -> JointLimits:
    n = model.dof
    acc, jerk = np.empty(n), np.empty(n)
    arm = [i for i, name in enumerate(model.joint_names) if "finger" not in name]
    if kind == "franka":
        acc[arm], jerk[arm] = FRANKA_ACC[: len(arm)], FRANKA_JERK[: len(arm)]
    elif kind == "planner":
        acc[arm], jerk[arm] = 5.0, 50.0
    else:
        raise SystemExit(f"bench_envelope: unknown limits {kind!r} (franka or planner)")
    fingers = [i for i in range(n) if i not in arm]
    acc[fingers], jerk[fingers] = 1.0, 10.0
    return JointLimits(
        tuple(model.joint_names),
        np.asarray(model.lower, float),
        np.asarray(model.upper, float),
        np.asarray(model.velocity_limit, float),
        acc,
        jerk,
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="iiwa", help="iiwa (bundled) or panda (panda_like)")
    ap.add_argument("--limits", default="franka", help="franka or planner (see the docstring)")
    ap.add_argument("--limits-yaml", default=None, help="a joint_limits.yaml instead")
    ap.add_argument("--time-limit", type=float, default=600.0, help="s (default 600)")
    ap.add_argument("--gap", type=float, default=0.10, help="relative gap to stop at")
    ap.add_argument("--order", type=int, default=3)
    ap.add_argument("--links", default=None, help="comma-separated links (default: all moving)")
    args = ap.parse_args(argv)
    model = robot_model(args.robot)
    if args.limits_yaml:
        from hyperkin_ros.envelope import read_joint_limits

        limits = read_joint_limits(args.limits_yaml, model)
        args.limits = args.limits_yaml
    else:
        limits = robot_limits(model, args.limits)
    print(f"robot {args.robot} ({model.dof} dof), limits {args.limits}: q̈ {limits.acceleration}")
    print(f"  q⃛ {limits.jerk}; gap {args.gap}, time limit {args.time_limit} s")
    marks = [t for t in CHECKPOINTS if t <= args.time_limit]
    rows = []

    def progress(d):
        while marks and d["elapsed"] >= marks[0]:
            t = marks.pop(0)
            rows.append((t, d["worst_gap"], d["worst"]))
            print(
                f"  t = {t:4d} s  worst gap {100 * d['worst_gap']:6.2f} %  ({d['worst']}); "
                f"{d['within_gap']} of {d['searches']} (link, order) within the gap"
            )
            sys.stdout.flush()

    links = args.links.split(",") if args.links else None
    t0 = time.monotonic()
    env = envelope(
        model,
        limits,
        links=links,
        order=args.order,
        gap=args.gap,
        time_limit=args.time_limit,
        progress=progress,
    )
    elapsed = time.monotonic() - t0
    print(f"stopped: {env.stopped} after {elapsed:.1f} s")
    print(f"{'link':22s} {'order':>5s} {'upper':>12s} {'lower':>12s} {'gap %':>7s} {'boxes':>8s}")
    worst = 0.0
    for name, per in env.links.items():
        for j, e in per.items():
            worst = max(worst, e.gap)
            print(
                f"{name:22s} {j:5d} {e.upper:12.5g} {e.lower:12.5g} {100 * e.gap:7.2f} "
                f"{e.boxes:8d}"
            )
    print(f"worst gap {100 * worst:.2f} % (target <= {100 * args.gap:.0f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
