"""The compiled 1σ of each link's jerk bound: the pipeline's ``max_jerk_sigma`` (numba).

Linearisation at the bound's world point r* (the envelope theorem where the maximising vertex is
unique): d max_jerk = u·d p⃛(r*), u = p⃛/|p⃛| the jerk's direction at r*, and the variance is
Σ_{j,k} (u·∂p⃛/∂q_k⁽ʲ⁾ σ_jk)² over the joint columns k and the orders j = 1, 2, 3 (taken
independent, as :func:`hyperkin_ros.jerk_sigma.max_jerk_sigma`, the numpy reference and test
oracle).  m/s³.

Exact derivatives (no differences), world frame, spatial twists V = (ω, v) (the velocity of the
body point at r is ω × r + v), [X, Y] = (ω_X × ω_Y, ω_X × v_Y − ω_Y × v_X).  Per link s with
parent p, world joint screw S_s (the link pose's Ad of the URDF axis; 0 for a fixed joint) and
rates q̇_s, q̈_s, q⃛_s (mimic multiplier applied), along the tree:

    Ṡ_s = [V_p, S_s]                 S̈_s = [V̇_p, S_s] + [V_p, Ṡ_s]
    V_s = V_p + S_s q̇_s              V̇_s = V̇_p + S_s q̈_s + Ṡ_s q̇_s
    V̈_s = V̈_p + S_s q⃛_s + 2 Ṡ_s q̈_s + S̈_s q̇_s

and at a body point p:  ṗ = ω × p + v,  p̈ = ω̇ × p + v̇ + ω × ṗ,
p⃛ = ω̈ × p + v̈ + 2 ω̇ × ṗ + ω × p̈.  p⃛ is affine in q⃛ (coefficient: the point Jacobian column
ω_k × r* + v_k of S_k) and in q̈ for fixed (q, q̇), cubic in q̇; :func:`sigma_pass` documents the
closed form of each joint's derivative.  Cost per sample: O(L) brackets plus three 6-vector dot
products per (joint, link on its subtree) pair; no allocation per sample.
"""

from __future__ import annotations

import numpy as np

from ._jit import njit

__all__ = ["sigma_pass", "model_arrays"]
# (the σ of q̇ matters: without its term σ drops by up to 5.8 % on issue 15's streams)


def model_arrays(model) -> tuple:
    """(parent, moving, q_index, multiplier, twist) of a KinematicModel as the kernel takes them:
    parent (L,) (the root: −1), moving (L,) 1 for a revolute/prismatic joint, q_index, multiplier
    (L,), the local screws (L, 6) (ω, v) in each link's frame."""
    from .kinematics import FIXED

    parent = np.asarray(model.parent, dtype=np.int64).copy()
    parent[0] = -1
    moving = (np.asarray(model.kind) != FIXED).astype(np.int64)
    moving[0] = 0
    return (
        parent,
        moving,
        np.ascontiguousarray(model.q_index, dtype=np.int64),
        np.ascontiguousarray(model.multiplier, dtype=np.float64),
        np.ascontiguousarray(model.twist, dtype=np.float64),
    )


def _ld(x, o):
    """x[o:o+6] as a tuple (registers, no view)."""
    return (x[o], x[o + 1], x[o + 2], x[o + 3], x[o + 4], x[o + 5])


def _br(x, y):
    """[x, y] of spatial twists (6-tuples (ω, v)): (ω_x × ω_y, ω_x × v_y − ω_y × v_x)."""
    return (
        x[1] * y[2] - x[2] * y[1],
        x[2] * y[0] - x[0] * y[2],
        x[0] * y[1] - x[1] * y[0],
        x[1] * y[5] - x[2] * y[4] - (y[1] * x[5] - y[2] * x[4]),
        x[2] * y[3] - x[0] * y[5] - (y[2] * x[3] - y[0] * x[5]),
        x[0] * y[4] - x[1] * y[3] - (y[0] * x[4] - y[1] * x[3]),
    )


_ld, _br = njit(_ld, inline=True), njit(_br, inline=True)


def _co(eta, y):
    """ρ with ρ·S = η·[S, Y] for every twist S: (ω_Y × η_ω + v_Y × η_v, ω_Y × η_v)."""
    e0, e1, e2, e3, e4, e5 = eta
    w0, w1, w2, v0, v1, v2 = y
    return (
        w1 * e2 - w2 * e1 + v1 * e5 - v2 * e4,
        w2 * e0 - w0 * e2 + v2 * e3 - v0 * e5,
        w0 * e1 - w1 * e0 + v0 * e4 - v1 * e3,
        w1 * e5 - w2 * e4,
        w2 * e3 - w0 * e5,
        w0 * e4 - w1 * e3,
    )


_co = njit(_co, inline=True)


def sigma_pass(phi, a, pose, d, sig, point, sel, parent, moving, qidx, mult, twist, out):
    """``out`` (B, S) = 1σ of max_jerk of the links ``sel`` (model indices, (S,)) at their bound
    points ``point`` (B, S, 3) m, from fields ``phi`` (B, L, n, 3, 3), ``a`` (B, L, n, 3), poses
    ``pose`` (B, L, 4, 4) of every model link, derivatives ``d`` (B, n, dof) and their 1σ ``sig``
    (B, n, dof), n ≥ 3; the model as :func:`model_arrays` gives it.  m/s³.

    Per joint k on the path of link s (closed forms of the tangents; W = Σ S_i q̈_i and
    X = Σ Ṡ_i q̇_i along the path, V_k the twist of joint k's link):
    ∂V̈_s/∂q⃛_k = S_k;  ∂(V̇, V̈)_s/∂q̈_k = (S_k, 3 Ṡ_k + [S_k, V_s]);
    ∂(V, V̇, V̈)_s/∂q̇_k = (S_k, 2 Ṡ_k + [S_k, V_s], S̈_k + 2 [S_k, W_s − W_k]
    + 2 [Ṡ_k, V_s − V_k] + 2 [S_k, X_s − X_k]) (Jacobi's identity removes the double sums).
    With u·dp⃛ = λ·dV + μ·dV̇ + ν·dV̈ at the bound point, each (k, s) pair is three dot products
    of per-joint twists with per-link covectors."""
    nb, nl, ns, dof = phi.shape[0], phi.shape[1], sel.shape[0], d.shape[2]
    z = nl  # the zero row
    S = np.zeros(6 * (nl + 1))
    V = np.zeros(6 * (nl + 1))
    Vd = np.zeros(6 * (nl + 1))
    Sd = np.zeros(6 * (nl + 1))
    Sdd = np.zeros(6 * (nl + 1))
    W = np.zeros(6 * (nl + 1))
    X = np.zeros(6 * (nl + 1))
    T = np.zeros(6 * nl)  # S̈_k − 2 [S_k, W_k] − 2 [Ṡ_k, V_k] − 2 [S_k, X_k]
    r = np.zeros((nl, 3))  # q̇, q̈, q⃛ of each link's joint
    par = np.empty(nl, np.int64)
    for s in range(nl):
        par[s] = parent[s] if parent[s] >= 0 else z
    acc = np.zeros((dof, 3))
    for b in range(nb):
        for s in range(nl):  # world screws and the primal recursion
            o = 6 * s
            if moving[s]:
                c, m = qidx[s], mult[s]
                for x in range(3):
                    S[o + x] = (
                        pose[b, s, x, 0] * twist[s, 0]
                        + pose[b, s, x, 1] * twist[s, 1]
                        + pose[b, s, x, 2] * twist[s, 2]
                    )
                    S[o + 3 + x] = (
                        pose[b, s, x, 0] * twist[s, 3]
                        + pose[b, s, x, 1] * twist[s, 4]
                        + pose[b, s, x, 2] * twist[s, 5]
                    )
                tx, ty, tz = pose[b, s, 0, 3], pose[b, s, 1, 3], pose[b, s, 2, 3]
                S[o + 3] += ty * S[o + 2] - tz * S[o + 1]
                S[o + 4] += tz * S[o] - tx * S[o + 2]
                S[o + 5] += tx * S[o + 1] - ty * S[o]
                r[s, 0], r[s, 1], r[s, 2] = m * d[b, 0, c], m * d[b, 1, c], m * d[b, 2, c]
            else:
                for x in range(6):
                    S[o + x] = 0.0
                r[s, 0] = r[s, 1] = r[s, 2] = 0.0
            po = 6 * par[s]
            vp, sj = _ld(V, po), _ld(S, o)
            sd = _br(vp, sj)
            u1, u2 = _br(_ld(Vd, po), sj), _br(vp, sd)
            r0, r1 = r[s, 0], r[s, 1]
            for x in range(6):
                Sd[o + x] = sd[x]
                Sdd[o + x] = u1[x] + u2[x]
                V[o + x] = vp[x] + sj[x] * r0
                Vd[o + x] = Vd[po + x] + sj[x] * r1 + sd[x] * r0
                W[o + x] = W[po + x] + sj[x] * r1
                X[o + x] = X[po + x] + sd[x] * r0
            if moving[s]:
                t1, t2, t3 = _br(sj, _ld(W, o)), _br(sd, _ld(V, o)), _br(sj, _ld(X, o))
                for x in range(6):
                    T[o + x] = Sdd[o + x] - 2.0 * (t1[x] + t2[x] + t3[x])
        for i in range(ns):  # per bound point: u·dp⃛ = λ·dV + μ·dV̇ + ν·dV̈
            s = sel[i]
            o = 6 * s
            px, py, pz = point[b, i, 0], point[b, i, 1], point[b, i, 2]
            ux = a[b, s, 2, 0] + phi[b, s, 2, 0, 0] * px + phi[b, s, 2, 0, 1] * py
            ux += phi[b, s, 2, 0, 2] * pz
            uy = a[b, s, 2, 1] + phi[b, s, 2, 1, 0] * px + phi[b, s, 2, 1, 1] * py
            uy += phi[b, s, 2, 1, 2] * pz
            uz = a[b, s, 2, 2] + phi[b, s, 2, 2, 0] * px + phi[b, s, 2, 2, 1] * py
            uz += phi[b, s, 2, 2, 2] * pz
            nrm = np.sqrt(ux * ux + uy * uy + uz * uz)
            inv = 1.0 / nrm if nrm > 1e-300 else 0.0
            ux, uy, uz = ux * inv, uy * inv, uz * inv
            wx, wy, wz = V[o], V[o + 1], V[o + 2]
            ax, ay, az = Vd[o], Vd[o + 1], Vd[o + 2]
            vx = wy * pz - wz * py + V[o + 3]  # ṗ
            vy = wz * px - wx * pz + V[o + 4]
            vz = wx * py - wy * px + V[o + 5]
            gx = ay * pz - az * py + Vd[o + 3] + wy * vz - wz * vy  # p̈
            gy = az * px - ax * pz + Vd[o + 4] + wz * vx - wx * vz
            gz = ax * py - ay * px + Vd[o + 5] + wx * vy - wy * vx
            # ν = (p × u, u)
            nu = (py * uz - pz * uy, pz * ux - px * uz, px * uy - py * ux, ux, uy, uz)
            # μ = (2 ṗ × u + p × α, α), α = u × ω
            hx, hy, hz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
            mu = (
                2.0 * (vy * uz - vz * uy) + py * hz - pz * hy,
                2.0 * (vz * ux - vx * uz) + pz * hx - px * hz,
                2.0 * (vx * uy - vy * ux) + px * hy - py * hx,
                hx,
                hy,
                hz,
            )
            # λ = (p̈ × u + ṗ × α + p × ε, ε), ε = 2 u × ω̇ + α × ω
            ex = 2.0 * (uy * az - uz * ay) + hy * wz - hz * wy
            ey = 2.0 * (uz * ax - ux * az) + hz * wx - hx * wz
            ez = 2.0 * (ux * ay - uy * ax) + hx * wy - hy * wx
            lam = (
                gy * uz - gz * uy + vy * hz - vz * hy + py * ez - pz * ey,
                gz * ux - gx * uz + vz * hx - vx * hz + pz * ex - px * ez,
                gx * uy - gy * ux + vx * hy - vy * hx + px * ey - py * ex,
                ex,
                ey,
                ez,
            )
            vs = _ld(V, o)
            nv = _co(nu, vs)
            mv = _co(mu, vs)
            nw = _co(nu, _ld(W, o))
            nx = _co(nu, _ld(X, o))
            a0 = (  # on S_k (q̇), Ṡ_k (q̇), S_k (q̈), Ṡ_k (q̈ 3 ν)
                lam[0] + mv[0] + 2.0 * (nw[0] + nx[0]),
                lam[1] + mv[1] + 2.0 * (nw[1] + nx[1]),
                lam[2] + mv[2] + 2.0 * (nw[2] + nx[2]),
                lam[3] + mv[3] + 2.0 * (nw[3] + nx[3]),
                lam[4] + mv[4] + 2.0 * (nw[4] + nx[4]),
                lam[5] + mv[5] + 2.0 * (nw[5] + nx[5]),
            )
            b0 = (
                2.0 * (mu[0] + nv[0]),
                2.0 * (mu[1] + nv[1]),
                2.0 * (mu[2] + nv[2]),
                2.0 * (mu[3] + nv[3]),
                2.0 * (mu[4] + nv[4]),
                2.0 * (mu[5] + nv[5]),
            )
            a1 = (
                mu[0] + nv[0],
                mu[1] + nv[1],
                mu[2] + nv[2],
                mu[3] + nv[3],
                mu[4] + nv[4],
                mu[5] + nv[5],
            )
            k = s
            touched = False
            while k != z:  # the joints on the path of s
                if moving[k]:
                    ko = 6 * k
                    sk, sdk, tk = _ld(S, ko), _ld(Sd, ko), _ld(T, ko)
                    # q̇: S_k·a0 + Ṡ_k·b0 + T_k·ν + ν·[Ṡ_k, V_s]·2 (in b0 via nv)
                    g0 = g1 = g2 = 0.0
                    for x in range(6):
                        g0 += sk[x] * a0[x] + sdk[x] * b0[x] + tk[x] * nu[x]
                        g1 += sk[x] * a1[x] + 3.0 * sdk[x] * nu[x]
                        g2 += sk[x] * nu[x]
                    m, c = mult[k], qidx[k]
                    if not touched:
                        acc[:, :] = 0.0
                        touched = True
                    acc[c, 0] += m * g0
                    acc[c, 1] += m * g1
                    acc[c, 2] += m * g2
                k = par[k]
            v2 = 0.0
            if touched:
                for c in range(dof):
                    v2 += (acc[c, 0] * sig[b, 0, c]) ** 2
                    v2 += (acc[c, 1] * sig[b, 1, c]) ** 2
                    v2 += (acc[c, 2] * sig[b, 2, c]) ** 2
            out[b, i] = np.sqrt(v2)


sigma_pass = njit(sigma_pass)
