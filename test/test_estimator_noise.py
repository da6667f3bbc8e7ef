"""Self-tuning estimator (hyperkin_ros.autofit) on issue #15's noisy, jittered iiwa streams.

CI-sized: one seed, 5 s at 1 kHz (benchmarks/bench_estimation.py is the full table).  Bounds:
worst-link relative RMS max_jerk error < 1.5 % (measured 0.2–0.4 %; the old window-15 default
is > 100 % off, a fixed 101 window ~3 %), 2σ coverage of max_jerk ≥ 85 % and median σ ≤ 3 ×
median |error| (the benchmark targets are 90 % and 3).
"""

import sys
from math import factorial
from pathlib import Path

import numpy as np
import pytest

from hyperkin_ros import autofit as A
from hyperkin_ros.estimator import centered_derivatives
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.pipeline import Workspace, link_outputs
from hyperkin_ros.resources import bundled_urdf

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_estimation as BE  # noqa: E402

T0 = 1_700_000_000 * 10**9


@pytest.fixture(scope="module")
def model():
    return KinematicModel.from_urdf(bundled_urdf())


def rel_error(ws, s, derivs, exact):
    mj = link_outputs(ws, s["q"], derivs).max_jerk
    return np.sqrt(np.mean((mj - exact) ** 2, 0)) / np.sqrt(np.mean(exact**2, 0))


@pytest.mark.parametrize("velocity", [True, False])
def test_noisy_stream_accuracy_beats_fixed_windows(model, velocity):
    ws = Workspace(model, 3)
    s = BE.stream(model, 11, seconds=5.0, velocity=velocity)
    exact = link_outputs(ws, s["q_exact"], s["d_exact"]).max_jerk
    est = A.auto_derivatives(s["stamps"], s["q"], 3, dq=s["dq"])
    assert est.valid.all() and [x[2] for x in est.segments] == ["uniform"]
    err = rel_error(ws, s, est.derivs, exact).max()
    old = rel_error(ws, s, centered_derivatives(s["stamps"], s["q"], 3, dq=s["dq"])[0], exact)
    assert err < 0.015, err
    assert old.max() > 1.0  # the old default is what the issue measured: off by > 100 %
    # each derivative's σ covers its error (derivative level, every joint)
    d_err = np.abs(est.derivs - s["d_exact"])
    assert np.mean(d_err <= 2 * est.sigma, axis=0).min() >= 0.85


def test_max_jerk_sigma_calibrated(model):
    ws = Workspace(model, 3)
    s = BE.stream(model, 12, seconds=5.0)
    est = A.auto_derivatives(s["stamps"], s["q"], 3, dq=s["dq"])
    rows = np.arange(0, len(s["q"]), 7)  # every 7th sample: enough for the statistics
    exact = link_outputs(ws, s["q_exact"][rows], s["d_exact"][rows]).max_jerk
    out = link_outputs(ws, s["q"][rows], est.derivs[rows])
    sig = A.max_jerk_sigma(model, s["q"][rows], est.derivs[rows], est.sigma[rows], out, ws.links)
    err = np.abs(out.max_jerk - exact)
    assert np.mean(err <= 2 * sig, axis=0).min() >= 0.85
    ratio = np.median(sig, 0) / np.median(err, 0)
    assert np.all(ratio <= 3.0) and np.all(ratio >= 0.5), ratio


def test_max_jerk_sigma_gradient_against_pipeline_differences(model):
    """The linearised σ equals the one from central differences of the pipeline's max_jerk
    (bounds re-maximised each time) for a σ on one derivative of one joint at a time."""
    ws = Workspace(model, 3)
    rng = np.random.default_rng(3)
    q = rng.uniform(-1, 1, (4, 7))
    d = rng.normal(0, 1, (4, 3, 7))
    out = link_outputs(ws, q, d)
    for j, k in ((0, 1), (1, 3), (2, 0), (2, 5)):
        sigma = np.zeros_like(d)
        sigma[:, j, k] = 1.0
        lin = A.max_jerk_sigma(model, q, d, sigma, out, ws.links)
        h = 1e-6
        dp, dm = d.copy(), d.copy()
        dp[:, j, k] += h
        dm[:, j, k] -= h
        num = (link_outputs(ws, q, dp).max_jerk - link_outputs(ws, q, dm).max_jerk) / (2 * h)
        np.testing.assert_allclose(lin, np.abs(num), rtol=1e-4, atol=1e-6)


def poly(coef, t, k=0):
    """k-th derivative at t (s) of Σ coef[j] t^j (coef (d+1, dof))."""
    out = np.zeros((len(t), coef.shape[1]))
    for j in range(k, coef.shape[0]):
        out += np.outer(t ** (j - k), coef[j]) * factorial(j) / factorial(j - k)
    return out


@pytest.mark.parametrize("irregular", [True, False])
def test_exact_for_cubics(irregular):
    """Noise-free cubics: exact to 1e-6 on true irregular stamps (kept as stamps) and on a
    periodic clock (uniform)."""
    rng = np.random.default_rng(5)
    coef = rng.normal(size=(4, 3))
    n = 400
    step = rng.integers(400_000, 1_600_000, n) if irregular else np.full(n, 1_000_000)
    stamps = T0 + np.cumsum(step)
    t = (stamps - stamps[0]) * 1e-9 - 0.2
    est = A.auto_derivatives(stamps, poly(coef, t), 3, dq=poly(coef, t, 1))
    assert [x[2] for x in est.segments] == ["stamps" if irregular else "uniform"]
    exact = np.stack([poly(coef, t, k) for k in (1, 2, 3)], axis=1)
    np.testing.assert_allclose(est.derivs, exact, rtol=1e-6, atol=1e-6)


def test_time_base_detection():
    rng = np.random.default_rng(9)
    n, p = 2000, 1_000_000
    clock = T0 + np.arange(n) * p
    jitter = clock + np.round(rng.normal(0, 0.01 * p, n)).astype(np.int64)
    late = rng.random(n) < 0.005
    jitter[late] += rng.integers(0, 3 * p, late.sum())
    jitter = np.maximum.accumulate(jitter) + np.arange(n)  # increasing, as host stamps are
    tb = A.time_base(jitter)
    assert tb.kind == "uniform" and abs(tb.period - 1e-3) < 1e-7
    # the line's times are the clock's (up to a constant), to far better than the 10 µs jitter
    dev = tb.times - (clock - clock[0]) * 1e-9
    assert np.max(np.abs(dev - np.median(dev))) < 2e-6
    walk = T0 + np.cumsum(rng.integers(900_000, 1_100_000, n))
    assert A.time_base(walk).kind == "stamps"
    assert A.time_base(clock).kind == "uniform"
    assert A.time_base(jitter, "stamps").kind == "stamps"
    assert A.time_base(walk, "uniform").kind == "uniform"
    with pytest.raises(ValueError, match="time_base must be one of"):
        A.time_base(clock, "periodic")


def causal_run(s, **kw):
    from hyperkin_ros.estimator import CausalPolyEstimator

    est = CausalPolyEstimator(7, 3, **kw)
    n = len(s["stamps"])
    out, valid, sig = np.zeros((n, 3, 7)), np.zeros(n, bool), np.zeros((n, 3, 7))
    back = set()
    for i in range(n):
        r = est.update(s["stamps"][i], s["q"][i], s["dq"][i])
        if r is not None and est.sigma is not None:
            k = int(np.searchsorted(s["stamps"], est.estimate_stamp))
            back.add(i - k)
            out[k], valid[k], sig[k] = r, True, est.sigma
    return out, valid, sig, back


def test_causal_self_tuned_delay_and_sigma(model):
    ws = Workspace(model, 3)
    s = BE.stream(model, 13, seconds=6.0)
    exact = link_outputs(ws, s["q_exact"], s["d_exact"]).max_jerk
    for delay, bound in ((0.05, 0.03), (0.0, 0.2)):  # measured 0.7 % and 12 %
        out, valid, sig, back = causal_run(s, window=None, delay=delay)
        assert back == {round(delay * 1000)} and valid.sum() > 5000
        mj = link_outputs(ws, s["q"][valid], out[valid]).max_jerk
        err = np.sqrt(np.mean((mj - exact[valid]) ** 2, 0) / np.mean(exact[valid] ** 2, 0))
        assert err.max() < bound, (delay, err.max())
        cover = np.mean(np.abs(out[valid] - s["d_exact"][valid]) <= 2 * sig[valid], axis=0)
        assert cover.min() >= 0.85
    old, valid, _, _ = causal_run(s)  # the fixed window 15: no σ, far off
    assert not valid.any()


def test_causal_self_tuned_bad_settings_and_true_stamps():
    from hyperkin_ros.estimator import CausalPolyEstimator

    for kw, text in (
        ({"degree": 3}, "degree needs a fixed window"),
        ({"delay": -0.01}, "delay must be >= 0"),
        ({"time_base": "clock"}, "time_base must be one of"),
    ):
        with pytest.raises(ValueError, match=text):
            CausalPolyEstimator(7, 3, window=None, **kw)
    # true irregular stamps: the fixed 15-sample fit, exact for cubics as before
    rng = np.random.default_rng(2)
    coef = rng.normal(size=(4, 2))
    stamps = T0 + np.cumsum(rng.integers(400_000, 1_600_000, 1200))
    t = (stamps - stamps[0]) * 1e-9 - 0.3
    est = CausalPolyEstimator(2, 3, window=None)
    q, v = poly(coef, t), poly(coef, t, 1)
    for i in range(len(t)):
        r = est.update(stamps[i], q[i], v[i])
    assert est.sigma is None and est.estimate_stamp == stamps[-1]
    exact = np.stack([poly(coef, t[-1:], k)[0] for k in (1, 2, 3)])
    np.testing.assert_allclose(r, exact, rtol=1e-5, atol=1e-5)
