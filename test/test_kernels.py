"""The compute kernels: the vertex sweep of ``_link_kernel.link_pass`` gives bit-identical outputs
to the branch-and-bound search it replaced (a frozen copy: test/reference_link_pass.py) and the
same bounds as an independent numpy brute force over the world vertices, on the bundled iiwa and
the robots of test/urdf, orders 1–5, arbitrary subsets of bounded orders, fields over many scales,
exact ties (a robot at rest, zero fields) and overflow.  (That any split of a batch over threads
gives the same outputs: test/test_bag_batching.py.)"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from hyperkin_ros import _jit
from hyperkin_ros.bounds import prepare_geometry
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf

pytestmark = pytest.mark.skipif(
    not _jit.AVAILABLE, reason="compiled code is off (HYPERKIN_FAST=0 or no numba)"
)

URDF = Path(__file__).parent / "urdf"
RESOLVER = {"hyperkin_test": str(URDF)}
ROBOTS = {
    "iiwa": str(bundled_urdf()),
    **{
        name: str(URDF / f"{name}.urdf")
        for name in (
            "primitives",
            "prismatic_rpy",
            "dual_arm",
            "panda_like",
            "ur5_like",
            "planar_2r",
            "bounds_cases",
        )
    },
}


@pytest.fixture(scope="module", params=sorted(ROBOTS))
def robot(request):
    model = KinematicModel.from_urdf(ROBOTS[request.param])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # (ur5_like's meshes: the fallback capsules)
        geometry = prepare_geometry(model, resolver=RESOLVER, missing_mesh="warn")
    return model, geometry


def _states(model, order, batch, seed):
    """Joint jets over many scales: every 7th sample at rest (all fields zero: exact ties
    between the vertices), others scaled by 1e-6 .. 1e4."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, (batch, model.dof))
    d = rng.normal(size=(batch, order, model.dof))
    d *= 10.0 ** rng.uniform(-6, 4, (batch, 1, 1))
    d[::7] = 0.0
    return q, d


def _run(kernel, pack, fields, sel, bound_col, lim, check, jerk_col):
    b, n = fields.a.shape[0], fields.a.shape[2]
    s, m = len(sel), int((bound_col >= 0).sum())
    out = dict(
        position=np.full((b, s, 3), 7.0),
        origin=np.full((b, s, n, 3), 7.0),
        angular=np.zeros((b, s, 2, 3)),
        bound=np.full((b, s, m), 7.0),
        point=np.full((b, s, m, 3), 7.0),
        exceeded=np.zeros((b, s), np.bool_),
        margin=np.full((b, s), 7.0),
        finite=np.zeros(b, np.bool_),
    )
    kernel(
        fields.phi,
        fields.a,
        fields.pose,
        sel,
        *pack,
        bound_col,
        lim,
        check,
        jerk_col,
        *out.values(),
    )
    return out


def _columns(n, orders):
    col = np.full(n, -1, np.int64)
    col[np.asarray(orders) - 1] = np.arange(len(orders))
    return col


def _brute_force(fields, geometry, sel, orders):
    """max over the world vertices w of |a_j + Φ_j w| (numpy, no kernel code) and the size of
    its terms, max |a_j| + |Φ_j| |w| (the scale of its rounding): (B, S, m) each."""
    out = np.empty((fields.a.shape[0], len(sel), len(orders)))
    size = np.empty_like(out)
    for i, l in enumerate(sel):
        v = np.asarray(geometry.shapes.vertices[l], float)
        pose = fields.pose[:, l]
        w = np.einsum("bxy,ky->bkx", pose[:, :3, :3], v) + pose[:, None, :3, 3]
        for c, j in enumerate(orders):
            e = np.einsum("bxy,bky->bkx", fields.phi[:, l, j - 1], w) + fields.a[:, l, j - 1, None]
            out[:, i, c] = np.sqrt((e * e).sum(-1)).max(-1)
            t = np.einsum("bxy,bky->bkx", np.abs(fields.phi[:, l, j - 1]), np.abs(w))
            size[:, i, c] = np.linalg.norm(t + np.abs(fields.a[:, l, j - 1, None]), axis=-1).max(
                -1
            )
    return out, size


@pytest.mark.parametrize("order", [1, 3, 5])
def test_sweep_is_bit_identical_to_the_branch_and_bound(robot, order):
    from hyperkin_ros import _link_kernel

    import reference_link_pass as old

    model, geometry = robot
    q, d = _states(model, order, 250, order)
    fields = model.motion_fields(q, d)
    sel = np.arange(1, len(model.link_names), dtype=np.int64)[::-1].copy()
    lim = np.linspace(0.1, 50.0, len(sel))
    for orders in (
        {1: (1,), 2: (1, 2)}.get(order, (1, 2, 3)),
        (order,),
        tuple(range(1, order + 1)),
    ):
        col = _columns(order, orders)
        args = (
            fields,
            sel,
            col,
            lim,
            order >= 3 and 3 in orders,
            int(col[2]) if order >= 3 else -1,
        )
        new = _run(_link_kernel.link_pass, _link_kernel.pack(geometry), *args)
        ref = _run(old.link_pass, old.pack(geometry), *args)
        for key in new:
            np.testing.assert_array_equal(new[key], ref[key], err_msg=f"{key} orders {orders}")
        assert new["finite"].all()
        brute, size = _brute_force(fields, geometry, sel, orders)  # (both round relative to
        # the size of the terms; the search ranks vertices by |c + M v|² − |c|²)
        assert (np.abs(new["bound"] - brute) <= 1e-12 * size).all()


def test_ties_take_the_lowest_vertex_and_overflow_matches(robot):
    """At rest every vertex ties (value 0): the point is the first vertex, as numpy's argmax;
    fields that overflow give what the old search gave (NaN or inf, finite False), but for the
    point of a bound whose every vertex value is NaN: the old search took the first vertex of its
    first cluster, the sweep takes the link's first vertex (as numpy's argmax)."""
    from hyperkin_ros import _link_kernel

    import reference_link_pass as old

    model, geometry = robot
    q, d = _states(model, 3, 40, 9)
    d[:20] = 0.0
    d[30:] *= 10.0 ** np.linspace(100, 300, 10)[:, None, None]
    fields = model.motion_fields(q, d)
    sel = np.arange(len(model.link_names), dtype=np.int64)
    col = _columns(3, (1, 2, 3))
    args = (fields, sel, col, np.full(len(sel), 1.0), True, 2)
    new = _run(_link_kernel.link_pass, _link_kernel.pack(geometry), *args)
    ref = _run(old.link_pass, old.pack(geometry), *args)
    nan = ~np.isfinite(ref["bound"])  # (the recomputed value at that vertex: inf or NaN)
    new["point"][nan], ref["point"][nan] = 0.0, 0.0
    for key in new:
        np.testing.assert_array_equal(new[key], ref[key], err_msg=key)
    first = np.array([np.asarray(geometry.shapes.vertices[l], float)[0] for l in sel])
    g = fields.pose[:20]  # R v + t, summed in the kernel's order
    world = np.stack(
        [
            g[..., r, 0] * first[:, 0]
            + g[..., r, 1] * first[:, 1]
            + g[..., r, 2] * first[:, 2]
            + g[..., r, 3]
            for r in range(3)
        ],
        axis=-1,
    )
    np.testing.assert_array_equal(new["point"][:20], np.repeat(world[:, :, None], 3, axis=2))
    assert not new["finite"][30:].all()


def test_the_maximum_at_any_vertex_is_found(robot):
    """Fields whose maximum is at each vertex in turn (a pure translation plus a radial
    component pointing at that vertex): the sweep visits every vertex, the last included."""
    from hyperkin_ros import _link_kernel

    model, geometry = robot
    pack = _link_kernel.pack(geometry)
    for l in range(len(model.link_names)):
        v = np.asarray(geometry.shapes.vertices[l], float)
        k = len(v)
        fields = model.motion_fields(np.zeros((k, model.dof)), np.zeros((k, 3, model.dof)))
        fields.pose[:] = np.eye(4)
        fields.phi[:, l, :] = np.eye(3)  # a_j + Φ_j w = w − v_x for sample x: |w − v_x| …
        fields.a[:, l, :] = -v[::-1, None, :] * 1.5  # … largest at the vertex farthest from
        out = _run(  # 1.5 v_x (for a hull vertex of a convex set: the one opposite)
            _link_kernel.link_pass,
            pack,
            fields,
            np.array([l], np.int64),
            _columns(3, (1, 2, 3)),
            np.ones(1),
            False,
            -1,
        )
        w = v[None, :, :]
        e = w - 1.5 * v[::-1, None, :]
        expect = np.sqrt((e * e).sum(-1)).max(-1)
        np.testing.assert_allclose(out["bound"][:, 0, 2], expect, rtol=1e-14)
