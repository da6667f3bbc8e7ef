"""Core benchmark (not a test): time per sample of KinematicModel.motion_fields.

Prints, measured in one run on this machine:
  * iiwa 7 (config/urdf/iiwa7.urdf), all 9 links, n = 3 and n = 6: single sample
    (motion_fields incl. input checks) and batched (N = 10 000), µs per sample;
  * cost against the order n = 1..8 (single and batched), with the ratio to n = 1 and to n²;
  * cost against the chain length (synthetic 2..30-joint DH chain, n = 3);
  * field_bounds of all iiwa links at n = 3 on top of the fields (all orders and jerk only),
    single sample and batched (the numba path uses the compiled bounds kernel too).
Timings are process CPU time, minimum over repeats (the machines are noisy); compare ratios
within one run.

    scripts/env.sh python benchmarks/bench_core.py [--quick]
"""

from __future__ import annotations

import argparse
import sys
import time
import timeit
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import hyperkin_ros.bounds as hb  # noqa: E402
import hyperkin_ros.kinematics as kin  # noqa: E402
from hyperkin_ros.kinematics import KinematicModel  # noqa: E402

IIWA = ROOT / "config" / "urdf" / "iiwa7.urdf"
# CPU time of this process: on shared, noisy 2-core machines wall time mostly measures the
# other processes; process time does not count the time we are descheduled.
TIMER = time.process_time


def states(model, n, batch, seed=0):
    rng = np.random.default_rng(seed)
    shape = () if batch is None else (batch,)
    q = rng.uniform(-1.5, 1.5, shape + (model.dof,))
    d = rng.uniform(-2.0, 2.0, shape + (n, model.dof))
    return q, d


def per_sample_us(model, n, batch, repeat=7, single_calls=300):
    """Minimum over `repeat` runs of the time per sample (µs)."""
    q, d = states(model, n, batch)
    model.motion_fields(q, d)  # warm the per-order caches
    if batch is None:
        t = min(
            timeit.repeat(
                lambda: model.motion_fields(q, d), number=single_calls, repeat=repeat, timer=TIMER
            )
        )
        return t / single_calls * 1e6
    t = min(
        timeit.repeat(
            lambda: model.motion_fields(q, d), number=1, repeat=max(3, repeat // 2), timer=TIMER
        )
    )
    return t / batch * 1e6


def dh_chain(m: int, seed=1) -> KinematicModel:
    rng = np.random.default_rng(seed)
    return KinematicModel.from_dh(
        rng.uniform(0, 0.3, m),
        rng.uniform(-np.pi, np.pi, m),
        rng.uniform(0, 0.3, m),
        prismatic=(np.arange(m) % 5 == 4),
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller batches and fewer repeats")
    args = ap.parse_args(argv)
    big = 2000 if args.quick else 10000
    rep = 3 if args.quick else 7
    fast = kin._compiled_kernel()
    compiled_bounds = hb.AVAILABLE  # bounds.field_bounds takes its compiled pass when this is True
    paths = [("numpy", None)] + (
        [(f"numba {fast.numba.__version__}", fast)] if fast is not None else []
    )
    if fast is None:
        print(
            "compiled path: not available (numba not installed or HYPERKIN_FAST=0); "
            "numpy path only"
        )
    for label, module in paths:
        kin._KERNEL[:] = [module]
        hb.AVAILABLE = compiled_bounds and module is not None
        print(f"\n===== evaluation path: {label} =====")
        run_tables(big, rep)
    kin._KERNEL.clear()
    hb.AVAILABLE = compiled_bounds


def run_tables(big, rep):
    iiwa = KinematicModel.from_urdf(IIWA)
    print(f"iiwa7: dof={iiwa.dof}, links={len(iiwa.link_names)}; numpy {np.__version__}")
    print(f"{'case':38s} {'µs/sample':>10s}")
    for n in (3, 6):
        print(f"{f'single, all links, n={n}':38s} {per_sample_us(iiwa, n, None, rep):10.2f}")
        print(
            f"{f'batched N={big}, all links, n={n}':38s} {per_sample_us(iiwa, n, big, rep):10.2f}"
        )

    print("\ncost against order n (iiwa, all links); ratios to n = 1")
    print(
        f"{'n':>3s} {'single µs':>10s} {'ratio':>6s} "
        f"{'batch µs':>9s} {'ratio':>6s} {'ratio/n²':>8s}"
    )
    base = None
    for n in range(1, 9):
        s = per_sample_us(iiwa, n, None, rep)
        b = per_sample_us(iiwa, n, big // 2, rep)
        base = base or (s, b)
        print(
            f"{n:3d} {s:10.2f} {s / base[0]:6.2f} "
            f"{b:9.2f} {b / base[1]:6.2f} {b / base[1] / n**2:8.2f}"
        )

    print("\ncost against chain length (synthetic DH chain, every 5th joint prismatic, n = 3)")
    print(f"{'joints':>6s} {'single µs':>10s} {'batch µs':>9s} {'batch µs/joint':>14s}")
    for m in (2, 4, 7, 10, 15, 20, 30):
        model = dh_chain(m)
        s = per_sample_us(model, 3, None, rep)
        b = per_sample_us(model, 3, big // 2, rep)
        print(f"{m:6d} {s:10.2f} {b:9.2f} {b / m:14.3f}")

    print(
        "\nfield_bounds over the link geometry, on top of the fields "
        "(iiwa, n = 3; target <= 20 µs single)"
    )
    print(f"{'orders':12s} {'single µs':>10s} {'batch µs':>9s}")
    hb.prepare_geometry(iiwa)  # the one-off geometry set-up outside the timing
    q, d = states(iiwa, 3, None)
    qb, db = states(iiwa, 3, big)
    f, fb = iiwa.motion_fields(q, d), iiwa.motion_fields(qb, db)
    for label, orders in (("all (1..3)", None), ("[3]", [3])):
        iiwa.field_bounds(f, orders=orders)
        s = min(
            timeit.repeat(
                lambda: iiwa.field_bounds(f, orders=orders), number=300, repeat=rep, timer=TIMER
            )
        )
        b = min(
            timeit.repeat(
                lambda: iiwa.field_bounds(fb, orders=orders),
                number=1,
                repeat=max(3, rep // 2),
                timer=TIMER,
            )
        )
        print(f"{label:12s} {s / 300 * 1e6:10.2f} {b / big * 1e6:9.2f}")


if __name__ == "__main__":
    main()
