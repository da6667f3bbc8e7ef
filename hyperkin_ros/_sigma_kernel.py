"""The compiled 1σ of each link's jerk bound: the pipeline's ``max_jerk_sigma`` (numba).

Linearisation at the bound's world point r* (the envelope theorem where the maximising vertex is
unique): d max_jerk = u·d p⃛(r*), u = p⃛/|p⃛| the jerk's direction at r*, and the variance is
Σ_{j,k} (u·∂p⃛/∂q_k⁽ʲ⁾ σ_jk)² over the joints k and the orders j = 1, 2, 3 (taken independent,
as :func:`hyperkin_ros.jerk_sigma.max_jerk_sigma`, the numpy reference and test oracle).

The derivatives are exact (forward mode, no differences).  World frame, spatial twists
V = (ω, v) (the velocity of the body point at r is ω × r + v); [X, Y] = (ω_X × ω_Y,
ω_X × v_Y − ω_Y × v_X).  Per link s with parent p, world joint screw S_s (Ad of the link pose
applied to the URDF axis; 0 for a fixed joint) and rates q̇_s, q̈_s, q⃛_s (mimic multiplier
applied), along the tree:

    Ṡ_s = [V_p, S_s]                 S̈_s = [V̇_p, S_s] + [V_p, Ṡ_s]
    V_s = V_p + S_s q̇_s              V̇_s = V̇_p + S_s q̈_s + Ṡ_s q̇_s
    V̈_s = V̈_p + S_s q⃛_s + 2 Ṡ_s q̈_s + S̈_s q̇_s

and at a body point p:  ṗ = ω × p + v,  p̈ = ω̇ × p + v̇ + ω × ṗ,
p⃛ = ω̈ × p + v̈ + 2 ω̇ × ṗ + ω × p̈.  The tangents of these recursions in one joint column's
q⃛ (dV̈ = Σ S_k: ∂p⃛/∂q⃛_k is the point Jacobian column ω_k × p + v_k), q̈ (dV̇ = Σ S_k,
dV̈ = 2 Ṡ_k + Σ_{i after k} [S_k, S_i] q̇_i) and q̇ (all terms) give ∂p⃛/∂q_k⁽ʲ⁾; p⃛ is affine in
q⃛ and in q̈ (for fixed q, q̇), cubic in q̇.  Cost O(L·dof) brackets per sample, no allocation per
sample (work arrays per call).
"""

from __future__ import annotations

import numpy as np

from ._jit import njit

__all__ = ["sigma_pass", "model_arrays"]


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


def sigma_pass(phi, a, pose, d, sig, point, sel, parent, moving, qidx, mult, twist, out):
    """``out`` (B, S) = 1σ of max_jerk of the links ``sel`` (model indices, (S,)) at their bound
    points ``point`` (B, S, 3) m, from fields ``phi`` (B, L, n, 3, 3), ``a`` (B, L, n, 3), poses
    ``pose`` (B, L, 4, 4) of every model link, derivatives ``d`` (B, n, dof) and their 1σ ``sig``
    (B, n, dof), n ≥ 3; the model as :func:`model_arrays` gives it.  m/s³.  (Flat work arrays,
    6 doubles per link and a zero row ``nl`` for "no parent" / "inactive"; twists in tuples.)"""
    nb, nl, ns, dof = phi.shape[0], phi.shape[1], sel.shape[0], d.shape[2]
    z = nl  # the zero row
    S = np.zeros(6 * (nl + 1))
    V = np.zeros(6 * (nl + 1))
    Vd = np.zeros(6 * (nl + 1))
    Sd = np.zeros(6 * (nl + 1))
    Sdd = np.zeros(6 * (nl + 1))
    r = np.zeros((nl, 3))  # q̇, q̈, q⃛ of each link's joint
    tA = np.zeros(18 * (nl + 1))  # q̇ tangents: dV, dV̇, dV̈
    tB = np.zeros(6 * (nl + 1))  # q̈ tangent dV̈ (its dV̇ is tC's dV̈)
    tC = np.zeros(6 * (nl + 1))  # q⃛ tangent dV̈
    act = np.zeros(nl, np.bool_)
    par = np.empty(nl, np.int64)
    for s in range(nl):
        par[s] = parent[s] if parent[s] >= 0 else z
    Q = np.zeros((ns, 18))  # per bound point: p, u, ṗ, p̈, ω, ω̇
    var = np.zeros((ns, 3))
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
        for i in range(ns):  # the bound points: p, u, ṗ, p̈, ω, ω̇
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
            wx, wy, wz = V[o], V[o + 1], V[o + 2]
            ax, ay, az = Vd[o], Vd[o + 1], Vd[o + 2]
            vx = wy * pz - wz * py + V[o + 3]
            vy = wz * px - wx * pz + V[o + 4]
            vz = wx * py - wy * px + V[o + 5]
            Q[i, 0], Q[i, 1], Q[i, 2] = px, py, pz
            Q[i, 3], Q[i, 4], Q[i, 5] = ux * inv, uy * inv, uz * inv
            Q[i, 6], Q[i, 7], Q[i, 8] = vx, vy, vz
            Q[i, 9] = ay * pz - az * py + Vd[o + 3] + wy * vz - wz * vy
            Q[i, 10] = az * px - ax * pz + Vd[o + 4] + wz * vx - wx * vz
            Q[i, 11] = ax * py - ay * px + Vd[o + 5] + wx * vy - wy * vx
            Q[i, 12], Q[i, 13], Q[i, 14], Q[i, 15], Q[i, 16], Q[i, 17] = wx, wy, wz, ax, ay, az
            var[i, 0] = var[i, 1] = var[i, 2] = 0.0
        for c in range(dof):  # one joint column: the three tangents along the tree
            s0, s1, s2 = sig[b, 0, c], sig[b, 1, c], sig[b, 2, c]
            if s0 == 0.0 and s1 == 0.0 and s2 == 0.0:
                continue
            for s in range(nl):
                p = parent[s]
                pa = p >= 0 and act[p]
                e = mult[s] if moving[s] and qidx[s] == c else 0.0
                if not pa and e == 0.0:
                    act[s] = False
                    continue
                act[s] = True
                k = p if pa else z  # the parent's tangents (or zeros)
                o, sa, ka = 6 * s, 18 * s, 18 * k
                if not moving[s]:  # a fixed joint: the parent's tangents
                    for x in range(18):
                        tA[sa + x] = tA[ka + x]
                    for x in range(6):
                        tB[o + x] = tB[6 * k + x]
                        tC[o + x] = tC[6 * k + x]
                    continue
                sj, sd, sdd = _ld(S, o), _ld(Sd, o), _ld(Sdd, o)
                dv, dvd = _ld(tA, ka), _ld(tA, ka + 6)
                # q̇: dṠ = [dV_p, S], dS̈ = [dV̇_p, S] + [dV_p, Ṡ] + [V_p, dṠ]
                ds = _br(dv, sj)
                u1, u2, u3 = _br(dvd, sj), _br(dv, sd), _br(_ld(V, 6 * par[s]), ds)
                # q̈: dS̈ = [dV̇_p, S] with dV̇_p the parent's q⃛ tangent
                u4 = _br(_ld(tC, 6 * k), sj)
                r0, r1 = r[s, 0], r[s, 1]
                for x in range(6):
                    tA[sa + x] = dv[x] + sj[x] * e
                    tA[sa + 6 + x] = dvd[x] + ds[x] * r0 + sd[x] * e
                    tA[sa + 12 + x] = (
                        tA[ka + 12 + x]
                        + 2.0 * ds[x] * r1
                        + (u1[x] + u2[x] + u3[x]) * r0
                        + sdd[x] * e
                    )
                    tB[o + x] = tB[6 * k + x] + 2.0 * sd[x] * e + u4[x] * r0
                    tC[o + x] = tC[6 * k + x] + sj[x] * e
            for i in range(ns):
                s = sel[i]
                if not act[s]:
                    continue
                px, py, pz, ux, uy, uz = Q[i, 0], Q[i, 1], Q[i, 2], Q[i, 3], Q[i, 4], Q[i, 5]
                vx, vy, vz, gx, gy, gz = Q[i, 6], Q[i, 7], Q[i, 8], Q[i, 9], Q[i, 10], Q[i, 11]
                wx, wy, wz = Q[i, 12], Q[i, 13], Q[i, 14]
                ax, ay, az = Q[i, 15], Q[i, 16], Q[i, 17]
                # q⃛: dp⃛ = dω̈ × p + dv̈
                o = 6 * s
                t0, t1, t2, t3, t4, t5 = (
                    tC[o],
                    tC[o + 1],
                    tC[o + 2],
                    tC[o + 3],
                    tC[o + 4],
                    tC[o + 5],
                )
                jx = t1 * pz - t2 * py + t3
                jy = t2 * px - t0 * pz + t4
                jz = t0 * py - t1 * px + t5
                g2 = ux * jx + uy * jy + uz * jz
                # q̈: dp̈ = dω̇ × p + dv̇ (dV̇ = the q⃛ tangent t0..t5);
                # dp⃛ = dω̈ × p + dv̈ + 2 dω̇ × ṗ + ω × dp̈
                ex = t1 * pz - t2 * py + t3
                ey = t2 * px - t0 * pz + t4
                ez = t0 * py - t1 * px + t5
                o = 6 * s
                b0, b1, b2 = tB[o], tB[o + 1], tB[o + 2]
                jx = b1 * pz - b2 * py + tB[o + 3] + 2.0 * (t1 * vz - t2 * vy)
                jy = b2 * px - b0 * pz + tB[o + 4] + 2.0 * (t2 * vx - t0 * vz)
                jz = b0 * py - b1 * px + tB[o + 5] + 2.0 * (t0 * vy - t1 * vx)
                jx += wy * ez - wz * ey
                jy += wz * ex - wx * ez
                jz += wx * ey - wy * ex
                g1 = ux * jx + uy * jy + uz * jz
                # q̇: dṗ = dω × p + dv; dp̈ = dω̇ × p + dv̇ + dω × ṗ + ω × dṗ;
                # dp⃛ = dω̈ × p + dv̈ + 2 (dω̇ × ṗ + ω̇ × dṗ) + dω × p̈ + ω × dp̈
                o = 18 * s
                t0, t1, t2, t3, t4, t5 = (
                    tA[o],
                    tA[o + 1],
                    tA[o + 2],
                    tA[o + 3],
                    tA[o + 4],
                    tA[o + 5],
                )
                b0, b1, b2 = tA[o + 6], tA[o + 7], tA[o + 8]
                fx = t1 * pz - t2 * py + t3
                fy = t2 * px - t0 * pz + t4
                fz = t0 * py - t1 * px + t5
                ex = b1 * pz - b2 * py + tA[o + 9] + t1 * vz - t2 * vy + wy * fz - wz * fy
                ey = b2 * px - b0 * pz + tA[o + 10] + t2 * vx - t0 * vz + wz * fx - wx * fz
                ez = b0 * py - b1 * px + tA[o + 11] + t0 * vy - t1 * vx + wx * fy - wy * fx
                jx = tA[o + 13] * pz - tA[o + 14] * py + tA[o + 15]
                jy = tA[o + 14] * px - tA[o + 12] * pz + tA[o + 16]
                jz = tA[o + 12] * py - tA[o + 13] * px + tA[o + 17]
                jx += 2.0 * (b1 * vz - b2 * vy + ay * fz - az * fy)
                jy += 2.0 * (b2 * vx - b0 * vz + az * fx - ax * fz)
                jz += 2.0 * (b0 * vy - b1 * vx + ax * fy - ay * fx)
                jx += t1 * gz - t2 * gy + wy * ez - wz * ey
                jy += t2 * gx - t0 * gz + wz * ex - wx * ez
                jz += t0 * gy - t1 * gx + wx * ey - wy * ex
                g0 = ux * jx + uy * jy + uz * jz
                var[i, 0] += (g0 * s0) ** 2
                var[i, 1] += (g1 * s1) ** 2
                var[i, 2] += (g2 * s2) ** 2
        for i in range(ns):
            out[b, i] = np.sqrt(var[i, 0] + var[i, 1] + var[i, 2])


sigma_pass = njit(sigma_pass)
