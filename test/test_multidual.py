"""Multidual algebra (eq. 7–15): products, exact nilpotent exponentials, object dtype."""

from math import factorial

import numpy as np
import pytest
import sympy as sp

from hyperkin_ros import multidual as md

rng = np.random.default_rng(7)


def poly_mul(a, b, n):
    """Reference truncated product by numpy polynomial multiplication."""
    full = np.convolve(a, b)
    return full[: n + 1]


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8])
def test_scalar_product_is_truncated_convolution(n):
    a, b = rng.normal(size=(2, n + 1))
    np.testing.assert_allclose(md.mul(a, b), poly_mul(a, b, n), rtol=0, atol=1e-14)


def test_product_with_batch_and_element_axes():
    n = 4
    a = rng.normal(size=(5, n + 1, 3))
    b = rng.normal(size=(5, n + 1, 3))
    got = md.mul(a, b, elem_ndim=1)
    for s in range(5):
        for e in range(3):
            np.testing.assert_allclose(
                got[s, :, e], poly_mul(a[s, :, e], b[s, :, e], n), atol=1e-14
            )


def test_matrix_product_matches_coefficientwise_definition():
    n = 3
    a = rng.normal(size=(2, n + 1, 4, 4))
    b = rng.normal(size=(2, n + 1, 4, 4))
    got = md.matmul(a, b)
    for k in range(n + 1):
        want = sum(a[:, i] @ b[:, k - i] for i in range(k + 1))
        np.testing.assert_allclose(got[:, k], want, atol=1e-13)


def test_epsilon_is_nilpotent_of_index_n_plus_one():
    n = 4
    eps = np.zeros(n + 1)
    eps[1] = 1.0
    p = eps
    for m in range(2, n + 2):
        p = md.mul(p, eps)
        expected = np.zeros(n + 1)
        if m <= n:
            expected[m] = 1.0
        np.testing.assert_array_equal(p, expected)  # ε^(n+1) = 0 exactly (eq. 12)


@pytest.mark.parametrize("n", [1, 3, 6])
def test_jet_and_derivatives_invert_each_other(n):
    derivs = rng.normal(size=(n, 3))
    x = md.jet(rng.normal(size=3), derivs, elem_ndim=1)
    for j in range(1, n + 1):
        np.testing.assert_allclose(x[j], derivs[j - 1] / factorial(j))  # eq. (14)
    np.testing.assert_allclose(md.derivatives(x, elem_ndim=1), derivs, rtol=1e-15)  # eq. (15)


@pytest.mark.parametrize("n", [2, 4, 7])
def test_sin_cos_match_taylor_of_composite(n):
    """sin(x(t)) for x(t) = x0 + Σ x_j t^j: coefficients by mpmath Taylor expansion."""
    import mpmath as mp

    mp.mp.dps = 40
    coef = rng.normal(size=n + 1)
    s, c = md.sin_cos(coef)
    x_of_t = lambda t: sum(mp.mpf(coef[j]) * t**j for j in range(n + 1))  # noqa: E731
    want_s = mp.taylor(lambda t: mp.sin(x_of_t(t)), 0, n)
    want_c = mp.taylor(lambda t: mp.cos(x_of_t(t)), 0, n)
    np.testing.assert_allclose(s, np.array(want_s, dtype=float), atol=1e-13)
    np.testing.assert_allclose(c, np.array(want_c, dtype=float), atol=1e-13)


def test_exp_nilpotent_is_exact_and_equals_rodrigues_form():
    """exp(J^ Δ̂) as the finite series equals I + sin Δ̂ J^ + (1 − cos Δ̂) J^² (unit screw,
    pitch 0)."""
    n = 5
    w = rng.normal(size=3)
    w /= np.linalg.norm(w)
    p = rng.normal(size=3)
    j_hat = np.zeros((4, 4))
    j_hat[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    j_hat[:3, 3] = np.cross(p, w)
    delta = np.r_[0.0, rng.normal(size=n)]
    x = delta[:, None, None] * j_hat
    series = md.exp_nilpotent(x)
    sin_d, vers_d = md.sin_cos_nilpotent(delta)
    closed = sin_d[:, None, None] * j_hat + vers_d[:, None, None] * (j_hat @ j_hat)
    closed[0] += np.eye(4)
    np.testing.assert_allclose(series, closed, atol=1e-13)
    # exp(X) exp(−X) = I exactly in the truncated algebra
    ident = md.matmul(series, md.exp_nilpotent(-x))
    np.testing.assert_allclose(ident[0], np.eye(4), atol=1e-14)
    np.testing.assert_allclose(ident[1:], 0, atol=1e-13)


def test_object_dtype_gives_exact_symbolic_results():
    n = 3
    d1, d2, d3 = sp.symbols("d1 d2 d3")
    delta = np.array([0, d1, d2 / 2, d3 / 6], dtype=object)
    s, vers = md.sin_cos_nilpotent(delta)
    assert sp.simplify(s[3] - (d3 / 6 - d1**3 / 6)) == 0
    assert sp.simplify(vers[2] - d1**2 / 2) == 0
    assert sp.simplify(vers[3] - d1 * d2 / 2) == 0
    a = np.array([sp.Symbol("a0"), sp.Symbol("a1"), 0, 0], dtype=object)
    sq = md.mul(a, a)
    assert sp.expand(sq[1] - 2 * sp.Symbol("a0") * sp.Symbol("a1")) == 0
    assert md.order_of(sq) == n


def test_mismatched_orders_are_refused():
    with pytest.raises(ValueError, match="orders differ"):
        md.mul(np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match="orders differ"):
        md.matmul(np.zeros((3, 4, 4)), np.zeros((4, 4, 4)))
