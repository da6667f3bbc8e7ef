"""CausalPolyEstimator / centered_derivatives: exact for polynomials, gaps, refusals."""

from math import factorial

import numpy as np
import pytest

from hyperkin_ros.estimator import CausalPolyEstimator, centered_derivatives, min_samples

T0 = 1_700_000_000 * 10**9  # realistic epoch stamps (ns)


def poly(coef, t, k=0):
    """k-th derivative at t (s) of sum_j coef[j] t^j (coef (d+1, dof))."""
    out = np.zeros(coef.shape[1])
    for j in range(k, coef.shape[0]):
        out += coef[j] * t ** (j - k) * factorial(j) / factorial(j - k)
    return out


def irregular_stamps(rng, n, lo=0.4e-3, hi=1.6e-3):
    return T0 + np.cumsum(rng.integers(int(lo * 1e9), int(hi * 1e9), size=n))


@pytest.mark.parametrize(
    "degree,order,with_v",
    [
        (1, 1, False),
        (2, 2, False),
        (3, 3, False),
        (3, 3, True),
        (4, 4, False),
        (5, 5, True),
        (3, 5, False),
    ],
)
def test_causal_exact_for_polynomials(degree, order, with_v):
    rng = np.random.default_rng(degree * 10 + order)
    dof = 7
    # the trajectory has degree <= the estimator's degree: the fit must be exact (rounding only)
    coef = rng.normal(size=(degree + 1, dof)) * 0.5
    est = CausalPolyEstimator(dof, order, window=12 if degree <= 3 else 30, degree=degree)
    stamps = irregular_stamps(rng, 100)
    worst, outputs = 0.0, 0
    for i, s in enumerate(stamps):
        t = (s - T0) * 1e-9 - 0.05  # trajectory time near 0 (coefficients ~ derivatives)
        r = est.update(s, poly(coef, t), poly(coef, t, 1) if with_v else None)
        if i + 1 < min_samples(degree, with_v):
            assert r is None
            continue
        assert r is not None and r.shape == (order, dof) and np.isfinite(r).all()
        if i + 1 < est.window:
            continue  # warm-up: exact too, but a few-ms window amplifies rounding (checked below)
        outputs += 1
        exact = np.array([poly(coef, t, k) for k in range(1, order + 1)])
        worst = max(worst, float(np.max(np.abs(r - exact) / (1 + np.abs(exact)))))
    assert outputs >= 60
    # Stated tolerance (relative, |err| / (1 + |exact|)): the fit is exact in exact arithmetic;
    # in floating point, differentiating 1e-16-accurate positions over a window of span h
    # amplifies rounding by ~ (2/h)^d: 1e-8 (d = 1) ... 1e-3 (d = 5, h ≈ 30 ms).
    tol = {1: 1e-8, 2: 1e-7, 3: 1e-5, 4: 1e-4, 5: 1e-3}[degree]
    assert worst < tol, worst


def test_causal_higher_orders_beyond_degree_are_zero():
    est = CausalPolyEstimator(2, 4, window=10, degree=2)
    out = None
    for i in range(10):
        t = i * 1e-3
        out = est.update(T0 + i * 10**6, np.array([t * t, 1 + t]))
    np.testing.assert_allclose(out[:2], [[2 * 9e-3, 1.0], [2.0, 0.0]], atol=1e-8)
    assert np.all(out[2:] == 0)


def test_causal_reset_on_gap_and_refuses_non_increasing_stamps():
    est = CausalPolyEstimator(1, 1, window=5, degree=1, timeout=0.05)
    for i in range(5):
        est.update(T0 + i * 10**6, [i * 1e-3])
    assert est.count == 5
    with pytest.raises(ValueError, match="does not increase"):
        est.update(T0 + 4 * 10**6, [0.0])
    with pytest.raises(ValueError, match="does not increase"):
        est.update(T0, [0.0])
    assert est.count == 5  # refused samples leave the window alone
    assert est.update(T0 + 10**9, [5.0]) is None  # 1 s gap > 50 ms: restart, warming up again
    assert est.count == 1 and est.resets == 1
    r = est.update(T0 + 10**9 + 10**6, [5.002])
    np.testing.assert_allclose(r, [[2.0]], rtol=1e-9)  # no differentiation across the gap


def test_causal_bad_arguments():
    with pytest.raises(ValueError, match="window"):
        CausalPolyEstimator(3, 3, window=3)
    with pytest.raises(ValueError, match="timeout"):
        CausalPolyEstimator(3, 3, timeout=0)
    est = CausalPolyEstimator(3, 1)
    with pytest.raises(ValueError, match="shape"):
        est.update(T0, np.zeros(4))


@pytest.mark.parametrize("with_v", [False, True])
def test_centered_exact_and_gap_segments(with_v):
    rng = np.random.default_rng(7)
    dof, degree = 3, 3
    coef = rng.normal(size=(degree + 1, dof))
    stamps = np.r_[irregular_stamps(rng, 60), irregular_stamps(rng, 40) + 2 * 10**9]
    ts = (stamps - T0) * 1e-9
    q = np.array([poly(coef, t) for t in ts])
    dq = np.array([poly(coef, t, 1) for t in ts]) if with_v else None
    d, valid = centered_derivatives(stamps, q, 3, window=11, timeout=0.1, dq=dq)
    assert valid.all()
    exact = np.array([[poly(coef, t, k) for k in (1, 2, 3)] for t in ts])
    np.testing.assert_allclose(d, exact, rtol=1e-6, atol=1e-6 * np.abs(exact).max())


def test_centered_short_segment_invalid_and_bad_input():
    stamps = T0 + np.array([0, 10**6, 10**6 * 2, 10**9, 10**9 + 10**6], dtype=np.int64)
    q = np.zeros((5, 2))
    d, valid = centered_derivatives(stamps, q, 2, window=3)
    assert valid.tolist() == [True, True, True, False, False]
    with pytest.raises(ValueError, match="increasing"):
        centered_derivatives(stamps[::-1], q, 2, window=3)
    q[1, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        centered_derivatives(stamps, q, 2, window=3)


def _window_reference(stamps, q, order, window, degree, dq=None):
    """Independent per-sample fit: window [i - m//2, i - m//2 + m) clipped into the recording,
    lstsq on τ = (t - t_i) / h (h = the window's largest |t - t_i|; velocity rows k τ^(k-1)
    against q̇·h, the weighting the estimator documents), derivatives at τ = 0."""
    n, m = len(stamps), window
    out = np.zeros((n, order, q.shape[1]))
    k = np.arange(degree + 1)
    for i in range(n):
        s = min(max(i - m // 2, 0), n - m)
        dt = (stamps[s : s + m] - stamps[i]).astype(float) * 1e-9
        h = np.abs(dt).max()
        tau = dt / h
        a, rhs = tau[:, None] ** k, q[s : s + m]
        if dq is not None:
            a = np.vstack([a, k * tau[:, None] ** np.maximum(k - 1, 0)])
            rhs = np.vstack([rhs, dq[s : s + m] * h])
        c = np.linalg.lstsq(a, rhs, rcond=None)[0]
        for j in range(1, min(order, degree) + 1):
            out[i, j - 1] = c[j] * factorial(j) / h**j
    return out


@pytest.mark.parametrize("window", [9, 10])
def test_centered_window_is_centred_on_the_sample(window):
    """The window of sample i is samples i - W//2 .. i - W//2 + W - 1 (shifted inside at the ends):
    a unit impulse at sample k reaches exactly the samples whose window holds k, and on
    non-polynomial data (where the window's position matters) every sample equals an independent
    lstsq fit over that window.  A one-sample shift of the window fails both."""
    rng = np.random.default_rng(window)
    n, k, degree = 40, 20, 3
    stamps = T0 + np.cumsum(rng.integers(800_000, 1_200_000, size=n))
    q = np.zeros((n, 1))
    q[k] = 1.0
    d, valid = centered_derivatives(stamps, q, 2, window=window, degree=degree)
    assert valid.all()
    reached = np.flatnonzero(np.any(d[:, :, 0] != 0, axis=1))
    first = [min(max(i - window // 2, 0), n - window) for i in range(n)]
    holds_k = [i for i in range(n) if first[i] <= k < first[i] + window]
    assert reached.tolist() == holds_k, (reached.tolist(), holds_k)
    assert holds_k == list(range(k - (window - 1 - window // 2), k + window // 2 + 1))
    ts = (stamps - T0) * 1e-9
    wave = np.stack([np.sin(40 * ts), np.cos(25 * ts) + 3 * ts**4], axis=1)
    got, _ = centered_derivatives(stamps, wave, 3, window=window, degree=degree)
    want = _window_reference(stamps, wave, 3, window, degree)
    scale = np.abs(want).max(axis=0)  # per order and joint
    np.testing.assert_allclose(got / scale, want / scale, rtol=0, atol=1e-9)  # measured 5e-12
    # with measured velocities (extra rows): the same window
    vel = np.stack([40 * np.cos(40 * ts), -25 * np.sin(25 * ts) + 12 * ts**3], axis=1)
    got_v, _ = centered_derivatives(stamps, wave, 3, window=window, degree=degree, dq=vel)
    want_v = _window_reference(stamps, wave, 3, window, degree, dq=vel)
    scale = np.abs(want_v).max(axis=0)
    np.testing.assert_allclose(got_v / scale, want_v / scale, rtol=0, atol=1e-9)
