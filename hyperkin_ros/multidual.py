"""Truncated multidual numbers: polynomials in ε with ε^(n+1) = 0 (paper eq. 7–15).

A multidual quantity of order ``n`` is stored as a plain numpy array whose
*order axis* holds the ``n + 1`` coefficients ``x_0 .. x_n`` of
``x̂ = Σ_j x_j ε^j`` (eq. 8).  The order axis sits just before the element
axes, so

* a scalar multidual has shape ``(..., n+1)``,
* a 3-vector has shape ``(..., n+1, 3)``,
* a 4×4 matrix has shape ``(..., n+1, 4, 4)``,

and any leading axes are batch axes.  Functions take ``elem_ndim`` (0, 1 or 2)
to know where the order axis is.  Everything here is numpy only and works
with ``dtype=object`` arrays (e.g. sympy symbols), which is how the closed
forms of the paper are reproduced by the same code.

The differential transform (eq. 13–15) maps derivatives to coefficients:
``x_j = x^(j) / j!``; :func:`jet` builds it and :func:`derivatives` inverts it.
"""

from __future__ import annotations

from functools import lru_cache
from math import factorial

import numpy as np

__all__ = [
    "cauchy_indices",
    "coefficients",
    "derivatives",
    "exp_nilpotent",
    "jet",
    "matmul",
    "mul",
    "order_of",
    "power_series",
    "sin_cos",
    "sin_cos_nilpotent",
]


def order_of(x: np.ndarray, elem_ndim: int = 0) -> int:
    """The order ``n`` of a multidual array (its order axis holds n + 1 coefficients)."""
    return np.shape(x)[-1 - elem_ndim] - 1


@lru_cache(maxsize=None)
def cauchy_indices(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Index pairs of the truncated Cauchy product (eq. 12).

    Returns ``(i, k_minus_i, selector)``: every pair ``(i, j)`` with
    ``i + j <= n`` and a ``(n+1, npairs)`` 0/1 matrix that sums the pair
    products into coefficient ``k = i + j``.
    """
    pairs = [(i, k - i) for k in range(n + 1) for i in range(k + 1)]
    i = np.array([p[0] for p in pairs])
    j = np.array([p[1] for p in pairs])
    selector = np.zeros((n + 1, len(pairs)))
    selector[i + j, np.arange(len(pairs))] = 1.0
    for arr in (i, j, selector):
        arr.setflags(write=False)
    return i, j, selector


def _order_axis_first(x: np.ndarray, elem_ndim: int) -> np.ndarray:
    return np.moveaxis(x, -1 - elem_ndim, 0)


def _order_axis_back(x: np.ndarray, elem_ndim: int) -> np.ndarray:
    return np.moveaxis(x, 0, -1 - elem_ndim)


def mul(a: np.ndarray, b: np.ndarray, elem_ndim: int = 0) -> np.ndarray:
    """Element-wise multidual product ``â b̂`` (Cauchy product, truncated at ε^n).

    ``a`` and ``b`` have the same order; their element and batch axes broadcast
    like numpy's ``*``.  A scalar multidual times a vector or matrix is
    ``mul(a[..., None], b, 1)`` (insert the element axes into ``a``).
    """
    n = order_of(a, elem_ndim)
    if order_of(b, elem_ndim) != n:
        raise ValueError(f"multidual orders differ: {n} and {order_of(b, elem_ndim)}")
    i, j, selector = cauchy_indices(n)
    pa = _order_axis_first(np.asarray(a), elem_ndim)[i]
    pb = _order_axis_first(np.asarray(b), elem_ndim)[j]
    pairs = pa * pb  # (npairs, ...)
    out = np.tensordot(selector.astype(pairs.dtype), pairs, axes=(1, 0))
    return _order_axis_back(out, elem_ndim)


def matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Multidual matrix product ``Â B̂`` of arrays ``(..., n+1, r, m)`` and ``(..., n+1, m, c)``."""
    n = order_of(a, 2)
    if order_of(b, 2) != n:
        raise ValueError(f"multidual orders differ: {n} and {order_of(b, 2)}")
    i, j, selector = cauchy_indices(n)
    pairs = a[..., i, :, :] @ b[..., j, :, :]  # (..., npairs, r, c)
    shape = pairs.shape
    flat = pairs.reshape(shape[:-2] + (shape[-2] * shape[-1],))
    out = selector.astype(pairs.dtype) @ flat  # (..., n+1, r*c)
    return out.reshape(shape[:-3] + (n + 1,) + shape[-2:])


def jet(value, derivs, elem_ndim: int = 0) -> np.ndarray:
    """Differential transform ``x̌ = Σ_j ε^j x^(j) / j!`` (eq. 14).

    ``value`` has the element shape (``None`` or 0 for a pure nilpotent
    increment such as Δq̂ of eq. 46); ``derivs`` stacks x^(1) .. x^(n) on its
    order axis (same position as in the result, without the zeroth entry).
    """
    derivs = np.asarray(derivs)
    axis = derivs.ndim - 1 - elem_ndim
    n = derivs.shape[axis]
    scale = np.array([1.0 / factorial(j) for j in range(1, n + 1)])
    if derivs.dtype == object:
        scale = np.array([_rational(1, factorial(j)) for j in range(1, n + 1)], dtype=object)
    scale = scale.reshape((n,) + (1,) * elem_ndim)
    coefs = derivs * scale
    zeroth = (
        np.zeros_like(np.take(coefs, [0], axis=axis))
        if value is None
        else np.expand_dims(
            np.broadcast_to(np.asarray(value), np.take(coefs, 0, axis=axis).shape), axis
        )
    )
    return np.concatenate([zeroth.astype(coefs.dtype), coefs], axis=axis)


def coefficients(x: np.ndarray, elem_ndim: int = 0) -> np.ndarray:
    """The coefficients ``[ε^j] x̂`` (eq. 11), order axis moved first: shape ``(n+1, ...)``."""
    return _order_axis_first(np.asarray(x), elem_ndim)


def derivatives(x: np.ndarray, elem_ndim: int = 0) -> np.ndarray:
    """Derivatives ``x^(j) = j! [ε^j] x̂`` for j = 1..n (eq. 15), on the order axis."""
    x = np.asarray(x)
    n = order_of(x, elem_ndim)
    fact = [factorial(j) for j in range(1, n + 1)]
    scale = np.array(fact, dtype=object if x.dtype == object else float)
    scale = scale.reshape((n,) + (1,) * elem_ndim)
    return np.take(x, np.arange(1, n + 1), axis=x.ndim - 1 - elem_ndim) * scale


def power_series(x: np.ndarray, weights) -> np.ndarray:
    """``Σ_m w_m x̂^m`` for a *nilpotent* scalar multidual x̂ (x_0 = 0), m = 1..n.

    Exact: x̂^(n+1) = 0, so the series is finite.  ``weights`` has length ≥ n.
    """
    x = np.asarray(x)
    n = order_of(x)
    out = np.zeros_like(x)
    p = x
    for m in range(1, n + 1):
        out = out + weights[m - 1] * p
        if m < n:
            p = mul(p, x)
    return out


def _rational(p: int, q: int):
    try:
        import sympy

        return sympy.Rational(p, q)
    except ImportError:  # pragma: no cover - sympy is only needed for object arrays
        return p / q


def _series_weights(n: int, exact: bool):
    div = (lambda p, q: _rational(p, q)) if exact else (lambda p, q: p / q)
    sin_w = [div((-1) ** ((m - 1) // 2), factorial(m)) if m % 2 else 0 for m in range(1, n + 1)]
    vers_w = [0 if m % 2 else div(-((-1) ** (m // 2)), factorial(m)) for m in range(1, n + 1)]
    return sin_w, vers_w


def sin_cos_nilpotent(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(sin x̂, 1 − cos x̂)`` of a nilpotent scalar multidual (x_0 = 0), as exact finite series."""
    x = np.asarray(x)
    sin_w, vers_w = _series_weights(order_of(x), x.dtype == object)
    return power_series(x, sin_w), power_series(x, vers_w)


def _real_sin_cos(x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if x0.dtype == object:
        import sympy

        return np.frompyfunc(sympy.sin, 1, 1)(x0), np.frompyfunc(sympy.cos, 1, 1)(x0)
    return np.sin(x0), np.cos(x0)


def sin_cos(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(sin x̂, cos x̂)`` of any scalar multidual: sin(x + Δ) = sin x cos Δ + cos x sin Δ."""
    x = np.asarray(x)
    x0 = x[..., 0]
    delta = np.concatenate([np.zeros_like(x[..., :1]), x[..., 1:]], axis=-1)
    s_d, vers_d = sin_cos_nilpotent(delta)
    c_d = -vers_d
    c_d[..., 0] = c_d[..., 0] + 1
    s0, c0 = _real_sin_cos(x0)
    return s0[..., None] * c_d + c0[..., None] * s_d, c0[..., None] * c_d - s0[..., None] * s_d


def exp_nilpotent(x: np.ndarray) -> np.ndarray:
    """``exp(X̂) = Σ_{m=0}^{n} X̂^m / m!`` of a nilpotent multidual square matrix (X_0 = 0).

    ``x`` has shape ``(..., n+1, d, d)``.  X̂^(n+1) = 0, so the finite series is
    exact (no truncation error).  Used for the factors exp(J_k^ Δq̂_k) of eq. (48).
    """
    x = np.asarray(x)
    n = order_of(x, 2)
    d = x.shape[-1]
    exact = x.dtype == object
    out = np.zeros_like(x)
    out[..., 0, :, :] = np.eye(d, dtype=x.dtype)
    p = x
    for m in range(1, n + 1):
        w = _rational(1, factorial(m)) if exact else 1.0 / factorial(m)
        out = out + w * p
        if m < n:
            p = matmul(p, x)
    return out
