"""Bad input to the core: broken or hostile URDFs and wrong arrays raise ValueError naming the
problem."""

import math
import time
from pathlib import Path

import numpy as np
import pytest

from hyperkin_ros.kinematics import KinematicModel

HERE = Path(__file__).parent / "urdf"
IIWA = Path(__file__).parent.parent / "config" / "urdf" / "iiwa7.urdf"


def chain_urdf(joints: int, joint_xml=None) -> str:
    links = "".join(f'<link name="l{i}"/>' for i in range(joints + 1))
    body = "".join(
        joint_xml(i)
        if joint_xml
        else f'<joint name="j{i}" type="revolute"><parent link="l{i}"/><child link="l{i + 1}"/>'
        f'<origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>'
        f'<limit lower="-1" upper="1" effort="1" velocity="1"/></joint>'
        for i in range(joints)
    )
    return f'<robot name="chain">{links}{body}</robot>'


@pytest.mark.parametrize(
    "name, message",
    [
        ("broken_missing_parent.urdf", "missing parent link"),
        ("broken_cycle.urdf", "cycle"),
        ("broken_floating.urdf", "type 'floating'"),
        ("broken_xxe.urdf", "entit"),
        ("broken_not_xml.urdf", "not well-formed XML"),
    ],
)
def test_broken_urdf_files(name, message):
    with pytest.raises(ValueError, match=message):
        KinematicModel.from_urdf(HERE / name)


def test_external_entity_is_never_read(tmp_path):
    secret = tmp_path / "secret.txt"
    secret.write_text("TOPSECRET")
    xml = (
        f'<?xml version="1.0"?><!DOCTYPE robot [<!ENTITY x SYSTEM "file://{secret}">]>'
        '<robot name="r"><link name="&x;"/></robot>'
    )
    with pytest.raises(ValueError) as err:
        KinematicModel.from_urdf(xml)
    assert "TOPSECRET" not in str(err.value)


def test_billion_laughs_refused_fast():
    lol = (
        '<!DOCTYPE lolz [<!ENTITY lol "lol">'
        + "".join(
            f'<!ENTITY lol{i} "{("&lol%s;" % (i - 1 if i > 1 else "")) * 10}">'
            for i in range(1, 10)
        )
        + "]>"
    )
    xml = lol + '<robot name="r"><link name="&lol9;"/></robot>'
    start = time.perf_counter()
    with pytest.raises(ValueError, match="entit"):
        KinematicModel.from_urdf(xml)
    assert time.perf_counter() - start < 1.0


def test_absurd_size_fails_fast():
    xml = chain_urdf(5000)
    start = time.perf_counter()
    with pytest.raises(ValueError, match="at most 1024"):
        KinematicModel.from_urdf(xml)
    assert time.perf_counter() - start < 2.0


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda x: x.replace('<axis xyz="0 0 1"/>', '<axis xyz="0 0 0"/>', 1), "zero axis"),
        (lambda x: x.replace('xyz="0 0 0.1"', 'xyz="0 nan 0.1"', 1), "non-finite"),
        (lambda x: x.replace('xyz="0 0 0.1"', 'xyz="0 0"', 1), "expected 3 numbers"),
        (
            lambda x: x.replace('<link name="l2"/>', '<link name="l1"/>', 1),
            "duplicate link name 'l1'",
        ),
        (lambda x: x.replace('name="j1"', 'name="j0"', 1), "duplicate joint name 'j0'"),
        (
            lambda x: x.replace('<child link="l2"/>', '<child link="l1"/>', 1),
            "child of both joints",
        ),
        (
            lambda x: x.replace('<robot name="chain">', "<robo>").replace("</robot>", "</robo>"),
            "<robot>",
        ),
        (lambda x: x.replace('type="revolute"', 'type="planar"', 1), "type 'planar'"),
        (
            lambda x: x.replace('<child link="l3"/>', '<child link="nowhere"/>', 1),
            "missing child link 'nowhere'",
        ),
    ],
)
def test_malformed_urdf_strings(mutate, message):
    with pytest.raises(ValueError, match=message):
        KinematicModel.from_urdf(mutate(chain_urdf(3)))


def test_mimic_of_unknown_joint():
    xml = chain_urdf(2).replace(
        '<axis xyz="0 0 1"/>', '<axis xyz="0 0 1"/><mimic joint="ghost"/>', 1
    )
    with pytest.raises(ValueError, match="mimics unknown joint 'ghost'"):
        KinematicModel.from_urdf(xml)


def test_missing_file_and_wrong_type():
    with pytest.raises(ValueError, match="not found"):
        KinematicModel.from_urdf("/nonexistent/robot.urdf")
    with pytest.raises(ValueError, match="path or an XML string"):
        KinematicModel.from_urdf(42)


@pytest.fixture(scope="module")
def iiwa():
    return KinematicModel.from_urdf(IIWA)


def test_wrong_lengths_are_not_broadcast(iiwa):
    with pytest.raises(ValueError, match=r"q must have shape \(7,\)"):
        iiwa.motion_fields(np.zeros(6), np.zeros((3, 6)))
    with pytest.raises(ValueError, match="derivatives must have shape"):
        iiwa.motion_fields(np.zeros(7), np.zeros((3, 6)))
    with pytest.raises(ValueError, match="derivatives must have shape"):
        iiwa.motion_fields(np.zeros(7), np.zeros(7))  # a 1-D row is not silently order 1
    with pytest.raises(ValueError, match="derivatives must have shape"):
        iiwa.motion_fields(np.zeros((4, 7)), np.zeros((5, 3, 7)))  # batch sizes differ


def test_order_below_one(iiwa):
    with pytest.raises(ValueError, match="order n = 0"):
        iiwa.motion_fields(np.zeros(7), np.zeros((0, 7)))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_values_name_the_joint(iiwa, bad):
    q = np.zeros(7)
    q[3] = bad
    with pytest.raises(ValueError, match="q has a non-finite value.*iiwa_joint_4"):
        iiwa.motion_fields(q, np.zeros((3, 7)))
    d = np.zeros((3, 7))
    d[2, 5] = bad
    with pytest.raises(ValueError, match="derivatives has a non-finite value.*iiwa_joint_6"):
        iiwa.motion_fields(np.zeros(7), d)


def test_non_numeric_input(iiwa):
    with pytest.raises(ValueError, match="numeric"):
        iiwa.motion_fields(["a"] * 7, np.zeros((3, 7)))


def test_unknown_link_name(iiwa):
    f = iiwa.motion_fields(np.zeros(7), np.zeros((3, 7)))
    with pytest.raises(ValueError, match="unknown link 'hand'"):
        f.at("hand", np.zeros(3))
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3\)"):
        f.at("iiwa_link_7", np.zeros(2))


def test_dh_table_errors():
    with pytest.raises(ValueError, match="equal, non-zero length"):
        KinematicModel.from_dh(a=[0, 0], alpha=[0], d=[0, 0])
    with pytest.raises(ValueError, match="non-finite"):
        KinematicModel.from_dh(a=[0, np.nan], alpha=[0, 0], d=[0, 0])


def test_link_jerk_limits_node_rule_and_its_mistakes(iiwa):
    """The one per-link jerk-limit rule (node parameters, ``hyperkin analyze`` and
    ``check-trajectory``): global 0 or inf = none, per-link 0 = the global one, inf = none."""
    from hyperkin_ros.bounds import link_jerk_limits

    inf = math.inf
    names = iiwa.link_names  # iiwa_link_0 .. iiwa_link_7, iiwa_link_ee
    per = {"iiwa_link_7": 3.0, "iiwa_link_6": 0.0, "iiwa_link_5": inf, "iiwa_link_ee": 0}
    expect = [20.0] * 5 + [inf, 20.0, 3.0, 20.0]
    assert link_jerk_limits(iiwa, 20.0, per).tolist() == expect
    assert link_jerk_limits(names, 20.0, per).tolist() == expect  # names instead of a model
    for none in (0.0, inf, "0"):  # no global limit
        assert link_jerk_limits(iiwa, none, per).tolist() == [inf] * 5 + [inf, inf, 3.0, inf]
    assert link_jerk_limits(["iiwa_link_7"], 5).tolist() == [5.0]  # per_link optional
    with pytest.raises(ValueError, match=r"jerk limits for links \['hand'\] not in the robot"):
        link_jerk_limits(iiwa, 1.0, {"hand": 2.0})
    with pytest.raises(ValueError, match="jerk limit of link 'iiwa_link_7' must be >= 0"):
        link_jerk_limits(iiwa, 1.0, {"iiwa_link_7": -1.0})
    with pytest.raises(ValueError, match="jerk limit of link 'iiwa_link_7' must be >= 0"):
        link_jerk_limits(iiwa, 1.0, {"iiwa_link_7": math.nan})
    with pytest.raises(ValueError, match="jerk limit must be a number, got 'x'"):
        link_jerk_limits(iiwa, "x")
