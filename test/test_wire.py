"""hyperkin_ros.wire: the hand-computed CDR layouts equal what rclpy serialises, byte for byte
(outside alignment padding, which rclpy leaves uninitialised), and deserialise to the values."""

from __future__ import annotations

import numpy as np
import pytest

from hyperkin_ros import pipeline, wire
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf

rclpy_serialization = pytest.importorskip("rclpy.serialization")
msgs = pytest.importorskip("hyperkin_msgs.msg")
from hyperkin_ros import messages  # noqa: E402  (needs the ROS message packages)

IIWA = KinematicModel.from_urdf(str(bundled_urdf()))


def _same_outside_padding(layout, mine: bytes, ref: bytes) -> bool:
    a = np.frombuffer(mine, np.uint8)[: layout.size].copy()
    b = np.frombuffer(ref, np.uint8)[: layout.size].copy()  # rclpy may append unused bytes
    a[layout.padding], b[layout.padding] = 0, 0
    return len(mine) == layout.size and np.array_equal(a, b)


@pytest.mark.parametrize("order", [1, 2, 3, 5])
@pytest.mark.parametrize("links", [None, ["iiwa_link_3", "iiwa_link_1"], []])
def test_output_layouts_equal_rclpy(order, links):
    ser, de = rclpy_serialization.serialize_message, rclpy_serialization.deserialize_message
    rng = np.random.default_rng(order)
    ws = pipeline.Workspace(
        IIWA, order, links=links, jerk_limits={"jerk": 5.0, "link_jerk": {"iiwa_link_3": np.inf}}
    )
    out = pipeline.link_outputs(
        ws, rng.uniform(-1, 1, (3, IIWA.dof)), rng.uniform(-3, 3, (3, order, IIWA.dof))
    )
    out.max_jerk_sigma[...] = rng.uniform(0.1, 2.0, out.max_jerk_sigma.shape)  # distinct values
    stamps = [1, 10**9 + 5, (2**31 - 1) * 10**9 + 7]  # int32 seconds at most
    fl = wire.MotionFieldArrayLayout(ws.link_names, order, "world")
    bl = wire.JerkBoundArrayLayout(ws.link_names, "world")
    frows, brows = fl.encode(out, stamps, [True, False, True]), bl.encode(out, stamps)
    for i, (fb, bb) in enumerate(zip(fl.messages(frows), bl.messages(brows))):
        fm, bm = de(fb, msgs.MotionFieldArray), de(bb, msgs.JerkBoundArray)
        assert _same_outside_padding(fl, fb, bytes(ser(fm))) and _same_outside_padding(
            bl, bb, bytes(ser(bm))
        )
        assert (fm.header.stamp.sec, fm.header.stamp.nanosec) == divmod(stamps[i], 10**9)
        assert fm.order == order and fm.estimated == (i != 1) and fm.header.frame_id == "world"
        assert [x.link for x in fm.links] == list(ws.link_names) == [x.link for x in bm.links]
        for s, (lf, lb) in enumerate(zip(fm.links, bm.links)):
            assert np.array_equal(lf.phi, out.phi[i, s].ravel()) and np.array_equal(
                lf.a, out.a[i, s].ravel()
            )
            lin = [lf.linear_velocity, lf.linear_acceleration, lf.linear_jerk]
            for j, v in enumerate(lin):
                want = out.origin[i, s, j] if j < order else np.zeros(3)
                assert [v.x, v.y, v.z] == want.tolist()
            w, dw = lf.angular_velocity, lf.angular_acceleration
            assert [w.x, w.y, w.z] == out.angular[i, s, 0].tolist()
            assert [dw.x, dw.y, dw.z] == (
                out.angular[i, s, 1].tolist() if order >= 2 else [0.0] * 3
            )
            assert lb.max_jerk == out.max_jerk[i, s] and lb.exceeded == out.exceeded[i, s]
            assert lb.max_jerk_sigma == (out.max_jerk_sigma[i, s] if order >= 3 else 0.0)
            assert [lb.point.x, lb.point.y, lb.point.z] == out.jerk_point[i, s].tolist()
            lim = out.limit[s]
            assert lb.limit == (lim if np.isfinite(lim) else 0.0)
            assert lb.margin == (
                out.margin[i, s] if np.isfinite(out.margin[i, s]) else wire.DBL_MAX
            )
            assert (
                lb.max_speed == out.max_speed[i, s]
                and lb.max_acceleration == out.max_acceleration[i, s]
            )
        assert bm.any_exceeded == bool(out.exceeded[i].any())


@pytest.mark.parametrize("order", [1, 2, 3, 4, 6])
def test_joint_jet_layout_round_trip(order):
    ser, de = rclpy_serialization.serialize_message, rclpy_serialization.deserialize_message
    rng = np.random.default_rng(order)
    q, d = rng.normal(size=IIWA.dof), rng.normal(size=(order, IIWA.dof))
    jl = wire.JointJetLayout(IIWA.joint_names, order, frame_id="base")
    raw = jl.encode(1_234_567_890_123, q, d, seq=42)
    ref = messages.joint_jet(IIWA.joint_names, 1_234_567_890_123, q, d, frame_id="base", seq=42)
    assert _same_outside_padding(jl, raw, bytes(ser(ref)))
    back = de(raw, msgs.JointJet)
    assert back.seq == 42 and np.array_equal(back.position, q) and back.header.frame_id == "base"
    lay = wire.joint_layout(raw, "JointJet")
    assert lay.names == IIWA.joint_names and lay.frame_id == "base" and lay.matches(raw)
    dv = lay.doubles(raw)
    first, count = lay.arrays["position"]
    assert np.array_equal(dv[first : first + count], q)
    rows = ["velocity", "acceleration", "jerk"][:order]
    for j, name in enumerate(rows):
        first, count = lay.arrays[name]
        assert count == IIWA.dof and np.array_equal(dv[first : first + count], d[j])
    first, count = lay.arrays["higher"]
    assert count == IIWA.dof * max(order - 3, 0)
    assert np.array_equal(dv[first : first + count], d[3:].ravel())
    assert int.from_bytes(raw[lay.seq_at : lay.seq_at + 8], "little") == 42
    other = wire.JointJetLayout(IIWA.joint_names[::-1], order, frame_id="base").encode(0, q, d)
    assert not lay.matches(other)


def test_joint_state_layout_of_an_rclpy_message():
    from sensor_msgs.msg import JointState

    msg = JointState(
        name=["a", "bb", "ccc"], position=[1.0, 2.0, 3.0], velocity=[], effort=[4.0, 5.0, 6.0]
    )
    msg.header.frame_id = "f"
    raw = bytes(rclpy_serialization.serialize_message(msg))
    lay = wire.joint_layout(raw, "JointState")
    dv = lay.doubles(raw)
    assert lay.names == ("a", "bb", "ccc") and lay.frame_id == "f" and lay.seq_at == -1
    assert lay.arrays["velocity"] == (0, 0)
    first, count = lay.arrays["effort"]
    assert dv[first : first + count].tolist() == [4.0, 5.0, 6.0]


@pytest.mark.parametrize(
    "raw",
    [
        b"",
        b"\x01\x00\x00\x00" + bytes(40),
        b"\x00\x01\x00\x00" + bytes(6),
        b"\x00\x01\x00\x00" + bytes(8) + b"\xff\xff\xff\x7f",
    ],
)
def test_joint_layout_refuses_what_is_not_a_message(raw):
    with pytest.raises(ValueError):
        wire.joint_layout(raw, "JointJet")
