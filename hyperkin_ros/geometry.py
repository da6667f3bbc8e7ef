"""Link geometry as finite vertex sets whose convex hulls contain the link bodies.

Used by :mod:`hyperkin_ros.bounds`.  numpy only at import; meshes are read
with trimesh (imported lazily, never touching the network; files located, capped and read by
:mod:`hyperkin_ros.meshes`) and vertex sets
are reduced to their convex hull with scipy (lazily; lossless, skipped when
scipy is missing).

Why vertex sets suffice: the j-th motion field v(r) = a_j + Φ_j r is affine in
the world point r, so |v(r)| is convex and its maximum over a convex polytope
is reached at a vertex; the maximum over a union of polytopes is the maximum
over all their vertices.  Each primitive is therefore replaced by a polytope
P ⊇ body:

* **box** (size x y z): its 8 corners, exact (P = body).
* **mesh**: the vertices of the (scaled) mesh, reduced to their convex hull:
  exact for the maximum over the mesh body (the solid lies inside the hull and
  the hull's vertices are mesh vertices).
* **cylinder** (radius R, length h): the prism over the regular
  ``CYLINDER_SIDES``-gon circumscribed about the end discs (circumradius
  R / cos(π/k)).  Worst-case overshoot ``CYLINDER_OVERSHOOT`` =
  1/cos(π/k) − 1 = 0.863 % for k = 24.
* **sphere** (radius R): a geodesic polytope, the frequency-``SPHERE_FREQUENCY``
  subdivision of the icosahedron with vertices pushed out to radius R / d_min,
  where d_min is the smallest distance from the centre of the planes of its
  triangles (unit vertices).  Every ray from the centre crosses one triangle
  (the triangles' cones tile space) at distance ≥ d_min·ρ ≥ R, so the convex
  polytope contains the ball.  Worst-case overshoot ``SPHERE_OVERSHOOT`` =
  1/d_min − 1 = 1.160 % for frequency 5 (252 vertices).
* **capsule** fallback (radius r, a segment): the convex hull of the sphere
  polytope placed at both ends; overshoot ``SPHERE_OVERSHOOT``.
* **point** (links with neither geometry nor child joints: tool, TCP, flange
  frames): the ball of radius ``point_radius`` about the link origin; radius 0
  (the default) is the origin itself, one vertex, exact (the bound is the
  field's norm at the origin); radius > 0 the sphere polytope above.

Proof of the overshoot figures: a circumscribed polytope P of a body C that is
centrally symmetric about c0 satisfies P ⊆ c0 + s (C − c0) with s = 1 + overshoot
(all vertices of P are within s·R of the axis / centre, and the axial extent is
not enlarged).  A point of the scaled body is c0 + s y with c0 ± y ∈ C; with
u = v(c0), w = Φ y: |u + s w|² = |u|² + 2s u·w + s²|w|² ≤ s² (|u|² + 2|u·w| + |w|²)
= s² max(|v(c0 + y)|², |v(c0 − y)|²), so max_P |v| ≤ s · max_C |v| for every
affine field, and never below max_C |v| since C ⊆ P.  Unions of such shapes keep
the ratio (the maximum over a union is the largest of the per-shape maxima).
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .meshes import (  # noqa: F401  (re-exported: the mesh part of this module's API)
    DEFAULT_MAX_MESH_BYTES,
    DEFAULT_MAX_MESH_VERTICES,
    MESH_SUFFIXES,
    MeshLimits,
    Resolver,
    check_mesh_file,
    mesh_limits,
    mesh_vertices,
    resolve_mesh_uri,
)

__all__ = [
    "CYLINDER_SIDES",
    "SPHERE_FREQUENCY",
    "CYLINDER_OVERSHOOT",
    "SPHERE_OVERSHOOT",
    "DEFAULT_CAPSULE_RADIUS",
    "DEFAULT_POINT_RADIUS",
    "box_vertices",
    "cylinder_vertices",
    "sphere_vertices",
    "capsule_vertices",
    "point_vertices",
    "mesh_vertices",
    "check_mesh_file",
    "mesh_limits",
    "MeshLimits",
    "MESH_SUFFIXES",
    "DEFAULT_MAX_MESH_BYTES",
    "DEFAULT_MAX_MESH_VERTICES",
    "resolve_mesh_uri",
    "hull_vertices",
    "LinkShapes",
    "link_shapes",
]

CYLINDER_SIDES = 24
"""Sides of the regular polygon circumscribed about a cylinder's discs."""

SPHERE_FREQUENCY = 5
"""Subdivision frequency of the geodesic (icosahedral) polytope circumscribed about spheres."""

DEFAULT_CAPSULE_RADIUS = 0.05
"""Radius (m) of the fallback capsule of links without collision or visual geometry but with
child joints."""

DEFAULT_POINT_RADIUS = 0.0
"""Radius (m) of the ball bounding a link with neither geometry nor child joints (0: its
origin point)."""

CYLINDER_OVERSHOOT = 1.0 / math.cos(math.pi / CYLINDER_SIDES) - 1.0
"""Worst-case relative overshoot of a cylinder's bound: 1/cos(π/k) − 1 (0.863 % for k = 24)."""

# relative push-out of circumscribed vertices, covers rounding in their construction
_SAFETY = 1e-12


def _icosahedron():
    t = (1.0 + math.sqrt(5.0)) / 2.0
    v = np.array(
        [
            [-1, t, 0],
            [1, t, 0],
            [-1, -t, 0],
            [1, -t, 0],
            [0, -1, t],
            [0, 1, t],
            [0, -1, -t],
            [0, 1, -t],
            [t, 0, -1],
            [t, 0, 1],
            [-t, 0, -1],
            [-t, 0, 1],
        ],
        float,
    )
    f = [
        (0, 11, 5),
        (0, 5, 1),
        (0, 1, 7),
        (0, 7, 10),
        (0, 10, 11),
        (1, 5, 9),
        (5, 11, 4),
        (11, 10, 2),
        (10, 7, 6),
        (7, 1, 8),
        (3, 9, 4),
        (3, 4, 2),
        (3, 2, 6),
        (3, 6, 8),
        (3, 8, 9),
        (4, 9, 5),
        (2, 4, 11),
        (6, 2, 10),
        (8, 6, 7),
        (9, 8, 1),
    ]
    return v / np.linalg.norm(v, axis=1)[:, None], f


@lru_cache(maxsize=None)
def _unit_sphere_polytope(frequency: int = SPHERE_FREQUENCY):
    """Vertices P (m, 3) with conv(P) ⊇ unit ball, and the overshoot max|P| − 1."""
    base, faces = _icosahedron()
    verts: list[np.ndarray] = []
    key: dict[tuple, int] = {}
    tris = []

    def add(p):
        p = p / np.linalg.norm(p)
        k = tuple(np.round(p, 9))
        if k not in key:
            key[k] = len(verts)
            verts.append(p)
        return key[k]

    fr = frequency
    for a, b, c in faces:
        pa, pb, pc = base[a], base[b], base[c]
        idx = {
            (i, j): add(pa + (pb - pa) * i / fr + (pc - pa) * j / fr)
            for i in range(fr + 1)
            for j in range(fr + 1 - i)
        }
        for i in range(fr):
            for j in range(fr - i):
                tris.append((idx[i, j], idx[i + 1, j], idx[i, j + 1]))
                if i + j < fr - 1:
                    tris.append((idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]))
    v = np.array(verts)
    t = np.array(tris)
    normal = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    normal /= np.linalg.norm(normal, axis=1)[:, None]
    d_min = float(np.min(np.abs(np.einsum("ij,ij->i", normal, v[t[:, 0]]))))
    scale = (1.0 + _SAFETY) / d_min
    out = v * scale
    out.setflags(write=False)
    return out, scale - 1.0


SPHERE_OVERSHOOT = _unit_sphere_polytope()[1]
"""Worst-case relative overshoot of a sphere's (and capsule's) bound (1.160 % at frequency 5)."""


def box_vertices(size) -> np.ndarray:
    """The 8 corners of a box of full extents ``size`` centred at the origin (exact)."""
    h = 0.5 * np.asarray(size, float)
    s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    return s * h


def cylinder_vertices(radius: float, length: float, sides: int = CYLINDER_SIDES) -> np.ndarray:
    """Prism over the regular ``sides``-gon circumscribed about a z-axis cylinder."""
    rho = radius / math.cos(math.pi / sides) * (1.0 + _SAFETY)
    ang = 2.0 * math.pi * np.arange(sides) / sides
    ring = np.stack([rho * np.cos(ang), rho * np.sin(ang)], axis=1)
    z = np.full((sides, 1), 0.5 * length)
    return np.concatenate([np.hstack([ring, -z]), np.hstack([ring, z])])


def sphere_vertices(radius: float, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Geodesic polytope circumscribed about a sphere (overshoot ``SPHERE_OVERSHOOT``)."""
    return _unit_sphere_polytope()[0] * radius + np.asarray(center, float)


def capsule_vertices(p0, p1, radius: float) -> np.ndarray:
    """Circumscribed polytope of the capsule (segment p0–p1 thickened by ``radius``)."""
    if np.allclose(p0, p1, rtol=0, atol=1e-15):
        return sphere_vertices(radius, p0)
    return np.concatenate([sphere_vertices(radius, p0), sphere_vertices(radius, p1)])


def point_vertices(radius: float) -> np.ndarray:
    """Vertices of the ball of ``radius`` (m) about the link origin: radius 0 gives the origin
    itself, one vertex (exact); radius > 0 the sphere polytope (overshoot ``SPHERE_OVERSHOOT``)."""
    return np.zeros((1, 3)) if radius == 0 else sphere_vertices(radius)


def hull_vertices(points: np.ndarray) -> np.ndarray:
    """Vertices of the convex hull of ``points`` (lossless for maxima of convex functions).

    Falls back to the de-duplicated points when scipy is missing or the set is
    degenerate (flat, collinear), which is still exact, only larger.
    """
    pts = np.unique(np.asarray(points, float), axis=0)
    if len(pts) <= 4:
        return pts
    try:
        from scipy.spatial import ConvexHull
    except ImportError:  # pragma: no cover - scipy ships with the environment
        return pts
    try:
        return pts[np.sort(ConvexHull(pts).vertices)]
    except Exception:  # QhullError on degenerate input: keep every point
        return pts


# ---------------------------------------------------------------------------- links
@dataclass(frozen=True)
class LinkShapes:
    """Per link: vertices (link frame) whose hull contains the body, where they came from."""

    link_names: tuple[str, ...]
    vertices: tuple[np.ndarray, ...]  # (m_l, 3), m_l >= 1 for every link
    # "collision", "visual", "capsule", "none" (no geometry: the point ball)
    source: tuple[str, ...]
    overshoot: np.ndarray  # (L,) worst-case relative overshoot of the bound of each link


def _check_positive(value, what, where):
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {what} {value!r} is not numeric") from None
    if arr.size == 0 or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{where}: {what} must be finite and > 0, got {value!r}")
    return arr


def _element_vertices(elem, where, resolver, base_dir, missing_mesh, fallback):
    """(vertices in link frame, overshoot) of one <collision>/<visual> element."""
    g = elem.geometry
    if g is None:
        raise ValueError(f"{where} has no <geometry>")
    if g.box is not None:
        size = g.box.size
        if size is None or np.size(size) != 3:
            raise ValueError(f"{where} (box): size must have 3 numbers, got {size!r}")
        v, over = box_vertices(_check_positive(size, "box size", f"{where} (box)")), 0.0
    elif g.cylinder is not None:
        r = _check_positive(g.cylinder.radius, "cylinder radius", f"{where} (cylinder)")
        h = _check_positive(g.cylinder.length, "cylinder length", f"{where} (cylinder)")
        v, over = cylinder_vertices(float(r), float(h)), CYLINDER_OVERSHOOT
    elif g.sphere is not None:
        r = _check_positive(g.sphere.radius, "sphere radius", f"{where} (sphere)")
        v, over = sphere_vertices(float(r)), SPHERE_OVERSHOOT
    elif g.mesh is not None:
        fname = g.mesh.filename
        if not fname:
            raise ValueError(f"{where} (mesh): no filename")
        scale = (
            np.ones(3)
            if g.mesh.scale is None
            else np.broadcast_to(np.asarray(g.mesh.scale, dtype=float), (3,))
        )
        if not np.all(np.isfinite(scale)) or np.any(scale == 0):
            raise ValueError(
                f"{where} (mesh {fname!r}): scale must be finite and non-zero, "
                f"got {g.mesh.scale!r}"
            )
        path = resolve_mesh_uri(fname, resolver, base_dir)
        if not os.path.isfile(path):
            msg = f"{where} (mesh): file {fname!r} not found (looked for {path!r})"
            if missing_mesh == "warn":
                warnings.warn(
                    msg + "; using the fallback capsule instead", RuntimeWarning, stacklevel=4
                )
                return fallback(), SPHERE_OVERSHOOT, True
            raise ValueError(
                msg + "; pass resolver={'pkg': '/path/to/pkg'} or missing_mesh='warn'"
            )
        try:
            check_mesh_file(path)
        except (OSError, ValueError) as exc:  # refused whatever missing_mesh says
            raise ValueError(f"{where} (mesh {fname!r}): {exc}") from None
        try:
            raw = mesh_vertices(path)
        except Exception as exc:
            raise ValueError(
                f"{where} (mesh {fname!r}): unreadable mesh file {path!r}: "
                f"{type(exc).__name__}: {exc}"
            ) from None
        if not np.all(np.isfinite(raw)):
            raise ValueError(f"{where} (mesh {fname!r}): non-finite vertices in {path!r}")
        v, over = hull_vertices(raw * scale), 0.0
    else:
        raise ValueError(f"{where} has an empty or unsupported <geometry>")
    origin = np.eye(4) if elem.origin is None else np.asarray(elem.origin, dtype=float)
    if origin.shape != (4, 4) or not np.all(np.isfinite(origin)):
        raise ValueError(f"{where}: bad <origin>")
    return v @ origin[:3, :3].T + origin[:3, 3], over, False


def _joint_anchor(model, i: int) -> np.ndarray:
    """A point of link i's joint axis in link i's frame (closest to the frame origin)."""
    w, v = model.twist[i, :3], model.twist[i, 3:]
    if model.kind[i] == 1 and np.dot(w, w) > 0:  # revolute: axis point w × v / |w|²
        return np.cross(w, v) / np.dot(w, w)
    return np.zeros(3)


def _check_radius(value, what: str, allow_zero: bool) -> float:
    """``value`` as a float radius (m): finite and > 0 (>= 0 with ``allow_zero``), else
    ValueError."""
    try:
        if isinstance(value, (bool, np.bool_)):
            raise TypeError
        r = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a number (m), got {value!r}") from None
    if not math.isfinite(r) or r < 0 or (r == 0 and not allow_zero):
        raise ValueError(
            f"{what} must be finite and {'>=' if allow_zero else '>'} 0 (m), got {value!r}"
        )
    return r


def link_shapes(
    model,
    *,
    capsule_radius: float = DEFAULT_CAPSULE_RADIUS,
    point_radius: float = DEFAULT_POINT_RADIUS,
    resolver: Resolver = None,
    missing_mesh: str = "error",
) -> LinkShapes:
    """Vertex sets of every link of ``model`` (link frames), see the module docstring.

    Per link: its ``<collision>`` elements; if it has none, its ``<visual>``
    elements; if it has neither (or the model has no URDF, e.g. ``from_dh``),
    the **fallback capsule** of radius ``capsule_radius``: the union of the
    capsules from the link origin to the joint anchor of every child link
    (the child joint's origin for URDF joints; for DH chains the point of the
    child's joint axis nearest to the child frame, so the d offsets are
    covered) and, for a link with children, from its own joint anchor to its
    origin (the DH common normal; zero length for URDF joints).  A link with
    neither geometry nor children (a tool or TCP frame; for ``from_dh`` chains
    the last link) has source "none" and the **point ball** of radius
    ``point_radius`` (m) about its origin: radius 0 is its origin, one vertex,
    so its bound is the field's norm there (overshoot 0); radius > 0 the sphere
    polytope (overshoot ``SPHERE_OVERSHOOT``).  Every link has >= 1 vertex.
    Elements are validated here: ``ValueError`` names the link and
    the element (``link 'x' collision[2] (cylinder): ...``).
    """
    if missing_mesh not in ("error", "warn"):
        raise ValueError(f"missing_mesh must be 'error' or 'warn', got {missing_mesh!r}")
    r_caps = _check_radius(capsule_radius, "capsule_radius", allow_zero=False)
    r_point = _check_radius(point_radius, "point_radius", allow_zero=True)
    names = model.link_names
    nl = len(names)
    children: list[list[int]] = [[] for _ in range(nl)]
    for i in range(1, nl):
        children[int(model.parent[i])].append(i)
    robot = None if model.urdf is None else model.urdf.robot
    links = {} if robot is None else {l.name: l for l in robot.links}
    base_dir = None
    if model.urdf is not None and model.urdf.source not in ("<string>", None):
        base_dir = os.path.dirname(os.path.abspath(model.urdf.source))

    def capsule(i):
        if not children[i]:
            return None
        anchors = [
            model.origin[c][:3, :3] @ _joint_anchor(model, c) + model.origin[c][:3, 3]
            for c in children[i]
        ]
        if i != 0:
            anchors.append(_joint_anchor(model, i))
        zero = np.zeros(3)
        return np.concatenate([capsule_vertices(zero, p, r_caps) for p in anchors])

    verts, source, over = [], [], np.zeros(nl)
    for i, name in enumerate(names):
        link = links.get(name)
        elems, kind = [], "capsule"
        if link is not None and link.collisions:
            elems, kind = link.collisions, "collision"
        elif link is not None and link.visuals:
            elems, kind = link.visuals, "visual"
        if elems:
            parts = []
            for k, elem in enumerate(elems):
                where = f"link {name!r} {kind}[{k}]"

                def fallback(i=i, where=where):
                    c = capsule(i)
                    return sphere_vertices(r_caps) if c is None else c

                v, o, _ = _element_vertices(
                    elem, where, resolver, base_dir, missing_mesh, fallback
                )
                parts.append(v)
                over[i] = max(over[i], o)
            verts.append(hull_vertices(np.concatenate(parts)))
            source.append(kind)
            continue
        c = capsule(i)
        if c is None:  # neither geometry nor children: the point ball
            verts.append(point_vertices(r_point))
            source.append("none")
            over[i] = 0.0 if r_point == 0 else SPHERE_OVERSHOOT
        else:
            verts.append(hull_vertices(c))
            source.append("capsule")
            over[i] = SPHERE_OVERSHOOT
    over.setflags(write=False)
    return LinkShapes(names, tuple(verts), tuple(source), over)
