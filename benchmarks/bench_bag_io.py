"""The bag's hand-written MCAP reader and writer against the public library paths, side by side in
one run.

hyperkin_ros.bag keeps :mod:`~hyperkin_ros.bag.mcap_reader` and
:mod:`~hyperkin_ros.bag.mcap_writer` only while each is >= 2x faster end to end than
the public path; this measures it.

* read: a generated JointJet MCAP bag from open to decoded arrays (the same decoder
  for all three): the chunk reader; ``rosbags``' public ``Reader.messages()``; the
  ``mcap`` package's public ``make_reader(...).iter_messages()``.
* write: pre-encoded MotionFieldArray + JerkBoundArray messages (what analyze writes,
  two per sample) from first byte to a closed bag: the hand-written writer;
  ``rosbags``' public ``Writer.write()`` per message; the ``mcap`` package's public
  ``Writer.add_message()`` per message (no chunk compression in any).
* analyze: ``analyze_bag --out`` on the same bag, the hand-written writer against
  ``rosbags``' Writer, and ``analyze_bag`` without output, the chunk reader against
  ``rosbags``' Reader (the same steps otherwise).

    python benchmarks/bench_bag_io.py [SECONDS] [--rounds R]
        (SECONDS of 1 kHz samples, default 600; wall and CPU seconds (all threads), medians)
"""

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from hyperkin_ros import bag as B
from hyperkin_ros.bag import steps, writing
from hyperkin_ros.bag.decoding import Decoder, decode_batches
from hyperkin_ros.bag.encoding import OutputEncoder
from hyperkin_ros.bag.mcap_writer import McapBagWriter
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_bag import generate  # noqa: E402


def read_chunks(bag, names):
    r = B.open_reader(bag)
    try:
        conns = B.joint_connection(r)
        return sum(
            len(ch.stamps)
            for ch in B.read_joint_samples(r, conns, names, chunk_reader=True, path=bag)
        )
    finally:
        r.close()


def read_rosbags(bag, names):
    r = B.open_reader(bag)
    try:
        conns = B.joint_connection(r)
        return sum(
            len(ch.stamps)
            for ch in B.read_joint_samples(r, conns, names, chunk_reader=False, path=bag)
        )
    finally:
        r.close()


def read_mcap(bag, names):
    (f,) = Path(bag).glob("*.mcap")
    return read_mcap_file(f, names)


def read_mcap_file(f, names):
    """JointJet samples of one .mcap file read through the ``mcap`` package's public
    ``iter_messages`` and decoded as the bag tools do (also used by bench_bag_salvage.py)."""
    from mcap.reader import make_reader

    def batches(it, size=20000):
        times, raws = [], []
        for _, _, m in it:
            times.append(m.log_time)
            raws.append(m.data)
            if len(raws) >= size:
                yield np.array(times, np.int64), None, raws
                times, raws = [], []
        if raws:
            yield np.array(times, np.int64), None, raws

    with open(f, "rb") as fh:
        it = make_reader(fh).iter_messages(topics=["/joint_jet"], log_time_order=True)
        dec = Decoder(B.JOINT_JET, names, 3)
        return sum(len(ch.stamps) for ch in decode_batches(dec, batches(it), 20000))


def messages(model, k):
    """Encoded (log times, [rows per topic]) of k samples, and the encoder's parts."""
    links = model.link_names[1:]
    enc = OutputEncoder(links, 3, model.root, False, True)
    rng = np.random.default_rng(1)
    rows = []
    for p in enc.parts:
        r = np.tile(p.template, (k, 1))
        n_dbl = (p.size - 4) // 8
        r[:, 12 : 12 + 8 * min(n_dbl - 2, 64)] = rng.integers(
            0, 255, (k, 8 * min(n_dbl - 2, 64)), np.uint8
        )
        rows.append(r)
    return np.arange(k, dtype=np.int64) * 1_000_000 + 1_700_000_000_000_000_000, rows, enc


def write_own(path, lt, rows, enc):
    from hyperkin_ros.bag.msgtypes import typestore

    w = McapBagWriter(
        path, [(p.topic, p.msgtype, p.size, p.width) for p in enc.parts], typestore()
    )

    def fill(s, e, views):
        for v, r in zip(views, rows):
            v[:, : r.shape[1]] = r[s:e]

    for s in range(0, len(lt), 20000):
        w.write(lt[s : s + 20000], lambda a, b, views, s=s: fill(s + a, s + b, views))
    w.close()


def write_rosbags(path, lt, rows, enc):
    from rosbags.rosbag2 import StoragePlugin, Writer

    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = [w.add_connection(p.topic, p.msgtype, typestore=B.typestore()) for p in enc.parts]
        times = lt.tolist()
        for s in range(
            0, len(lt), 20000
        ):  # per batch: all fields, then all bounds (as analyze writes them)
            for c, r in zip(conns, rows):
                for t, row in zip(times[s : s + 20000], r[s : s + 20000]):
                    w.write(c, t, row.data)


def write_mcap(path, lt, rows, enc):
    from mcap.writer import CompressionType, Writer

    Path(path).mkdir()
    ts = B.typestore()
    with open(Path(path) / "out.mcap", "wb") as f:
        w = Writer(f, compression=CompressionType.NONE)
        w.start(profile="ros2", library="bench")
        chans = []
        for p in enc.parts:
            sid = w.register_schema(
                p.msgtype, "ros2msg", ts.generate_msgdef(p.msgtype, ros_version=2)[0].encode()
            )
            chans.append(w.register_channel(p.topic, "cdr", sid, {"offered_qos_profiles": "[]"}))
        times = lt.tolist()
        for s in range(0, len(lt), 20000):
            for c, r in zip(chans, rows):
                for t, row in zip(times[s : s + 20000], r[s : s + 20000]):
                    w.add_message(c, t, row.tobytes(), t)
        w.finish()


def analyze_own(bag, out):
    return B.analyze_bag(bag, out=str(out), jerk_limit=5.0, progress=False).analysed


def analyze_rosbags(bag, out):
    real = steps.open_output
    steps.open_output = lambda path, enc, storage: writing.RosbagsOutput(path, enc, storage)
    try:
        return B.analyze_bag(bag, out=str(out), jerk_limit=5.0, progress=False).analysed
    finally:
        steps.open_output = real


def analyze_chunks(bag, out):
    return B.analyze_bag(bag, jerk_limit=5.0, progress=False).analysed


def analyze_rosbags_reader(bag, out):
    real = steps.read_joint_samples
    steps.read_joint_samples = lambda *a, **kw: real(*a, **kw, chunk_reader=False)
    try:
        return B.analyze_bag(bag, jerk_limit=5.0, progress=False).analysed
    finally:
        steps.read_joint_samples = real


def timed(fn, *args):
    """(wall s, CPU s of the whole process: every thread)."""
    t, c = time.perf_counter(), time.process_time()
    fn(*args)
    return time.perf_counter() - t, time.process_time() - c


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("seconds", nargs="?", type=float, default=600.0)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    model = KinematicModel.from_urdf(bundled_urdf())
    names = model.joint_names
    tmp = Path(tempfile.mkdtemp(prefix="hyperkin_io_"))
    try:
        n = generate(tmp / "in", args.seconds, kind="jet")
        generate(tmp / "warm", 2.0, kind="jet")
        analyze_own(tmp / "warm", tmp / "warm_out")  # compiles the kernels
        k = min(n, 200_000)
        lt, rows, enc = messages(model, k)
        mb = sum(r.nbytes for r in rows) / 2**20
        t = {}
        for rnd in range(args.rounds):
            for name, fn in (
                ("read: chunk reader", read_chunks),
                ("read: rosbags Reader", read_rosbags),
                ("read: mcap reader", read_mcap),
            ):
                t.setdefault(name, []).append(timed(fn, tmp / "in", names))
            for name, fn in (
                ("write: own writer", write_own),
                ("write: rosbags Writer", write_rosbags),
                ("write: mcap Writer", write_mcap),
            ):
                shutil.rmtree(tmp / "w", ignore_errors=True)
                t.setdefault(name, []).append(timed(fn, tmp / "w", lt, rows, enc))
            for name, fn in (
                ("analyze --out: own writer", analyze_own),
                ("analyze --out: rosbags Writer", analyze_rosbags),
                ("analyze: chunk reader", analyze_chunks),
                ("analyze: rosbags Reader", analyze_rosbags_reader),
            ):
                shutil.rmtree(tmp / "a", ignore_errors=True)
                t.setdefault(name, []).append(timed(fn, tmp / "in", tmp / "a"))
            print(
                f"round {rnd}: "
                + ", ".join(
                    f"{k_} {v[-1][0]:.2f} s ({v[-1][1]:.2f} s CPU)" for k_, v in t.items()
                ),
                flush=True,
            )
        med = {k_: statistics.median(x[0] for x in v) for k_, v in t.items()}
        cpu = {k_: statistics.median(x[1] for x in v) for k_, v in t.items()}
        print(
            f"\nread: {n} JointJet messages; write: {2 * k} messages ({mb:.0f} MiB); "
            f"analyze: {n} samples "
            f"(median of {args.rounds} rounds; load average {os.getloadavg()[0]:.1f})"
        )
        for group, base in (
            ("read", "read: chunk reader"),
            ("write", "write: own writer"),
            ("analyze --out", "analyze --out: own writer"),
            ("analyze:", "analyze: chunk reader"),
        ):
            for k_, v in med.items():
                if k_.startswith(group):
                    count = n if group != "write" else 2 * k
                    print(
                        f"  {k_:<32}{v:8.2f} s {count / v:>12,.0f} /s   "
                        f"{v / med[base]:5.2f}x the hand-written  |  CPU {cpu[k_]:7.2f} s "
                        f"{cpu[k_] / cpu[base]:5.2f}x"
                    )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
