"""hyperkin_ros.pipeline: the one per-link computation.

Its two implementations (the compiled pass, the default with numba, and the numpy reference
``reference_pass``) agree to rounding, and both equal values computed independently from
``KinematicModel.motion_fields`` and ``bounds.field_bounds`` / ``check_limits``, on several
robots, orders, link selections and limits."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hyperkin_ros import _jit, pipeline
from hyperkin_ros.bounds import check_limits, field_bounds, prepare_geometry
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf

URDF = Path(__file__).parent / "urdf"
ROBOTS = {
    "iiwa": str(bundled_urdf()),
    "primitives": str(URDF / "primitives.urdf"),
    "prismatic_rpy": str(URDF / "prismatic_rpy.urdf"),
    "dual_arm": str(URDF / "dual_arm.urdf"),
}


RESOLVER = {"hyperkin_test": str(URDF)}  # package:// meshes of the test robots


@pytest.fixture(scope="module", params=sorted(ROBOTS))
def robot(request):
    model = KinematicModel.from_urdf(ROBOTS[request.param])
    prepare_geometry(model, resolver=RESOLVER)  # (cached per model; Workspace takes it below)
    return model


def _workspace(model, order, **kw):
    return pipeline.Workspace(
        model, order, geometry=prepare_geometry(model, resolver=RESOLVER), **kw
    )


def _sample(model, order, batch, seed):
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(model.lower), model.lower, -np.pi)
    hi = np.where(np.isfinite(model.upper), model.upper, np.pi)
    return rng.uniform(lo, hi, (batch, model.dof)), rng.uniform(-3, 3, (batch, order, model.dof))


def _limits(model):
    """A global jerk limit plus one per-link override and one unlimited link."""
    names = model.link_names
    return {"jerk": 4.0, "link_jerk": {names[1]: 0.5, names[-1]: np.inf}}


@pytest.mark.parametrize("order", [1, 2, 3, 5])
def test_outputs_equal_an_independent_computation(robot, order):
    q, d = _sample(robot, order, 17, order)
    links = list(robot.link_names[1:][::-1][:4])  # a non-contiguous selection, reversed
    ws = _workspace(robot, order, links=links, jerk_limits=_limits(robot))
    out = pipeline.link_outputs(ws, q, d)
    f = robot.motion_fields(q, d)
    sel = [robot.link_names.index(x) for x in links]
    t = f.pose[:, sel][..., :3, 3]
    assert out.link_names == tuple(links)
    np.testing.assert_array_equal(out.phi, f.phi[:, sel])
    np.testing.assert_array_equal(out.a, f.a[:, sel])
    np.testing.assert_array_equal(out.position, t)
    origin = np.einsum("bljxy,bly->bljx", f.phi[:, sel], t) + f.a[:, sel]
    np.testing.assert_allclose(out.origin, origin, rtol=1e-12, atol=1e-14 * np.abs(origin).max())
    np.testing.assert_allclose(
        out.angular_velocity, f.angular_velocity()[:, sel], rtol=0, atol=1e-14
    )
    if order >= 2:
        np.testing.assert_allclose(
            out.angular_acceleration, f.angular_acceleration()[:, sel], rtol=0, atol=1e-13
        )
    else:
        assert not out.angular_acceleration.any()
    m = min(order, 3)
    b = field_bounds(robot, f, orders=tuple(range(1, m + 1)), geometry=ws.geometry)
    np.testing.assert_allclose(out.bound, b.max_norm[:, sel], rtol=1e-12, atol=1e-14)
    # the reported point carries the maximum (ties between vertices may pick another vertex)
    val = np.linalg.norm(
        np.einsum("bljxy,bljy->bljx", f.phi[:, sel, :m], out.point) + f.a[:, sel, :m], axis=-1
    )
    body = np.array(
        [x not in b.no_geometry for x in links]
    )  # links without geometry: 0 at the origin
    np.testing.assert_allclose(val[:, body], out.bound[:, body], rtol=1e-12, atol=1e-14)
    np.testing.assert_array_equal(
        out.point[:, ~body], np.broadcast_to(t[:, ~body, None], out.point[:, ~body].shape)
    )
    if order >= 3:
        chk = check_limits(b, _limits(robot))
        np.testing.assert_array_equal(out.exceeded, chk.exceeded[:, sel])
        np.testing.assert_allclose(out.margin, chk.margin[:, sel], rtol=1e-12, atol=1e-12)
        assert out.exceeded.any() and not out.exceeded.all()
        np.testing.assert_array_equal(out.any_exceeded, chk.exceeded[:, sel].any(axis=1))
    else:
        assert not out.exceeded.any() and np.isinf(out.margin).all()
    assert out.finite.all()


@pytest.mark.parametrize("order", [1, 3, 4])
def test_compiled_pass_equals_numpy_reference(robot, order):
    if not _jit.AVAILABLE:
        pytest.skip("compiled code is off (HYPERKIN_FAST=0 or no numba): nothing to compare")
    q, d = _sample(robot, order, 40, 10 + order)
    ws = _workspace(robot, order, jerk_limits=_limits(robot))
    out = pipeline.link_outputs(ws, q, d)
    ref = {k: np.empty_like(v) for k, v in ws.buffers(len(q)).items()}
    f = robot.motion_fields(q, d)
    pipeline.reference_pass(ws, f.phi, f.a, f.pose, ref)
    for key in ("position", "origin", "angular", "bound", "margin"):
        np.testing.assert_allclose(
            getattr(out, key), ref[key], rtol=1e-12, atol=1e-12, err_msg=key
        )
    for key in ("exceeded", "finite"):
        np.testing.assert_array_equal(getattr(out, key), ref[key], err_msg=key)


def test_single_sample_equals_its_row_of_a_batch():
    model = KinematicModel.from_urdf(ROBOTS["iiwa"])
    q, d = _sample(model, 3, 9, 3)
    ws = pipeline.Workspace(model, 3, jerk_limits=10.0)
    from dataclasses import fields

    res = pipeline.link_outputs(ws, q, d)
    batch = {
        f.name: np.copy(getattr(res, f.name))
        for f in fields(res)
        if isinstance(getattr(res, f.name), np.ndarray)
    }
    for i in (0, 4, 8):
        one = pipeline.link_outputs(ws, q[i], d[i])
        for k, v in batch.items():
            got = getattr(one, k)
            np.testing.assert_array_equal(
                got if k == "limit" else got[0], v if k == "limit" else v[i], err_msg=k
            )


def test_overflow_is_not_finite_and_never_raises():
    model = KinematicModel.from_urdf(ROBOTS["iiwa"])
    q, d = _sample(model, 3, 4, 5)
    d[2] *= 1e300
    out = pipeline.link_outputs(pipeline.Workspace(model, 3), q, d)
    assert out.finite.tolist() == [True, True, False, True]


def test_bad_workspace_settings_are_refused_with_a_reason():
    model = KinematicModel.from_urdf(ROBOTS["iiwa"])
    with pytest.raises(ValueError, match="not in the robot model"):
        pipeline.Workspace(model, 3, links=["nope"])
    with pytest.raises(ValueError, match="duplicates"):
        pipeline.Workspace(model, 3, links=["iiwa_link_1", "iiwa_link_1"])
    with pytest.raises(ValueError, match="order"):
        pipeline.Workspace(model, 0)
    with pytest.raises(ValueError, match="jerk limits only"):
        pipeline.Workspace(model, 3, jerk_limits={"speed": 1.0})
    with pytest.raises(ValueError, match="unknown links"):
        pipeline.Workspace(model, 3, jerk_limits={"link_jerk": {"nope": 1.0}})
    ws = pipeline.Workspace(model, 3)
    with pytest.raises(ValueError, match="3 rows"):
        pipeline.link_outputs(ws, np.zeros(model.dof), np.zeros((2, model.dof)))


@pytest.mark.parametrize("links", [None, ["iiwa_link_7", "iiwa_link_2", "iiwa_link_ee"]])
def test_reused_arrays_equal_fresh_ones(links):
    """link_outputs(reuse=True) (the workspace's arrays, no allocation) gives what a fresh call
    gives, call after call, for a contiguous and a gathered link selection."""
    model = KinematicModel.from_urdf(ROBOTS["iiwa"])
    ws = pipeline.Workspace(model, 3, links=links, jerk_limits=2.0)
    from dataclasses import fields

    for seed in range(4):
        q, d = _sample(model, 3, 2, 20 + seed)
        fresh = pipeline.link_outputs(ws, q, d)
        reused = pipeline.link_outputs(ws, q, d, reuse=True)
        for f in fields(fresh):
            a, b = getattr(fresh, f.name), getattr(reused, f.name)
            if isinstance(a, np.ndarray):
                np.testing.assert_array_equal(a, b, err_msg=f.name)


@pytest.mark.parametrize("links", [None, ["iiwa_link_7", "iiwa_link_2"]])
def test_reused_large_batches_share_one_growing_set_of_arrays(links):
    """Batches above SMALL_BATCH (the bag analysis's chunks) reuse views of one set of arrays
    that grows to the largest batch: every size gives what a fresh call gives, a smaller large
    batch writes into the arrays of the larger one (no new allocation), small batches keep their
    own arrays."""
    model = KinematicModel.from_urdf(ROBOTS["iiwa"])
    ws = pipeline.Workspace(model, 3, links=links, jerk_limits=2.0)
    from dataclasses import fields

    big = pipeline.SMALL_BATCH + 1
    seen = {}
    for seed, batch in enumerate((big, 3 * big, big + 7, 3 * big, 5)):
        q, d = _sample(model, 3, batch, 40 + seed)
        fresh = pipeline.link_outputs(ws, q, d)
        reused = pipeline.link_outputs(ws, q, d, reuse=True)
        assert reused.bound.shape[0] == batch
        for f in fields(fresh):
            a, b = getattr(fresh, f.name), getattr(reused, f.name)
            if isinstance(a, np.ndarray):
                np.testing.assert_array_equal(a, b, err_msg=f"{f.name} at batch {batch}")
        seen[batch] = ws.reused(batch)[2]  # (what reuse=True writes into when compiled)
        assert seen[batch].bound.shape[0] == batch
    largest = seen[3 * big]
    assert np.shares_memory(seen[big + 7].bound, largest.bound)
    assert np.shares_memory(seen[big + 7].finite, largest.finite)
    assert np.shares_memory(seen[big + 7].phi, largest.phi) == (links is None)  # (a gather: own)
    assert not np.shares_memory(seen[5].bound, largest.bound)
