"""Rigorous per-link bounds of the motion fields over the link geometry ("jerk bounds").

For every link and order j the bound is max |a_j + Φ_j r| over all points r of
the link's body at the current pose, and the world point where it is reached.
Orders 1, 2, 3 are the peak speed (m/s), acceleration (m/s²) and jerk (m/s³).

The field is affine in r and its norm convex, so the maximum over a convex
polytope is at a vertex.  Each link is represented by a vertex set (link
frame) whose convex hull contains the body, built once per model by
:func:`hyperkin_ros.geometry.link_shapes` (boxes and meshes exact, cylinders
and spheres by circumscribed polytopes):

=========  ==============================================  ======================
shape      polytope                                        worst-case overshoot
=========  ==============================================  ======================
box        its 8 corners                                   0 (exact)
mesh       convex hull of its (scaled) vertices            0 (exact)
cylinder   prism over the circumscribed regular 24-gon     1/cos(π/24) − 1 = 0.863 %
sphere     geodesic polytope (icosahedron, frequency 5)    1/d_min − 1 = 1.160 %
capsule    hull of two such geodesic polytopes             1.160 %
point      the link origin (``point_radius`` 0, default)   0 (exact)
           or the geodesic polytope of that radius         1.160 %
=========  ==============================================  ======================

"point" is the bound of a link with neither collision nor visual geometry and
no child joint (a tool, TCP or flange frame, the iiwa's ``iiwa_link_ee``): the
ball of radius ``point_radius`` (m) about its origin, so with the default 0 its
bound is the norm of the field at its origin — never 0 for a moving frame.
Links with child joints but no geometry get the fallback capsule
(``capsule_radius``).

The bound is never below the true maximum and never above (1 + overshoot) ×
the true maximum (proof in :mod:`hyperkin_ros.geometry`); ``b.overshoot``
gives the figure of each link.  The vertices are transformed by the real pose
of the link (``fields.pose``, the real part of the same POE), so bounds and
points are world quantities consistent with the fields.

Rounding: "never below" holds up to floating-point rounding of the field
evaluation itself (relative ~1e-15); circumscribed vertices are pushed out by
a further 1e-12 relative.

Orders and layout: ``orders=None`` computes j = 1..n (column i is order
i + 1); ``orders=[3]`` (or any subset) computes only those, in the order given
(``b.orders``), which costs proportionally less — index with ``b.norm(j)`` /
``b.point(j)``.  ``b.max_norm`` is (…, L, len(orders)), ``b.argmax`` (…, L,
len(orders), 3).

Evaluation: when numba is importable (and ``HYPERKIN_FAST`` is not ``0``) the
work is the compiled pass of :mod:`hyperkin_ros._link_kernel` (the pipeline's): per sample,
link and order one pass over the link's own vertices (no padding), the same
maximum to 1e-12 relative as the numpy path (test/test_bounds.py runs every
test on both and compares them).  The numpy path, the reference and the
fallback, is a few vectorised calls over all links at once: world vertices
W = g V (homogeneous, padded to one count per link by repeating a vertex),
values [Φ_j | a_j] W for the requested orders, squared norms (a 0/1 block-sum
matmul), argmax and two gathers; batches are cut into L2-sized chunks and
links are grouped by vertex count to cut padding.  Vertex sets are cached per
model (module-level ``WeakKeyDictionary``; the model stays immutable): call
:func:`prepare_geometry` up front to pay the one-off cost (mesh loading,
hulls) outside the control loop.

Measured (``benchmarks/bench_bounds.py``, iiwa7, 9 links, 504 vertices, n = 3,
one run on a shared 2-core VM), per ``field_bounds`` call on top of the fields:
compiled 9.5 µs (all orders) / 7.4 µs (``orders=[3]``) single sample, 4.3 / 1.5 µs
per sample batched 1000; numpy 25.5 / 22.9 µs single, 12.0 / 5.4 µs batched.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field
from typing import Iterable, Mapping

import numpy as np

from ._jit import AVAILABLE
from .geometry import (
    CYLINDER_OVERSHOOT,
    DEFAULT_CAPSULE_RADIUS,
    DEFAULT_POINT_RADIUS,
    SPHERE_OVERSHOOT,
    LinkShapes,
    link_shapes,
)

__all__ = [
    "FieldBounds",
    "LinkGeometry",
    "Limits",
    "LimitCheck",
    "ResolvedLimits",
    "field_bounds",
    "prepare_geometry",
    "check_limits",
    "resolve_limits",
    "link_jerk_limits",
    "CYLINDER_OVERSHOOT",
    "SPHERE_OVERSHOOT",
    "DEFAULT_CAPSULE_RADIUS",
    "DEFAULT_POINT_RADIUS",
]

# floats per batch chunk of the (B, L, 3m, K) value array (256 KiB, stays in L2)
_CHUNK_ELEMENTS = 1 << 15
# batches at least this large use per-bucket padding (less padding, more calls)
_BUCKET_MIN_BATCH = 8
_BUCKET_COST = 96  # padded vertices a bucket must save to be worth its extra numpy calls


@dataclass(frozen=True, eq=False)
class LinkGeometry:
    """Precomputed vertex sets of one model (built by :func:`prepare_geometry`).

    ``vertices_h`` is (L, 4, K): homogeneous link-frame vertices, every link padded
    to K columns by repeating one of its vertices (lossless for a maximum).  Every
    link has at least one vertex; links in ``no_geometry`` (neither geometry nor
    child joints) hold their point ball (radius ``point_radius``; 0: the origin).
    """

    shapes: LinkShapes
    vertices_h: np.ndarray  # (L, 4, K)
    has_geometry: np.ndarray  # (L,) bool: own geometry or a capsule (False for no_geometry links)
    no_geometry: tuple[str, ...]
    count: np.ndarray  # (L,) real vertex count per link (>= 1)
    buckets: tuple[tuple[np.ndarray, np.ndarray], ...]  # (link indices, (l, 4, K_b)) for batches

    @property
    def link_names(self) -> tuple[str, ...]:
        return self.shapes.link_names

    @property
    def overshoot(self) -> np.ndarray:
        return self.shapes.overshoot


@dataclass(frozen=True, eq=False)
class FieldBounds:
    """Per-link maxima of the motion fields over the link geometry.

    ``max_norm[..., l, i]`` is max |a_j + Φ_j r| (m/s^j) over link
    ``link_names[l]`` for order ``j = orders[i]`` and ``argmax[..., l, i]`` the
    world point (m) where it is reached.  With the default ``orders=None``,
    ``orders = (1, …, n)`` so index i is order i + 1; with a subset (e.g.
    ``orders=[3]``) only those are computed and stored, in the given order — use
    :meth:`norm` / :meth:`point` to index by order.  Leading axis N for batches.
    Links in ``no_geometry`` have neither collision nor visual geometry nor a
    child joint (tool / TCP frames): they are bounded over the ball of radius
    ``point_radius`` about their origin — with the default 0 the bound is the
    field's norm at the origin and argmax the origin itself (overshoot 0).
    ``overshoot[l]`` is the worst-case relative overshoot of link l's bound;
    ``source[l]`` is "collision", "visual", "capsule" or "none" (no_geometry).
    """

    link_names: tuple[str, ...]
    orders: tuple[int, ...]
    max_norm: np.ndarray  # (L, m) or (N, L, m)
    argmax: np.ndarray  # (L, m, 3) or (N, L, m, 3)
    no_geometry: tuple[str, ...]
    overshoot: np.ndarray  # (L,)
    source: tuple[str, ...]

    @property
    def batched(self) -> bool:
        return self.max_norm.ndim == 3

    def _col(self, order: int) -> int:
        try:
            return self.orders.index(int(order))
        except ValueError:
            raise ValueError(
                f"order {order} was not computed (orders {self.orders}); "
                f"pass orders=[..., {order}] to field_bounds"
            ) from None

    def norm(self, order: int) -> np.ndarray:
        """Bounds of one order for every link: (L,) or (N, L)."""
        return self.max_norm[..., self._col(order)]

    def point(self, order: int) -> np.ndarray:
        """World points of the maxima of one order: (L, 3) or (N, L, 3)."""
        return self.argmax[..., self._col(order), :]

    @property
    def jerk(self) -> np.ndarray:
        """Order-3 bounds (m/s³), (L,) or (N, L)."""
        return self.norm(3)

    def as_dict(self, order: int = 3) -> dict[str, float]:
        """{link: bound} of one order for a single sample."""
        if self.batched:
            raise ValueError("as_dict needs a single sample")
        return dict(zip(self.link_names, self.norm(order).tolist()))


# ------------------------------------------------------------------------------ geometry cache
_CACHE: "weakref.WeakKeyDictionary[object, dict]" = weakref.WeakKeyDictionary()


def _radius_key(value):
    """A radius as a cache key (validated by link_shapes on a miss; a non-number keys as
    itself)."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return ("raw", repr(value))


def _resolver_key(resolver):
    if resolver is None:
        return None
    if isinstance(resolver, Mapping):
        return ("map", tuple(sorted((str(k), str(v)) for k, v in resolver.items())))
    try:
        hash(resolver)
    except TypeError:
        return ("id", id(resolver))
    return ("call", resolver)  # kept alive by the cache, so the key cannot be reused


def prepare_geometry(
    model,
    *,
    capsule_radius: float = DEFAULT_CAPSULE_RADIUS,
    resolver=None,
    missing_mesh: str = "error",
    point_radius: float = DEFAULT_POINT_RADIUS,
) -> LinkGeometry:
    """Vertex sets of ``model``'s links, built once and cached per model and options.

    ``capsule_radius`` (m, > 0): radius of the fallback capsule of links without
    geometry but with child joints; ``point_radius`` (m, >= 0): radius of the ball
    about the origin of links with neither geometry nor child joints (0: the
    origin point); ``resolver``: dict
    package → directory or callable uri → path for ``package://`` meshes (then
    ``AMENT_PREFIX_PATH`` share dirs and ``ROS_PACKAGE_PATH``);
    ``missing_mesh``: "error" (``ValueError``) or "warn" (warning, fallback
    capsule).  Raises ``ValueError`` naming the link and element for malformed
    geometry, and for a radius that is not finite or out of range.
    """
    key = (
        _radius_key(capsule_radius),
        _radius_key(point_radius),
        None if resolver is None else _resolver_key(resolver),
        missing_mesh,
    )
    try:
        per_model = _CACHE.get(model)  # hit: no new weak reference (the per-sample path)
        if per_model is None:
            per_model = _CACHE.setdefault(model, {})
    except TypeError:  # not weak-referenceable: no caching
        per_model = {}
    geom = per_model.get(key)
    if geom is not None:
        return geom
    shapes = link_shapes(
        model,
        capsule_radius=capsule_radius,
        point_radius=point_radius,
        resolver=resolver,
        missing_mesh=missing_mesh,
    )
    nl = len(shapes.link_names)
    count = np.array([len(v) for v in shapes.vertices], dtype=np.intp)
    k = max(1, int(count.max()) if nl else 1)
    vh = np.zeros((nl, 4, k))
    vh[:, 3, :] = 1.0
    for i, v in enumerate(shapes.vertices):
        vh[i, :3, : len(v)] = v.T
        vh[i, :3, len(v) :] = v[0][:, None]
    has = np.array([s != "none" for s in shapes.source], dtype=bool)
    for arr in (vh, has, count):
        arr.setflags(write=False)
    geom = LinkGeometry(
        shapes,
        vh,
        has,
        tuple(n for n, h in zip(shapes.link_names, has) if not h),
        count,
        _buckets(vh, count),
    )
    per_model[key] = geom
    return geom


def _buckets(vh: np.ndarray, count: np.ndarray):
    """Group the links by vertex count (batched path): fewer padded columns.

    Links sorted by count are split into consecutive groups minimising
    Σ (links × largest count) + _BUCKET_COST per group (dynamic programme).
    """
    live = np.flatnonzero(count > 0)
    if live.size == 0:
        return ()
    order = live[np.argsort(count[live], kind="stable")]
    c = count[order]
    n = len(order)
    if n > 512:  # huge models: one bucket
        cut = [0, n]
    else:
        best = np.full(n + 1, np.inf)
        best[0], prev = 0.0, np.zeros(n + 1, dtype=np.intp)
        for e in range(1, n + 1):
            for s in range(e):
                cost = best[s] + (e - s) * c[e - 1] + _BUCKET_COST
                if cost < best[e]:
                    best[e], prev[e] = cost, s
        cut, e = [n], n
        while e > 0:
            e = prev[e]
            cut.append(e)
        cut = cut[::-1]
    out = []
    for s, e in zip(cut[:-1], cut[1:]):
        idx = np.sort(order[s:e])
        sub = np.ascontiguousarray(vh[idx, :, : int(count[idx].max())])
        for arr in (idx, sub):
            arr.setflags(write=False)
        out.append((idx, sub))
    return tuple(out)


# ------------------------------------------------------------------------------ bounds
def _normalise_orders(orders, n: int) -> tuple[int, ...]:
    if orders is None:
        return tuple(range(1, n + 1))
    if isinstance(orders, (int, np.integer)):
        orders = (orders,)
    out = tuple(int(j) for j in orders)
    if not out:
        raise ValueError("orders must not be empty")
    for j in out:
        if not 1 <= j <= n:
            raise ValueError(f"order {j} not available: the fields have orders 1..{n}")
    if len(set(out)) != len(out):
        raise ValueError(f"orders {out} has duplicates")
    return out


_INDEX_CACHE: dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _gather_index(rows: int, m: int):
    """Cached flat indices for the gathers, and the (m, 3m) block-sum matrix."""
    key = (rows, m)
    hit = _INDEX_CACHE.get(key)
    if hit is None:
        if len(_INDEX_CACHE) > 64:
            _INDEX_CACHE.clear()
        hit = (
            np.arange(rows * m),
            np.repeat(np.arange(rows), m),
            np.kron(np.eye(m), np.ones((1, 3))),
        )
        _INDEX_CACHE[key] = hit
    return hit


def _bounds_block(phi, a, pose, vh):
    """Core evaluation for a block: phi (B, L, m, 3, 3), a (B, L, m, 3), pose (B, L, 4, 4).

    One matmul places every vertex in the world (W = g V), one evaluates all
    orders on all vertices ([Φ_j | a_j] W), one sums the squared components
    (a 0/1 block matrix), then argmax and two gathers.
    """
    b, nl, m = a.shape[:3]
    k = vh.shape[-1]
    flat, rows, blocksum = _gather_index(b * nl, m)
    w = pose @ vh  # (B, L, 4, K) world vertices (homogeneous)
    f = np.concatenate([phi, a[..., None]], axis=-1).reshape(b, nl, 3 * m, 4)
    val = f @ w  # (B, L, 3m, K): field values at the vertices
    val *= val
    sq = (blocksum @ val).reshape(-1, k)  # (B*L*m, K) squared norms
    idx = sq.argmax(axis=-1)
    norm = np.sqrt(sq[flat, idx]).reshape(b, nl, m)
    point = w.reshape(b * nl, 4, k)[rows, :3, idx].reshape(b, nl, m, 3)
    return norm, point


_BOUND_COLUMNS: dict[tuple[tuple[int, ...], int], np.ndarray] = {}


def _compiled_bounds(phi, a, pose, geometry: LinkGeometry, ords: tuple[int, ...], n: int):
    """The compiled per-link pass of :mod:`hyperkin_ros._link_kernel` (the pipeline's) on
    batched float64 fields, every link, the orders ``ords``: (norm (B, L, m), point
    (B, L, m, 3))."""
    from . import _link_kernel

    col = _BOUND_COLUMNS.get((ords, n))
    if col is None:
        if len(_BOUND_COLUMNS) > 256:  # bounded, whatever order subsets callers ask for
            _BOUND_COLUMNS.clear()
        col = np.full(n, -1, dtype=np.int64)
        col[np.asarray(ords) - 1] = np.arange(len(ords))
        _BOUND_COLUMNS[(ords, n)] = col
    b, nl, m = a.shape[0], a.shape[1], len(ords)
    norm, point = np.empty((b, nl, m)), np.empty((b, nl, m, 3))
    _link_kernel.link_pass(
        phi,
        a,
        pose,
        np.arange(nl, dtype=np.int64),
        *_link_kernel.pack(geometry),
        col,
        np.zeros(nl),
        False,
        -1,
        np.empty((b, nl, 3)),
        np.empty((b, nl, n, 3)),
        np.zeros((b, nl, 2, 3)),
        norm,
        point,
        np.empty((b, nl), np.bool_),
        np.empty((b, nl)),
        np.empty(b, np.bool_),
    )
    return norm, point


def field_bounds(
    model,
    fields,
    orders: Iterable[int] | int | None = None,
    *,
    geometry: LinkGeometry | None = None,
    capsule_radius: float = DEFAULT_CAPSULE_RADIUS,
    resolver=None,
    missing_mesh: str = "error",
    point_radius: float = DEFAULT_POINT_RADIUS,
) -> FieldBounds:
    """Bounds of every link's motion fields over its geometry (see the module docstring).

    ``fields``: :class:`~hyperkin_ros.kinematics.MotionFields` of ``model`` (single
    sample or batch).  ``orders``: which orders j to compute (default all
    1..n); ``orders=[3]`` is the cheap jerk-only path.  Geometry options as in
    :func:`prepare_geometry` (or pass a prepared ``geometry``).
    """
    if geometry is None:
        geometry = prepare_geometry(
            model,
            capsule_radius=capsule_radius,
            resolver=resolver,
            missing_mesh=missing_mesh,
            point_radius=point_radius,
        )
    if tuple(fields.link_names) != geometry.link_names:
        raise ValueError(
            "fields and model have different links: "
            f"{len(fields.link_names)} vs {len(geometry.link_names)}"
        )
    n = fields.order
    ords = _normalise_orders(orders, n)
    phi, a, pose = fields.phi, fields.a, fields.pose
    if a.dtype == object:  # exact/symbolic fields: bounds are floating point
        try:
            phi, a, pose = (np.asarray(x, dtype=float) for x in (phi, a, pose))
        except (TypeError, ValueError):
            raise ValueError(
                "field_bounds needs numeric fields (symbolic entries cannot be bounded)"
            ) from None
    single = a.ndim == 3
    if single:
        phi, a, pose = phi[None], a[None], pose[None]
    if AVAILABLE and phi.dtype == a.dtype == pose.dtype == np.float64:
        # compiled: the same vertices and the same maximum as the numpy path (test/test_bounds.py
        # and test/test_pipeline.py check it to 1e-12), one pass per sample and link, no padding
        c = np.ascontiguousarray
        norm, point = _compiled_bounds(c(phi), c(a), c(pose), geometry, ords, n)
    else:
        norm, point = numpy_bounds(phi, a, pose, geometry, ords, n)
    if single:
        norm, point = norm[0], point[0]
    return FieldBounds(
        geometry.link_names,
        ords,
        norm,
        point,
        geometry.no_geometry,
        geometry.overshoot,
        geometry.shapes.source,
    )


def numpy_bounds(phi, a, pose, geometry: LinkGeometry, ords: tuple[int, ...], n: int):
    """The numpy reference of :func:`field_bounds` on batched fields (B, L, …) for the orders
    ``ords``: (norm (B, L, m), point (B, L, m, 3)); every link, no_geometry ones over their
    point ball."""
    if ords != tuple(range(1, n + 1)):
        sel = np.asarray(ords) - 1
        if len(sel) == 1:
            s = int(sel[0])
            phi, a = phi[:, :, s : s + 1], a[:, :, s : s + 1]
        else:
            phi, a = phi[:, :, sel], a[:, :, sel]
    vh = geometry.vertices_h
    batch, nl, m = a.shape[:3]
    per_sample = nl * 3 * m * vh.shape[-1]
    step = max(1, _CHUNK_ELEMENTS // max(per_sample, 1))
    if batch >= _BUCKET_MIN_BATCH and len(geometry.buckets) > 1:
        norm = np.empty((batch, nl, m))
        point = np.empty((batch, nl, m, 3))
        for idx, sub in geometry.buckets:  # every link is in one bucket
            step = max(1, _CHUNK_ELEMENTS // (len(idx) * 3 * m * sub.shape[-1]))
            for s in range(0, batch, step):
                e = min(batch, s + step)
                norm[s:e, idx], point[s:e, idx] = _bounds_block(
                    phi[s:e, idx], a[s:e, idx], pose[s:e, idx], sub
                )
    elif batch <= step:
        norm, point = _bounds_block(phi, a, pose, vh)
    else:
        norm = np.empty((batch, nl, m))
        point = np.empty((batch, nl, m, 3))
        for s in range(0, batch, step):
            norm[s : s + step], point[s : s + step] = _bounds_block(
                phi[s : s + step], a[s : s + step], pose[s : s + step], vh
            )
    return norm, point


# ------------------------------------------------------------------------------ limits
_ORDER_NAMES = {1: "speed", 2: "acceleration", 3: "jerk"}


@dataclass(frozen=True)
class Limits:
    """Limits on the per-link bounds (SI units; ``inf`` = unlimited).

    ``jerk`` (m/s³) applies to every link unless ``link_jerk`` (dict link → m/s³)
    overrides it; likewise ``speed`` (m/s) / ``link_speed`` and
    ``acceleration`` (m/s²) / ``link_acceleration``.
    """

    jerk: float = math.inf
    link_jerk: Mapping[str, float] = field(default_factory=dict)
    speed: float = math.inf
    link_speed: Mapping[str, float] = field(default_factory=dict)
    acceleration: float = math.inf
    link_acceleration: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class LimitCheck:
    """Result of :func:`check_limits`.

    ``exceeded`` (…, L) bool: some limited order of the link is above its limit.
    ``margin`` (…, L): jerk limit − jerk bound (m/s³; inf where unlimited).
    ``margins[j]`` / ``exceeded_by_order[j]``: the same for each order j checked
    (1 speed, 2 acceleration, 3 jerk).  ``limit[j]`` (L,): the limit applied.
    ``any_exceeded``: bool (single sample) or (N,) bool.
    """

    link_names: tuple[str, ...]
    exceeded: np.ndarray
    margin: np.ndarray
    margins: dict[int, np.ndarray]
    exceeded_by_order: dict[int, np.ndarray]
    limit: dict[int, np.ndarray]
    any_exceeded: bool | np.ndarray

    def exceeded_links(self) -> list[str]:
        """Names of the links over a limit (single sample)."""
        if self.exceeded.ndim != 1:
            raise ValueError("exceeded_links needs a single sample")
        return [n for n, e in zip(self.link_names, self.exceeded) if e]


def _limit_value(value, what: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a number, got {value!r}") from None
    if math.isnan(v) or v < 0:
        raise ValueError(f"{what} must be >= 0 (inf = unlimited), got {value!r}")
    return v


def link_jerk_limits(model_or_links, jerk_limit, per_link=None) -> np.ndarray:
    """(L,) jerk limit per link, m/s³ (inf: none), by the node's parameter rule: ``jerk_limit``
    for every link (0 or inf: none) unless ``per_link[link]`` overrides it (0: the global one,
    inf: none).  ``model_or_links``: a model (all its links, in order) or link names.  A
    per-link limit of a link not among them, a negative, NaN or non-number raises
    ``ValueError``."""
    names = tuple(getattr(model_or_links, "link_names", model_or_links))
    per = dict(per_link or {})
    unknown = sorted(set(per) - set(names))
    if unknown:
        raise ValueError(
            f"jerk limits for links {unknown} not in the robot model; known: {', '.join(names)}"
        )

    g = _limit_value(jerk_limit, "jerk limit") or math.inf
    out = np.full(len(names), g)
    for i, n in enumerate(names):
        if n in per:
            out[i] = _limit_value(per[n], f"jerk limit of link {n!r}") or g
    return out


_LIMIT_ALIASES = {
    "jerk_limit": "jerk",
    "max_jerk": "jerk",
    "jerk_limits": "link_jerk",
    "per_link_jerk": "link_jerk",
    "per_link": "link_jerk",
    "velocity": "speed",
    "speed_limit": "speed",
    "link_velocity": "link_speed",
    "acceleration_limit": "acceleration",
}
"""Other names :func:`check_limits` accepts for the :class:`Limits` fields (alias -> field)."""


def _known_limit_keys() -> str:
    """'jerk (or jerk_limit, max_jerk), link_jerk (or ...), ...': every accepted key."""
    out = []
    for name in Limits.__dataclass_fields__:
        alias = [a for a, f in _LIMIT_ALIASES.items() if f == name]
        out.append(f"{name} (or {', '.join(alias)})" if alias else name)
    return "; ".join(out)


def _as_limits(limits) -> Limits:
    if isinstance(limits, Limits):
        return limits
    if isinstance(limits, (int, float)):
        return Limits(jerk=limits)
    if isinstance(limits, Mapping):
        kw = {}
        for k, v in limits.items():
            k2 = _LIMIT_ALIASES.get(k, k)
            if k2 not in Limits.__dataclass_fields__:
                raise ValueError(f"unknown limit {k!r}; known: {_known_limit_keys()}")
            kw[k2] = v if v is not None else (math.inf if not k2.startswith("link_") else {})
        return Limits(**kw)
    raise ValueError(
        f"limits must be a Limits, a mapping or a number, got {type(limits).__name__}"
    )


@dataclass(frozen=True, eq=False)
class ResolvedLimits:
    """Limits resolved to per-link vectors once (:func:`resolve_limits`), for fast repeated checks.

    ``vectors[j]`` (L,) is the limit of order j per link (only orders with a finite limit).
    """

    link_names: tuple[str, ...]
    vectors: dict[int, np.ndarray]


def resolve_limits(limits, link_names) -> ResolvedLimits:
    """Validate ``limits`` (as for :func:`check_limits`) against ``link_names`` once.

    Pass the result to :func:`check_limits` in a control loop: the per-sample
    cost is then a few vector operations.
    """
    if isinstance(limits, ResolvedLimits):
        return limits
    lim = _as_limits(limits)
    names = tuple(link_names)
    known = set(names)
    vectors = {}
    for j, (glob, per) in {
        1: (lim.speed, lim.link_speed),
        2: (lim.acceleration, lim.link_acceleration),
        3: (lim.jerk, lim.link_jerk),
    }.items():
        word = _ORDER_NAMES[j]
        g = _limit_value(glob, f"{word} limit")
        per = dict(per or {})
        unknown = sorted(set(per) - known)
        if unknown:
            raise ValueError(
                f"per-link {word} limits for unknown links {unknown}; known: {', '.join(names)}"
            )
        vec = np.array(
            [
                _limit_value(per[n], f"{word} limit of link {n!r}") if n in per else g
                for n in names
            ],
            dtype=float,
        )
        if np.any(np.isfinite(vec)):
            vec.setflags(write=False)
            vectors[j] = vec
    return ResolvedLimits(names, vectors)


def check_limits(bounds: FieldBounds, limits) -> LimitCheck:
    """Compare per-link bounds with limits.

    ``limits``: a :class:`Limits`, a mapping with the same keys (``jerk``,
    ``link_jerk``, ``speed``, ``link_speed``, ``acceleration``,
    ``link_acceleration``; aliases ``jerk_limit``/``max_jerk``,
    ``jerk_limits``/``per_link_jerk``/``per_link``, ``velocity``/``speed_limit``,
    ``link_velocity``, ``acceleration_limit``), a number (a global jerk limit), or a
    :class:`ResolvedLimits` from :func:`resolve_limits` (fastest).  Orders whose
    limits are all infinite are not checked; a finite limit for an order that
    ``bounds`` does not contain raises ``ValueError``, as do unknown link names
    and negative or NaN limits.  A bound equal to its limit is not exceeded.
    """
    res = resolve_limits(limits, bounds.link_names)
    names = bounds.link_names
    if res.link_names != names:
        raise ValueError("limits were resolved for other links than the bounds have")
    margins, exceeded_by, applied = {}, {}, {}
    for j, vec in res.vectors.items():
        if j not in bounds.orders:
            raise ValueError(
                f"a {_ORDER_NAMES[j]} limit is set but the bounds have no order {j} "
                f"(orders {bounds.orders}); compute them with orders including {j}"
            )
        value = bounds.norm(j)
        with np.errstate(invalid="ignore"):
            margins[j] = vec - value
        exceeded_by[j] = value > vec
        applied[j] = vec
    shape = bounds.max_norm.shape[:-1]
    if len(exceeded_by) == 1:
        exceeded = next(iter(exceeded_by.values()))
    else:
        exceeded = np.zeros(shape, dtype=bool)
        for e in exceeded_by.values():
            exceeded |= e
    margin = margins.get(3)
    if margin is None:
        margin = np.full(shape, math.inf)
    any_ex = exceeded.any(axis=-1)
    if not bounds.batched:
        any_ex = bool(any_ex)
    return LimitCheck(names, exceeded, margin, margins, exceeded_by, applied, any_ex)
