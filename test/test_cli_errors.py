"""Errors for people: every console script, given bad input of any kind (a missing file, a
directory, an empty file, a non-bag, NaN, wrong option values), prints ONE line on stderr, no
traceback, and exits with its status (2 for ``hyperkin`` mistakes, 1 for ``hyperkin_node``
refusing to start).

Each case runs the real console script (``hyperkin``, ``hyperkin_node``) as a subprocess in a
directory of test files (relative names, so the messages are exact); the cases run four at a
time.
"""

import os
import shutil
import subprocess
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from hyperkin_ros import bag as B
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf

PLANAR = Path(__file__).parent / "urdf" / "planar_2r.urdf"  # joints joint1, joint2
IIWA = KinematicModel.from_urdf(bundled_urdf())
LINKS = ", ".join(IIWA.link_names)
N = 50
TRAJ = """joint_names: [{names}]
points:
- positions: [0, 0, 0, 0, 0, 0, 0]
  time_from_start: {{sec: 0, nanosec: 0}}
- positions: [0.5, 0.2, 0, 0, 0, 0, 0]
  time_from_start: {{sec: {end}, nanosec: 0}}
"""

E_F = "hyperkin fields: error: "
E_A = "hyperkin analyze: error: "
E_R = "hyperkin replay: error: "
E_C = "hyperkin check-trajectory: error: "
E_N = "hyperkin_node: refusing to start: "
Q7 = "0,0,0,0,0,0,0"
NODE = ["hyperkin_node", "--ros-args", "-p", "use_bundled_model:=true"]

# (argv, exit status, the one stderr line)
CASES = [
    (["hyperkin"], 2, "hyperkin: error: the following arguments are required: command "
     "(see hyperkin --help)"),
    (["hyperkin", "fields", "--q", Q7, "--d", "0=1,2"], 2,
     E_F + "argument --d: derivative order must be >= 1 (1 = velocity), got 0 in '0=1,2' "
     "(see hyperkin fields --help)"),
    (["hyperkin", "fields", "--q", Q7, "--order", "x"], 2,
     E_F + "argument --order: invalid int value: 'x' (see hyperkin fields --help)"),
    (["hyperkin", "fields", "--q", Q7, "--urdf", "adir"], 2,
     E_F + "URDF path 'adir' is a directory, not a URDF file"),
    (["hyperkin", "fields", "--q", Q7, "--urdf", "missing.urdf"], 2,
     E_F + "URDF file not found: 'missing.urdf' (nor is it an XML string)"),
    (["hyperkin", "fields", "--q", Q7, "--urdf", "empty.urdf"], 2,
     E_F + "URDF empty.urdf is not well-formed XML: Document is empty, line 1, column 1 "
     "(<string>, line 1)"),
    (["hyperkin", "fields", "--q", "nan,0,0,0,0,0,0"], 2,
     E_F + "q has a non-finite value at index (0,) (joint 'iiwa_joint_1')"),
    (["hyperkin", "symbolic", "--link", "0"], 2,
     "hyperkin symbolic: error: link must be between 1 and 7, got 0"),
    (["hyperkin", "analyze", "missing"], 2, E_A + "bag 'missing' does not exist"),
    (["hyperkin", "analyze", "adir"], 2,
     E_A + "'adir' is not a bag: no metadata.yaml and no .mcap files in it"),
    (["hyperkin", "analyze", "js", "--out", "full"], 2,
     E_A + "--out 'full' exists; pass --overwrite to replace it, or choose another --out"),
    (["hyperkin", "analyze", "js", "--out", "js", "--overwrite"], 2,
     E_A + "--out 'js' would replace the input bag 'js'; choose another --out"),
    (["hyperkin", "analyze", "js/js.mcap", "--out", ".", "--overwrite"], 2,
     E_A + "--out '.' would replace the input bag 'js/js.mcap'; choose another --out"),
    (["hyperkin", "analyze", "js", "--csv", "full"], 2,
     E_A + "--csv 'full' is a directory; give a file name"),
    (["hyperkin", "analyze", "js", "--plot", "full"], 2,
     E_A + "--plot 'full' is a directory; give a file name"),
    (["hyperkin", "analyze", "js", "--degree", "-1"], 2,
     E_A + "--degree must be >= 1 (0: the order), got -1"),
    (["hyperkin", "analyze", "js", "--timeout", "nan"], 2,
     E_A + "--timeout must be a number of seconds > 0, got nan"),
    (["hyperkin", "analyze", "js", "--timeout", "-1"], 2,
     E_A + "--timeout must be a number of seconds > 0, got -1.0"),
    (["hyperkin", "analyze", "js", "--order", "0"], 2,
     E_A + "--order must be between 1 and 32, got 0"),
    (["hyperkin", "analyze", "js", "--jerk-limit", "nan"], 2,
     E_A + "--jerk-limit must be >= 0 (0 or inf: none), got nan"),
    (["hyperkin", "analyze", "js", "--link-limit", "nope=3"], 2,
     E_A + f"jerk limits for links ['nope'] not in the robot model; known: {LINKS}"),
    (["hyperkin", "analyze", "js", "--link-limit", "iiwa_link_7"], 2,
     E_A + "argument --link-limit: expected LINK=M_PER_S3, got 'iiwa_link_7' "
     "(see hyperkin analyze --help)"),
    (["hyperkin", "analyze", "js", "--urdf", "adir"], 2,
     E_A + "URDF path 'adir' is a directory, not a URDF file"),
    (["hyperkin", "replay", "missing"], 2, E_R + "bag 'missing' does not exist"),
    (["hyperkin", "replay", "js", "--rate", "nan"], 2,
     E_R + "--rate must be a number > 0, got nan"),
    (["hyperkin", "replay", "js", "--clock", "-5"], 2,
     E_R + "--clock must be a frequency > 0 Hz, got -5.0"),
    (["hyperkin", "replay", "js", "--remap", "bad topic"], 2,
     E_R + "cannot publish on 'bad topic': Invalid topic name: topic name must not contain "
     "characters other than alphanumerics, '_', '~', '{', or '}':"),
    (["hyperkin", "replay", "one", "--loop"], 2,
     E_R + "--loop needs messages at different times; /joint_states has 1 at one time"),
    (["hyperkin", "check-trajectory", "missing.yaml"], 2,
     E_C + "trajectory file 'missing.yaml' does not exist"),
    (["hyperkin", "check-trajectory", "empty.yaml"], 2,
     E_C + "'empty.yaml': a JointTrajectory must be a mapping with joint_names and points"),
    (["hyperkin", "check-trajectory", "bad.yaml"], 2,
     E_C + "cannot parse 'bad.yaml': while parsing a flow node"),
    (["hyperkin", "check-trajectory", "binary.yaml"], 2,
     E_C + "cannot read trajectory file 'binary.yaml': 'utf-8' codec can't decode byte 0xff "
     "in position 0: invalid start byte"),
    (["hyperkin", "check-trajectory", "tnan.yaml"], 2,
     E_C + "'tnan.yaml': point 1: time_from_start must be finite seconds or {sec, nanosec}, "
     "got {'sec': nan, 'nanosec': 0}"),
    (["hyperkin", "check-trajectory", "t.yaml", "--rate", "0"], 2,
     E_C + "--rate must be > 0 Hz, got 0.0"),
    (["hyperkin", "check-trajectory", "t.yaml", "--order", "2"], 2,
     E_C + "--order must be between 3 (jerk) and 32, got 2"),
    (["hyperkin", "check-trajectory", "t.yaml", "--urdf", str(PLANAR)], 2,
     E_C + "the trajectory does not command URDF joints ['joint1', 'joint2']"),
    (["hyperkin", "check-trajectory", "js", "--index", "-1"], 2,
     E_C + "--index must be >= 0, got -1"),
    (["hyperkin_node", "--ros-args", "--params-file", "missing.yaml"], 1,
     E_N + "--params-file 'missing.yaml' does not exist"),
    (["hyperkin_node", "--ros-args", "--params-file", "adir"], 1,
     E_N + "--params-file 'adir' is a directory, not a YAML file"),
    (["hyperkin_node", "--ros-args", "--params-file", "bad.yaml"], 1,
     E_N + "--params-file 'bad.yaml' is not valid YAML: while parsing a flow node"),
    (NODE + ["-p", "executor:=multi"], 1,
     E_N + "executor must be one of events, single, got 'multi'"),
    (NODE + ["-p", "jerk_limits.nope:=3.0"], 1,
     E_N + f"jerk_limits.nope: the robot model has no link 'nope' (links: {LINKS})"),
    (["hyperkin_node", "--ros-args", "-p", "urdf_path:=adir"], 1,
     E_N + "URDF path 'adir' is a directory, not a URDF file"),
    (NODE + ["-p", "jerk_limit:=-1.0"], 1, E_N + "jerk_limit must be >= 0, got -1.0"),
]  # fmt: skip


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli_errors")
    names = IIWA.joint_names
    with Writer(d / "js", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/joint_states", B.JOINT_STATE, typestore=B.typestore())
        for i in range(N):
            t = 1_700_000_000_000_000_000 + i * 10_000_000
            w.write(c, t, B.encode_joint_state(t, names, np.sin(0.1 * i + np.arange(7))))
    with Writer(d / "one", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/joint_states", B.JOINT_STATE, typestore=B.typestore())
        w.write(c, 5, B.encode_joint_state(5, names, np.zeros(7)))
    (d / "adir").mkdir()
    (d / "full").mkdir()
    (d / "full" / "keep.txt").write_text("keep")
    (d / "empty.urdf").write_bytes(b"")
    (d / "empty.yaml").write_bytes(b"")
    (d / "bad.yaml").write_text("a: [\n")
    (d / "binary.yaml").write_bytes(b"\xff\xfe\x00\x01")
    (d / "t.yaml").write_text(TRAJ.format(names=", ".join(names), end=1))
    (d / "tnan.yaml").write_text(TRAJ.format(names=", ".join(names), end=".nan"))
    return d


def run(argv, cwd):
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    exe = shutil.which(argv[0])
    assert exe, f"console script {argv[0]} is not installed"
    proc = subprocess.run(
        [exe] + argv[1:], cwd=cwd, capture_output=True, text=True, timeout=120, env=env
    )
    return proc.returncode, proc.stdout, proc.stderr


@pytest.fixture(scope="module")
def results(workdir):
    with ThreadPoolExecutor(4) as pool:
        futures = {i: pool.submit(run, argv, workdir) for i, (argv, _, _) in enumerate(CASES)}
        return {i: f.result() for i, f in futures.items()}


@pytest.mark.parametrize("i", range(len(CASES)), ids=[" ".join(c[0])[:60] for c in CASES])
def test_one_line_and_exit_status(results, i):
    argv, status, line = CASES[i]
    rc, out, err = results[i]
    # the node logs INFO lines (its model) before refusing; everything else is the one line
    lines = [x for x in err.splitlines() if not x.startswith("[INFO]")]
    assert lines == [line], (argv, err)
    assert rc == status, (argv, rc, err)
    assert "Traceback" not in err and (out == "" or argv[0] == "hyperkin_node"), out


def test_refused_outputs_leave_directories_and_the_input_alone(results, workdir):
    assert all(results[i][0] == 2 for i, c in enumerate(CASES) if "full" in c[0])
    assert sorted(p.name for p in (workdir / "full").iterdir()) == ["keep.txt"]
    assert (workdir / "full" / "keep.txt").read_text() == "keep"
    from rosbags.rosbag2 import Reader

    with Reader(workdir / "js") as r:  # still the recording, all of it
        assert [c.topic for c in r.connections] == ["/joint_states"] and r.message_count == N


@pytest.mark.parametrize("causal", [False, True])
def test_other_robot_skips_every_sample_as_missing_joint(workdir, causal):
    """A URDF whose joints are not in the bag: every sample skipped as missing_joint, in the
    default (centred fit) and the causal mode alike (the default mode once failed with "need at
    least one array to concatenate")."""
    rc, out, err = run(
        ["hyperkin", "analyze", "js", "--urdf", str(PLANAR)] + ["--causal"] * causal, workdir
    )
    assert rc == 0 and err == "", err
    assert f"messages {N}, analysed 0, skipped missing_joint: {N}\n" in out, out


def test_check_limits_names_canonical_keys_and_aliases():
    from hyperkin_ros.bounds import check_limits, field_bounds

    d = np.zeros((3, 7))
    d[2] = 1.0  # a joint jerk on every joint: every link but the base has a jerk bound > 0
    b = field_bounds(IIWA, IIWA.motion_fields(np.full(7, 0.3), d))
    with pytest.raises(ValueError) as err:
        check_limits(b, {"jerk_max": 1.0})
    assert str(err.value) == (
        "unknown limit 'jerk_max'; known: jerk (or jerk_limit, max_jerk); "
        "link_jerk (or jerk_limits, per_link_jerk, per_link); speed (or velocity, speed_limit); "
        "link_speed (or link_velocity); acceleration (or acceleration_limit); link_acceleration"
    )
    # the README's aliases mean the canonical keys
    limit7 = 0.5 * b.jerk[b.link_names.index("iiwa_link_7")]
    alias = check_limits(b, {"jerk_limit": 1e9, "jerk_limits": {"iiwa_link_7": limit7}})
    canon = check_limits(b, {"jerk": 1e9, "link_jerk": {"iiwa_link_7": limit7}})
    assert alias.exceeded_links() == canon.exceeded_links() == ["iiwa_link_7"]


def test_per_link_limit_of_a_link_a_later_model_lacks_is_named_when_it_loads(workdir):
    """No model at start-up (waiting for robot_description), so jerk_limits.<link> cannot be
    checked then; the model that comes later (here the timeout's bundled fallback) is checked
    when it loads: one WARN naming the parameter, the node keeps running."""
    import signal
    import threading
    import time

    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    argv = ["hyperkin_node", "--ros-args", "-p", "robot_description_timeout:=0.5"]
    argv += ["-p", "jerk_limits.nope:=3.0", "-p", "jerk_limits.iiwa_link_7:=4.0"]
    proc = subprocess.Popen(
        [shutil.which(argv[0])] + argv[1:],
        cwd=workdir,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)
    reader.start()
    deadline = time.monotonic() + 90
    try:
        while not any("has no such link" in x for x in lines) and time.monotonic() < deadline:
            assert proc.poll() is None, "".join(lines)
            time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
        reader.join(timeout=10)
    err = "".join(lines)
    warns = [x for x in err.splitlines() if "has no such link" in x]
    assert len(warns) == 1 and warns[0].startswith("[WARN]"), err
    assert "jerk_limits.nope: the robot model from bundled iiwa" in warns[0], warns
    assert "iiwa_link_7" not in warns[0].partition("(ignored")[0], warns
    assert proc.returncode == 0 and "Traceback" not in err, err
