"""hyperkin analyze / replay on bags the tests write themselves (rosbags Writer, MCAP and sqlite3).

Tolerances: JointJet input equals the node's InputHandler (and so KinematicModel +
bounds) to 1e-12 (same formulas, batched).  JointState input with the default
centred fit (window 15, degree 3, 1 kHz multi-sine, measured velocities fitted):
jerk bounds within 5e-4 of the link's peak jerk where the window is centred
(measured 5.5e-5; truncation error O(h^2 q^(5))) and within 3e-2 in the first/last
7 samples of a segment, where the window is one-sided (measured 9e-3).  ``--causal`` equals the
node's handler exactly.
"""

import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from hyperkin_ros import bag as B
from hyperkin_ros.cli import main
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf

T0 = 1_700_000_000_000_000_000
RATE = 1000
N = 600
LIMIT = 2.5
INNER_TOL = 5e-4  # stated estimator tolerance (relative to the link's peak jerk), centred windows
EDGE_TOL = 3e-2  # the first/last window//2 samples of a segment, where the fit is one-sided


@pytest.fixture(scope="module")
def model():
    return KinematicModel.from_urdf(bundled_urdf())


def multisine(n=N, rate=RATE, order=3):
    t = T0 + np.arange(n, dtype=np.int64) * (10**9 // rate)
    s = (t - T0) * 1e-9
    A, w, ph = np.linspace(0.3, 0.6, 7), np.linspace(1.0, 2.2, 7) * 2, np.arange(7) * 0.3

    def jet(k):
        return A * w**k * np.sin(w * s[:, None] + ph + k * np.pi / 2)

    return t, jet(0), np.stack([jet(k) for k in range(1, order + 1)], axis=1)


def write_bag(path, plugin, msgtype, rows, topic=None):
    """rows: iterable of (log_time, raw bytes)."""
    path = Path(path)
    shutil.rmtree(path, ignore_errors=True)
    topic = topic or ("/joint_jet" if msgtype == B.JOINT_JET else "/joint_states")
    with Writer(path, version=9, storage_plugin=plugin) as w:
        c = w.add_connection(topic, msgtype, typestore=B.typestore())
        for t, raw in rows:
            w.write(c, int(t), raw)
    return path


def read_bag(path):
    ts = B.typestore()
    out = {}
    with Reader(path) as r:
        types = {c.topic: c.msgtype for c in r.connections}
        for c, t, raw in r.messages():
            out.setdefault(c.topic, []).append((t, ts.deserialize_cdr(raw, c.msgtype)))
    return types, out


@pytest.fixture(scope="module")
def bags(tmp_path_factory, model):
    d = tmp_path_factory.mktemp("bags")
    names = list(model.joint_names)
    t, q, dq = multisine()
    jet = write_bag(
        d / "jet",
        StoragePlugin.MCAP,
        B.JOINT_JET,
        ((t[i] + 5, B.encode_joint_jet(int(t[i]), names, q[i], dq[i])) for i in range(N)),
    )
    js = write_bag(
        d / "js",
        StoragePlugin.SQLITE3,
        B.JOINT_STATE,
        ((t[i] + 5, B.encode_joint_state(int(t[i]), names, q[i], dq[i, 0])) for i in range(N)),
    )
    return {"dir": d, "jet": jet, "js": js, "t": t, "q": q, "d": dq}


def node_handler(model, limit=LIMIT, **kw):
    from hyperkin_ros.node import HandlerConfig, InputHandler

    kw = {"estimator_window": 15, **kw}  # the bag's --causal fit (the node's default self-tunes)
    return InputHandler(model, HandlerConfig(order=3, jerk_limit=limit, **kw))


def compare_with_node(out_bag, outputs):
    types, msgs = read_bag(out_bag)
    fields, bounds = msgs[B.FIELDS_TOPIC], msgs[B.BOUNDS_TOPIC]
    assert len(fields) == len(bounds) == len(outputs)
    for (_, fm), (_, bm), o in zip(fields, bounds, outputs):
        assert (fm.header.stamp.sec, fm.header.stamp.nanosec) == (o.stamp_sec, o.stamp_nanosec)
        assert (bm.header.stamp.sec, bm.header.stamp.nanosec) == (o.stamp_sec, o.stamp_nanosec)
        assert (
            fm.header.frame_id == o.frame_id
            and fm.order == o.order
            and fm.estimated == o.estimated
        )
        assert [lm.link for lm in fm.links] == list(o.link_names) == [jb.link for jb in bm.links]
        for i, lm in enumerate(fm.links):
            np.testing.assert_allclose(lm.phi, o.phi[i].reshape(-1), rtol=0, atol=1e-12)
            np.testing.assert_allclose(lm.a, o.a[i].reshape(-1), rtol=0, atol=1e-12)
            v = [
                [x.x, x.y, x.z]
                for x in (lm.linear_velocity, lm.linear_acceleration, lm.linear_jerk)
            ]
            np.testing.assert_allclose(v, o.origin[i, :3], rtol=0, atol=1e-12)
            np.testing.assert_allclose(
                [lm.angular_velocity.x, lm.angular_velocity.y, lm.angular_velocity.z],
                o.angular_velocity[i],
                rtol=0,
                atol=1e-12,
            )
            aa = lm.angular_acceleration
            np.testing.assert_allclose(
                [aa.x, aa.y, aa.z], o.angular_acceleration[i], rtol=0, atol=1e-12
            )
        for i, jb in enumerate(bm.links):
            assert jb.max_jerk == pytest.approx(o.max_jerk[i], abs=1e-12)
            p = np.array([jb.point.x, jb.point.y, jb.point.z])
            if not np.allclose(p, o.point[i], rtol=0, atol=1e-12):
                # a tie between geometry vertices (equal |jerk| to rounding): the batched argmax
                # may pick the other one; it must reach the same maximum
                assert np.linalg.norm(o.phi[i, 2] @ p + o.a[i, 2]) == pytest.approx(
                    o.max_jerk[i], abs=1e-12
                )
            assert jb.limit == o.limit[i] and jb.exceeded == bool(o.exceeded[i])
            marg = o.margin[i] if math.isfinite(o.margin[i]) else sys.float_info.max
            assert jb.margin == pytest.approx(marg, abs=1e-12)
            assert jb.max_speed == pytest.approx(o.max_speed[i], abs=1e-12)
            assert jb.max_acceleration == pytest.approx(o.max_acceleration[i], abs=1e-12)
        assert bm.any_exceeded == o.any_exceeded
    return types, msgs


def node_outputs(handler, in_bag, joint_state=False):
    _, msgs = read_bag(in_bag)
    ((topic, rows),) = msgs.items()
    from hyperkin_ros.node import Output

    outs = []
    for _, m in rows:
        o = handler.handle_joint_state(m) if joint_state else handler.handle_joint_jet(m)
        if isinstance(o, Output):
            outs.append(o)
    return outs


def test_joint_jet_equals_node_and_core(bags, model, tmp_path):
    out = tmp_path / "out"
    s = B.analyze_bag(bags["jet"], out=str(out), jerk_limit=LIMIT, chunk=128)
    assert s.analysed == N and not s.skipped
    outs = node_outputs(node_handler(model), bags["jet"])
    assert len(outs) == N
    types, msgs = compare_with_node(out, outs)
    assert types == {B.FIELDS_TOPIC: B.FIELDS_TYPE, B.BOUNDS_TOPIC: B.BOUNDS_TYPE}
    # log times copied from the input; the core + bounds directly, for a few samples
    assert [t for t, _ in msgs[B.BOUNDS_TOPIC]] == list(bags["t"] + 5)
    f = model.motion_fields(bags["q"][::97], bags["d"][::97])
    b = model.field_bounds(f)
    got = np.array([[jb.max_jerk for jb in m.links] for _, m in msgs[B.BOUNDS_TOPIC][::97]])
    np.testing.assert_allclose(got, b.norm(3)[:, 1:], rtol=0, atol=1e-12)
    assert any(m.any_exceeded for _, m in msgs[B.BOUNDS_TOPIC])  # the limit is crossed somewhere
    assert s.violations and all(len(r) == 4 for v in s.violations.values() for r in v)


def reference_outputs(model, t, q, d, limit, estimated=False):
    """What the bag must publish per sample, computed independently of the pipeline: KinematicModel
    fields, bounds.field_bounds / check_limits, the origin fields a_j + Φ_j t, ω = vee(Φ_1),
    ω̇ = vee(Φ_2 − Φ_1²)."""
    from types import SimpleNamespace

    from hyperkin_ros import bounds as hb

    f = model.motion_fields(q, d)
    b = hb.field_bounds(
        model, f, orders=(1, 2, 3), geometry=hb.prepare_geometry(model, missing_mesh="warn")
    )
    chk = hb.check_limits(b, hb.Limits(jerk=limit))
    sel = slice(1, None)

    def vee(m):
        return 0.5 * np.stack(
            [
                m[..., 2, 1] - m[..., 1, 2],
                m[..., 0, 2] - m[..., 2, 0],
                m[..., 1, 0] - m[..., 0, 1],
            ],
            axis=-1,
        )

    phi, a = f.phi[:, sel], f.a[:, sel]
    pos = f.pose[:, sel][..., :3, 3]
    origin = np.einsum("mljab,mlb->mlja", phi, pos) + a
    w = vee(phi[:, :, 0])
    wd = vee(phi[:, :, 1] - phi[:, :, 0] @ phi[:, :, 0])
    out = []
    for k in range(len(t)):
        out.append(
            SimpleNamespace(
                stamp_sec=int(t[k]) // 10**9,
                stamp_nanosec=int(t[k]) % 10**9,
                frame_id=model.root,
                order=3,
                estimated=estimated,
                link_names=tuple(model.link_names[1:]),
                phi=phi[k],
                a=a[k],
                origin=origin[k],
                angular_velocity=w[k],
                angular_acceleration=wd[k],
                max_jerk=b.norm(3)[k, sel],
                point=b.argmax[k, sel, 2],
                limit=np.full(len(model.link_names) - 1, limit),
                exceeded=chk.exceeded[k, sel],
                margin=chk.margin[k, sel],
                max_speed=b.norm(1)[k, sel],
                max_acceleration=b.norm(2)[k, sel],
                any_exceeded=bool(chk.exceeded[k, sel].any()),
            )
        )
    return out


def test_joint_jet_equals_independent_reference(bags, model, tmp_path):
    """Every output of a JointJet bag (all fields of both messages, every sample) equals
    KinematicModel + bounds.field_bounds + check_limits computed independently, to 1e-12."""
    out = tmp_path / "out"
    s = B.analyze_bag(bags["jet"], out=str(out), jerk_limit=LIMIT, chunk=256)
    assert s.analysed == N
    compare_with_node(out, reference_outputs(model, bags["t"], bags["q"], bags["d"], LIMIT))


def test_joint_state_causal_equals_node(bags, model, tmp_path):
    out = tmp_path / "out"
    s = B.analyze_bag(
        bags["js"], out=str(out), storage="sqlite3", causal=True, jerk_limit=LIMIT, chunk=100
    )
    outs = node_outputs(node_handler(model), bags["js"], joint_state=True)
    assert s.analysed == len(outs) == N - s.skipped["estimator_warmup"]
    compare_with_node(out, outs)
    assert (out / "metadata.yaml").is_file() and list(out.glob("*.db3"))


def test_joint_state_centred_within_tolerance(bags, model, tmp_path):
    out = tmp_path / "out"
    csv = tmp_path / "b.csv"
    s = B.analyze_bag(bags["js"], out=str(out), csv=str(csv), jerk_limit=LIMIT, chunk=50)
    assert s.analysed == N and not s.skipped
    types, msgs = read_bag(out)
    got = np.array([[jb.max_jerk for jb in m.links] for _, m in msgs[B.BOUNDS_TOPIC]])
    exact = model.field_bounds(model.motion_fields(bags["q"], bags["d"])).norm(3)[:, 1:]
    scale = exact.max(axis=0)
    err = np.abs(got - exact) / np.maximum(scale, 1e-300)
    inner = err[8:-8].max(axis=0)  # centred windows
    edge = err.max(axis=0)  # one-sided windows at both ends of the recording
    print("centred fit relative jerk error: inner", inner.max(), "edges", edge.max())
    assert np.all(inner[scale > 0] < INNER_TOL), inner
    assert np.all(edge[scale > 0] < EDGE_TOL), edge
    assert all(m.estimated for _, m in msgs[B.FIELDS_TOPIC])
    # stamps like the input; one chunk size or another gives the same numbers
    assert [
        (m.header.stamp.sec * 10**9 + m.header.stamp.nanosec) for _, m in msgs[B.FIELDS_TOPIC]
    ] == list(bags["t"])
    out2 = tmp_path / "out2"
    B.analyze_bag(bags["js"], out=str(out2), jerk_limit=LIMIT, chunk=100000, write_fields=False)
    _, msgs2 = read_bag(out2)
    assert B.FIELDS_TOPIC not in msgs2
    got2 = np.array([[jb.max_jerk for jb in m.links] for _, m in msgs2[B.BOUNDS_TOPIC]])
    np.testing.assert_array_equal(got, got2)
    # CSV: one row per sample and link
    lines = csv.read_text().splitlines()
    assert lines[0] == (
        "stamp,link,max_speed,max_acceleration,max_jerk,max_jerk_sigma,limit,exceeded"
    )
    nl = len(model.link_names) - 1
    assert len(lines) == 1 + N * nl
    row = lines[1 + 5 * nl + 6].split(",")
    assert (
        row[0] == f"{bags['t'][5] // 10**9}.{bags['t'][5] % 10**9:09d}"
        and row[1] == model.link_names[7]
    )
    assert float(row[4]) == got[5, 6] and float(row[6]) == LIMIT and row[7] in "01"
    assert float(row[5]) > 0  # max_jerk_sigma of the self-tuned fit


def test_plot_png(bags, tmp_path):
    png = tmp_path / "p.png"
    B.analyze_bag(bags["jet"], plot=str(png), jerk_limit=LIMIT)
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    import matplotlib.image as mpimg

    img = mpimg.imread(png)
    assert img.shape[0] > 300 and img.shape[1] > 500 and float(np.std(img[..., :3])) > 0.05


def test_bad_samples_are_skipped_and_counted(model, tmp_path):
    names = list(model.joint_names)
    t, q, d = multisine(200)
    rows = []
    for i in range(200):
        nm, qi, stamp = names, q[i], int(t[i])
        if i == 50:
            qi = q[i].copy()
            qi[2] = np.nan  # NaN
        if i == 80:
            stamp = int(t[10])  # goes backwards
        if i == 120:
            nm, qi = names[:6], q[i][:6]  # a URDF joint missing
        if i in (130, 131):
            nm, qi = names + ["gripper_finger"], np.r_[q[i], 0.01]  # unknown joint: ignored
        rows.append((t[i], B.encode_joint_state(stamp, nm, qi, ())))
    bag = write_bag(tmp_path / "bad", StoragePlugin.MCAP, B.JOINT_STATE, rows)
    s = B.analyze_bag(bag, out=str(tmp_path / "o"))
    assert s.messages == 200
    assert s.skipped == {"non_finite": 1, "stamp_backwards": 1, "missing_joint": 1}
    assert s.unknown_joints == {"gripper_finger": 2}
    assert s.analysed == 197
    text = s.table()
    assert "gripper_finger" in text and "stamp_backwards: 1" in text
    # the causal path counts like the node's handler.  (The node merges a message naming only
    # some of the model's joints with the others' recent values, see joint_merge; the bag
    # tools do not: here the partial message names none of them, which both reject.)
    rows[120] = (t[120], B.encode_joint_state(int(t[120]), ["gripper_finger"], [0.01], ()))
    bag = write_bag(tmp_path / "bad2", StoragePlugin.MCAP, B.JOINT_STATE, rows)
    s2 = B.analyze_bag(bag, causal=True)
    assert s2.skipped["missing_joint"] == 1
    h = node_handler(model)
    node_outputs(h, bag, joint_state=True)
    want = {k: v for k, v in h.rejected.items()}
    assert s2.skipped == want and s2.unknown_joints == dict(h.unknown_joints)


def test_cli_end_to_end_and_mistakes(bags, tmp_path, capsys):
    out = tmp_path / "cli_out"
    assert (
        main(
            [
                "analyze",
                str(bags["js"]),
                "--out",
                str(out),
                "--jerk-limit",
                str(LIMIT),
                "--csv",
                str(tmp_path / "c.csv"),
                "--plot",
                str(tmp_path / "c.png"),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "iiwa_link_7" in text and "violations" in text and "wrote bag" in text
    types, msgs = read_bag(out)
    assert len(msgs[B.BOUNDS_TOPIC]) == len(msgs[B.FIELDS_TOPIC]) == N
    assert list(out.glob("*.mcap"))
    # a bag with another type only, a corrupt bag, a missing topic, a non-bag, an existing --out
    other = tmp_path / "other"
    ts = B.typestore()
    String = ts.types["std_msgs/msg/String"]
    with Writer(other, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
        w.write(c, 1, ts.serialize_cdr(String(data="hi"), "std_msgs/msg/String"))
    corrupt = tmp_path / "corrupt"
    shutil.copytree(bags["jet"], corrupt)
    (f,) = corrupt.glob("*.mcap")
    raw = f.read_bytes()
    f.write_bytes(raw[: len(raw) // 2])
    garbage = tmp_path / "garbage"
    shutil.copytree(bags["jet"], garbage)
    (f,) = garbage.glob("*.mcap")
    f.write_bytes(b"\x89MCAP0\r\n" + os.urandom(5000))
    cases = [
        ([str(other)], "no sensor_msgs/msg/JointState or hyperkin_msgs/msg/JointJet topic"),
        ([str(bags["jet"]), "--topic", "/nope"], "topic '/nope' is not in the bag"),
        ([str(tmp_path / "missing")], "does not exist"),
        ([str(tmp_path / "c.csv")], "not a rosbag2 bag directory"),
        ([str(bags["jet"]), "--out", str(out)], "exists"),
        ([str(bags["jet"]), "--link-limit", "no_such_link=3"], "not in the robot model"),
    ]
    # a bag cut in half is analysed up to the cut; garbage after the magic leaves nothing (3)
    assert main(["analyze", str(corrupt)]) == 0
    assert "truncated at byte" in capsys.readouterr().err
    assert main(["analyze", str(garbage)]) == 3
    assert "topic before the damage" in capsys.readouterr().err
    for argv, message in cases:
        assert main(["analyze"] + argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, (
            argv,
            err,
        )


def test_replay_delivers_every_message_in_order_at_rate(model, tmp_path):
    """200 messages recorded at 100 Hz (2 s) replayed at rate 2: all arrive, in order, in
    1 s ± 0.2 s."""
    rclpy = pytest.importorskip("rclpy")
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    names = list(model.joint_names)
    n, rate = 200, 2.0
    stamps = T0 + np.arange(n, dtype=np.int64) * 10_000_000
    bag = write_bag(
        tmp_path / "rp",
        StoragePlugin.MCAP,
        B.JOINT_STATE,
        (
            (s, B.encode_joint_state(int(s), names, np.full(7, 0.001 * i)))
            for i, s in enumerate(stamps)
        ),
        topic="/hk_replay_test",
    )
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("replay_test_sub", context=ctx)
    got = []
    qos = QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE
    )
    node.create_subscription(
        JointState,
        "/hk_replay_test",
        lambda m: got.append(
            (m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, time.monotonic())
        ),
        qos,
    )
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "hyperkin_ros.cli",
            "replay",
            str(bag),
            "--rate",
            str(rate),
            "--wait-subscribers",
            "1",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        end = time.monotonic() + 20
        while time.monotonic() < end and (len(got) < n) and (proc.poll() is None or len(got) < n):
            ex.spin_once(timeout_sec=0.01)
            if proc.poll() is not None and len(got) < n:
                for _ in range(50):
                    ex.spin_once(timeout_sec=0.01)
                break
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        ex.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    assert proc.returncode == 0, err
    assert [s for s, _ in got] == list(stamps)  # every message, in order
    span = got[-1][1] - got[0][1]
    expected = (stamps[-1] - stamps[0]) * 1e-9 / rate
    assert abs(span - expected) < 0.2, (span, expected)
    gaps = np.diff([w for _, w in got])
    assert abs(np.median(gaps) - 0.01 / rate) < 0.002


def analyze_without_compiled_code(bag, **kw):
    """analyze_bag in a process with HYPERKIN_FAST=0 (the numpy reference everywhere); its
    summary."""
    import json

    code = (
        "import dataclasses, json, sys; from hyperkin_ros import bag as B; "
        "s = B.analyze_bag(sys.argv[1], **json.loads(sys.argv[2])); "
        "from hyperkin_ros._jit import AVAILABLE; assert not AVAILABLE; "
        "print(json.dumps(dataclasses.asdict(s)))"
    )
    env = dict(os.environ, HYPERKIN_FAST="0")
    p = subprocess.run(
        [sys.executable, "-c", code, str(bag), json.dumps(kw)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout.strip().splitlines()[-1])
    links = {
        k: B.LinkStats(**{**v, "violations": [tuple(x) for x in v["violations"]]})
        for k, v in d.pop("links").items()
    }
    return B.AnalysisSummary(**d, links=links)


def public_writer(monkeypatch):
    """Make analyze write its output bag through rosbags' public Writer instead of the hand-written
    one."""
    from hyperkin_ros.bag import steps, writing

    monkeypatch.setattr(
        steps, "open_output", lambda path, enc, storage: writing.RosbagsOutput(path, enc, storage)
    )


def test_bulk_mcap_output_equals_per_message_output(bags, tmp_path, monkeypatch):
    """The hand-written MCAP writer produces the same messages as rosbags' per-message writer."""
    out1, out2 = tmp_path / "bulk", tmp_path / "plain"
    B.analyze_bag(bags["js"], out=str(out1), jerk_limit=LIMIT, chunk=70)
    public_writer(monkeypatch)
    B.analyze_bag(bags["js"], out=str(out2), jerk_limit=LIMIT, chunk=70)
    raw = []
    for p in (out1, out2):
        with Reader(p) as r:
            raw.append([(c.topic, t, bytes(d)) for c, t, d in r.messages()])
            assert r.message_count == 2 * N
    assert sorted(raw[0]) == sorted(raw[1])
    from mcap.reader import make_reader

    (f,) = out1.glob("*.mcap")
    with open(f, "rb") as fh:
        n = sum(1 for _ in make_reader(fh).iter_messages(log_time_order=True))
    assert n == 2 * N


@pytest.mark.parametrize("compression", ["none", "storage"])
def test_fast_mcap_reader_equals_rosbags_iteration(model, tmp_path, monkeypatch, compression):
    """The numpy MCAP chunk reader yields what rosbags' per-message iteration yields (order, bytes,
    status): several chunks (plain and zstd), another topic interleaved, log times out of order
    inside a chunk, messages of other sizes (an extra joint), and chunkings that split MCAP
    chunks."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode

    names = list(model.joint_names)
    n = 9000
    t, q, d = multisine(n)
    path = tmp_path / f"fr_{compression}"
    ts = B.typestore()
    String = ts.types["std_msgs/msg/String"]
    w = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    if compression == "storage":
        w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with w:
        c = w.add_connection("/joint_states", B.JOINT_STATE, typestore=ts)
        o = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
        for i in range(n):
            # some log times later than their neighbours
            lt = int(t[i]) + (3000 if i % 17 == 5 else 0)
            if i % 23 == 0:
                raw = B.encode_joint_state(
                    int(t[i]), names + ["extra"], np.r_[q[i], 1.0], np.r_[d[i, 0], 0.0]
                )
            else:
                raw = B.encode_joint_state(int(t[i]), names, q[i], d[i, 0])
            w.write(c, lt, raw)
            if i % 7 == 0:
                w.write(
                    o, lt, ts.serialize_cdr(String(data="x" * (i % 13)), "std_msgs/msg/String")
                )

    from hyperkin_ros.bag import mcap_reader

    def run(fast, chunk):
        r = B.open_reader(path)
        try:
            conns = B.joint_connection(r, None)
            if fast:
                assert mcap_reader.chunk_batches(path, r.compression_mode, conns, path) is not None
            return list(
                B.read_joint_samples(
                    r, conns, model.joint_names, order=3, chunk=chunk, path=path, chunk_reader=fast
                )
            )
        finally:
            r.close()

    def cat(chunks):
        return {
            k: np.concatenate([getattr(ch, k) for ch in chunks])
            for k in ("stamps", "log_times", "q", "velocity", "has_velocity", "status")
        }

    ref = run(False, 20000)
    want = cat(ref)
    assert len(want["stamps"]) == n and np.all(np.diff(want["log_times"]) >= 0)
    for chunk in (20000, 777):
        got = run(True, chunk)
        assert [len(ch.stamps) for ch in got] == [min(chunk, n - s) for s in range(0, n, chunk)]
        g = cat(got)
        for k in want:
            np.testing.assert_array_equal(g[k], want[k], err_msg=k)
        unk = {}
        for ch in got:
            for k2, v in ch.unknown_names.items():
                unk[k2] = unk.get(k2, 0) + v
        assert unk == {"extra": len(range(0, n, 23))}

    # the record-by-record fallback of a chunk whose index cannot be used
    def refuse(*a):
        raise mcap_reader._Unsupported("test")

    monkeypatch.setattr(mcap_reader, "_indexed_messages", refuse)
    g = cat(run(True, 5000))
    for k in want:
        np.testing.assert_array_equal(g[k], want[k], err_msg=k)


def test_compiled_path_halves_chunks_and_overflow(model, tmp_path, monkeypatch):
    """Batches large enough for the two-thread split and several MCAP chunks per batch, with
    samples whose fields overflow (skipped as non_finite_output): the bulk kernels' bytes equal
    rosbags' per-message output exactly, and the numpy reference (HYPERKIN_FAST=0, another process)
    gives the same counts and numbers."""
    from hyperkin_ros._jit import AVAILABLE

    if not AVAILABLE:
        pytest.skip("numba not available")
    names = list(model.joint_names)
    n = 7000
    t, q, d = multisine(n)
    d = d.copy()
    bad = [3, 2500, 4999, 6998]
    d[bad, 2, 3] = 1e300  # finite input, overflowing jerk field
    bag = write_bag(
        tmp_path / "big",
        StoragePlugin.MCAP,
        B.JOINT_JET,
        ((t[i] + 5, B.encode_joint_jet(int(t[i]), names, q[i], d[i])) for i in range(n)),
    )
    runs = {}
    for name, kw in (("bulk", {}), ("bulk_small", {"chunk": 3001}), ("numpy", {"numpy": True})):
        out = tmp_path / name
        run = analyze_without_compiled_code if kw.pop("numpy", False) else B.analyze_bag
        s = run(bag, out=str(out), jerk_limit=LIMIT, chunk=kw.pop("chunk", 5000), **kw)
        assert s.skipped == {"non_finite_output": len(bad)} and s.analysed == n - len(bad)
        with Reader(out) as r:
            runs[name] = [(c.topic, t_, bytes(x)) for c, t_, x in r.messages()]
        runs[name + "_summary"] = s
    # chunk buffers full of garbage (as recycled ones can be): every byte of every message
    # is written
    from hyperkin_ros.bag import mcap_writer

    real_empty = mcap_writer.aligned_empty

    def garbage(n):
        a = real_empty(n)
        a[:] = 0xAB
        return a

    monkeypatch.setattr(mcap_writer, "aligned_empty", garbage)
    B.analyze_bag(bag, out=str(tmp_path / "garbage"), jerk_limit=LIMIT, chunk=2500)
    with Reader(tmp_path / "garbage") as r:
        runs["garbage"] = [(c.topic, t_, bytes(x)) for c, t_, x in r.messages()]
    monkeypatch.setattr(mcap_writer, "aligned_empty", real_empty)
    public_writer(monkeypatch)
    s = B.analyze_bag(bag, out=str(tmp_path / "plain"), jerk_limit=LIMIT, chunk=5000)
    with Reader(tmp_path / "plain") as r:
        plain = [(c.topic, t_, bytes(x)) for c, t_, x in r.messages()]
    assert runs["bulk"] == plain == runs["bulk_small"] == runs["garbage"]
    assert len(plain) == 2 * (n - len(bad))
    keep = np.setdiff1d(np.arange(n), bad)
    assert [t_ for topic, t_, _ in plain if topic == B.BOUNDS_TOPIC] == list(t[keep] + 5)
    # against the numpy reference: same stamps and fields; bounds to 1e-12 of the link's peak
    ts = B.typestore()
    ref = [
        ts.deserialize_cdr(x, B.BOUNDS_TYPE)
        for topic, _, x in runs["numpy"]
        if topic == B.BOUNDS_TOPIC
    ]
    got = [
        ts.deserialize_cdr(x, B.BOUNDS_TYPE) for topic, _, x in plain if topic == B.BOUNDS_TOPIC
    ]
    rj = np.array(
        [
            [jb.max_jerk, jb.max_speed, jb.max_acceleration, jb.margin]
            for m in ref
            for jb in m.links
        ]
    )
    gj = np.array(
        [
            [jb.max_jerk, jb.max_speed, jb.max_acceleration, jb.margin]
            for m in got
            for jb in m.links
        ]
    )
    assert np.all(np.abs(gj - rj) <= 1e-12 * np.maximum(np.abs(rj).max(axis=0), 1e-300))
    assert [[jb.exceeded for jb in m.links] for m in got] == [
        [jb.exceeded for jb in m.links] for m in ref
    ]
    assert [m.any_exceeded for m in got] == [m.any_exceeded for m in ref]
    fr = [x for topic, _, x in runs["numpy"] if topic == B.FIELDS_TOPIC]
    fg = [x for topic, _, x in plain if topic == B.FIELDS_TOPIC]
    assert len(fr) == len(fg)
    for x, y in zip(
        fr, fg
    ):  # the fields messages: same layout, doubles to rounding (origin: c = a + Φ t)
        assert len(x) == len(y)
        k = (len(x) - 4) // 8
        np.testing.assert_allclose(
            np.frombuffer(y, "<f8", k, 4),
            np.frombuffer(x, "<f8", k, 4),
            rtol=1e-12,
            atol=1e-12,
            equal_nan=True,
        )
    a, b = runs["bulk_summary"], runs["numpy_summary"]
    for name in a.links:
        la, lb = a.links[name], b.links[name]
        assert la.max_jerk == pytest.approx(lb.max_jerk, rel=1e-12) and la.t_jerk == lb.t_jerk
        assert [v[:3] for v in la.violations] == [v[:3] for v in lb.violations]
        assert [v[3] for v in la.violations] == pytest.approx(
            [v[3] for v in lb.violations], rel=1e-12
        )
    assert a.violations


def test_decoder_layouts_of_one_size(model):
    """Messages of one byte size with different static bytes (joint order permuted, another frame
    id of the same length) decode per layout, in the model's joint order, as the per-message parse
    does."""
    names = list(model.joint_names)
    t, q, d = multisine(40)
    perm = [3, 1, 0, 2, 6, 5, 4]
    raws = []
    for i in range(40):
        if i % 3 == 1:
            raws.append(
                B.encode_joint_state(
                    int(t[i]), [names[k] for k in perm], q[i][perm], d[i, 0][perm]
                )
            )
        elif i % 3 == 2:
            raws.append(B.encode_joint_state(int(t[i]), names, q[i], d[i, 0], frame_id="abc"))
        else:
            raws.append(B.encode_joint_state(int(t[i]), names, q[i], d[i, 0], frame_id="xyz"))
    assert len({len(r) for r in raws}) == 1
    dec = B.Decoder(B.JOINT_STATE, model.joint_names, 3)
    for ch in (
        dec.decode(t + 1, raws),
        dec.decode(t + 1, None, stacked=np.frombuffer(b"".join(raws), np.uint8).reshape(40, -1)),
    ):
        assert ch.ok.all()
        np.testing.assert_array_equal(ch.q, q)
        np.testing.assert_array_equal(ch.velocity, d[:, 0])
        np.testing.assert_array_equal(ch.stamps, t)
        np.testing.assert_array_equal(ch.log_times, t + 1)


def test_options_are_not_changed_and_bad_options_are_one_line(bags, tmp_path):
    """analyze_bag works on a copy of the caller's options; a bad option is a ValueError naming
    it."""
    opts = B.AnalyzeOptions(jerk_limit=LIMIT, chunk=256)
    before = repr(opts)
    s = B.analyze_bag(bags["jet"], opts, order=2, chunk=100)
    assert repr(opts) == before and s.order == 2
    for kw, text in (
        ({"order": 0}, "--order"),
        ({"window": 1}, "--window"),
        ({"storage": "zip"}, "--storage"),
        ({"chunk": 0}, "chunk"),
    ):
        with pytest.raises(ValueError, match=text):
            B.analyze_bag(bags["jet"], opts, **kw)
    with pytest.raises(TypeError, match="unknown option"):
        B.analyze_bag(bags["jet"], opts, no_such_option=1)
    assert repr(opts) == before


def test_mcap_writer_bag_matches_rosbags_writer_bag(bags, tmp_path, monkeypatch):
    """The hand-written MCAP output: metadata.yaml as rosbags writes it (but the distro and the
    file name), and the same schemas, channels, statistics and messages read through the mcap
    package's reader."""
    import yaml
    from mcap.reader import make_reader

    out1, out2 = tmp_path / "own", tmp_path / "rosbags"
    B.analyze_bag(bags["jet"], out=str(out1), jerk_limit=LIMIT, chunk=50)
    public_writer(monkeypatch)
    B.analyze_bag(bags["jet"], out=str(out2), jerk_limit=LIMIT, chunk=50)
    meta = []
    for p in (out1, out2):
        info = yaml.safe_load((p / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        (f,) = p.glob("*.mcap")
        assert info["relative_file_paths"] == [f.name] and info["files"][0]["path"] == f.name
        for k in ("relative_file_paths", "ros_distro"):
            info.pop(k)
        info["files"][0].pop("path")
        with open(f, "rb") as fh:
            rd = make_reader(fh)
            summ = rd.get_summary()
            schemas = sorted((s.name, s.encoding, s.data) for s in summ.schemas.values())
            chans = sorted(
                (c.topic, c.message_encoding, c.metadata["offered_qos_profiles"])
                for c in summ.channels.values()
            )
            counts = sorted(
                (summ.channels[k].topic, v)
                for k, v in summ.statistics.channel_message_counts.items()
            )
            fh.seek(0)
            msgs = [
                (summ.channels[c.id].topic, m.log_time, m.publish_time, m.data)
                for _, c, m in make_reader(fh).iter_messages(log_time_order=True)
            ]
        meta.append((info, schemas, chans, counts, sorted(msgs)))
    assert meta[0][0] == meta[1][0]
    for a, b in zip(meta[0][1:], meta[1][1:]):
        assert a == b
    assert len(meta[0][4]) == 2 * N
