"""Kinematic model and higher-order motion fields by the multidual POE (paper eq. 43–57).

Pinocchio-style split: :class:`KinematicModel` is built once (from a URDF or a
standard-DH table) and is immutable; :meth:`KinematicModel.motion_fields`
evaluates one sample or a batch with a handful of vectorised numpy calls.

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

from dataclasses import dataclass
from math import factorial
from typing import Sequence

import numpy as np

from . import multidual as md
from .urdf import ParsedURDF, load_urdf

__all__ = ["KinematicModel", "MotionFields", "FIXED", "REVOLUTE", "PRISMATIC"]

FIXED, REVOLUTE, PRISMATIC = 0, 1, 2
_JOINT_KIND = {"fixed": FIXED, "revolute": REVOLUTE, "continuous": REVOLUTE, "prismatic": PRISMATIC}

MAX_ORDER = 32
"""Highest derivative order accepted (coefficients are scaled by j!; 32! is still finite)."""

# Single samples use the log-depth scan (fewer numpy calls); large batches walk
# the tree depth by depth (fewer flops).  Both give identical results.
_JUMP_SCAN_MAX_BATCH = 16


def _skew(w: np.ndarray) -> np.ndarray:
    """Skew matrix ŵ with ŵ x = w × x, for w of shape (..., 3)."""
    out = np.zeros(w.shape[:-1] + (3, 3), dtype=w.dtype)
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def _vee(m: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_skew` applied to the skew part of m (..., 3, 3)."""
    return 0.5 * np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                           m[..., 1, 0] - m[..., 0, 1]], axis=-1)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b on the last axis (also for dtype=object, where np.cross is not reliable)."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def _twist_matrix(w: np.ndarray, v: np.ndarray) -> np.ndarray:
    """se(3) matrix [[ŵ, v], [0, 0]] (eq. 45) for w, v of shape (..., 3)."""
    out = np.zeros(w.shape[:-1] + (4, 4), dtype=np.result_type(w, v))
    out[..., :3, :3] = _skew(w)
    out[..., :3, 3] = v
    return out


def _rpy_matrix(xyz, rpy) -> np.ndarray:
    """Homogeneous transform of a URDF/DH origin: translation xyz, rotation Rz(y) Ry(p) Rx(r)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    out = np.eye(4)
    out[:3, :3] = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                   [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                   [-sp, cp * sr, cp * cr]]
    out[:3, 3] = xyz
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
                raise ValueError(f"link index {link} out of range for {len(self.link_names)} links")
            return int(link) % len(self.link_names)
        try:
            return self.link_names.index(link)
        except ValueError:
            raise ValueError(f"unknown link {link!r}; known: {', '.join(self.link_names)}") from None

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
        """Fields at each link-frame origin: linear velocity, acceleration, jerk, … (…, L, n, 3)."""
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

    def __init__(self, *, link_names, joint_names, parent, origin, twist, kind, q_index,
                 multiplier, offset, lower=None, upper=None, velocity_limit=None,
                 link_joint_names=None, urdf: ParsedURDF | None = None):
        self.link_names: tuple[str, ...] = tuple(link_names)
        self.joint_names: tuple[str, ...] = tuple(joint_names)
        self.root = self.link_names[0]
        self.urdf = urdf
        nl, dof = len(self.link_names), len(self.joint_names)
        self.dof = dof
        self.parent = self._frozen(np.asarray(parent, dtype=np.intp))
        self.origin = self._frozen(np.asarray(origin, dtype=float))  # (L, 4, 4) parent → joint frame
        self.twist = self._frozen(np.asarray(twist, dtype=float))  # (L, 6) local screw (w, v)
        self.kind = self._frozen(np.asarray(kind, dtype=np.intp))
        self.q_index = self._frozen(np.asarray(q_index, dtype=np.intp))
        self.multiplier = self._frozen(np.asarray(multiplier, dtype=float))
        self.offset = self._frozen(np.asarray(offset, dtype=float))
        self.link_joint_names = tuple(link_joint_names or [None] * nl)
        inf = np.full(dof, np.inf)
        self.lower = self._frozen(np.asarray(-inf if lower is None else lower, dtype=float))
        self.upper = self._frozen(np.asarray(inf if upper is None else upper, dtype=float))
        self.velocity_limit = self._frozen(np.asarray(inf if velocity_limit is None else velocity_limit,
                                                      dtype=float))
        if self.parent[0] != 0 or np.any(self.parent[1:] >= np.arange(1, nl)):
            raise ValueError("links must be in topological order, root first")
        # Local factor A(θ) = M (I + α K̂ + β K̂²): α, β = sin θ, 1 − cos θ (revolute) or θ, 0.
        k_hat = _twist_matrix(self.twist[:, :3], self.twist[:, 3:])
        self._m = self.origin
        self._mk = self._frozen(self.origin @ k_hat)
        self._mk2 = self._frozen(self.origin @ k_hat @ k_hat)
        self._revolute = self.kind == REVOLUTE
        self._prismatic = (self.kind == PRISMATIC).astype(float)  # 0/1 weights
        self._moving = self._frozen(np.flatnonzero(self.kind != FIXED))
        self._local_screw = self._frozen(self.twist.reshape(nl, 2, 3).transpose(0, 2, 1).copy())
        self._schedules = {"depth": self._depth_schedule(), "jump": self._jump_schedule()}
        self._k_hat12 = self._frozen(np.stack([k_hat, k_hat @ k_hat], axis=1))  # (L, 2, 4, 4)
        self._sin_w = (1.0,)
        self._toeplitz_cache: dict[int, tuple] = {}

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

        def resolve(name: str, seen=()):  # mimic chains → (active column, multiplier, offset)
            joint = joints[name]
            if joint.mimic is None:
                return column[name], 1.0, 0.0
            if name in seen:
                raise ValueError(f"URDF mimic joints form a cycle through {name!r}")
            idx, mult, off = resolve(joint.mimic.joint, seen + (name,))
            m = 1.0 if joint.mimic.multiplier is None else float(joint.mimic.multiplier)
            o = 0.0 if joint.mimic.offset is None else float(joint.mimic.offset)
            return idx, m * mult, m * off + o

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
            axis = np.array([1.0, 0.0, 0.0]) if joint.axis is None else np.asarray(joint.axis, float)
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
        return cls(link_names=order, joint_names=active, parent=parent, origin=origin, twist=twist,
                   kind=kind, q_index=q_index, multiplier=multiplier, offset=offset, lower=lower,
                   upper=upper, velocity_limit=vel, link_joint_names=link_joint, urdf=parsed)

    @classmethod
    def from_dh(cls, a: Sequence[float], alpha: Sequence[float], d: Sequence[float],
                theta_offset: Sequence[float] | None = None, *, prismatic: Sequence[bool] | None = None,
                link_names: Sequence[str] | None = None, joint_names: Sequence[str] | None = None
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
            raise ValueError(f"DH table columns must have one equal, non-zero length; got "
                             f"a={len(a)}, alpha={len(alpha)}, d={len(d)}")
        theta0 = np.zeros(m) if theta_offset is None else np.asarray(theta_offset, dtype=float)
        pris = np.zeros(m, bool) if prismatic is None else np.asarray(prismatic, dtype=bool)
        if theta0.shape != (m,) or pris.shape != (m,):
            raise ValueError(f"theta_offset and prismatic must have length {m}")
        for name, col in (("a", a), ("alpha", alpha), ("d", d), ("theta_offset", theta0)):
            if not np.all(np.isfinite(col)):
                raise ValueError(f"DH column {name} has non-finite values")
        links = list(link_names) if link_names is not None else [f"link_{i}" for i in range(m + 1)]
        joints = list(joint_names) if joint_names is not None else [f"joint_{i}" for i in range(1, m + 1)]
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
            dmat[:3, :3] = [[ct[i], -st[i] * ca[i], st[i] * sa[i]],
                            [st[i], ct[i] * ca[i], -ct[i] * sa[i]],
                            [0.0, sa[i], ca[i]]]
            dmat[:3, 3] = [a[i] * ct[i], a[i] * st[i], d[i]]
            origin[i + 1] = dmat
            rt, p = dmat[:3, :3].T, dmat[:3, 3]
            z = np.array([0.0, 0.0, 1.0])
            if pris[i]:
                twist[i + 1] = np.r_[0, 0, 0, rt @ z]
            else:  # Ad_{D⁻¹}(z, 0): w = Rᵀz, v = −Rᵀ(p × z)... = Rᵀ(z × p)
                twist[i + 1] = np.r_[rt @ z, rt @ np.cross(z, p)]
        return cls(link_names=links, joint_names=joints, parent=np.r_[0, np.arange(m)], origin=origin,
                   twist=twist, kind=np.r_[FIXED, np.where(pris, PRISMATIC, REVOLUTE)],
                   q_index=np.r_[0, np.arange(m)], multiplier=np.r_[0.0, np.ones(m)], offset=np.zeros(nl),
                   link_joint_names=[None] + joints)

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
        """Per-link maxima of |a_j + Φ_j r| over each link's geometry: see :mod:`hyperkin_ros.bounds`."""
        from .bounds import field_bounds

        return field_bounds(self, fields, orders=orders, **kwargs)

    # ------------------------------------------------------------------ evaluation
    def _check_inputs(self, q, derivatives):
        dtype = object if (np.asarray(q).dtype == object or np.asarray(derivatives).dtype == object) else float
        try:
            q = np.asarray(q, dtype=dtype)
            dq = np.asarray(derivatives, dtype=dtype)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"q and derivatives must be numeric arrays: {exc}") from None
        dof = self.dof
        if q.ndim not in (1, 2) or q.shape[-1] != dof:
            raise ValueError(f"q must have shape ({dof},) or (N, {dof}) for joints "
                             f"{list(self.joint_names)}; got {q.shape}")
        if dq.ndim != q.ndim + 1 or dq.shape[-1] != dof or dq.shape[:-2] != q.shape[:-1]:
            want = f"(n, {dof})" if q.ndim == 1 else f"({q.shape[0]}, n, {dof})"
            raise ValueError(f"derivatives must have shape {want} (rows q', q'', q''', ...) "
                             f"to match q of shape {q.shape}; got {dq.shape}")
        n = dq.shape[-2]
        if not 1 <= n <= MAX_ORDER:
            raise ValueError(f"order n = {n} (rows of derivatives) must be between 1 and {MAX_ORDER}")
        if dtype is float:
            for name, arr in (("q", q), ("derivatives", dq)):
                if not np.all(np.isfinite(arr)):
                    bad = np.argwhere(~np.isfinite(arr))[0]
                    raise ValueError(f"{name} has a non-finite value at index {tuple(int(b) for b in bad)} "
                                     f"(joint {self.joint_names[bad[-1]]!r})")
        return q, dq, n

    def motion_fields(self, q, derivatives) -> MotionFields:
        """Φ_j, a_j (j = 1..n) and the pose of every link.

        ``q``: joint positions (rad or m), shape (dof,) or (N, dof), columns in
        ``joint_names`` order.  ``derivatives``: rows q̇, q̈, q⃛, … (units/s^j),
        shape (n, dof) or (N, n, dof); n is the order.  Raises ``ValueError``
        on wrong shapes or non-finite values (nothing is broadcast silently).
        """
        q, dq, n = self._check_inputs(q, derivatives)
        single = q.ndim == 1
        if single:
            q, dq = q[None], dq[None]
        phi, a, pose = self._evaluate(q, dq, n)
        if single:
            phi, a, pose = phi[0], a[0], pose[0]
        return MotionFields(self.link_names, n, phi, a, pose)

    def _toeplitz_index(self, n: int):
        """Gather indices that turn multidual 4×4 blocks into block-Toeplitz matrices (cached per n).

        A multidual matrix B̂ is stored "horizontally" as the 4 × 4(n+1) matrix
        [B_0 B_1 … B_n] (flattened, plus one trailing zero).  Then the Cauchy
        product is one matmul: [C_0 … C_n] = [A_0 … A_n] · T(B̂), with block
        (i, k) of T(B̂) equal to B_{k−i} (zero for k < i).
        """
        cached = self._toeplitz_cache.get(n)
        if cached is not None:
            return cached
        width = 4 * (n + 1)
        flat = 4 * width  # entries of one horizontal block row, then one zero pad
        i, b, k, c = np.meshgrid(np.arange(n + 1), np.arange(4), np.arange(n + 1), np.arange(4),
                                 indexing="ij")
        idx = np.where(k >= i, b * width + 4 * (k - i) + c, flat).reshape(width, width)
        levels = {}
        for name, schedule in self._schedules.items():
            levels[name] = tuple(dst[:, None, None] * (flat + 1) + idx for dst, _ in schedule)
        scalar = np.arange(n + 1)
        scalar_idx = np.where(scalar[:, None] >= scalar[None, :], scalar[:, None] - scalar[None, :], n + 1)
        cached = (idx, levels, scalar_idx)
        self._toeplitz_cache[n] = cached
        return cached

    def _evaluate(self, q, dq, n):
        batch, nl = q.shape[0], len(self.link_names)
        name = "jump" if batch <= _JUMP_SCAN_MAX_BATCH else "depth"
        schedule = self._schedules[name]
        _, level_index, scalar_idx = self._toeplitz_index(n)
        obj = q.dtype == object
        width = 4 * (n + 1)
        flat = 4 * width

        # Joint values and jets per link (fixed links: multiplier 0 → θ = 0, Δθ̂ = 0), eq. (46).
        theta = q[:, self.q_index] * self.multiplier + self.offset  # (B, L)
        rates = np.swapaxes(dq[:, :, self.q_index] * self.multiplier, 1, 2)  # (B, L, n)
        inv_fact = np.array([md._rational(1, factorial(j)) if obj else 1.0 / factorial(j)
                             for j in range(1, n + 1)], dtype=q.dtype)
        delta = np.zeros((batch, nl, n + 2), dtype=q.dtype)  # coefficients 0..n, then a zero pad
        delta[..., 1:n + 1] = rates * inv_fact

        # 1. Real POE: g_s = g_parent · M (I + α K̂ + β K̂²), α, β = sin θ, 1 − cos θ (revolute) or θ, 0.
        s, c = md._real_sin_cos(theta)
        alpha = np.where(self._revolute, s, theta * self._prismatic)
        beta = (1 - c) * self._revolute.astype(float)
        g = self._m + alpha[..., None, None] * self._mk + beta[..., None, None] * self._mk2
        for dst, src in schedule:
            g[:, dst] = g[:, src] @ g[:, dst]

        # 2. Screws transported to the fixed frame, eq. (43)–(45): J^ = g K̂ g⁻¹ (and J^²).
        x = (g[:, :, None] @ self._k_hat12) @ _inverse_transform(g)[:, :, None]  # (B, L, 2, 4, 4)

        # 3. exp(J^ Δq̂) = I + α̂ J^ + β̂ J^², α̂, β̂ = sin Δq̂, 1 − cos Δq̂ as finite series (exact),
        #    powers of Δq̂ by its lower-triangular Toeplitz matrix.
        toe = np.take(delta, scalar_idx, axis=-1)  # (B, L, n+1, n+1)
        power = delta[..., :n + 1, None]
        sin_d = power * self._sin_w[0]
        vers_d = np.zeros_like(sin_d)
        for m in range(2, n + 1):
            power = toe @ power
            if m % 2:
                sin_d = sin_d + power * _series_weight(m, obj)
            else:
                vers_d = vers_d + power * _series_weight(m, obj)
        alpha_d = np.where(self._revolute[:, None, None], sin_d, delta[..., :n + 1, None] * self._prismatic[:, None, None])
        beta_d = vers_d * self._revolute[:, None, None].astype(float)
        # Horizontal layout [E_0 … E_n] (B, L, 4, n+1, 4), flattened with a trailing zero.
        e = alpha_d[:, :, None] * x[:, :, 0, :, None, :] + beta_d[:, :, None] * x[:, :, 1, :, None, :]
        e[:, :, :, 0, :] = np.eye(4, dtype=e.dtype)
        h = np.zeros((batch, nl, flat + 1), dtype=e.dtype)
        h[..., :flat] = e.reshape(batch, nl, flat)
        h_rows = h[..., :flat].reshape(batch, nl, 4, width)
        h_all = h.reshape(batch, nl * (flat + 1))
        for (dst, src), index in zip(schedule, level_index[name]):
            product = h_rows[:, src] @ np.take(h_all, index, axis=-1)
            h[:, dst, :flat] = product.reshape(batch, len(dst), flat)

        # 4. Coefficient extraction, eq. (56)–(57): Φ_j = j! [ε^j] Φ̂, a_j = j! [ε^j] â.
        blocks = h[..., :flat].reshape(batch, nl, 4, n + 1, 4)[:, :, :3, 1:, :]
        fact = self._factorials(n, obj)
        phi = np.multiply(np.moveaxis(blocks[..., :3], 3, 2), fact[:, None, None], order="C")
        a = np.multiply(np.swapaxes(blocks[..., 3], 2, 3), fact[:, None], order="C")
        return phi, a, g

    @staticmethod
    def _factorials(n: int, obj: bool) -> np.ndarray:
        return np.array([factorial(j) for j in range(1, n + 1)], dtype=object if obj else float)
