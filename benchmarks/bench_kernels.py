"""Benchmark: the compute kernels (POE ``batch_kernel``, per-link ``link_pass``) old vs new, side
by side in one process, on the batches of the 600 000-sample JointJet benchmark bag.

The samples are ``bench_bag.py --kind jet``'s (iiwa, 1 kHz multisine q, q̇, q̈, q⃛), in batches of
``--batch`` samples spread over the 600 s.  The old kernels are the modules of another checkout
(``--old``: a ``git worktree add /tmp/x <commit>``) loaded under other names; old and new run
alternately, ``--rounds`` times; per sample: the thread's CPU time and wall time, medians, and
new/old ratios.  Outputs are compared first (bit-identical, else the largest relative
difference is printed).

    python benchmarks/bench_kernels.py [--old /tmp/c1_old] [--batch 20000] [--rounds 7]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import shutil
import sys
import tempfile
import time

import numpy as np

from hyperkin_ros import _link_kernel, _poe_kernel, pipeline
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf


def load_old(root: str, name: str):
    """Module ``hyperkin_ros.<name>`` of the checkout ``root``, as ``hyperkin_ros._old<name>``,
    from a copy in a temporary directory (numba's cache of the copy stays there: a cache written
    under the other module name would break the checkout's own imports)."""
    path = os.path.join(tempfile.mkdtemp(prefix="bench_kernels_"), name + ".py")
    shutil.copy(os.path.join(root, "hyperkin_ros", name + ".py"), path)
    spec = importlib.util.spec_from_file_location(f"hyperkin_ros._old{name}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def jet_samples(model, count: int, seconds: float = 600.0, rate: int = 1000, seed: int = 0):
    """q (count, 7), d (count, 3, 7): bench_bag.py's multisine at ``count`` consecutive samples
    starting at a random time of the ``seconds`` recording."""
    start = np.random.default_rng(seed).integers(0, int(seconds * rate) - count)
    s = ((start + np.arange(count)) / rate)[:, None]
    amp, w, ph = np.linspace(0.3, 0.6, 7), np.linspace(1.0, 2.2, 7), np.arange(7) * 0.3
    rows = [amp * w**j * np.sin(w * s + ph + j * np.pi / 2) for j in range(4)]
    return np.ascontiguousarray(rows[0]), np.ascontiguousarray(np.stack(rows[1:], axis=1))


def timed(fn, *args):
    c0, w0 = time.thread_time(), time.perf_counter()
    fn(*args)
    return time.thread_time() - c0, time.perf_counter() - w0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--old", default="/tmp/c1_old", help="checkout holding the old kernels")
    ap.add_argument("--batch", type=int, default=20000)
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args(argv)
    old_link = load_old(args.old, "_link_kernel")
    old_poe = load_old(args.old, "_poe_kernel")
    model = KinematicModel.from_urdf(bundled_urdf())
    ws = pipeline.Workspace(model, 3, jerk_limits=30.0)
    q, d = jet_samples(model, args.batch)
    fields = model.motion_fields(q, d)
    ints, floats = model._kernel_args
    bufs = {"old": ws.buffers(args.batch), "new": ws.buffers(args.batch)}
    packs = {"old": old_link.pack(ws.geometry), "new": _link_kernel.pack(ws.geometry)}
    passes = {"old": old_link.link_pass, "new": _link_kernel.link_pass}
    lp = {k: ws.pass_args(fields, bufs[k], packs[k]) for k in bufs}
    poe_out = {k: [np.empty_like(x) for x in (fields.phi, fields.a, fields.pose)] for k in bufs}
    poes = {"old": old_poe.batch_kernel, "new": _poe_kernel.batch_kernel}
    for k, fn in passes.items():  # compile, check
        fn(*lp[k])
    for k, fn in poes.items():
        assert fn(q, d, ints, floats, *poe_out[k]) == 0
    for key in bufs["old"]:
        for k in [x for x in bufs if x != "old"]:
            x, y = bufs["old"][key], bufs[k][key]
            same = np.array_equal(x, y)
            if not same and x.dtype == float:
                rel = np.nanmax(np.abs(x - y) / np.maximum(np.abs(x), 1e-300))
                print(f"link_pass {k} {key}: NOT bit-identical, max relative difference {rel:.3g}")
            elif not same:
                print(f"link_pass {k} {key}: NOT equal")
    for i, name in enumerate(("phi", "a", "pose")):
        for k in [x for x in poe_out if x != "old"]:
            x, y = poe_out["old"][i], poe_out[k][i]
            if not np.array_equal(x, y):
                rel = np.max(np.abs(x - y) / np.maximum(np.abs(x), 1e-300))
                print(f"batch_kernel {k} {name}: max relative difference {rel:.3g}")
    print(f"outputs compared ({args.batch} samples); load: {os.getloadavg()}")
    runs = {}
    for _ in range(args.rounds):
        for k, fn in passes.items():
            runs.setdefault(("link_pass", k), []).append(timed(fn, *lp[k]))
        for k, fn in poes.items():
            runs.setdefault(("batch_kernel", k), []).append(
                timed(fn, q, d, ints, floats, *poe_out[k])
            )
    med = {k: np.median(np.array(v), axis=0) * 1e6 / args.batch for k, v in runs.items()}
    print(
        f"{'kernel':14} {'variant':6} {'CPU us/sample':>14} {'wall us/sample':>15} "
        f"{'old/this CPU':>13} {'old/this wall':>14}"
    )
    for (kern, var), (cpu, wall) in med.items():
        oc, ow = med[(kern, "old")]
        print(f"{kern:14} {var:6} {cpu:14.3f} {wall:15.3f} {oc / cpu:13.2f} {ow / wall:14.2f}")
    print(f"load after: {os.getloadavg()} (CPU = this thread's)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
