"""``hyperkin envelope``: the table, the JSON (its numbers re-evaluated at the witness through
KinematicModel + field_bounds), the time-scaling inverse (s exact on a planar 2R chain, the
written joint_limits.yaml round-trips) and bad input (one line, exit 2, no traceback).

The plumbing tests run ``main`` in-process against a stand-in search (sampled states, not
rigorous: monkeypatched over ``envelope.cli._search``) so their numbers are deterministic;
one test runs the real console script with E1's search on the 2R chain.
"""

import io
import json
import math
import os
import shutil
import subprocess
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from hyperkin_ros.bounds import prepare_geometry
from hyperkin_ros.cli import main
from hyperkin_ros.envelope import cli as envelope_cli
from hyperkin_ros.envelope.limits import read_joint_limits
from hyperkin_ros.envelope.scaling import budget_scale, largest_scale
from hyperkin_ros.kinematics import KinematicModel

PLANAR = Path(__file__).parent / "urdf" / "planar_2r.urdf"  # joints joint1, joint2
MODEL = KinematicModel.from_urdf(str(PLANAR))
LIMITS_YAML = """\
default_velocity_scaling_factor: 0.5
joint_limits:
  joint1:
    has_velocity_limits: true
    max_velocity: 1.5
    has_acceleration_limits: true
    max_acceleration: 4.0
    has_jerk_limits: true
    max_jerk: 30.0
  joint2:
    has_position_limits: true
    min_position: -1.0
    max_position: 2.0
    max_acceleration: 6.0
    max_jerk: 50.0
"""
NAMES = {1: "speed", 2: "acceleration", 3: "jerk"}


# ----------------------------------------------------------------------------- stand-in


@dataclass
class OrderEnvelope:
    upper: float
    lower: float
    gap: float
    witness_q: np.ndarray
    witness_derivatives: np.ndarray
    share: np.ndarray | None


@dataclass
class Envelope:
    robot: str
    order: int
    joint_names: tuple
    links: dict
    stopped: str
    elapsed_s: float

    def as_json(self):
        return {
            "robot": self.robot,
            "order": self.order,
            "joint_names": list(self.joint_names),
            "links": {
                link: {
                    NAMES[j]: {
                        "upper": o.upper,
                        "lower": o.lower,
                        "gap": o.gap,
                        "witness": {
                            "q": o.witness_q.tolist(),
                            "derivatives": o.witness_derivatives.tolist(),
                        },
                    }
                    for j, o in orders.items()
                }
                for link, orders in self.links.items()
            },
            "stopped": self.stopped,
        }


def stand_in(
    model, limits, *, links=None, order=3, gap=0.05, time_limit=None, progress=None, geometry=None
):
    """Best of 64 sampled states (derivatives at ±limit) as lower and witness, upper = 1.25 x
    lower: the interface of the real search, none of its rigour."""
    rng = np.random.default_rng(5)
    links = links or list(model.link_names[1:])
    n, dof = 64, model.dof
    q = rng.uniform(limits.lower, limits.upper, (n, dof))
    bounds = np.stack([limits.derivative_bound(k) for k in range(1, order + 1)])
    d = bounds * rng.choice([-1.0, 1.0], (n, order, dof))
    b = model.field_bounds(model.motion_fields(q, d))
    out = {}
    for link in links:
        li = model.link_names.index(link)
        out[link] = {}
        for j in range(1, order + 1):
            k = int(np.argmax(b.max_norm[:, li, j - 1]))
            lower = float(b.max_norm[k, li, j - 1])
            share = np.abs(d[k, j - 1]) * np.arange(1, dof + 1)
            out[link][j] = OrderEnvelope(1.25 * lower, lower, 0.2, q[k], d[k, :j], share)
            if progress:
                progress(
                    dict(
                        link=link,
                        order=j,
                        upper=1.25 * lower,
                        lower=lower,
                        gap=0.2,
                        boxes=j,
                        elapsed=0.01,
                    )
                )
    stopped = "time_limit" if time_limit else "gap"
    return Envelope(model.urdf.robot.name, order, model.joint_names, out, stopped, 0.01)


@pytest.fixture
def work(tmp_path, monkeypatch):
    (tmp_path / "limits.yaml").write_text(LIMITS_YAML)
    (tmp_path / "nojerk.yaml").write_text(
        LIMITS_YAML.replace("has_jerk_limits: true", "has_jerk_limits: false", 1)
    )
    monkeypatch.setattr(envelope_cli, "_search", lambda: stand_in)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def run_main(argv, capsys):
    try:
        rc = main(["envelope", "--urdf", str(PLANAR), "--limits", "limits.yaml"] + argv)
    except SystemExit as exc:  # argparse's mistakes
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


def _reevaluate(model, link, j, witness):
    """max |d^j p/dt^j| over the link's geometry at the witness state (KinematicModel)."""
    q = np.asarray(witness["q"], float)
    d = np.asarray(witness["derivatives"], float)
    assert d.shape == (j, model.dof) and q.shape == (model.dof,)
    b = model.field_bounds(model.motion_fields(q, d))
    return float(b.max_norm[model.link_names.index(link), j - 1])


def _witness_inside(limits, witness, j):
    q = np.asarray(witness["q"])
    d = np.asarray(witness["derivatives"])
    assert np.all(q >= limits.lower) and np.all(q <= limits.upper)
    for k in range(1, j + 1):
        assert np.all(np.abs(d[k - 1]) <= limits.derivative_bound(k) * (1 + 1e-12))


# ----------------------------------------------------------------------------- plumbing


def test_table_json_and_witness(work, capsys, monkeypatch):
    asked = []

    def recording(model, limits, **kwargs):
        asked.append(kwargs)
        return stand_in(model, limits, **kwargs)

    monkeypatch.setattr(envelope_cli, "_search", lambda: recording)
    rc, out, err = run_main(["--json", "env.json", "--links", "link2,tool", "link2"], capsys)
    assert rc == 0
    assert asked == [
        dict(
            links=["link2", "tool"],
            order=3,
            gap=0.05,
            time_limit=None,
            progress=asked[0]["progress"],
            geometry=asked[0]["geometry"],
        )
    ]
    # the default --missing-mesh error: the model's own vertex sets, the same as field_bounds'
    got, ref = asked[0]["geometry"], prepare_geometry(MODEL)
    assert got.link_names == ref.link_names
    assert all(np.array_equal(a, b) for a, b in zip(got.shapes.vertices, ref.shapes.vertices))
    data = json.loads((work / "env.json").read_text())
    assert data["robot"] == "planar_2r" and data["order"] == 3 and data["stopped"] == "gap"
    assert data["joint_names"] == ["joint1", "joint2"] and list(data["links"]) == ["link2", "tool"]
    limits = read_joint_limits(LIMITS_YAML, MODEL)
    assert data["limits"] == {
        "lower": [-3.14, -1.0],
        "upper": [3.14, 2.0],
        "velocity": [1.5, 2.0],
        "acceleration": [4.0, 6.0],
        "jerk": [30.0, 50.0],
    }
    assert "scale" not in data
    rows = out.splitlines()
    assert rows[0].split() == [
        "link",
        "order",
        "upper",
        "lower",
        "gap",
        "unit",
        "dominant",
        "joint",
    ]
    assert len(rows) == 1 + 2 * 3
    for link, orders in data["links"].items():
        assert list(orders) == ["speed", "acceleration", "jerk"]
        for j, name in NAMES.items():
            o = orders[name]
            _witness_inside(limits, o["witness"], j)
            assert _reevaluate(MODEL, link, j, o["witness"]) == pytest.approx(
                o["lower"], rel=1e-12
            )
            row = next(r.split() for r in rows if r.split()[:2] == [link, name])
            assert float(row[2]) == pytest.approx(o["upper"], rel=1e-5)
            assert float(row[3]) == pytest.approx(o["lower"], rel=1e-5)
            assert row[4] == "20.00%" and row[5] == ("m/s" if j == 1 else f"m/s^{j}")
            assert row[6] == "joint2"  # the stand-in's share grows with the joint index
    # not a terminal: no progress lines, one final line
    assert err.splitlines() == [err.splitlines()[0]] and err.startswith(
        "hyperkin envelope: 2 links, order 3, stopped at the gap (largest gap "
        "20.00 %, asked 5.00 %) after "
    )


def test_progress_on_a_terminal_is_one_updating_line():
    class Tty(io.StringIO):
        def isatty(self):
            return True

    stream = Tty()
    progress = envelope_cli._Progress(stream)
    progress(dict(link="tool", order=3, upper=12.5, lower=10.0, gap=0.2, boxes=77, elapsed=1.25))
    progress(dict(link="tool", order=3, upper=11.0, lower=10.5, gap=0.04545, boxes=99, elapsed=2))
    progress.close()
    assert stream.getvalue() == (
        "\r\x1b[Kenvelope  tool jerk  upper 12.5  lower 10  gap 20.0 %  boxes 77  1.2 s"
        "\r\x1b[Kenvelope  tool jerk  upper 11  lower 10.5  gap 4.5 %  boxes 99  2.0 s"
        "\r\x1b[K"
    )
    quiet = io.StringIO()
    envelope_cli._Progress(quiet)(dict(link="tool", order=1))
    assert quiet.getvalue() == ""


def test_budget_scale_exact_and_written_limits_round_trip(work, capsys):
    budget = 7.5
    rc, out, err = run_main(
        ["--budget", str(budget), "--json", "env.json", "--write-limits", "scaled.yaml"], capsys
    )
    assert rc == 0
    data = json.loads((work / "env.json").read_text())
    scale = data["scale"]
    s, link = scale["s"], scale["limiting_link"]
    uppers = {k: v["jerk"]["upper"] for k, v in data["links"].items()}
    assert link == max(uppers, key=uppers.get)
    assert uppers[link] * s**3 == pytest.approx(budget, rel=1e-12, abs=0)
    assert uppers[link] * s**3 <= budget
    assert all(u * s**3 <= budget for u in uppers.values())
    # the largest such float: one ulp more breaks the budget
    assert uppers[link] * np.nextafter(s, 2) ** 3 > budget
    limits = read_joint_limits(LIMITS_YAML, MODEL)
    written = read_joint_limits(work / "scaled.yaml", MODEL)
    want = limits.scaled(s)
    for name in ("lower", "upper", "velocity", "acceleration", "jerk"):
        assert np.array_equal(getattr(written, name), getattr(want, name)), name
        assert scale["limits"][name] == getattr(want, name).tolist()
    np.testing.assert_allclose(written.jerk, np.array([30.0, 50.0]) * s**3, rtol=1e-15)
    assert f"time scale s = {s!r}" in out and f"limiting link {link}" in out
    assert (
        (work / "scaled.yaml")
        .read_text()
        .startswith(f"# hyperkin envelope: limits.yaml time-scaled by s = {s!r}")
    )
    assert s < 1 and "could be raised" not in out


def test_link_budget_and_s_above_one(work, capsys):
    limits = read_joint_limits(LIMITS_YAML, MODEL)
    jerk = {
        k: v[3].upper for k, v in stand_in(MODEL, limits, links=["link2", "tool"]).links.items()
    }
    budgets = {"link2": jerk["link2"] * 1.5**3, "tool": jerk["tool"] * 1.2**3}  # s 1.5 and 1.2
    rc, out, err = run_main(
        [
            f"--link-budget=link2={budgets['link2']!r}",
            f"--link-budget=tool={budgets['tool']!r}",
            "--json",
            "e.json",
            "--write-limits",
            "up.yaml",
        ],
        capsys,
    )
    assert rc == 0
    data = json.loads((work / "e.json").read_text())
    assert list(data["links"]) == ["link2", "tool"]  # only the budgeted links were searched
    s, link = data["scale"]["s"], data["scale"]["limiting_link"]
    assert data["scale"]["budgets"] == budgets
    assert link == "tool" and s == largest_scale(jerk["tool"], budgets["tool"], 3)
    assert s == pytest.approx(1.2, rel=1e-15)
    assert "s >= 1: the joint limits could be raised by this factor (1.2)" in out
    # joint1: 1.5 x 1.2 = 1.8 rad/s stays below the URDF's 2.0; joint2: 2.0 x 1.2 does not
    assert err.splitlines()[0] == (
        "hyperkin envelope: note: the written max_velocity exceeds the URDF's for joint2"
    )
    np.testing.assert_array_equal(
        read_joint_limits(work / "up.yaml", MODEL).velocity, [1.5 * s, 2.0 * s]
    )


def test_largest_scale_is_the_largest_float():
    rng = np.random.default_rng(11)
    ups, downs = 0, 0
    for upper, budget in 10.0 ** rng.uniform(-3, 6, (3000, 2)):
        for order in (1, 2, 3):
            s = largest_scale(upper, budget, order)
            assert s**order * upper <= budget < np.nextafter(s, np.inf) ** order * upper
            first = (budget / upper) ** (1.0 / order)
            ups, downs = ups + (s > first), downs + (s < first)
    assert ups > 0 and downs > 0  # pow alone is off by an ulp both ways: both walks ran


def test_budget_scale_library():
    env = stand_in(MODEL, read_joint_limits(LIMITS_YAML, MODEL), links=["link1", "tool"])
    s, link = budget_scale(env, {"tool": 3.0}, order=3)
    assert link == "tool" and env.links["tool"][3].upper * s**3 == pytest.approx(3.0, rel=1e-15)
    s2, _ = budget_scale(env, 3.0, order=2)  # an acceleration budget scales by s^2
    assert env.links["tool"][2].upper * s2**2 <= 3.0
    assert env.links["tool"][2].upper * np.nextafter(s2, 9) ** 2 > 3.0
    for budgets, order, message in [
        (
            {"nope": 1.0},
            3,
            "budget for link 'nope', which is not in the envelope (its links: link1, tool)",
        ),
        (-1.0, 3, "budget must be finite and > 0, got -1.0"),
        ({"tool": math.nan}, 3, "budget of link 'tool' must be finite and > 0, got nan"),
        (1.0, 4, "budget order must be 1..3 (the envelope's), got 4"),
        ({}, 3, "no link budgets given"),
    ]:
        with pytest.raises(ValueError) as exc:
            budget_scale(env, budgets, order=order)
        assert str(exc.value) == message
    del env.links["tool"][3]  # a search stopped by its time limit before the jerk of tool
    with pytest.raises(ValueError) as exc:
        budget_scale(env, 1.0)
    assert str(exc.value) == (
        "the envelope has no order-3 bound for link 'tool' (the search stopped before it: "
        "give it more time)"
    )


# ----------------------------------------------------------------------------- bad input

E = "hyperkin envelope: error: "
IN_PROCESS = [
    (["--gap", "0"], E + "--gap must be between 0 and 1 (a fraction of upper), got 0.0"),
    (["--gap", "nan"], E + "--gap must be between 0 and 1 (a fraction of upper), got nan"),
    (
        ["--order", "4"],
        E + "--order must be 1..3 (the limits give velocity, acceleration and jerk), got 4",
    ),
    (["--time-limit", "-1"], E + "--time-limit must be a number of seconds > 0, got -1.0"),
    (["--budget", "-2"], E + "--budget must be a jerk in m/s^3 > 0, got -2.0"),
    (
        ["--budget", "2", "--order", "2"],
        E + "a budget is a jerk (m/s^3): it needs --order 3, not 2",
    ),
    (
        ["--write-limits", "x.yaml"],
        E + "--write-limits needs --budget or --link-budget (the scale comes from it)",
    ),
    (
        ["--links", "link2", "nolink"],
        E + "--links: unknown link 'nolink' (links: base_link, link1, link2, tool)",
    ),
    (
        ["--link-budget", "nolink=3"],
        E + "--link-budget: unknown link 'nolink' (links: base_link, link1, link2, tool)",
    ),
    (["--link-budget", "tool=3", "--link-budget", "tool=4"], E + "--link-budget tool given twice"),
    (
        ["--links", "link2", "--link-budget", "tool=3"],
        E + "--link-budget: link 'tool' is not among --links",
    ),
    (
        ["--json", "nodir/e.json"],
        E + "--json 'nodir/e.json': directory '{work}/nodir' does not exist",
    ),
    (["--json", "."], E + "--json '.' is a directory"),
    (["--links", ","], E + "--links: no link names given"),
    (
        ["--limits", "nojerk.yaml"],
        E + "joint 'joint1' has no jerk limit (max_jerk; the envelope would be infinite)",
    ),
    (
        ["--budget", "1", "--link-budget", "tool=1"],
        E + "argument --link-budget: not allowed with "
        "argument --budget (see hyperkin envelope --help)",
    ),
    (
        ["--link-budget", "tool"],
        E + "argument --link-budget: expected LINK=V (e.g. tool0=20), got "
        "'tool' (see hyperkin envelope --help)",
    ),
]


@pytest.mark.parametrize("argv, line", IN_PROCESS, ids=[" ".join(a) for a, _ in IN_PROCESS])
def test_bad_options_one_line_exit_2(work, capsys, argv, line, monkeypatch):
    monkeypatch.setattr(envelope_cli, "_search", lambda: pytest.fail("searched on bad input"))
    rc, out, err = run_main(argv, capsys)
    assert (rc, out, err) == (2, "", line.format(work=work) + "\n")


def _limits_with(old, new):
    assert old in LIMITS_YAML
    return LIMITS_YAML.replace(old, new, 1)


# the console script as a user runs it (each case: a subprocess in a directory of test files)
SUBPROCESS = [
    (
        ["--urdf", "planar_2r.urdf"],
        "the following arguments are required: --limits (see hyperkin envelope --help)",
        "hyperkin envelope: error: ",
    ),
    (["--limits", "missing.yaml"], "limits file not found: 'missing.yaml'", E),
    (["--limits", "nan.yaml"], "joint 'joint2': max_jerk must be finite, got nan", E),
    (["--limits", "inverted.yaml"], "joint 'joint2': min_position 2.0 > max_position -1.0", E),
    (
        ["--limits", "alien.yaml"],
        "limits 'alien.yaml': joint 'gripper' is not in the URDF (its joints: joint1, joint2)",
        E,
    ),
]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("envelope_cli")
    shutil.copy(PLANAR, d / "planar_2r.urdf")
    (d / "limits.yaml").write_text(LIMITS_YAML)
    (d / "nan.yaml").write_text(_limits_with("max_jerk: 50.0", "max_jerk: .nan"))
    (d / "inverted.yaml").write_text(
        _limits_with(
            "min_position: -1.0\n    max_position: 2.0",
            "min_position: 2.0\n    max_position: -1.0",
        )
    )
    (d / "alien.yaml").write_text(LIMITS_YAML + "  gripper:\n    max_jerk: 1.0\n")
    return d


def _console(argv, cwd, timeout=120):
    exe = shutil.which("hyperkin")
    assert exe, "console script hyperkin is not installed"
    proc = subprocess.run(
        [exe, "envelope"] + argv,
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=dict(os.environ, HYPERKIN_THREADS="1"),
    )
    return proc.returncode, proc.stdout, proc.stderr


def test_console_script_bad_input_one_line_exit_2(files):
    argvs = [["--urdf", "planar_2r.urdf"] + a if a[0] != "--urdf" else a for a, _, _ in SUBPROCESS]
    with ThreadPoolExecutor(2) as pool:
        results = list(pool.map(lambda a: _console(a, files), argvs))
    for (argv, message, prefix), (rc, out, err) in zip(SUBPROCESS, results):
        assert (rc, out, err) == (2, "", prefix + message + "\n"), argv


def test_console_script_with_the_real_search(files):
    """E1's search on the 2R chain, 5 s: the JSON's numbers at the witness through
    KinematicModel + field_bounds, upper >= lower, s from the rigorous upper, the written
    limits read back as limits.scaled(s)."""
    budget = 10.0
    argv = [
        "--urdf",
        "planar_2r.urdf",
        "--limits",
        "limits.yaml",
        "--links",
        "link2",
        "tool",
        "--time-limit",
        "5",
        "--budget",
        str(budget),
        "--json",
        "real.json",
        "--write-limits",
        "real.yaml",
    ]
    rc, out, err = _console(argv, files)
    assert rc == 0, err
    data = json.loads((files / "real.json").read_text())
    assert data["robot"] == "planar_2r" and data["order"] == 3
    assert data["joint_names"] == ["joint1", "joint2"] and list(data["links"]) == ["link2", "tool"]
    assert data["stopped"] in ("gap", "time_limit")
    limits = read_joint_limits(LIMITS_YAML, MODEL)
    for link, orders in data["links"].items():
        assert list(orders) == ["speed", "acceleration", "jerk"]
        for j, name in NAMES.items():
            o = orders[name]
            _witness_inside(limits, o["witness"], j)
            lower = _reevaluate(MODEL, link, j, o["witness"])
            assert lower == pytest.approx(o["lower"], rel=1e-12) and o["lower"] > 0
            assert o["upper"] >= o["lower"]
            assert o["gap"] == pytest.approx((o["upper"] - o["lower"]) / o["upper"], rel=1e-12)
    uppers = {k: v["jerk"]["upper"] for k, v in data["links"].items()}
    s, link = data["scale"]["s"], data["scale"]["limiting_link"]
    assert link == max(uppers, key=uppers.get)
    assert uppers[link] * s**3 == pytest.approx(budget, rel=1e-12, abs=0)
    assert uppers[link] * s**3 <= budget < uppers[link] * np.nextafter(s, 2) ** 3
    written, want = read_joint_limits(files / "real.yaml", MODEL), limits.scaled(s)
    for name in ("lower", "upper", "velocity", "acceleration", "jerk"):
        assert np.array_equal(getattr(written, name), getattr(want, name)), name
    rows = {tuple(r.split()[:2]): r.split() for r in out.splitlines()[1:7]}
    for link, orders in data["links"].items():
        for name, o in orders.items():
            row = rows[(link, name)]
            assert float(row[2]) == pytest.approx(o["upper"], rel=1e-5)
            assert row[6] == data["joint_names"][int(np.argmax(o["sensitivity"]))]
    stopped = "the gap" if data["stopped"] == "gap" else "the time limit"
    assert err.startswith(f"hyperkin envelope: 2 links, order 3, stopped at {stopped} ")
    assert len(err.splitlines()) == 1 and len(out.splitlines()) == 1 + 2 * 3 + 1


_MESH_URDF = """<?xml version="1.0"?>
<robot name="mesh_1r">
  <link name="base"/>
  <link name="arm">
    <collision><geometry><mesh filename="package://no_such_pkg/meshes/arm.stl"/></geometry>
    </collision>
  </link>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="arm"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" velocity="1.0" effort="1"/>
  </joint>
</robot>
"""


def test_missing_mesh_is_one_line_or_the_fallback_capsule(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "r.urdf").write_text(_MESH_URDF)
    (tmp_path / "l.yaml").write_text(
        "joint_limits:\n  j1: {max_acceleration: 2.0, max_jerk: 3.0}\n"
    )
    argv = ["--urdf", "r.urdf", "--limits", "l.yaml", "--order", "1", "--json", "e.json"]
    rc, out, err = run_main(argv, capsys)
    assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert "no_such_pkg" in err and "--missing-mesh" not in out
    with pytest.warns(RuntimeWarning, match="fallback capsule"):
        rc, out, err = run_main(argv + ["--missing-mesh", "warn", "--gap", "1e-6"], capsys)
    assert rc == 0
    arm = json.loads((tmp_path / "e.json").read_text())["links"]["arm"]["speed"]
    # one revolute joint: the bound over the capsule's polytope is exact to rounding, and it is
    # the capsule's (radius DEFAULT_CAPSULE_RADIUS about the link's origin), not zero
    model = KinematicModel.from_urdf(str(tmp_path / "r.urdf"))
    with pytest.warns(RuntimeWarning):
        geometry = prepare_geometry(model, missing_mesh="warn")
    li = model.link_names.index("arm")
    radius = np.max(np.linalg.norm(geometry.shapes.vertices[li][:, :2], axis=1))
    assert radius > 0 and arm["upper"] == pytest.approx(radius * 1.0, rel=1e-9)
    assert arm["lower"] == pytest.approx(arm["upper"], rel=1e-6)
