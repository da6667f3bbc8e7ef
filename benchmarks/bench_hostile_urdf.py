"""Worst time and extra peak RSS of refusing the hostile URDFs of test/test_hostile_urdf.py.

    scripts/env.sh python benchmarks/bench_hostile_urdf.py

Runs every case through ``KinematicModel.from_urdf`` (and, for the cases the core accepts,
``bounds.prepare_geometry``) with the test's ``measured`` (CPU time; VmHWM reset per case),
prints one line per case and the worst of each, beside the test's bounds.  The test asserts the
bounds per case; this is the report that used to be printed by ``test_report_worst_case``.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test"))

import test_hostile_urdf as hostile  # noqa: E402

from hyperkin_ros.bounds import prepare_geometry  # noqa: E402
from hyperkin_ros.kinematics import KinematicModel  # noqa: E402


def main() -> int:
    for name, build, _, stage in hostile.CASES:
        xml = build()
        res, dt, extra = hostile.measured(
            f"from_urdf:{name}", lambda: KinematicModel.from_urdf(xml)
        )
        if stage == "geometry":
            _, dt2, extra2 = hostile.measured(
                f"prepare_geometry:{name}", lambda: prepare_geometry(res)
            )
            dt, extra = dt + dt2, max(extra, extra2)
        print(f"{name:32s} {stage:9s} {dt * 1e3:9.1f} ms CPU {extra / 1024:8.1f} MB")
    (t, tl), (m, ml) = hostile.WORST["time"], hostile.WORST["mem"]
    print(
        f"hostile URDF worst CPU time {t:.3f} s ({tl}), worst extra RSS {m / 1024:.1f} MB ({ml}); "
        f"bounds {hostile.TIME_BOUND} s, {hostile.MEM_BOUND / 1024:.0f} MB; "
        f"{len(hostile.CASES)} cases"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
