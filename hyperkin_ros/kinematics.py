"""Kinematic model and higher-order motion fields by the multidual POE (paper eq. 43–57).

Pinocchio-style split: :class:`KinematicModel` is built once (from a URDF or a
standard-DH table) and is immutable; :meth:`KinematicModel.motion_fields`
evaluates one sample or a batch (compiled kernel :mod:`hyperkin_ros._poe_kernel`, or a
handful of vectorised numpy calls), into new arrays or into preallocated ones
(``out=model.create_data(order, batch)``, the "data" of the split).

Per sample and link s, with joint jets Δq̂_k = Σ_j ε^j q_k^(j)/j! (eq. 46):

1. real forward kinematics g_s (the pose, the real part of the POE),
2. the joint screws transported to the fixed frame J_k = Ad_{f_{k-1}} S_k
   (eq. 43–45), here J_k^ = F_k S_k^ F_k⁻¹ with F_k the joint frame,
3. ĥ_s = Π_{k ∈ path(s)} exp(J_k^ Δq̂_k) (eq. 48), each factor the exact
   finite series I + sin(Δq̂) J^ + (1 − cos Δq̂) J^² (revolute, unit screw of
   pitch 0) or I + Δq̂ J^ (prismatic),
4. Φ_j = j! [ε^j] Φ̂_s and a_j = j! [ε^j] â_s (eq. 53–57).

The field of order j at a world point r is a_j + Φ_j r (eq. 58).  Units are
SI (m, rad, s); the world frame is the URDF root link (or the DH base).
Trees are handled: each link uses the joints on its path from the root, and
the products over all links share their prefixes (ĥ_s = ĥ_parent(s) ·
exp(J_s^ Δq̂_s)) through a scan over the tree.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass
from math import factorial, isfinite
from typing import Sequence

import numpy as np

from . import multidual as md
from .urdf import ParsedURDF, load_urdf

__all__ = ["KinematicModel", "MotionFields", "FIXED", "REVOLUTE", "PRISMATIC"]

FIXED, REVOLUTE, PRISMATIC = 0, 1, 2
_JOINT_KIND = {
    "fixed": FIXED,
    "revolute": REVOLUTE,
    "continuous": REVOLUTE,
    "prismatic": PRISMATIC,
}

MAX_ORDER = 32
"""Highest derivative order accepted (coefficients are scaled by j!; 32! is still finite)."""

# Few samples: _evaluate_small (log-depth scan, fewest numpy calls); more: _evaluate_wide
# (batch-last, depth by depth, fewest flops), in chunks that stay in cache.  Same results.
_SMALL_BATCH_MAX = 24  # measured crossover of the two paths (iiwa, n = 3)
_SIN_COS_SHIFT = np.array([0.0, np.pi / 2])  # sin(θ + π/2) = cos θ
_WIDE_CHUNK = 1024


_KERNEL: list = []
"""[hyperkin_ros._poe_kernel, or None for the numpy paths] once resolved (benchmarks and tests
may set it to compare the paths; HYPERKIN_FAST=0 is the switch, see hyperkin_ros._jit)."""
_ENTRY: list = []
_NDARRAY, _F64 = np.ndarray, np.dtype(np.float64)
_VALIDATED_SHAPES_MAX = 64  # distinct (q, derivatives) shape pairs remembered per model
_VALIDATED_OUTS_MAX = 16  # `out` objects remembered per model (one per thread is the use)


def _compiled_kernel():
    """hyperkin_ros._poe_kernel if compiled code is on (numba, HYPERKIN_FAST != 0), else None.

    Imported on first use (numba's import is slow), not with this module."""
    if not _KERNEL:
        from . import _poe_kernel

        _KERNEL.append(_poe_kernel if _poe_kernel.AVAILABLE else None)
    return _KERNEL[0]


def _entry_points(kernel):
    """(single, batch) compiled entry points of the kernel module (its dispatchers if numba's
    entry points cannot be had), resolved once."""
    if not _ENTRY:
        try:
            _ENTRY.extend(kernel.entry_points())
        except Exception:  # noqa: BLE001 - a numba internals change: the dispatchers are exact too
            _ENTRY.extend((kernel.single_kernel, kernel.batch_kernel))
    return _ENTRY


def _new_fields(link_names, order, phi, a, pose):
    """MotionFields(link_names, order, phi, a, pose) without the frozen dataclass's per-field
    ``object.__setattr__`` calls (the same instance dict; the hot path's constructor)."""
    fields = _object_new(MotionFields)
    d = fields.__dict__
    d["link_names"], d["order"], d["phi"], d["a"], d["pose"] = link_names, order, phi, a, pose
    return fields


_object_new = object.__new__


def _as_index(idx: np.ndarray):
    """A contiguous increasing index array as a slice (a view instead of a gather copy)."""
    idx = np.asarray(idx, dtype=np.intp)
    if idx.size and np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size)):
        return slice(int(idx[0]), int(idx[0]) + idx.size)
    return idx


def _affine_mul_linear(p: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Top rows of P·R for 4×4 matrices given by their top 3×4 rows, P's bottom row zero.

    Batch-last layout: p, r of shape (k, 3, 4, B); 36 multiply-adds per sample, each one
    numpy call over k·B contiguous values.
    """
    out = p[:, :, 0, None] * r[:, None, 0]
    out += p[:, :, 1, None] * r[:, None, 1]
    out += p[:, :, 2, None] * r[:, None, 2]
    return out


def _affine_mul(p: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Top rows of P·R for rigid transforms (bottom rows [0 0 0 1]), batch-last (k, 3, 4, B)."""
    out = _affine_mul_linear(p, r)
    out[:, :, 3] += p[:, :, 3]
    return out


def _cross_first(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b on axis 1 of (k, 3, B) arrays."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _multidual_mul(a: np.ndarray, b: np.ndarray, n: int) -> np.ndarray:
    """Truncated Cauchy product (eq. 12) of multidual 4×4 matrices with zeroth coefficient I.

    a, b: coefficients 1..n, top 3×4 rows, batch-last (k, n, 3, 4, B) (bottom rows of the
    coefficients j ≥ 1 are zero).  C_k = A_k + B_k + Σ_{i=1}^{k−1} A_i B_{k−i}: n(n−1)/2 block
    products, O(n²).
    """
    out = a + b
    for i in range(1, n):
        ai = a[:, i - 1]  # A_i, multiplies B_1..B_{n−i} into C_{i+1}..C_n
        bj = b[:, : n - i]
        out[:, i:] += ai[:, None, :, 0, None] * bj[:, :, None, 0]
        out[:, i:] += ai[:, None, :, 1, None] * bj[:, :, None, 1]
        out[:, i:] += ai[:, None, :, 2, None] * bj[:, :, None, 2]
    return out


def _skew(w: np.ndarray) -> np.ndarray:
    """Skew matrix ŵ with ŵ x = w × x, for w of shape (..., 3)."""
    out = np.zeros(w.shape[:-1] + (3, 3), dtype=w.dtype)
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def _vee(m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_skew` applied to the skew part of m (..., 3, 3)."""
    return 0.5 * np.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]],
        axis=-1,
    )


def _twist_matrix(w: np.ndarray, v: np.ndarray) -> np.ndarray:
    """se(3) matrix [[ŵ, v], [0, 0]] (eq. 45) for w, v of shape (..., 3)."""
    out = np.zeros(w.shape[:-1] + (4, 4), dtype=np.result_type(w, v))
    out[..., :3, :3] = _skew(w)
    out[..., :3, 3] = v
    return out


def _series_weight(m: int, exact: bool):
    """Weight of x̂^m in sin x̂ (m odd) or 1 − cos x̂ (m even): ±1/m!."""
    sign = (-1) ** ((m - 1) // 2) if m % 2 else -((-1) ** (m // 2))
    return md._rational(sign, factorial(m)) if exact else sign / factorial(m)


def _inverse_transform(g: np.ndarray) -> np.ndarray:
    out = np.zeros_like(g)
    rt = np.swapaxes(g[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -(rt @ g[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1
    return out


@dataclass(frozen=True)
class MotionFields:
    """Motion fields of every link for one sample or a batch (world frame, SI units).

    ``phi[..., l, j-1]`` is Φ_j (1/s^j) and ``a[..., l, j-1]`` is a_j (m/s^j)
    of link ``link_names[l]``; the j-th field at a world point r is a_j + Φ_j r
    (eq. 58).  ``pose[..., l]`` is the link frame's world pose g (4×4).
    Leading axis N is present for batched evaluations.
    """

    link_names: tuple[str, ...]
    order: int
    phi: np.ndarray  # (L, n, 3, 3) or (N, L, n, 3, 3)
    a: np.ndarray  # (L, n, 3) or (N, L, n, 3)
    pose: np.ndarray  # (L, 4, 4) or (N, L, 4, 4)

    @property
    def batched(self) -> bool:
        return self.a.ndim == 4

    def link_index(self, link) -> int:
        """Index of a link given by name or index."""
        if isinstance(link, (int, np.integer)):
            if not -len(self.link_names) <= link < len(self.link_names):
                raise ValueError(
                    f"link index {link} out of range for {len(self.link_names)} links"
                )
            return int(link) % len(self.link_names)
        try:
            return self.link_names.index(link)
        except ValueError:
            raise ValueError(
                f"unknown link {link!r}; known: {', '.join(self.link_names)}"
            ) from None

    def at(self, link, r) -> np.ndarray:
        """Field values a_j + Φ_j r, j = 1..n, of ``link`` at world point(s) r (m).

        ``r`` has shape (..., 3); the result has shape (..., n, 3).  For batched
        fields the leading axes of r broadcast against the batch axis N
        (r of shape (3,) or (N, 3)).
        """
        r = np.asarray(r)
        if r.shape[-1:] != (3,):
            raise ValueError(f"points must have shape (..., 3), got {r.shape}")
        i = self.link_index(link)
        phi, a = self.phi[..., i, :, :, :], self.a[..., i, :, :]
        return np.einsum("...jab,...b->...ja", phi, r) + a

    def origin(self) -> np.ndarray:
        """Fields at each link-frame origin: linear velocity, acceleration, jerk, …
        (…, L, n, 3)."""
        t = self.pose[..., :3, 3]
        return np.einsum("...ljab,...lb->...lja", self.phi, t) + self.a

    def angular_velocity(self) -> np.ndarray:
        """World angular velocity ω of each link (rad/s), from Φ_1 = ω̂: (…, L, 3)."""
        return _vee(self.phi[..., 0, :, :])

    def angular_acceleration(self) -> np.ndarray:
        """World angular acceleration ω̇ (rad/s²): skew part of Φ_2 = ω̇^ + ω̂²: (…, L, 3)."""
        if self.order < 2:
            raise ValueError("angular acceleration needs order >= 2")
        return _vee(self.phi[..., 1, :, :])


class KinematicModel:
    """Immutable kinematic tree: built once, evaluated many times.

    Build with :meth:`from_urdf` or :meth:`from_dh`.  Attributes:
    ``joint_names`` (movable, non-mimic joints, URDF order: the layout of q),
    ``link_names`` (every link, root first, parents before children), ``root``,
    ``lower``/``upper``/``velocity_limit`` per joint (rad or m, rad/s or m/s;
    ±inf where the URDF gives none).
    """

    def __init__(
        self,
        *,
        link_names,
        joint_names,
        parent,
        origin,
        twist,
        kind,
        q_index,
        multiplier,
        offset,
        lower=None,
        upper=None,
        velocity_limit=None,
        link_joint_names=None,
        urdf: ParsedURDF | None = None,
    ):
        self.link_names: tuple[str, ...] = tuple(link_names)
        self.joint_names: tuple[str, ...] = tuple(joint_names)
        self.root = self.link_names[0]
        self.urdf = urdf
        nl, dof = len(self.link_names), len(self.joint_names)
        self.dof = dof
        self.parent = self._frozen(np.asarray(parent, dtype=np.intp))
        # (L, 4, 4) parent → joint frame
        self.origin = self._frozen(np.asarray(origin, dtype=float))
        self.twist = self._frozen(np.asarray(twist, dtype=float))  # (L, 6) local screw (w, v)
        self.kind = self._frozen(np.asarray(kind, dtype=np.intp))
        self.q_index = self._frozen(np.asarray(q_index, dtype=np.intp))
        self.multiplier = self._frozen(np.asarray(multiplier, dtype=float))
        self.offset = self._frozen(np.asarray(offset, dtype=float))
        self.link_joint_names = tuple(link_joint_names or [None] * nl)
        inf = np.full(dof, np.inf)
        self.lower = self._frozen(np.asarray(-inf if lower is None else lower, dtype=float))
        self.upper = self._frozen(np.asarray(inf if upper is None else upper, dtype=float))
        self.velocity_limit = self._frozen(
            np.asarray(inf if velocity_limit is None else velocity_limit, dtype=float)
        )
        if self.parent[0] != 0 or np.any(self.parent[1:] >= np.arange(1, nl)):
            raise ValueError("links must be in topological order, root first")
        # Local factor A(θ) = M (I + α K̂ + β K̂²): α, β = sin θ, 1 − cos θ (revolute) or θ, 0.
        k_hat = _twist_matrix(self.twist[:, :3], self.twist[:, 3:])
        mk, mk2 = self.origin @ k_hat, self.origin @ k_hat @ k_hat
        self._m = self.origin
        self._revolute = self.kind == REVOLUTE
        self._schedules = {"depth": self._depth_schedule(), "jump": self._jump_schedule()}
        # --- precomputed data of the evaluation paths (see _evaluate) ---
        self._k_hat = self._frozen(k_hat)
        self._mk12_sc = self._frozen(np.stack([mk, -mk2], axis=1).reshape(nl, 2, 16))
        self._m_plus_mk2 = self._frozen(self.origin + mk2)
        self._eye4 = self._frozen(np.eye(4))
        t_mask = np.zeros((4, 4))
        t_mask[:3, 3] = 1.0
        self._t_mask = self._frozen(t_mask)
        self._jump_slices = tuple((_as_index(d), _as_index(s)) for d, s in self._schedules["jump"])
        self._small_cache: dict = {}
        sel = np.zeros((nl, dof))
        moving = np.flatnonzero(self.kind != FIXED)
        sel[moving, self.q_index[moving]] = self.multiplier[moving]
        self._sel_t = self._frozen(sel)  # θ_l = Σ_k sel[l, k] q_k (exact: one non-zero per row)
        # Top 3×4 rows of [M, MK̂, MK̂²] as columns: A_top = basis @ [1, α, β].
        self._local_basis = self._frozen(
            np.stack(
                [
                    self.origin[:, :3].reshape(nl, 12),
                    mk[:, :3].reshape(nl, 12),
                    mk2[:, :3].reshape(nl, 12),
                ],
                axis=-1,
            )
        )
        # [u; R v] = screw_map @ g_top (flattened row-major 3×4): u = R w (eq. 43–44).
        screw_map = np.zeros((nl, 6, 12))
        for r in range(3):
            screw_map[:, r, 4 * r : 4 * r + 3] = self.twist[:, :3]
            screw_map[:, 3 + r, 4 * r : 4 * r + 3] = self.twist[:, 3:]
        self._screw_map = self._frozen(screw_map)
        hat_map = np.zeros((12, 6))  # J^ top rows [ũ | u₀] (eq. 45) from (u, u₀)
        for r, cc, comp, sign in (
            (0, 1, 2, -1),
            (0, 2, 1, 1),
            (1, 0, 2, 1),
            (1, 2, 0, -1),
            (2, 0, 1, -1),
            (2, 1, 0, 1),
        ):
            hat_map[4 * r + cc, comp] = sign
        for r in range(3):
            hat_map[4 * r + 3, 3 + r] = 1.0
        self._hat_map = self._frozen(hat_map)
        hat_cols = np.zeros((3, 3, 4, 4))  # [u, R v, t] (rows x, y, z) → [ũ | R v] (eq. 45)
        for (r, cc), (comp, sign) in {
            (0, 1): (2, -1),
            (0, 2): (1, 1),
            (1, 0): (2, 1),
            (1, 2): (0, -1),
            (2, 0): (1, -1),
            (2, 1): (0, 1),
        }.items():
            hat_cols[comp, 0, r, cc] = sign
        for r in range(3):
            hat_cols[r, 1, r, 3] = 1.0
        self._hat_cols = self._frozen(hat_cols.reshape(9, 16))
        cols = np.zeros((nl, 4, 3))  # g_top @ cols = [R w, R v, t]
        cols[:, :3, 0], cols[:, :3, 1], cols[:, 3, 2] = self.twist[:, :3], self.twist[:, 3:], 1.0
        self._screw_cols = self._frozen(cols)
        self._prismatic_links = self._frozen(np.flatnonzero(self.kind == PRISMATIC))
        # Depth-by-depth schedules of the wide path.  The root's own factor is the identity
        # in practice (then its level is skipped: I · A = A exactly), and the root's ĥ is I
        # (a fixed root), so multidual products with it are skipped too.
        root_identity = bool(np.array_equal(self.origin[0], np.eye(4)))
        fixed = self.kind == FIXED
        fk, mdd = [], []
        for dst, src in self._schedules["depth"]:
            if not (root_identity and np.all(src == 0)):
                fk.append((_as_index(dst), _as_index(src)))
            keep = src != 0 if fixed[0] else np.ones(len(dst), bool)
            mov, fix = keep & ~fixed[dst], keep & fixed[dst]
            if mov.any() or fix.any():
                mdd.append(
                    (
                        _as_index(dst[mov]) if mov.any() else None,
                        _as_index(src[mov]) if mov.any() else None,
                        _as_index(dst[fix]) if fix.any() else None,
                        _as_index(src[fix]) if fix.any() else None,
                    )
                )
        self._depth_fk, self._depth_md = tuple(fk), tuple(mdd)
        # Constant arguments of the compiled kernel (hyperkin_ros._poe_kernel): ints[l] = parent,
        # kind, column of q; floats[l] = multiplier, offset, M, MK̂, MK̂² (top 3×4 rows), w, v.
        ints = np.stack([self.parent, self.kind, self.q_index], axis=1).astype(np.int64)
        floats = np.concatenate(
            [
                self.multiplier[:, None],
                self.offset[:, None],
                self.origin[:, :3].reshape(nl, 12),
                mk[:, :3].reshape(nl, 12),
                mk2[:, :3].reshape(nl, 12),
                self.twist,
            ],
            axis=1,
        )
        self._kernel_ints = self._frozen(np.ascontiguousarray(ints))
        self._kernel_floats = self._frozen(np.ascontiguousarray(floats, dtype=np.float64))
        # Caches of the fast path of motion_fields (not model state): (q.shape, derivatives.shape)
        # pairs already validated → (entry point, n, output shapes); id(out) of the `out`s
        # validated → (weak reference to out, the shape pair's entry).  A validated out's arrays
        # are trusted to stay what they were (the frozen MotionFields holds them); the kernel
        # still checks their shapes on every call.
        self._validated_shapes: dict = {}
        self._validated_outs: dict = {}

    @property
    def _kernel_args(self):
        """(ints, floats): the compiled kernel's model constants (see hyperkin_ros._poe_kernel)."""
        return self._kernel_ints, self._kernel_floats

    _fast_args = _kernel_args  # old name (node.py's _FastJet read it; no user left in the repo)

    @staticmethod
    def _frozen(a: np.ndarray) -> np.ndarray:
        a.setflags(write=False)
        return a

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_urdf(cls, source) -> "KinematicModel":
        """Build from a URDF file path or XML string; the root is the URDF root link.

        Raises ``ValueError`` for broken or hostile URDFs (see :mod:`hyperkin_ros.urdf`).
        """
        parsed = load_urdf(source)
        robot = parsed.robot
        joints = {j.name: j for j in robot.joints}
        by_child = {j.child: j for j in robot.joints}
        active = [j.name for j in robot.joints if j.type != "fixed" and j.mimic is None]
        column = {name: i for i, name in enumerate(active)}

        resolved: dict[str, tuple] = {}

        def resolve(name: str):  # mimic chains → (active column, multiplier, offset)
            # iterative and memoised: a URDF may chain thousands of mimics (no RecursionError,
            # linear time)
            chain, seen = [], set()
            while name not in resolved and joints[name].mimic is not None:
                if name in seen:
                    raise ValueError(f"URDF mimic joints form a cycle through {name!r}")
                seen.add(name)
                chain.append(name)
                name = joints[name].mimic.joint
            idx, mult, off = resolved[name] if name in resolved else (column[name], 1.0, 0.0)
            for n in reversed(chain):
                mimic = joints[n].mimic
                m = 1.0 if mimic.multiplier is None else float(mimic.multiplier)
                o = 0.0 if mimic.offset is None else float(mimic.offset)
                mult, off = m * mult, m * off + o
                resolved[n] = (idx, mult, off)
            return idx, mult, off

        order = parsed.link_order
        index = {name: i for i, name in enumerate(order)}
        nl = len(order)
        parent = np.zeros(nl, dtype=np.intp)
        origin = np.tile(np.eye(4), (nl, 1, 1))
        twist = np.zeros((nl, 6))
        kind = np.zeros(nl, dtype=np.intp)
        q_index = np.zeros(nl, dtype=np.intp)
        multiplier = np.zeros(nl)
        offset = np.zeros(nl)
        link_joint = [None] * nl
        for i, name in enumerate(order[1:], start=1):
            joint = by_child[name]
            link_joint[i] = joint.name
            parent[i] = index[joint.parent]
            if joint.origin is not None:
                origin[i] = joint.origin
            kind[i] = _JOINT_KIND[joint.type]
            if kind[i] == FIXED:
                continue
            axis = (
                np.array([1.0, 0.0, 0.0]) if joint.axis is None else np.asarray(joint.axis, float)
            )
            axis = axis / np.linalg.norm(axis)
            twist[i] = np.r_[axis, 0, 0, 0] if kind[i] == REVOLUTE else np.r_[0, 0, 0, axis]
            q_index[i], multiplier[i], offset[i] = resolve(joint.name)
        lower, upper, vel = (np.full(len(active), v) for v in (-np.inf, np.inf, np.inf))
        for c, name in enumerate(active):
            joint = joints[name]
            lim = joint.limit
            if lim is not None and joint.type != "continuous":
                if lim.lower is not None and lim.upper is not None and (lim.lower or lim.upper):
                    lower[c], upper[c] = lim.lower, lim.upper
            if lim is not None and lim.velocity:
                vel[c] = lim.velocity
        return cls(
            link_names=order,
            joint_names=active,
            parent=parent,
            origin=origin,
            twist=twist,
            kind=kind,
            q_index=q_index,
            multiplier=multiplier,
            offset=offset,
            lower=lower,
            upper=upper,
            velocity_limit=vel,
            link_joint_names=link_joint,
            urdf=parsed,
        )

    @classmethod
    def from_dh(
        cls,
        a: Sequence[float],
        alpha: Sequence[float],
        d: Sequence[float],
        theta_offset: Sequence[float] | None = None,
        *,
        prismatic: Sequence[bool] | None = None,
        link_names: Sequence[str] | None = None,
        joint_names: Sequence[str] | None = None,
    ) -> "KinematicModel":
        """Serial chain from a standard-DH table (paper, Algorithm 1, step 1).

        Link i's frame is ``T_{i-1} Rz(θ_i) Tz(d_i) Tx(a_i) Rx(α_i)`` with
        θ_i = q_i + theta_offset_i (or d_i + q_i for a prismatic joint).
        Lengths in any consistent unit (the paper's example uses mm).  Links are
        ``link_0`` (base) … ``link_m``; joints ``joint_1`` … ``joint_m``.
        """
        a, alpha, d = (np.asarray(x, dtype=float) for x in (a, alpha, d))
        m = len(a)
        if not (len(alpha) == len(d) == m) or m == 0:
            raise ValueError(
                f"DH table columns must have one equal, non-zero length; got "
                f"a={len(a)}, alpha={len(alpha)}, d={len(d)}"
            )
        theta0 = np.zeros(m) if theta_offset is None else np.asarray(theta_offset, dtype=float)
        pris = np.zeros(m, bool) if prismatic is None else np.asarray(prismatic, dtype=bool)
        if theta0.shape != (m,) or pris.shape != (m,):
            raise ValueError(f"theta_offset and prismatic must have length {m}")
        for name, col in (("a", a), ("alpha", alpha), ("d", d), ("theta_offset", theta0)):
            if not np.all(np.isfinite(col)):
                raise ValueError(f"DH column {name} has non-finite values")
        links = list(link_names) if link_names is not None else [f"link_{i}" for i in range(m + 1)]
        joints = (
            list(joint_names)
            if joint_names is not None
            else [f"joint_{i}" for i in range(1, m + 1)]
        )
        if len(links) != m + 1 or len(joints) != m:
            raise ValueError(f"need {m + 1} link names and {m} joint names")

        def exact_trig(x):  # keep multiples of π/2 exact, so symbolic output has no 6e-17 terms
            c, s = np.cos(x), np.sin(x)
            return np.where(np.abs(c) < 1e-15, 0.0, c), np.where(np.abs(s) < 1e-15, 0.0, s)

        ca, sa = exact_trig(alpha)
        ct, st = exact_trig(theta0)
        nl = m + 1
        origin = np.tile(np.eye(4), (nl, 1, 1))
        twist = np.zeros((nl, 6))
        for i in range(m):
            # Rz(θ0) Tz(d) Tx(a) Rx(α) = D, and Rz(q) D = D · exp(Ad_{D⁻¹} ẑ q).
            dmat = np.eye(4)
            dmat[:3, :3] = [
                [ct[i], -st[i] * ca[i], st[i] * sa[i]],
                [st[i], ct[i] * ca[i], -ct[i] * sa[i]],
                [0.0, sa[i], ca[i]],
            ]
            dmat[:3, 3] = [a[i] * ct[i], a[i] * st[i], d[i]]
            origin[i + 1] = dmat
            rt, p = dmat[:3, :3].T, dmat[:3, 3]
            z = np.array([0.0, 0.0, 1.0])
            if pris[i]:
                twist[i + 1] = np.r_[0, 0, 0, rt @ z]
            else:  # Ad_{D⁻¹}(z, 0): w = Rᵀz, v = −Rᵀ(p × z)... = Rᵀ(z × p)
                twist[i + 1] = np.r_[rt @ z, rt @ np.cross(z, p)]
        return cls(
            link_names=links,
            joint_names=joints,
            parent=np.r_[0, np.arange(m)],
            origin=origin,
            twist=twist,
            kind=np.r_[FIXED, np.where(pris, PRISMATIC, REVOLUTE)],
            q_index=np.r_[0, np.arange(m)],
            multiplier=np.r_[0.0, np.ones(m)],
            offset=np.zeros(nl),
            link_joint_names=[None] + joints,
        )

    def _depth_schedule(self):
        depth = np.zeros(len(self.link_names), dtype=np.intp)
        for i in range(1, len(depth)):
            depth[i] = depth[self.parent[i]] + 1
        steps = []
        for level in range(1, int(depth.max()) + 1 if len(depth) > 1 else 1):
            dst = np.flatnonzero(depth == level)
            steps.append((dst, self.parent[dst]))
        return tuple(steps)

    def _jump_schedule(self):
        anc = self.parent.copy()
        steps = []
        while True:
            dst = np.flatnonzero(anc != 0)
            if dst.size == 0:
                return tuple(steps)
            steps.append((dst, anc[dst].copy()))
            anc[dst] = anc[anc[dst]]

    def field_bounds(self, fields: MotionFields, orders=None, **kwargs):
        """Per-link maxima of |a_j + Φ_j r| over each link's geometry.

        A convenience for ``hyperkin_ros.bounds.field_bounds(model, fields, ...)`` (see there);
        the import is inside the call, so the model does not depend on its consumer.
        """
        from .bounds import field_bounds

        return field_bounds(self, fields, orders=orders, **kwargs)

    # ------------------------------------------------------------------ evaluation
    def _check_inputs(self, q, derivatives):
        if (
            type(q) is np.ndarray
            and type(derivatives) is np.ndarray
            and q.dtype == np.float64
            and derivatives.dtype == np.float64
        ):  # the common case: no conversion needed
            dtype, dq = float, derivatives
        else:
            q_in, d_in = np.asarray(q), np.asarray(derivatives)
            dtype = object if (q_in.dtype == object or d_in.dtype == object) else float
            try:
                q = np.asarray(q_in, dtype=dtype)
                dq = np.asarray(d_in, dtype=dtype)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"q and derivatives must be numeric arrays: {exc}") from None
        dof = self.dof
        if q.ndim not in (1, 2) or q.shape[-1] != dof:
            raise ValueError(
                f"q must have shape ({dof},) or (N, {dof}) for joints "
                f"{list(self.joint_names)}; got {q.shape}"
            )
        if dq.ndim != q.ndim + 1 or dq.shape[-1] != dof or dq.shape[:-2] != q.shape[:-1]:
            want = f"(n, {dof})" if q.ndim == 1 else f"({q.shape[0]}, n, {dof})"
            raise ValueError(
                f"derivatives must have shape {want} (rows q', q'', q''', ...) "
                f"to match q of shape {q.shape}; got {dq.shape}"
            )
        n = dq.shape[-2]
        if not 1 <= n <= MAX_ORDER:
            raise ValueError(
                f"order n = {n} (rows of derivatives) must be between 1 and {MAX_ORDER}"
            )
        # One reduction decides "all finite" (a NaN/inf anywhere makes the sum non-finite); only
        # a non-finite sum (or a finite-overflowing one) pays for the element-wise search.
        if dtype is float and not (
            isfinite(np.add.reduce(q, axis=None)) and isfinite(np.add.reduce(dq, axis=None))
        ):
            for name, arr in (("q", q), ("derivatives", dq)):
                if not np.all(np.isfinite(arr)):
                    bad = np.argwhere(~np.isfinite(arr))[0]
                    raise ValueError(
                        f"{name} has a non-finite value at index {tuple(int(b) for b in bad)} "
                        f"(joint {self.joint_names[bad[-1]]!r})"
                    )
        return q, dq, n

    def create_data(self, order: int, batch: int | None = None) -> MotionFields:
        """Preallocated fields to fill with ``motion_fields(q, derivatives, out=data)``.

        ``order``: n, the rows of the derivatives it will take (1..MAX_ORDER); ``batch``: None
        for one sample (q of shape (dof,)), else N (q of shape (N, dof)).  The arrays (zeros)
        are ``phi`` (L, n, 3, 3), ``a`` (L, n, 3), ``pose`` (L, 4, 4), with a leading N axis
        when batched; each call overwrites them.  Use one per thread (the model itself is
        shared and never written).
        """
        if (
            isinstance(order, bool)
            or not isinstance(order, (int, np.integer))
            or not 1 <= order <= MAX_ORDER
        ):
            raise ValueError(f"order must be an integer between 1 and {MAX_ORDER}; got {order!r}")
        if batch is not None and (
            isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 0
        ):
            raise ValueError(f"batch must be None (one sample) or an integer >= 0; got {batch!r}")
        lead, nl, n = (() if batch is None else (int(batch),)), len(self.link_names), int(order)
        return MotionFields(
            self.link_names,
            n,
            np.zeros(lead + (nl, n, 3, 3)),
            np.zeros(lead + (nl, n, 3)),
            np.zeros(lead + (nl, 4, 4)),
        )

    def motion_fields(self, q, derivatives, *, out: MotionFields | None = None) -> MotionFields:
        """Φ_j, a_j (j = 1..n) and the pose of every link.

        ``q``: joint positions (rad or m), shape (dof,) or (N, dof), columns in
        ``joint_names`` order.  ``derivatives``: rows q̇, q̈, q⃛, … (units/s^j),
        shape (n, dof) or (N, n, dof); n is the order.  Returns new arrays, or with
        ``out=model.create_data(n, batch)`` (batch None or N) fills those and returns ``out``.
        Raises ``ValueError`` on wrong shapes, non-finite values (nothing is broadcast
        silently) or an ``out`` of the wrong order, batch or links (``out`` then unchanged).
        """
        # Fast path: compiled kernel, float64 C-contiguous arrays of a shape pair validated
        # before; anything else (or a kernel status other than OK) takes the general path,
        # which validates everything and raises the errors.
        if (
            _KERNEL
            and _KERNEL[0] is not None
            and type(q) is _NDARRAY
            and type(derivatives) is _NDARRAY
            and q.dtype is _F64
            and derivatives.dtype is _F64
        ):
            spec = self._validated_shapes.get((q.shape, derivatives.shape))
            if spec is not None:
                qf, df = q.flags, derivatives.flags
                if qf.c_contiguous and qf.aligned and df.c_contiguous and df.aligned:
                    kernel, n, phi_shape, a_shape, pose_shape = spec
                    if out is None:
                        phi, a, pose = np.empty(phi_shape), np.empty(a_shape), np.empty(pose_shape)
                        if not kernel(
                            q, derivatives, self._kernel_ints, self._kernel_floats, phi, a, pose
                        ):
                            return _new_fields(self.link_names, n, phi, a, pose)
                    else:
                        seen = self._validated_outs.get(id(out))
                        if (
                            seen is not None
                            and seen[0]() is out
                            and seen[1] is spec
                            and not kernel(
                                q,
                                derivatives,
                                self._kernel_ints,
                                self._kernel_floats,
                                out.phi,
                                out.a,
                                out.pose,
                            )
                        ):
                            return out
        return self._motion_fields_checked(q, derivatives, out)

    def _motion_fields_checked(self, q, derivatives, out):
        """motion_fields with every check (first call of a shape pair, any dtype or layout)."""
        q, dq, n = self._check_inputs(q, derivatives)
        if out is not None:
            self._check_out(out, q, n)
        single = q.ndim == 1
        kernel = _compiled_kernel() if q.dtype == _F64 else None
        if kernel is not None:  # remember the validated shape pair (and out) for the fast path
            specs = self._validated_shapes
            lead, nl = q.shape[:-1], len(self.link_names)
            spec = specs.get((q.shape, dq.shape))
            if spec is None:
                if len(specs) >= _VALIDATED_SHAPES_MAX:
                    specs.clear()
                entry = _entry_points(kernel)[0 if single else 1]
                spec = specs[(q.shape, dq.shape)] = (
                    entry,
                    n,
                    lead + (nl, n, 3, 3),
                    lead + (nl, n, 3),
                    lead + (nl, 4, 4),
                )
            if out is not None:
                outs = self._validated_outs
                if len(outs) >= _VALIDATED_OUTS_MAX:
                    outs.clear()
                outs[id(out)] = (weakref.ref(out), spec)
        phi, a, pose = self._evaluate(q[None], dq[None], n) if single else self._evaluate(q, dq, n)
        if single:
            phi, a, pose = phi[0], a[0], pose[0]
        if out is None:
            return MotionFields(self.link_names, n, phi, a, pose)
        out.phi[...], out.a[...], out.pose[...] = phi, a, pose
        return out

    def _check_out(self, out, q, n):
        """ValueError naming the problem unless ``out`` fits q (its batch) and order n."""
        if type(out) is not MotionFields:
            raise ValueError(
                "out must be the MotionFields of model.create_data(order, batch); "
                f"got {type(out).__name__}"
            )
        if out.link_names != self.link_names:
            raise ValueError(
                "out was made for other links than this model's (use this model's create_data)"
            )
        if q.dtype == object:
            raise ValueError("out= takes float inputs only (symbolic inputs return new fields)")
        lead, nl = q.shape[:-1], len(self.link_names)
        hint = f"model.create_data({n}{'' if not lead else f', batch={lead[0]}'})"
        if out.order != n:
            raise ValueError(
                f"out has order {out.order} but derivatives have n = {n} rows; use {hint}"
            )
        for name, want in (
            ("phi", lead + (nl, n, 3, 3)),
            ("a", lead + (nl, n, 3)),
            ("pose", lead + (nl, 4, 4)),
        ):
            arr = getattr(out, name)
            if type(arr) is not _NDARRAY or arr.shape != want:
                got = arr.shape if isinstance(arr, np.ndarray) else type(arr).__name__
                raise ValueError(
                    f"out.{name} has shape {got} but q of shape {q.shape} needs {want}; use {hint}"
                )
            if arr.dtype != _F64 or not (
                arr.flags.c_contiguous and arr.flags.writeable and arr.flags.aligned
            ):
                raise ValueError(
                    f"out.{name} must be a writeable, aligned, C-contiguous float64 array; "
                    f"use {hint}"
                )

    # Three evaluation paths give the same numbers (test/test_core_paths.py checks 1e-12):
    #  * _evaluate_small  (float, few samples): minimal numpy call count; log-depth "jump" scan,
    #    multidual 4×4 matrices as block-Toeplitz 4(n+1) square matrices (products = matmuls);
    #  * _evaluate_wide   (float, large batches): batch-last layout (..., B), only the top 3×4
    #    rows, explicit O(n²) truncated Cauchy products, depth-by-depth scan (fewest flops);
    #  * _evaluate_reference (any dtype, incl. sympy objects): the literal eq. (43)–(57) with the
    #    generic ops of hyperkin_ros.multidual, one link path at a time.
    def _evaluate(self, q, dq, n):
        if q.dtype == object:
            return self._evaluate_reference(q, dq, n)
        fast = _compiled_kernel()
        if fast is not None:  # compiled path (numba installed, HYPERKIN_FAST != 0)
            return fast.evaluate(self, q, dq, n)
        if q.shape[0] <= _SMALL_BATCH_MAX:
            return self._evaluate_small(q, dq, n)
        return self._evaluate_wide(q, dq, n)

    # ---------------------------------------------------------------- small batches
    def _small_constants(self, n: int):
        """Per-order constants of :meth:`_evaluate_small` (cached; built once per n)."""
        cached = self._small_cache.get(n)
        if cached is not None:
            return cached
        nl, dof, w = len(self.link_names), self.dof, n + 1
        moving = self.kind != FIXED
        # Joint map, eq. (46): y = [q, q', …, q^(n)] (flattened) @ gmap gives θ_l (L values)
        # and the upper Toeplitz matrix U_l of Δq̂_l, U_l[i, k] = q_l^(k−i)/(k−i)! (k > i).
        gmap = np.zeros((w, dof, nl + nl * w * w))
        for l in np.flatnonzero(moving):
            col, mult = self.q_index[l], self.multiplier[l]
            gmap[0, col, l] = mult
            for i in range(w):
                for k in range(i + 1, w):
                    gmap[k - i, col, nl + (l * w + i) * w + k] = mult / factorial(k - i)
        # α̂, β̂ = Σ_m w_m (Δq̂)^m: sin / 1 − cos weights (revolute), Δq̂ itself (prismatic);
        # stored as the Horner constants w_m e₀ᵀ, shape (n, L, 2, n+1).
        weights = np.zeros((n, nl, 2, w))
        for m in range(1, n + 1):
            weights[m - 1, self._revolute, (m + 1) % 2, 0] = _series_weight(m, False)
        weights[0, self.kind == PRISMATIC, 0, 0] = 1.0
        # Toeplitz gather: E (…, n+1, 16) flattened → T(Ê), block (i, k) = E_{k−i}; the zero blocks
        # (k < i) read E_0[0, 1], which is exactly zero (E_0 = I).
        i, b, k, c = np.meshgrid(
            np.arange(w), np.arange(4), np.arange(w), np.arange(4), indexing="ij"
        )
        toe = np.where(k >= i, 16 * (k - i) + 4 * b + c, 1).reshape(4 * w, 4 * w)
        fact = np.array([factorial(j) for j in range(1, n + 1)], dtype=float)
        cached = (gmap.reshape(w * dof, -1), weights, toe, fact)
        self._small_cache[n] = cached
        return cached

    def _eye_cache(self, size: int) -> np.ndarray:
        eye = self._small_cache.get(("eye", size))
        if eye is None:
            eye = self._small_cache[("eye", size)] = self._frozen(np.eye(size))
        return eye

    def _evaluate_small(self, q, dq, n):
        batch, nl, w = q.shape[0], len(self.link_names), n + 1
        gmap, weights, toe, fact = self._small_constants(n)

        # Joint values and the Toeplitz matrices of the jets Δq̂ (eq. 46) in one product.
        y = np.concatenate((q[:, None, :], dq), axis=1).reshape(batch, -1) @ gmap
        theta = y[:, :nl] + self.offset  # (B, L)
        up = y[:, nl:].reshape(batch, nl, w, w)

        # 1. Real POE: g_s = g_parent · M (I + α K̂ + β K̂²), α, β = sin θ, 1 − cos θ (revolute)
        #    or θ, 0 (prismatic; K̂² = 0 there, so β is irrelevant), then a log-depth scan.
        #    Written as g = (M + MK̂²) + sin θ · MK̂ − cos θ · MK̂², with cos θ = sin(θ + π/2):
        #    one sine call, one matmul.
        sc = np.sin(theta[..., None] + _SIN_COS_SHIFT)  # (B, L, 2): sin θ, cos θ
        if self._prismatic_links.size:
            sc[:, self._prismatic_links, 0] = theta[:, self._prismatic_links]
        g = (sc[:, :, None, :] @ self._mk12_sc).reshape(batch, nl, 4, 4)
        g += self._m_plus_mk2
        for dst, src in self._jump_slices:
            if isinstance(dst, slice):
                np.matmul(g[:, src], g[:, dst], out=g[:, dst])  # (overlap is buffered by numpy)
            else:
                g[:, dst] = g[:, src] @ g[:, dst]

        # 2. Screws transported to the fixed frame, eq. (43)–(45): J = (u, u₀), u = R w,
        #    u₀ = R v + t × u.  One matmul gives the columns [u, R v, t]; a constant linear map
        #    gives [ũ | R v] (eq. 45); then u₀ = R v − ũ t by a translation, and J^² = J^ J^
        #    ([ũ | R v] · [[I, −t], [0, 1]] = [ũ | R v − ũ t]).
        cols = (g[:, :, :3, :] @ self._screw_cols).reshape(batch, nl, 9)
        x1 = (cols @ self._hat_cols).reshape(batch, nl, 4, 4) @ (self._eye4 - g * self._t_mask)
        # rows of J^ then of J^²
        x = np.concatenate((x1, x1 @ x1), axis=-2).reshape(batch, nl, 2, 16)

        # 3. α̂, β̂ from the powers (Δq̂)^m (rows of U^m, exact finite series), then
        #    E = exp(J^ Δq̂) = I + α̂ J^ + β̂ J^² (eq. 48 factors), coefficients 0..n.
        #    Horner: [α̂; β̂] (rows, coefficients 0..n) = ((w_n e₀ᵀ U + w_{n−1} e₀ᵀ) U + …) U.
        ab_hat = weights[n - 1]
        for m in range(n - 1, 0, -1):
            ab_hat = ab_hat @ up + weights[m - 1]
        ab_hat = ab_hat @ up  # (B, L, 2, n+1); coefficient 0 is exactly zero
        e = np.swapaxes(ab_hat, -1, -2) @ x  # (B, L, n+1, 16): E_0 = 0 here, I added below

        # 4. ĥ_s = Π exp(J_k^ Δq̂_k) (eq. 48) as block-Toeplitz products, same log-depth scan.
        h = np.take(e.reshape(batch, nl, 16 * w), toe, axis=-1)  # (B, L, 4(n+1), 4(n+1))
        h += self._eye_cache(4 * w)  # E_0 = I: the identity on the block diagonal of T(Ê)
        for dst, src in self._jump_slices:
            if isinstance(dst, slice):
                np.matmul(h[:, src], h[:, dst], out=h[:, dst])
            else:
                h[:, dst] = h[:, src] @ h[:, dst]

        # 5. Coefficient extraction, eq. (53)–(57): Φ_j = j! [ε^j] Φ̂, a_j = j! [ε^j] â
        #    (first block row of T(ĥ) = [ĥ_0 … ĥ_n]).
        blocks = np.multiply(
            h[:, :, :3, 4:].reshape(batch, nl, 3, n, 4).transpose(0, 1, 3, 2, 4),
            fact[:, None, None],
            order="C",
        )  # (B, L, n, 3, 4)
        phi, a = blocks[..., :3], blocks[..., 3]
        return phi, a, g

    # ---------------------------------------------------------------- large batches
    def _evaluate_wide(self, q, dq, n):
        """Batch-last evaluation in chunks of _WIDE_CHUNK samples (inner loops run over
        samples)."""
        batch, nl = q.shape[0], len(self.link_names)
        phi = np.empty((batch, nl, n, 3, 3))
        a = np.empty((batch, nl, n, 3))
        pose = np.zeros((batch, nl, 4, 4))
        pose[..., 3, 3] = 1.0
        fact = np.array([factorial(j) for j in range(1, n + 1)], dtype=float)
        # Chunks of ~1.5 MB per (L, n, 3, 4, chunk) array, so the temporaries stay in cache.
        chunk = min(_WIDE_CHUNK, max(64, 187_500 // (nl * n * 12)))
        for lo in range(0, batch, chunk):
            hi = min(batch, lo + chunk)
            h, g = self._wide_chunk(q[lo:hi], dq[lo:hi], n)
            # (L, n, 3, 4, B) → (B, L, n, 3, ·), times j! (eq. 56–57)
            ht = h.transpose(4, 0, 1, 2, 3)
            np.multiply(ht[..., :3], fact[:, None, None], out=phi[lo:hi])
            np.multiply(ht[..., 3], fact[:, None], out=a[lo:hi])
            pose[lo:hi, :, :3, :] = g.transpose(3, 0, 1, 2)
        return phi, a, pose

    def _wide_chunk(self, q, dq, n):
        nl = len(self.link_names)
        sel = self._sel_t  # (L, dof): θ_l = multiplier_l q_{index_l}
        inv_fact = np.array([1.0 / factorial(j) for j in range(1, n + 1)])
        theta = sel @ q.T + self.offset[:, None]  # (L, B)
        # (n, L, B): Δq̂ coefficients
        delta = (sel @ dq.transpose(1, 2, 0)) * inv_fact[:, None, None]

        # 1. Real POE, top 3×4 rows g (L, 3, 4, B): local factors M + α MK̂ + β MK̂² as one
        #    stacked matmul, then g_s = g_parent · A_s depth by depth.
        feat = np.stack(
            (
                np.ones_like(theta),
                np.where(self._revolute[:, None], np.sin(theta), theta),
                1.0 - np.cos(theta),
            ),
            axis=1,
        )  # (L, 3, B)
        g = (self._local_basis @ feat).reshape(nl, 3, 4, -1)
        for dst, src in self._depth_fk:
            g[dst] = _affine_mul(g[src], g[dst])

        # 2. Transported screws (eq. 43–45): [u; R v] = W g (linear in g), u₀ = R v + t × u,
        #    J^ (top 3×4) = hat(u, u₀) (a constant linear map), J^² = J^ · J^.
        uv = self._screw_map @ g.reshape(nl, 12, -1)  # (L, 6, B)
        u, t = uv[:, :3], g[:, :, 3]
        u0 = uv[:, 3:] + _cross_first(t, u)
        x1 = (self._hat_map @ np.concatenate((u, u0), axis=1)).reshape(nl, 3, 4, -1)
        x2 = _affine_mul_linear(x1, x1)

        # 3. α̂ = sin Δq̂, β̂ = 1 − cos Δq̂ by the Taylor recurrences k s_k = Σ j δ_j c_{k−j},
        #    k c_k = −Σ j δ_j s_{k−j} (O(n²), the same finite series); prismatic: α̂ = Δq̂.
        jd = delta * np.arange(1, n + 1)[:, None, None]
        s = np.zeros((n + 1,) + theta.shape)
        c = np.zeros_like(s)
        c[0] = 1.0
        for k in range(1, n + 1):
            ss, sc = jd[0] * c[k - 1], jd[0] * s[k - 1]
            for j in range(2, k + 1):
                ss += jd[j - 1] * c[k - j]
                sc += jd[j - 1] * s[k - j]
            np.multiply(ss, 1.0 / k, out=s[k])
            np.multiply(sc, -1.0 / k, out=c[k])
        alpha = np.where(self._revolute[None, :, None], s[1:], delta)  # (n, L, B)
        # E_j = α_j J^ + β_j J^² (β_j = −c_j) for j = 1..n (E_0 = I is implicit), layout
        # (L, n, 3, 4, B); one order at a time keeps the broadcasting simple (and fast).
        h = np.empty((nl, n, 3, 4, theta.shape[1]))
        for j in range(n):
            np.multiply(alpha[j][:, None, None], x1, out=h[:, j])
            h[:, j] -= c[j + 1][:, None, None] * x2

        # 4. ĥ_s = ĥ_parent(s) · E_s (eq. 48), truncated Cauchy product with Ĥ_0 = Ê_0 = I:
        #    C_k = A_k + B_k + Σ_{i=1}^{k−1} A_i B_{k−i}; fixed links copy their parent.
        for dst, src, dst_fixed, src_fixed in self._depth_md:
            if dst is not None:
                h[dst] = _multidual_mul(h[src], h[dst], n)
            if dst_fixed is not None:
                h[dst_fixed] = h[src_fixed]
        return h, g

    # ---------------------------------------------------------------- reference
    def _evaluate_reference(self, q, dq, n):
        """The literal eq. (43)–(57) with the generic multidual ops (slow; any dtype).

        Per link s (topological order): g_s = g_parent · M_s exp(K̂_s θ_s), the screw
        J_s^ = g_s K̂_s g_s⁻¹ (eq. 43–45), Δq̂_s by eq. (46), E_s = exp(J_s^ Δq̂_s) =
        I + sin(Δq̂) J^ + (1 − cos Δq̂) J^² (revolute) or I + Δq̂ J^ (prismatic), and
        ĥ_s = ĥ_parent · E_s (eq. 48); Φ_j, a_j by eq. (56)–(57).
        """
        obj = q.dtype == object
        dtype = q.dtype
        batch, nl = q.shape[0], len(self.link_names)
        eye = np.eye(4, dtype=dtype)
        k_hat = _twist_matrix(self.twist[:, :3], self.twist[:, 3:]).astype(dtype)
        g = np.empty((batch, nl, 4, 4), dtype=dtype)
        h = np.empty((batch, nl, n + 1, 4, 4), dtype=dtype)
        for s in range(nl):
            m = self.origin[s].astype(dtype)
            theta = q[:, self.q_index[s]] * self.multiplier[s] + self.offset[s]
            rates = dq[:, :, self.q_index[s]] * self.multiplier[s]  # (B, n)
            delta = md.jet(None, rates)  # Δq̂ (B, n+1), eq. (46)
            if self.kind[s] == REVOLUTE:
                sin0, cos0 = md._real_sin_cos(theta)
                local = (
                    m
                    + sin0[:, None, None] * (m @ k_hat[s])
                    + (1 - cos0)[:, None, None] * (m @ k_hat[s] @ k_hat[s])
                )
                alpha, beta = md.sin_cos_nilpotent(delta)
            elif self.kind[s] == PRISMATIC:
                local = m + theta[:, None, None] * (m @ k_hat[s])
                alpha, beta = delta, np.zeros_like(delta)
            else:
                local = np.broadcast_to(m, (batch, 4, 4))
                alpha = beta = np.zeros_like(delta)
            g[:, s] = local if s == 0 else g[:, self.parent[s]] @ local
            j_hat = g[:, s] @ k_hat[s] @ _inverse_transform(g[:, s])  # eq. (43)-(45)
            factor = (
                alpha[:, :, None, None] * j_hat[:, None]
                + beta[:, :, None, None] * (j_hat @ j_hat)[:, None]
            )
            factor[:, 0] = factor[:, 0] + eye
            h[:, s] = factor if s == 0 else md.matmul(h[:, self.parent[s]], factor)
        deriv = md.derivatives(h, elem_ndim=2)  # (B, L, n, 4, 4): j! [ε^j] ĥ
        phi = np.ascontiguousarray(deriv[..., :3, :3])
        a = np.ascontiguousarray(deriv[..., :3, 3])
        if not obj:
            phi, a = phi.astype(float), a.astype(float)
        return phi, a, g
