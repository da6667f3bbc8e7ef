"""Reading a JointJet MCAP as a rosbag2 bag, as a bare file, and as a bare file without its footer
(a killed recorder), side by side: open to decoded arrays, the same decoder for all.

* rosbag2 dir: the chunk reader (``hyperkin_ros.bag.mcap_reader``) and ``rosbags``' Reader;
* bare file: :class:`~hyperkin_ros.bag.mcap_files.McapBag` through the summary and the chunk
  reader, and record by record (its fallback for files without message indexes);
* bare file cut 4000 bytes before its end: McapBag finds the chunks and their message indexes
  from the records and reads them with the chunk reader;
* the ``mcap`` package's public ``make_reader(...).iter_messages()`` on the bare file.

    python benchmarks/bench_bag_salvage.py [SECONDS]   (SECONDS of 1 kHz samples, default 600)
"""

import shutil
import sys
import tempfile
import time
from pathlib import Path


from hyperkin_ros import bag as B
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_bag import generate  # noqa: E402
from bench_bag_io import read_mcap_file  # noqa: E402


def read(path, names, chunk_reader=True):
    r = B.open_reader(path)
    try:
        conns = B.joint_connection(r)
        n = sum(
            len(ch.stamps)
            for ch in B.read_joint_samples(r, conns, names, chunk_reader=chunk_reader, path=path)
        )
        return n, len(r.damage)
    finally:
        r.close()


def read_mcap_public(path, names):
    return read_mcap_file(path, names), 0


def main():
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 600
    names = KinematicModel.from_urdf(bundled_urdf()).joint_names
    d = Path(tempfile.mkdtemp(prefix="bench_salvage_"))
    try:
        n = generate(d / "jet", seconds, kind="jet")
        (f,) = (d / "jet").glob("*.mcap")
        shutil.copy(f, d / "bare.mcap")
        raw = f.read_bytes()
        (d / "cut.mcap").write_bytes(raw[: len(raw) - 4000])
        print(f"{n} JointJet samples, {len(raw) / 1e6:.0f} MB")
        cases = [
            ("rosbag2 dir, chunk reader", lambda: read(d / "jet", names)),
            ("rosbag2 dir, rosbags Reader", lambda: read(d / "jet", names, False)),
            ("bare .mcap, McapBag + chunk reader", lambda: read(d / "bare.mcap", names)),
            ("bare .mcap, McapBag record by record", lambda: read(d / "bare.mcap", names, False)),
            ("bare .mcap without footer, McapBag", lambda: read(d / "cut.mcap", names)),
            ("bare .mcap, mcap iter_messages", lambda: read_mcap_public(d / "bare.mcap", names)),
        ]
        for label, fn in cases:
            s = time.perf_counter()
            k, damage = fn()
            dt = time.perf_counter() - s
            print(f"{label:40s} {k:8d} msgs {damage} damaged  {dt:6.2f} s  {k / dt:10,.0f} msg/s")
    finally:
        shutil.rmtree(d)


if __name__ == "__main__":
    main()
