"""max_jerk_sigma: the pipeline's σ of each link's jerk bound and the limit test at a confidence.

The compiled linearised σ (``jerk_sigma.linear_max_jerk_sigma``, the pipeline's) equals the
numpy reference ``jerk_sigma.max_jerk_sigma`` (29 batched ``motion_fields`` per sample, finite
differences) on random states of several robots and orders; ``limit_confidence`` K decides
``exceeded = max_jerk − K·σ > limit``; exact input has σ = 0."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hyperkin_ros import _jit, jerk_sigma, pipeline
from hyperkin_ros.bounds import prepare_geometry
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf

URDF = Path(__file__).parent / "urdf"
ROBOTS = {
    "iiwa": str(bundled_urdf()),
    "primitives": str(URDF / "primitives.urdf"),
    "prismatic_rpy": str(URDF / "prismatic_rpy.urdf"),
    "dual_arm": str(URDF / "dual_arm.urdf"),
    "panda_like": str(URDF / "panda_like.urdf"),  # (mimic fingers)
}
RESOLVER = {"hyperkin_test": str(URDF)}


def _model(name):
    model = KinematicModel.from_urdf(ROBOTS[name])
    prepare_geometry(model, resolver=RESOLVER)
    return model


def _ws(model, order, **kw):
    return pipeline.Workspace(
        model, order, geometry=prepare_geometry(model, resolver=RESOLVER), **kw
    )


def _state(model, order, batch, seed):
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(model.lower), model.lower, -np.pi)
    hi = np.where(np.isfinite(model.upper), model.upper, np.pi)
    q = rng.uniform(lo, hi, (batch, model.dof))
    d = rng.uniform(-3, 3, (batch, order, model.dof))
    sigma = rng.uniform(0.0, 0.5, (batch, order, model.dof)) * rng.uniform(0, 1, (batch, 1, 1))
    return q, d, sigma


@pytest.fixture(scope="module")
def iiwa():
    return _model("iiwa")


def test_exact_input_has_zero_sigma_and_reuse_clears_it(iiwa):
    q, d, sigma = _state(iiwa, 3, 4, 1)
    ws = _ws(iiwa, 3, jerk_limits=5.0)
    assert not pipeline.link_outputs(ws, q, d).max_jerk_sigma.any()
    got = pipeline.link_outputs(ws, q, d, sigma=sigma, reuse=True)
    assert (got.max_jerk_sigma > 0).all()
    again = pipeline.link_outputs(ws, q, d, reuse=True)  # the same reused arrays
    assert not again.max_jerk_sigma.any()
    if _jit.AVAILABLE:  # (the numpy path has no reused arrays)
        assert again.max_jerk_sigma is got.max_jerk_sigma


def test_reused_large_batches_never_show_a_stale_sigma(iiwa):
    """Batches above SMALL_BATCH share one set of arrays: a σ written by one size is gone for a
    later exact call of any size."""
    q, d, sigma = _state(iiwa, 3, 100, 8)
    ws = _ws(iiwa, 3)
    assert (pipeline.link_outputs(ws, q, d, sigma=sigma, reuse=True).max_jerk_sigma > 0).all()
    assert not pipeline.link_outputs(ws, q[:80], d[:80], reuse=True).max_jerk_sigma.any()
    assert not pipeline.link_outputs(ws, q, d, reuse=True).max_jerk_sigma.any()
    got = pipeline.link_outputs(ws, q[:90], d[:90], sigma=sigma[:90], reuse=True)
    np.testing.assert_allclose(
        got.max_jerk_sigma,
        pipeline.link_outputs(ws, q[:90], d[:90], sigma=sigma[:90]).max_jerk_sigma,
    )


def test_zero_sigma_gives_zero_and_one_sample_equals_its_batch_row(iiwa):
    q, d, sigma = _state(iiwa, 3, 5, 2)
    ws = _ws(iiwa, 3)
    assert not pipeline.link_outputs(ws, q, d, sigma=np.zeros_like(d)).max_jerk_sigma.any()
    batch = pipeline.link_outputs(ws, q, d, sigma=sigma).max_jerk_sigma
    one = pipeline.link_outputs(ws, q[3], d[3], sigma=sigma[3]).max_jerk_sigma
    np.testing.assert_allclose(one[0], batch[3], rtol=1e-14, atol=0)


def test_limit_confidence_semantics(iiwa):
    """A link with max_jerk above its limit but max_jerk − 2σ at or below it: exceeded at K = 0,
    not at K = 2; margin is limit − max_jerk either way; exact input ignores K."""
    q, d, sigma = _state(iiwa, 3, 1, 3)
    probe = pipeline.link_outputs(_ws(iiwa, 3), q, d, sigma=sigma)
    mj, sg = probe.max_jerk[0, -1], probe.max_jerk_sigma[0, -1]
    assert sg > 0.01 * mj
    limit = mj - sg  # max_jerk − σ: over it, but within 2σ
    lim = {"jerk": 1e9, "link_jerk": {probe.link_names[-1]: float(limit)}}
    at0 = pipeline.link_outputs(_ws(iiwa, 3, jerk_limits=lim), q, d, sigma=sigma)
    at2 = pipeline.link_outputs(
        _ws(iiwa, 3, jerk_limits=lim, limit_confidence=2.0), q, d, sigma=sigma
    )
    at05 = pipeline.link_outputs(
        _ws(iiwa, 3, jerk_limits=lim, limit_confidence=0.5), q, d, sigma=sigma
    )
    assert at0.exceeded[0, -1] and not at2.exceeded[0, -1] and at05.exceeded[0, -1]
    assert not at2.exceeded[0, :-1].any()
    np.testing.assert_array_equal(at2.margin, at0.margin)
    assert at2.margin[0, -1] == pytest.approx(limit - mj)
    exact = pipeline.link_outputs(_ws(iiwa, 3, jerk_limits=lim, limit_confidence=2.0), q, d)
    assert exact.exceeded[0, -1]  # no σ: max_jerk itself is compared


@pytest.mark.parametrize("bad", [-1.0, np.inf, np.nan, "2", True, None])
def test_bad_limit_confidence_is_refused(iiwa, bad):
    with pytest.raises(ValueError, match="limit_confidence must be a finite number >= 0"):
        _ws(iiwa, 3, limit_confidence=bad)


def test_bad_sigma_is_refused(iiwa):
    q, d, sigma = _state(iiwa, 3, 2, 4)
    ws = _ws(iiwa, 3)
    with pytest.raises(ValueError, match="shape"):
        pipeline.link_outputs(ws, q, d, sigma=sigma[:, :2])
    for value in (-1.0, np.nan, np.inf):
        bad = sigma.copy()
        bad[1, 2, 3] = value
        with pytest.raises(ValueError, match="finite and >= 0"):
            pipeline.link_outputs(ws, q, d, sigma=bad)


def test_below_order_three_sigma_is_zero(iiwa):
    q, d, sigma = _state(iiwa, 2, 3, 5)
    out = pipeline.link_outputs(_ws(iiwa, 2), q, d, sigma=sigma)
    assert not out.max_jerk_sigma.any()


def test_reference_sigma_matches_differences_of_max_jerk(iiwa):
    """The reference itself against an independent method: for one joint and order at a time,
    σ of a small perturbation ε σ_jk equals |max_jerk(x + ε σ e_jk) − max_jerk(x)| / ε (the
    envelope theorem, where the maximising vertex stays the same)."""
    q, d, _ = _state(iiwa, 3, 6, 6)
    ws = _ws(iiwa, 3)
    base = pipeline.link_outputs(ws, q, d)
    for j, k in [(0, 1), (1, 3), (2, 5), (2, 0)]:
        sigma = np.zeros_like(d)
        sigma[:, j, k] = 1.0
        lin = jerk_sigma.max_jerk_sigma(iiwa, q, d, sigma, base, ws.links)
        eps = 1e-6
        dp = d.copy()
        dp[:, j, k] += eps
        fd = np.abs(pipeline.link_outputs(ws, q, dp).max_jerk - base.max_jerk) / eps
        np.testing.assert_allclose(lin, fd, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("order", [3, 4, 5])
@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_compiled_sigma_equals_the_reference(name, order):
    """The pipeline's σ (the compiled Lie-bracket recursion, or the reference itself with
    HYPERKIN_FAST=0) equals the reference's differences of batched motion fields; per order
    alone too (so an error in one order's term cannot hide behind the others)."""
    model = _model(name)
    q, d, sigma = _state(model, order, 24, 7 + order)
    ws = _ws(model, order, links=list(model.link_names))  # every link, the root too (σ 0)
    for mask in (None, 0, 1, 2):
        sg = sigma.copy()
        if mask is not None:
            keep = sg[:, mask].copy()
            sg[:] = 0.0
            sg[:, mask] = keep
        out = pipeline.link_outputs(ws, q, d, sigma=sg)
        ref = jerk_sigma.max_jerk_sigma(model, q, d, sg, out, ws.links)
        assert (ref[:, 1:] > 0).mean() > 0.9  # (σ really computed)
        np.testing.assert_allclose(
            out.max_jerk_sigma, ref, rtol=1e-10, atol=1e-12 * ref.max(), err_msg=f"{mask}"
        )
