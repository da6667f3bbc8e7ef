"""JointTrajectory interpolation like joint_trajectory_controller, and
``hyperkin check-trajectory``."""

import json

import numpy as np
import pytest

from hyperkin_ros.bag.check import check_trajectory
from hyperkin_ros.cli import main
from hyperkin_ros.trajectory import evaluate, from_mapping, kind, sample

NAMES = [f"iiwa_joint_{i}" for i in range(1, 8)]


def poly(coef, t, r):
    """r-th derivative of sum c_k t^k (coef (K, J))."""
    out = np.zeros((len(t), coef.shape[1]))
    for k in range(r, len(coef)):
        f = np.prod(np.arange(k - r + 1, k + 1)) if r else 1
        out += f * np.outer(t ** (k - r), coef[k])
    return out


def points_from_poly(coef, times, with_v, with_a):
    pts = []
    for tt in times:
        t = np.array([tt])
        p = {
            "positions": poly(coef, t, 0)[0].tolist(),
            "time_from_start": {"sec": int(tt), "nanosec": int(round((tt % 1) * 1e9))},
        }
        if with_v:
            p["velocities"] = poly(coef, t, 1)[0].tolist()
        if with_a:
            p["accelerations"] = poly(coef, t, 2)[0].tolist()
        pts.append(p)
    return {"joint_names": NAMES, "points": pts}


@pytest.mark.parametrize(
    "degree, with_v, with_a, expect",
    [(1, False, False, "linear"), (3, True, False, "cubic"), (5, True, True, "quintic")],
)
def test_splines_reproduce_polynomials_of_their_degree(degree, with_v, with_a, expect):
    rng = np.random.default_rng(degree)
    coef = rng.normal(size=(degree + 1, 7)) * 0.3
    traj = from_mapping(points_from_poly(coef, [0.0, 0.7, 1.5, 2.25], with_v, with_a))
    assert kind(traj) == expect
    t = np.linspace(0, 2.25, 301)
    q, d = evaluate(traj, t, order=5)
    np.testing.assert_allclose(q, poly(coef, t, 0), atol=1e-10)
    for r in range(1, 6):
        np.testing.assert_allclose(d[:, r - 1], poly(coef, t, r), atol=1e-8)


def test_knot_continuity_and_hold():
    rng = np.random.default_rng(7)
    pts = [
        {
            "positions": rng.normal(size=7).tolist(),
            "velocities": rng.normal(size=7).tolist(),
            "accelerations": rng.normal(size=7).tolist(),
            "time_from_start": float(i),
        }
        for i in range(4)
    ]
    traj = from_mapping({"joint_names": NAMES, "points": pts})
    for i, p in enumerate(pts):
        for tt in (i - 1e-9, i + 1e-9):
            if 0 <= tt <= 3:
                q, d = evaluate(traj, [tt], 2)
                np.testing.assert_allclose(q[0], p["positions"], atol=1e-7)
                np.testing.assert_allclose(d[0, 0], p["velocities"], atol=1e-6)
                np.testing.assert_allclose(d[0, 1], p["accelerations"], atol=1e-5)
    q, d = evaluate(traj, [-1.0, 4.0], 3)  # held outside the points
    np.testing.assert_allclose(q, [pts[0]["positions"], pts[-1]["positions"]])
    assert not d.any()
    t, q, d = sample(traj, 100.0, 3)
    assert len(t) == 301 and t[-1] == pytest.approx(3.0)


@pytest.mark.parametrize(
    "doc, message",
    [
        ({"joint_names": NAMES, "points": [{"positions": [0] * 6}]}, "positions has 6 values"),
        (
            {
                "joint_names": NAMES,
                "points": [
                    {"positions": [0] * 7, "time_from_start": 1.0},
                    {"positions": [0] * 7, "time_from_start": 1.0},
                ],
            },
            "increase strictly",
        ),
        ({"joint_names": [], "points": []}, "joint_names"),
    ],
)
def test_bad_trajectories(doc, message):
    with pytest.raises(ValueError, match=message):
        from_mapping(doc)


def constructed_violation():
    """Slow quintic motion everywhere except a fast, short swing of joint 4 between 2.0
    and 2.4 s."""
    times = [0.0, 1.0, 2.0, 2.4, 3.4, 4.4]
    q4 = [0.0, 0.05, 0.1, 0.9, 0.95, 1.0]
    pts = []
    for t, x in zip(times, q4):
        q = [0.0, 0.3, 0.0, x, 0.0, 0.3, 0.0]
        pts.append(
            {
                "positions": q,
                "velocities": [0.0] * 7,
                "accelerations": [0.0] * 7,
                "time_from_start": t,
            }
        )
    return {
        "joint_names": NAMES + ["gripper"],
        "points": [
            dict(
                p, positions=p["positions"] + [0.0], velocities=[0.0] * 8, accelerations=[0.0] * 8
            )
            for p in pts
        ],
    }


def test_check_trajectory_flags_the_violation_at_the_right_time(tmp_path, capsys):
    traj = from_mapping(constructed_violation())
    free = check_trajectory(traj, rate=500.0)
    link = free.link_names.index("iiwa_link_7")
    fast = (free.t >= 2.0) & (free.t < 2.4)  # the fast segment [2.0, 2.4)
    slow_peak, fast_peak = free.max_jerk[~fast, link].max(), free.max_jerk[fast, link].max()
    assert fast_peak > 10 * slow_peak
    limit = 0.5 * (slow_peak + fast_peak) / 2
    res = check_trajectory(traj, rate=500.0, jerk_limit=limit)
    assert res.any_exceeded and res.ignored_joints == ("gripper",)
    for name, ranges in res.ranges.items():
        for a, b, peak in ranges:
            assert 2.0 <= a <= b < 2.4 and peak > limit
    assert "iiwa_link_7" in res.ranges
    # the same through the CLI, from YAML and JSON files: exit 1 and the time range printed
    import yaml

    for suffix, dump in ((".yaml", yaml.safe_dump), (".json", json.dumps)):
        f = tmp_path / f"traj{suffix}"
        f.write_text(dump(constructed_violation()))
        assert main(["check-trajectory", str(f), "--rate", "500", "--jerk-limit", str(limit)]) == 1
        out = capsys.readouterr().out
        assert "quintic interpolation" in out and "iiwa_link_7" in out
        a, b, _ = res.ranges["iiwa_link_7"][0]
        assert f"{a:.3f}-{b:.3f} s" in out
    assert (
        main(["check-trajectory", str(f), "--rate", "500", "--jerk-limit", str(10 * fast_peak)])
        == 0
    )
    assert "within limits" in capsys.readouterr().out


def test_check_trajectory_mistakes_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("joint_names: [a, b]\npoints: [{positions: [0, 0]}]\n")
    broken = tmp_path / "broken.yaml"
    broken.write_text("joint_names: [a\n")
    for argv, msg in (
        ([str(bad)], "does not command URDF joints"),
        ([str(broken)], "cannot parse"),
        ([str(tmp_path / "none.yaml")], "does not exist"),
        ([str(bad), "--rate", "0"], "rate"),
    ):
        code = main(["check-trajectory"] + argv)
        err = capsys.readouterr().err
        assert code == 2 and msg in err and "Traceback" not in err, (argv, err)


def test_check_trajectory_from_a_bag(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer

    from hyperkin_ros.bag import typestore
    from hyperkin_ros.bag.check import trajectory_from_bag

    ts = typestore()
    JT, JTP = (
        ts.types["trajectory_msgs/msg/JointTrajectory"],
        ts.types["trajectory_msgs/msg/JointTrajectoryPoint"],
    )
    Dur, H, T = (
        ts.types["builtin_interfaces/msg/Duration"],
        ts.types["std_msgs/msg/Header"],
        ts.types["builtin_interfaces/msg/Time"],
    )
    doc = constructed_violation()
    msg = JT(
        header=H(stamp=T(sec=0, nanosec=0), frame_id=""),
        joint_names=doc["joint_names"],
        points=[
            JTP(
                positions=np.array(p["positions"], float),
                velocities=np.array(p["velocities"], float),
                accelerations=np.array(p["accelerations"], float),
                effort=np.zeros(0),
                time_from_start=Dur(
                    sec=int(p["time_from_start"]),
                    nanosec=int(round((p["time_from_start"] % 1) * 1e9)),
                ),
            )
            for p in doc["points"]
        ],
    )
    with Writer(tmp_path / "tb", version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
        c = w.add_connection("/arm_controller/joint_trajectory", JT.__msgtype__, typestore=ts)
        w.write(c, 1, ts.serialize_cdr(msg, JT.__msgtype__))
    traj = trajectory_from_bag(tmp_path / "tb", None, 0)
    ref = from_mapping(doc)
    np.testing.assert_allclose(traj.times, ref.times, atol=1e-9)
    np.testing.assert_array_equal(traj.positions, ref.positions)
    assert main(["check-trajectory", str(tmp_path / "tb"), "--rate", "200"]) == 0
