"""sha256 of everything ``hyperkin analyze`` writes for a bag: CSV, summary table, output MCAP
(its bytes, and its messages — topic, log and publish time, data, in file order — which do not
depend on how the file is cut into chunks).

    python benchmarks/bag_outputs_digest.py BAG OUTDIR [--drop-column NAME]

Run with PYTHONPATH pointing at a checkout to compare two checkouts' outputs byte for byte
(``--drop-column``: leave a CSV column out of the CSV digest, e.g. one added since).
"""

import argparse
import csv
import hashlib
import io
import shutil
from pathlib import Path


def _sha(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()[:16]


def _messages_sha(path) -> str:
    from mcap.reader import make_reader

    h, n = hashlib.sha256(), 0
    with open(path, "rb") as fh:
        for _, channel, m in make_reader(fh).iter_messages(log_time_order=False):
            h.update(channel.topic.encode() + m.log_time.to_bytes(8, "little"))
            h.update(m.publish_time.to_bytes(8, "little") + m.data)
            n += 1
    return f"{h.hexdigest()[:16]} {n}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("bag")
    ap.add_argument("outdir", type=Path)
    ap.add_argument("--drop-column", action="append", default=[])
    args = ap.parse_args()
    from hyperkin_ros import bag as B

    shutil.rmtree(args.outdir, ignore_errors=True)
    args.outdir.mkdir(parents=True)
    out, csvp = args.outdir / "out", args.outdir / "out.csv"
    s = B.analyze_bag(args.bag, out=str(out), csv=str(csvp), jerk_limit=5.0, progress=False)
    raw = csvp.read_bytes()
    if args.drop_column:
        rows = list(csv.reader(io.StringIO(raw.decode())))
        keep = [i for i, c in enumerate(rows[0]) if c not in args.drop_column]
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        for r in rows:
            w.writerow([r[i] for i in keep])
        raw = buf.getvalue().encode()
    (mcap,) = out.glob("*.mcap")
    table = "\n".join(line for line in s.table().splitlines() if not line.startswith("time:"))
    print(B.__file__)
    print("csv    ", _sha(raw), len(raw))
    print("summary", _sha(table.encode()))
    print("mcap   ", _sha(mcap.read_bytes()), mcap.stat().st_size)
    print("msgs   ", _messages_sha(mcap))
    print("meta   ", _sha((out / "metadata.yaml").read_bytes()))


if __name__ == "__main__":
    main()
