"""Compiled (numba) POE kernel behind :meth:`KinematicModel.motion_fields`.

Used when :mod:`hyperkin_ros._jit` says compiled code is on (numba importable, the environment
does not set ``HYPERKIN_FAST=0``).  It computes exactly what the numpy paths of
:mod:`hyperkin_ros.kinematics` compute, with the same formulation (test/test_core_paths.py
checks it against them to 1e-12), one sample at a time in compiled loops over the links in
topological order:

1. g_s = g_parent(s) · M_s (I + α K̂_s + β K̂_s²), α, β = sin θ, 1 − cos θ (revolute) or θ, 0;
2. the screw transported to the fixed frame, eq. (43)–(45): u = R w, u₀ = R v + t × u,
   J^ = [ũ | u₀], J^² = J^ J^ (top 3×4 rows; the bottom rows are zero);
3. α̂ = sin Δq̂, β̂ = 1 − cos Δq̂ (exact finite series, by the Taylor recurrences
   k s_k = Σ j δ_j c_{k−j}, k c_k = −Σ j δ_j s_{k−j}) with Δq̂ of eq. (46); α̂ = Δq̂ (prismatic);
   E = I + α̂ J^ + β̂ J^²;
4. ĥ_s = ĥ_parent(s) · E_s (eq. 48): C_k = A_k + E_k + Σ_{i=1}^{k−1} A_i E_{k−i} (O(n²));
5. Φ_j = j! [ε^j] Φ̂_s, a_j = j! [ε^j] â_s (eq. 56–57).

Two entry points with the same arguments ``(q, dq, ints, floats, phi, a, pose)`` (model
constants ``KinematicModel._fast_args``): :func:`batch_kernel` for q (B, dof), dq (B, n, dof), phi
(B, L, n, 3, 3), a (B, L, n, 3), pose (B, L, 4, 4), and :func:`single_kernel` for one sample
(no batch axis).  Both first check every input value is finite and the output shapes, and
return a status (:data:`OK`, :data:`NOT_FINITE`: nothing written, :data:`BAD_SHAPE`).
:func:`entry_points` gives the compiled functions for the exact argument types the model's
fast path passes, so that call skips numba's per-call type dispatch.
"""

from __future__ import annotations

import numpy as np

from ._jit import AVAILABLE, njit, numba

__all__ = ["AVAILABLE", "numba", "OK", "NOT_FINITE", "BAD_SHAPE", "batch_kernel",
           "single_kernel", "entry_points", "evaluate"]

OK, NOT_FINITE, BAD_SHAPE = 0, 1, 2


@njit
def _sample(q, dq, ints, floats, phi, a, pose, g, h, e, x1, x2, delta, s, c, fact, inv_fact, inv_k):
    """One sample: q (dof,), dq (n, dof) → phi (L, n, 3, 3), a (L, n, 3), pose (L, 4, 4).

    g, h, e, x1, x2, delta, s, c: scratch; fact[j] = j!, inv_fact[j] = 1/j!, inv_k[k] = 1/k.
    floats[l]: multiplier, offset, M (3×4 at 2), MK̂ (at 14), MK̂² (at 26), w (at 38), v (at 41);
    ints[l]: parent, kind (0 fixed, 1 revolute, 2 prismatic), column of q.
    """
    nl, n = ints.shape[0], dq.shape[0]
    for l in range(nl):
        p, k_l, col = ints[l, 0], ints[l, 1], ints[l, 2]
        mult = floats[l, 0]
        theta = q[col] * mult + floats[l, 1] if k_l != 0 else 0.0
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
                for cc in range(3):
                    g[l, r, cc] = g[p, r, 0] * x1[0, cc] + g[p, r, 1] * x1[1, cc] + g[p, r, 2] * x1[2, cc]
                g[l, r, 3] = g[p, r, 0] * x1[0, 3] + g[p, r, 1] * x1[1, 3] + g[p, r, 2] * x1[2, 3] + g[p, r, 3]
        for r in range(3):
            for cc in range(4):
                pose[l, r, cc] = g[l, r, cc]
        pose[l, 3, 0] = 0.0
        pose[l, 3, 1] = 0.0
        pose[l, 3, 2] = 0.0
        pose[l, 3, 3] = 1.0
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
            for j in range(1, n + 1):
                delta[j] = dq[j - 1, col] * mult * inv_fact[j]
            s[0], c[0] = 0.0, 1.0
            for k in range(1, n + 1):
                ss, sc = 0.0, 0.0
                for j in range(1, k + 1):
                    ss += j * delta[j] * c[k - j]
                    sc += j * delta[j] * s[k - j]
                s[k], c[k] = ss * inv_k[k], -sc * inv_k[k]
            for k in range(1, n + 1):
                ak = s[k] if k_l == 1 else delta[k]
                bk = -c[k] if k_l == 1 else 0.0
                for r in range(3):
                    for cc in range(4):
                        e[k, r, cc] = ak * x1[r, cc] + bk * x2[r, cc]
            # 4. ĥ_l = ĥ_p · E_l (truncated Cauchy product, zeroth coefficients I)
            if l == 0:
                for k in range(1, n + 1):
                    for r in range(3):
                        for cc in range(4):
                            h[l, k, r, cc] = e[k, r, cc]
            else:
                for k in range(1, n + 1):
                    for r in range(3):
                        for cc in range(4):
                            acc = e[k, r, cc] + h[p, k, r, cc]
                            for i in range(1, k):
                                acc += (h[p, i, r, 0] * e[k - i, 0, cc] + h[p, i, r, 1] * e[k - i, 1, cc]
                                        + h[p, i, r, 2] * e[k - i, 2, cc])
                            h[l, k, r, cc] = acc
        # 5. coefficient extraction, eq. (56)-(57)
        for k in range(1, n + 1):
            fk = fact[k]
            for r in range(3):
                for cc in range(3):
                    phi[l, k - 1, r, cc] = fk * h[l, k, r, cc]
                a[l, k - 1, r] = fk * h[l, k, r, 3]


@njit
def _all_finite(x):
    for v in x.reshape(x.size):
        if not np.isfinite(v):
            return False
    return True


@njit
def _scratch(nl, n):
    """Scratch arrays of :func:`_sample` and the factorial tables for order n (one allocation)."""
    w = n + 1
    sizes = (nl * 12, nl * w * 12, w * 12, 12, 12, w, w, w, w, w, w)
    total = 0
    for size in sizes:
        total += size
    buf = np.zeros(total)
    at = np.zeros(len(sizes) + 1, dtype=np.int64)
    for i in range(len(sizes)):
        at[i + 1] = at[i] + sizes[i]
    g = buf[at[0]:at[1]].reshape((nl, 3, 4))
    h = buf[at[1]:at[2]].reshape((nl, w, 3, 4))
    e = buf[at[2]:at[3]].reshape((w, 3, 4))
    x1 = buf[at[3]:at[4]].reshape((3, 4))
    x2 = buf[at[4]:at[5]].reshape((3, 4))
    delta, s, c = buf[at[5]:at[6]], buf[at[6]:at[7]], buf[at[7]:at[8]]
    fact, inv_fact, inv_k = buf[at[8]:at[9]], buf[at[9]:at[10]], buf[at[10]:at[11]]
    fact[0] = inv_fact[0] = inv_k[0] = 1.0
    for j in range(1, w):
        fact[j] = fact[j - 1] * j
        inv_fact[j] = 1.0 / fact[j]
        inv_k[j] = 1.0 / j
    return g, h, e, x1, x2, delta, s, c, fact, inv_fact, inv_k


@njit
def batch_kernel(q, dq, ints, floats, phi, a, pose):
    """Fields of a batch (shapes in the module docstring); returns OK, NOT_FINITE or BAD_SHAPE."""
    batch, nl, n = q.shape[0], ints.shape[0], dq.shape[1]
    if (dq.shape[0] != batch or dq.shape[2] != q.shape[1] or phi.shape != (batch, nl, n, 3, 3)
            or a.shape != (batch, nl, n, 3) or pose.shape != (batch, nl, 4, 4)):
        return BAD_SHAPE
    if not (_all_finite(q) and _all_finite(dq)):
        return NOT_FINITE
    g, h, e, x1, x2, delta, s, c, fact, inv_fact, inv_k = _scratch(nl, n)
    for b in range(batch):
        _sample(q[b], dq[b], ints, floats, phi[b], a[b], pose[b], g, h, e, x1, x2, delta, s, c, fact, inv_fact, inv_k)
    return OK


@njit
def single_kernel(q, dq, ints, floats, phi, a, pose):
    """Fields of one sample: q (dof,), dq (n, dof), phi (L, n, 3, 3), a (L, n, 3), pose (L, 4, 4)."""
    nl, n = ints.shape[0], dq.shape[0]
    if (dq.shape[1] != q.shape[0] or phi.shape != (nl, n, 3, 3) or a.shape != (nl, n, 3)
            or pose.shape != (nl, 4, 4)):
        return BAD_SHAPE
    if not (_all_finite(q) and _all_finite(dq)):
        return NOT_FINITE
    g, h, e, x1, x2, delta, s, c, fact, inv_fact, inv_k = _scratch(nl, n)
    _sample(q, dq, ints, floats, phi, a, pose, g, h, e, x1, x2, delta, s, c, fact, inv_fact, inv_k)
    return OK


def entry_points():
    """(single, batch): the compiled kernels for C-contiguous, aligned, writeable float64 inputs
    and outputs and int64 ``ints`` — called directly they skip numba's type dispatch, so the
    caller must pass exactly those types (anything else: call the kernels themselves)."""
    f8, i8 = numba.float64, numba.int64

    def arr(dtype, ndim):
        return numba.types.Array(dtype, ndim, "C")

    single = single_kernel.compile((arr(f8, 1), arr(f8, 2), arr(i8, 2), arr(f8, 2), arr(f8, 4), arr(f8, 3),
                                    arr(f8, 3)))
    batch = batch_kernel.compile((arr(f8, 2), arr(f8, 3), arr(i8, 2), arr(f8, 2), arr(f8, 5), arr(f8, 4),
                                  arr(f8, 4)))
    return single, batch


def evaluate(model, q, dq, n):
    """Φ, a, pose for finite float q (B, dof) and dq (B, n, dof); the numpy paths' layout."""
    batch, nl = q.shape[0], len(model.link_names)
    phi = np.empty((batch, nl, n, 3, 3))
    a = np.empty((batch, nl, n, 3))
    pose = np.empty((batch, nl, 4, 4))
    ints, floats = model._fast_args
    status = batch_kernel(np.ascontiguousarray(q, dtype=np.float64), np.ascontiguousarray(dq, dtype=np.float64),
                          ints, floats, phi, a, pose)
    if status != OK:
        raise ValueError("non-finite input" if status == NOT_FINITE else "inconsistent shapes")
    return phi, a, pose
