"""The one per-link computation: joint jets in, everything published about each link out.

Pinocchio's model/data split: a :class:`Workspace` is built once from the immutable model,
its geometry, the order n, the link selection and the jerk limits, and holds the buffers;
:func:`link_outputs` evaluates a batch of samples into them and returns a
:class:`LinkOutputs`.  The node (one sample, a backlog, the steady JointJet stream), the bag
analysis, ``check-trajectory`` and ``replay`` all call it, so their numbers agree by
construction.  Per sample and selected link (world frame, SI units):

* Φ_j, a_j (j = 1..n) of the multidual POE (eq. 43–57, :mod:`hyperkin_ros.kinematics`);
* the link origin t and the fields there, c_j = a_j + Φ_j t (eq. 58);
* ω = vee(Φ_1) and ω̇ = vee(skew part of Φ_2) (Φ_2 = ω̇^ + ω̂²);
* the bounds max |a_j + Φ_j r| over the link's body for j = 1..min(n, 3) and the points
  where they are reached (:mod:`hyperkin_ros.bounds`: the same vertex sets);
* the jerk-limit test (``exceeded = max_jerk > limit``, ``margin = limit − max_jerk``);
* with the 1σ of estimated derivatives (``link_outputs(..., sigma=...)``, e.g. an estimator's
  ``sigma`` beside its derivatives), the 1σ of each ``max_jerk`` (``max_jerk_sigma``, m/s³;
  0 for exact input), and the limit test at the workspace's ``limit_confidence`` K:
  ``exceeded = max_jerk − K·max_jerk_sigma > limit``.  The library API returns σ beside the
  estimate: ``LinkOutputs.max_jerk`` and ``LinkOutputs.max_jerk_sigma``.

Two implementations: the compiled pass of :mod:`hyperkin_ros._link_kernel` (the default when
numba is importable) and the numpy reference :func:`reference_pass` (``HYPERKIN_FAST=0``);
test/test_pipeline.py holds them equal to rounding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import _link_kernel, _sigma_kernel
from ._jit import AVAILABLE
from .bounds import (
    DEFAULT_CAPSULE_RADIUS,
    LinkGeometry,
    numpy_bounds,
    prepare_geometry,
    resolve_limits,
)
from .kinematics import MAX_ORDER, KinematicModel, MotionFields

__all__ = ["Workspace", "LinkOutputs", "link_outputs", "reference_pass", "SMALL_BATCH"]

SMALL_BATCH = 64
"""Batches up to this size get their own reused arrays (:meth:`Workspace.reused`)."""


@dataclass(eq=False, slots=True)
class LinkOutputs:
    """Per-link outputs of a batch of B samples for the S links ``link_names`` (world frame, SI).

    ``phi`` (B, S, n, 3, 3) 1/s^j and ``a`` (B, S, n, 3) m/s^j: the fields; ``position``
    (B, S, 3) m: link origins; ``origin`` (B, S, n, 3): fields at the origins; ``angular``
    (B, S, 2, 3): ω (rad/s) and ω̇ (rad/s², 0 for n < 2); ``bound`` (B, S, m) and ``point``
    (B, S, m, 3): max |a_j + Φ_j r| over each link's body for j = 1..m, m = min(n, 3), and its
    world point (a link with neither geometry nor child joints: over the ball of
    ``bounds.prepare_geometry``'s ``point_radius``, by default the field at its origin);
    ``limit`` (S,) m/s³, the jerk limit applied (inf: none, and for n < 3); ``exceeded``
    (B, S), ``margin`` (B, S) (inf without a limit); ``finite`` (B,): every output of the sample
    is finite; ``max_jerk_sigma`` (B, S) m/s³: 1σ of ``max_jerk`` from the joint derivatives' 1σ
    (0 for exact input and for n < 3).  The arrays belong to this result (a later call does not
    touch them) unless ``reuse`` was asked for.
    """

    link_names: tuple[str, ...]
    order: int
    phi: np.ndarray
    a: np.ndarray
    position: np.ndarray
    origin: np.ndarray
    angular: np.ndarray
    bound: np.ndarray
    point: np.ndarray
    limit: np.ndarray
    exceeded: np.ndarray
    margin: np.ndarray
    finite: np.ndarray
    max_jerk_sigma: np.ndarray

    @property
    def angular_velocity(self) -> np.ndarray:
        return self.angular[:, :, 0]

    @property
    def angular_acceleration(self) -> np.ndarray:
        return self.angular[:, :, 1]

    def _bound_of(self, order: int) -> np.ndarray:
        if self.bound.shape[-1] >= order:
            return self.bound[..., order - 1]
        return np.zeros(self.bound.shape[:2])

    @property
    def max_speed(self) -> np.ndarray:
        """(B, S) m/s."""
        return self._bound_of(1)

    @property
    def max_acceleration(self) -> np.ndarray:
        """(B, S) m/s² (0 for n < 2)."""
        return self._bound_of(2)

    @property
    def max_jerk(self) -> np.ndarray:
        """(B, S) m/s³ (0 for n < 3)."""
        return self._bound_of(3)

    @property
    def jerk_point(self) -> np.ndarray:
        """(B, S, 3) world point of the jerk bound (the link origin for n < 3)."""
        return self.point[..., 2, :] if self.bound.shape[-1] >= 3 else self.position

    @property
    def any_exceeded(self) -> np.ndarray:
        """(B,) some link over its jerk limit."""
        return self.exceeded.any(axis=1)


class Workspace:
    """What :func:`link_outputs` needs for one model, geometry, order, link selection and limits.

    ``links``: link names to output (default: every link except the root); ``jerk_limits``:
    None (no limit) or what :func:`hyperkin_ros.bounds.check_limits` takes (a number is a global
    jerk limit in m/s³, a :class:`~hyperkin_ros.bounds.Limits` or mapping may set per-link ones;
    only jerk limits are tested here).  ``geometry``: a prepared
    :class:`~hyperkin_ros.bounds.LinkGeometry` (default :func:`prepare_geometry` of the model
    with ``capsule_radius`` / ``missing_mesh``).  ``limit_confidence`` K (≥ 0, default 0): with
    a ``sigma`` given to :func:`link_outputs`, a link is ``exceeded`` when
    ``max_jerk − K·max_jerk_sigma > limit`` (0: ``max_jerk`` itself is compared; 2: exceeded for
    sure at about 2σ, ~98 % one-sided); exact input (no ``sigma``) compares ``max_jerk``
    whatever K, and ``margin`` is always ``limit − max_jerk``.  Raises ``ValueError`` naming
    what is wrong.
    Everything is resolved once here; per call only the output arrays are allocated.
    """

    def __init__(
        self,
        model: KinematicModel,
        order: int = 3,
        links=None,
        jerk_limits=None,
        *,
        geometry: LinkGeometry | None = None,
        capsule_radius: float = DEFAULT_CAPSULE_RADIUS,
        missing_mesh: str = "error",
        limit_confidence: float = 0.0,
    ):
        if (
            isinstance(order, bool)
            or not isinstance(order, (int, np.integer))
            or not 1 <= order <= MAX_ORDER
        ):
            raise ValueError(f"order must be an integer between 1 and {MAX_ORDER}, got {order!r}")
        self.model, self.order = model, int(order)
        self.limit_confidence = _checked_confidence(limit_confidence)
        self.geometry = (
            geometry
            if geometry is not None
            else prepare_geometry(model, capsule_radius=capsule_radius, missing_mesh=missing_mesh)
        )
        if self.geometry.link_names != tuple(model.link_names):
            raise ValueError("geometry was prepared for another model (different links)")
        names = tuple(model.link_names[1:]) if links is None else tuple(links)
        index = {name: i for i, name in enumerate(model.link_names)}
        unknown = [x for x in names if x not in index]
        if unknown:
            raise ValueError(
                f"links {unknown} are not in the robot model; known: {', '.join(model.link_names)}"
            )
        if len(set(names)) != len(names):
            raise ValueError(f"links has duplicates: {list(names)}")
        self.link_names = names
        self.links = np.array([index[x] for x in names], dtype=np.int64)
        contiguous = len(names) > 0 and np.array_equal(
            self.links, np.arange(self.links[0], self.links[0] + len(names))
        )
        self._take = (
            slice(int(self.links[0]), int(self.links[0]) + len(names))
            if contiguous
            else self.links
        )
        self.limit = self._resolve_limits(jerk_limits)
        self.check = self.order >= 3 and bool(np.isfinite(self.limit).any())
        # none without jerk
        self.applied_limit = self.limit if self.check else np.full(len(names), math.inf)
        m = min(self.order, 3)
        self.bounded_orders = tuple(range(1, m + 1))
        self._bound_col = np.array([j if j < m else -1 for j in range(self.order)], dtype=np.int64)
        self._jerk_col = 2 if self.order >= 3 else -1
        self._packed = _link_kernel.pack(self.geometry) if AVAILABLE else None
        self._sigma_model = _sigma_kernel.model_arrays(model)
        self._sigma_dirty: set = set()  # ids of reused σ arrays a call with sigma wrote into
        self._reused: dict = {}
        self._large = None  # (capacity, fields data, buffers) behind the batches > SMALL_BATCH

    def _resolve_limits(self, jerk_limits) -> np.ndarray:
        """(S,) jerk limit per selected link, m/s³ (inf: none), validated as check_limits does."""
        if jerk_limits is None:
            return np.full(len(self.link_names), math.inf)
        res = resolve_limits(jerk_limits, self.model.link_names)
        if set(res.vectors) - {3}:
            raise ValueError(
                "the pipeline tests jerk limits only "
                "(speed/acceleration limits: bounds.check_limits)"
            )
        vec = res.vectors.get(3)
        return (
            np.full(len(self.link_names), math.inf)
            if vec is None
            else np.array(vec[self.links], dtype=float)
        )

    def pass_args(self, fields, buf: dict, packed=None) -> tuple:
        """The arguments of :func:`_link_kernel.link_pass` on ``fields`` (every model link,
        batched) into ``buf`` (the arrays of :meth:`buffers`); ``packed``: other arrays of
        :func:`_link_kernel.pack` (tests).  The one place that knows that argument list (the
        node's steady step passes the same tuple to the same kernel)."""
        return (
            fields.phi,
            fields.a,
            fields.pose,
            self.links,
            *(self._packed if packed is None else packed),
            self._bound_col,
            self.limit,
            self.check,
            self._jerk_col,
            buf["position"],
            buf["origin"],
            buf["angular"],
            buf["bound"],
            buf["point"],
            buf["exceeded"],
            buf["margin"],
            buf["finite"],
        )

    def compiled_pass(self, fields, buf: dict, packed=None) -> None:
        """The compiled pass on ``fields`` into ``buf`` (see :meth:`pass_args`)."""
        _link_kernel.link_pass(*self.pass_args(fields, buf, packed))

    def reused(self, batch: int):
        """(fields data, output buffers, the LinkOutputs over them) owned by the workspace for
        ``batch`` samples: kept per size up to :data:`SMALL_BATCH` samples (the node's batches;
        the last eight sizes), while larger batches (the bag analysis's chunks) are views of one
        set of arrays that grows to the largest batch seen (no allocation, no page faults per
        chunk; a batch above SMALL_BATCH overwrites the result of any other one)."""
        hit = self._reused.get(batch)
        if hit is None:
            if len(self._reused) >= 16:
                self._reused.clear()
            if batch <= SMALL_BATCH:
                data, buf = self.model.create_data(self.order, batch), self.buffers(batch)
            else:
                if self._large is None or self._large[0] < batch:
                    self._reused = {k: v for k, v in self._reused.items() if k <= SMALL_BATCH}
                    cap = batch
                    self._large = (cap, self.model.create_data(self.order, cap), self.buffers(cap))
                _, whole, big = self._large
                data = MotionFields(
                    whole.link_names,
                    whole.order,
                    whole.phi[:batch],
                    whole.a[:batch],
                    whole.pose[:batch],
                )
                buf = {k: v[:batch] for k, v in big.items()}
            result = LinkOutputs(
                self.link_names,
                self.order,
                data.phi[:, self._take],
                data.a[:, self._take],
                limit=self.applied_limit,
                **buf,
            )
            hit = self._reused[batch] = (data, buf, result)
        return hit

    def buffers(self, batch: int) -> dict:
        """New output arrays for ``batch`` samples (the keyword arguments of LinkOutputs but the
        fields and the limit)."""
        s, n, m = len(self.link_names), self.order, len(self.bounded_orders)
        return dict(
            position=np.empty((batch, s, 3)),
            origin=np.empty((batch, s, n, 3)),
            angular=np.zeros((batch, s, 2, 3)),
            bound=np.empty((batch, s, m)),
            point=np.empty((batch, s, m, 3)),
            exceeded=np.empty((batch, s), np.bool_),
            margin=np.empty((batch, s)),
            finite=np.empty(batch, np.bool_),
            max_jerk_sigma=np.zeros((batch, s)),
        )


def link_outputs(ws: Workspace, q, derivatives, *, sigma=None, reuse: bool = False) -> LinkOutputs:
    """Fields, origins, ω, ω̇, bounds and the limit test of a batch (see the module docstring).

    ``q``: (B, dof) or (dof,) joint positions (rad or m, model ``joint_names`` order);
    ``derivatives``: (B, n, dof) or (n, dof), rows q̇, q̈, q⃛, … with n the workspace's order.
    ``sigma``: None (exact input: ``max_jerk_sigma`` = 0, at no cost) or the 1σ of the
    derivatives, the shape of ``derivatives`` (rad/s^j or m/s^j, finite, ≥ 0; an estimator's
    ``sigma``): ``max_jerk_sigma`` is then their linearised propagation to each ``max_jerk``
    (joints and orders independent; see :mod:`hyperkin_ros.jerk_sigma`) and the limit test uses
    the workspace's ``limit_confidence``.
    Outputs always carry the batch axis.  Raises ``ValueError`` on wrong shapes or a
    non-finite input (as ``KinematicModel.motion_fields``); overflowing outputs are not an
    error: ``finite`` is False for those samples.  ``reuse``: write into the workspace's own
    arrays for this batch size (no allocation; the result is valid until the next call with
    ``reuse`` and the same batch size, or for batches above :data:`SMALL_BATCH` any size above
    it) — for a control loop or a chunked analysis that consumes each result at once.
    """
    q = np.asarray(q, dtype=float)
    d = np.asarray(derivatives, dtype=float)
    single = q.ndim == 1
    if single:
        q, d = q[None], d[None]
    if d.ndim != 3 or d.shape[1] != ws.order:
        raise ValueError(
            f"derivatives must have {ws.order} rows (the workspace's order), got shape {d.shape}"
        )
    sig = None if sigma is None else _checked_sigma(sigma, d.shape, single)
    if (
        ws._packed is None
    ):  # the numpy reference (overflow is a finite=False sample, not a warning)
        with np.errstate(all="ignore"):
            fields, buf = ws.model.motion_fields(q, d), ws.buffers(q.shape[0])
            reference_pass(ws, fields.phi, fields.a, fields.pose, buf)
        result = LinkOutputs(
            ws.link_names,
            ws.order,
            fields.phi[:, ws._take],
            fields.a[:, ws._take],
            limit=ws.applied_limit,
            **buf,
        )
        if sig is not None:
            _apply_sigma(ws, q, d, sig, fields, result)
        return result
    if reuse:
        fields, buf, result = ws.reused(q.shape[0])
        ws.model.motion_fields(q, d, out=fields)
    else:
        fields, buf, result = ws.model.motion_fields(q, d), ws.buffers(q.shape[0]), None
    ws.compiled_pass(fields, buf)
    if result is not None:
        if not isinstance(ws._take, slice):  # (a gather of the selected links: refreshed in place)
            np.take(fields.phi, ws._take, axis=1, out=result.phi)
            np.take(fields.a, ws._take, axis=1, out=result.a)
        if sig is None and ws._sigma_dirty:  # a reused array may hold an earlier σ
            base = _owner(result.max_jerk_sigma)
            if id(base) in ws._sigma_dirty:
                base[...] = 0.0
                ws._sigma_dirty.discard(id(base))
    else:
        result = LinkOutputs(
            ws.link_names,
            ws.order,
            fields.phi[:, ws._take],
            fields.a[:, ws._take],
            limit=ws.applied_limit,
            **buf,
        )
    if sig is not None:
        _apply_sigma(ws, q, d, sig, fields, result)
        if reuse:
            ws._sigma_dirty.add(id(_owner(result.max_jerk_sigma)))
    return result


def _owner(a: np.ndarray) -> np.ndarray:
    """The array that owns ``a``'s memory (``a`` itself when it is not a view)."""
    return a if a.base is None else a.base


def _checked_confidence(k) -> float:
    """``limit_confidence`` as a float, or ValueError (a finite number ≥ 0)."""
    real = isinstance(k, (int, float, np.integer, np.floating)) and not isinstance(k, bool)
    value = float(k) if real else math.nan
    if not math.isfinite(value) or value < 0.0:
        raise ValueError(f"limit_confidence must be a finite number >= 0, got {k!r}")
    return value


def _checked_sigma(sigma, shape, single: bool) -> np.ndarray:
    """``sigma`` as a (B, n, dof) float array of the derivatives' shape, or ValueError."""
    s = np.asarray(sigma, dtype=float)
    if single:
        s = s[None]
    if s.shape != shape:
        got = s.shape[1:] if single else s.shape
        want = shape[1:] if single else shape
        raise ValueError(f"sigma must have the derivatives' shape {want}, got {got}")
    if not np.isfinite(s).all() or (s < 0).any():
        raise ValueError("sigma must be finite and >= 0 (1σ of each derivative)")
    return s


def _apply_sigma(ws: Workspace, q, d, sig, fields, out: LinkOutputs) -> None:
    """``out.max_jerk_sigma`` from the derivatives' 1σ ``sig``, then the limit test with
    ``ws.limit_confidence`` (exceeded: max_jerk − K·σ > limit; margin stays limit − max_jerk)."""
    if ws.order < 3:
        out.max_jerk_sigma[...] = 0.0
        return
    if ws._packed is not None:  # the compiled linearisation (_sigma_kernel)
        _sigma_kernel.sigma_pass(
            fields.phi,
            fields.a,
            fields.pose,
            d,
            sig,
            out.jerk_point,
            ws.links,
            *ws._sigma_model,
            out.max_jerk_sigma,
        )
    else:  # the numpy reference (finite differences of batched motion fields)
        from .jerk_sigma import max_jerk_sigma

        with np.errstate(all="ignore"):
            out.max_jerk_sigma[...] = max_jerk_sigma(ws.model, q, d, sig, out, ws.links)
    if ws.check and ws.limit_confidence > 0.0:
        with np.errstate(invalid="ignore"):
            np.greater(
                out.max_jerk - ws.limit_confidence * out.max_jerk_sigma,
                ws.limit,
                out=out.exceeded,
            )


def reference_pass(ws: Workspace, phi, a, pose, out: dict) -> None:
    """The numpy reference of the compiled pass: fields (B, L, …) of every model link in,
    ``out`` (the arrays of :meth:`Workspace.buffers`) written.  Plain numpy expressions of the
    module docstring's formulas; the bounds are :func:`hyperkin_ros.bounds.numpy_bounds`."""
    take, n = ws._take, ws.order
    # (not [:, take, :3, 3]: mixed indexing)
    phi_s, a_s, t = phi[:, take], a[:, take], pose[:, take][..., :3, 3]
    out["position"][...] = t
    out["origin"][...] = np.einsum("bljxy,bly->bljx", phi_s, t) + a_s
    out["angular"][...] = 0.0
    for j in range(min(n, 2)):
        m = phi_s[:, :, j]
        out["angular"][:, :, j] = 0.5 * np.stack(
            [
                m[..., 2, 1] - m[..., 1, 2],
                m[..., 0, 2] - m[..., 2, 0],
                m[..., 1, 0] - m[..., 0, 1],
            ],
            axis=-1,
        )
    norm, point = numpy_bounds(phi, a, pose, ws.geometry, ws.bounded_orders, n)
    out["bound"][...] = norm[:, take]
    out["point"][...] = point[:, take]
    if ws.check:
        mj = out["bound"][..., 2]
        out["exceeded"][...] = mj > ws.limit
        out["margin"][...] = ws.limit - mj
    else:
        out["exceeded"][...] = False
        out["margin"][...] = math.inf
    batch = phi.shape[0]
    finite = np.ones(batch, dtype=bool)
    for x in (phi_s, a_s, t, out["origin"], out["bound"], out["point"]):
        finite &= np.isfinite(x.reshape(batch, -1)).all(axis=1)
    out["finite"][...] = finite
