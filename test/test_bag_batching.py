"""The bag analysis' outputs do not depend on how its samples are batched: the MCAP writer cuts
chunks of ``rows_per_chunk`` samples whatever the sizes of its write calls (the same file bytes),
a failed fill keeps nothing of its call, and the link stage's pieces (``LinkStep.MAX_BATCH``)
and its split over ``HYPERKIN_THREADS`` threads (from ``LinkStep.SPLIT`` samples) give the same
CSV and output bag at any size and thread count; a bad ``HYPERKIN_THREADS`` is one line."""

import sys
from pathlib import Path

import numpy as np
import pytest

from hyperkin_ros import bag as B
from hyperkin_ros.bag import mcap_writer
from hyperkin_ros.bag.compute import LinkStep

TOPICS = [(B.BOUNDS_TOPIC, B.BOUNDS_TYPE, 44, 44), (B.FIELDS_TOPIC, B.FIELDS_TYPE, 100, 109)]
N = 1000


def _rows(n, seed=0):
    rng = np.random.default_rng(seed)
    lt = 1_700_000_000_000_000_000 + np.cumsum(rng.integers(1, 10**6, n))
    return lt, [rng.integers(0, 256, (n, size), np.uint8) for _, _, size, _ in TOPICS]


def _write(path, calls, lt, rows, fail_at=None):
    """The samples through one writer in calls of the sizes ``calls``; ``fail_at``: the call
    whose fill raises."""
    w = mcap_writer.McapBagWriter(path, TOPICS, B.typestore())
    s = 0
    for i, k in enumerate(calls):

        def fill(a, b, views, s=s, i=i):
            if i == fail_at:
                raise RuntimeError("fill failed")
            for v, r in zip(views, rows):
                v[:, : r.shape[1]] = r[s + a : s + b]

        try:
            w.write(lt[s : s + k], fill)
        except RuntimeError:
            pass
        s += k
    w.close()
    (f,) = Path(path).glob("*.mcap")
    return f


def _messages(f):
    from mcap.reader import make_reader

    with open(f, "rb") as fh:
        rd = make_reader(fh)
        chunks = [c.message_index_offsets for c in rd.get_summary().chunk_indexes]
        fh.seek(0)
        msgs = [(c.topic, m.log_time, m.data) for _, c, m in rd.iter_messages()]
    return msgs, chunks


@pytest.fixture
def small_chunks(monkeypatch):
    """Chunks of a few rows, so that every kind of call boundary occurs."""
    monkeypatch.setattr(mcap_writer, "CHUNK_BYTES", 8 * (44 + 100 + 62))


def test_chunks_do_not_depend_on_the_write_calls(tmp_path, small_chunks):
    lt, rows = _rows(N)
    rng = np.random.default_rng(3)
    cuts = rng.integers(0, 30, 200)
    cuts = cuts[np.cumsum(cuts) < N]
    splits = {
        "one call": [N],
        "chunk-sized": [8] * (N // 8) + [N % 8],
        "ragged": list(cuts) + [N - int(cuts.sum())],
        "ones": [1] * N,
    }
    files = {  # (same bag name: the file name is in the metadata)
        name: _write(tmp_path / name.replace(" ", "_") / "bag", c, lt, rows)
        for name, c in splits.items()
    }
    raw = {name: f.read_bytes() for name, f in files.items()}
    assert len(set(raw.values())) == 1, "the file bytes depend on the write calls"
    msgs, chunks = _messages(files["ragged"])
    expect = [
        (topic, int(lt[i]), bytes(rows[j][i]))
        for i in range(N)
        for j, (topic, _, _, _) in enumerate(TOPICS)
    ]
    assert msgs == expect
    assert len(chunks) == -(-N // 8)  # full chunks of 8 rows, the last one of the rest


def test_a_failed_fill_keeps_nothing_of_its_call(tmp_path, small_chunks):
    lt, rows = _rows(N)
    calls = [13, 5, 40, 7, N - 65]
    f = _write(tmp_path / "failed", calls, lt, rows, fail_at=2)  # samples 18..57 lost
    msgs, _ = _messages(f)
    keep = [i for i in range(N) if not 18 <= i < 58]
    assert [m[1] for m in msgs[::2]] == [int(lt[i]) for i in keep]
    assert [m[2] for m in msgs[::2]] == [bytes(rows[0][i]) for i in keep]


def test_the_caller_may_reuse_its_log_time_buffer(tmp_path, small_chunks):
    """write() keeps no view of ``log_times``: calls of 5 samples from one reused buffer, spoilt
    after each call, give the bag of one call (chunk times and message indexes included)."""
    lt, rows = _rows(N)
    ref = _write(tmp_path / "ref" / "bag", [N], lt, rows).read_bytes()
    w = mcap_writer.McapBagWriter(tmp_path / "reuse" / "bag", TOPICS, B.typestore())
    buf = np.empty(5, np.int64)
    for s in range(0, N, 5):

        def fill(a, b, views, s=s):
            for v, r in zip(views, rows):
                v[:, : r.shape[1]] = r[s + a : s + b]

        buf[:] = lt[s : s + 5]
        w.write(buf, fill)
        buf[:] = -1
    w.close()
    (f,) = (tmp_path / "reuse" / "bag").glob("*.mcap")
    assert f.read_bytes() == ref


def test_link_pieces_and_halves_do_not_change_the_outputs(tmp_path, monkeypatch):
    """A JointState bag (the self-tuned fit hands the link stage one batch per 65 536 samples, so
    pieces are cut) and a JointJet bag: CSV, output bag and summary equal whatever
    ``MAX_BATCH`` and ``SPLIT``."""
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    from bench_bag import generate

    sizes = ((LinkStep.MAX_BATCH, LinkStep.SPLIT, "2"), (997, 300, "3"), (257, 10, "1"))
    for kind, seconds in (("state", 6.0), ("jet", 4.0)):
        bag = tmp_path / kind
        generate(bag, seconds, kind=kind)
        res = []
        for max_batch, split, threads in sizes:
            monkeypatch.setattr(LinkStep, "MAX_BATCH", max_batch)
            monkeypatch.setattr(LinkStep, "SPLIT", split)
            monkeypatch.setenv("HYPERKIN_THREADS", threads)
            run = tmp_path / f"{kind}_{max_batch}"
            out, csv = run / "out", run / "out.csv"  # (the bag name is in its metadata)
            s = B.analyze_bag(bag, out=str(out), csv=str(csv), jerk_limit=5.0, progress=False)
            (f,) = out.glob("*.mcap")
            table = "\n".join(x for x in s.table().splitlines() if not x.startswith("time:"))
            res.append((csv.read_bytes(), f.read_bytes(), table, s.analysed))
        assert res[0][3] == int(seconds * 1000)
        assert res[1] == res[0] and res[2] == res[0], kind


@pytest.mark.parametrize("value", ["0", "two", "-1", "1.5"])
def test_bad_thread_count_is_one_line(tmp_path, monkeypatch, value):
    import subprocess

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    from bench_bag import generate

    bag = tmp_path / "jet"
    generate(bag, 0.2, kind="jet")
    monkeypatch.setenv("HYPERKIN_THREADS", value)
    p = subprocess.run(
        [sys.executable, "-m", "hyperkin_ros.cli", "analyze", str(bag)],
        capture_output=True,
        text=True,
    )
    assert p.returncode != 0 and "Traceback" not in p.stderr
    assert (
        p.stderr.strip()
        .splitlines()[-1]
        .endswith(f"HYPERKIN_THREADS must be an integer >= 1, got {value!r}")
    )
