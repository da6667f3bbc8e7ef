"""The self-tuned fit's fast paths (hyperkin_ros.autofit, _autofit_kernel) and its streaming in
the bag tools (bag.estimation.AutoCentred): compiled = numpy path, one-sided end fits exact on
polynomials and true weighted least-squares fits of a candidate window, block boundaries and
chunking invisible."""

import sys
from math import factorial
from pathlib import Path

import numpy as np
import pytest

from hyperkin_ros import _autofit_kernel as K
from hyperkin_ros import autofit as A
from hyperkin_ros.bag.estimation import AutoCentred
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_estimation as BE  # noqa: E402

T0 = 1_700_000_000 * 10**9


@pytest.fixture(scope="module")
def model():
    return KinematicModel.from_urdf(bundled_urdf())


def rel(a, b, ref):
    """max |a − b| over each (derivative, joint)'s RMS of ref."""
    return float(np.max(np.abs(a - b) / np.sqrt(np.mean(ref**2, axis=0))))


@pytest.mark.skipif(not K.AVAILABLE, reason="compiled kernels off (HYPERKIN_FAST=0 or no numba)")
@pytest.mark.parametrize(
    "kw", [dict(), dict(velocity=False), dict(noise=False), dict(rate=100.0, seconds=8.0)]
)
def test_compiled_equals_numpy_path(model, kw, monkeypatch):
    """The compiled FIR (direct form or FFT multiply-add) and end-fit kernel (polynomials in
    u_e) against the numpy path (FFT, direct evaluation at each index)."""
    s = BE.stream(model, 5, **dict(dict(seconds=4.0), **kw))
    fast = A.auto_derivatives(s["stamps"], s["q"], 3, dq=s["dq"])
    monkeypatch.setattr(K, "AVAILABLE", False)
    ref = A.auto_derivatives(s["stamps"], s["q"], 3, dq=s["dq"])
    assert (fast.valid == ref.valid).all()
    # measured: 5e-14 noisy, 4e-11 noise-free (the tiny windows' taps amplify rounding)
    assert rel(fast.derivs, ref.derivs, ref.derivs) < (1e-9 if kw.get("noise") is False else 1e-11)
    assert np.max(np.abs(fast.sigma / ref.sigma - 1)) < 1e-8  # measured 1e-10


def poly(coef, t, k):
    """k-th derivative of Σ_j coef[j] t^j (coef (d+1, dof)) at t (N,) s: (N, dof)."""
    out = np.zeros((len(t), coef.shape[1]))
    for j in range(k, coef.shape[0]):
        out += coef[j] * (t ** (j - k) * factorial(j) / factorial(j - k))[:, None]
    return out


def manual_setup(n_dof, order, half, degree, period, sigma_v=np.inf):
    """A SegmentSetup with given windows (the tuning of a noisy stream) and noise levels."""
    mmax = order + 4
    tun = A.Tuning(
        np.full((order, n_dof), half),
        np.full((order, n_dof), degree),
        np.full(n_dof, 2e-6),
        np.full(n_dof, sigma_v),
        np.ones((order, n_dof)),
        np.tile(np.geomspace(1.0, 1e3, mmax + 1), (n_dof, 1)),
    )
    return A.SegmentSetup("uniform", period, period, tun)


@pytest.mark.parametrize("with_v", [False, True])
def test_end_fits_exact_on_polynomials(with_v):
    """Degree-p data through p-degree fits with long windows (h = 150, one-sided windows up to
    601 samples): every row exact, the first and last h (one-sided) included."""
    rng = np.random.default_rng(1)
    n, dof, order, p, period = 1500, 3, 3, 4, 1e-3
    coef = rng.normal(size=(p + 1, dof)) * np.array([1, 1, 0.5, 0.2, 0.05])[:, None]
    t = (np.arange(n) - n / 2) * period
    q, v = poly(coef, t, 0), poly(coef, t, 1)
    setup = manual_setup(dof, order, 150, p, period, sigma_v=1e-3 if with_v else np.inf)
    stamps = T0 + np.arange(n) * 10**6
    for fast in [True, False] if K.AVAILABLE else [False]:
        K_avail = K.AVAILABLE
        K.AVAILABLE = fast
        try:
            d, s = np.zeros((n, order, dof)), np.zeros((n, order, dof))
            A.fit_rows(setup, stamps, q, v if with_v else None, slice(0, n), d, s)
        finally:
            K.AVAILABLE = K_avail
        exact = np.stack([poly(coef, t, k) for k in range(1, order + 1)], axis=1)
        for j in range(order):  # rounding grows ~ (1/(h P))^j: 1e-9, 1e-7, 1e-5 relative
            err = np.abs(d[:, j] - exact[:, j]) / (1 + np.abs(exact[:, j]))
            assert err.max() < 10.0 ** (-9 + 2 * j), (fast, j, err.max(), err.argmax())
        assert np.all(s > 0) and np.all(np.isfinite(s))


def test_end_rows_are_least_squares_fits_of_a_candidate_window(model):
    """On a noisy stream, every one-sided row equals the weighted least-squares fit (positions
    1/σ_q², velocities 1/σ_v², np.linalg.lstsq) of one of its candidate windows [0, L)."""
    s = BE.stream(model, 9, seconds=3.0)
    q, v = s["q"][:, :2], s["dq"][:, :2]
    setup = A.setup_segment(s["stamps"], q, 3, dq=v)
    tun, period = setup.tuning, setup.period
    n = len(q)
    d, sg = np.zeros((n, 3, 2)), np.zeros((n, 3, 2))
    A.fit_rows(setup, s["stamps"], q, v, slice(0, n), d, sg)
    for c in range(2):
        wq = 1 / tun.sigma_q[c] ** 2
        wv = 0.0 if not np.isfinite(tun.sigma_v[c]) else 1 / tun.sigma_v[c] ** 2
        for j in range(3):
            h, p = int(tun.half[j, c]), int(tun.degree[j, c])
            lens = [2 * h + 1] + [2 * y + 1 for y in A._HALVES if h < y <= 2 * h and 2 * y < n]
            for e in (0, h // 3, h - 1):
                fits = []
                for L in lens:
                    tt = (np.arange(L) - e) * period
                    rows = [np.sqrt(wq) * tt[:, None] ** np.arange(p + 1)]
                    rhs = [np.sqrt(wq) * q[:L, c]]
                    if wv > 0:
                        k = np.arange(p + 1)
                        rows.append(np.sqrt(wv) * k * tt[:, None] ** np.maximum(k - 1, 0))
                        rhs.append(np.sqrt(wv) * v[:L, c])
                    beta = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
                    fits.append(beta[j + 1] * factorial(j + 1))
                scale = np.sqrt(np.mean(d[:, j, c] ** 2))
                gap = min(abs(f - d[e, j, c]) for f in fits) / scale
                assert gap < 1e-6, (c, j, e, gap)


def stream_through(s, block=None, chunk=3000, tune=None, seed=0):
    """AutoCentred over random chunks (mean ``chunk``): (derivs, valid, sigma) in stream
    order."""
    ac = AutoCentred(3, 0.1)
    if block:
        ac.BLOCK = block
    if tune:
        ac.TUNE = tune
    n = len(s["stamps"])
    v = s["dq"] if s["dq"] is not None else np.full_like(s["q"], np.nan)
    rng = np.random.default_rng(seed)
    outs, i = [], 0
    while i < n:
        k = int(rng.integers(1, 2 * chunk))
        sl = slice(i, i + k)
        outs += ac.push(s["stamps"][sl], s["q"][sl], v[sl], s["stamps"][sl] + 7)
        i += k
    empty = np.zeros((0, s["q"].shape[1]))
    outs += ac.push(np.zeros(0, np.int64), empty, empty, np.zeros(0, np.int64), final=True)
    t = np.concatenate([o[0] for o in outs])
    assert (t == s["stamps"]).all() and (np.concatenate([o[4] for o in outs]) == t + 7).all()
    return tuple(np.concatenate([o[i] for o in outs]) for i in (1, 2, 5))


def test_bag_blocks_and_chunks_invisible(model):
    """Segments (split at gaps, one too short to fit) shorter than the tuning span: the stream
    through any blocks and chunks equals auto_derivatives of the whole recording."""
    s = BE.stream(model, 7, seconds=12.0)
    s["stamps"] = s["stamps"].copy()
    s["stamps"][5000:] += 10**9  # a gap, then a 6-sample segment, then a gap
    s["stamps"][5006:] += 10**9
    ref = A.auto_derivatives(s["stamps"], s["q"], 3, dq=s["dq"])
    assert not ref.valid[5000:5006].any() and ref.valid.sum() == len(ref.valid) - 6
    for block, chunk in ((1 << 20, 5000), (4096, 777), (1500, 100), (2048, 20000)):
        d, valid, sig = stream_through(s, block, chunk, seed=block)
        assert (valid == ref.valid).all()
        assert rel(d[valid], ref.derivs[valid], ref.derivs[valid]) < 1e-11  # measured 5e-13
        assert np.max(np.abs(sig - ref.sigma)) <= 1e-12 * np.max(ref.sigma)


def test_long_segment_tuned_once_blocks_invisible(model):
    """A segment longer than the tuning span: tuned on its first TUNE samples, the same
    derivatives in one block as in many (and without velocities)."""
    s = BE.stream(model, 8, seconds=20.0, velocity=False)
    one = stream_through(s, 1 << 20, 5000, tune=4096)
    for block in (4096, 3000):
        many = stream_through(s, block, 999, tune=4096, seed=block)
        assert rel(many[0], one[0], one[0]) < 1e-11  # measured 7e-13
        assert np.array_equal(many[2], one[2])
    # = the whole segment fitted at once with the tuning of its first 4096 samples
    setup = A.setup_segment(s["stamps"][:4096], s["q"][:4096], 3)
    n = len(s["q"])
    d, sig = np.zeros((n, 3, 7)), np.zeros((n, 3, 7))
    A.fit_rows(setup, s["stamps"], s["q"], None, slice(0, n), d, sig)
    assert rel(one[0], d, d) < 1e-11 and np.array_equal(one[2], sig)


def test_bag_chunks_split_at_the_gaps(model):
    """Chunks that end exactly at a gap (and a chunk that is a whole too-short segment): every
    sample answered once, in order, with auto_derivatives' numbers."""
    s = BE.stream(model, 3, seconds=6.0)
    st = s["stamps"].copy()
    st[3000:] += 10**9
    st[3006:] += 10**9
    ref = A.auto_derivatives(st, s["q"], 3, dq=s["dq"])
    empty = np.zeros((0, 7))
    for cuts in ([3000, 3006], [2999, 3000, 3006, 3007], [3006]):
        ac = AutoCentred(3, 0.1)
        ac.BLOCK = 1024
        b = [0, *cuts, len(st)]
        outs = []
        for lo, hi in zip(b[:-1], b[1:]):
            outs += ac.push(st[lo:hi], s["q"][lo:hi], s["dq"][lo:hi], st[lo:hi])
        outs += ac.push(np.zeros(0, np.int64), empty, empty, np.zeros(0, np.int64), final=True)
        t, d, valid = (np.concatenate([o[i] for o in outs]) for i in (0, 1, 2))
        assert (t == st).all() and (valid == ref.valid).all()
        assert rel(d[valid], ref.derivs[valid], ref.derivs[valid]) < 1e-11
