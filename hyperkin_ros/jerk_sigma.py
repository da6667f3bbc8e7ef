"""1σ of the links' jerk bounds from the 1σ of the joint derivatives (numpy only)."""

from __future__ import annotations

import numpy as np

__all__ = ["max_jerk_sigma"]


def max_jerk_sigma(model, q, derivs, sigma, outputs, links) -> np.ndarray:
    """1σ of each link's ``max_jerk`` (B, S) m/s³ from the derivatives' 1σ ``sigma`` (B, n, dof)
    (n ≥ 3; joints and orders taken independent), by linearisation at the bound's point r*:
    d max_jerk = u·d(a_3 + Φ_3 r*) (u the jerk's direction at r*; the envelope theorem where the
    maximum is unique).  The jerk at a point is linear in q̈ and q⃛ (one-sided differences of
    unit steps are exact) and cubic in q̇ (central differences, step 1e-6 (1 + |q̇|)).
    ``outputs``: the pipeline's LinkOutputs of (q, derivs); ``links``: their model indices."""
    q = np.asarray(q, float)
    d = np.asarray(derivs, float)
    b, n, dof = d.shape
    r = outputs.jerk_point  # (B, S, 3)
    steps = [(j, k) for j in range(3) for k in range(dof)]
    pert = np.repeat(d[:, None], 1 + len(steps) + dof, axis=1)  # (B, P, n, dof)
    hv = 1e-6 * (1.0 + np.abs(d[:, 0]))  # (B, dof)
    for i, (j, k) in enumerate(steps):
        pert[:, 1 + i, j, k] += hv[:, k] if j == 0 else 1.0
    for k in range(dof):
        pert[:, 1 + len(steps) + k, 0, k] -= hv[:, k]
    f = model.motion_fields(np.repeat(q, pert.shape[1], axis=0), pert.reshape(-1, n, dof))
    phi = f.phi[:, links, 2].reshape(b, pert.shape[1], len(links), 3, 3)
    a = f.a[:, links, 2].reshape(b, pert.shape[1], len(links), 3)
    jerk = a + np.einsum("bpsxy,bsy->bpsx", phi, r)  # (B, P, S, 3)
    u = jerk[:, 0] / np.maximum(np.linalg.norm(jerk[:, 0], axis=-1, keepdims=True), 1e-300)
    var = np.zeros((b, len(links)))
    for i, (j, k) in enumerate(steps):
        if j == 0:
            dj = (jerk[:, 1 + i] - jerk[:, 1 + len(steps) + k]) / (2 * hv[:, k])[:, None, None]
        else:
            dj = jerk[:, 1 + i] - jerk[:, 0]
        g = np.sum(u * dj, axis=-1)  # (B, S)
        var += (g * sigma[:, j, k][:, None]) ** 2
    return np.sqrt(var)
