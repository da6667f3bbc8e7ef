"""/diagnostics in words (issue 13), over real DDS: each level and its exact message, and what a
stall of the node costs with the default and a small input depth.

Levels (first match wins): ERROR no model / incompatible QoS / every sample of the period
rejected; WARN losses, rejections over the ratio, no input yet, input stopped; OK outputs flow.
The status name is "<node name>: motion fields", its hardware_id the URDF's robot name.
"""

from __future__ import annotations

import os
import re
import time

os.environ.setdefault("ROS_DOMAIN_ID", str(110 + os.getpid() % 100))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import numpy as np  # noqa: E402
import pytest  # noqa: E402

rclpy = pytest.importorskip("rclpy")
from rclpy.qos import QoSProfile  # noqa: E402

from hyperkin_ros.kinematics import KinematicModel  # noqa: E402
from hyperkin_ros.messages import joint_jet  # noqa: E402
from test_node_behaviour import IIWA, _sample  # noqa: E402
from test_node_behaviour import rig as rig  # noqa: E402  (the fixture)
from test_node_model_source import UR5_PATH  # noqa: E402

UR5 = KinematicModel.from_urdf(str(UR5_PATH))
OK, WARN, ERROR = 0, 1, 2


def _statuses(p):
    """(level, message, values, hardware_id, name) of every hyperkin status received so far."""
    out = []
    for arr in p.got["d"]:
        for st in arr.status:
            if st.name.startswith("hyperkin"):
                lv = st.level if isinstance(st.level, int) else int.from_bytes(st.level, "little")
                out.append((lv, st.message, {kv.key: kv.value for kv in st.values}, st, st.name))
    return out


def _next_status(p, timeout=20.0):
    """The first status received after this call."""
    n0 = len(_statuses(p))
    assert p.spin_until(lambda: len(_statuses(p)) > n0, timeout), "no /diagnostics status"
    return _statuses(p)[n0]


def _jets(p, model, k0, count, seq=False):
    rng = np.random.default_rng(k0)
    for k in range(k0, k0 + count):
        q, d = _sample(rng, model=model)
        p.jet.publish(
            joint_jet(model.joint_names, 10**9 + k * 10**6, q, d, seq=k + 1 if seq else 0)
        )


def test_error_no_robot_model_none_configured(rig):
    """No model source at all (no topic, no parameter, use_bundled_model false): ERROR with the
    exact words, hardware_id "none", status name "<node name>: motion fields"."""
    p = rig(diagnostics_period=0.2, use_bundled_model=False, robot_description_topic="")
    level, message, values, st, name = _next_status(p)
    assert (level, message) == (
        ERROR,
        "no robot model: none configured (robot_description, urdf_path, use_bundled_model)",
    )
    assert st.hardware_id == "none" and name == "hyperkin: motion fields"
    assert values["model"] == "none"


def test_error_all_rejected_missing_joint_then_ok(rig):
    """The iiwa's node fed 20 UR5 samples within one period: ERROR "all 20 samples rejected:
    missing_joint (model joints ['iiwa_joint_1', ... missing from the message ...)" (not OK, as
    before issue 13); the next period with iiwa samples is OK again; hardware_id "iiwa7"."""
    p = rig(diagnostics_period=3.0, **{"diagnostics.stale_timeout": 10.0})
    _next_status(p)  # a period starts: the 20 samples all fall into the next one
    _jets(p, UR5, 0, 20)
    level, message, values, st, _ = _next_status(p)
    assert level == ERROR, message
    assert message.startswith(
        "all 20 samples rejected: missing_joint (model joints ['iiwa_joint_1', 'iiwa_joint_2',"
    ), message
    assert "shoulder_pan_joint" in message and values["rejected.missing_joint"] == "20"
    assert st.hardware_id == "iiwa7"
    _jets(p, IIWA, 20, 3)  # (stamps continue: no gap to count as loss)
    level, message, values, _, _ = _next_status(p)
    assert (level, message) == (
        OK,
        "ok: 3 outputs in the last period (20 samples rejected in total)",
    )


def test_warn_no_input_yet_then_stale_then_ok(rig):
    """WARN "no input yet on <topic>" before any sample; OK while samples flow; WARN "no input for
    X s (stream stopped?)" with X > stale_timeout once they stop; OK again when they resume."""
    p = rig(diagnostics_period=0.2, **{"diagnostics.stale_timeout": 0.5})
    level, message, _, _, _ = _next_status(p)
    assert (level, message) == (WARN, f"no input yet on {p.ns}/jet")
    _jets(p, IIWA, 0, 5)
    p.outputs(5)
    t_last = time.monotonic()
    found = []
    while not found:
        level, message, _, _, _ = _next_status(p)
        m = re.fullmatch(r"no input for (\d+\.\d) s \(stream stopped\?\)", message)
        if m:
            found.append((level, float(m.group(1)), time.monotonic() - t_last))
        else:  # (the periods before the timeout)
            assert level == OK or message.startswith("ok"), message
    level, idle, waited = found[0]
    assert level == WARN and 0.5 <= idle <= waited + 0.05, found
    _jets(p, IIWA, 50, 2)
    p.outputs(7)
    level, message, _, _, _ = _next_status(p)
    assert (level, message) == (
        OK,
        "ok: 2 outputs in the last period (0 samples rejected in total)",
    )


def test_error_incompatible_qos_on_an_output(rig):
    """Best-effort outputs and the peer's reliable subscribers (all three outputs): DDS
    does not connect them; ERROR naming the resolved output topic and the policy (the input
    side: test_node_field.py)."""
    p = rig(connect=False, diagnostics_period=0.2, **{"qos.output_reliability": "best_effort"})
    topics = [f"{p.ns}/hyperkin/{t}" for t in ("jerk_bounds", "markers", "motion_fields")]
    found = []

    def look():
        found[:] = [s for s in _statuses(p) if s[2]["qos_incompatible"].count(":") == 3][:1]
        return bool(found)

    assert p.spin_until(look, 20.0)
    level, message, values, _, _ = found[0]
    entries = values["qos_incompatible"].split(",")
    assert sorted(entries) == [f"{t}:RELIABILITY" for t in topics], values
    first = entries[0].rsplit(":", 1)[0]
    assert (level, message) == (
        ERROR,
        f"incompatible QoS on {first}: RELIABILITY (DDS does not connect that peer)",
    )
    assert p.subs["f"].get_publisher_count() == 0


def _stall(p, count, rate_hz=1000.0, before=10):
    """``before`` JointJets answered one by one, then ``count`` more at ``rate_hz`` while the
    node does not spin (a stall of count / rate_hz s; seq and stamps continue); then it spins
    and answers what its input queue kept."""
    rng = np.random.default_rng(9)
    for k in range(before):
        q, d = _sample(rng)
        p.jet.publish(joint_jet(IIWA.joint_names, 10**9 + k * 10**6, q, d, seq=k + 1))
        p.outputs(k + 1)
    t0 = time.monotonic()
    for k in range(before, before + count):
        q, d = _sample(rng)
        p.jet.publish(joint_jet(IIWA.joint_names, 10**9 + k * 10**6, q, d, seq=k + 1))
        while time.monotonic() < t0 + (k + 1 - before) / rate_hz:
            pass
    return time.monotonic() - t0


@pytest.mark.parametrize("depth, count", [(None, 400), (100, 400)], ids=["default", "depth100"])
def test_stall_cost_and_loss_count(rig, depth, count):
    """A 0.4 s stall of the node under a 1 kHz stream: with the default input depth (500) every
    sample is answered and nothing is lost; with qos.input_depth 100 the last 100 are answered,
    the 300 the queue dropped are counted exactly (inputs_lost.joint_jet_seq, from the seq gap)
    and the period says WARN with the count.  Outputs: the subscriber's depth is 1000."""
    params = {"diagnostics_period": 0.2, "qos.output_depth": 500}
    if depth is not None:
        params["qos.input_depth"] = depth
    p = rig(jet_qos=QoSProfile(depth=1000), **params)
    took = _stall(p, count)
    kept = count if depth is None else depth
    t0 = time.monotonic()
    p.outputs(10 + kept)
    drain = time.monotonic() - t0
    p.settle(0.3)
    assert len(p.got["f"]) == len(p.got["b"]) == 10 + kept
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in p.got["b"][10:]]
    assert stamps == [10**9 + k * 10**6 for k in range(10 + count - kept, 10 + count)]  # newest
    print(f"\nstall {took:.2f} s, depth {depth or 500}: {kept} answered in {drain:.2f} s")
    published = str(10 + kept)
    assert p.spin_until(lambda: any(s[2]["published"] == published for s in _statuses(p)))
    statuses = _statuses(p)
    last = [s for s in statuses if s[2]["published"] == published][0][2]
    lost = count - kept
    assert last["inputs_lost.joint_jet_seq"] == str(lost) and last["inputs_lost"] == str(lost)
    assert last["inputs_lost_by_middleware"] == "0"
    warned = [s for s in statuses if s[0] == WARN and "lost" in s[1]]
    if lost:
        assert [s[1] for s in warned] == [
            f"{lost} input samples lost (or suspected lost) in the last period; "
            f"{lost} lost, 0 suspected in total"
        ]
    else:
        assert warned == []
