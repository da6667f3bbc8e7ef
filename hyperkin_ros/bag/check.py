"""``check-trajectory``: per-link jerk bounds along a JointTrajectory sampled like
joint_trajectory_controller."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .msgtypes import TRAJECTORY_TYPE
from .reading import iter_raw, joint_connection, open_reader


@dataclass
class TrajectoryCheck:
    """Jerk bounds along a sampled trajectory: ``t`` (N,) s from its start, ``max_jerk`` /
    ``exceeded`` (N, L), ``limit`` (L,) m/s³ (inf: none), ``ranges``: link -> [(t0, t1, peak)] over
    the limit."""

    kind: str
    t: np.ndarray
    link_names: tuple
    max_jerk: np.ndarray
    limit: np.ndarray
    exceeded: np.ndarray
    ranges: dict = field(default_factory=dict)
    ignored_joints: tuple = ()

    @property
    def any_exceeded(self) -> bool:
        return bool(self.exceeded.any())


def trajectory_from_bag(path, topic, index):
    """The ``index``-th JointTrajectory of ``topic`` in the bag ``path``."""
    from ..trajectory import from_mapping
    from .msgtypes import typestore

    if index < 0:
        raise ValueError(f"--index must be >= 0, got {index}")
    reader = open_reader(path)
    try:
        conns = joint_connection(reader, topic, (TRAJECTORY_TYPE,))
        ts = typestore()
        for k, (t, raw) in enumerate(iter_raw(reader, conns, path)):
            if k != index:
                continue
            try:
                msg = ts.deserialize_cdr(raw, conns[0].msgtype)
            except Exception as exc:
                raise ValueError(
                    f"cannot decode message {index} of {conns[0].topic}: {exc}"
                ) from None
            pts = [
                {
                    "positions": list(p.positions),
                    "velocities": list(p.velocities),
                    "accelerations": list(p.accelerations),
                    "time_from_start": {
                        "sec": p.time_from_start.sec,
                        "nanosec": p.time_from_start.nanosec,
                    },
                }
                for p in msg.points
            ]
            return from_mapping({"joint_names": list(msg.joint_names), "points": pts})
        raise ValueError(f"topic {conns[0].topic} has no message {index}")
    finally:
        reader.close()


def _ranges(t, jerk, exceeded, names) -> dict:
    ranges = {}
    for i, name in enumerate(names):
        dd = np.diff(np.r_[0, exceeded[:, i].astype(np.int8), 0])
        starts, ends = np.flatnonzero(dd == 1), np.flatnonzero(dd == -1)
        if len(starts):
            ranges[name] = [
                (float(t[a]), float(t[b - 1]), float(jerk[a:b, i].max()))
                for a, b in zip(starts, ends)
            ]
    return ranges


def check_trajectory(
    traj,
    *,
    urdf=None,
    rate=1000.0,
    order=3,
    jerk_limit=0.0,
    link_jerk=None,
    links=None,
    chunk=20000,
) -> TrajectoryCheck:
    """Sample ``traj`` at ``rate`` Hz and evaluate per-link jerk bounds and limits along it (the
    pipeline's)."""
    from ..bounds import Limits, link_jerk_limits, prepare_geometry
    from ..kinematics import KinematicModel
    from ..pipeline import Workspace, link_outputs
    from ..resources import bundled_urdf
    from ..trajectory import kind, sample

    if not 3 <= order <= 32:
        raise ValueError(f"--order must be between 3 (jerk) and 32, got {order}")
    if not (rate > 0 and math.isfinite(rate)):
        raise ValueError(f"--rate must be > 0 Hz, got {rate}")
    model = KinematicModel.from_urdf(urdf or bundled_urdf())
    pos = {n: i for i, n in enumerate(traj.joint_names)}
    missing = [j for j in model.joint_names if j not in pos]
    if missing:
        raise ValueError(f"the trajectory does not command URDF joints {missing}")
    cols = np.array([pos[j] for j in model.joint_names])
    ignored = tuple(n for n in traj.joint_names if n not in set(model.joint_names))
    names = tuple(links) if links else model.link_names[1:]
    bad = [x for x in names if x not in model.link_names]
    if bad:
        raise ValueError(f"links {bad} are not in the robot model")
    per_link = link_jerk_limits(model, jerk_limit, link_jerk)
    limit = per_link[[model.link_names.index(n) for n in names]]
    t, q, d = sample(traj, rate, order)
    ws = Workspace(
        model,
        order,
        names,
        Limits(link_jerk={n: v for n, v in zip(names, limit) if math.isfinite(v)}),
        geometry=prepare_geometry(model, missing_mesh="warn"),
    )
    jerk = np.empty((len(t), len(names)))
    exceeded = np.empty((len(t), len(names)), bool)
    for s in range(0, len(t), chunk):
        out = link_outputs(ws, q[s : s + chunk][:, cols], d[s : s + chunk][:, :, cols])
        jerk[s : s + chunk], exceeded[s : s + chunk] = out.max_jerk, out.exceeded
    return TrajectoryCheck(
        kind(traj), t, names, jerk, limit, exceeded, _ranges(t, jerk, exceeded, names), ignored
    )
