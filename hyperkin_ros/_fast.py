"""Optional compiled evaluation path (numba), behind KinematicModel.motion_fields.

Used only when numba is importable (it is not a dependency of the package) and the
environment does not set ``HYPERKIN_FAST=0``.  It computes exactly what the numpy paths of
:mod:`hyperkin_ros.kinematics` compute, with the same formulation (test/test_core_paths.py
checks it against them to 1e-12 when numba is installed), one sample at a time in compiled
loops over the links in topological order:

1. g_s = g_parent(s) · M_s (I + α K̂_s + β K̂_s²), α, β = sin θ, 1 − cos θ (revolute) or θ, 0;
2. the screw transported to the fixed frame, eq. (43)–(45): u = R w, u₀ = R v + t × u,
   J^ = [ũ | u₀], J^² = J^ J^ (top 3×4 rows; the bottom rows are zero);
3. α̂ = sin Δq̂, β̂ = 1 − cos Δq̂ (exact finite series, by the Taylor recurrences
   k s_k = Σ j δ_j c_{k−j}, k c_k = −Σ j δ_j s_{k−j}) with Δq̂ of eq. (46); α̂ = Δq̂ (prismatic);
   E = I + α̂ J^ + β̂ J^²;
4. ĥ_s = ĥ_parent(s) · E_s (eq. 48): C_k = A_k + E_k + Σ_{i=1}^{k−1} A_i E_{k−i} (O(n²));
5. Φ_j = j! [ε^j] Φ̂_s, a_j = j! [ε^j] â_s (eq. 56–57).
"""

from __future__ import annotations

import os

import numpy as np

try:  # pragma: no cover - depends on the environment
    if os.environ.get("HYPERKIN_FAST", "1") == "0":
        raise ImportError("disabled by HYPERKIN_FAST=0")
    import numba
except ImportError:  # pragma: no cover
    numba = None

AVAILABLE = numba is not None


def _kernel(q, dq, ints, floats, phi, a, pose):
    # Model constants packed in two arrays (fewer arguments: cheaper dispatch), see pack().
    parent, kind, q_index = ints[:, 0], ints[:, 1], ints[:, 2]
    mult, offset = floats[:, 0], floats[:, 1]
    # floats[l]: multiplier, offset, M (3×4 at 2), MK̂ (at 14), MK̂² (at 26), w (at 38), v (at 41)
    batch, nl, n = q.shape[0], parent.shape[0], dq.shape[1]
    g = np.empty((nl, 3, 4))
    h = np.zeros((nl, n + 1, 3, 4))  # coefficients 1..n used (index 0 unused; ĥ_0 = I)
    e = np.zeros((n + 1, 3, 4))
    x1 = np.zeros((3, 4))
    x2 = np.zeros((3, 4))
    delta = np.zeros(n + 1)
    s = np.zeros(n + 1)
    c = np.zeros(n + 1)
    fact = np.ones(n + 1)
    for j in range(1, n + 1):
        fact[j] = fact[j - 1] * j
    for b in range(batch):
        for l in range(nl):
            p = parent[l]
            k_l = kind[l]
            theta = q[b, q_index[l]] * mult[l] + offset[l] if k_l != 0 else 0.0
            if k_l == 1:
                al, be = np.sin(theta), 1.0 - np.cos(theta)
            elif k_l == 2:
                al, be = theta, 0.0
            else:
                al, be = 0.0, 0.0
            # 1. local factor and g_l = g_p · A_l (the root's g is its own factor)
            for r in range(3):
                for cc in range(4):
                    x1[r, cc] = floats[l, 2 + 4 * r + cc] + al * floats[l, 14 + 4 * r + cc] + be * floats[l, 26 + 4 * r + cc]
            if l == 0:
                for r in range(3):
                    for cc in range(4):
                        g[l, r, cc] = x1[r, cc]
            else:
                for r in range(3):
                    for cc in range(4):
                        acc = g[p, r, 0] * x1[0, cc] + g[p, r, 1] * x1[1, cc] + g[p, r, 2] * x1[2, cc]
                        if cc == 3:
                            acc += g[p, r, 3]
                        g[l, r, cc] = acc
            for r in range(3):
                for cc in range(4):
                    pose[b, l, r, cc] = g[l, r, cc]
            pose[b, l, 3, 0] = 0.0
            pose[b, l, 3, 1] = 0.0
            pose[b, l, 3, 2] = 0.0
            pose[b, l, 3, 3] = 1.0
            if k_l == 0:  # fixed: E = I, ĥ_l = ĥ_p (the root: ĥ = I)
                for k in range(1, n + 1):
                    for r in range(3):
                        for cc in range(4):
                            h[l, k, r, cc] = h[p, k, r, cc] if l != 0 else 0.0
            else:
                # 2. transported screw J = (u, u₀), J^ and J^²
                u0 = g[l, 0, 0] * floats[l, 38] + g[l, 0, 1] * floats[l, 39] + g[l, 0, 2] * floats[l, 40]
                u1 = g[l, 1, 0] * floats[l, 38] + g[l, 1, 1] * floats[l, 39] + g[l, 1, 2] * floats[l, 40]
                u2 = g[l, 2, 0] * floats[l, 38] + g[l, 2, 1] * floats[l, 39] + g[l, 2, 2] * floats[l, 40]
                t0, t1, t2 = g[l, 0, 3], g[l, 1, 3], g[l, 2, 3]
                v0 = g[l, 0, 0] * floats[l, 41] + g[l, 0, 1] * floats[l, 42] + g[l, 0, 2] * floats[l, 43]
                v1 = g[l, 1, 0] * floats[l, 41] + g[l, 1, 1] * floats[l, 42] + g[l, 1, 2] * floats[l, 43]
                v2 = g[l, 2, 0] * floats[l, 41] + g[l, 2, 1] * floats[l, 42] + g[l, 2, 2] * floats[l, 43]
                x1[0, 0], x1[0, 1], x1[0, 2], x1[0, 3] = 0.0, -u2, u1, v0 + t1 * u2 - t2 * u1
                x1[1, 0], x1[1, 1], x1[1, 2], x1[1, 3] = u2, 0.0, -u0, v1 + t2 * u0 - t0 * u2
                x1[2, 0], x1[2, 1], x1[2, 2], x1[2, 3] = -u1, u0, 0.0, v2 + t0 * u1 - t1 * u0
                for r in range(3):
                    for cc in range(4):
                        x2[r, cc] = x1[r, 0] * x1[0, cc] + x1[r, 1] * x1[1, cc] + x1[r, 2] * x1[2, cc]
                # 3. α̂, β̂ of Δq̂ and E_k = α_k J^ + β_k J^²
                col = q_index[l]
                for j in range(1, n + 1):
                    delta[j] = dq[b, j - 1, col] * mult[l] / fact[j]
                s[0], c[0] = 0.0, 1.0
                for k in range(1, n + 1):
                    ss, sc = 0.0, 0.0
                    for j in range(1, k + 1):
                        ss += j * delta[j] * c[k - j]
                        sc += j * delta[j] * s[k - j]
                    s[k], c[k] = ss / k, -sc / k
                for k in range(1, n + 1):
                    ak = s[k] if k_l == 1 else delta[k]
                    bk = -c[k] if k_l == 1 else 0.0
                    for r in range(3):
                        for cc in range(4):
                            e[k, r, cc] = ak * x1[r, cc] + bk * x2[r, cc]
                # 4. ĥ_l = ĥ_p · E_l (truncated Cauchy product, zeroth coefficients I)
                for k in range(1, n + 1):
                    for r in range(3):
                        for cc in range(4):
                            acc = e[k, r, cc] + (h[p, k, r, cc] if l != 0 else 0.0)
                            if l != 0:
                                for i in range(1, k):
                                    acc += (h[p, i, r, 0] * e[k - i, 0, cc] + h[p, i, r, 1] * e[k - i, 1, cc]
                                            + h[p, i, r, 2] * e[k - i, 2, cc])
                            h[l, k, r, cc] = acc
            # 5. coefficient extraction, eq. (56)-(57)
            for k in range(1, n + 1):
                for r in range(3):
                    for cc in range(3):
                        phi[b, l, k - 1, r, cc] = fact[k] * h[l, k, r, cc]
                    a[b, l, k - 1, r] = fact[k] * h[l, k, r, 3]


if AVAILABLE:  # pragma: no cover - depends on the environment
    _compiled = numba.njit(cache=True, fastmath=False, nogil=True)(_kernel)
else:  # pragma: no cover
    _compiled = None


def pack(parent, kind, q_index, multiplier, offset, m_top, mk_top, mk2_top, w_axis, v_axis):
    """The kernel's constant arguments: an int array (L, 3) and a float array (L, 44)."""
    nl = len(parent)
    ints = np.ascontiguousarray(np.stack([parent, kind, q_index], axis=1).astype(np.int64))
    floats = np.ascontiguousarray(np.concatenate(
        [multiplier[:, None], offset[:, None], m_top.reshape(nl, 12), mk_top.reshape(nl, 12),
         mk2_top.reshape(nl, 12), w_axis, v_axis], axis=1).astype(np.float64))
    return ints, floats


def evaluate(model, q, dq, n):
    """Φ, a, pose for float q (B, dof) and dq (B, n, dof); same layout as the numpy paths."""
    batch, nl = q.shape[0], len(model.link_names)
    phi = np.empty((batch, nl, n, 3, 3))
    a = np.empty((batch, nl, n, 3))
    pose = np.empty((batch, nl, 4, 4))
    ints, floats = model._fast_args
    _compiled(np.ascontiguousarray(q), np.ascontiguousarray(dq), ints, floats, phi, a, pose)
    return phi, a, pose
