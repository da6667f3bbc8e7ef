"""hyperkin fleet on a real Dask LocalCluster (worker processes, not threads) and real bags.

Bags are written by rosbags (MCAP JointJet, sqlite3 JointState) and, independently, by the
``mcap`` package's ROS 2 writer (mcap_ros2 serialises the JointState dicts itself), as a bare
``.mcap`` file and as the split file of a directory without metadata.yaml; one rosbag2
directory holds a corrupt MCAP.  The fleet's per-bag files must equal ``hyperkin analyze`` on
the same bag byte for byte, and its summary's numbers are recomputed from the per-sample CSV.
A worker killed with SIGKILL mid-task has its task retried by Dask: every bag once, complete.
"""

import csv
import os
import signal
import subprocess
import sys
import shutil
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from hyperkin_ros import bag as B
from hyperkin_ros.bag.discover import discover_bags
from hyperkin_ros.cli import main
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf

ROOT = Path(__file__).resolve().parent.parent
T0 = 1_700_000_000_000_000_000
RATE = 1000
N = 1200
LIMIT = 2.5  # m/s³: some links exceed it part of the time
JOINT_STATE_MSG = """std_msgs/Header header
string[] name
float64[] position
float64[] velocity
float64[] effort
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""


def multisine(n=N, order=3):
    t = T0 + np.arange(n, dtype=np.int64) * (10**9 // RATE)
    s = (t - T0) * 1e-9
    A, w, ph = np.linspace(0.3, 0.6, 7), np.linspace(1.0, 2.2, 7) * 2, np.arange(7) * 0.3

    def jet(k):
        return A * w**k * np.sin(w * s[:, None] + ph + k * np.pi / 2)

    return t, jet(0), np.stack([jet(k) for k in range(1, order + 1)], axis=1)


def rosbags_bag(path, plugin, msgtype, rows):
    topic = "/joint_jet" if msgtype == B.JOINT_JET else "/joint_states"
    with Writer(path, version=9, storage_plugin=plugin) as w:
        c = w.add_connection(topic, msgtype, typestore=B.typestore())
        for t, raw in rows:
            w.write(c, int(t), raw)
    return path


def mcap_package_file(path, names, t, q, dq):
    """A JointState MCAP written by the mcap package (mcap_ros2 serialises the messages)."""
    from mcap_ros2.writer import Writer as McapWriter

    with open(path, "wb") as f:
        w = McapWriter(f)
        schema = w.register_msgdef("sensor_msgs/msg/JointState", JOINT_STATE_MSG)
        for i in range(len(t)):
            stamp = {"sec": int(t[i] // 10**9), "nanosec": int(t[i] % 10**9)}
            msg = {
                "header": {"stamp": stamp, "frame_id": ""},
                "name": names,
                "position": q[i].tolist(),
                "velocity": dq[i].tolist(),
                "effort": [],
            }
            w.write_message(
                "/joint_states", schema, msg, log_time=int(t[i]), publish_time=int(t[i])
            )
        w.finish()
    return path


@pytest.fixture(scope="module")
def fleet_bags(tmp_path_factory):
    d = tmp_path_factory.mktemp("fleet_bags")
    names = list(KinematicModel.from_urdf(bundled_urdf()).joint_names)
    t, q, dq = multisine()
    jet = ((t[i] + 5, B.encode_joint_jet(int(t[i]), names, q[i], dq[i])) for i in range(N))
    rosbags_bag(d / "jet_run", StoragePlugin.MCAP, B.JOINT_JET, jet)
    shutil.copytree(d / "jet_run", d / "cut_run")  # a recording cut short (no footer)
    cut = next((d / "cut_run").glob("*.mcap"))
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size * 6 // 10])
    js = ((t[i] + 5, B.encode_joint_state(int(t[i]), names, q[i], dq[i, 0])) for i in range(N))
    (d / "site2").mkdir()
    rosbags_bag(d / "site2" / "state_run", StoragePlugin.SQLITE3, B.JOINT_STATE, js)
    mcap_package_file(d / "site2" / "foxglove.mcap", names, t, q, dq[:, 0])
    (d / "killed_rec").mkdir()  # a recorder killed before writing metadata.yaml
    mcap_package_file(d / "killed_rec" / "killed_rec_0.mcap", names, t[:600], q, dq[:, 0])
    few = ((t[i], B.encode_joint_jet(int(t[i]), names, q[i], dq[i])) for i in range(10))
    corrupt = rosbags_bag(d / "corrupt", StoragePlugin.MCAP, B.JOINT_JET, few)
    next(corrupt.glob("*.mcap")).write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 16)
    return d


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def analyze_reference(bag, out_dir):
    """``hyperkin analyze`` of one bag (CSV and output bag): (its one-line error or None, the
    salvage report of a damaged bag)."""
    out_dir.mkdir(parents=True)
    try:
        s = B.analyze_bag(
            bag, jerk_limit=LIMIT, csv=str(out_dir / "bounds.csv"), out=str(out_dir / "fields")
        )
    except ValueError as exc:
        return str(exc), None
    return None, "; ".join(s.damage)


def bag_messages(path):
    with Reader(path) as r:
        return [(c.topic, t, bytes(raw)) for c, t, raw in r.messages()]


def per_link_from_csv(path):
    """Independent per-link numbers from the per-sample CSV: max jerk, its stamp (ns), samples
    over the limit, samples, first and last stamp (ns)."""
    out, stamps = {}, []
    for row in read_csv(path):
        sec, nsec = row["stamp"].split(".")
        t = int(sec) * 10**9 + int(nsec)
        if not stamps or stamps[-1] != t:
            stamps.append(t)
        s = out.setdefault(row["link"], {"max": -1.0, "t": None, "over": 0})
        j = float(row["max_jerk"])
        if j > s["max"]:
            s["max"], s["t"] = j, t
        s["over"] += int(row["exceeded"])
    return out, len(stamps), stamps[0], stamps[-1]


def test_fleet_equals_analyze_per_bag_and_summarises_every_bag_once(fleet_bags, tmp_path, capsys):
    out = tmp_path / "fleet"
    argv = ["fleet", str(fleet_bags), "--out", str(out), "--workers", "2"]
    rc = main(argv + ["--jerk-limit", str(LIMIT), "--csv", "--no-report"])
    cap = capsys.readouterr()
    found = discover_bags([fleet_bags], exclude=out)
    assert [b.name for b in found] == [
        "corrupt",
        "cut_run",
        "jet_run",
        "killed_rec",
        "foxglove",
        "state_run",
    ]
    rows = read_csv(out / "summary.csv")
    refs = {b.name: analyze_reference(b.path, tmp_path / "ref" / b.name) for b in found}
    assert rc == 1 and refs["corrupt"][0] is not None  # one bag failed: its row, not the fleet
    assert refs["cut_run"][1] and not refs["jet_run"][1]  # salvaged up to the cut
    progress = [ln for ln in cap.err.splitlines() if ln.startswith("fleet: ")]
    assert [ln.split(" bags")[0] for ln in progress] == [f"fleet: {k}/6" for k in range(1, 7)]
    links = KinematicModel.from_urdf(bundled_urdf()).link_names[1:]
    counts = Counter(r["bag"] for r in rows)
    for b in found:
        mine = [r for r in rows if r["bag"] == b.name]
        error, damage = refs[b.name]
        if error is not None:  # analyze refuses it: the fleet's row carries that error
            assert counts[b.name] == 1 and mine[0]["status"] == "error"
            assert mine[0]["error"] == error and "\n" not in error
            assert (out / b.name / "error.txt").read_text() == error + "\n"
            continue
        assert [r["link"] for r in mine] == list(links)
        assert {(r["status"], r["error"]) for r in mine} == {
            ("damaged", damage) if damage else ("ok", "")
        }
        ref = tmp_path / "ref" / b.name
        assert (out / b.name / "bounds.csv").read_bytes() == (ref / "bounds.csv").read_bytes()
        assert bag_messages(out / b.name / "fields") == bag_messages(ref / "fields")
        stats, samples, first, last = per_link_from_csv(ref / "bounds.csv")
        period = (last - first) / 1e9 / (samples - 1)
        for r in mine:
            s = stats[r["link"]]
            assert int(r["samples"]) == samples and float(r["duration_s"]) == (last - first) / 1e9
            assert float(r["max_jerk"]) == s["max"] and float(r["limit"]) == LIMIT
            assert float(r["t_max_jerk_s"]) == (s["t"] - first) / 1e9
            assert int(r["samples_over_limit"]) == s["over"]
            assert float(r["seconds_over_limit"]) == pytest.approx(s["over"] * period, rel=1e-9)
    assert sum(int(r["samples_over_limit"] or 0) for r in rows) > 0  # the limit test is exercised
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [b.name for b in found] + ["summary.csv", "summary.parquet"]
    )
    import pyarrow.parquet as pq

    table = pq.read_table(out / "summary.parquet").to_pylist()
    assert [r["bag"] for r in table] == [r["bag"] for r in rows]
    assert [r["max_jerk"] for r in table] == [
        float(r["max_jerk"]) if r["max_jerk"] else None for r in rows
    ]


def jet_bags(d, count, seconds):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_bag import generate

    for i in range(count):
        generate(d / f"long{i}", seconds, kind="jet")
    return d


def test_a_killed_worker_has_its_task_retried_and_each_bag_is_analysed_once(tmp_path):
    """SIGKILL one worker process of a real LocalCluster while it analyses a bag."""
    from distributed import Client, LocalCluster

    from hyperkin_ros.bag.fleet import run_fleet

    bags = jet_bags(tmp_path / "bags", 4, 20)
    out = tmp_path / "fleet"
    opts = B.AnalyzeOptions(jerk_limit=LIMIT)
    res = {}
    with (
        LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
        ) as cluster,
        Client(cluster) as client,
    ):

        def fleet():
            res["r"] = run_fleet(
                [bags],
                out,
                opts,
                scheduler=cluster.scheduler_address,
                files=("bag", "csv", "report"),
                progress=False,
            )

        th = threading.Thread(target=fleet)
        th.start()
        deadline = time.monotonic() + 300
        while not list((out / ".partial").glob("*")) and time.monotonic() < deadline:
            time.sleep(0.05)  # a task has started: its private output directory exists
        busy = {w: sorted(k) for w, k in client.processing().items() if k}
        victim = sorted(busy)[0]
        pid = client.run(os.getpid, workers=[victim])[victim]
        os.kill(pid, signal.SIGKILL)
        th.join(timeout=600)
    r = res["r"]
    names = [f"long{i}" for i in range(4)]
    assert [b["name"] for b in r.bags] == names and {b["status"] for b in r.bags} == {"ok"}
    assert Counter(row["bag"] for row in r.rows) == {n: 8 for n in names}
    rerun = [k.rsplit("-", 1)[1] for k in busy[victim]]
    recs = {b["name"]: b for b in r.bags}
    assert rerun and all(recs[n]["pid"] != pid for n in rerun), (pid, busy, recs)
    assert sorted(p.name for p in out.iterdir()) == sorted(
        names + ["report.html", "summary.csv", "summary.parquet"]
    )
    page = (out / "report.html").read_text()  # the fleet report links every bag's own report
    for n in names:
        assert f'<a href="{n}/report.html">{n}</a>' in page and (out / n / "report.html").is_file()
    ref = tmp_path / "ref"
    assert analyze_reference(bags / rerun[0], ref) == (None, "")
    assert (out / rerun[0] / "bounds.csv").read_bytes() == (ref / "bounds.csv").read_bytes()
    assert len(bag_messages(out / rerun[0] / "fields")) == 2 * 20_000


def test_discovery_of_rosbag2_dirs_split_recordings_and_bare_files(tmp_path):
    d = tmp_path
    for bag in ("a/run", "b/run", "c/rec"):
        (d / bag).mkdir(parents=True)
    (d / "a/run/metadata.yaml").write_text("x")
    (d / "a/run/run_0.mcap").write_bytes(b"")
    (d / "b/run/run_0.mcap").write_bytes(b"")  # split-named, no metadata: one bag
    (d / "b/run/run_1.mcap").write_bytes(b"")
    (d / "c/rec/one.mcap").write_bytes(b"")  # not split names: one bag per file
    (d / "c/rec/two.mcap").write_bytes(b"")
    (d / "c/notes.txt").write_text("")
    (d / "c/.hidden").mkdir()
    (d / "c/.hidden/x.mcap").write_bytes(b"")
    (d / "out/old").mkdir(parents=True)
    (d / "out/old/metadata.yaml").write_text("x")
    found = discover_bags([d, d / "a/run/run_0.mcap"], exclude=d / "out")
    assert [(b.path.relative_to(d).as_posix(), b.name) for b in found] == [
        ("a/run", "a__run"),
        ("b/run", "b__run"),
        ("c/rec/one.mcap", "one"),
        ("c/rec/two.mcap", "two"),
    ]
    with pytest.raises(ValueError, match="does not exist"):
        discover_bags([d / "nope"])
    with pytest.raises(ValueError, match="is not a bag"):
        discover_bags([d / "c/notes.txt"])
    (d / "empty").mkdir()
    with pytest.raises(ValueError, match="no bags found"):
        discover_bags([d / "empty"])


def one_line(capsys, argv):
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    return err[0]


def test_mistakes_are_one_line_before_any_cluster(fleet_bags, tmp_path, capsys):
    out = str(tmp_path / "o")
    assert "does not exist" in one_line(capsys, ["fleet", str(tmp_path / "x"), "--out", out])
    (tmp_path / "empty").mkdir()
    assert "no bags found" in one_line(capsys, ["fleet", str(tmp_path / "empty"), "--out", out])
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='r'><link name='a'/><joint/></robot>")
    line = one_line(capsys, ["fleet", str(fleet_bags), "--out", out, "--urdf", str(bad)])
    assert "urdf" in line.lower()
    line = one_line(capsys, ["fleet", str(fleet_bags), "--out", out, "--workers", "0"])
    assert "--workers must be >= 1" in line
    (tmp_path / "o" / "summary.csv").write_text("")
    assert "--overwrite" in one_line(capsys, ["fleet", str(fleet_bags), "--out", out])
    line = one_line(
        capsys,
        [
            "fleet",
            str(fleet_bags),
            "--out",
            out,
            "--overwrite",
            "--scheduler",
            "tcp://x:1",
            "--workers",
            "2",
        ],
    )
    assert "--workers" in line
    line = one_line(
        capsys,
        [
            "fleet",
            str(fleet_bags),
            "--out",
            out,
            "--overwrite",
            "--scheduler",
            "tcp://127.0.0.1:9",
        ],
    )
    assert "cannot connect to the Dask scheduler 'tcp://127.0.0.1:9'" in line


def test_without_dask_it_says_how_to_install_it(fleet_bags, tmp_path):
    code = (
        "import sys; sys.modules['distributed'] = None; sys.modules['dask'] = None\n"
        "from hyperkin_ros.cli import main\n"
        f"sys.exit(main(['fleet', {str(fleet_bags)!r}, '--out', {str(tmp_path / 'o')!r}]))\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1, p.stderr
    assert "pip install 'hyperkin_ros[fleet]'" in lines[0]
    assert not (tmp_path / "o").exists()


def test_summary_files_without_pyarrow_only_csv(tmp_path, monkeypatch):
    from hyperkin_ros.bag.fleet import COLUMNS, error_row, write_summary_csv, write_summary_parquet

    rows = [error_row("b", "/x/b", "iiwa7", "cannot read bag '/x/b': bad, \"quoted\"")]
    write_summary_csv(rows, tmp_path / "s.csv")
    back = read_csv(tmp_path / "s.csv")
    assert list(back[0]) == list(COLUMNS) and back[0]["error"] == rows[0]["error"]
    assert back[0]["status"] == "error" and back[0]["samples"] == "" and back[0]["link"] == ""
    assert write_summary_parquet(rows, tmp_path / "s.parquet") is True
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    assert write_summary_parquet(rows, tmp_path / "t.parquet") is False
    assert not (tmp_path / "t.parquet").exists()


def test_local_workers_share_out_the_link_threads(monkeypatch):
    """Each LocalCluster worker process gets HYPERKIN_THREADS = the CPUs shared out over the
    workers, at least 2 (the two-half split), so threads do not grow as workers × CPUs; an
    explicit HYPERKIN_THREADS is passed through."""
    from hyperkin_ros import _jit
    from hyperkin_ros.bag.fleet import link_threads, open_client

    monkeypatch.delenv("HYPERKIN_THREADS", raising=False)
    cpus = _jit.worker_threads()
    assert link_threads(1) == max(2, cpus) and link_threads(10_000) == 2
    assert link_threads(2) == max(2, cpus // 2)
    monkeypatch.setenv("HYPERKIN_THREADS", "3")
    assert link_threads(64) == 3
    monkeypatch.delenv("HYPERKIN_THREADS")
    with open_client(workers=2) as client:
        got = client.run(lambda: os.environ.get("HYPERKIN_THREADS"))
    assert sorted(got.values()) == [str(max(2, cpus // 2))] * 2, got


def test_a_bad_thread_count_is_one_line_before_any_cluster(
    fleet_bags, tmp_path, capsys, monkeypatch
):
    monkeypatch.setenv("HYPERKIN_THREADS", "0")
    line = one_line(capsys, ["fleet", str(fleet_bags), "--out", str(tmp_path / "o")])
    assert "HYPERKIN_THREADS must be an integer >= 1, got '0'" in line
    assert not (tmp_path / "o").exists()
