"""``trajectory_msgs/JointTrajectory`` sampled like ros2_control's joint_trajectory_controller
(numpy only).

Between consecutive points the controller's spline interpolator uses, per
segment, depending on what both points carry:

* positions only: **linear** (velocity constant per segment, higher derivatives 0);
* positions + velocities: **cubic** Hermite (position and velocity continuous);
* positions + velocities + accelerations: **quintic** (continuous to the acceleration).

Before the first point the state is held at the first point (the controller
would interpolate from the robot's current state, which an offline check does
not know; give a first point at ``time_from_start = 0`` to make it explicit);
after the last point it is held.  :func:`sample` evaluates q and its
derivatives up to order n analytically at a chosen rate.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from math import factorial
from pathlib import Path

import numpy as np

__all__ = ["Trajectory", "load_trajectory", "from_mapping", "sample"]


@dataclass
class Trajectory:
    joint_names: tuple[str, ...]
    times: np.ndarray  # (P,) s, strictly increasing
    positions: np.ndarray  # (P, J)
    velocities: np.ndarray | None  # (P, J) or None where not given by every point
    accelerations: np.ndarray | None


def _duration(v, where: str) -> float:
    t = math.nan
    if isinstance(v, (int, float)):
        t = float(v)
    elif isinstance(v, dict):
        try:
            t = float(v.get("sec", 0)) + float(v.get("nanosec", v.get("nsec", 0))) * 1e-9
        except (TypeError, ValueError):
            pass
    if math.isfinite(t):
        return t
    raise ValueError(
        f"{where}: time_from_start must be finite seconds or {{sec, nanosec}}, got {v!r}"
    )


def from_mapping(d) -> Trajectory:
    """A trajectory from a dict shaped like the message (``ros2 topic echo`` YAML, JSON)."""
    if not isinstance(d, dict):
        raise ValueError("a JointTrajectory must be a mapping with joint_names and points")
    if "trajectory" in d and "points" not in d:  # e.g. a FollowJointTrajectory goal
        d = d["trajectory"]
    names = d.get("joint_names")
    points = d.get("points")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise ValueError("joint_names must be a non-empty list of strings")
    if len(set(names)) != len(names):
        raise ValueError("joint_names has duplicates")
    if not isinstance(points, list) or len(points) < 1:
        raise ValueError("points must be a non-empty list")
    j = len(names)
    times, pos, vel, acc = [], [], [], []
    for i, p in enumerate(points):
        where = f"point {i}"
        if not isinstance(p, dict):
            raise ValueError(f"{where} is not a mapping")
        times.append(_duration(p.get("time_from_start", 0.0), where))
        rows = []
        for key in ("positions", "velocities", "accelerations"):
            v = p.get(key) or []
            try:
                v = np.asarray(v, dtype=float).reshape(-1)
            except (TypeError, ValueError):
                raise ValueError(f"{where}: {key} must be numbers") from None
            if v.size not in (0, j):
                raise ValueError(f"{where}: {key} has {v.size} values for {j} joint names")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"{where}: {key} has non-finite values")
            rows.append(v)
        if rows[0].size != j:
            raise ValueError(f"{where}: positions are required ({j} values)")
        if rows[2].size and not rows[1].size:
            raise ValueError(f"{where}: accelerations without velocities are not supported")
        pos.append(rows[0])
        vel.append(rows[1])
        acc.append(rows[2])
    t = np.asarray(times)
    if np.any(np.diff(t) <= 0):
        k = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
        raise ValueError(f"time_from_start must increase strictly (point {k} at {t[k]} s)")
    if t[0] < 0:
        raise ValueError("time_from_start must be >= 0")
    has_v = all(v.size for v in vel)
    has_a = has_v and all(a.size for a in acc)
    return Trajectory(
        tuple(names),
        t,
        np.array(pos),
        np.array(vel) if has_v else None,
        np.array(acc) if has_a else None,
    )


def load_trajectory(path) -> Trajectory:
    """From a YAML or JSON file (the message as a mapping)."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"trajectory file {str(path)!r} does not exist")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read trajectory file {str(path)!r}: {exc}") from None
    try:
        if p.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as exc:  # yaml/json syntax errors
        raise ValueError(f"cannot parse {str(path)!r}: {str(exc).splitlines()[0]}") from None
    try:
        return from_mapping(data)
    except ValueError as exc:
        raise ValueError(f"{str(path)!r}: {exc}") from None


def _coefficients(T, p0, p1, v0=None, v1=None, a0=None, a1=None) -> np.ndarray:
    """Polynomial coefficients c_0..c_5 (ascending, in local time) of one segment: (6, J)."""
    j = p0.shape[0]
    c = np.zeros((6, j))
    c[0] = p0
    if v0 is None:  # linear
        c[1] = (p1 - p0) / T
        return c
    if a0 is None:  # cubic (as the controller's spline)
        c[1] = v0
        c[2] = (-3.0 * p0 + 3.0 * p1 - 2.0 * T * v0 - T * v1) / T**2
        c[3] = (2.0 * p0 - 2.0 * p1 + T * v0 + T * v1) / T**3
        return c
    c[1], c[2] = v0, 0.5 * a0  # quintic
    T2, T3, T4, T5 = T**2, T**3, T**4, T**5
    c[3] = (-20.0 * p0 + 20.0 * p1 - 3.0 * a0 * T2 + a1 * T2 - 12.0 * v0 * T - 8.0 * v1 * T) / (
        2.0 * T3
    )
    c[4] = (
        30.0 * p0 - 30.0 * p1 + 3.0 * a0 * T2 - 2.0 * a1 * T2 + 16.0 * v0 * T + 14.0 * v1 * T
    ) / (2.0 * T4)
    c[5] = (-12.0 * p0 + 12.0 * p1 - a0 * T2 + a1 * T2 - 6.0 * v0 * T - 6.0 * v1 * T) / (2.0 * T5)
    return c


def segments(traj: Trajectory) -> np.ndarray:
    """Coefficients of every segment: (P-1, 6, J)."""
    P = len(traj.times)
    out = np.zeros((max(P - 1, 0), 6, len(traj.joint_names)))
    for i in range(P - 1):
        T = traj.times[i + 1] - traj.times[i]
        v = (
            (None, None)
            if traj.velocities is None
            else (traj.velocities[i], traj.velocities[i + 1])
        )
        a = (
            (None, None)
            if traj.accelerations is None
            else (traj.accelerations[i], traj.accelerations[i + 1])
        )
        out[i] = _coefficients(T, traj.positions[i], traj.positions[i + 1], *v, *a)
    return out


def kind(traj: Trajectory) -> str:
    return (
        "linear"
        if traj.velocities is None
        else ("cubic" if traj.accelerations is None else "quintic")
    )


def sample(
    traj: Trajectory,
    rate: float,
    order: int = 3,
    t_start: float | None = None,
    t_end: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t (N,), q (N, J), derivatives (N, order, J)) at ``rate`` Hz from the first to the last
    point."""
    if not rate > 0 or not math.isfinite(rate):
        raise ValueError(f"rate must be > 0 Hz, got {rate}")
    if order < 1:
        raise ValueError(f"order must be >= 1, got {order}")
    t0 = traj.times[0] if t_start is None else t_start
    t1 = traj.times[-1] if t_end is None else t_end
    n = int(math.floor((t1 - t0) * rate + 1e-9)) + 1
    if n > 50_000_000:
        raise ValueError(f"{n} samples: lower --rate")
    t = t0 + np.arange(n) / rate
    return (t, *evaluate(traj, t, order))


def evaluate(traj: Trajectory, t, order: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """q (N, J) and derivatives (N, order, J) at times t (s, from the trajectory start)."""
    t = np.asarray(t, dtype=float)
    J = len(traj.joint_names)
    P = len(traj.times)
    q = np.empty((len(t), J))
    d = np.zeros((len(t), order, J))
    if P == 1:
        q[:] = traj.positions[0]
        return q, d
    coef = segments(traj)
    seg = np.clip(np.searchsorted(traj.times, t, side="right") - 1, 0, P - 2)
    tau = np.clip(t - traj.times[seg], 0.0, traj.times[seg + 1] - traj.times[seg])
    before, after = t < traj.times[0], t > traj.times[-1]
    c = coef[seg]  # (N, 6, J)
    k = np.arange(6)
    for r in range(0, order + 1):
        if r > 5:
            break
        # d^r/dt^r of sum c_k tau^k = sum_{k>=r} k!/(k-r)! c_k tau^(k-r)
        w = np.array([factorial(kk) / factorial(kk - r) if kk >= r else 0.0 for kk in k])
        powers = tau[:, None] ** np.maximum(k - r, 0)  # (N, 6)
        val = np.einsum("nk,nkj->nj", powers * w, c)
        if r == 0:
            q[:] = val
        else:
            val[before | after] = 0.0  # held before the first / after the last point
            d[:, r - 1] = val
    q[before] = traj.positions[0]
    q[after] = traj.positions[-1]
    return q, d
