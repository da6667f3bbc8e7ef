"""Compiled (numba) POE kernel behind :meth:`KinematicModel.motion_fields`.

Used when :mod:`hyperkin_ros._jit` says compiled code is on (numba importable, the environment
does not set ``HYPERKIN_FAST=0``).  It computes exactly what the numpy paths of
:mod:`hyperkin_ros.kinematics` compute, with the same formulation (test/test_core_paths.py
checks it against them to 1e-12), one sample at a time in compiled loops over the links in
topological order:

1. g_s = g_parent(s) · M_s (I + α K̂_s + β K̂_s²), α, β = sin θ, 1 − cos θ (revolute) or θ, 0;
2. the screw transported to the fixed frame, eq. (43)–(45): u = R w, u₀ = R v + t × u,
   J^ = [ũ | u₀], J^² = J^ J^ = [ũ² | ũ u₀] with ũ² = u uᵀ − |u|² I (top 3×4 rows; the
   bottom rows are zero);
3. α̂ = sin Δq̂, β̂ = 1 − cos Δq̂ (exact finite series, by the Taylor recurrences
   k s_k = Σ j δ_j c_{k−j}, k c_k = −Σ j δ_j s_{k−j}) with Δq̂ of eq. (46); α̂ = Δq̂ (prismatic);
   E = I + α̂ J^ + β̂ J^²;
4. ĥ_s = ĥ_parent(s) · E_s (eq. 48): C_k = A_k + E_k + Σ_{i=1}^{k−1} A_i E_{k−i} (O(n²));
5. Φ_j = j! [ε^j] Φ̂_s, a_j = j! [ε^j] â_s (eq. 56–57).

Two entry points with the same arguments ``(q, dq, ints, floats, phi, a, pose)`` (model
constants ``KinematicModel._kernel_args``): :func:`batch_kernel` for q (B, dof), dq (B, n,
dof), phi (B, L, n, 3, 3), a (B, L, n, 3), pose (B, L, 4, 4), and :func:`single_kernel` for
one sample (no batch axis).  Both first check every input value is finite and the output
shapes, and return a status (:data:`OK`, :data:`NOT_FINITE`: nothing written,
:data:`BAD_SHAPE`).
:func:`entry_points` gives the compiled functions for the exact argument types the model's
fast path passes, so that call skips numba's per-call type dispatch.
"""

from __future__ import annotations

import numpy as np

from ._jit import AVAILABLE, njit, numba

__all__ = [
    "AVAILABLE",
    "numba",
    "OK",
    "NOT_FINITE",
    "BAD_SHAPE",
    "batch_kernel",
    "single_kernel",
    "entry_points",
    "evaluate",
]

OK, NOT_FINITE, BAD_SHAPE = 0, 1, 2


def _njit_fma(fn):
    """``njit`` with one fast-math flag, ``contract``: a·b + c may be one fused multiply-add
    (one rounding instead of two; no reassociation, no NaN/inf or sign-of-zero assumptions, so
    the finite checks stay exact).  Measured on the batch: 2.98 → 2.15 µs per sample (iiwa,
    n = 3, B = 2000, median of 25 interleaved rounds); the fields move by ~1e-14, far inside
    the 1e-12 agreement with the numpy paths that test/test_core_paths.py checks."""
    if not AVAILABLE:
        return fn
    return numba.njit(cache=True, nogil=True, fastmath={"contract"})(fn)


@_njit_fma
def _fields(q, dq, ints, floats, phi, a, pose):
    """The batch (inputs checked): q (B, dof), dq (B, n, dof) → phi, a, pose (module docstring).

    floats[l]: multiplier, offset, M (3×4 row-major at 2), MK̂ (at 14), MK̂² (at 26), w (at 38),
    v (at 41); ints[l]: parent, kind (0 fixed, 1 revolute, 2 prismatic), column of q.  The 3×4
    blocks (top rows of 4×4 matrices whose bottom rows are [0 0 0 1] for g and zero for the
    coefficients j ≥ 1) are kept as 12 values, row-major.  One loop nest in one function
    (longer than the usual ~60 lines): a compiled call per sample, with its array views, was
    measured 20 % slower on the batch.
    """
    batch, nl, n = q.shape[0], ints.shape[0], dq.shape[1]
    w = n + 1
    phi_rows = phi.reshape((batch * nl * n, 9))  # views: flat rows, fewer index products
    a_rows = a.reshape((batch * nl * n, 3))
    pose_rows = pose.reshape((batch * nl, 16))
    # every entry written before it is read
    buf = np.empty(nl * 12 + nl * w * 12 + w * 12 + 24 + 6 * w)
    g = buf[: nl * 12].reshape((nl, 12))  # pose of each link (top 3×4)
    at = nl * 12
    h = buf[at : at + nl * w * 12].reshape((nl, w, 12))  # ĥ_l coefficients 1..n (0 unused: I)
    at += nl * w * 12
    e = buf[at : at + w * 12].reshape((w, 12))  # E_l coefficients 1..n
    at += w * 12
    x1, x2 = buf[at : at + 12], buf[at + 12 : at + 24]  # local factor, then J^; J^²
    at += 24
    delta, sn, cs = buf[at : at + w], buf[at + w : at + 2 * w], buf[at + 2 * w : at + 3 * w]
    fact, inv_fact, inv_k = (
        buf[at + 3 * w : at + 4 * w],
        buf[at + 4 * w : at + 5 * w],
        buf[at + 5 * w : at + 6 * w],
    )
    fact[0] = inv_fact[0] = inv_k[0] = 1.0
    for j in range(1, w):
        fact[j] = fact[j - 1] * j
        inv_fact[j] = 1.0 / fact[j]
        inv_k[j] = 1.0 / j
    for b in range(batch):
        for l in range(nl):
            p, k_l, col = ints[l, 0], ints[l, 1], ints[l, 2]
            mult = floats[l, 0]
            theta = q[b, col] * mult + floats[l, 1] if k_l != 0 else 0.0
            if k_l == 1:
                al, be = np.sin(theta), 1.0 - np.cos(theta)
            elif k_l == 2:
                al, be = theta, 0.0
            else:
                al, be = 0.0, 0.0
            # 1. local factor A_l = M + α MK̂ + β MK̂², g_l = g_p · A_l (the root's g is A_0)
            for i in range(12):
                x1[i] = floats[l, 2 + i] + al * floats[l, 14 + i] + be * floats[l, 26 + i]
            if l == 0:
                for i in range(12):
                    g[0, i] = x1[i]
            else:
                for r in range(3):
                    g0, g1, g2 = g[p, 4 * r], g[p, 4 * r + 1], g[p, 4 * r + 2]
                    for cc in range(4):
                        g[l, 4 * r + cc] = g0 * x1[cc] + g1 * x1[4 + cc] + g2 * x1[8 + cc]
                    g[l, 4 * r + 3] += g[p, 4 * r + 3]
            row = b * nl + l
            for i in range(12):
                pose_rows[row, i] = g[l, i]
            pose_rows[row, 12] = 0.0
            pose_rows[row, 13] = 0.0
            pose_rows[row, 14] = 0.0
            pose_rows[row, 15] = 1.0
            if k_l == 0:  # fixed: E = I, ĥ_l = ĥ_p (the root: ĥ = I)
                for k in range(1, w):
                    for i in range(12):
                        h[l, k, i] = h[p, k, i] if l != 0 else 0.0
            else:
                # 2. transported screw J = (u, u₀): u = R w, u₀ = R v + t × u; J^ = [ũ | u₀], J^²
                w0, w1, w2 = floats[l, 38], floats[l, 39], floats[l, 40]
                v0, v1, v2 = floats[l, 41], floats[l, 42], floats[l, 43]
                u0 = g[l, 0] * w0 + g[l, 1] * w1 + g[l, 2] * w2
                u1 = g[l, 4] * w0 + g[l, 5] * w1 + g[l, 6] * w2
                u2 = g[l, 8] * w0 + g[l, 9] * w1 + g[l, 10] * w2
                t0, t1, t2 = g[l, 3], g[l, 7], g[l, 11]
                rv0 = g[l, 0] * v0 + g[l, 1] * v1 + g[l, 2] * v2
                rv1 = g[l, 4] * v0 + g[l, 5] * v1 + g[l, 6] * v2
                rv2 = g[l, 8] * v0 + g[l, 9] * v1 + g[l, 10] * v2
                x1[0], x1[1], x1[2], x1[3] = 0.0, -u2, u1, rv0 + t1 * u2 - t2 * u1
                x1[4], x1[5], x1[6], x1[7] = u2, 0.0, -u0, rv1 + t2 * u0 - t0 * u2
                x1[8], x1[9], x1[10], x1[11] = -u1, u0, 0.0, rv2 + t0 * u1 - t1 * u0
                # J^² = [ũ² | ũ u₀] with ũ² = u uᵀ − |u|² I (the bottom row of J^ is zero)
                uu = u0 * u0 + u1 * u1 + u2 * u2
                o0, o1, o2 = x1[3], x1[7], x1[11]
                x2[0], x2[1], x2[2], x2[3] = u0 * u0 - uu, u0 * u1, u0 * u2, u1 * o2 - u2 * o1
                x2[4], x2[5], x2[6], x2[7] = u1 * u0, u1 * u1 - uu, u1 * u2, u2 * o0 - u0 * o2
                x2[8], x2[9], x2[10], x2[11] = u2 * u0, u2 * u1, u2 * u2 - uu, u0 * o1 - u1 * o0
                # 3. α̂, β̂ of Δq̂ (eq. 46) and E_k = α_k J^ + β_k J^²
                for j in range(1, w):
                    delta[j] = dq[b, j - 1, col] * mult * inv_fact[j]
                sn[0], cs[0] = 0.0, 1.0
                for k in range(1, w):
                    ss, sc = 0.0, 0.0
                    for j in range(1, k + 1):
                        ss += j * delta[j] * cs[k - j]
                        sc += j * delta[j] * sn[k - j]
                    sn[k], cs[k] = ss * inv_k[k], -sc * inv_k[k]
                for k in range(1, w):
                    ak = sn[k] if k_l == 1 else delta[k]
                    bk = -cs[k] if k_l == 1 else 0.0
                    for i in range(12):
                        e[k, i] = ak * x1[i] + bk * x2[i]
                # 4. ĥ_l = ĥ_p · E_l (truncated Cauchy product, zeroth coefficients I)
                if l == 0:
                    for k in range(1, w):
                        for i in range(12):
                            h[0, k, i] = e[k, i]
                else:
                    for k in range(1, w):
                        for i in range(12):
                            h[l, k, i] = e[k, i] + h[p, k, i]
                        for m in range(1, k):
                            for r in range(3):
                                h0, h1, h2 = h[p, m, 4 * r], h[p, m, 4 * r + 1], h[p, m, 4 * r + 2]
                                for cc in range(4):
                                    h[l, k, 4 * r + cc] += (
                                        h0 * e[k - m, cc]
                                        + h1 * e[k - m, 4 + cc]
                                        + h2 * e[k - m, 8 + cc]
                                    )
            # 5. coefficient extraction, eq. (56)-(57)
            for k in range(1, w):
                fk = fact[k]
                out = row * n + k - 1
                for r in range(3):
                    for cc in range(3):
                        phi_rows[out, 3 * r + cc] = fk * h[l, k, 4 * r + cc]
                    a_rows[out, r] = fk * h[l, k, 4 * r + 3]


@njit
def _all_finite(x):
    for v in x.reshape(x.size):
        if not np.isfinite(v):
            return False
    return True


@njit
def batch_kernel(q, dq, ints, floats, phi, a, pose):
    """Fields of a batch (shapes in the module docstring); returns OK, NOT_FINITE or BAD_SHAPE."""
    batch, nl, n = q.shape[0], ints.shape[0], dq.shape[1]
    if (
        dq.shape[0] != batch
        or dq.shape[2] != q.shape[1]
        or phi.shape != (batch, nl, n, 3, 3)
        or a.shape != (batch, nl, n, 3)
        or pose.shape != (batch, nl, 4, 4)
    ):
        return BAD_SHAPE
    if not (_all_finite(q) and _all_finite(dq)):
        return NOT_FINITE
    _fields(q, dq, ints, floats, phi, a, pose)
    return OK


@njit
def single_kernel(q, dq, ints, floats, phi, a, pose):
    """Fields of one sample: q (dof,), dq (n, dof), phi (L, n, 3, 3), a (L, n, 3),
    pose (L, 4, 4)."""
    nl, n, dof = ints.shape[0], dq.shape[0], q.shape[0]
    if (
        dq.shape[1] != dof
        or phi.shape != (nl, n, 3, 3)
        or a.shape != (nl, n, 3)
        or pose.shape != (nl, 4, 4)
    ):
        return BAD_SHAPE
    if not (_all_finite(q) and _all_finite(dq)):
        return NOT_FINITE
    _fields(
        q.reshape((1, dof)),
        dq.reshape((1, n, dof)),
        ints,
        floats,
        phi.reshape((1, nl, n, 3, 3)),
        a.reshape((1, nl, n, 3)),
        pose.reshape((1, nl, 4, 4)),
    )
    return OK


def entry_points():
    """(single, batch): the compiled kernels for C-contiguous, aligned, writeable float64 inputs
    and outputs and int64 ``ints`` — called directly they skip numba's type dispatch, so the
    caller must pass exactly those types (anything else: call the kernels themselves)."""
    f8, i8 = numba.float64, numba.int64

    def arr(dtype, ndim):
        return numba.types.Array(dtype, ndim, "C")

    single = single_kernel.compile(
        (arr(f8, 1), arr(f8, 2), arr(i8, 2), arr(f8, 2), arr(f8, 4), arr(f8, 3), arr(f8, 3))
    )
    batch = batch_kernel.compile(
        (arr(f8, 2), arr(f8, 3), arr(i8, 2), arr(f8, 2), arr(f8, 5), arr(f8, 4), arr(f8, 4))
    )
    return single, batch


def evaluate(model, q, dq, n):
    """Φ, a, pose for finite float q (B, dof) and dq (B, n, dof); the numpy paths' layout."""
    batch, nl = q.shape[0], len(model.link_names)
    phi = np.empty((batch, nl, n, 3, 3))
    a = np.empty((batch, nl, n, 3))
    pose = np.empty((batch, nl, 4, 4))
    ints, floats = model._kernel_args
    status = batch_kernel(
        np.ascontiguousarray(q, dtype=np.float64),
        np.ascontiguousarray(dq, dtype=np.float64),
        ints,
        floats,
        phi,
        a,
        pose,
    )
    if status != OK:
        raise ValueError("non-finite input" if status == NOT_FINITE else "inconsistent shapes")
    return phi, a, pose
