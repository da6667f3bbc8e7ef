"""Unit tests of hyperkin_ros.geometry: the circumscribed cylinder prism and the test robot's mesh.

The cylinder's prism is checked against dense points of the cylinder's own surface and the
planes of its hull (scipy); the mesh against the STL read by a small parser here, placed with a
URDF origin computed here.
"""

from __future__ import annotations

import math
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from hyperkin_ros.bounds import prepare_geometry
from hyperkin_ros.geometry import (
    CYLINDER_OVERSHOOT,
    CYLINDER_SIDES,
    SPHERE_OVERSHOOT,
    capsule_vertices,
    cylinder_vertices,
    link_shapes,
    sphere_vertices,
)
from hyperkin_ros.kinematics import KinematicModel

URDF_DIR = Path(__file__).resolve().parent / "urdf"
PRIMS = URDF_DIR / "primitives.urdf"
WEDGE = URDF_DIR / "meshes" / "wedge.stl"


def _planes(vertices):
    """Unique facet planes (unit normal n, offset c; n·x + c ≤ 0 inside) of the hull of
    ``vertices``."""
    eq = ConvexHull(vertices).equations
    _, first = np.unique(np.round(eq, 9), axis=0, return_index=True)
    return eq[np.sort(first)]


def _cylinder_surface(radius, length, count, rng):
    """Dense points on a z-axis cylinder's surface: both rim circles (evenly spaced, where the
    prism is tightest), the side and the end discs."""
    ang = np.linspace(0.0, 2.0 * np.pi, count, endpoint=False)
    rims = [
        np.stack([radius * np.cos(ang), radius * np.sin(ang), np.full(count, z)], axis=1)
        for z in (-0.5 * length, 0.5 * length)
    ]
    a = rng.uniform(0.0, 2.0 * np.pi, count)
    side = np.stack(
        [radius * np.cos(a), radius * np.sin(a), rng.uniform(-0.5, 0.5, count) * length], axis=1
    )
    rho = radius * np.sqrt(rng.uniform(0.0, 1.0, count))
    disc = np.stack(
        [rho * np.cos(a), rho * np.sin(a), rng.choice([-0.5, 0.5], count) * length], axis=1
    )
    return np.concatenate(rims + [side, disc])


@pytest.mark.parametrize("radius, length", [(0.05, 0.2), (1.0, 0.01), (0.003, 2.0), (40.0, 7.0)])
def test_cylinder_prism_circumscribes_the_cylinder(radius, length):
    """The prism over the regular 24-gon: every dense surface point of the cylinder inside its
    hull, apothem = radius (to 1e-12 relative: only the documented 1e-12 push-out),
    circumradius = radius / cos(π/24) (the stated overshoot), end faces at ±length/2.  A 0.1 %
    smaller prism puts rim points 1e-3·radius outside."""
    v = cylinder_vertices(radius, length)
    assert v.shape == (2 * CYLINDER_SIDES, 3)
    np.testing.assert_array_equal(np.sort(np.unique(v[:, 2])), [-0.5 * length, 0.5 * length])
    planes = _planes(v)
    side = planes[np.abs(planes[:, 2]) < 1e-9]
    ends = planes[np.abs(planes[:, 2]) > 1 - 1e-9]
    assert len(side) == CYLINDER_SIDES and len(ends) == 2
    apothem = -side[:, 3]
    assert np.all(apothem >= radius)  # never inside the cylinder
    np.testing.assert_allclose(apothem, radius, rtol=2e-12, atol=0)
    np.testing.assert_allclose(-ends[:, 3], 0.5 * length, rtol=1e-15, atol=0)
    np.testing.assert_allclose(
        np.hypot(v[:, 0], v[:, 1]), radius * (1 + CYLINDER_OVERSHOOT), rtol=2e-12, atol=0
    )
    pts = _cylinder_surface(radius, length, 100_000, np.random.default_rng(1))
    outside = (pts @ planes[:, :3].T + planes[:, 3]).max()
    assert outside <= 1e-14 * max(radius, length), outside


def test_capsule_polytope_contains_both_end_balls():
    """Capsule fallback: the hull of two sphere polytopes contains the balls at both ends."""
    p0, p1, r = np.array([0.1, -0.2, 0.3]), np.array([0.5, 0.1, -0.2]), 0.04
    v = capsule_vertices(p0, p1, r)
    np.testing.assert_array_equal(
        v, np.concatenate([sphere_vertices(r, p0), sphere_vertices(r, p1)])
    )
    planes = _planes(v)
    rng = np.random.default_rng(2)
    u = rng.normal(size=(50_000, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    t = rng.uniform(0, 1, (50_000, 1))
    surface = p0 + t * (p1 - p0) + r * u  # on the capsule's surface or inside
    assert (surface @ planes[:, :3].T + planes[:, 3]).max() <= 1e-15
    assert np.max(
        np.linalg.norm(v - np.repeat([p0, p1], len(v) // 2, axis=0), axis=1)
    ) == pytest.approx(r * (1 + SPHERE_OVERSHOOT), rel=1e-12)


# ---------------------------------------------------------------- the test robot's mesh


def _stl_vertices(path):
    """The distinct vertices of an ASCII STL (independent of trimesh)."""
    rows = [
        line.split()[1:4]
        for line in Path(path).read_text().splitlines()
        if line.strip().startswith("vertex")
    ]
    return np.unique(np.array(rows, dtype=float), axis=0)


def _rpy(r, p, y):
    """URDF roll-pitch-yaw: Rz(y) Ry(p) Rx(r)."""
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _same_rows(a, b, atol):
    """Every row of a has a row of b within atol and vice versa, and the counts are equal."""
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)
    return len(a) == len(b) and d.min(axis=1).max() <= atol and d.min(axis=0).max() <= atol


def test_wedge_mesh_is_present():
    v = _stl_vertices(WEDGE)
    assert WEDGE.read_text().startswith("solid wedge")
    np.testing.assert_array_equal(
        v,
        [
            [0, -0.02, 0],
            [0, -0.02, 0.05],
            [0, 0.02, 0],
            [0, 0.02, 0.05],
            [0.1, -0.02, 0],
            [0.1, 0.02, 0],
        ],
    )


def test_primitives_urdf_loads_its_mesh():
    """primitives.urdf loaded from its path, with no resolver and the node's missing_mesh='warn':
    no warning, link3 keeps its collision geometry, and its vertex set is the hull of the box
    corners, the STL's vertices (scale 0.5, yaw π/2, at x = 0.24) and the sphere polytope —
    not the fallback capsule."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a missing mesh warns and falls back to a capsule
        model = KinematicModel.from_urdf(str(PRIMS))
        geom = prepare_geometry(model, missing_mesh="warn")
    shapes = geom.shapes
    l3 = model.link_names.index("link3")
    assert shapes.source[l3] == "collision"
    # from its sphere; the box and the mesh are exact
    assert shapes.overshoot[l3] == SPHERE_OVERSHOOT
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * [
        0.12,
        0.025,
        0.025,
    ]
    box = corners @ _rpy(0.2, -0.1, 0.3).T + [0.12, 0, 0]
    wedge = (_stl_vertices(WEDGE) * 0.5) @ _rpy(0, 0, math.pi / 2).T + [0.24, 0, 0]
    ball = sphere_vertices(0.02, (0.26, 0.0, 0.02))
    union = np.concatenate([box, wedge, ball])
    expected = union[ConvexHull(union).vertices]
    assert _same_rows(shapes.vertices[l3], expected, atol=1e-12)


def test_mesh_only_link_is_the_stl_hull(tmp_path):
    """link3 with only its mesh element: the vertex set is exactly the 6 STL vertices, placed; with
    the mesh missing the node's fallback would be a 504-vertex capsule instead."""
    text = PRIMS.read_text()
    box = (
        '<collision>\n      <origin xyz="0.12 0 0" rpy="0.2 -0.1 0.3"/>\n'
        '      <geometry><box size="0.24 0.05 0.05"/></geometry>\n    </collision>\n    '
    )
    sphere = (
        '\n    <collision>\n      <origin xyz="0.26 0 0.02" rpy="0 0 0"/>\n'
        '      <geometry><sphere radius="0.02"/></geometry>\n    </collision>'
    )
    assert box in text and sphere in text
    (tmp_path / "meshes").mkdir()
    shutil.copy(WEDGE, tmp_path / "meshes" / "wedge.stl")
    path = tmp_path / "mesh_only.urdf"
    path.write_text(text.replace(box, "").replace(sphere, ""))
    model = KinematicModel.from_urdf(str(path))
    l3 = model.link_names.index("link3")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        shapes = link_shapes(model, missing_mesh="warn")
    wedge = (_stl_vertices(WEDGE) * 0.5) @ _rpy(0, 0, math.pi / 2).T + [0.24, 0, 0]
    assert shapes.source[l3] == "collision" and shapes.overshoot[l3] == 0.0
    assert _same_rows(shapes.vertices[l3], wedge, atol=1e-15)
    (tmp_path / "meshes" / "wedge.stl").unlink()
    with pytest.warns(RuntimeWarning, match=r"link 'link3' collision\[0\] \(mesh\).*not found"):
        fallback = link_shapes(KinematicModel.from_urdf(str(path)), missing_mesh="warn")
    assert len(fallback.vertices[l3]) > 100 and not _same_rows(
        fallback.vertices[l3], wedge, atol=1e-3
    )
