"""Independent high-precision reference for higher-order motion fields.

This module deliberately does NOT import hyperkin_ros.  It re-derives the
quantities of the paper (Sec. II, eqs. 3-4) the slow, obvious way:

* the URDF is parsed with ``xml.etree.ElementTree`` (origin xyz/rpy, axis
  normalisation, revolute/continuous/prismatic/fixed joints, mimic joints);
* forward kinematics of every link is evaluated with plain 4x4 (3x3 + 3)
  matrices in ``mpmath`` at ``DPS`` decimal digits, as a function of time
  along the polynomial joint trajectory

      q(t) = q0 + sum_{j=1..n} q^{(j)} t^j / j!     (mimic: m*q_master(t) + o)

* the time derivatives R^{(j)}(0), r^{(j)}(0) are obtained by a wide central
  finite-difference stencil (exact Fornberg weights, step h adapted to the
  trajectory's time scale); with DPS = 60 the discretisation + rounding error
  is far below 1e-20 for the moderate states used in the tests (see
  test_reference_self.py, which measures it by halving h and widening the
  stencil, and cross-checks against mpmath.diff and a sympy closed form);
* Phi_j = R^{(j)} R^T and a_j = r^{(j)} - Phi_j r.

Conventions (shared with hyperkin_ros.kinematics.KinematicModel):
* joint order = movable (revolute, continuous, prismatic), non-mimic joints in
  URDF document order;
* world frame = URDF root link frame; the root's fields are zero;
* ``link_names`` = root first, then the remaining links in depth-first tree
  order (children in joint document order).  Tests index results by name.

Public functions: ``RefModel``, ``load``, ``reference_fields``,
``reference_pose_derivatives``, ``reference_point_derivatives``,
``symbolic_reference_planar_2r``, ``evaluate_planar_2r``.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from fractions import Fraction
from functools import lru_cache

import mpmath
import numpy as np

DPS = 60  # working precision (decimal digits)
EXTRA_POINTS = 12  # stencil half-width = order + EXTRA_POINTS
STEP_DIVISOR = 128  # h = tau / STEP_DIVISOR, tau = trajectory time scale

MOVABLE = ("revolute", "continuous", "prismatic")
SUPPORTED = MOVABLE + ("fixed",)


# --------------------------------------------------------------------------
# small mpmath linear algebra on nested lists (faster than mpmath.matrix)
# --------------------------------------------------------------------------
def _mm3(a, b):
    return [
        [a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j] for j in range(3)]
        for i in range(3)
    ]


def _mv3(a, v):
    return [a[i][0] * v[0] + a[i][1] * v[1] + a[i][2] * v[2] for i in range(3)]


def _compose(T1, T2):
    """(R1, p1) * (R2, p2)."""
    R1, p1 = T1
    R2, p2 = T2
    Rp = _mv3(R1, p2)
    return _mm3(R1, R2), [Rp[i] + p1[i] for i in range(3)]


def _rpy(r, p, y):
    """URDF fixed-axis roll-pitch-yaw: R = Rz(y) Ry(p) Rx(r)."""
    cr, sr = mpmath.cos(r), mpmath.sin(r)
    cp, sp = mpmath.cos(p), mpmath.sin(p)
    cy, sy = mpmath.cos(y), mpmath.sin(y)
    return [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]


def _axis_angle(u, theta):
    """Rodrigues: rotation by theta about unit axis u."""
    c, s = mpmath.cos(theta), mpmath.sin(theta)
    v = 1 - c
    x, y, z = u
    return [
        [c + x * x * v, x * y * v - z * s, x * z * v + y * s],
        [y * x * v + z * s, c + y * y * v, y * z * v - x * s],
        [z * x * v - y * s, z * y * v + x * s, c + z * z * v],
    ]


def _identity():
    one, zero = mpmath.mpf(1), mpmath.mpf(0)
    return [[one, zero, zero], [zero, one, zero], [zero, zero, one]], [zero, zero, zero]


# --------------------------------------------------------------------------
# URDF parsing
# --------------------------------------------------------------------------
def _floats(text, default, n=3):
    if text is None:
        return [mpmath.mpf(d) for d in default]
    parts = text.split()
    if len(parts) != n:
        raise ValueError("expected %d numbers, got %r" % (n, text))
    return [mpmath.mpf(x) for x in parts]


class RefJoint:
    def __init__(self, el):
        self.name = el.get("name")
        self.type = el.get("type")
        if self.type not in SUPPORTED:
            raise ValueError("unsupported joint type %r (joint %r)" % (self.type, self.name))
        parent, child = el.find("parent"), el.find("child")
        if parent is None or child is None:
            raise ValueError("joint %r needs parent and child" % self.name)
        self.parent = parent.get("link")
        self.child = child.get("link")
        origin = el.find("origin")
        xyz = origin.get("xyz") if origin is not None else None
        rpy = origin.get("rpy") if origin is not None else None
        self.xyz = _floats(xyz, "000")
        self.rpy = _floats(rpy, "000")
        axis = el.find("axis")
        ax = _floats(axis.get("xyz") if axis is not None else None, "100")
        norm = mpmath.sqrt(sum(a * a for a in ax))
        if self.type in MOVABLE and norm == 0:
            raise ValueError("zero axis on joint %r" % self.name)
        self.axis = [a / norm for a in ax] if norm != 0 else ax
        self.origin = (_rpy(*self.rpy), list(self.xyz))
        lim = el.find("limit")
        self.lower = self.upper = None
        self.velocity = None
        if lim is not None:
            if lim.get("lower") is not None:
                self.lower = float(lim.get("lower"))
            if lim.get("upper") is not None:
                self.upper = float(lim.get("upper"))
            if lim.get("velocity") is not None:
                self.velocity = float(lim.get("velocity"))
        if self.type == "continuous":
            self.lower = self.upper = None
        mim = el.find("mimic")
        self.mimic = None
        if mim is not None and self.type in MOVABLE:
            self.mimic = (
                mim.get("joint"),
                mpmath.mpf(mim.get("multiplier", "1")),
                mpmath.mpf(mim.get("offset", "0")),
            )

    def motion(self, q):
        if self.type in ("revolute", "continuous"):
            return _axis_angle(self.axis, q), [mpmath.mpf(0)] * 3
        if self.type == "prismatic":
            I, _ = _identity()
            return I, [a * q for a in self.axis]
        return _identity()


class RefModel:
    """Minimal, independent URDF tree model evaluated in mpmath."""

    def __init__(self, source):
        with mpmath.workdps(DPS):
            self._parse(source)

    def _parse(self, source):
        if isinstance(source, (str, os.PathLike)) and not str(source).lstrip().startswith("<"):
            root = ET.parse(str(source)).getroot()
        else:
            root = ET.fromstring(source)
        if root.tag != "robot":
            raise ValueError("root element is not <robot>")
        links = [el.get("name") for el in root.findall("link")]
        if len(set(links)) != len(links):
            raise ValueError("duplicate link names")
        joints = [RefJoint(el) for el in root.findall("joint")]
        names = [j.name for j in joints]
        if len(set(names)) != len(names):
            raise ValueError("duplicate joint names")
        self.joints = joints
        self.joint_by_name = {j.name: j for j in joints}
        self.parent_joint = {}
        self.children = {l: [] for l in links}
        for j in joints:
            for l in (j.parent, j.child):
                if l not in self.children:
                    raise ValueError("joint %r references unknown link %r" % (j.name, l))
            if j.child in self.parent_joint:
                raise ValueError("link %r has two parents" % j.child)
            self.parent_joint[j.child] = j
            self.children[j.parent].append(j)
        roots = [l for l in links if l not in self.parent_joint]
        if len(roots) != 1:
            raise ValueError("expected exactly one root link, found %r" % roots)
        self.root = roots[0]
        # depth-first order from the root; detects disconnected parts / cycles
        order, stack = [], [self.root]
        while stack:
            l = stack.pop()
            order.append(l)
            stack.extend(j.child for j in reversed(self.children[l]))
        if len(order) != len(links):
            raise ValueError("links not connected to the root (cycle?)")
        self.link_names = order
        self.joint_names = [j.name for j in joints if j.type in MOVABLE and j.mimic is None]
        for j in joints:
            if j.mimic is not None:
                m = self.joint_by_name.get(j.mimic[0])
                if m is None or m.type not in MOVABLE:
                    raise ValueError(
                        "mimic joint %r follows unknown joint %r" % (j.name, j.mimic[0])
                    )
        # joint order along the tree (parents before children)
        self.tree_joints = [self.parent_joint[l] for l in order[1:]]

    @property
    def dof(self):
        return len(self.joint_names)

    def limits(self):
        """(lower, upper) arrays for the actuated joints (continuous: +-pi)."""
        lo, hi = [], []
        for n in self.joint_names:
            j = self.joint_by_name[n]
            lo.append(-math.pi if j.lower is None else j.lower)
            hi.append(math.pi if j.upper is None else j.upper)
        return np.array(lo), np.array(hi)

    def velocity_limits(self):
        return np.array([self.joint_by_name[n].velocity or 1.0 for n in self.joint_names])

    def joint_value(self, name, qmap, _depth=0):
        j = self.joint_by_name[name]
        if j.mimic is None:
            return qmap[name]
        if _depth > len(self.joints):
            raise ValueError("mimic cycle")
        master, mult, off = j.mimic
        return mult * self.joint_value(master, qmap, _depth + 1) + off

    def fk(self, qmap):
        """World pose (R, p) of every link for actuated joint values qmap (mpf)."""
        poses = {self.root: _identity()}
        for j in self.tree_joints:
            T = _compose(poses[j.parent], j.origin)
            if j.type != "fixed":
                T = _compose(T, j.motion(self.joint_value(j.name, qmap)))
            poses[j.child] = T
        return poses


@lru_cache(maxsize=32)
def _load_cached(path, mtime):
    return RefModel(path)


def load(source):
    """RefModel from a path (cached) or an XML string."""
    if isinstance(source, RefModel):
        return source
    s = str(source)
    if not s.lstrip().startswith("<"):
        return _load_cached(os.path.abspath(s), os.path.getmtime(s))
    return RefModel(s)


# --------------------------------------------------------------------------
# finite-difference machinery
# --------------------------------------------------------------------------
@lru_cache(maxsize=64)
def _fornberg(order, half):
    """Exact weights w[d][k] so that f^{(d)}(0) ~ sum_k w[d][k] f(k h) / h^d
    for integer nodes k = -half..half, d = 0..order (Fornberg 1988)."""
    nodes = [Fraction(k) for k in range(-half, half + 1)]
    N = len(nodes)
    M = order
    c = [[[Fraction(0)] * N for _ in range(N)] for _ in range(M + 1)]
    c[0][0][0] = Fraction(1)
    c1 = Fraction(1)
    x0 = Fraction(0)
    for n in range(1, N):
        c2 = Fraction(1)
        for v in range(n):
            c3 = nodes[n] - nodes[v]
            c2 *= c3
            for m in range(min(n, M) + 1):
                prev = c[m][n - 1][v]
                prevm = c[m - 1][n - 1][v] if m > 0 else Fraction(0)
                c[m][n][v] = ((nodes[n] - x0) * prev - m * prevm) / c3
        for m in range(min(n, M) + 1):
            prev = c[m - 1][n - 1][n - 1] if m > 0 else Fraction(0)
            c[m][n][n] = c1 / c2 * (m * prev - (nodes[n - 1] - x0) * c[m][n - 1][n - 1])
        c1 = c2
    return [[c[m][N - 1][k] for k in range(N)] for m in range(M + 1)]


def _as_state(model, q, derivs):
    q = np.asarray(q, dtype=float).reshape(-1)
    derivs = np.asarray(derivs, dtype=float)
    if derivs.ndim == 1:
        derivs = derivs.reshape(1, -1)
    if q.shape[0] != model.dof or derivs.shape[1] != model.dof:
        raise ValueError("expected %d joint values" % model.dof)
    return q, derivs


def _time_scale(derivs):
    """tau such that |q^{(j)}| tau^j / j! <= 1 for all j, joints."""
    tau = mpmath.mpf(1)
    for j, row in enumerate(derivs, start=1):
        m = max(abs(float(x)) for x in row) if len(row) else 0.0
        if m > 0:
            tau = min(tau, (mpmath.factorial(j) / mpmath.mpf(m)) ** (mpmath.mpf(1) / j))
    return tau


def pose_derivatives_mp(source, q, derivs, links=None, step_divisor=None, extra_points=None):
    """High-precision derivatives of every link pose at t = 0.

    Returns (model, {link: [(R^{(d)}, r^{(d)}) for d = 0..n]}) with mpf nested
    lists; d = 0 is the exact pose (no differencing).
    """
    model = load(source)
    q, derivs = _as_state(model, q, derivs)
    n = derivs.shape[0]
    step_divisor = STEP_DIVISOR if step_divisor is None else step_divisor
    extra_points = EXTRA_POINTS if extra_points is None else extra_points
    half = n + extra_points
    links = model.link_names if links is None else list(links)
    with mpmath.workdps(DPS):
        W = _fornberg(n, half)
        h = _time_scale(derivs) / step_divisor
        q0 = [mpmath.mpf(float(x)) for x in q]
        dq = [[mpmath.mpf(float(x)) for x in row] for row in derivs]
        facts = [mpmath.factorial(j) for j in range(n + 1)]
        samples = []
        for k in range(-half, half + 1):
            t = k * h
            qmap = {}
            for i, name in enumerate(model.joint_names):
                v = q0[i]
                tp = mpmath.mpf(1)
                for j in range(1, n + 1):
                    tp *= t
                    v += dq[j - 1][i] * tp / facts[j]
                qmap[name] = v
            samples.append(model.fk(qmap))
        exact = model.fk({name: q0[i] for i, name in enumerate(model.joint_names)})
        wts = [None] + [
            [(k, mpmath.mpf(x.numerator) / x.denominator) for k, x in enumerate(W[d]) if x != 0]
            for d in range(1, n + 1)
        ]
        out = {}
        for l in links:
            seq = [exact[l]]
            for d in range(1, n + 1):
                w = wts[d]
                hd = h**d
                R = [
                    [
                        mpmath.fsum(wk * samples[k][l][0][a][b] for k, wk in w) / hd
                        for b in range(3)
                    ]
                    for a in range(3)
                ]
                r = [mpmath.fsum(wk * samples[k][l][1][a] for k, wk in w) / hd for a in range(3)]
                seq.append((R, r))
            out[l] = seq
    return model, out


def fields_mp(source, q, derivs, links=None, **kw):
    """{link: (pose(R, r), [Phi_1..Phi_n], [a_1..a_n])} in mpmath."""
    model, pd = pose_derivatives_mp(source, q, derivs, links=links, **kw)
    res = {}
    with mpmath.workdps(DPS):
        for l, seq in pd.items():
            R, r = seq[0]
            RT = [[R[b][a] for b in range(3)] for a in range(3)]
            phis, avs = [], []
            for Rd, rd in seq[1:]:
                Phi = _mm3(Rd, RT)
                Pr = _mv3(Phi, r)
                phis.append(Phi)
                avs.append([rd[i] - Pr[i] for i in range(3)])
            res[l] = ((R, r), phis, avs)
    return model, res


def _to_np(x):
    return (
        np.array([[float(v) for v in row] for row in x])
        if isinstance(x[0], list)
        else np.array([float(v) for v in x])
    )


def reference_fields(urdf, q, derivs, **kw):
    """Reference motion fields.

    q: (dof,) in ``RefModel.joint_names`` order (actuated joints, URDF document
    order); derivs: (n, dof) rows qdot, qddot, ...  Batched inputs (N, dof) and
    (N, n, dof) give a leading N axis on phi/a/pose.

    Returns dict(link_names=[...], joint_names=[...], phi=(L,n,3,3),
    a=(L,n,3), pose=(L,4,4)), link order = ``link_names`` (index by name!).
    """
    q = np.asarray(q, dtype=float)
    derivs = np.asarray(derivs, dtype=float)
    if q.ndim == 2:
        parts = [reference_fields(urdf, q[i], derivs[i], **kw) for i in range(q.shape[0])]
        out = dict(parts[0])
        for key in ("phi", "a", "pose"):
            out[key] = np.stack([p[key] for p in parts])
        return out
    model, res = fields_mp(urdf, q, derivs, **kw)
    names = model.link_names
    n = derivs.shape[0] if derivs.ndim == 2 else 1
    L = len(names)
    phi = np.zeros((L, n, 3, 3))
    a = np.zeros((L, n, 3))
    pose = np.zeros((L, 4, 4))
    for i, l in enumerate(names):
        (R, r), phis, avs = res[l]
        pose[i, :3, :3] = _to_np(R)
        pose[i, :3, 3] = _to_np(r)
        pose[i, 3, 3] = 1.0
        for j in range(n):
            phi[i, j] = _to_np(phis[j])
            a[i, j] = _to_np(avs[j])
    return dict(
        link_names=list(names), joint_names=list(model.joint_names), phi=phi, a=a, pose=pose
    )


def reference_pose_derivatives(urdf, q, derivs, **kw):
    """{link: (n+1, 4, 4) float array of g^{(d)}(0), d = 0..n}."""
    model, pd = pose_derivatives_mp(urdf, q, derivs, **kw)
    out = {}
    for l, seq in pd.items():
        arr = np.zeros((len(seq), 4, 4))
        for d, (R, r) in enumerate(seq):
            arr[d, :3, :3] = _to_np(R)
            arr[d, :3, 3] = _to_np(r)
        arr[0, 3, 3] = 1.0
        out[l] = arr
    return out


def reference_point_derivatives(urdf, link, p_local, q, derivs, **kw):
    """Derivatives d^k/dt^k [g_link(t) p_local], k = 0..n, of a body-fixed point
    (p_local in the link frame), differentiated directly (finite differences of
    the point trajectory itself).  Returns (n+1, 3)."""
    model, pd = pose_derivatives_mp(urdf, q, derivs, links=[link], **kw)
    with mpmath.workdps(DPS):
        p = [mpmath.mpf(float(x)) for x in p_local]
        rows = []
        for d, (R, r) in enumerate(pd[link]):
            Rp = _mv3(R, p)
            rows.append([float(Rp[i] + r[i]) for i in range(3)])
    return np.array(rows)


# --------------------------------------------------------------------------
# symbolic closed form for test/urdf/planar_2r.urdf
# --------------------------------------------------------------------------
PLANAR_2R = dict(z0="1/10", l1="1/2", l2="3/10")


@lru_cache(maxsize=8)
def symbolic_reference_planar_2r(order):
    """Closed-form fields of test/urdf/planar_2r.urdf by direct sympy
    differentiation of g(t) = Tz(z0) Rz(q1) Tx(l1) Rz(q2) [Tx(l2)].

    Returns dict(q=(q1, q2), dq=[(q1^(j), q2^(j)) for j = 1..order] as plain
    symbols, links={name: dict(pose=4x4 Matrix, phi=[3x3...], a=[3x1...])}).
    The expressions are exact but left unsimplified (call sympy.simplify on
    them as needed; trig simplification of order >= 3 is slow).
    """
    import sympy as sp

    t = sp.Symbol("t", real=True)
    f1, f2 = sp.Function("q1")(t), sp.Function("q2")(t)
    z0, l1, l2 = (sp.Rational(PLANAR_2R[k]) for k in ("z0", "l1", "l2"))

    def Rz(a):
        return sp.Matrix(
            [
                [sp.cos(a), -sp.sin(a), 0, 0],
                [sp.sin(a), sp.cos(a), 0, 0],
                [0, 0, 1, 0],
                [0, 0, 0, 1],
            ]
        )

    def Tr(x, y, z):
        return sp.Matrix([[1, 0, 0, x], [0, 1, 0, y], [0, 0, 1, z], [0, 0, 0, 1]])

    g = {"base_link": sp.eye(4)}
    g["link1"] = Tr(0, 0, z0) * Rz(f1)
    g["link2"] = g["link1"] * Tr(l1, 0, 0) * Rz(f2)
    g["tool"] = g["link2"] * Tr(l2, 0, 0)
    q = sp.symbols("q1 q2", real=True)
    dq = [sp.symbols("q1_d%d q2_d%d" % (j, j), real=True) for j in range(1, order + 1)]
    subs = {}
    for j in range(order, 0, -1):  # highest derivative first
        subs[sp.Derivative(f1, (t, j))] = dq[j - 1][0]
        subs[sp.Derivative(f2, (t, j))] = dq[j - 1][1]
    subs_q = {f1: q[0], f2: q[1]}
    links = {}
    for name, G in g.items():
        R, r = G[:3, :3], G[:3, 3]
        phis, avs = [], []
        Rd, rd = R, r
        for j in range(1, order + 1):
            Rd, rd = Rd.diff(t), rd.diff(t)
            Phi = (Rd * R.T).subs(subs).subs(subs_q)
            av = rd.subs(subs).subs(subs_q) - Phi * r.subs(subs_q)
            phis.append(Phi)
            avs.append(av)
        links[name] = dict(pose=G.subs(subs_q), phi=phis, a=avs)
    return dict(q=q, dq=dq, links=links, link_names=list(g))


@lru_cache(maxsize=8)
def _planar_2r_lambdas(order):
    import sympy as sp

    sym = symbolic_reference_planar_2r(order)
    args = list(sym["q"]) + [s for row in sym["dq"] for s in row]
    out = {}
    for l in sym["link_names"]:
        d = sym["links"][l]
        out[l] = (
            sp.lambdify(args, d["pose"], "mpmath"),
            [sp.lambdify(args, m, "mpmath") for m in d["phi"]],
            [sp.lambdify(args, m, "mpmath") for m in d["a"]],
        )
    return out


def evaluate_planar_2r(q, derivs):
    """Numeric evaluation of the sympy closed form (same dict as reference_fields)."""
    derivs = np.asarray(derivs, dtype=float)
    n = derivs.shape[0]
    sym = symbolic_reference_planar_2r(n)
    names = sym["link_names"]
    fn = _planar_2r_lambdas(n)
    args = [mpmath.mpf(float(q[0])), mpmath.mpf(float(q[1]))] + [
        mpmath.mpf(float(x)) for row in derivs for x in row
    ]
    L = len(names)
    phi, a, pose = np.zeros((L, n, 3, 3)), np.zeros((L, n, 3)), np.zeros((L, 4, 4))
    with mpmath.workdps(30):
        for i, l in enumerate(names):
            P, PH, A = fn[l]
            pose[i] = np.array(P(*args).tolist(), dtype=float)
            for j in range(n):
                phi[i, j] = np.array(PH[j](*args).tolist(), dtype=float)
                a[i, j] = np.array(A[j](*args).tolist(), dtype=float).reshape(3)
    return dict(link_names=names, joint_names=["joint1", "joint2"], phi=phi, a=a, pose=pose)
