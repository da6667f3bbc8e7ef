"""Benchmark against Pinocchio (not a test; also a numerical cross-check of the methods).

For the iiwa 7 and a second arm (test/urdf/panda_like.urdf: 7 dof, fixed hand joints, two
prismatic fingers, mimic joints), on the same random states:

1. this project: motion_fields, all links, orders 1..3 (Φ_j, a_j, j = 1..3), single sample
   (incl. input checks) and batched (N = 10 000);
2. Pinocchio, called from Python per sample: forwardKinematics(q, v, a) +
   updateFramePlacements + getFrameVelocity + getFrameClassicalAcceleration
   (LOCAL_WORLD_ALIGNED) for every link frame (orders 1–2 only);
3. Pinocchio's jerk: computeForwardKinematicsDerivatives(q, v, a) and, per link frame,
   getFrameAccelerationDerivatives (LOCAL_WORLD_ALIGNED), contracted with q̇, q̈, q⃛;
4. a naive baseline: 5-point central finite differences of forward kinematics (Pinocchio's
   framesForwardKinematics) along q(t) = q + q̇ t + q̈ t²/2 + q⃛ t³/6.

Conversion of (3) to the jerk of the link origin.  Pinocchio's frame acceleration in
LOCAL_WORLD_ALIGNED is the spatial one, α = (α_lin, ω̇) with α_lin = a_o − ω × v_o
(a_o, v_o: classical acceleration and velocity of the origin p, world axes).  Its
LOCAL_WORLD_ALIGNED partial derivatives are those of the world spatial acceleration shifted
to the frame origin *held fixed*, so the contraction D = ∂α/∂q q̇ + ∂α/∂v q̈ + ∂α/∂a q⃛ misses
the motion of p: dα_lin/dt = D_lin + ω̇ × v_o (checked numerically below).  With
d(a_o)/dt = dα_lin/dt + d(ω × v_o)/dt:

    jerk of the origin   j_o = D_lin + 2 ω̇ × v_o + ω × a_o,     ω̈ = D_ang,

and the third-order field of this project follows as Φ_3 = R⃛Rᵀ = ω̈^ + 2ω̇^ω̂ + ω̂ω̇^ + ω̂³,
a_3 = j_o − Φ_3 p (p: origin).  The table's "max |Δ|" columns compare origin velocity,
acceleration and jerk (and Φ_3, a_3) against this project.

Timings are process CPU time (minimum over repeats); the machines are shared and noisy, so
the ratios within one run are what counts.  The first table (iiwa, n = 3, all links) times,
in interleaved rounds, Pinocchio's orders-1–2 call per sample and this project's plain
``motion_fields(q, d)`` per sample, ``motion_fields(q, d, out=data)`` with a reused
``data = model.create_data(3)`` per sample, and the batched call (N samples at once), and
prints each one's median and minimum per sample and its ratio to Pinocchio's (targets of
issue 12: plain <= 1.0, out= <= 0.8, batched <= 1.0 µs per sample).

    scripts/env.sh python benchmarks/bench_compare.py [--quick]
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

import hyperkin_ros.kinematics as kin  # noqa: E402
from hyperkin_ros.kinematics import FIXED, KinematicModel  # noqa: E402

ROBOTS = {
    "iiwa7": ROOT / "config" / "urdf" / "iiwa7.urdf",
    "panda_like": ROOT / "test" / "urdf" / "panda_like.urdf",
}
TIMER = time.process_time


def _skew(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


class PinRobot:
    """Pinocchio model of the same URDF, with the state mapped from this project's joint layout."""

    def __init__(self, pin, path, model: KinematicModel):
        self.pin = pin
        self.model = pin.buildModelFromUrdf(str(path))
        self.data = self.model.createData()
        self.frames = [
            self.model.getFrameId(name, pin.FrameType.BODY) for name in model.link_names
        ]
        # Every movable URDF joint (mimic joints included: Pinocchio sees them as independent
        # joints, driven here by multiplier · q_master + offset and its derivatives).
        self.map = []
        for l in range(len(model.link_names)):
            if model.kind[l] == FIXED:
                continue
            jid = self.model.getJointId(model.link_joint_names[l])
            j = self.model.joints[jid]
            self.map.append(
                (
                    j.idx_q,
                    j.nq,
                    j.idx_v,
                    int(model.q_index[l]),
                    float(model.multiplier[l]),
                    float(model.offset[l]),
                )
            )
        self.rf = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

    def state(self, q, d):
        """(q, v, a, jerk) in Pinocchio's layout from q (dof,) and d (n ≥ 3, dof)."""
        m = self.model
        qp, vp, ap, jp = np.zeros(m.nq), np.zeros(m.nv), np.zeros(m.nv), np.zeros(m.nv)
        for iq, nq, iv, col, mult, off in self.map:
            th = mult * q[col] + off
            if nq == 2:  # continuous: (cos θ, sin θ)
                qp[iq : iq + 2] = np.cos(th), np.sin(th)
            else:
                qp[iq] = th
            vp[iv], ap[iv], jp[iv] = mult * d[0, col], mult * d[1, col], mult * d[2, col]
        return qp, vp, ap, jp

    def fields12(self, qp, vp, ap):
        """Origin velocity and classical acceleration (world axes) of every link frame."""
        pin, m, data = self.pin, self.model, self.data
        pin.forwardKinematics(m, data, qp, vp, ap)
        pin.updateFramePlacements(m, data)
        out = []
        for f in self.frames:
            out.append(
                (
                    pin.getFrameVelocity(m, data, f, self.rf),
                    pin.getFrameClassicalAcceleration(m, data, f, self.rf),
                )
            )
        return out

    def jerk(self, qp, vp, ap, jp):
        """Per frame: origin v_o, a_o, jerk j_o, ω, ω̇, ω̈ from the acceleration derivatives."""
        pin, m, data = self.pin, self.model, self.data
        pin.computeForwardKinematicsDerivatives(m, data, qp, vp, ap)
        pin.updateFramePlacements(m, data)
        out = []
        for f in self.frames:
            v = pin.getFrameVelocity(m, data, f, self.rf)
            acc = pin.getFrameClassicalAcceleration(m, data, f, self.rf)
            _, da_dq, da_dv, da_da = pin.getFrameAccelerationDerivatives(m, data, f, self.rf)
            dalpha = da_dq @ vp + da_dv @ ap + da_da @ jp
            w, wd = v.angular, acc.angular
            j_o = dalpha[:3] + 2 * np.cross(wd, v.linear) + np.cross(w, acc.linear)
            out.append((v.linear, acc.linear, j_o, w, wd, dalpha[3:]))
        return out

    def fd_origins(self, q, d, h=2e-3):
        """Naive: origin velocity, acceleration, jerk by 5-point central differences of FK."""
        pin, m, data = self.pin, self.model, self.data
        pts = []
        for k in (-2, -1, 0, 1, 2):
            t = k * h
            qt = q + d[0] * t + d[1] * t * t / 2 + d[2] * t**3 / 6
            pin.framesForwardKinematics(m, data, self.state(qt, d)[0])
            pts.append(np.array([data.oMf[f].translation for f in self.frames]))
        pm2, pm1, p0, p1, p2 = pts
        vel = (pm2 - 8 * pm1 + 8 * p1 - p2) / (12 * h)
        acc = (-pm2 + 16 * pm1 - 30 * p0 + 16 * p1 - p2) / (12 * h * h)
        jerk = (-pm2 + 2 * pm1 - 2 * p1 + p2) / (2 * h**3)
        return vel, acc, jerk


def _kernel_module():
    """The compiled POE kernel module in use (None: the numpy path)."""
    return kin._compiled_kernel()


def _paths():
    """[(label, compiled module or None)]: the numpy path, and the numba kernel if importable."""
    fast = _kernel_module()
    return [("numpy", None)] + ([("numba", fast)] if fast is not None else [])


def ratio_rounds(model, pr, q, d, states, rounds):
    """Per-sample µs of Pinocchio (orders 1-2) and of motion_fields plain / out= / batched.

    One round times each method once, in turn (interleaved: a slow spell of the machine hits
    all of them); returns {label: [µs per sample of each round]}.  The single-sample calls loop
    over the same states as Pinocchio's, one call per state.
    """
    loops = len(states)
    singles = [(np.ascontiguousarray(q[i]), np.ascontiguousarray(d[i])) for i in range(loops)]
    mf = model.motion_fields
    data = model.create_data(d.shape[-2]) if hasattr(model, "create_data") else None
    data_b = model.create_data(d.shape[-2], batch=len(q)) if data is not None else None

    def pin12():
        for s in states:
            pr.fields12(*s[:3])

    def plain():
        for qi, di in singles:
            mf(qi, di)

    def reused():
        for qi, di in singles:
            mf(qi, di, out=data)

    methods = [
        ("pinocchio FK+frames+vel+classical acc", pin12, loops),
        ("motion_fields(q, d)", plain, loops),
    ]
    if data is not None:
        methods.append(("motion_fields(q, d, out=data)", reused, loops))
    methods.append((f"motion_fields batched N={len(q)}", lambda: mf(q, d), len(q)))
    if data is not None:
        methods.append(
            (f"motion_fields batched N={len(q)}, out=", lambda: mf(q, d, out=data_b), len(q))
        )
    for _label, fn, _count in methods:  # warm caches and compiled code
        fn()
    times = {label: [] for label, _fn, _count in methods}
    for _ in range(rounds):
        for label, fn, count in methods:
            t0 = TIMER()
            fn()
            times[label].append((TIMER() - t0) / count * 1e6)
    return times


def print_ratios(name, times):
    pin_label = next(iter(times))
    pin_med, pin_min = np.median(times[pin_label]), min(times[pin_label])
    print(
        f"\n{name}, n=3, all links: ratios to Pinocchio's orders-1-2 call, "
        f"{len(times[pin_label])} interleaved rounds (process CPU time)"
    )
    print(f"{'method':44s} {'median µs':>10s} {'min µs':>8s} {'/pin med':>9s} {'/pin min':>9s}")
    for label, ts in times.items():
        med, lo = np.median(ts), min(ts)
        print(f"{label:44s} {med:10.2f} {lo:8.2f} {med / pin_med:9.2f} {lo / pin_min:9.2f}")


def _time_per_call(fn, number, repeat):
    return min(timeit.repeat(fn, number=number, repeat=repeat, timer=TIMER)) / number * 1e6


def run_robot(pin, name, path, big, loops, rep, rng, ratios=False):
    model = KinematicModel.from_urdf(path)
    pr = PinRobot(pin, path, model)
    q = rng.uniform(-1.2, 1.2, (big, model.dof))
    d = rng.uniform(-1.5, 1.5, (big, 3, model.dof))
    states = [pr.state(q[i], d[i]) for i in range(loops)]

    # ---- correctness: the methods against each other on `loops` samples
    f = model.motion_fields(q[:loops], d[:loops])
    ours = f.origin()  # (N, L, 3, 3): velocity, acceleration, jerk of each link origin
    dv = da = dj = dphi3 = da3 = dfd = 0.0
    for i, (qp, vp, ap, jp) in enumerate(states):
        for l, (v_o, a_o, j_o, w, wd, wdd) in enumerate(pr.jerk(qp, vp, ap, jp)):
            dv = max(dv, np.abs(v_o - ours[i, l, 0]).max())
            da = max(da, np.abs(a_o - ours[i, l, 1]).max())
            dj = max(dj, np.abs(j_o - ours[i, l, 2]).max())
            W, Wd = _skew(w), _skew(wd)
            phi3 = _skew(wdd) + 2 * Wd @ W + W @ Wd + W @ W @ W
            a3 = j_o - phi3 @ f.pose[i, l, :3, 3]
            dphi3 = max(dphi3, np.abs(phi3 - f.phi[i, l, 2]).max())
            da3 = max(da3, np.abs(a3 - f.a[i, l, 2]).max())
        if i < 20:
            vel, acc, jerk = pr.fd_origins(q[i], d[i])
            dfd = max(
                dfd,
                np.abs(vel - ours[i, :, 0]).max(),
                np.abs(acc - ours[i, :, 1]).max(),
                np.abs(jerk - ours[i, :, 2]).max(),
            )
    # the orders-1–2 path gives the same velocity/acceleration as the derivative path
    for (v_sp, a_cl), (v_o, a_o, *_rest) in zip(pr.fields12(*states[0][:3]), pr.jerk(*states[0])):
        assert np.allclose(v_sp.linear, v_o) and np.allclose(a_cl.linear, a_o)

    # ---- interleaved ratios (default evaluation path), then each path's timings
    if ratios:
        print_ratios(name, ratio_rounds(model, pr, q, d, states, rounds=3 * rep))
    q1, d1 = q[0], d[0]
    ours_rows = []
    for label, module in _paths():
        kin._KERNEL[:] = [module]
        model.motion_fields(q[:2], d[:2])  # compile / warm caches
        ours_rows.append(
            (
                f"hyperkin [{label}] n=3, single sample",
                _time_per_call(lambda: model.motion_fields(q1, d1), 300, rep),
            )
        )
        ours_rows.append(
            (
                f"hyperkin [{label}] n=3, batched N={big}",
                _time_per_call(lambda: model.motion_fields(q, d), 1, max(3, rep // 2)) / big,
            )
        )
    kin._KERNEL.clear()  # back to the default (HYPERKIN_FAST) choice

    def pin12():
        for s in states:
            pr.fields12(*s[:3])

    def pinjerk():
        for s in states:
            pr.jerk(*s)

    def naive():
        for i in range(20):
            pr.fd_origins(q[i], d[i])

    t_pin = _time_per_call(pin12, 1, rep) / loops
    t_pinj = _time_per_call(pinjerk, 1, rep) / loops
    t_fd = _time_per_call(naive, 1, rep) / 20
    t_pin_fk = (
        _time_per_call(
            lambda: [pin.forwardKinematics(pr.model, pr.data, *s[:3]) for s in states], 1, rep
        )
        / loops
    )

    print(f"\n{name}: dof={model.dof}, links={len(model.link_names)}, pinocchio {pin.__version__}")
    print(f"{'method':58s} {'µs/sample':>10s} {'/ pin(1-2)':>10s}")
    rows = ours_rows + [
        ("pinocchio FK(q,v,a)+frames+vel+classical acc (orders 1-2)", t_pin),
        ("pinocchio FK(q,v,a) alone (no frame queries)", t_pin_fk),
        ("pinocchio jerk: FK derivatives + frame acc derivatives", t_pinj),
        ("naive: 5-point finite differences of FK (orders 1-3)", t_fd),
    ]
    for label, t in rows:
        print(f"{label:58s} {t:10.2f} {t / t_pin:10.2f}")
    print(
        f"max |Δ| vs hyperkin over {loops} states: velocity {dv:.2e}, acceleration {da:.2e}, "
        f"jerk {dj:.2e} (m/s^j); Φ_3 {dphi3:.2e}, a_3 {da3:.2e}; finite differences {dfd:.2e}"
    )
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller batches and fewer repeats")
    args = ap.parse_args(argv)
    try:
        import pinocchio as pin
    except ImportError:
        print("pinocchio is not installed (it is in requirements/lock.txt: run `make setup`)")
        return 1
    big = 2000 if args.quick else 10000
    loops = 100 if args.quick else 300
    rep = 3 if args.quick else 7
    rng = np.random.default_rng(2026)
    fast = _kernel_module()
    print(
        "compiled path: "
        + (f"numba {fast.numba.__version__}" if fast else "not available (numba not installed)")
    )
    print(f"numpy {np.__version__}; times are process CPU time per sample (min of {rep} repeats)")
    for name, path in ROBOTS.items():
        run_robot(pin, name, path, big, loops, rep, rng, ratios=name == "iiwa7")
    return 0


if __name__ == "__main__":
    sys.exit(main())
