"""1σ of the links' jerk bounds from the 1σ of the joint derivatives (numpy only).

:func:`max_jerk_sigma` is the reference (and test oracle) of the pipeline's compiled
``max_jerk_sigma`` (``hyperkin_ros._sigma_kernel``): the same linearisation, by differences of
batched ``motion_fields`` (43 per sample for 7 joints; slow, ~0.4 ms per sample)."""

from __future__ import annotations

import numpy as np

__all__ = ["max_jerk_sigma"]


def max_jerk_sigma(model, q, derivs, sigma, outputs, links) -> np.ndarray:
    """1σ of each link's ``max_jerk`` (B, S) m/s³ from the derivatives' 1σ ``sigma`` (B, n, dof)
    (n ≥ 3; joints and orders taken independent), by linearisation at the bound's point r*:
    d max_jerk = u·d(a_3 + Φ_3 r*) (u the jerk's direction at r*; the envelope theorem where the
    maximum is unique).  The jerk at a point is affine in q̈ and q⃛ (one-sided differences of
    unit steps are exact) and a cubic polynomial in each q̇_k (the four-point central difference
    (8 (f(h) − f(−h)) − (f(2h) − f(−2h))) / 12h is exact for it; h = 0.01 (1 + |q̇_k|)), so
    only rounding separates it from the derivative.  ``outputs``: the pipeline's LinkOutputs of
    (q, derivs); ``links``: their model indices."""
    q = np.asarray(q, float)
    d = np.asarray(derivs, float)
    b, n, dof = d.shape
    r = outputs.jerk_point  # (B, S, 3)
    steps = [(j, k) for j in range(1, 3) for k in range(dof)]  # q̈, q⃛: unit steps
    hv = 0.01 * (1.0 + np.abs(d[:, 0]))  # (B, dof)
    taps = (1.0, -1.0, 2.0, -2.0)  # q̇_k ± h, ± 2h
    npert = 1 + len(steps) + len(taps) * dof
    pert = np.repeat(d[:, None], npert, axis=1)  # (B, P, n, dof)
    for i, (j, k) in enumerate(steps):
        pert[:, 1 + i, j, k] += 1.0
    base = 1 + len(steps)
    for t, f in enumerate(taps):
        for k in range(dof):
            pert[:, base + t * dof + k, 0, k] += f * hv[:, k]
    fl = model.motion_fields(np.repeat(q, npert, axis=0), pert.reshape(-1, n, dof))
    phi = fl.phi[:, links, 2].reshape(b, npert, len(links), 3, 3)
    a = fl.a[:, links, 2].reshape(b, npert, len(links), 3)
    jerk = a + np.einsum("bpsxy,bsy->bpsx", phi, r)  # (B, P, S, 3)
    u = jerk[:, 0] / np.maximum(np.linalg.norm(jerk[:, 0], axis=-1, keepdims=True), 1e-300)
    var = np.zeros((b, len(links)))
    for i, (j, k) in enumerate(steps):
        g = np.sum(u * (jerk[:, 1 + i] - jerk[:, 0]), axis=-1)  # (B, S)
        var += (g * sigma[:, j, k][:, None]) ** 2
    for k in range(dof):
        jp, jm, jp2, jm2 = (jerk[:, base + t * dof + k] for t in range(len(taps)))
        dj = (8.0 * (jp - jm) - (jp2 - jm2)) / (12.0 * hv[:, k])[:, None, None]
        g = np.sum(u * dj, axis=-1)
        var += (g * sigma[:, 0, k][:, None]) ** 2
    return np.sqrt(var)
