"""The envelope's joint limits: the ros2_control / MoveIt joint_limits.yaml reader (defaults
from the URDF, every mistake one line naming it), the writer (round trip exact) and the
time-scaled limits."""

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from hyperkin_ros.envelope.limits import JointLimits, read_joint_limits, write_joint_limits
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf, find_file

IIWA = KinematicModel.from_urdf(bundled_urdf())

# revolute (URDF limits), continuous (no velocity in the URDF), prismatic without position
# limits, a mimic of the revolute, a fixed tool joint
MIXED_URDF = """<?xml version="1.0"?>
<robot name="mixed">
  <link name="base"/><link name="a"/><link name="b"/><link name="c"/><link name="d"/>
  <link name="tool"/>
  <joint name="rev" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>
    <limit lower="-1.5" upper="2.0" velocity="1.25" effort="1"/></joint>
  <joint name="cont" type="continuous"><parent link="a"/><child link="b"/>
    <origin xyz="0.3 0 0"/><axis xyz="0 1 0"/></joint>
  <joint name="slide" type="prismatic"><parent link="b"/><child link="c"/>
    <origin xyz="0.2 0 0"/><axis xyz="1 0 0"/>
    <limit lower="0" upper="0" velocity="0.5" effort="1"/></joint>
  <joint name="copy" type="revolute"><parent link="c"/><child link="d"/>
    <origin xyz="0.1 0 0"/><axis xyz="0 0 1"/><mimic joint="rev" multiplier="2"/>
    <limit lower="-3" upper="3" velocity="2.5" effort="1"/></joint>
  <joint name="tool_joint" type="fixed"><parent link="d"/><child link="tool"/></joint>
</robot>
"""
MIXED = KinematicModel.from_urdf(MIXED_URDF)

MIXED_YAML = """\
# MoveIt-style: scaling factors at the top level, flags, an int, a mimic joint's entry
default_velocity_scaling_factor: 0.1
default_acceleration_scaling_factor: 0.1
joint_limits:
  rev:
    has_velocity_limits: true
    max_velocity: 1
    has_acceleration_limits: true
    max_acceleration: 4.5
    has_jerk_limits: true
    max_jerk: 1e2
  cont:
    has_velocity_limits: true
    max_velocity: 3.0
    max_acceleration: 6.0
    max_jerk: 60.0
  slide:
    has_position_limits: true
    min_position: -0.25
    max_position: 0.125
    max_acceleration: 1.0
    has_deceleration_limits: true
    max_deceleration: 2.5
    max_jerk: 10.0
  copy:
    has_velocity_limits: false
    max_velocity: 0
"""


def _iiwa_yaml(entry: str = "", **per_joint) -> str:
    """A complete iiwa file: max_acceleration 5, max_jerk 50 per joint, plus ``entry`` lines
    for every joint and ``per_joint[name]`` lines for one."""
    out = ["joint_limits:"]
    for name in IIWA.joint_names:
        out += [f"  {name}:", "    max_acceleration: 5.0", "    max_jerk: 50.0"]
        out += [f"    {line}" for line in (entry + per_joint.get(name, "")).splitlines() if line]
    return "\n".join(out) + "\n"


def test_moveit_file_with_flags_ints_deceleration_and_defaults():
    lim = read_joint_limits(MIXED_YAML, MIXED)
    assert lim.joint_names == ("rev", "cont", "slide")
    # rev: URDF positions; cont: the full circle; slide: the file's range
    np.testing.assert_array_equal(lim.lower, [-1.5, -math.pi, -0.25])
    np.testing.assert_array_equal(lim.upper, [2.0, math.pi, 0.125])
    assert lim.full_circle == (False, True, False)
    np.testing.assert_array_equal(lim.velocity, [1.0, 3.0, 0.5])  # slide: the URDF's 0.5
    np.testing.assert_array_equal(lim.acceleration, [4.5, 6.0, 2.5])  # max(acc, dec)
    np.testing.assert_array_equal(lim.jerk, [100.0, 60.0, 10.0])  # 1e2 read as a number


def test_iiwa_defaults_from_the_urdf_and_ros_parameters_form():
    text = "hyperkin_node:\n  ros__parameters:\n" + "".join(
        f"    {line}\n" for line in _iiwa_yaml().splitlines()
    )
    lim = read_joint_limits(text, IIWA)
    np.testing.assert_array_equal(lim.lower, IIWA.lower)
    np.testing.assert_array_equal(lim.upper, IIWA.upper)
    np.testing.assert_array_equal(lim.velocity, IIWA.velocity_limit)
    assert lim.velocity[0] == 1.710423 and lim.upper[6] == 3.054326
    np.testing.assert_array_equal(lim.acceleration, np.full(7, 5.0))
    np.testing.assert_array_equal(lim.jerk, np.full(7, 50.0))


def test_has_flag_false_falls_back_to_the_urdf_and_narrower_ranges_are_taken():
    text = _iiwa_yaml(
        iiwa_joint_2="has_position_limits: false\nmin_position: -0.1\nmax_position: 0.1\n"
        "has_velocity_limits: false\nmax_velocity: 0.2\n",
        iiwa_joint_3="min_position: -1.0\nmax_velocity: 0.75\n",  # max_position: the URDF's
    )
    lim = read_joint_limits(text, IIWA)
    assert (lim.lower[1], lim.upper[1], lim.velocity[1]) == (-2.094395, 2.094395, 1.710423)
    assert (lim.lower[2], lim.upper[2], lim.velocity[2]) == (-1.0, 2.96706, 0.75)


def test_position_slack_rounding_accepted_beyond_refused():
    ok = read_joint_limits(_iiwa_yaml(iiwa_joint_7="max_position: 3.0543261909900767\n"), IIWA)
    assert ok.upper[6] == 3.0543261909900767
    with pytest.raises(ValueError) as exc:
        read_joint_limits(_iiwa_yaml(iiwa_joint_7="max_position: 3.0543275\n"), IIWA)
    assert str(exc.value) == (
        "joint 'iiwa_joint_7': position range [-3.054326, 3.0543275] is outside the URDF's "
        "[-3.054326, 3.054326]"
    )


def test_the_bundled_iiwa_limits_file():
    lim = read_joint_limits(find_file("config/iiwa7_joint_limits.yaml"), IIWA)
    np.testing.assert_array_equal(lim.lower, IIWA.lower)
    np.testing.assert_array_equal(lim.velocity, IIWA.velocity_limit)
    np.testing.assert_array_equal(lim.acceleration, [8.57, 8.57, 8.74, 11.36, 12.23, 15.72, 15.72])
    np.testing.assert_array_equal(lim.jerk, [85.7, 85.7, 87.4, 113.6, 122.3, 157.2, 157.2])


J1 = "joint 'iiwa_joint_1'"
ERRORS = [
    (
        "joint_limits: {}\n",
        "limits <string>: 'joint_limits' must map joint names to their limits, got nothing",
    ),
    (
        "a: [\n",
        "limits <string> is not YAML: expected the node content, but found "
        "'<stream end>' (line 2, column 1)",
    ),
    ("- 1\n- 2\n", "limits <string> is a YAML list, not a mapping with 'joint_limits:'"),
    ("robot: {a: 1}\n", "limits <string> has no 'joint_limits' mapping"),
    (
        _iiwa_yaml() + "  gripper_joint:\n    max_jerk: 1.0\n",
        "limits <string>: joint 'gripper_joint' is not in the URDF (its joints: "
        + ", ".join(IIWA.joint_names)
        + ")",
    ),
    (
        _iiwa_yaml().replace("  iiwa_joint_4:", "  not_iiwa_4:"),
        "limits <string>: joint 'not_iiwa_4' is not in the URDF (its joints: "
        + ", ".join(IIWA.joint_names)
        + ")",
    ),
    (
        "joint_limits:\n  iiwa_joint_1: {max_acceleration: 1, max_jerk: 1}\n",
        "limits <string> has no entry for joint 'iiwa_joint_2' (every joint needs "
        "max_acceleration and max_jerk)",
    ),
    (
        _iiwa_yaml().replace("max_jerk: 50.0", "has_jerk_limits: false\n    max_jerk: 50.0", 1),
        f"{J1} has no jerk limit (max_jerk; the envelope would be infinite)",
    ),
    (
        _iiwa_yaml().replace("    max_acceleration: 5.0\n", "", 1),
        f"{J1} has no acceleration limit (max_acceleration; the envelope would be infinite)",
    ),
    (
        _iiwa_yaml().replace("max_jerk: 50.0", "max_jerk: .nan", 1),
        f"{J1}: max_jerk must be finite, got nan",
    ),
    (
        _iiwa_yaml().replace("max_acceleration: 5.0", "max_acceleration: .inf", 1),
        f"{J1}: max_acceleration must be finite, got inf",
    ),
    (
        _iiwa_yaml().replace("max_jerk: 50.0", "max_jerk: -5", 1),
        f"{J1}: max_jerk must be > 0, got -5.0",
    ),
    (
        _iiwa_yaml().replace("max_acceleration: 5.0", "max_acceleration: 0", 1),
        f"{J1}: max_acceleration must be > 0, got 0.0",
    ),
    (_iiwa_yaml(iiwa_joint_1="max_velocity: 0.0\n"), f"{J1}: max_velocity must be > 0, got 0.0"),
    (
        _iiwa_yaml(iiwa_joint_1="min_position: .nan\n"),
        f"{J1}: min_position must be finite, got nan",
    ),
    (_iiwa_yaml(iiwa_joint_1="max_jerk_: 3\n"), f"{J1}: unknown key 'max_jerk_' in joint_limits"),
    (
        _iiwa_yaml(iiwa_joint_1="min_position: 1.0\nmax_position: -1.0\n"),
        f"{J1}: min_position 1.0 > max_position -1.0",
    ),
    (
        _iiwa_yaml(iiwa_joint_1="min_position: -3.5\n"),
        f"{J1}: position range [-3.5, 2.96706] is outside the URDF's [-2.96706, 2.96706]",
    ),
    (
        _iiwa_yaml().replace("max_jerk: 50.0", "max_jerk: fast", 1),
        f"{J1}: max_jerk must be a number, got 'fast'",
    ),
    (
        _iiwa_yaml().replace("max_jerk: 50.0", "max_jerk: true", 1),
        f"{J1}: max_jerk must be a number, got True",
    ),
    (
        _iiwa_yaml().replace("max_jerk: 50.0", "max_jerk: [1, 2]", 1),
        f"{J1}: max_jerk must be a number, got [1, 2]",
    ),
    (
        _iiwa_yaml(iiwa_joint_1="has_velocity_limits: yes please\n"),
        f"{J1}: has_velocity_limits must be true or false, got 'yes please'",
    ),
    (
        _iiwa_yaml(iiwa_joint_1="has_jerk_limits: true\n").replace("max_jerk: 50.0", "", 1),
        f"{J1}: has_jerk_limits is true but max_jerk is missing",
    ),
    (
        _iiwa_yaml(iiwa_joint_1="has_position_limits: true\n"),
        f"{J1}: has_position_limits is true but min_position and max_position are missing",
    ),
    (
        _iiwa_yaml().replace(
            "max_jerk: 50.0", "max_jerk: &a [&b [&c [1, 1, 1, 1, 1, 1, 1, 1, 1]]]", 1
        ),
        f"{J1}: max_jerk must be a number, got [[[...]]]",
    ),
    (_iiwa_yaml(iiwa_joint_1="7: 3\nmax_jerk_: 2\n"), f"{J1}: unknown key 7 in joint_limits"),
    (
        "joint_limits:\n  iiwa_joint_1: 5\n",
        "limits <string>: joint 'iiwa_joint_1' must map keys to values",
    ),
]


@pytest.mark.parametrize("text, message", ERRORS, ids=[m[:50] for _, m in ERRORS])
def test_every_mistake_is_one_line_naming_it(text, message):
    with pytest.raises(ValueError) as exc:
        read_joint_limits(text, IIWA)
    assert str(exc.value) == message
    assert "\n" not in str(exc.value)


def test_file_errors(tmp_path):
    cases = {
        tmp_path / "missing.yaml": f"limits file not found: '{tmp_path / 'missing.yaml'}'",
        tmp_path: f"limits path '{tmp_path}' is a directory, not a joint_limits.yaml",
    }
    (tmp_path / "empty.yaml").write_bytes(b"")
    cases[tmp_path / "empty.yaml"] = (
        f"limits '{tmp_path / 'empty.yaml'}' is empty (expected a 'joint_limits:' mapping)"
    )
    (tmp_path / "binary.yaml").write_bytes(b"\xff\xfe\x00\x01")
    for path, message in cases.items():
        with pytest.raises(ValueError) as exc:
            read_joint_limits(path, IIWA)
        assert str(exc.value) == message
    with pytest.raises(ValueError, match=r"^cannot read limits file '.*binary.yaml': 'utf-8'"):
        read_joint_limits(str(tmp_path / "binary.yaml"), IIWA)
    with pytest.raises(ValueError, match="^limits must be a path or YAML text, got int$"):
        read_joint_limits(3, IIWA)


def test_prismatic_without_position_limits_is_an_error():
    text = MIXED_YAML.replace(
        "    has_position_limits: true\n    min_position: -0.25\n    max_position: 0.125\n", ""
    )
    with pytest.raises(ValueError) as exc:
        read_joint_limits(text, MIXED)
    assert str(exc.value) == (
        "joint 'slide' (prismatic) has no position limits in the file nor the URDF "
        "(the envelope would be infinite)"
    )


def test_continuous_without_velocity_anywhere_is_an_error():
    text = MIXED_YAML.replace("    has_velocity_limits: true\n    max_velocity: 3.0\n", "")
    with pytest.raises(ValueError) as exc:
        read_joint_limits(text, MIXED)
    assert str(exc.value) == (
        "joint 'cont' has no velocity limit in the file nor the URDF (the envelope would be "
        "infinite)"
    )


def _assert_same(a: JointLimits, b: JointLimits):
    assert a.joint_names == b.joint_names
    for name in ("lower", "upper", "velocity", "acceleration", "jerk"):
        got, want = getattr(a, name), getattr(b, name)
        assert got.dtype == np.float64 and np.array_equal(got, want), name
    assert tuple(a.full_circle) == tuple(b.full_circle)


def test_write_read_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(17)
    for trial in range(5):
        u = rng.uniform(0, 1, (2, 7))
        lo = IIWA.lower + (IIWA.upper - IIWA.lower) * np.minimum(u[0], u[1]) * 0.999
        hi = IIWA.lower + (IIWA.upper - IIWA.lower) * np.maximum(u[0], u[1])
        lim = JointLimits(
            IIWA.joint_names,
            lo,
            hi,
            rng.uniform(0.1, 3, 7) / 3.0,
            10.0 ** rng.uniform(-6, 22, 7),  # exponents: 1e-05 must stay a float in YAML
            np.r_[1e-5, 1e20, 1 / 3, rng.uniform(1, 1e4, 4)],
        )
        path = tmp_path / f"l{trial}.yaml"
        write_joint_limits(lim, path, comment="made by a test\nline two")
        text = path.read_text()
        assert text.startswith("# made by a test\n# line two\njoint_limits:\n")
        # plain PyYAML (MoveIt's Python launch files) reads every number as a float
        for entry in yaml.safe_load(text)["joint_limits"].values():
            assert all(isinstance(entry[k], float) for k in entry if not k.startswith("has_"))
        _assert_same(read_joint_limits(path, IIWA), lim)
    mixed = read_joint_limits(MIXED_YAML, MIXED)
    write_joint_limits(mixed, tmp_path / "mixed.yaml")
    text = (tmp_path / "mixed.yaml").read_text()
    assert "  cont:\n    has_position_limits: false" in text  # stays continuous for ros2_control
    _assert_same(read_joint_limits(tmp_path / "mixed.yaml", MIXED), mixed)


def test_write_refuses_what_it_could_not_read_back(tmp_path):
    lim = read_joint_limits(_iiwa_yaml(), IIWA)
    bad = JointLimits(
        lim.joint_names,
        lim.lower,
        lim.upper,
        lim.velocity,
        lim.acceleration,
        np.r_[lim.jerk[:6], np.nan],
    )
    with pytest.raises(ValueError, match="^cannot write limits: jerk must be finite and > 0$"):
        write_joint_limits(bad, tmp_path / "x.yaml")
    with pytest.raises(ValueError, match="^cannot write limits file '/nonexistent/x.yaml': "):
        write_joint_limits(lim, Path("/nonexistent/x.yaml"))
    assert not (tmp_path / "x.yaml").exists()


def test_scaled_limits():
    lim = read_joint_limits(MIXED_YAML, MIXED)
    s = 0.7
    sc = lim.scaled(s)
    np.testing.assert_array_equal(sc.lower, lim.lower)
    np.testing.assert_array_equal(sc.upper, lim.upper)
    np.testing.assert_array_equal(sc.velocity, [0.7, 3.0 * 0.7, 0.5 * 0.7])
    np.testing.assert_array_equal(sc.acceleration, np.array([4.5, 6.0, 2.5]) * 0.7**2)
    np.testing.assert_array_equal(sc.jerk, np.array([100.0, 60.0, 10.0]) * 0.7**3)
    assert sc.full_circle == lim.full_circle
    np.testing.assert_array_equal(sc.derivative_bound(3), sc.jerk)
    for bad in (0.0, -1.0, math.nan, math.inf, "2"):
        with pytest.raises(ValueError, match="^time scale s must be a finite number > 0"):
            lim.scaled(bad)


def test_an_alias_bomb_is_one_short_line():
    rows = ['a: &a ["x","x","x","x","x","x","x","x","x"]']
    rows += [
        f"{c}: &{c} [" + ",".join([f"*{p}"] * 9) + "]" for p, c in zip("abcdefgh", "bcdefghi")
    ]
    text = "\n".join(rows) + "\n" + _iiwa_yaml().replace("max_jerk: 50.0", "max_jerk: *i", 1)
    with pytest.raises(ValueError) as exc:  # 9^9 strings if printed in full
        read_joint_limits(text, IIWA)
    assert str(exc.value) == (
        f"{J1}: max_jerk must be a number, got [[[...], [...], [...], [...], ...], [[...], [...], "
        "[...], [...], ...], [[...], [...], [...], [...], ...], [[...], [...], [...], [...], ...],"
        " ...]"
    )


_FOLLOWER_URDF = """<?xml version="1.0"?>
<robot name="cont_follower">
  <link name="base"/><link name="l1"/><link name="l2"/><link name="tip"/>
  <joint name="j1" type="continuous">
    <parent link="base"/><child link="l1"/><axis xyz="0 0 1"/><limit velocity="1.0" effort="1"/>
  </joint>
  <joint name="j2" type="{kind}">
    <parent link="l1"/><child link="l2"/><origin xyz="0.3 0 0"/><axis xyz="{axis}"/>
    <limit lower="-10" upper="10" velocity="1.0" effort="1"/>
    <mimic joint="j1" multiplier="{multiplier}" offset="3.141592653589793"/>
  </joint>
  <joint name="tipj" type="fixed">
    <parent link="l2"/><child link="tip"/><origin xyz="0.3 0 0"/>
  </joint>
</robot>
"""


@pytest.mark.parametrize(
    "kind, axis, multiplier, refused",
    [
        ("continuous", "0 0 1", "0.5", True),  # j2 = q/2 + π: the next turn of j1 is a new pose
        ("prismatic", "1 0 0", "1", True),  # a slide driven by the angle: no period at all
        ("continuous", "0 0 1", "-2", False),  # whole multiples keep the period 2π
        ("revolute", "0 0 1", "1", False),
    ],
)
def test_full_circle_refused_when_a_follower_breaks_its_period(
    tmp_path, kind, axis, multiplier, refused
):
    """The reviewer's counterexample (j2 mimics continuous j1 with multiplier 0.5): the tip
    speed at q1 = −2π is 38 % above an envelope taken over (−π, π]."""
    urdf = tmp_path / "follower.urdf"
    urdf.write_text(_FOLLOWER_URDF.format(kind=kind, axis=axis, multiplier=multiplier))
    model = KinematicModel.from_urdf(str(urdf))
    text = "joint_limits:\n  j1: {max_acceleration: 1.0, max_jerk: 1.0}\n"
    if not refused:
        assert read_joint_limits(text, model).full_circle == (True,)
        return
    with pytest.raises(ValueError) as exc:
        read_joint_limits(text, model)
    assert str(exc.value) == (
        "joint 'j1' has no position limits (the full circle is assumed), but joint 'j2' "
        f"follows it with multiplier {float(multiplier)!r}"
        f"{'' if kind != 'prismatic' else ' (prismatic)'}, so (−π, π] is not every "
        "configuration: give min_position and max_position"
    )
    ranged = text.replace("{", "{min_position: -6.5, max_position: 6.5, ")
    assert read_joint_limits(ranged, model).full_circle == (False,)
