"""Links with neither geometry nor child joints (tool / TCP frames) are bounded over the ball of
radius ``point_radius`` about their origin (issue 13): never 0 for a moving frame.

Every number is checked against an independent computation from KinematicModel.motion_fields
and numpy: the field at the link origin c_j = Φ_j t + a_j and, for a radius r > 0, the maximum
over dense points of the sphere of radius r about t (the maximum of the convex |a_j + Φ_j p|
over a ball is on its surface).  Both implementations: the default (compiled when numba is
there) in this process, the numpy reference (bounds.numpy_bounds here, and field_bounds in a
subprocess with HYPERKIN_FAST=0).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hyperkin_ros import _jit, pipeline
from hyperkin_ros.bounds import field_bounds, numpy_bounds, prepare_geometry
from hyperkin_ros.geometry import SPHERE_OVERSHOOT
from hyperkin_ros.kinematics import KinematicModel

ROOT = Path(__file__).resolve().parents[1]
ROBOTS = {
    "iiwa": (ROOT / "config" / "urdf" / "iiwa7.urdf", ("iiwa_link_ee",)),
    "dual_arm": (ROOT / "test" / "urdf" / "dual_arm.urdf", ("left_tool", "right_tool")),
}
RADII = (0.0, 0.01, 0.08)
REL = 1e-12  # rounding of the field evaluation
# 20000 sphere samples fall short of the sphere's true maximum by less than this (relative)
GAP = 1e-4


@pytest.fixture(scope="module", params=sorted(ROBOTS))
def robot(request):
    path, tools = ROBOTS[request.param]
    return KinematicModel.from_urdf(str(path)), tools


def _state(model, batch=9, order=4, seed=5):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-2.0, 2.0, (batch, model.dof))
    d = rng.normal(scale=2.0, size=(batch, order, model.dof))
    return q, d


def _sphere(count=20000):
    k = np.arange(count) + 0.5
    z = 1 - 2 * k / count
    th = np.pi * (1 + 5**0.5) * k
    rr = np.sqrt(1 - z * z)
    return np.stack([rr * np.cos(th), rr * np.sin(th), z], axis=1)


def _reference(fields, link: int, radius: float):
    """(|field at the origin| (B, n), max over dense sphere samples (B, n)) of one link, numpy
    only."""
    phi, a, t = fields.phi[:, link], fields.a[:, link], fields.pose[:, link, :3, 3]
    origin = np.linalg.norm(np.einsum("bjxy,by->bjx", phi, t) + a, axis=-1)
    if radius == 0:
        return origin, origin
    pts = t[:, None, :] + radius * _sphere()[None]  # (B, P, 3) world points of the sphere
    dense = np.linalg.norm(np.einsum("bjxy,bpy->bpjx", phi, pts) + a[:, None], axis=-1).max(axis=1)
    return origin, dense


def _check(model, fields, tools, radius, norm, point, orders):
    """The bounds (B, L, m) and points (B, L, m, 3) of the tool links against the reference."""
    assert tools, "the robot must have tool links"
    for name in tools:
        l = model.link_names.index(name)
        origin, dense = _reference(fields, l, radius)
        sel = np.asarray(orders) - 1
        origin, dense = origin[:, sel], dense[:, sel]
        b = norm[:, l]
        assert np.all(origin > 0), "the test state must move the tool frame"
        assert np.all(b >= origin * (1 - REL)), (name, radius)  # never below the origin's field
        if radius == 0:
            np.testing.assert_allclose(b, origin, rtol=1e-12, atol=0, err_msg=name)
            t = fields.pose[:, l, None, :3, 3]
            np.testing.assert_allclose(
                point[:, l], np.broadcast_to(t, point[:, l].shape), rtol=0, atol=1e-12
            )
        else:
            assert np.all(b >= dense * (1 - REL)), (name, radius, (b / dense).min())
            assert np.all(b <= dense * (1 + SPHERE_OVERSHOOT) * (1 + GAP)), (
                name,
                radius,
                (b / dense).max(),
            )
            assert np.all(b > origin), (name, radius)  # a bigger ball, a bigger bound
            # the reported point carries the bound and lies on the circumscribed polytope
            p = point[:, l]
            val = np.linalg.norm(
                np.einsum("bjxy,bjy->bjx", fields.phi[:, l, sel], p) + fields.a[:, l, sel], axis=-1
            )
            np.testing.assert_allclose(val, b, rtol=1e-12, atol=0)
            dist = np.linalg.norm(p - fields.pose[:, l, None, :3, 3], axis=-1)
            assert np.all(dist <= radius * (1 + SPHERE_OVERSHOOT) * (1 + 1e-9))
            assert np.all(dist >= radius * (1 - 1e-9))


@pytest.mark.parametrize("radius", RADII)
@pytest.mark.parametrize("orders", [None, (3,), (4, 1)])
def test_default_path_bounds_tool_links(robot, radius, orders):
    """field_bounds on this process's path (compiled when numba is importable), batch and
    single."""
    model, tools = robot
    q, d = _state(model)
    f = model.motion_fields(q, d)
    b = field_bounds(model, f, orders=orders, point_radius=radius)
    assert b.no_geometry == tools
    _check(model, f, tools, radius, b.max_norm, b.argmax, b.orders)
    single = field_bounds(
        model, model.motion_fields(q[0], d[0]), orders=orders, point_radius=radius
    )
    np.testing.assert_allclose(single.max_norm, b.max_norm[0], rtol=1e-13, atol=0)


@pytest.mark.parametrize("radius", RADII)
@pytest.mark.parametrize("batch", [1, 9])  # 9: the bucketed numpy path, 1: the padded one
def test_numpy_reference_bounds_tool_links(robot, radius, batch):
    model, tools = robot
    q, d = _state(model, batch=batch)
    f = model.motion_fields(q, d)
    g = prepare_geometry(model, point_radius=radius)
    for orders in ((1, 2, 3, 4), (3,), (4, 1)):
        norm, point = numpy_bounds(f.phi, f.a, f.pose, g, orders, 4)
        _check(model, f, tools, radius, norm, point, orders)


_SUBPROCESS = """
import json, sys
import numpy as np
from hyperkin_ros import _jit
from hyperkin_ros.kinematics import KinematicModel
args = json.loads(sys.argv[1])
model = KinematicModel.from_urdf(args["urdf"])
q, d = np.array(args["q"]), np.array(args["d"])
out = {"compiled": _jit.AVAILABLE}
for r in args["radii"]:
    b = model.field_bounds(model.motion_fields(q, d), point_radius=r)
    out[str(r)] = [b.max_norm.tolist(), b.argmax.tolist()]
print(json.dumps(out))
"""


def test_numpy_path_by_switch_bounds_tool_links(robot):
    """field_bounds with HYPERKIN_FAST=0 (the numpy path, chosen by the public switch) in a
    subprocess."""
    model, tools = robot
    q, d = _state(model)
    arg = json.dumps(
        {"urdf": str(model.urdf.source), "q": q.tolist(), "d": d.tolist(), "radii": list(RADII)}
    )
    proc = subprocess.run(
        [sys.executable, "-c", _SUBPROCESS, arg],
        env=dict(os.environ, HYPERKIN_FAST="0"),
        cwd=str(ROOT),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["compiled"] is False
    f = model.motion_fields(q, d)
    for r in RADII:
        norm, point = (np.array(x) for x in out[str(r)])
        _check(model, f, tools, r, norm, point, (1, 2, 3, 4))
        here = field_bounds(model, f, point_radius=r)  # and the two paths agree on every link
        np.testing.assert_allclose(here.max_norm, norm, rtol=1e-12, atol=1e-12 * norm.max())


def test_pipeline_passes_the_point_ball_through(robot):
    """pipeline.link_outputs (the node's and the bag's pass) with a prepared geometry."""
    model, tools = robot
    q, d = _state(model, order=3)
    f = model.motion_fields(q, d)
    for r in (0.0, 0.03):
        ws = pipeline.Workspace(
            model, 3, links=tools, geometry=prepare_geometry(model, point_radius=r)
        )
        out = pipeline.link_outputs(ws, q, d)
        sel = [model.link_names.index(x) for x in tools]
        norm = np.zeros((len(q), len(model.link_names), 3))
        point = np.zeros(norm.shape + (3,))
        norm[:, sel], point[:, sel] = out.bound, out.point
        _check(model, f, tools, r, norm, point, (1, 2, 3))


def test_shapes_source_overshoot_and_cache(robot):
    model, tools = robot
    idx = [model.link_names.index(x) for x in tools]
    g0 = prepare_geometry(model)
    assert prepare_geometry(model, point_radius=0.0) is g0  # the default is 0
    g1 = prepare_geometry(model, point_radius=0.02)
    assert g1 is not g0 and prepare_geometry(model, point_radius=0.02) is g1
    for g, over in ((g0, 0.0), (g1, SPHERE_OVERSHOOT)):
        assert g.no_geometry == tools
        assert all(g.shapes.source[i] == "none" for i in idx)
        assert not g.has_geometry[idx].any() and g.has_geometry.sum() == len(
            model.link_names
        ) - len(tools)
        assert all(g.overshoot[i] == over for i in idx)
        # every link has a vertex: the kernel's count-0 case is never used
        assert np.all(g.count >= 1)
    for i in idx:
        np.testing.assert_array_equal(g0.shapes.vertices[i], np.zeros((1, 3)))
        v = g1.shapes.vertices[i]
        assert len(v) > 100 and np.allclose(
            np.linalg.norm(v, axis=1), 0.02 * (1 + SPHERE_OVERSHOOT), rtol=1e-9
        )
    # the links with children keep their geometry whatever the point radius
    other = [i for i in range(len(model.link_names)) if i not in idx]
    for i in other:
        np.testing.assert_array_equal(g0.shapes.vertices[i], g1.shapes.vertices[i])


def test_dh_chain_last_link():
    """A DH chain's last link has no children: its bound is its origin's field, not 0."""
    m = KinematicModel.from_dh([0.0, 0.4, 0.3], [math.pi / 2, 0.0, math.pi / 2], [0.3, 0.05, 0.1])
    q, d = _state(m, batch=4, order=3, seed=8)
    f = m.motion_fields(q, d)
    b = m.field_bounds(f)
    assert b.no_geometry == ("link_3",) and b.source[3] == "none"
    _check(m, f, ("link_3",), 0.0, b.max_norm, b.argmax, b.orders)


@pytest.mark.parametrize(
    "bad", [-0.01, float("nan"), float("inf"), -float("inf"), "x", None, True, [0.1]]
)
def test_bad_point_radius_is_one_clear_error(bad):
    m = KinematicModel.from_urdf(str(ROBOTS["iiwa"][0]))
    with pytest.raises(
        ValueError, match=r"^point_radius must be (a number|finite and >= 0) \(m\), got "
    ):
        prepare_geometry(m, point_radius=bad)
    with pytest.raises(ValueError, match="point_radius"):
        field_bounds(m, m.motion_fields(np.zeros(m.dof), np.zeros((3, m.dof))), point_radius=bad)
    with pytest.raises(ValueError, match="capsule_radius"):  # the capsule radius stays > 0
        prepare_geometry(m, capsule_radius=0.0)


def test_still_frame_is_zero_and_compiled_matches(robot):
    """At rest every bound is 0 (the field is 0 everywhere); the compiled path, when there, agrees
    with the numpy reference on every link for both radii."""
    model, tools = robot
    f = model.motion_fields(np.zeros((2, model.dof)), np.zeros((2, 3, model.dof)))
    for r in (0.0, 0.05):
        b = field_bounds(model, f, point_radius=r)
        assert np.all(b.max_norm == 0)
    if not _jit.AVAILABLE:
        pytest.skip("no compiled path in this process")
    q, d = _state(model, batch=20, order=3, seed=9)
    f = model.motion_fields(q, d)
    for r in (0.0, 0.05):
        g = prepare_geometry(model, point_radius=r)
        ref, _ = numpy_bounds(f.phi, f.a, f.pose, g, (1, 2, 3), 3)
        np.testing.assert_allclose(
            field_bounds(model, f, geometry=g).max_norm, ref, rtol=1e-12, atol=0
        )
