"""Hostile URDFs: refused with a clear error, in bounded time and memory, by the core and the node.

Every case goes through ``KinematicModel.from_urdf`` (the core) and through the node's
``robot_description`` parameter (run-time update: refused with a reason, the previous model
kept) and ``robot_description_topic`` callback (refused, counted in ``models_refused``, the
reason logged, the previous model kept); a node started with a hostile
``robot_description`` refuses to start (in-process: the constructor raises; as a process:
exit 1 with the reason on stderr).

Bounds asserted for each case (input construction excluded):

* time  < ``TIME_BOUND`` = 2 s of CPU time (this process, all threads; the wall clock depends
  on what else the machine runs: 1.0 s of CPU took 4.6-7.9 s of wall time for joints_1e5 at a
  load average of 7.7 on the shared 2 cores), and < ``WALL_BOUND`` = 30 s of wall time (no hang),
* memory < ``MEM_BOUND`` = 200 MB of extra peak RSS (VmHWM, reset per case through
  ``/proc/self/clear_refs``, so lxml/C allocations count too).

The worst case over all cases is reported by ``benchmarks/bench_hostile_urdf.py``.
"""

from __future__ import annotations

import atexit
import gc
import itertools
import os
import re
import shutil
import struct
import subprocess
import tempfile
import time
from pathlib import Path

os.environ.setdefault("ROS_DOMAIN_ID", str(110 + os.getpid() % 100))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from hyperkin_ros.kinematics import KinematicModel  # noqa: E402
from hyperkin_ros.urdf import MAX_ELEMENTS, MAX_URDF_BYTES  # noqa: E402

TIME_BOUND = 2.0  # s of CPU time
WALL_BOUND = 30.0  # s of wall time
MEM_BOUND = 200 * 1024  # kB of extra peak RSS
MESH = (Path(__file__).parent / "urdf" / "meshes" / "wedge.stl").resolve()
# worst case seen, read by benchmarks/bench_hostile_urdf.py
WORST = {"time": (0.0, ""), "mem": (0, "")}
# mesh files of the hostile cases: sparse (truncate), so nothing big is ever written
_FILES = Path(tempfile.mkdtemp(prefix="hyperkin_hostile_"))
atexit.register(shutil.rmtree, _FILES, True)


def _sparse_mesh(name: str, size: int, stl_triangles: int | None = None) -> Path:
    """A file of ``size`` bytes, sparse; with ``stl_triangles``, a binary STL header naming that
    many triangles (its size then is what that count implies: 84 + 50 n)."""
    path = _FILES / name
    if not path.exists():
        with open(path, "wb") as fh:
            if stl_triangles is not None:
                fh.write(b"\0" * 80 + struct.pack("<I", stl_triangles))
            fh.truncate(size)
    return path


def _mesh_link(path: Path) -> str:
    return one_link(
        f'<collision><geometry><mesh filename="file://{path}"/></geometry></collision>'
    )


# ============================================================================ measuring
def _status(key: str) -> int:
    with open("/proc/self/status") as fh:
        return int(re.search(rf"{key}:\s+(\d+)", fh.read()).group(1))


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")  # resets VmHWM to the current RSS (Linux >= 4.0)
        return True
    except OSError:
        return False


def measured(label, fn):
    """Run ``fn``; return (exception or result, CPU seconds, extra peak RSS kB); checks the
    bounds."""
    gc.collect()
    exact = _reset_peak()
    rss0 = _status("VmRSS") if exact else _status("VmHWM")
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        result = fn()
    except Exception as exc:  # noqa: BLE001 — the caller checks the type
        result = exc
    dt, wall = time.process_time() - c0, time.perf_counter() - t0
    extra = max(_status("VmHWM") - rss0, 0)
    if dt > WORST["time"][0]:
        WORST["time"] = (dt, label)
    if extra > WORST["mem"][0]:
        WORST["mem"] = (extra, label)
    assert dt < TIME_BOUND, f"{label}: {dt:.2f} s of CPU (bound {TIME_BOUND} s)"
    assert wall < WALL_BOUND, f"{label}: {wall:.2f} s of wall time (bound {WALL_BOUND} s)"
    assert extra < MEM_BOUND, (
        f"{label}: {extra / 1024:.0f} MB extra RSS (bound {MEM_BOUND / 1024:.0f} MB)"
    )
    return result, dt, extra


# ============================================================================ the cases
def _joint(i, parent, child, extra="", jtype="revolute", origin='<origin xyz="0 0 0.1"/>'):
    return (
        f'<joint name="j{i}" type="{jtype}"><parent link="{parent}"/><child link="{child}"/>'
        f'{origin}<axis xyz="0 0 1"/>{extra}'
        '<limit lower="-1" upper="1" effort="1" velocity="1"/></joint>'
    )


def chain(n, extra=lambda i: ""):
    links = "".join(f'<link name="l{i}"/>' for i in range(n + 1))
    return (
        f'<robot name="c">{links}'
        f"{''.join(_joint(i, f'l{i}', f'l{i + 1}', extra(i)) for i in range(n))}</robot>"
    )


def star(n, extra=lambda i: ""):
    """n links hanging off one base link (a wide, shallow tree)."""
    links = '<link name="base"/>' + "".join(f'<link name="l{i}"/>' for i in range(n))
    return (
        f'<robot name="s">{links}'
        f"{''.join(_joint(i, 'base', f'l{i}', extra(i)) for i in range(n))}</robot>"
    )


def one_link(body="", joint_extra="", origin='<origin xyz="0 0 0.1"/>', axis="0 0 1"):
    return (
        f'<robot name="r"><link name="a"/><link name="b">{body}</link>'
        f'<joint name="j" type="revolute"><parent link="a"/><child link="b"/>{origin}'
        f'<axis xyz="{axis}"/>{joint_extra}</joint></robot>'
    )


def billion_laughs():
    ents = '<!ENTITY lol "lol">' + "".join(
        f'<!ENTITY lol{i} "{("&lol%s;" % (i - 1 if i > 1 else "")) * 10}">' for i in range(1, 10)
    )
    return (
        f'<?xml version="1.0"?><!DOCTYPE lolz [{ents}]>'
        '<robot name="r"><link name="&lol9;"/></robot>'
    )


def quadratic_blowup():
    big = "A" * 100_000
    return (
        f'<!DOCTYPE r [<!ENTITY a "{big}">]><robot name="r">'
        + '<link name="x">'
        + "&a;" * 10_000
        + "</link></robot>"
    )


def many_joints(n):
    """n compact fixed joints (about 90 bytes each)."""
    links = "".join(f'<link name="l{i}"/>' for i in range(n + 1))
    joints = "".join(
        f'<joint name="j{i}" type="fixed"><parent link="l0"/><child link="l{i + 1}"/></joint>'
        for i in range(n)
    )
    return f'<robot name="m">{links}{joints}</robot>'


def _mesh(scale):
    return (
        f'<collision><geometry><mesh filename="file://{MESH}" scale="{scale}"/></geometry>'
        "</collision>"
    )


# (id, builder, error regex, stage that refuses it): "core" — KinematicModel.from_urdf (kinematics,
# all origins, geometry magnitudes); "geometry" — the core accepts, bounds.prepare_geometry refuses
# (signs/zeros of geometry, mesh files); "node" — a valid model the node refuses (no movable
# joints).  The regex is checked at the stage that refuses, and on the node's reason for core and
# geometry.
CASES = [
    (
        "xxe_file",
        lambda: (
            '<?xml version="1.0"?><!DOCTYPE r [<!ENTITY x SYSTEM "file:///etc/passwd">]>'
            '<robot name="r"><link name="&x;"/></robot>'
        ),
        "entit",
        "core",
    ),
    (
        "xxe_parameter_entity",
        lambda: (
            '<!DOCTYPE r [<!ENTITY % p SYSTEM "http://127.0.0.1:9/x.dtd"> %p;]>'
            '<robot name="r"><link name="a"/></robot>'
        ),
        "DOCTYPE",
        "core",
    ),
    (
        "xxe_lowercase_doctype",
        lambda: (
            '<!doctype r [<!entity x system "file:///etc/passwd">]>'
            '<robot name="r"><link name="&x;"/></robot>'
        ),
        "DOCTYPE|XML",
        "core",
    ),
    ("billion_laughs", billion_laughs, "entit", "core"),
    ("quadratic_blowup", quadratic_blowup, "entit", "core"),
    ("joints_1e6", lambda: many_joints(1_000_000), "bytes", "core"),
    ("joints_1e5", lambda: many_joints(100_000), f"at most {MAX_ELEMENTS}", "core"),
    ("chain_1e5_links", lambda: chain(100_000), r"bytes|at most", "core"),
    ("chain_2e4_links", lambda: chain(20_000), f"at most {MAX_ELEMENTS}", "core"),
    (
        "xml_nesting_1e5",
        lambda: "<robot name='r'>" + "<a>" * 100_000 + "</a>" * 100_000 + "</robot>",
        "not well-formed",
        "core",
    ),
    (
        "oversize_whitespace",
        lambda: "<robot name='r'><link name='a'/>" + " " * MAX_URDF_BYTES + "</robot>",
        "bytes",
        "core",
    ),
    (
        "kinematic_cycle",
        lambda: chain(3).replace('<child link="l3"/>', '<child link="l0"/>'),
        "cycle|root",
        "core",
    ),
    (
        "two_roots",
        lambda: (
            chain(3)
            .replace('<parent link="l1"/>', '<parent link="l9"/>')
            .replace("</robot>", '<link name="l9"/></robot>')
        ),
        "root",
        "core",
    ),
    (
        "mimic_cycle",
        lambda: chain(3, lambda i: f'<mimic joint="j{(i + 1) % 3}"/>' if i < 3 else ""),
        "cycle|mimic",
        "core",
    ),
    (
        "duplicate_link",
        lambda: chain(3).replace('<link name="l2"/>', '<link name="l1"/>'),
        "duplicate link",
        "core",
    ),
    (
        "duplicate_joint",
        lambda: chain(3).replace('name="j2"', 'name="j1"'),
        "duplicate joint",
        "core",
    ),
    ("nan_joint_origin", lambda: one_link(origin='<origin xyz="0 nan 0"/>'), "non-finite", "core"),
    ("inf_joint_rpy", lambda: one_link(origin='<origin rpy="0 0 inf"/>'), "non-finite", "core"),
    (
        "huge_exponent_origin",
        lambda: one_link(origin='<origin xyz="1e999 0 0"/>'),
        "non-finite",
        "core",
    ),
    ("nan_axis", lambda: one_link(axis="nan 0 1"), "non-finite", "core"),
    ("zero_axis", lambda: one_link(axis="0 0 0"), "zero axis", "core"),
    ("subnormal_axis", lambda: one_link(axis="1e-320 0 0"), "zero axis", "core"),
    (
        "missing_parent_link",
        lambda: chain(3).replace('<parent link="l1"/>', '<parent link="ghost"/>'),
        "missing parent link 'ghost'",
        "core",
    ),
    (
        "missing_child_link",
        lambda: chain(3).replace('<child link="l3"/>', '<child link="ghost"/>'),
        "missing child link 'ghost'",
        "core",
    ),
    (
        "nan_visual_origin",
        lambda: one_link(
            '<visual><origin xyz="nan 0 0"/><geometry><box size="1 1 1"/></geometry></visual>'
        ),
        "non-finite",
        "core",
    ),
    (
        "nan_collision_origin",
        lambda: one_link(
            '<collision><origin rpy="0 inf 0"/><geometry><box size="1 1 1"/>'
            "</geometry></collision>"
        ),
        "non-finite",
        "core",
    ),
    (
        "nan_inertial_origin",
        lambda: one_link(
            '<inertial><origin xyz="0 0 nan"/><mass value="1"/>'
            '<inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/>'
            "</inertial>"
        ),
        "non-finite",
        "core",
    ),
    ("enormous_mesh_scale", lambda: one_link(_mesh("1e300 1e300 1e300")), "scale", "core"),
    ("enormous_mesh_scale_one_axis", lambda: one_link(_mesh("1 1e200 1")), "scale", "core"),
    ("nan_mesh_scale", lambda: one_link(_mesh("nan 1 1")), "scale|non-finite", "geometry"),
    ("zero_mesh_scale", lambda: one_link(_mesh("0 1 1")), "scale", "geometry"),
    (
        "enormous_box",
        lambda: one_link(
            '<collision><geometry><box size="1e308 1e308 1e308"/></geometry></collision>'
        ),
        "size|box",
        "core",
    ),
    (
        "negative_sphere",
        lambda: one_link('<collision><geometry><sphere radius="-1"/></geometry></collision>'),
        "radius|sphere",
        "geometry",
    ),
    (
        "mesh_is_etc_passwd",
        lambda: one_link(
            '<collision><geometry><mesh filename="/etc/passwd"/></geometry></collision>'
        ),
        "mesh|passwd",
        "geometry",
    ),
    (
        "mesh_3gb_sparse",
        lambda: _mesh_link(_sparse_mesh("huge.stl", 3 * 2**30)),
        r"huge\.stl' is 3221225472 bytes \(3072 MiB\), over the cap of 67108864 bytes \(64 MiB\)",
        "geometry",
    ),
    (
        "mesh_stl_header_4e6_vertices",
        lambda: _mesh_link(_sparse_mesh("many.stl", 84 + 50 * 1_340_000, 1_340_000)),
        r"many\.stl' has 4020000 vertices \(1340000 triangles\), over the cap of 4000000",
        "geometry",
    ),
    (
        "mesh_is_an_archive",
        lambda: _mesh_link(_sparse_mesh("meshes.zip", 1000)),
        r"meshes\.zip': type not read",
        "geometry",
    ),
    ("not_a_robot", lambda: "<html><body/></html>", "<robot>", "core"),
    ("empty_robot", lambda: "<robot name='r'/>", "no <link>", "core"),
    (
        "binary_garbage",
        lambda: "<" + bytes(range(1, 256)).decode("latin-1") * 100,
        "XML|well-formed",
        "core",
    ),
    (
        "unsupported_joint",
        lambda: chain(2).replace('type="revolute"', 'type="floating"', 1),
        "floating",
        "core",
    ),
    (
        "no_movable_joints",
        lambda: chain(2).replace('type="revolute"', 'type="fixed"'),
        "movable",
        "node",
    ),
]
IDS = [c[0] for c in CASES]


@pytest.mark.parametrize("name, build, message, stage", CASES, ids=IDS)
def test_core_refuses(name, build, message, stage):
    """Core cases: one ValueError matching the regex.  Geometry cases: the core loads the model and
    prepare_geometry refuses it with that ValueError.  Node cases: the core loads a model (the node
    refuses it, test_node_refuses)."""
    from hyperkin_ros.bounds import prepare_geometry

    xml = build()
    res, dt, extra = measured(f"from_urdf:{name}", lambda: KinematicModel.from_urdf(xml))
    if stage == "core":
        assert type(res) is ValueError, f"{name}: expected ValueError, got {res!r}"
    else:
        assert isinstance(res, KinematicModel), f"{name}: the core should load it, got {res!r}"
        if stage == "node":
            assert res.dof == 0 and name == "no_movable_joints", (name, res.dof)
            return
        assert stage == "geometry", stage
        res, _, _ = measured(f"prepare_geometry:{name}", lambda: prepare_geometry(res))
        assert type(res) is ValueError, (
            f"{name}: expected ValueError from prepare_geometry, got {res!r}"
        )
        # names link and element
        assert str(res).startswith("link 'b' collision[0] ("), f"{name}: {res}"
    assert re.search(message, str(res), re.IGNORECASE), f"{name}: {res}"
    assert "\n" not in str(res), f"{name}: one line expected: {res}"
    assert "root:x:0:0" not in str(res)  # nothing of /etc/passwd ever leaks into a message


def test_deep_mimic_chain_no_recursion_error():
    """A joint star at the link cap, each joint mimicking the previous one (a valid URDF
    within the caps, deeper than Python's recursion limit): no RecursionError, resolved
    in bounded time, multipliers compose."""
    joints = MAX_ELEMENTS - 1
    xml = star(
        joints, lambda i: f'<mimic joint="j{i - 1}" multiplier="1" offset="0.001"/>' if i else ""
    )
    res, dt, _ = measured(f"from_urdf:mimic_chain_{joints}", lambda: KinematicModel.from_urdf(xml))
    assert isinstance(res, KinematicModel), repr(res)
    assert res.dof == 1
    assert np.isclose(np.max(res.offset), (joints - 1) * 0.001) and np.allclose(
        res.multiplier[1:], 1.0
    )
    q = np.array([0.25])
    f = res.motion_fields(q, np.ones((1, 1)))
    assert np.isfinite(f.phi).all()


# ============================================================================ through the node
rclpy = pytest.importorskip("rclpy")


@pytest.fixture(scope="module")
def node():
    from rclpy.parameter import Parameter

    from hyperkin_ros.node import HyperkinNode

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    n = HyperkinNode(
        context=ctx,
        namespace=f"/hostile{os.getpid()}",
        parameter_overrides=[
            Parameter("use_bundled_model", value=True),
            Parameter("joint_jet_topic", value="jet"),
            Parameter("joint_states_topic", value="js"),
        ],
    )
    yield n
    n.destroy_node()
    rclpy.try_shutdown(context=ctx)


class LogRecorder:
    def __init__(self):
        self.lines = []

    def __getattr__(self, level):  # error / warn / info / debug
        return lambda text, *a, **k: self.lines.append((level, str(text)))


_STAMPS = itertools.count(10**9, 10**6)  # ns, increasing over the module's samples


def _still_works(node, model):
    from hyperkin_ros.messages import joint_jet
    from hyperkin_ros.node import Output

    assert node.handler.model is model, "the previous model was not kept"
    out = node.handler.handle_joint_jet(
        joint_jet(
            model.joint_names, next(_STAMPS), np.zeros(model.dof), np.ones((3, model.dof)) * 0.1
        )
    )
    assert isinstance(out, Output), out


@pytest.mark.parametrize("name, build, message, stage", CASES, ids=IDS)
def test_node_refuses(node, name, build, message, stage):
    from rclpy.parameter import Parameter
    from std_msgs.msg import String

    xml = build()
    model = node.handler.model
    # 1. run-time robot_description parameter: refused with the reason, previous model kept
    res, _, _ = measured(
        f"node.param:{name}",
        lambda: node.set_parameters([Parameter("robot_description", value=xml)])[0],
    )
    if (
        res.successful
    ):  # put the iiwa back so that one failure does not cascade into the next cases
        from hyperkin_ros.resources import bundled_urdf

        assert node.set_parameters(
            [Parameter("robot_description", value=bundled_urdf().read_text())]
        )[0].successful
    assert not res.successful, f"{name}: a hostile URDF was accepted"
    assert res.reason and (stage == "node" or re.search(message, res.reason, re.IGNORECASE)), (
        res.reason
    )
    assert node.get_parameter("robot_description").value != xml
    _still_works(node, model)
    # 2. robot_description_topic callback: refused, counted, logged, previous model kept
    log = LogRecorder()
    node.get_logger = lambda: log  # (instance attribute: this node only)
    try:
        refused = node.models_refused
        measured(f"node.topic:{name}", lambda: node._on_robot_description(String(data=xml)))
    finally:
        del node.get_logger
    assert node.models_refused == refused + 1
    errors = [t for lvl, t in log.lines if lvl == "error"]
    assert errors and "refused" in errors[0] and "keeping the previous model" in errors[0], (
        log.lines
    )
    assert stage == "node" or re.search(message, errors[0], re.IGNORECASE), errors[0]
    _still_works(node, model)


@pytest.mark.parametrize(
    "name",
    [
        "xxe_file",
        "billion_laughs",
        "nan_visual_origin",
        "enormous_mesh_scale",
        "mesh_is_etc_passwd",
        "mesh_3gb_sparse",
    ],
)
def test_node_refuses_to_start_in_process(name):
    from rclpy.parameter import Parameter

    from hyperkin_ros.node import HyperkinNode

    xml = dict((c[0], c[1]) for c in CASES)[name]()
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        res, _, _ = measured(
            f"node.start:{name}",
            lambda: HyperkinNode(
                context=ctx,
                namespace=f"/start{os.getpid()}",
                parameter_overrides=[Parameter("robot_description", value=xml)],
            ),
        )
        assert isinstance(res, ValueError), repr(res)
    finally:
        rclpy.try_shutdown(context=ctx)


def test_console_script_refuses_to_start(tmp_path):
    """The real ``hyperkin_node`` with a hostile robot_description in its params file: exit 1,
    the reason on stderr, no traceback, nothing read from the file the entity names."""
    import yaml

    from hyperkin_ros.demo import node_command

    secret = tmp_path / "secret.txt"
    secret.write_text("TOPSECRET")
    xml = (
        f'<?xml version="1.0"?><!DOCTYPE r [<!ENTITY x SYSTEM "file://{secret}">]>'
        '<robot name="r"><link name="&x;"/></robot>'
    )
    params = tmp_path / "params.yaml"
    params.write_text(
        yaml.safe_dump({"hyperkin": {"ros__parameters": {"robot_description": xml}}})
    )
    cmd = node_command()
    t0 = time.monotonic()
    proc = subprocess.run(
        cmd + ["--ros-args", "--params-file", str(params)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1, (proc.returncode, proc.stdout, proc.stderr)
    assert "refusing to start" in proc.stderr and "entit" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr and "TOPSECRET" not in proc.stdout + proc.stderr
    assert time.monotonic() - t0 < 30


def test_node_mesh_caps_are_its_parameters():
    """bounds.max_mesh_bytes / bounds.max_mesh_vertices of the node are the caps it reads meshes
    under: wedge.stl (1112 bytes, ASCII, 24 vertices) loads with the defaults, is refused with a
    cap of 1000 bytes (the reason naming the file, its size and the cap) and with a cap of 10
    vertices (checked after reading: it is not a binary STL)."""
    from rclpy.parameter import Parameter

    from hyperkin_ros.node import HyperkinNode

    xml = _mesh_link(MESH)
    assert MESH.stat().st_size == 1112
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        n = HyperkinNode(
            context=ctx,
            namespace=f"/caps{os.getpid()}",
            parameter_overrides=[Parameter("robot_description", value=xml)],
        )
        assert n.handler.model.link_names == ("a", "b")
        n.destroy_node()
        for name, cap, words in (
            (
                "bounds.max_mesh_bytes",
                1000,
                "is 1112 bytes (0.00106 MiB), over the cap of 1000 bytes",
            ),
            ("bounds.max_mesh_vertices", 10, "has 24 vertices, over the cap of 10"),
        ):
            with pytest.raises(ValueError) as err:
                HyperkinNode(
                    context=ctx,
                    namespace=f"/caps{os.getpid()}",
                    parameter_overrides=[
                        Parameter("robot_description", value=xml),
                        Parameter(name, value=cap),
                    ],
                )
            assert str(MESH) in str(err.value) and words in str(err.value), str(err.value)
    finally:
        rclpy.try_shutdown(context=ctx)
