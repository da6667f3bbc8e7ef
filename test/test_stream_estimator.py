"""StreamEstimator (the node's streaming estimator): exact on polynomials at irregular true
stamps with and without ``delay``, each sample answered exactly once in stamp order, gaps,
flush, refusals."""

from math import factorial

import numpy as np
import pytest

from hyperkin_ros.estimator import StreamEstimator

T0 = 1_700_000_000 * 10**9


def poly(coef, t, k=0):
    """k-th derivative at t (s) of sum_j coef[j] t^j (coef (d+1, dof))."""
    out = np.zeros(coef.shape[1])
    for j in range(k, coef.shape[0]):
        out += coef[j] * t ** (j - k) * factorial(j) / factorial(j - k)
    return out


def run(est, stamps, q, dq=None, flush=True):
    """Push every sample; {stamp: (q, derivs, sigma)} of the answers (copied), and the order."""
    got, order = {}, []
    for i, s in enumerate(stamps):
        r = est.push(s, q[i], None if dq is None else dq[i])
        for st, qq, d, sg in zip(*r):
            assert int(st) not in got, "a sample answered twice"
            got[int(st)] = (qq.copy(), d.copy(), sg.copy())
            order.append(int(st))
    if flush:
        for st, qq, d, sg in zip(*est.flush()):
            got[int(st)] = (qq.copy(), d.copy(), sg.copy())
            order.append(int(st))
    return got, order


@pytest.mark.parametrize("window", [0, 12])
@pytest.mark.parametrize("delay", [0.0, 0.02])
@pytest.mark.parametrize("with_v", [False, True])
def test_exact_for_polynomials_at_irregular_stamps(window, delay, with_v):
    rng = np.random.default_rng(3 + window)
    dof = 7
    coef = rng.normal(size=(4, dof)) * 0.5
    stamps = T0 + np.cumsum(rng.integers(400_000, 1_600_000, 400))
    ts = (stamps - T0) * 1e-9 - 0.2
    q = np.array([poly(coef, t) for t in ts])
    dq = np.array([poly(coef, t, 1) for t in ts]) if with_v else None
    est = StreamEstimator(dof, 3, window=window, delay=delay)
    got, order = run(est, stamps, q, dq)
    assert order == sorted(order)  # in stamp order
    assert est.held == 0
    # every sample answered once, but the first (fewer than the fit needs, delay 0; window 0:
    # the 64-sample warm-up until the first tuning finds true irregular stamps)
    assert len(got) >= len(stamps) - (0 if delay else 63 if window == 0 else 3)
    worst = 0.0
    for st, (qq, d, sg) in got.items():
        i = int(np.searchsorted(stamps, st))
        if i < 15 and not delay:
            continue  # warm-up windows of a few ms amplify rounding (exact in exact arithmetic)
        np.testing.assert_array_equal(qq, q[i])
        exact = np.array([poly(coef, ts[i], k) for k in (1, 2, 3)])
        worst = max(worst, float(np.max(np.abs(d - exact) / (1 + np.abs(exact)))))
        assert np.all(sg >= 0) and np.all(sg < 1e-4)  # σ at the rounding level
    assert worst < 1e-6, worst


def test_delay_holds_the_newest_samples_and_answers_each_once():
    rng = np.random.default_rng(5)
    n, period = 300, 1_000_000
    stamps = T0 + np.arange(n) * period + rng.integers(-20_000, 20_000, n)
    q = np.cumsum(rng.normal(size=(n, 2)), axis=0) * 1e-3
    est = StreamEstimator(2, 3, window=9, delay=0.01)
    seen = []
    for i in range(n):
        r = est.push(stamps[i], q[i])
        assert r.derivs.shape == (len(r), 3, 2) and r.sigma.shape == (len(r), 3, 2)
        assert r.stamps.dtype == np.int64 and r.q.shape == (len(r), 2)
        # the answered samples are those delay (10 ms) or more before the newest
        assert np.all(r.stamps <= stamps[i] - est.delay_ns)
        seen += r.stamps.tolist()
        # the held ones are newer than that
        held = stamps[i + 1 - est.held : i + 1]
        assert np.all(held > stamps[i] - est.delay_ns)
        assert est.held in (9, 10, 11) or (i < 12 and est.held == i + 1)
    last = est.flush()
    assert est.held == 0 and len(est.flush()) == 0
    seen += last.stamps.tolist()
    assert seen == stamps.tolist()  # every sample exactly once, in order, with its own stamp
    # on exact 1 ms stamps the sample exactly 10 ms before the newest is due, not held
    est = StreamEstimator(2, 3, window=9, delay=0.01)
    for i in range(40):
        r = est.push(T0 + i * period, q[i])
    assert est.held == 10 and r.stamps.tolist() == [T0 + 29 * period]


def test_gap_answers_the_held_samples_and_restarts():
    est = StreamEstimator(1, 1, window=5, degree=1, timeout=0.05, delay=0.003)
    for i in range(20):
        r = est.push(T0 + i * 10**6, [2.0 * i * 1e-3])
    assert est.held == 3 and est.resets == 0
    r = est.push(T0 + 10**9, [7.0])  # 1 s gap: the 3 held samples come back, one-sided
    assert r.stamps.tolist() == [T0 + i * 10**6 for i in (17, 18, 19)]
    np.testing.assert_allclose(r.derivs[:, 0, 0], 2.0, rtol=1e-9)
    assert est.resets == 1 and est.count == 1 and est.held == 1
    with pytest.raises(ValueError, match="does not increase"):
        est.push(T0 + 10**9, [7.0])
    assert est.count == 1  # refused: the state is untouched
    for i in range(1, 10):
        est.push(T0 + 10**9 + i * 10**6, [7.0 + 0.005 * i])
    r = est.flush()
    np.testing.assert_allclose(r.derivs[:, 0, 0], 5.0, rtol=1e-9)  # no fit across the gap


def test_delay_zero_answers_this_sample_or_says_why_not():
    est = StreamEstimator(3, 3, window=8)
    r = est.push(T0, np.zeros(3))
    assert len(r) == 0 and "warm-up" in est.reason
    for i in range(1, 4):
        r = est.push(T0 + i * 10**6, np.full(3, i * 1e-3))
    assert len(r) == 1 and r.stamps[0] == T0 + 3 * 10**6 and est.reason is None
    np.testing.assert_allclose(r.derivs[0, 0], 1.0, rtol=1e-9)
    est.reset()
    assert est.count == 0 and est.resets == 1 and len(est.push(T0 + 10**10, np.zeros(3))) == 0


@pytest.mark.parametrize(
    "kw,text",
    [
        ({"window": -1}, "window must be an integer >= 0"),
        ({"window": 2.5}, "window must be an integer"),
        ({"window": 3}, r"window \(3\) must be at least degree \+ 1"),
        ({"delay": -0.01}, "delay must be a finite number >= 0"),
        ({"delay": float("nan")}, "delay must be a finite number >= 0"),
        ({"delay": "soon"}, "delay must be a number"),
        ({"time_base": "clock"}, "time_base must be one of auto, stamps, uniform"),
        ({"window": 15, "degree": 2}, r"degree \(2\) must be >= order \(3\)"),
        ({"degree": 4}, "degree needs a fixed window"),
        ({"timeout": 0}, "timeout must be a finite number > 0"),
        ({"timeout": float("inf")}, "timeout must be a finite number > 0"),
    ],
)
def test_bad_parameters_refused_with_one_line(kw, text):
    with pytest.raises(ValueError, match=text) as info:
        StreamEstimator(7, 3, **kw)
    assert "\n" not in str(info.value)


def test_bad_samples_refused():
    est = StreamEstimator(3, 2, window=5)
    with pytest.raises(ValueError, match="shape"):
        est.push(T0, np.zeros(4))
    with pytest.raises(ValueError, match="non-finite"):
        est.push(T0, [0.0, np.nan, 0.0])
    with pytest.raises(ValueError, match="dq must have shape"):
        est.push(T0, np.zeros(3), np.zeros(2))
    assert est.count == 0
    with pytest.raises(ValueError, match="dof"):
        StreamEstimator(0, 3)


# ----------------------------------------------------------------- the issue-15 noisy streams
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_estimation as BE  # noqa: E402

from hyperkin_ros import _estimator_kernel as K  # noqa: E402


@pytest.fixture(scope="module")
def model():
    from hyperkin_ros.kinematics import KinematicModel
    from hyperkin_ros.resources import bundled_urdf

    return KinematicModel.from_urdf(bundled_urdf())


def stream_run(s, est, skip=0):
    """derivs, σ (N, n, dof) at each answered sample, and the answered mask (after ``skip``)."""
    n, dof = s["q"].shape
    out, sig, got = np.zeros((n, est.order, dof)), np.zeros((n, est.order, dof)), np.zeros(n, bool)
    for i in range(n):
        r = est.push(s["stamps"][i], s["q"][i], None if s["dq"] is None else s["dq"][i])
        k = np.searchsorted(s["stamps"], r.stamps)
        assert not got[k].any()
        out[k], sig[k], got[k] = r.derivs, r.sigma, True
    r = est.flush()
    k = np.searchsorted(s["stamps"], r.stamps)
    out[k], sig[k], got[k] = r.derivs, r.sigma, True
    got[:skip] = False
    return out, sig, got


@pytest.mark.parametrize("delay,bound", [(0.0, 0.08), (0.05, 0.012)])
def test_noisy_stream_accuracy_and_sigma(model, delay, bound):
    """Worst link's RMS max_jerk error after the 4096-sample tuning (measured 2-4 % at delay 0,
    0.2-0.3 % at 50 ms; the old window-15 causal fit is > 1000 % off), and every derivative's
    σ calibrated: |error| <= 2σ in >= 90 % of samples, median σ <= 3 x median |error|
    (measured 0.94-1.0 and 1.4-2.1)."""
    from hyperkin_ros.pipeline import Workspace, link_outputs

    ws = Workspace(model, 3)
    s = BE.stream(model, 21, seconds=7.0)
    est = StreamEstimator(7, 3, delay=delay)
    out, sig, got = stream_run(s, est, skip=4200)
    assert est.tuning is not None and abs(est.tuning.period - 1e-3) < 1e-6
    assert est.tuning.d == round(delay * 1000)
    exact = link_outputs(ws, s["q_exact"][got], s["d_exact"][got]).max_jerk
    mj = link_outputs(ws, s["q"][got], out[got]).max_jerk
    err = np.sqrt(np.mean((mj - exact) ** 2, 0) / np.mean(exact**2, 0))
    assert err.max() < bound, err.max()
    de = out[got] - s["d_exact"][got]
    cover = np.mean(np.abs(de) <= 2 * sig[got], axis=0)  # (n, dof)
    assert cover.min() >= 0.9, cover
    ratio = np.median(sig[got], 0) / np.median(np.abs(de), 0)
    assert ratio.max() <= 3.0 and ratio.min() >= 0.5, ratio


@pytest.mark.skipif(not K.AVAILABLE, reason="compiled code is off")
@pytest.mark.parametrize("delay,velocity", [(0.0, True), (0.05, True), (0.02, False)])
def test_compiled_push_matches_the_numpy_reference(model, delay, velocity):
    """The compiled push (sliding moments of the tuned taps, Householder fits) against the
    numpy reference (the taps applied directly, lstsq fits) on a noisy stream with a gap:
    the same samples answered, σ equal, derivatives to 1e-7 of their scale (tuned: measured
    < 3e-8)."""
    s = BE.stream(model, 4, seconds=5.0, velocity=velocity)
    s["stamps"][3000:] += 2 * 10**8  # a 0.2 s gap: held samples answered, restart, retuning
    a = StreamEstimator(7, 3, delay=delay)
    b = StreamEstimator(7, 3, delay=delay, _compiled=False)
    assert a.compiled and not b.compiled
    tuned = 0
    for i in range(len(s["stamps"])):
        dq = None if s["dq"] is None else s["dq"][i]
        ra, rb = a.push(s["stamps"][i], s["q"][i], dq), b.push(s["stamps"][i], s["q"][i], dq)
        np.testing.assert_array_equal(ra.stamps, rb.stamps)
        np.testing.assert_array_equal(ra.q, rb.q)
        np.testing.assert_allclose(ra.sigma, rb.sigma, rtol=1e-6, atol=1e-10)
        close(ra, rb)
        tuned += a.tuning is not None and a._par[K.P_MOM] == 1
        assert a.held == b.held and a.count == b.count and a.reason == b.reason
    assert tuned > 3000 and a.resets == b.resets == 1
    ra, rb = a.flush(), b.flush()
    np.testing.assert_array_equal(ra.stamps, rb.stamps)
    close(ra, rb)


def close(ra, rb):
    """Derivatives agree to 1e-7 of their scale (|q̇|, |q̈|, |q⃛| <= 2, 20, 200 here) plus 1e-6
    of their σ (the warm-up fits over a few ms amplify rounding by their σ's order)."""
    scale = np.array([2.0, 20.0, 200.0])[:, None]
    tol = 1e-7 * scale + 1e-6 * rb.sigma
    bad = np.abs(ra.derivs - rb.derivs) > tol
    assert not bad.any(), (np.abs(ra.derivs - rb.derivs)[bad], tol[bad])


def test_tuned_clock_answers_d_samples_back_and_true_stamps_are_not_tuned():
    rng = np.random.default_rng(8)
    n, period = 1600, 10**6
    clock = T0 + np.arange(n) * period + rng.normal(0, 10_000, n).astype(np.int64)  # 1 % jitter
    ts = (clock - T0) * 1e-9
    q = np.stack([np.sin(3 * ts), np.cos(2 * ts)], axis=1) + rng.normal(0, 1e-6, (n, 2))
    est = StreamEstimator(2, 3, delay=0.02)
    for i in range(n):
        r = est.push(clock[i], q[i])
        if i > 1100:  # tuned (after 1024 samples, spread over the following pushes)
            assert est.tuning is not None and est.held == 20
            assert r.stamps.tolist() == [clock[i - 20]]  # d = 20 samples back, its own stamp
    walk = T0 + np.cumsum(rng.integers(400_000, 1_600_000, n))  # true irregular stamps
    est = StreamEstimator(2, 3)
    for i in range(n):
        est.push(walk[i], q[i])
    assert est.tuning is None and est._job is None
    est = StreamEstimator(2, 3, time_base="stamps")
    for i in range(n):
        est.push(clock[i], q[i])
    assert est.tuning is None
    # a tuning job is spread over many pushes, not done in one
    est = StreamEstimator(2, 3)
    steps = 0
    for i in range(1100):
        est.push(clock[i], q[i])
        steps += est._job is not None
    assert steps >= 20


@pytest.mark.parametrize("delay", [0.0, 0.05])
def test_start_up_and_restart_over_all_samples(model, delay):
    """Issue 15's start-up transient: the worst link's RMS max_jerk error over every answered
    sample of a 3 s noisy 1 kHz stream with a restart (a 0.2 s gap) at 1.5 s, the warm-ups
    included, < 30 % (measured 17 % at delay 0, 20 % at 50 ms — the 64-sample cubic fit while
    the window refills to the taps' 321 samples; the old 15-sample fit before the first tuning
    and after each restart: 6 180 % at 50 ms, and it answered from the 2nd sample at delay 0).
    On a periodic clock the polynomial fit answers only from the 64th sample of a segment
    (delay 0: the first 63 are warm-up, ``reason`` says so; with a delay they are held and all
    answered), and the tuning is kept across the restart."""
    from hyperkin_ros.pipeline import Workspace, link_outputs

    ws = Workspace(model, 3)
    s = BE.stream(model, 22, seconds=3.0)
    s["stamps"][1500:] += 2 * 10**8  # a gap longer than the timeout: a restart
    est = StreamEstimator(7, 3, delay=delay)
    n = len(s["stamps"])
    out, sig, got = np.zeros((n, 3, 7)), np.zeros((n, 3, 7)), np.zeros(n, bool)
    for i in range(n):
        dq = None if s["dq"] is None else s["dq"][i]
        if i == 1500:
            assert est.tuning is not None
        r = est.push(s["stamps"][i], s["q"][i], dq)
        if i == 1501:
            assert est.tuning is not None and est.resets == 1  # kept across the restart
        if delay == 0 and (i < 63 or 1500 <= i < 1563):
            assert len(r) == 0 and "warm-up" in est.reason and est.needed == 64
        k = np.searchsorted(s["stamps"], r.stamps)
        out[k], sig[k], got[k] = r.derivs, r.sigma, True
    r = est.flush()
    k = np.searchsorted(s["stamps"], r.stamps)
    out[k], sig[k], got[k] = r.derivs, r.sigma, True
    assert got.sum() == (n if delay else n - 2 * 63)
    exact_all = link_outputs(ws, s["q_exact"], s["d_exact"]).max_jerk
    mj = link_outputs(ws, s["q"][got], out[got]).max_jerk
    err = np.sqrt(np.mean((mj - exact_all[got]) ** 2, 0) / np.mean(exact_all**2, 0))
    assert err.max() < 0.3, err.max()
    assert np.all(sig[got] > 0)


def test_retune_right_after_a_gap_keeps_the_taps(model):
    """A gap 4 samples before the 1024-sample retune: the taps of the 256-sample tuning keep
    answering (they used to be dropped for the 15-sample fit, ~1 000-1 700 % off in jerk here,
    until the next retune 30 s later), and the retune waits for 1024 samples of the new
    segment.  Worst link's RMS max_jerk error: < 50 % on samples 1100-2000 (the 256-sample
    tuning: measured 22-28 %), < 10 % on 2200-2600 (after the postponed retune)."""
    from hyperkin_ros.pipeline import Workspace, link_outputs

    s = BE.stream(model, 23, seconds=2.6)
    s["stamps"][1020:] += 2 * 10**8  # a restart: the retune due at 1024 sees 4 samples
    est = StreamEstimator(7, 3)
    n = len(s["stamps"])
    out, got = np.zeros((n, 3, 7)), np.zeros(n, bool)
    for i in range(n):
        r = est.push(s["stamps"][i], s["q"][i], s["dq"][i])
        k = np.searchsorted(s["stamps"], r.stamps)
        out[k], got[k] = r.derivs, True
        if i == 1100:
            assert est.tuning is not None and est._job is None
            first = est.tuning
        if i == 2000:
            assert est.tuning is first  # (no retune on 980 samples of the new segment)
    assert est.resets == 1 and est.tuning is not first
    ws = Workspace(model, 3)
    for a, b, bound in ((1100, 2000, 0.5), (2200, 2600, 0.1)):
        sel = got.copy()
        sel[:a] = sel[b:] = False
        exact = link_outputs(ws, s["q_exact"][sel], s["d_exact"][sel]).max_jerk
        mj = link_outputs(ws, s["q"][sel], out[sel]).max_jerk
        err = np.sqrt(np.mean((mj - exact) ** 2, 0) / np.mean(exact**2, 0))
        assert err.max() < bound, (a, b, err.max())


def test_retuned_on_a_stream_with_a_gap_every_3_s():
    """A 0.2 s pause (> estimator.timeout) every 3 000 samples of a 1 kHz stream: the segments
    never reach the 4 096 samples a late retune waits for, yet the stream is retuned about every
    30 s (it was left on the 1 024-sample tuning for good); while a retune waits, the pushes
    do not look at it each time (8 934 looks before, 11 now)."""
    rng = np.random.default_rng(0)
    est = StreamEstimator(7, 3)
    looks, start = [0], est._start_tuning

    def counted():
        looks[0] += 1
        start()

    est._start_tuning = counted
    t, last, changes = 0, None, []
    for i in range(120_000):
        t += 10**6 if i % 3000 else 2 * 10**8
        x = t * 1e-9
        q = np.sin(x + np.arange(7)) + 1e-5 * rng.standard_normal(7)
        est.push(t, q, np.cos(x + np.arange(7)))
        if est.tuning is not last:
            last = est.tuning
            changes.append(i)
    late = [i for i in changes if i > 4096]
    assert est.resets == 39 and len(late) >= 3, changes
    assert all(25_000 <= b - a <= 40_000 for a, b in zip(late, late[1:])), changes
    assert looks[0] < 40, looks


def test_delay_tuned_early_without_velocities(model):
    """At a 50 ms delay the 64-sample tuning has too few samples for a window longer than
    2 × 50: a tuning after 128 samples gives the taps before the 256th (the polynomial fit of
    64 samples without velocities answered until then).  Every sample answered by push of a
    1.1 s stream without velocities (seed 3): worst link's RMS max_jerk error < 10 %
    (measured 3.1 %; 106.6 % without the 128-sample tuning)."""
    from hyperkin_ros.pipeline import Workspace, link_outputs

    ws = Workspace(model, 3)
    s = BE.stream(model, 3, seconds=1.1, velocity=False)
    est = StreamEstimator(7, 3, delay=0.05)
    out, _, got = stream_run(s, est)
    assert got.all()
    got[-50:] = False  # (held at the end, 50 ms at 1 kHz: answered one-sided by the flush)
    exact = link_outputs(ws, s["q_exact"][got], s["d_exact"][got]).max_jerk
    mj = link_outputs(ws, s["q"][got], out[got]).max_jerk
    err = np.sqrt(np.mean((mj - exact) ** 2, 0) / np.mean(exact**2, 0))
    assert err.max() < 0.1, err.max()
