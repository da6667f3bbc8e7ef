"""Rigorous enclosures of one link's motion field over boxes of (q, q̇) and of directions.

For a point p of link s (world frame, m) the j-th time derivative is a polynomial in the
joint derivatives whose coefficients are the partial-derivative tensors of p(q):

    ṗ = Σ_c A_c q̇_c,    p̈ = Σ_c A_c q̈_c + D²(q̇, q̇),
    p⃛ = Σ_c A_c q⃛_c + 3 D²(q̇, q̈) + D³(q̇, q̇, q̇)

(the time derivatives of the POE, paper eq. 48–58, written in joint space).  In θ (one
coordinate per moving joint on the path, θ_k = m_k q_c + o_k) and with the world screws Ĵ_k
of the path joints (eq. 43–45), the partials are nested products, for a₁ ≤ … ≤ a_r along
the chain:

    ∂^r p / ∂θ_{a₁} … ∂θ_{a_r} = Ĵ_{a₁} ⋯ Ĵ_{a_r} p̄,

so |∂^r p| ≤ λ_{a_r} (the lever of joint a_r: |p − o| for a revolute joint with o on its
axis, 1 for a prismatic one) when a₁ … a_{r−1} are revolute, and 0 otherwise: bounds that
hold at every configuration (``partial_bounds``).

For fixed (q, q̇) the field of the highest order is affine in the highest derivative (and,
for the jerk, in q̈): the set of its values is the zonotope c + Σ_k [−1, 1] g_k with the
generators g_k = (limit) × (its column).  Its support in a direction u is
u·c + Σ_k |u·g_k|.  ``node_bounds`` bounds the support over a box of q (a second-order
centred form: value, Jacobian at the centre, remainder from ``partial_bounds``), a box of q̇
(a Lipschitz term) and a patch of directions u: generators whose sign u·g_k is certain on the
whole node enter with that sign (the norm of a smooth function: second order), the others
with a bound of their size.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from .._jit import AVAILABLE, njit
from ..kinematics import FIXED, REVOLUTE

__all__ = [
    "LinkChain",
    "link_chain",
    "partial_bounds",
    "order_constants",
    "node_bounds",
    "inner_max",
]

_DEBUG = False  # prints the parts of each bound (development aid)
ROUNDING = 1e-12
"""Relative inflation of every upper bound (floating-point rounding of the evaluation)."""

_PERTURB = 1e-9  # relative size of the generators' perturbation (makes them generic)
_STENCIL = np.array([-2.0, -1.0, 1.0, 2.0])
_STENCIL_WEIGHTS = np.array([1.0, -8.0, 8.0, -1.0]) / 12.0  # P'(0) exact for degree <= 4


@dataclass(frozen=True, eq=False)
class LinkChain:
    """One link's kinematic path and constant bounds (world frame, SI units).

    ``path``: link indices of the moving joints from the root, ``columns``: their q
    columns, ``weight``: dθ_k/dq (mimic multipliers), ``cols``: the distinct columns
    (the search dimensions), ``theta_to_cols`` (m, len(cols)) the weights as a matrix,
    ``vertices`` (V, 3) the link-frame vertex set of ``field_bounds``, ``lever`` (m,)
    the λ_k above (m), ``reach`` a bound of |p| (m, world), ``symmetric``: position in
    ``cols`` of the first joint's column when its position changes no norm (the first moving
    joint moves the whole chain behind it rigidly about a world-fixed axis), else -1.
    """

    link: int
    name: str
    path: np.ndarray
    columns: np.ndarray
    weight: np.ndarray
    revolute: np.ndarray
    cols: np.ndarray
    theta_to_cols: np.ndarray
    vertices: np.ndarray
    lever: np.ndarray
    symmetric: int
    reach: float


def _axis_point(model, link: int) -> np.ndarray:
    """A point of joint ``link``'s axis in that link's frame (m)."""
    w, v = model.twist[link, :3], model.twist[link, 3:]
    if model.kind[link] == REVOLUTE and np.dot(w, w) > 0:
        return np.cross(w, v) / np.dot(w, w)
    return np.zeros(3)


def link_chain(model, link: int, vertices: np.ndarray, lower, upper) -> LinkChain:
    """The :class:`LinkChain` of ``link`` (index) with link-frame ``vertices`` (V, 3) and the
    position limits ``lower``/``upper`` per q column (for the travel of prismatic joints)."""
    chain = []
    i = link
    while i != 0:
        chain.append(i)
        i = int(model.parent[i])
    chain = chain[::-1]  # root side first
    path = np.array([k for k in chain if model.kind[k] != FIXED], dtype=np.intp)
    columns = model.q_index[path].astype(np.intp)
    weight = model.multiplier[path].astype(float)
    revolute = model.kind[path] == REVOLUTE
    cols = np.unique(columns)
    m, nc = len(path), len(cols)
    theta_to_cols = np.zeros((m, nc))
    for k in range(m):
        theta_to_cols[k, np.searchsorted(cols, columns[k])] += weight[k]
    # levers: |p - o_k| <= sum of the anchor-to-anchor distances along the chain (each fixed
    # in the link between two joints, at q = 0) + the travel of prismatic joints in between
    q0 = np.zeros(model.dof)
    pose = model.motion_fields(q0, np.zeros((1, model.dof))).pose
    travel = np.maximum(np.abs(np.asarray(lower, float)), np.abs(np.asarray(upper, float)))
    verts = vertices @ pose[link, :3, :3].T + pose[link, :3, 3]
    lever = np.ones(m)
    tail_extra = 0.0  # prismatic travel between joint k and the next revolute joint (or link)
    last_anchor = None
    dist_to_link = 0.0
    for k in range(m - 1, -1, -1):
        lk = int(path[k])
        if not revolute[k]:
            lever[k] = 1.0
            tail_extra += abs(weight[k]) * travel[columns[k]]
            continue
        anchor = pose[lk, :3, :3] @ _axis_point(model, lk) + pose[lk, :3, 3]
        if last_anchor is None:
            dist_to_link = float(np.max(np.linalg.norm(verts - anchor, axis=1))) + tail_extra
        else:
            dist_to_link += float(np.linalg.norm(last_anchor - anchor)) + tail_extra
        tail_extra = 0.0
        last_anchor = anchor
        lever[k] = dist_to_link
    symmetric = -1
    if m and np.count_nonzero(columns == columns[0]) == 1:
        symmetric = int(np.searchsorted(cols, columns[0]))
    for arr in (path, columns, weight, revolute, cols, theta_to_cols, lever):
        arr.setflags(write=False)
    return LinkChain(
        link,
        model.link_names[link],
        path,
        columns,
        weight,
        revolute,
        cols,
        theta_to_cols,
        np.ascontiguousarray(vertices, dtype=float),
        lever,
        symmetric,
        float(np.max(np.linalg.norm(verts, axis=1))) + (float(lever.max()) if m else 0.0),
    )


def partial_bounds(chain: LinkChain, rank: int) -> np.ndarray:
    """(m,)*rank array: a configuration-independent bound of |∂^rank p / ∂θ_{a₁}…∂θ_{a_r}|
    over the link's vertices (m): λ of the last joint of the sorted indices, 0 when one of the
    others is prismatic (Ĵ of a prismatic joint annihilates directions)."""
    m = len(chain.path)
    idx = np.indices((m,) * rank).reshape(rank, -1)
    srt = np.sort(idx, axis=0)
    ok = np.all(chain.revolute[srt[:-1]], axis=0) if rank > 1 else np.ones(srt.shape[1], bool)
    return np.where(ok, chain.lever[srt[-1]], 0.0).reshape((m,) * rank)


@dataclass(frozen=True, eq=False)
class OrderConstants:
    """Constant bounds of one link and order over x = (q, q̇) of the columns ``chain.cols``.

    ``scale`` (N,): the limit multiplying each generator, ``kind`` (N,): 0 for the column of
    the highest derivative, 1 for the q̈ term of the jerk, ``column`` (N,) its column;
    ``f_hess`` (2 nc, 2 nc) bounds sup |∂²f/∂x_i∂x_j| over every state and every inner
    choice, ``g_hess`` (N, 2 nc, 2 nc) the same for each generator; ``f_grad`` (2 nc,) bounds
    sup |∂f/∂x_i| and ``f_max`` sup |f| (the bounds of large boxes); ``f_scale`` the size of
    the terms the core adds (m/s^order), for the absolute rounding allowance.
    """

    order: int
    scale: np.ndarray
    kind: np.ndarray
    column: np.ndarray
    f_hess: np.ndarray
    g_hess: np.ndarray
    f_grad: np.ndarray
    f_max: float
    f_scale: float


def _blocks(mt, pp, pv, vv):
    """The (2 nc, 2 nc) bound in q-columns of θ-space blocks (positions, mixed, velocities)."""
    top = np.concatenate([mt.T @ pp @ mt, mt.T @ pv @ mt], axis=1)
    bottom = np.concatenate([(mt.T @ pv @ mt).T, mt.T @ vv @ mt], axis=1)
    return np.concatenate([top, bottom], axis=0)


def order_constants(chain: LinkChain, order: int, v, a, j) -> OrderConstants:
    """The :class:`OrderConstants` for ``order`` (1..3) and the limits per column of
    ``chain.cols`` (``v``, ``a``, ``j``: |q̇|, |q̈|, |q⃛| bounds).

    With f = Σ ∂_k p θ⃛_k + 3 Σ ∂²_{ak} p θ̇_a θ̈_k + Σ ∂³_{abc} p θ̇_a θ̇_b θ̇_c (jerk; the
    acceleration and speed alike) every second derivative in (θ, θ̇) is a sum of partials of p
    times derivative bounds, each partial bounded by :func:`partial_bounds`.
    """
    mt = np.abs(chain.theta_to_cols)  # (m, nc)
    vt, at, jt = mt @ v, mt @ a, mt @ j  # θ-derivative bounds per path joint
    n2, n3, n4 = (partial_bounds(chain, r) for r in (2, 3, 4))
    m = len(vt)
    zero = np.zeros((m, m))
    n1 = chain.lever * 1.0
    if order == 1:
        top = float(n1 @ vt)
        gp, gv = n2 @ vt, np.zeros(m)
    elif order == 2:
        top = float(n1 @ at + vt @ n2 @ vt)
        gp, gv = n2 @ at + np.einsum("iab,a,b->i", n3, vt, vt), 2.0 * n2 @ vt
    else:
        top = float(n1 @ jt + 3.0 * vt @ n2 @ at + np.einsum("abc,a,b,c->", n3, vt, vt, vt))
        gp = n2 @ jt + 3.0 * np.einsum("iak,a,k->i", n3, vt, at)
        gp = gp + np.einsum("iabc,a,b,c->i", n4, vt, vt, vt)
        gv = 3.0 * n2 @ at + 3.0 * np.einsum("abc,b,c->a", n3, vt, vt)
    if order == 1:
        pp, pv, vv = np.einsum("ijk,k->ij", n3, vt), zero, zero
    elif order == 2:
        pp = np.einsum("ijk,k->ij", n3, at) + np.einsum("ijab,a,b->ij", n4, vt, vt)
        pv = 2.0 * np.einsum("iab,b->ia", n3, vt)
        vv = 2.0 * n2
    else:
        n5 = partial_bounds(chain, 5)
        pp = (
            np.einsum("ijk,k->ij", n3, jt)
            + 3.0 * np.einsum("ijak,a,k->ij", n4, vt, at)
            + np.einsum("ijabc,a,b,c->ij", n5, vt, vt, vt)
        )
        pv = 3.0 * np.einsum("iak,k->ia", n3, at) + 3.0 * np.einsum("iabc,b,c->ia", n4, vt, vt)
        vv = 6.0 * np.einsum("abc,c->ab", n3, vt)
    limit = {1: v, 2: a, 3: j}[order]
    # generators in θ: ∂_k p (kind 0) and, for the jerk, 3 Σ_a ∂²_{ak} p θ̇_a (kind 1)
    kinds = [(0, np.moveaxis(n3, 2, 0), np.zeros((m, m, m)), limit)]
    if order == 3:
        kinds.append((1, 3.0 * np.einsum("ijak,a->kij", n4, vt), 3.0 * np.moveaxis(n3, 2, 0), a))
    g_hess, scale, kind, column = [], [], [], []
    for kd, th_pp, th_pv, lim in kinds:
        for c in range(mt.shape[1]):
            w = mt[:, c]  # |dθ_k/dq_c|
            pp_c = np.einsum("k,kij->ij", w, th_pp)
            pv_c = np.einsum("k,kij->ij", w, th_pv)
            g_hess.append(lim[c] * _blocks(mt, pp_c, pv_c, zero))
            scale.append(lim[c])
            kind.append(kd)
            column.append(c)
    return OrderConstants(
        order,
        np.array(scale),
        np.array(kind, dtype=np.intp),
        np.array(column, dtype=np.intp),
        _blocks(mt, pp, pv, vv),
        np.array(g_hess),
        np.r_[mt.T @ gp, mt.T @ gv],
        top,
        (1.0 + chain.reach)
        * float(
            {
                1: vt.sum(),
                2: at.sum() + vt.sum() ** 2,
                3: jt.sum() + 3 * vt.sum() * at.sum() + vt.sum() ** 3,
            }[order]
        ),
    )


# ----------------------------------------------------------------------------- the tensors
def _cross(a, b):
    return np.cross(a, b)


def _pair_to_cols(t: np.ndarray, mt: np.ndarray) -> np.ndarray:
    """Σ_{l,k} M_kc M_li t[..., l, k, x]: a θ-pair tensor (B, V, m, m, 3) in q columns,
    laid out (B, V, c, 3, i)."""
    u = np.moveaxis(t, 4, 2) @ mt  # (B, V, 3, l, c)
    u = np.swapaxes(u, 3, 4) @ mt  # (B, V, 3, c, i)
    return np.moveaxis(u, 2, 3)


def chain_state(
    model, chain: LinkChain, q: np.ndarray, qd: np.ndarray, order: int, jacobians: bool = True
):
    """Generators and their q-Jacobians at the states q, qd (B, dof).

    Returns (c (B, V, 3), Jc (B, V, 3, 2 nc), g (B, V, N, 3), Jg (B, V, N, 3, 2 nc)) in the
    generator layout of :func:`order_constants` (without its limit scales), world frame; the
    Jacobians are with respect to x = (q, q̇) of the columns ``chain.cols`` (None without
    ``jacobians``).
    """
    bsz = q.shape[0]
    mt = chain.theta_to_cols
    cols = chain.cols
    zeros = np.zeros((bsz, 1, model.dof))
    pose = model.motion_fields(q, zeros).pose  # (B, L, 4, 4)
    gs = pose[:, chain.link]
    p = np.einsum("bxy,vy->bvx", gs[:, :3, :3], chain.vertices) + gs[:, None, :3, 3]
    lp = pose[:, chain.path]  # (B, m, 4, 4)
    w = model.twist[chain.path, :3]
    v = model.twist[chain.path, 3:]
    om = np.einsum("bkxy,ky->bkx", lp[..., :3, :3], w)
    vw = np.einsum("bkxy,ky->bkx", lp[..., :3, :3], v) + _cross(lp[..., :3, 3], om)
    A = _cross(om[:, None], p[:, :, None]) + vw[:, None]  # (B, V, m, 3): Ĵ_k p̄
    Aq = np.swapaxes(np.swapaxes(A, 2, 3) @ mt, 2, 3)  # (B, V, nc, 3)
    thd = qd[:, cols] @ mt.T  # (B, m)
    if not jacobians:
        return _values_only(model, chain, q, qd, order, p, om, A, Aq, thd)
    X = _cross(om[:, None, :, None], A[:, :, None, :])  # ω_i × A_k (B, V, m, m, 3)
    m = len(chain.path)
    upper = np.triu(np.ones((m, m), bool))[None, None, :, :, None]
    T2 = np.where(upper, X, np.swapaxes(X, 2, 3))  # ∂²p/∂θ_i∂θ_k
    dAq = _pair_to_cols(T2, mt)
    nc = len(cols)
    c = np.zeros((bsz, len(chain.vertices), 3))
    Jc = np.zeros(c.shape + (2 * nc,))
    none = np.zeros(dAq.shape)
    if order == 1:
        return c, Jc, Aq, np.concatenate([dAq, none], axis=-1)
    om_le = np.cumsum(thd[:, :, None] * om, axis=1)  # Σ_{i≤k} θ̇_i ω_i
    wa = thd[:, None, :, None] * A
    w_gt = np.flip(np.cumsum(np.flip(wa, 2), axis=2), 2) - wa  # Σ_{i>k} θ̇_i A_i
    c, jc_q = _velocity_terms(model, chain, q, qd, order, p)
    if order == 2:  # ∂c/∂θ̇_a = 2 Σ_b ∂²_{ab} p θ̇_b
        jc_v = 2.0 * np.einsum("bvakx,bk->bvxa", T2, thd) @ mt
        return c, np.concatenate([jc_q, jc_v], -1), Aq, np.concatenate([dAq, none], -1)
    G2 = 3.0 * (_cross(om_le[:, None], A) + _cross(om[:, None], w_gt))  # (B, V, m, 3)
    # ∂G2_k/∂θ_i = 3 Σ_a θ̇_a ∂³p/∂θ_i∂θ_a∂θ_k, i ≤ k: a ≤ i, i < a ≤ k, a > k
    t1 = _cross(om_le[:, None, :, None], X)
    diff = om_le[:, None, None, :] - om_le[:, None, :, None]  # (B, 1, i, k, 3)
    t2 = _cross(om[:, None, :, None], _cross(diff, A[:, :, None, :]))
    t3 = _cross(om[:, None, :, None], _cross(om[:, None, None, :], w_gt[:, :, None, :]))
    H = t1 + t2 + t3
    H = np.where(upper, H, np.swapaxes(H, 2, 3))
    G2q = np.swapaxes(np.swapaxes(G2, 2, 3) @ mt, 2, 3)
    dG2q = 3.0 * _pair_to_cols(H, mt)
    # ∂c/∂θ̇_a = 3 Σ_{bk} ∂³_{abk} p θ̇_b θ̇_k = 3 Σ_k H_{ak} θ̇_k;  ∂G2_k/∂θ̇_a = 3 ∂²_{ak} p
    jc_v = 3.0 * np.einsum("bvakx,bk->bvxa", H, thd) @ mt
    g = np.concatenate([Aq, G2q], axis=2)
    Jg = np.concatenate(
        [np.concatenate([dAq, none], -1), np.concatenate([dG2q, 3.0 * dAq], -1)], axis=2
    )
    return c, np.concatenate([jc_q, jc_v], -1), g, Jg


def _values_only(model, chain, q, qd, order, p, om, A, Aq, thd):
    """(c, None, g, None) of :func:`chain_state`: the field's values without Jacobians."""
    if order == 1:
        return np.zeros(p.shape), None, Aq, None
    c = _velocity_terms(model, chain, q, qd, order, p, derivative=False)
    if order == 2:
        return c, None, Aq, None
    om_le = np.cumsum(thd[:, :, None] * om, axis=1)
    wa = thd[:, None, :, None] * A
    w_gt = np.flip(np.cumsum(np.flip(wa, 2), axis=2), 2) - wa
    G2 = 3.0 * (_cross(om_le[:, None], A) + _cross(om[:, None], w_gt))
    G2q = np.swapaxes(np.swapaxes(G2, 2, 3) @ chain.theta_to_cols, 2, 3)
    return c, None, np.concatenate([Aq, G2q], axis=2), None


def _velocity_terms(model, chain: LinkChain, q, qd, order: int, p, derivative: bool = True):
    """c = D^order(q̇, …) (the field at zero higher derivatives) and ∂c/∂q at the vertices,
    through the multidual core: along the line q + t w the (order+1)-th derivative is the
    quartic (cubic) P(λ) = D^{order+1}(w, …) of w = q̇ + λ e_i, and ∂c/∂q_i = P'(0)/(order+1),
    exact from a 5-point stencil (exact for polynomials of degree <= 4)."""
    bsz, dof = q.shape
    if not derivative:
        derivs = np.zeros((bsz, order, dof))
        derivs[:, 0] = qd
        f = model.motion_fields(q, derivs)
        phi, a = f.phi[:, chain.link, order - 1], f.a[:, chain.link, order - 1]
        return np.einsum("bxy,bvy->bvx", phi, p) + a[:, None]
    cols = chain.cols
    nc = len(cols)
    scale = np.maximum(np.abs(qd[:, cols]).max(axis=1), 1.0)  # (B,)
    n = order + 1
    w = np.repeat(qd[:, None, :], 1 + 4 * nc, axis=1)  # (B, 1 + 4 nc, dof)
    for ci, col in enumerate(cols):
        w[:, 1 + 4 * ci : 5 + 4 * ci, col] += _STENCIL[None, :] * scale[:, None]
    derivs = np.zeros((bsz, 1 + 4 * nc, n, dof))
    derivs[:, :, 0] = w
    qq = np.repeat(q[:, None, :], 1 + 4 * nc, axis=1).reshape(-1, dof)
    f = model.motion_fields(qq, derivs.reshape(-1, n, dof))
    phi = f.phi[:, chain.link].reshape(bsz, 1 + 4 * nc, n, 3, 3)
    a = f.a[:, chain.link].reshape(bsz, 1 + 4 * nc, n, 3)
    c = np.einsum("bxy,bvy->bvx", phi[:, 0, order - 1], p) + a[:, 0, order - 1][:, None]
    top = np.einsum("bsxy,bvy->bsvx", phi[:, 1:, order], p) + a[:, 1:, order][:, :, None]
    top = top.reshape(bsz, nc, 4, -1, 3)
    Jc = np.einsum("bcsvx,s->bvxc", top, _STENCIL_WEIGHTS) / (scale[:, None, None, None] * n)
    return c, Jc


# ----------------------------------------------------------------------------- zonotope vertices
def _perturbation(n: int) -> np.ndarray:
    """n fixed unit vectors (the generators' perturbation directions)."""
    v = np.random.default_rng(17).normal(size=(max(n, 1), 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def vertex_candidates(c: np.ndarray, g: np.ndarray):
    """Candidate vertices of the zonotopes c + Σ_k [−1, 1] g_k, rows c (R, 3), g (R, N, 3).

    Every vertex maximises some direction u; the cells of directions are bounded by the great
    circles u·g_k = 0 and each cell has a corner d = ±g_a × g_b, where the signs of every other
    generator are sign(d·g_k).  For generic generators (no three coplanar) the patterns below
    (each pair, ±d, the four signs of a and b, and the same with the sign of the generator
    nearest to d's plane flipped, for a third circle through the corner) contain every vertex.
    Returns (patterns (R, C, N) int8 of ±1, values y (R, C, 3)).
    """
    r, n = g.shape[:2]
    if n == 1:
        pat = np.array([[[1]], [[-1]]], dtype=np.int8).reshape(1, 2, 1).repeat(r, 0)
        return pat, c[:, None] + pat.astype(float) @ g
    pairs = np.array(list(itertools.combinations(range(n), 2)), dtype=np.intp)
    pa, pb = pairs[:, 0], pairs[:, 1]
    d = np.cross(g[:, pa], g[:, pb])  # (R, P, 3)
    t = np.einsum("rpx,rnx->rpn", d, g)
    s = np.where(t >= 0, 1, -1).astype(np.int8)
    pidx = np.arange(len(pairs))
    gnorm = np.linalg.norm(g, axis=-1)[:, None, :]
    rel = np.where(gnorm > 0, np.abs(t) / np.where(gnorm > 0, gnorm, 1.0), np.inf)
    rel[:, pidx, pa] = np.inf
    rel[:, pidx, pb] = np.inf
    kx = np.argmin(rel, axis=2)  # (R, P): the generator nearest to d's plane
    s[:, pidx, pa] = 0
    s[:, pidx, pb] = 0
    out = []
    ri = np.arange(r)[:, None]
    for sign in (1, -1):
        for flip in (False, True):
            base = sign * s
            if flip and n > 2:
                base = base.copy()
                base[ri, pidx[None], kx] *= -1
            elif flip:
                continue
            for sa in (1, -1):
                for sb in (1, -1):
                    pat = base.copy()
                    pat[:, pidx, pa] = sa
                    pat[:, pidx, pb] = sb
                    out.append(pat)
    pat = np.concatenate(out, axis=1)  # (R, C, N)
    return pat, c[:, None] + pat.astype(float) @ g


def _top_distinct(pat: np.ndarray, val: np.ndarray, k: int):
    """Per row the ``k`` distinct patterns of largest value: (row, column) of each (S,), and
    per row the largest value among the other distinct patterns (−inf if none)."""
    r, cnum, n = pat.shape
    code = (pat > 0).astype(np.int64) @ (np.int64(1) << np.arange(n, dtype=np.int64))
    key = (np.arange(r, dtype=np.int64)[:, None] << np.int64(n)) + code
    _, first = np.unique(key.ravel(), return_index=True)
    rows, cols = np.divmod(first, cnum)
    v = val[rows, cols]
    order = np.lexsort((-v, rows))
    rows, cols, v = rows[order], cols[order], v[order]
    start = np.searchsorted(rows, np.arange(r))
    rank = np.arange(len(rows)) - start[rows]
    keep = rank < k
    rest = np.full(r, -np.inf)
    nxt = rank == k
    rest[rows[nxt]] = v[nxt]
    return rows[keep], cols[keep], rest


def _cell_bound(y, jy, gt, beta, big, hq, extra):
    """Bound of max over the box of φ(x, u) for u in the cell of one vertex pattern.

    y (S, 3), jy (S, 3, 2 nc): the vertex y_s of the big generators and its Jacobian at the
    centre; gt (S, N, 3) the generators, beta (S, N) bounds of their change over the box,
    big (S, N) bool, hq (S, 2 nc) half-widths, extra (S,) the remainder.  For u in the cell:
    φ ≤ u·y_s(x) + Σ_big 2β_k [u in the band |u·ĝ_k| < β_k/|g_k|] + Σ_small |u·g_k(x)|,
    with u·y_s(x) ≤ |Y| cos ψ (ψ = angle(u, y_s(x)); a band at least θ'_k away from y_s) and
    |u·g_k(x)| ≤ |ŷ·g_k| + (ψ + spread)|g_k| + β_k.  Maximised over ψ piece by piece.
    Returns (bound (S,), active bands (S, N) bool, |ŷ·J| (S, 2 nc), |P⊥J| (S, 2 nc), |y|, tan).
    """
    ny = np.linalg.norm(y, axis=-1)
    safe = np.where(ny > 0, ny, 1.0)
    yh = y / safe[:, None]
    jr = np.einsum("sx,sxi->si", yh, jy)
    jt = np.linalg.norm(jy - yh[:, :, None] * jr[:, None, :], axis=1)
    rad = (np.abs(jr) * hq).sum(-1)
    tan = (jt * hq).sum(-1)
    big_y = np.sqrt((ny + rad) ** 2 + tan**2) + extra
    rho_y = (np.linalg.norm(jy, axis=1) * hq).sum(-1) + extra
    spread = np.where(ny > rho_y, np.arcsin(np.clip(rho_y / safe, 0.0, 1.0)), np.pi / 2)
    gn = np.linalg.norm(gt, axis=-1)
    gsafe = np.where(gn > 0, gn, 1.0)
    along = np.abs(np.einsum("sx,snx->sn", yh, gt))
    small = ~big
    g_small = np.where(small, gn, 0.0).sum(-1)
    s_small = np.where(small, along + beta, 0.0).sum(-1) + g_small * spread
    to_circle = np.arcsin(np.clip(along / gsafe, 0.0, 1.0))
    band = np.where(gn > beta, np.arcsin(np.clip(beta / gsafe, 0.0, 1.0)), np.pi / 2)
    theta = np.where(big, np.maximum(0.0, to_circle - band - spread[:, None]), np.inf)
    order = np.argsort(theta, axis=1)
    th = np.minimum(np.take_along_axis(theta, order, 1), np.pi)
    pen = np.cumsum(
        np.where(
            np.isfinite(np.take_along_axis(theta, order, 1)),
            2.0 * np.take_along_axis(beta, order, 1),
            0.0,
        ),
        axis=1,
    )
    lo = np.concatenate([np.zeros((len(y), 1)), th], axis=1)  # interval i: bands 1..i on
    hi = np.concatenate([th, np.full((len(y), 1), np.pi)], axis=1)
    pens = np.concatenate([np.zeros((len(y), 1)), pen], axis=1)
    star = np.arcsin(np.clip(g_small / np.where(big_y > 0, big_y, 1.0), 0.0, 1.0))
    psi = np.clip(star[:, None], lo, np.maximum(lo, hi))
    cand = big_y[:, None] * np.cos(psi) + g_small[:, None] * psi + pens
    i = np.argmax(cand, axis=1)
    bound = cand[np.arange(len(y)), i] + s_small
    ranks = np.argsort(order, axis=1)
    active = big & (ranks < i[:, None])
    return bound, active, jr, jt, ny, tan, theta


def _cell_bound_best(y, jy, s, gt, jg, beta, big, hq, extra):
    """:func:`_cell_bound`, and again with the big generators whose flip band reaches ŷ
    (θ'_k = 0: the penalty 2β_k always on) moved to the small ones (|u·g_k(x)| bounded
    directly, removed from y_s); both are bounds, the smaller is returned (same outputs)."""
    first = _cell_bound(y, jy, gt, beta, big, hq, extra)
    move = big & (first[6] == 0.0)
    if not move.any():
        return first[:6]
    sm = np.where(move, s, 0.0)
    y2 = y - np.einsum("sn,snx->sx", sm, gt)
    jy2 = jy - np.einsum("sn,snxi->sxi", sm, jg)
    second = _cell_bound(y2, jy2, gt, beta, big & ~move, hq, extra)
    pick = second[0] < first[0]
    return tuple(
        np.where(pick.reshape((-1,) + (1,) * (a.ndim - 1)), b, a)
        for a, b in zip(first[:6], second[:6])
    )


def _big_generators(gnorm: np.ndarray, share: float = 0.04) -> np.ndarray:
    """The generators whose signs are enumerated: all but the smallest ones whose norms sum
    to at most ``share`` of the total (those enter through |u·g_k| ≤ |g_k|-type bounds)."""
    order = np.argsort(gnorm, axis=-1)
    srt = np.take_along_axis(gnorm, order, -1)
    small_sorted = np.cumsum(srt, axis=-1) <= share * srt.sum(-1, keepdims=True)
    big = np.ones(gnorm.shape, bool)
    np.put_along_axis(big, order, ~small_sorted, -1)
    return big


def _argmax_per_group(group: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Index of the largest value of each group present in ``group``."""
    order = np.lexsort((-values, group))
    first = np.r_[True, group[order][1:] != group[order][:-1]]
    return order[first]


def node_bounds(
    model, chain: LinkChain, const: OrderConstants, node: dict, *, chunk: int = 8, top: int = 40
):
    """Upper bounds of max |field| over nodes (boxes of q and q̇), and a feasible value.

    ``node``: q (B, dof) centre positions, qd (B, dof) centre velocities, hq (B, nc), hv (B, nc)
    half-widths of the position and velocity boxes (columns ``chain.cols``; the velocity
    half-widths are 0 for order 1, whose q̇ is inner).  Vertices of the
    link are taken in the order of a cheap bound (box hull of the zonotope + first-order
    change); for each, the ``top`` best vertex patterns of the zonotope get the cell bound
    (:func:`_cell_bound`), the rest |y| + first-order change + every flip.  Returns a dict:
    ``upper`` (B,), ``value`` (B,) the best field norm found at the centre, ``signs`` (B, N)
    its pattern, ``score`` (B, 2 nc): the bound's share of each position and velocity dim.
    The bound is a second-order centred form in x = (q, q̇): value and Jacobian at the centre,
    remainder ½ Σ h_i h_j ``f_hess``_ij.
    """
    c, jc, g, jg = chain_state(model, chain, node["q"], node["qd"], const.order)
    sc = const.scale[None, None, :, None]
    g = g * sc
    jg = jg * sc[..., None]
    hq = np.concatenate([node["hq"], node["hv"]], axis=1)  # half-widths of x = (q, q̇)
    bsz, nv, ng = g.shape[:3]
    rg = 0.5 * np.einsum("bi,kij,bj->bk", hq, const.g_hess, hq)  # (B, N) remainders
    extra = 0.5 * np.einsum("bi,ij,bj->b", hq, const.f_hess, hq)
    jg_n = np.linalg.norm(jg, axis=3)  # (B, V, N, 2 nc)
    beta = np.einsum("bvki,bi->bvk", jg_n, hq) + rg[:, None]
    lam = (
        np.einsum("bvi,bi->bv", np.linalg.norm(jc, axis=2), hq)
        + np.einsum("bvki,bi->bv", jg_n, hq)
        + extra[:, None]
    )
    gnorm = np.linalg.norm(g, axis=-1)  # (B, V, N)
    scale_v = np.linalg.norm(c, axis=-1) + gnorm.sum(-1)
    big = _big_generators(gnorm)
    xi = _PERTURB * scale_v[..., None, None] * _perturbation(ng)[None, None]
    gt = np.where(big[..., None], g + xi, g)
    slack = ng * _PERTURB * scale_v  # Σ |ξ_k| (B, V)
    small_sum = np.where(big, 0.0, gnorm + beta).sum(-1)  # (B, V)
    big_beta = np.where(big, beta, 0.0).sum(-1)
    # every vertex: its zonotope's maximum at the centre + first-order change + every flip
    _, top1, _ = top_patterns(c.reshape(-1, 3), gt.reshape(-1, ng, 3), 1, big.reshape(-1, ng))
    exact = top1[:, 0].reshape(bsz, nv)
    crude = exact + lam + 2.0 * big_beta + small_sum + slack  # (B, V)
    order = np.argsort(-crude, axis=1)
    upper = np.full(bsz, -np.inf)
    value = np.full(bsz, -np.inf)
    signs = np.ones((bsz, ng))
    score = np.zeros((bsz, hq.shape[1]))
    best_u = np.full(bsz, -np.inf)
    done = np.zeros((bsz, nv), bool)
    rank = np.empty((bsz, nv), dtype=np.intp)
    np.put_along_axis(rank, order, np.arange(nv)[None].repeat(bsz, 0), 1)
    first_pass = True
    while True:
        want = ~done & (crude > upper[:, None])
        if first_pass:  # the best few vertices of every node first, then all that can matter
            want &= rank < chunk
        tb, tv = np.nonzero(want)
        if tb.size == 0:
            break
        done[tb, tv] = True
        pats, vals, rest = top_patterns(c[tb, tv], gt[tb, tv], top, big[tb, tv])
        # patterns whose crude bound is below the node's bound so far cannot matter
        floor = (lam + 2.0 * big_beta + small_sum + slack)[tb, tv]
        keep = np.isfinite(vals) & (vals + floor[:, None] > upper[tb][:, None])
        rows, slot = np.nonzero(keep)
        first_pass = False
        nb, nvv = tb[rows], tv[rows]
        bg = big[nb, nvv]
        s = np.where(bg, pats[rows, slot], 0.0)  # (S, N): big generators' signs
        y = c[nb, nvv] + np.einsum("sn,snx->sx", s, gt[nb, nvv])
        jy = jc[nb, nvv] + np.einsum("sn,snxi->sxi", s, jg[nb, nvv])
        bound, active, jr, jt, ny, tan = _cell_bound_best(
            y, jy, s, gt[nb, nvv], jg[nb, nvv], beta[nb, nvv], bg, hq[nb], extra[nb]
        )
        bound = bound + slack[nb, nvv]
        # the other patterns of each vertex: |y| + first-order change + every flip
        rest_b = rest + lam[tb, tv] + 2.0 * big_beta[tb, tv] + small_sum[tb, tv] + slack[tb, tv]
        np.maximum.at(upper, tb, rest_b)
        np.maximum.at(upper, nb, bound)
        if _DEBUG:
            print(
                "pass",
                "cells",
                bound.max(),
                "rest",
                rest_b.max(),
                "restval",
                rest.max(),
                "lam",
                lam[tb, tv].max(),
                "2bb",
                (2 * big_beta).max(),
                "small",
                small_sum[tb, tv].max(),
                "nbig",
                big[tb, tv].sum(-1),
            )
        # a feasible state at the centre: small generators along the vertex's direction
        ys = c[nb, nvv] + np.einsum("sn,snx->sx", s, g[nb, nvv])
        along = np.einsum("sx,snx->sn", ys, g[nb, nvv])
        full = np.where(bg, s, np.where(along >= 0, 1.0, -1.0))
        feas = np.linalg.norm(c[nb, nvv] + np.einsum("sn,snx->sx", full, g[nb, nvv]), axis=-1)
        for idx in _argmax_per_group(nb, feas):
            b = nb[idx]
            if feas[idx] > value[b]:
                value[b], signs[b] = feas[idx], full[idx]
        for idx in _argmax_per_group(nb, bound):  # split score of the bounding pattern
            b = nb[idx]
            if bound[idx] <= best_u[b]:
                continue
            best_u[b] = bound[idx]
            h = hq[b]
            act = (active[idx] | ~bg[idx]).astype(float)
            sc_b = h * (np.abs(jr[idx]) + jt[idx] * tan[idx] / max(ny[idx], 1e-300))
            score[b] = sc_b + h * (const.f_hess @ h) + 2.0 * h * (act @ jg_n[b, nvv[idx]])
    # vertices never refined: their cheap bound (below the node's bound by the loop's end)
    left = np.where(done, -np.inf, crude).max(axis=1)
    if _DEBUG:
        print("left", left, "upper", upper)
    upper = np.maximum(upper, left)
    # large boxes: a first-order bound with the global gradient bounds, and sup |f|
    first = exact.max(axis=1) + slack.max(axis=1) + small_sum.max(axis=1) + hq @ const.f_grad
    upper = np.minimum(upper, np.minimum(first, const.f_max))
    for b in np.flatnonzero(best_u < upper):  # bounded by a cheap term: score by its parts
        h = hq[b]
        v = order[b, 0]
        score[b] = h * (np.linalg.norm(jc[b, v], axis=0) + jg_n[b, v].sum(0) + const.f_hess @ h)
    size = scale_v.max(axis=1)
    upper = upper * (1.0 + ROUNDING) + ROUNDING * (size + const.f_scale)
    return {"upper": upper, "value": value, "signs": signs, "score": score}


def inner_max(model, chain: LinkChain, const: OrderConstants, q, qd, top: int = 6):
    """A good inner maximum at states q, qd (B, dof): the best candidate vertex of the
    zonotope of the highest-order field over the ``top`` link vertices with the largest
    box-hull bound.  Returns (value (B,), signs (B, N)): a feasible value (a lower bound)."""
    c, _, g, _ = chain_state(model, chain, q, qd, const.order, jacobians=False)
    g = g * const.scale[None, None, :, None]
    hull = np.linalg.norm(np.abs(c) + np.abs(g).sum(2), axis=-1)  # (B, V)
    k = min(top, hull.shape[1])
    sel = np.argsort(-hull, axis=1)[:, :k]
    bi = np.repeat(np.arange(len(q)), k)
    vi = sel.ravel()
    pats, vals, _ = top_patterns(c[bi, vi], g[bi, vi], 1)
    val = vals[:, 0].reshape(len(q), k)
    j = np.argmax(val, axis=1)
    pats = pats[:, 0].reshape(len(q), k, -1)
    return val[np.arange(len(q)), j], pats[np.arange(len(q)), j]


@njit
def _top_patterns_kernel(c, g, active, k, pats, vals, rest):  # pragma: no cover - compiled
    """Compiled :func:`top_patterns`: per row the k best distinct candidate patterns (the
    candidates of :func:`vertex_candidates`, built incrementally from each pair's base)."""
    nrow, n = g.shape[0], g.shape[1]
    codes = np.empty(k, np.int64)
    base = np.empty(3)
    for r in range(nrow):
        cnt = 0
        rest[r] = -np.inf
        for i in range(k):
            vals[r, i] = -np.inf
        nact = 0
        for m in range(n):
            if active[r, m]:
                nact += 1
        if nact <= 1:  # no pair: the pattern(s) of the one generator (or none)
            for sa in (1, -1):
                z0, z1, z2 = c[r, 0], c[r, 1], c[r, 2]
                code = np.int64(0)
                for m in range(n):
                    if active[r, m]:
                        z0 += sa * g[r, m, 0]
                        z1 += sa * g[r, m, 1]
                        z2 += sa * g[r, m, 2]
                        if sa > 0:
                            code |= np.int64(1) << m
                v = math.sqrt(z0 * z0 + z1 * z1 + z2 * z2)
                if cnt > 0 and codes[0] == code:
                    continue
                if cnt < k:
                    vals[r, cnt] = v
                    codes[cnt] = code
                    cnt += 1
                elif v > rest[r]:
                    rest[r] = v
        for a in range(n - 1):
            if nact <= 1 or not active[r, a]:
                continue
            for b in range(a + 1, n):
                if not active[r, b]:
                    continue
                d0 = g[r, a, 1] * g[r, b, 2] - g[r, a, 2] * g[r, b, 1]
                d1 = g[r, a, 2] * g[r, b, 0] - g[r, a, 0] * g[r, b, 2]
                d2 = g[r, a, 0] * g[r, b, 1] - g[r, a, 1] * g[r, b, 0]
                base[0] = base[1] = base[2] = 0.0
                kx, best_rel = -1, np.inf
                pos_code = np.int64(0)
                for m in range(n):
                    if m == a or m == b or not active[r, m]:
                        continue
                    t = d0 * g[r, m, 0] + d1 * g[r, m, 1] + d2 * g[r, m, 2]
                    sm = 1 if t >= 0 else -1
                    if sm > 0:
                        pos_code |= np.int64(1) << m
                    for x in range(3):
                        base[x] += sm * g[r, m, x]
                    gn = math.sqrt(g[r, m, 0] ** 2 + g[r, m, 1] ** 2 + g[r, m, 2] ** 2)
                    rel = abs(t) / (gn + 1e-300)
                    if rel < best_rel:
                        best_rel, kx = rel, m
                full = np.int64(0)
                for m in range(n):
                    if active[r, m]:
                        full |= np.int64(1) << m
                free = (np.int64(1) << a) | (np.int64(1) << b)
                for sign in (1, -1):
                    bcode = pos_code if sign > 0 else (~pos_code) & full & ~free
                    for flip in (0, 1):
                        if flip == 1 and kx < 0:
                            continue
                        y0 = c[r, 0] + sign * base[0]
                        y1 = c[r, 1] + sign * base[1]
                        y2 = c[r, 2] + sign * base[2]
                        code0 = bcode
                        if flip == 1:
                            skx = 1.0 if (bcode >> kx) & 1 else -1.0  # its sign before the flip
                            y0 -= 2.0 * skx * g[r, kx, 0]
                            y1 -= 2.0 * skx * g[r, kx, 1]
                            y2 -= 2.0 * skx * g[r, kx, 2]
                            code0 = bcode ^ (np.int64(1) << kx)
                        for sa in (1, -1):
                            for sb in (1, -1):
                                z0 = y0 + sa * g[r, a, 0] + sb * g[r, b, 0]
                                z1 = y1 + sa * g[r, a, 1] + sb * g[r, b, 1]
                                z2 = y2 + sa * g[r, a, 2] + sb * g[r, b, 2]
                                code = code0
                                if sa > 0:
                                    code |= np.int64(1) << a
                                if sb > 0:
                                    code |= np.int64(1) << b
                                v = math.sqrt(z0 * z0 + z1 * z1 + z2 * z2)
                                if cnt == k:
                                    slot = 0
                                    for i in range(1, k):
                                        if vals[r, i] < vals[r, slot]:
                                            slot = i
                                    if v <= vals[r, slot]:
                                        seen = False
                                        for i in range(cnt):
                                            if codes[i] == code:
                                                seen = True
                                        if not seen and v > rest[r]:
                                            rest[r] = v
                                        continue
                                seen = False
                                for i in range(cnt):
                                    if codes[i] == code:
                                        seen = True
                                        break
                                if seen:
                                    continue
                                if cnt < k:
                                    slot = cnt
                                    cnt += 1
                                elif vals[r, slot] > rest[r]:
                                    rest[r] = vals[r, slot]
                                vals[r, slot] = v
                                codes[slot] = code
        for i in range(cnt):
            for m in range(n):
                pats[r, i, m] = 1 if ((codes[i] >> m) & 1) or not active[r, m] else -1


def top_patterns(c: np.ndarray, g: np.ndarray, k: int, active: np.ndarray | None = None):
    """The ``k`` best distinct candidate vertex patterns of each zonotope (rows c (R, 3),
    g (R, N, 3); only the generators ``active`` (R, N) bool, the others have sign +1), see
    :func:`vertex_candidates`: (patterns (R, k, N) float ±1, values (R, k) (−inf for an
    unused slot), rest (R,): the largest value of the other candidates)."""
    r, n = g.shape[:2]
    if active is None:
        active = np.ones((r, n), bool)
    if AVAILABLE:
        pats = np.ones((r, k, n), np.int8)
        vals = np.empty((r, k))
        rest = np.empty(r)
        _top_patterns_kernel(
            np.ascontiguousarray(c),
            np.ascontiguousarray(g),
            np.ascontiguousarray(active),
            k,
            pats,
            vals,
            rest,
        )
        return pats.astype(float), vals, rest
    g = np.where(active[..., None], g, 0.0)
    pat, yv = vertex_candidates(c, g)
    pat = np.where(active[:, None, :], pat, np.int8(1))
    rows, cols, rest = _top_distinct(pat, np.linalg.norm(yv, axis=-1), k)
    start = np.searchsorted(rows, np.arange(r))
    slot = np.arange(len(rows)) - start[rows]
    pats = np.ones((r, k, n))
    vals = np.full((r, k), -np.inf)
    pats[rows, slot] = pat[rows, cols]
    vals[rows, slot] = np.linalg.norm(yv[rows, cols], axis=-1)
    return pats, vals, rest
