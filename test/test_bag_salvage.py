"""Every bag a robot leaves: bare .mcap files, .mcap directories without metadata.yaml, truncated
and corrupt MCAP salvaged, outputs never half-written.

Bags are written by rosbags and, independently, by the ``mcap`` package's writers
(``mcap_ros2.writer`` with its own CDR serialiser, ``mcap.writer`` unchunked).  The
number of intact messages of a damaged file is found without any MCAP reader of
the project: from the intact file's chunk indexes (``mcap`` package) or from the
byte offsets of each message's own CDR bytes in an uncompressed file.  The
salvaged analysis must equal that of a clean bag written with just those messages.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import FOOTER_SIZE, make_reader
from mcap.records import Footer
from mcap.stream_reader import MAGIC_SIZE, StreamReader
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter
from mcap_ros2.writer import Writer as Ros2Writer
from rosbags.rosbag2 import StoragePlugin, Writer

from hyperkin_ros import bag as B
from hyperkin_ros.bag.reading import EXIT_DAMAGED, DamagedBag
from hyperkin_ros.cli import main
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf

T0 = 1_700_000_000_000_000_000
N = 2000
LIMIT = 2.0


@pytest.fixture(scope="module")
def model():
    return KinematicModel.from_urdf(bundled_urdf())


@pytest.fixture(scope="module")
def motion(model):
    t = T0 + np.arange(N, dtype=np.int64) * 1_000_000
    s = (t - T0) * 1e-9
    w = np.linspace(1.0, 2.2, 7) * 2
    a = np.linspace(0.3, 0.6, 7)
    q = a * np.sin(w * s[:, None])
    d = np.stack([a * w**k * np.sin(w * s[:, None] + k * np.pi / 2) for k in (1, 2, 3)], 1)
    return {"t": t, "q": q, "d": d, "names": list(model.joint_names)}


def jet_dict(m, i):
    t = int(m["t"][i])
    return {
        "header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "base"},
        "name": m["names"],
        "position": m["q"][i].tolist(),
        "velocity": m["d"][i, 0].tolist(),
        "acceleration": m["d"][i, 1].tolist(),
        "jerk": m["d"][i, 2].tolist(),
        "higher": [],
        "seq": i + 1,
    }


def jet_raw(m, i):
    return B.encode_joint_jet(int(m["t"][i]), m["names"], m["q"][i], m["d"][i], "base", i + 1)


def write_ros2(path, m, idx, chunk_size=8000, compression=CompressionType.ZSTD):
    """A bare MCAP by mcap_ros2's Writer (its own CDR serialiser) of the messages ``idx``."""
    msgdef, _ = B.typestore().generate_msgdef(B.JOINT_JET, ros_version=2)
    with open(path, "wb") as f:
        w = Ros2Writer(f, chunk_size=chunk_size, compression=compression)
        schema = w.register_msgdef(B.JOINT_JET, msgdef)
        for i in idx:
            lt = int(m["t"][i]) + 7
            w.write_message("/joint_jet", schema, jet_dict(m, i), log_time=lt, publish_time=lt)
        w.finish()
    return Path(path)


def write_rosbags(path, m, idx, plugin=StoragePlugin.MCAP):
    shutil.rmtree(path, ignore_errors=True)
    with Writer(path, version=9, storage_plugin=plugin) as w:
        c = w.add_connection("/joint_jet", B.JOINT_JET, typestore=B.typestore())
        for i in idx:
            w.write(c, int(m["t"][i]) + 7, jet_raw(m, i))
    return Path(path)


def write_flat(path, m, idx, **kw):
    """An MCAP by the mcap package's writer (CDR bytes by rosbags' serialiser), unchunked unless
    ``kw`` say otherwise."""
    msgdef, _ = B.typestore().generate_msgdef(B.JOINT_JET, ros_version=2)
    kw = {"use_chunking": False, "compression": CompressionType.NONE, **kw}
    with open(path, "wb") as fh:
        w = McapWriter(fh, **kw)
        w.start(profile="ros2", library="test")
        sid = w.register_schema(B.JOINT_JET, "ros2msg", msgdef.encode())
        cid = w.register_channel("/joint_jet", "cdr", sid)
        for i in idx:
            lt = int(m["t"][i]) + 7
            w.add_message(cid, log_time=lt, publish_time=lt, data=jet_raw(m, i), sequence=i)
        w.finish()
    return Path(path)


def data_ends(raw: bytes, m, idx) -> list[int]:
    """File offset where each message's CDR bytes end (uncompressed files: found by search)."""
    ends, p = [], 0
    for i in idx:
        cdr = jet_raw(m, i)
        p = raw.index(cdr, p) + len(cdr)
        ends.append(p)
    return ends


def chunk_spans(path):
    """[(start, end, log time start, log time end)] of the chunks, by the mcap package."""
    with open(path, "rb") as f:
        s = make_reader(f).get_summary()
    return sorted(
        (
            c.chunk_start_offset,
            c.chunk_start_offset + c.chunk_length,
            c.message_start_time,
            c.message_end_time,
        )
        for c in s.chunk_indexes
    )


def in_chunk(m, span) -> list[int]:
    lt = m["t"] + 7
    return np.flatnonzero((lt >= span[2]) & (lt <= span[3])).tolist()


def analysed(bag, tmp_path, name):
    """(summary, CSV values (rows, 3), CSV stamps and links) of analysing ``bag``."""
    csv = tmp_path / f"{name}.csv"
    s = B.analyze_bag(str(bag), csv=str(csv), jerk_limit=LIMIT)
    vals = np.genfromtxt(csv, delimiter=",", skip_header=1, usecols=(2, 3, 4))
    keys = [tuple(r.split(",")[:2]) for r in csv.read_text().splitlines()[1:]]
    return s, vals.reshape(-1, 3), keys


def assert_same(got, want):
    (sg, vg, kg), (sw, vw, kw) = got, want
    assert sg.messages == sw.messages and sg.analysed == sw.analysed
    assert kg == kw
    np.testing.assert_allclose(vg, vw, rtol=1e-12, atol=0)
    for link in sw.links:
        assert sg.links[link].max_jerk == pytest.approx(sw.links[link].max_jerk, rel=1e-12)
        assert sg.links[link].violations == sw.links[link].violations


def test_bare_mcap_equals_rosbag2_bag(model, motion, tmp_path):
    """A bare file by mcap_ros2 (own CDR serialiser, zstd chunks) analyses like the same messages
    in a rosbags-written rosbag2 bag, and like an sqlite3 one; a bag directory whose
    metadata.yaml is gone reads like the bag."""
    idx = range(N)
    bare = write_ros2(tmp_path / "bare.mcap", motion, idx)
    assert len(chunk_spans(bare)) > 20
    ref = analysed(write_rosbags(tmp_path / "rb", motion, idx), tmp_path, "rb")
    assert ref[0].messages == ref[0].analysed == N
    assert_same(analysed(bare, tmp_path, "bare"), ref)
    assert_same(
        analysed(
            write_rosbags(tmp_path / "sq", motion, idx, StoragePlugin.SQLITE3), tmp_path, "sq"
        ),
        ref,
    )
    nometa = tmp_path / "nometa"
    shutil.copytree(tmp_path / "rb", nometa)
    (nometa / "metadata.yaml").unlink()
    assert_same(analysed(nometa, tmp_path, "nometa"), ref)
    assert analysed(nometa, tmp_path, "nometa")[0].damage == []


LINE = re.compile(
    r"warning: (\S+): truncated at byte (\d+): analysed (\d+) messages up to t = ([0-9.]+) s; "
    r"(\d+) bytes unreadable$"
)


def summary_start(path) -> int:
    with open(path, "rb") as f:
        f.seek(-(FOOTER_SIZE + MAGIC_SIZE), 2)
        footer = next(StreamReader(f, skip_magic=True).records)
    assert isinstance(footer, Footer)
    return footer.summary_start


def test_truncated_bare_mcap_is_analysed_up_to_the_cut(model, motion, tmp_path, capsys):
    """Cut inside a chunk, at a chunk's end, inside the summary, inside the footer, right after
    the header: the intact chunks are analysed, like a clean file of their messages."""
    bare = write_ros2(tmp_path / "full.mcap", motion, range(N))
    raw = bare.read_bytes()
    spans = chunk_spans(bare)
    mid, summ = spans[len(spans) // 2], summary_start(bare)
    cases = [  # (name, cut, the damage's byte offset: the start of the record the cut is in)
        ("in_chunk", (mid[0] + mid[1]) // 2, mid[0]),
        ("chunk_end", mid[1], mid[1]),
        ("in_summary", summ + 30, None),
        ("in_footer", len(raw) - 12, None),
    ]
    for name, cut, at in cases:
        f = tmp_path / f"{name}.mcap"
        f.write_bytes(raw[:cut])
        intact = [i for s in spans if s[1] <= cut for i in in_chunk(motion, s)]
        assert intact == list(range(len(intact)))
        assert main(["analyze", str(f), "--jerk-limit", str(LIMIT)]) == 0, name
        err = capsys.readouterr().err.strip()
        m = LINE.search(err)
        assert m and len(err.splitlines()) == 1, (name, err)
        file, b, k, t, unread = m.groups()
        assert file == f.name and int(k) == len(intact)
        assert int(b) == at if at is not None else summ <= int(b) < cut
        assert int(unread) == cut - int(b)
        assert float(t) == pytest.approx((motion["t"][intact[-1]] - T0) * 1e-9, abs=1e-6)
        clean = write_ros2(tmp_path / f"{name}_clean.mcap", motion, intact)
        assert_same(analysed(f, tmp_path, name), analysed(clean, tmp_path, f"{name}_clean"))
    assert len(intact) == N  # the summary and footer cuts lose no message
    # right after the header: nothing to analyse, exit status 3
    f = tmp_path / "after_header.mcap"
    f.write_bytes(raw[: spans[0][0]])
    assert main(["analyze", str(f)]) == EXIT_DAMAGED
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert f"error: {f.name}: truncated at byte {spans[0][0]}: analysed 0 messages" in err
    assert "nothing to analyse" in err


CORRUPT = re.compile(
    r"warning: (\S+): corrupt chunk at byte (\d+) skipped( \(and 1 more damaged places\))?: "
    r"analysed (\d+) messages up to t = ([0-9.]+) s; (\d+) bytes unreadable$"
)


@pytest.mark.parametrize("index", ["indexed", "no_message_index"])
@pytest.mark.parametrize("footer", ["intact", "cut"])
def test_flipped_byte_skips_its_chunk(model, motion, tmp_path, capsys, footer, index):
    """A flipped byte in a zstd chunk: its CRC fails, the chunk is skipped, the others are
    analysed in order, like a clean file without that chunk's messages (the chunk reader through
    the summary or the message indexes; without message indexes, the record scan)."""
    if index == "indexed":
        bare = write_ros2(tmp_path / "full.mcap", motion, range(N))
    else:
        bare = write_flat(
            tmp_path / "full.mcap",
            motion,
            range(N),
            use_chunking=True,
            chunk_size=8000,
            compression=CompressionType.ZSTD,
            index_types=IndexType.CHUNK,
        )
    spans = chunk_spans(bare)
    bad = spans[len(spans) // 3]
    raw = bytearray(bare.read_bytes())
    raw[(bad[0] + bad[1]) // 2] ^= 0x40
    if footer == "cut":
        raw = raw[:-12]
    f = tmp_path / "flipped.mcap"
    f.write_bytes(bytes(raw))
    lost = set(in_chunk(motion, bad))
    kept = [i for i in range(N) if i not in lost]
    assert 0 < len(lost) < 100
    assert main(["analyze", str(f), "--jerk-limit", str(LIMIT)]) == 0
    err = capsys.readouterr().err.strip()
    m = CORRUPT.search(err)
    assert m and len(err.splitlines()) == 1, err
    name, b, more, k, t, unread = m.groups()
    assert (name, int(b), int(k)) == (f.name, bad[0], len(kept))
    assert float(t) == pytest.approx((motion["t"][-1] - T0) * 1e-9, abs=1e-6)
    if footer == "intact":
        assert more is None and int(unread) == bad[1] - bad[0]
    else:
        assert more and int(unread) > bad[1] - bad[0]
    clean = write_ros2(tmp_path / "clean.mcap", motion, kept)
    assert_same(analysed(f, tmp_path, "flipped"), analysed(clean, tmp_path, "clean"))


def test_unchunked_mcap_cut_mid_message(model, motion, tmp_path, capsys):
    """An unchunked file by the mcap package's writer, cut in the middle of a message: the
    messages before it are analysed."""
    path = write_flat(tmp_path / "flat.mcap", motion, range(N))
    raw = path.read_bytes()
    ends = data_ends(raw, motion, range(N))
    k = 1234
    cut = ends[k] - 20  # inside message k's CDR bytes
    f = tmp_path / "flat_cut.mcap"
    f.write_bytes(raw[:cut])
    assert main(["analyze", str(f), "--jerk-limit", str(LIMIT)]) == 0
    m = LINE.search(capsys.readouterr().err.strip())
    record_start = ends[k] - len(jet_raw(motion, k)) - 31  # Message record: 9 + 22 byte header
    assert m and m.group(1, 2, 3, 5) == (
        f.name,
        str(record_start),
        str(k),
        str(cut - record_start),
    )
    clean = write_ros2(tmp_path / "clean.mcap", motion, range(k))
    got, want = analysed(f, tmp_path, "cut"), analysed(clean, tmp_path, "clean")
    assert got[0].messages == k
    assert_same(got, want)
    # intact, it reads like the chunked file of the same messages
    full = write_ros2(tmp_path / "full.mcap", motion, range(N))
    assert_same(analysed(path, tmp_path, "flat"), analysed(full, tmp_path, "full"))


def test_rosbags_bag_cut_inside_its_last_chunk(model, motion, tmp_path, capsys):
    """A rosbags-written rosbag2 MCAP bag (uncompressed 1 MiB chunks, metadata.yaml present) cut
    inside its second chunk: rosbags refuses it, the complete messages of the cut chunk are
    read too (an uncompressed chunk's records need no decompression)."""
    n = 3000
    m = dict(motion)
    m["t"] = T0 + np.arange(n, dtype=np.int64) * 1_000_000
    m["q"] = np.resize(motion["q"], (n, 7))
    m["d"] = np.resize(motion["d"], (n, 3, 7))
    bag = write_rosbags(tmp_path / "rb", m, range(n))
    (mc,) = bag.glob("*.mcap")
    spans = chunk_spans(mc)
    assert len(spans) == 2
    raw = mc.read_bytes()
    ends = data_ends(raw, m, range(n))
    cut = (spans[1][0] + spans[1][1]) // 2
    k = sum(e <= cut for e in ends)
    assert len(in_chunk(m, spans[0])) < k < n
    mc.write_bytes(raw[:cut])
    assert main(["analyze", str(bag)]) == 0
    got = LINE.search(capsys.readouterr().err.strip())
    assert got and got.group(1, 2, 3) == (mc.name, str(ends[k - 1]), str(k))
    clean = write_rosbags(tmp_path / "clean", m, range(k))
    assert_same(analysed(bag, tmp_path, "cut"), analysed(clean, tmp_path, "clean"))


def test_directory_of_split_files_without_metadata(model, motion, tmp_path, capsys):
    """A killed recorder's split bag: run_1, run_2 complete, run_10 cut (files in number
    order, not name order) and no metadata.yaml."""
    d = tmp_path / "run"
    d.mkdir()
    parts = {
        "run_1.mcap": range(0, 600),
        "run_2.mcap": range(600, 1300),
        "run_10.mcap": range(1300, N),
    }
    for name, idx in parts.items():
        write_ros2(d / name, motion, idx)
    last = d / "run_10.mcap"
    spans = chunk_spans(last)
    cut = (spans[3][0] + spans[3][1]) // 2
    intact = list(range(1300)) + [i for s in spans[:3] for i in in_chunk(motion, s)]
    last.write_bytes(last.read_bytes()[:cut])
    assert main(["analyze", str(d)]) == 0
    got = LINE.search(capsys.readouterr().err.strip())
    assert got and got.group(1, 2, 3) == ("run_10.mcap", str(spans[3][0]), str(len(intact)))
    clean = write_ros2(tmp_path / "clean.mcap", motion, intact)
    assert_same(analysed(d, tmp_path, "split"), analysed(clean, tmp_path, "clean"))


def test_outputs_are_renamed_when_complete_and_kept_after_an_error(
    model, motion, tmp_path, monkeypatch
):
    """--out, --csv, --plot: an error mid-run leaves the earlier outputs untouched and the
    partial ones, readable up to the last sample written, in NAME.partial/; a complete run
    replaces them; a damaged bag with nothing in it leaves nothing behind."""
    from hyperkin_ros.bag import compute

    bag = write_ros2(tmp_path / "in.mcap", motion, range(N))
    out, csv, png = tmp_path / "o", tmp_path / "o.csv", tmp_path / "o.png"
    kw = dict(out=str(out), csv=str(csv), plot=str(png), chunk=500, overwrite=True)
    B.analyze_bag(str(bag), **kw)
    before = {p: p.read_bytes() for p in (csv, png, *out.iterdir())}
    assert sorted(x.name for x in tmp_path.iterdir() if "partial" in x.name) == []

    real, calls = compute.LinkStep.__call__, []

    def failing(self, *a):
        calls.append(1)
        if len(calls) == 3:
            raise ValueError("disk on fire")
        return real(self, *a)

    monkeypatch.setattr(compute.LinkStep, "__call__", failing)
    with pytest.raises(ValueError, match="disk on fire"):
        B.analyze_bag(str(bag), **kw)
    monkeypatch.setattr(compute.LinkStep, "__call__", real)
    assert {p: p.read_bytes() for p in (csv, png, *out.iterdir())} == before
    part_bag, part_csv = tmp_path / "o.partial" / "o", tmp_path / "o.csv.partial" / "o.csv"
    from rosbags.rosbag2 import Reader

    with Reader(part_bag) as r:
        counts = {c.topic: c.msgcount for c in r.connections}
        stamps = [t for c, t, _ in r.messages() if c.topic == B.BOUNDS_TOPIC]
    assert counts == {B.FIELDS_TOPIC: 1000, B.BOUNDS_TOPIC: 1000}
    assert stamps == (motion["t"][:1000] + 7).tolist()
    links = len(model.link_names) - 1
    assert csv.read_text().splitlines()[: 1 + 1000 * links] == part_csv.read_text().splitlines()
    assert not (tmp_path / "o.png.partial").exists()

    # a complete run replaces the outputs and removes the partial ones it finds
    B.analyze_bag(str(bag), **dict(kw, jerk_limit=LIMIT))
    assert csv.read_bytes() != before[csv] and len(csv.read_text().splitlines()) == 1 + N * links
    assert sorted(x.name for x in tmp_path.iterdir() if "partial" in x.name) == []

    # nothing analysed (the first chunk cut; a channel but no complete message): no output is
    # touched, nothing left behind
    flat = write_flat(tmp_path / "flat.mcap", motion, range(3))
    flat.write_bytes(flat.read_bytes()[: data_ends(flat.read_bytes(), motion, range(1))[0] - 9])
    first = tmp_path / "first.mcap"
    first.write_bytes(bag.read_bytes()[: chunk_spans(bag)[0][1] - 5])
    now = {p: p.read_bytes() for p in (csv, png, *out.iterdir())}
    for cut, what in ((first, "nothing to analyse"), (flat, "nothing could be analysed")):
        with pytest.raises(DamagedBag, match=what):
            B.analyze_bag(str(cut), **kw)
        assert {p: p.read_bytes() for p in (csv, png, *out.iterdir())} == now
        assert sorted(x.name for x in tmp_path.iterdir() if "partial" in x.name) == []


def test_replay_of_a_cut_bare_file_publishes_the_intact_messages(motion, tmp_path, context):
    """``hyperkin replay`` of a bare file cut inside a chunk: the intact messages, in order, then
    the damage line."""
    import threading
    import time

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    from hyperkin_msgs.msg import JointJet
    from hyperkin_ros.bag.replay import replay_bag

    bare = write_ros2(tmp_path / "full.mcap", motion, range(600))
    spans = chunk_spans(bare)
    cut = (spans[10][0] + spans[10][1]) // 2
    intact = [i for s in spans[:10] for i in in_chunk(motion, s)]
    f = tmp_path / "cut.mcap"
    f.write_bytes(bare.read_bytes()[:cut])
    node = rclpy.create_node("salvage_listener", context=context)
    got = []
    qos = QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE
    )
    node.create_subscription(JointJet, "/salvage_jet", lambda m: got.append(m.seq), qos)
    ex = SingleThreadedExecutor(context=context)
    ex.add_node(node)
    stop = threading.Event()

    def spin():
        while not stop.is_set():
            ex.spin_once(timeout_sec=0.05)

    th = threading.Thread(target=spin)
    th.start()
    lines = []
    try:
        stats = replay_bag(
            str(f),
            rate=20.0,
            out_topic="/salvage_jet",
            wait_subscribers=1,
            context=context,
            log=lines.append,
        )
        for _ in range(100):
            if len(got) >= len(intact):
                break
            time.sleep(0.05)
    finally:
        stop.set()
        th.join()
        ex.shutdown()
        node.destroy_node()
    assert stats["published"] == len(intact) and got == [i + 1 for i in intact]
    assert lines[-1] == (
        f"warning: cut.mcap: truncated at byte {spans[10][0]}: replayed {len(intact)} messages "
        f"up to t = {(motion['t'][intact[-1]] - T0) * 1e-9:.6f} s; "
        f"{cut - spans[10][0]} bytes unreadable"
    )


def test_random_damage_is_salvage_or_one_line(motion, tmp_path):
    """Random bit flips and cuts of files of four writers (zstd and plain chunks, unchunked,
    rosbags'): never a traceback; the analysis' batches and the per-message iteration
    (replay, check-trajectory) read the same messages."""
    import random

    from hyperkin_ros.bag.decoding import read_joint_samples

    srcs = [
        write_ros2(tmp_path / "a.mcap", motion, range(400), chunk_size=4000),
        write_ros2(tmp_path / "c.mcap", motion, range(300), 3000, CompressionType.NONE),
        write_flat(tmp_path / "b.mcap", motion, range(300)),
        next(write_rosbags(tmp_path / "rb", motion, range(300)).glob("*.mcap")),
    ]
    rng = random.Random(7)
    outcomes = {"read": 0, "damaged": 0}
    for _ in range(150):
        raw = bytearray(rng.choice(srcs).read_bytes())
        for _ in range(rng.randint(0, 3)):
            raw[rng.randrange(len(raw))] ^= 1 << rng.randrange(8)
        if rng.random() < 0.6:
            raw = raw[: rng.randrange(len(raw))]
        f = tmp_path / "x.mcap"
        f.write_bytes(bytes(raw))
        try:
            r = B.open_reader(f)
            try:
                conns = B.joint_connection(r)
                chunks = list(read_joint_samples(r, conns, motion["names"], path=f))
                it = list(B.iter_raw(r, conns, f))
            finally:
                r.close()
        except ValueError as exc:
            assert "\n" not in str(exc) and str(f.name) in str(exc)
            outcomes["damaged"] += 1
            continue
        lt = np.concatenate([c.log_times for c in chunks]) if chunks else np.zeros(0)
        assert lt.tolist() == [t for t, _ in it]
        outcomes["read"] += 1
    assert outcomes["read"] > 100 and outcomes["damaged"] > 0
