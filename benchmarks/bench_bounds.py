"""Benchmark of hyperkin_ros.bounds: per-link field bounds of the iiwa at n = 3.

    scripts/env.sh python benchmarks/bench_bounds.py [--repeat 7] [--batch 1000]

Reports the best of ``--repeat`` runs (µs): motion_fields alone, field_bounds
(all orders and the jerk-only path) on top of the fields, single sample and
batched (per sample), on the compiled kernel (the default with numba) and on the
numpy path, with their ratios, plus a trivial numpy call as a yardstick for load.
"""

from __future__ import annotations

import argparse
import timeit
from pathlib import Path

import numpy as np

from hyperkin_ros import bounds
from hyperkin_ros.bounds import prepare_geometry
from hyperkin_ros.kinematics import KinematicModel

IIWA = Path(__file__).resolve().parents[1] / "config" / "urdf" / "iiwa7.urdf"


def best(stmt, ns, number, repeat):
    return min(timeit.repeat(stmt, globals=ns, number=number, repeat=repeat)) / number * 1e6


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--number", type=int, default=2000, help="calls per single-sample timing")
    args = ap.parse_args(argv)

    model = KinematicModel.from_urdf(IIWA)
    rng = np.random.default_rng(0)
    q, d = rng.uniform(-2, 2, 7), rng.normal(size=(3, 7))
    qb, db = rng.uniform(-2, 2, (args.batch, 7)), rng.normal(size=(args.batch, 3, 7))
    geom = prepare_geometry(model)
    f, fb = model.motion_fields(q, d), model.motion_fields(qb, db)
    ns = dict(model=model, q=q, d=d, qb=qb, db=db, f=f, fb=fb, x=np.ones(8))
    nb = max(1, 20000 // args.batch)
    # the compiled pass of the pipeline (numba, unless HYPERKIN_FAST=0)
    compiled = bounds.AVAILABLE

    def bounds_rows(tag):
        return [
            (
                f"field_bounds all orders, single [{tag}]",
                best("model.field_bounds(f)", ns, args.number, args.repeat),
            ),
            (
                f"field_bounds orders=[3], single [{tag}]",
                best("model.field_bounds(f, orders=[3])", ns, args.number, args.repeat),
            ),
            (
                f"field_bounds all orders, batch {args.batch} (per sample) [{tag}]",
                best("model.field_bounds(fb)", ns, nb, args.repeat) / args.batch,
            ),
            (
                f"field_bounds orders=[3], batch {args.batch} (per sample) [{tag}]",
                best("model.field_bounds(fb, orders=[3])", ns, nb, args.repeat) / args.batch,
            ),
        ]

    rows = [
        ("numpy yardstick x + 1", best("x + 1", ns, args.number, args.repeat)),
        ("motion_fields, single", best("model.motion_fields(q, d)", ns, args.number, args.repeat)),
        (
            f"motion_fields, batch {args.batch} (per sample)",
            best("model.motion_fields(qb, db)", ns, nb, args.repeat) / args.batch,
        ),
    ]
    fast_rows = bounds_rows("compiled") if compiled else []
    bounds.AVAILABLE = (
        False  # the numpy reference (what HYPERKIN_FAST=0 or no numba gives), same process
    )
    try:
        numpy_rows = bounds_rows("numpy")
    finally:
        bounds.AVAILABLE = compiled
    print(
        f"iiwa7: {len(model.link_names)} links, vertices per link {geom.count.tolist()} "
        f"(padded to {geom.vertices_h.shape[-1]} on the numpy path), n = 3; "
        "target <= 20 us single sample"
    )
    for name, us in rows + fast_rows + numpy_rows:
        print(f"{name:<66s} {us:9.2f} us")
    if fast_rows:
        print(
            "numpy / compiled, same run: "
            + ", ".join(
                f"{n.split(' [')[0].replace('field_bounds ', '')} {u / c:.1f}x"
                for (n, c), (_, u) in zip(fast_rows, numpy_rows)
            )
        )


if __name__ == "__main__":
    main()
