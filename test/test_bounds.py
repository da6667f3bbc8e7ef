"""Tests of hyperkin_ros.bounds: rigour, tightness, exactness, analytic cases, errors, limits.

Geometry is sampled here independently of hyperkin_ros.geometry (points drawn
inside / on the URDF primitives themselves, the STL read by a small parser),
and the field at a point is evaluated directly as a_j + Φ_j r.

Both evaluation paths of field_bounds run every test, chosen by the public switch only: this
process runs the compiled one (numba, the default) and test_this_file_on_the_numpy_path runs the
file again with HYPERKIN_FAST=0 (or, when this process is the HYPERKIN_FAST=0 run, it is the
numpy one); test_compiled_and_numpy_paths_agree compares the two paths' numbers.
"""

from __future__ import annotations

import gc
import math
import os
import re
from pathlib import Path

import numpy as np
import pytest

from hyperkin_ros import bounds as hb
from hyperkin_ros.bounds import Limits, check_limits, field_bounds, prepare_geometry
from hyperkin_ros.geometry import CYLINDER_OVERSHOOT, SPHERE_OVERSHOOT
from hyperkin_ros.kinematics import KinematicModel

ROOT = Path(__file__).resolve().parents[1]
IIWA = ROOT / "config" / "urdf" / "iiwa7.urdf"
PRIMS = ROOT / "test" / "urdf" / "primitives.urdf"
CASES = ROOT / "test" / "urdf" / "bounds_cases.urdf"
WEDGE = ROOT / "test" / "urdf" / "meshes" / "wedge.stl"
RESOLVER = {"hyperkin_test": str(ROOT / "test" / "urdf")}
REL = 1e-12  # floating-point slack of "never exceeds"
GAP = (
    1e-4  # dense surface samples of curved shapes fall short of the true maximum by less than this
)


@pytest.fixture(scope="module")
def iiwa():
    return KinematicModel.from_urdf(IIWA)


@pytest.fixture(scope="module")
def prims():
    return KinematicModel.from_urdf(PRIMS)


@pytest.fixture(scope="module")
def cases():
    return KinematicModel.from_urdf(CASES)


def read_ascii_stl(path) -> np.ndarray:
    pts = [
        [float(x) for x in line.split()[1:4]]
        for line in open(path)
        if line.strip().startswith("vertex")
    ]
    return np.unique(np.array(pts), axis=0)


def random_state(model, rng, n, batch=None, scale=2.0):
    shape = (model.dof,) if batch is None else (batch, model.dof)
    q = rng.uniform(-2.0, 2.0, shape)
    d = rng.normal(scale=scale, size=shape[:-1] + (n, model.dof))
    return q, d


def _origin(elem):
    return np.eye(4) if elem.origin is None else np.asarray(elem.origin, float)


def sample_element(elem, count, rng, surface=False):
    """Points (link frame) inside (or on the surface of) one URDF geometry element."""
    g = elem.geometry
    if g.box is not None:
        h = 0.5 * np.asarray(g.box.size, float)
        p = rng.uniform(-1, 1, (count, 3))
        if surface:
            axis = rng.integers(0, 3, count)
            p[np.arange(count), axis] = rng.choice([-1.0, 1.0], count)
            p[:8] = [[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]  # the corners
        p *= h
    elif g.cylinder is not None:
        r, length = g.cylinder.radius, g.cylinder.length
        ang = rng.uniform(0, 2 * np.pi, count)
        rad = r * (np.ones(count) if surface else np.sqrt(rng.uniform(0, 1, count)))
        z = rng.uniform(-0.5, 0.5, count) * length
        if surface:  # rim circles (where maxima of a convex function over a cylinder lie) and side
            z[: count // 2] = rng.choice([-0.5, 0.5], count // 2) * length
        p = np.stack([rad * np.cos(ang), rad * np.sin(ang), z], axis=1)
    elif g.sphere is not None:
        u = rng.normal(size=(count, 3))
        u /= np.linalg.norm(u, axis=1)[:, None]
        rad = np.ones(count) if surface else np.cbrt(rng.uniform(0, 1, count))
        p = u * (rad * g.sphere.radius)[:, None]
    elif g.mesh is not None:
        scale = np.broadcast_to(
            np.asarray(g.mesh.scale if g.mesh.scale is not None else 1.0, float), (3,)
        )
        v = read_ascii_stl(WEDGE) * scale  # the test URDFs only use the (convex) wedge
        if surface:
            p = v[rng.integers(0, len(v), count)]
        else:
            p = rng.dirichlet(np.ones(len(v)) * 0.5, count) @ v
    else:
        raise AssertionError("unknown geometry")
    o = _origin(elem)
    return p @ o[:3, :3].T + o[:3, 3]


def link_elements(model, name):
    link = {l.name: l for l in model.urdf.robot.links}[name]
    return link.collisions or link.visuals


def field_norms(fields, s, l, points_world):
    """|a_j + Φ_j r| for every point (P, n) of link l, sample s (or single if s is None)."""
    phi = fields.phi[l] if s is None else fields.phi[s, l]
    a = fields.a[l] if s is None else fields.a[s, l]
    return np.linalg.norm(np.einsum("jab,pb->pja", phi, points_world) + a, axis=-1)


def to_world(pose, pts):
    return pts @ pose[:3, :3].T + pose[:3, 3]


def capsule_tol(b):
    return b.overshoot


# ------------------------------------------------------------------------------ API


def test_api_shapes_and_no_geometry(iiwa):
    rng = np.random.default_rng(0)
    f = iiwa.motion_fields(*random_state(iiwa, rng, 3))
    b = iiwa.field_bounds(f)
    assert b.link_names == f.link_names == iiwa.link_names
    assert b.max_norm.shape == (len(iiwa.link_names), 3)
    assert b.argmax.shape == (len(iiwa.link_names), 3, 3)
    assert b.orders == (1, 2, 3)
    assert b.no_geometry == ("iiwa_link_ee",)
    ee = iiwa.link_names.index("iiwa_link_ee")  # no geometry, no child joint: its origin point
    np.testing.assert_allclose(b.max_norm[ee], np.linalg.norm(f.origin()[ee], axis=-1), rtol=1e-12)
    assert np.all(b.max_norm[ee] > 0)
    assert b.source[ee] == "none" and b.source[1] == "collision"
    assert np.all(b.max_norm[0] == 0.0)  # the root never moves
    assert np.all(b.max_norm[1:ee] > 0)
    np.testing.assert_array_equal(b.jerk, b.max_norm[:, 2])
    assert set(b.as_dict()) == set(iiwa.link_names)
    # the bound is the field norm at the reported point
    for l in range(1, ee):
        for j in range(3):
            val = np.linalg.norm(f.phi[l, j] @ b.argmax[l, j] + f.a[l, j])
            assert val == pytest.approx(b.max_norm[l, j], rel=1e-12)


def test_geometry_is_cached_per_model(iiwa):
    g1 = prepare_geometry(iiwa)
    assert prepare_geometry(iiwa) is g1
    assert prepare_geometry(iiwa, capsule_radius=0.07) is not g1
    m = KinematicModel.from_urdf(IIWA)
    prepare_geometry(m)
    assert m in hb._CACHE
    gc.collect()  # models other tests left behind must not be counted below
    n_before = len(hb._CACHE)
    del m
    gc.collect()
    assert len(hb._CACHE) == n_before - 1


def test_orders_subset_is_the_same_numbers(iiwa):
    rng = np.random.default_rng(1)
    f = iiwa.motion_fields(*random_state(iiwa, rng, 4))
    full = iiwa.field_bounds(f)
    jerk = iiwa.field_bounds(f, orders=[3])
    assert jerk.orders == (3,) and jerk.max_norm.shape == (len(iiwa.link_names), 1)
    np.testing.assert_array_equal(jerk.norm(3), full.norm(3))
    np.testing.assert_array_equal(jerk.point(3), full.point(3))
    sub = iiwa.field_bounds(f, orders=(4, 1))
    np.testing.assert_array_equal(sub.max_norm, full.max_norm[:, [3, 0]])
    assert iiwa.field_bounds(f, orders=2).orders == (2,)
    with pytest.raises(ValueError, match="order 2 was not computed"):
        jerk.norm(2)
    for bad in ([5], [0], [], [3, 3]):
        with pytest.raises(ValueError):
            iiwa.field_bounds(f, orders=bad)


def test_batched_equals_single(iiwa, prims):
    rng = np.random.default_rng(2)
    for model, kw in ((iiwa, {}), (prims, {"resolver": RESOLVER})):
        q, d = random_state(model, rng, 3, batch=9)  # >= _BUCKET_MIN_BATCH: the bucketed path
        fb = model.motion_fields(q, d)
        bb = model.field_bounds(fb, **kw)
        assert bb.batched and bb.max_norm.shape == (9, len(model.link_names), 3)
        for s in range(9):
            bs = model.field_bounds(model.motion_fields(q[s], d[s]), **kw)
            np.testing.assert_allclose(bb.max_norm[s], bs.max_norm, rtol=1e-13, atol=1e-15)
            np.testing.assert_allclose(bb.argmax[s], bs.argmax, rtol=1e-13, atol=1e-15)


def test_large_batch_is_chunked_consistently(iiwa, monkeypatch):
    rng = np.random.default_rng(3)
    fb = iiwa.motion_fields(*random_state(iiwa, rng, 3, batch=50))
    whole = iiwa.field_bounds(fb)
    monkeypatch.setattr(hb, "_CHUNK_ELEMENTS", 1)  # one sample per chunk
    chunked = iiwa.field_bounds(fb)
    np.testing.assert_array_equal(whole.max_norm, chunked.max_norm)
    np.testing.assert_array_equal(whole.argmax, chunked.argmax)


@pytest.mark.parametrize("which", ["iiwa", "prims"])
def test_bucketed_and_padded_batch_paths_agree(which, iiwa, prims, monkeypatch):
    model = {"iiwa": iiwa, "prims": prims}[which]
    g = prepare_geometry(model, resolver=RESOLVER)
    assert len(g.buckets) >= 2  # both models have links of very different vertex counts
    rng = np.random.default_rng(4)
    fb = model.motion_fields(*random_state(model, rng, 4, batch=40))
    for orders in (None, [3], [4, 2]):
        monkeypatch.setattr(hb, "_BUCKET_MIN_BATCH", 1)
        bucketed = model.field_bounds(fb, orders=orders, geometry=g)
        monkeypatch.setattr(hb, "_BUCKET_MIN_BATCH", 10**9)
        padded = model.field_bounds(fb, orders=orders, geometry=g)
        np.testing.assert_allclose(bucketed.max_norm, padded.max_norm, rtol=1e-14, atol=1e-300)
        none = [model.link_names.index(n) for n in g.no_geometry]
        # the reported points carry the maxima (ties may pick different vertices)
        for s, l, j in np.ndindex(*bucketed.max_norm.shape):
            if l in none:
                continue
            p1 = bucketed.argmax[s, l, j]
            v1 = np.linalg.norm(
                fb.phi[s, l, bucketed.orders[j] - 1] @ p1 + fb.a[s, l, bucketed.orders[j] - 1]
            )
            assert v1 == pytest.approx(padded.max_norm[s, l, j], rel=1e-12, abs=1e-300)
        ords = np.asarray(bucketed.orders) - 1  # links without geometry: the field at their origin
        at_origin = np.linalg.norm(fb.origin()[:, none][:, :, ords], axis=-1)
        np.testing.assert_allclose(bucketed.max_norm[:, none], at_origin, rtol=1e-12, atol=1e-300)
        np.testing.assert_array_equal(bucketed.argmax[:, none], padded.argmax[:, none])


def _numbers_in_subprocess(tmp_path, fast: str) -> dict:
    """test/bounds_paths.py's numbers from a fresh process with HYPERKIN_FAST=``fast``."""
    import subprocess
    import sys

    out = tmp_path / f"fast{fast}.npz"
    env = dict(os.environ, HYPERKIN_FAST=fast)
    proc = subprocess.run(
        [sys.executable, str(ROOT / "test" / "bounds_paths.py"), str(out)],
        env=env,
        cwd=str(ROOT),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    with np.load(out) as data:
        return {k: data[k] for k in data.files}


def test_compiled_and_numpy_paths_agree(tmp_path):
    """The compiled pass against the numpy evaluation, switched by HYPERKIN_FAST only (the other
    path runs in a subprocess): the same maxima to 1e-12 relative on three robots, orders
    all / [3] / [5, 1] / 2, batched and single, points that carry them (on near-exact ties the
    two may pick different vertices), the field at the origin of links without geometry, NaN
    from NaN fields."""
    import importlib.util

    from hyperkin_ros import _jit

    if importlib.util.find_spec("numba") is None:
        pytest.skip("numba is not installed: there is no compiled path")
    import bounds_paths

    here = bounds_paths.path_numbers()
    other = _numbers_in_subprocess(tmp_path, "0" if _jit.AVAILABLE else "1")
    fast, ref = (here, other) if _jit.AVAILABLE else (other, here)
    assert bool(fast["compiled"]) and not bool(ref["compiled"])
    assert set(fast) == set(ref)
    checked = 0
    for robot, path in bounds_paths.MODELS.items():
        model = KinematicModel.from_urdf(str(path))
        g = prepare_geometry(model, resolver=RESOLVER)
        none = [model.link_names.index(n) for n in g.no_geometry]
        live = [i for i in range(len(model.link_names)) if i not in none]
        for kind, (q, d) in bounds_paths.states(model).items():
            fields = model.motion_fields(q, d)
            for label in bounds_paths.ORDERS:
                key = f"{robot}/{label}/{kind}"
                orders = fast[key + "/orders"]
                np.testing.assert_array_equal(orders, ref[key + "/orders"])
                f_norm, r_norm = fast[key + "/max_norm"], ref[key + "/max_norm"]
                f_pt, r_pt = fast[key + "/argmax"], ref[key + "/argmax"]
                assert f_norm.shape == r_norm.shape and f_pt.shape == r_pt.shape
                assert f_norm.shape[-2:] == (len(model.link_names), len(orders))
                scale = np.abs(r_norm).max() + 1e-300
                np.testing.assert_allclose(
                    f_norm, r_norm, rtol=1e-12, atol=1e-12 * scale, err_msg=key
                )
                for j, order in enumerate(orders):
                    val = np.linalg.norm(
                        np.einsum(
                            "...lab,...lb->...la",
                            fields.phi[..., order - 1, :, :],
                            f_pt[..., j, :],
                        )
                        + fields.a[..., order - 1, :],
                        axis=-1,
                    )
                    np.testing.assert_allclose(
                        val[..., live],
                        r_norm[..., live, j],
                        rtol=1e-12,
                        atol=1e-12 * scale,
                        err_msg=key,
                    )
                at_origin = np.linalg.norm(
                    fields.origin()[..., none, :, :][..., orders - 1, :], axis=-1
                )
                np.testing.assert_allclose(
                    f_norm[..., none, :], at_origin, rtol=1e-12, atol=1e-12 * scale
                )
                np.testing.assert_allclose(
                    r_norm[..., none, :], at_origin, rtol=1e-12, atol=1e-12 * scale
                )
                origin = np.broadcast_to(
                    fields.pose[..., :3, 3][..., none, :][..., None, :],
                    f_pt[..., none, :, :].shape,
                )
                for pts in (
                    f_pt,
                    r_pt,
                ):  # links without geometry: their frame origin (the fields of
                    # each process, which round differently)
                    np.testing.assert_allclose(
                        pts[..., none, :, :], origin, rtol=0, atol=1e-12, err_msg=key
                    )
                checked += f_norm.size
        # non-finite fields give non-finite bounds on both paths (never a finite number from NaN
        # input), the same NaN pattern on both, and the NaN stays on its link.  (The other orders
        # of the poisoned link are NaN too on both paths now: the numpy path's block-sum matmul
        # always spread 0·NaN over them, and _link_kernel documents a NaN bound per link.)
        fast_nan, ref_nan = fast[f"{robot}/nan/max_norm"], ref[f"{robot}/nan/max_norm"]
        np.testing.assert_array_equal(np.isnan(fast_nan), np.isnan(ref_nan))
        for nan in (fast_nan, ref_nan):
            assert np.isnan(nan[1, 2]) and np.isfinite(np.delete(nan, 1, axis=0)).all()
    assert checked > 5000


def test_this_file_on_the_numpy_path():
    """Every test of this file again with HYPERKIN_FAST=0 (the numpy path), in a subprocess; this
    process is the compiled run.  Skipped only when this process already is the numpy run."""
    import subprocess
    import sys

    from hyperkin_ros import _jit

    if not _jit.AVAILABLE:
        pytest.skip("this run is the HYPERKIN_FAST=0 (numpy) run")
    env = dict(os.environ, HYPERKIN_FAST="0")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            __file__,
            "-k",
            "not test_this_file_on_the_numpy_path and not test_compiled_and_numpy_paths_agree",
        ],
        env=env,
        cwd=str(ROOT),
        capture_output=True,
        text=True,
        timeout=900,
    )
    tail = proc.stdout[-3000:]
    assert proc.returncode == 0, tail + proc.stderr[-2000:]
    summary = proc.stdout.strip().splitlines()[-1]
    # every other test of the file ran and passed: nothing skipped, failed or errored
    passed = re.fullmatch(
        r"(\d+) passed, 2 deselected(, \d+ warnings?)? in [\d.]+s( \([\d:]+\))?", summary
    )
    assert passed and int(passed.group(1)) >= 40, tail


def test_fields_of_another_model_are_refused(iiwa, prims):
    f = prims.motion_fields(np.zeros(prims.dof), np.ones((3, prims.dof)))
    with pytest.raises(ValueError, match="different links"):
        field_bounds(iiwa, f)


# ------------------------------------------------------------------------------ rigour


@pytest.mark.parametrize("which", ["iiwa", "prims", "cases"])
def test_random_interior_points_never_exceed_the_bound(which, iiwa, prims, cases):
    model = {"iiwa": iiwa, "prims": prims, "cases": cases}[which]
    rng = np.random.default_rng(10)
    q, d = random_state(model, rng, 4, batch=6)
    f = model.motion_fields(q, d)
    b = model.field_bounds(f, resolver=RESOLVER)
    checked = 0
    for l, name in enumerate(model.link_names):
        elems = link_elements(model, name)
        if not elems:
            continue
        pts = np.concatenate([sample_element(e, 3000, rng) for e in elems])
        for s in range(6):
            vals = field_norms(f, s, l, to_world(f.pose[s, l], pts))  # (P, 4)
            assert np.all(vals <= b.max_norm[s, l] * (1 + REL) + 1e-300), (name, s)
            checked += vals.size
    assert checked > 100_000


@pytest.mark.parametrize("which", ["iiwa", "prims", "cases"])
def test_tight_against_dense_surface_sampling(which, iiwa, prims, cases):
    model = {"iiwa": iiwa, "prims": prims, "cases": cases}[which]
    rng = np.random.default_rng(11)
    q, d = random_state(model, rng, 4, batch=4)
    f = model.motion_fields(q, d)
    b = model.field_bounds(f, resolver=RESOLVER)
    assert np.all(b.overshoot <= 0.02)
    for l, name in enumerate(model.link_names):
        elems = link_elements(model, name)
        if not elems or l == 0:
            continue
        pts = np.concatenate([sample_element(e, 20000, rng, surface=True) for e in elems])
        for s in range(4):
            dense = field_norms(f, s, l, to_world(f.pose[s, l], pts)).max(axis=0)
            assert np.all(dense <= b.max_norm[s, l] * (1 + REL))
            gap = REL if b.overshoot[l] == 0 else GAP
            assert np.all(b.max_norm[s, l] <= (1 + b.overshoot[l]) * (1 + gap) * dense), (name, s)


def test_stated_overshoots():
    assert CYLINDER_OVERSHOOT == pytest.approx(1 / math.cos(math.pi / 24) - 1, rel=1e-12)
    assert CYLINDER_OVERSHOOT == pytest.approx(0.008629, abs=1e-6)
    assert SPHERE_OVERSHOOT == pytest.approx(0.011605, abs=1e-5)
    assert max(CYLINDER_OVERSHOOT, SPHERE_OVERSHOOT) <= 0.02


def test_sphere_polytope_contains_the_ball():
    from hyperkin_ros.geometry import hull_vertices, sphere_vertices
    from scipy.spatial import ConvexHull

    v = sphere_vertices(1.0)
    hull = ConvexHull(v)
    # facet planes n·x + c = 0 with unit n: the distance of the centre is -c
    assert np.min(-hull.equations[:, 3]) >= 1.0
    assert np.max(np.linalg.norm(v, axis=1)) == pytest.approx(1 + SPHERE_OVERSHOOT, rel=1e-12)
    assert len(hull_vertices(v)) == len(v)


def test_cylinder_overshoot_is_attained_and_never_exceeded():
    # Pure rotation about the cylinder axis: |v| = ω ρ, maximal at the rim.  The
    # prism's corners sit at R / cos(π/24), so the bound is exactly the stated worst case.
    urdf = (
        """<robot name="c"><link name="b"/><link name="c"><collision><geometry>
      <cylinder radius="0.1" length="0.2"/></geometry></collision></link>
      <joint name="j" type="continuous"><parent link="b"/><child link="c"/>"""
        '<axis xyz="0 0 1"/></joint></robot>'
    )
    m = KinematicModel.from_urdf(urdf)
    b = m.field_bounds(m.motion_fields([0.3], [[2.0]]))
    assert b.max_norm[1, 0] == pytest.approx(2.0 * 0.1 * (1 + CYLINDER_OVERSHOOT), rel=1e-11)


def test_sphere_overshoot_is_attained():
    # Rotation about x through the centre of a sphere: |v| = ω·(distance from the x axis).
    # Every polytope vertex lies at R (1 + SPHERE_OVERSHOOT) and the icosahedron's vertex
    # direction (0, 1, φ) is perpendicular to x, so the bound is exactly the stated worst case.
    urdf = (
        """<robot name="s"><link name="b"/><link name="s"><collision><geometry>
      <sphere radius="0.1"/></geometry></collision></link>
      <joint name="j" type="continuous"><parent link="b"/><child link="s"/>"""
        '<axis xyz="1 0 0"/></joint></robot>'
    )
    m = KinematicModel.from_urdf(urdf)
    b = m.field_bounds(m.motion_fields([0.0], [[1.5]]))
    assert b.max_norm[1, 0] == pytest.approx(1.5 * 0.1 * (1 + SPHERE_OVERSHOOT), rel=1e-11)
    assert b.overshoot[1] == SPHERE_OVERSHOOT


# ------------------------------------------------------------------------------ exactness


def test_boxes_and_meshes_exact_against_brute_force(cases):
    rng = np.random.default_rng(12)
    q, d = random_state(cases, rng, 4, batch=5)
    f = cases.motion_fields(q, d)
    b = cases.field_bounds(f, resolver=RESOLVER)
    arm = cases.link_names.index("arm")
    assert b.overshoot[arm] == 0.0
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    verts = []
    for e in link_elements(cases, "arm"):
        o = _origin(e)
        if e.geometry.box is not None:
            local = corners * 0.5 * np.asarray(e.geometry.box.size)
        else:
            local = read_ascii_stl(WEDGE) * np.asarray(e.geometry.mesh.scale)
        verts.append(local @ o[:3, :3].T + o[:3, 3])
    verts = np.concatenate(verts)
    for s in range(5):
        brute = field_norms(f, s, arm, to_world(f.pose[s, arm], verts)).max(axis=0)
        np.testing.assert_allclose(b.max_norm[s, arm], brute, rtol=1e-12, atol=0)


def test_primitives_box_and_mesh_link_exact(tmp_path):
    # primitives.urdf link3 without its sphere: a box and the scaled, rotated wedge mesh (the
    # mesh path is relative to the URDF file, so the variant is written beside a copy of it).
    text = PRIMS.read_text()
    sphere = (
        '<collision>\n      <origin xyz="0.26 0 0.02" rpy="0 0 0"/>\n'
        '      <geometry><sphere radius="0.02"/></geometry>\n    </collision>'
    )
    assert sphere in text and 'filename="meshes/wedge.stl"' in text
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "wedge.stl").write_bytes(WEDGE.read_bytes())
    (tmp_path / "no_sphere.urdf").write_text(text.replace(sphere, ""))
    m = KinematicModel.from_urdf(str(tmp_path / "no_sphere.urdf"))
    rng = np.random.default_rng(13)
    f = m.motion_fields(*random_state(m, rng, 4, batch=3))
    b = m.field_bounds(f, resolver=RESOLVER)
    l = m.link_names.index("link3")
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    verts = []
    for e in link_elements(m, "link3"):
        o = _origin(e)
        local = (
            corners * 0.5 * np.asarray(e.geometry.box.size)
            if e.geometry.box is not None
            else read_ascii_stl(WEDGE) * np.asarray(e.geometry.mesh.scale)
        )
        verts.append(local @ o[:3, :3].T + o[:3, 3])
    verts = np.concatenate(verts)
    assert len(verts) == 14 and b.overshoot[l] == 0.0
    for s in range(3):
        brute = field_norms(f, s, l, to_world(f.pose[s, l], verts)).max(axis=0)
        np.testing.assert_allclose(b.max_norm[s, l], brute, rtol=1e-12, atol=0)
    assert np.all(b.max_norm[:, 0] == 0)  # the root never moves


# ------------------------------------------------------------------------------ analytic


def test_constant_spin_gives_omega_rho():
    size = np.array([0.3, 0.1, 0.08])
    off = np.array([0.2, 0.05, -0.03])
    urdf = (
        f"""<robot name="s"><link name="b"/><link name="arm"><collision>
      <origin xyz="{off[0]} {off[1]} {off[2]}"/>"""
        f"""<geometry><box size="{size[0]} {size[1]} {size[2]}"/></geometry>
      </collision></link><joint name="j" type="continuous"><parent link="b"/><child link="arm"/>
      <origin xyz="0 0 0.5"/><axis xyz="0 0 1"/></joint></robot>"""
    )
    m = KinematicModel.from_urdf(urdf)
    corners = (
        np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * size / 2 + off
    )
    rho_max = np.max(np.hypot(corners[:, 0], corners[:, 1]))
    for omega, q0 in ((1.7, 0.0), (-3.0, 1.1)):
        b = m.field_bounds(m.motion_fields([q0], [[omega], [0.0], [0.0]]))
        assert b.max_norm[1, 0] == pytest.approx(abs(omega) * rho_max, rel=1e-13)
        assert b.max_norm[1, 1] == pytest.approx(omega**2 * rho_max, rel=1e-13)
        assert b.max_norm[1, 2] == pytest.approx(abs(omega) ** 3 * rho_max, rel=1e-12)
        for j in range(3):  # reached at a farthest point from the axis
            p = b.argmax[1, j]
            assert np.hypot(p[0], p[1]) == pytest.approx(rho_max, rel=1e-12)


def test_pure_translation_same_value_everywhere():
    urdf = (
        '<robot name="t"><link name="b"/><link name="slider"><collision>'
        """<origin xyz="0.1 0 0"/>
      <geometry><sphere radius="0.1"/></geometry></collision><collision>"""
        """<origin xyz="0 0.3 0" rpy="0.4 0 0"/>
      <geometry><cylinder radius="0.05" length="0.3"/></geometry></collision></link>
      <joint name="p" type="prismatic"><parent link="b"/><child link="slider"/>"""
        """<axis xyz="0.6 0 0.8"/>
      <limit lower="-1" upper="1" velocity="1" effort="1"/></joint></robot>"""
    )
    m = KinematicModel.from_urdf(urdf)
    rates = np.array([[0.4], [-1.5], [7.0], [2.5]])
    f = m.motion_fields([0.2], rates)
    b = m.field_bounds(f)
    np.testing.assert_allclose(b.max_norm[1], np.abs(rates[:, 0]), rtol=1e-14)
    rng = np.random.default_rng(14)
    pts = rng.normal(size=(500, 3))
    vals = field_norms(f, None, 1, pts)
    np.testing.assert_allclose(vals, np.broadcast_to(np.abs(rates[:, 0]), vals.shape), rtol=1e-14)


# ------------------------------------------------------------------------------ fallbacks


def test_visual_and_capsule_fallbacks(cases):
    rng = np.random.default_rng(15)
    f = cases.motion_fields(*random_state(cases, rng, 3))
    b = cases.field_bounds(f, resolver=RESOLVER)
    src = dict(zip(b.link_names, b.source))
    assert src == {"base": "capsule", "arm": "collision", "shell": "visual", "tip": "none"}
    assert b.no_geometry == ("tip",)
    shell = cases.link_names.index("shell")
    assert b.overshoot[shell] == pytest.approx(max(CYLINDER_OVERSHOOT, SPHERE_OVERSHOOT))


def _capsule_points(p0, p1, radius, count, rng):
    t = rng.uniform(0, 1, count)[:, None]
    u = rng.normal(size=(count, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    return p0 + t * (p1 - p0) + u * (radius * np.cbrt(rng.uniform(0, 1, count)))[:, None]


def test_dh_model_capsules_are_rigorous_and_tight():
    # Paper-style 3R arm with offsets d and lengths a: links get capsules from the
    # previous joint axis (DH common normal) to their origin and to the next joint axis.
    a, alpha, d = [0.0, 0.4, 0.3], [np.pi / 2, 0.0, np.pi / 2], [0.3, 0.05, 0.0]
    m = KinematicModel.from_dh(a, alpha, d)
    assert m.urdf is None
    rng = np.random.default_rng(16)
    q, dq = random_state(m, rng, 3, batch=4)
    f = m.motion_fields(q, dq)
    r = 0.04
    b = m.field_bounds(f, capsule_radius=r)
    assert b.source == ("capsule", "capsule", "capsule", "none")
    assert b.no_geometry == ("link_3",)
    # link i (1, 2) spans from joint axis i (at (-a_i, 0, 0) in its frame) to its origin
    # and on to joint axis i+1 at (0, 0, d_{i+1}).
    for i in (1, 2):
        segs = [(np.array([-a[i - 1], 0, 0]), np.zeros(3)), (np.zeros(3), np.array([0, 0, d[i]]))]
        pts = np.concatenate([_capsule_points(p0, p1, r, 3000, rng) for p0, p1 in segs])
        for s in range(4):
            vals = field_norms(f, s, i, to_world(f.pose[s, i], pts))
            assert np.all(vals <= b.max_norm[s, i] * (1 + REL))
            # end spheres
            surf = np.concatenate([p + r * _fib(20000) for seg in segs for p in seg])
            dense = field_norms(f, s, i, to_world(f.pose[s, i], surf)).max(axis=0)
            assert np.all(b.max_norm[s, i] <= (1 + SPHERE_OVERSHOOT) * (1 + GAP) * dense)


def _fib(count):
    k = np.arange(count) + 0.5
    z = 1 - 2 * k / count
    th = np.pi * (1 + 5**0.5) * k
    rr = np.sqrt(1 - z * z)
    return np.stack([rr * np.cos(th), rr * np.sin(th), z], axis=1)


_TWO_JOINTS = """<robot name="r"><link name="b"/><link name="arm"/><link name="tip"/>
  <joint name="j1" type="revolute"><parent link="b"/><child link="arm"/><origin xyz="0 0 0.2"/>
    <axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="arm"/><child link="tip"/><origin xyz="0.4 0 0.1"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" velocity="1"/></joint></robot>"""


def test_capsule_radius_scales_the_bound():
    """A link without geometry (arm: origin -> the child joint at (0.4, 0, 0.1)) gets the fallback
    capsule of radius r: for several r its bound lies between the maximum over dense points of
    the capsule's surface (the two end spheres, computed here) and (1 + SPHERE_OVERSHOOT) times
    it; under a pure spin about the base y axis the speed bound is ω·(|p| + r)..ω·(|p| + r·(1 +
    SPHERE_OVERSHOOT)), |p| the far end's distance from the axis, so it grows with r as stated."""
    m = KinematicModel.from_dh([0.3], [0.0], [0.0])
    f = m.motion_fields([0.0], [[0.0]])
    # pure: link_0 is the root (zero field), link_1 has no children: no geometry
    b = m.field_bounds(f)
    assert b.no_geometry == ("link_1",)
    with pytest.raises(ValueError, match="capsule_radius"):
        m.field_bounds(f, capsule_radius=-0.1)
    model = KinematicModel.from_urdf(_TWO_JOINTS)
    arm = model.link_names.index("arm")
    end = np.array([0.4, 0.0, 0.1])  # the child joint's origin in the arm frame
    rng = np.random.default_rng(17)
    q, d = random_state(model, rng, 3, batch=4)
    f = model.motion_fields(q, d)
    spin = model.motion_fields(
        np.array([0.3, -0.7]), np.array([[1.5, 0.0], [0.0, 0.0], [0.0, 0.0]])
    )
    # the far end's world distance from the j1 axis (world y through (0, 0, 0.2)): the spin's field
    p = to_world(spin.pose[arm], end) - np.array([0.0, 0.0, 0.2])
    rho = math.hypot(p[0], p[2])
    previous = 0.0
    for r in (0.01, 0.05, 0.2, 1.0):
        b = model.field_bounds(f, capsule_radius=r)
        assert b.source[arm] == "capsule" and b.overshoot[arm] == SPHERE_OVERSHOOT
        surface = np.concatenate([r * _fib(40000), end + r * _fib(40000)])
        for s in range(4):
            dense = field_norms(f, s, arm, to_world(f.pose[s, arm], surface)).max(axis=0)
            assert np.all(dense <= b.max_norm[s, arm] * (1 + REL)), (r, s)
            assert np.all(b.max_norm[s, arm] <= (1 + SPHERE_OVERSHOOT) * (1 + GAP) * dense), (r, s)
        v = model.field_bounds(spin, capsule_radius=r).max_norm[arm, 0]
        assert (
            1.5 * (rho + r) * (1 - REL)
            <= v
            <= 1.5 * (rho + r * (1 + SPHERE_OVERSHOOT)) * (1 + REL)
        ), (r, v)
        assert v > previous
        previous = v


# ------------------------------------------------------------------------------ meshes, errors


def _robot(geometry: str, tag="collision") -> str:
    return (
        f"""<robot name="e"><link name="b"/><link name="arm">
      <{tag}><geometry><box size="0.1 0.1 0.1"/></geometry></{tag}>
      <{tag}><origin xyz="0.1 0 0"/><geometry>{geometry}</geometry></{tag}></link>
      <joint name="j" type="continuous"><parent link="b"/><child link="arm"/>"""
        '<axis xyz="0 0 1"/></joint></robot>'
    )


@pytest.mark.parametrize(
    "geometry, pattern",
    [
        ('<sphere radius="-0.1"/>', r"link 'arm' collision\[1\] \(sphere\).*radius"),
        (
            '<cylinder radius="-0.05" length="0.2"/>',
            r"link 'arm' collision\[1\] \(cylinder\).*radius",
        ),
        (
            '<cylinder radius="0.05" length="0"/>',
            r"link 'arm' collision\[1\] \(cylinder\).*length",
        ),
        ('<box size="0 0.1 0.1"/>', r"link 'arm' collision\[1\] \(box\).*size"),
        ('<box size="0.1 0.1"/>', r"link 'arm' collision\[1\] \(box\).*3 numbers"),
    ],
)
def test_bad_geometry_names_link_and_element(geometry, pattern):
    m = KinematicModel.from_urdf(_robot(geometry))
    f = m.motion_fields([0.0], [[1.0]])
    with pytest.raises(ValueError, match=pattern):
        m.field_bounds(f)


def test_bad_visual_geometry_names_visual():
    m = KinematicModel.from_urdf(_robot('<sphere radius="0"/>', tag="visual"))
    with pytest.raises(ValueError, match=r"link 'arm' visual\[1\] \(sphere\)"):
        m.field_bounds(m.motion_fields([0.0], [[1.0]]))


def test_unreadable_mesh(tmp_path):
    bad = tmp_path / "bad.stl"
    bad.write_bytes(b"\x00\x01 not a mesh" * 7)
    m = KinematicModel.from_urdf(_robot(f'<mesh filename="file://{bad}"/>'))
    with pytest.raises(ValueError, match=r"link 'arm' collision\[1\] \(mesh .*unreadable"):
        m.field_bounds(m.motion_fields([0.0], [[1.0]]))


def test_missing_mesh_error_and_warned_fallback():
    m = KinematicModel.from_urdf(_robot('<mesh filename="package://nowhere_pkg/m.stl"/>'))
    f = m.motion_fields([0.0], [[1.0]])
    with pytest.raises(ValueError, match=r"link 'arm' collision\[1\] \(mesh\).*not found"):
        m.field_bounds(f)
    with pytest.warns(RuntimeWarning, match=r"link 'arm' collision\[1\].*fallback capsule"):
        b = m.field_bounds(f, missing_mesh="warn")
    # the box (half-diagonal in xy 0.05·√2) and the fallback sphere of 0.05 m at the origin
    assert b.max_norm[1, 0] == pytest.approx(0.05 * math.sqrt(2), rel=1e-12)
    with pytest.raises(ValueError, match="missing_mesh"):
        m.field_bounds(f, missing_mesh="ignore")


def test_mesh_scale_and_resolvers(tmp_path, monkeypatch):
    base = _robot('<mesh filename="package://hyperkin_test/meshes/wedge.stl" scale="2 2 2"/>')
    m = KinematicModel.from_urdf(base)
    f = m.motion_fields([0.0], [[1.0]])
    by_dict = m.field_bounds(f, resolver=RESOLVER)
    seen = []

    def call(uri):
        seen.append(uri)
        return str(WEDGE)

    by_call = m.field_bounds(f, resolver=call)
    assert seen == ["package://hyperkin_test/meshes/wedge.stl"]
    np.testing.assert_array_equal(by_dict.max_norm, by_call.max_norm)
    # farthest point from the z axis: the box corner (0.0707) or the wedge tip at x=0.1+0.2,
    # y=±0.04
    expect = max(0.05 * math.sqrt(2), math.hypot(0.1 + 2 * 0.1, 2 * 0.02))
    assert by_dict.max_norm[1, 0] == pytest.approx(expect, rel=1e-12)
    # ROS lookups: AMENT_PREFIX_PATH/<prefix>/share/<pkg> and ROS_PACKAGE_PATH/<pkg>
    share = tmp_path / "prefix" / "share" / "hyperkin_test" / "meshes"
    share.mkdir(parents=True)
    (share / "wedge.stl").write_bytes(WEDGE.read_bytes())
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path / "prefix"))
    m2 = KinematicModel.from_urdf(base)
    np.testing.assert_array_equal(m2.field_bounds(f).max_norm, by_dict.max_norm)
    monkeypatch.setenv("AMENT_PREFIX_PATH", "")
    monkeypatch.setenv("ROS_PACKAGE_PATH", str(tmp_path / "prefix" / "share"))
    m3 = KinematicModel.from_urdf(base)
    np.testing.assert_array_equal(m3.field_bounds(f).max_norm, by_dict.max_norm)


def test_relative_mesh_path_is_relative_to_the_urdf(tmp_path):
    (tmp_path / "w.stl").write_bytes(WEDGE.read_bytes())
    path = tmp_path / "r.urdf"
    path.write_text(_robot('<mesh filename="w.stl"/>'))
    m = KinematicModel.from_urdf(str(path))
    b = m.field_bounds(m.motion_fields([0.0], [[1.0]]))
    assert b.max_norm[1, 0] == pytest.approx(math.hypot(0.2, 0.02), rel=1e-12)


# ------------------------------------------------------------------------------ limits


def _bounds_for_limits(iiwa, batch=None):
    rng = np.random.default_rng(20)
    return iiwa.field_bounds(iiwa.motion_fields(*random_state(iiwa, rng, 3, batch=batch)))


def test_check_limits_global_and_per_link(iiwa):
    b = _bounds_for_limits(iiwa)
    jerk = b.norm(3)
    limit = float(np.median(jerk[1:-1]))
    r = check_limits(b, {"jerk": limit})
    np.testing.assert_array_equal(r.exceeded, jerk > limit)
    np.testing.assert_allclose(r.margin, limit - jerk)
    assert r.any_exceeded is True
    assert r.exceeded_links() == [n for n, v in zip(b.link_names, jerk) if v > limit]
    # per-link override, inf = unlimited for that link
    worst = b.link_names[int(np.argmax(jerk))]
    r2 = check_limits(b, Limits(jerk=1e9, link_jerk={worst: 0.5 * jerk.max()}))
    assert r2.exceeded_links() == [worst]
    assert r2.margin[b.link_names.index(worst)] == pytest.approx(-0.5 * jerk.max())
    r3 = check_limits(b, Limits(jerk=limit, link_jerk={n: math.inf for n in b.link_names}))
    assert not r3.any_exceeded and np.all(np.isinf(r3.margin))
    assert not check_limits(b, {}).any_exceeded
    alias = check_limits(b, {"jerk_limit": limit, "jerk_limits": {worst: math.inf}})
    np.testing.assert_array_equal(
        alias.exceeded, (jerk > limit) & (np.array(b.link_names) != worst)
    )
    assert not check_limits(b, jerk.max()).any_exceeded  # equal is not exceeded


def test_check_limits_speed_and_acceleration(iiwa):
    b = _bounds_for_limits(iiwa)
    v, acc = b.norm(1), b.norm(2)
    r = check_limits(
        b, Limits(speed=0.25, acceleration=math.inf, link_acceleration={"iiwa_link_7": 0.1})
    )
    np.testing.assert_allclose(r.margins[1], 0.25 - v)
    np.testing.assert_array_equal(r.exceeded_by_order[1], v > 0.25)
    l7 = b.link_names.index("iiwa_link_7")
    assert r.exceeded_by_order[2][l7] == (acc[l7] > 0.1)
    assert np.isinf(r.margins[2][0])
    assert 3 not in r.margins and np.all(np.isinf(r.margin))
    np.testing.assert_array_equal(r.exceeded, (v > 0.25) | r.exceeded_by_order[2])


def test_check_limits_batched(iiwa):
    b = _bounds_for_limits(iiwa, batch=5)
    lim = float(np.median(b.norm(3)))
    r = check_limits(b, {"jerk": lim})
    assert r.exceeded.shape == (5, len(b.link_names)) and r.any_exceeded.shape == (5,)
    np.testing.assert_array_equal(r.any_exceeded, (b.norm(3) > lim).any(axis=1))


def test_check_limits_errors(iiwa):
    b = _bounds_for_limits(iiwa)
    with pytest.raises(ValueError, match="unknown links"):
        check_limits(b, {"link_jerk": {"nope": 1.0}})
    with pytest.raises(ValueError, match=">= 0"):
        check_limits(b, {"jerk": -1.0})
    with pytest.raises(ValueError, match=">= 0"):
        check_limits(b, {"jerk": float("nan")})
    with pytest.raises(ValueError, match="unknown limit"):
        check_limits(b, {"jerkk": 1.0})
    jerk_only = iiwa.field_bounds(iiwa.motion_fields(np.zeros(7), np.ones((3, 7))), orders=[3])
    assert check_limits(jerk_only, {"jerk": 1.0}).margin.shape == (len(b.link_names),)
    with pytest.raises(ValueError, match="no order 1"):
        check_limits(jerk_only, {"speed": 1.0})


# ---------------------------------------------------------------- capsule fallback on URDFs


@pytest.mark.parametrize("name", ["dual_arm", "panda_like", "planar_2r", "prismatic_rpy"])
def test_urdf_capsule_fallback_rigorous_and_tight(name):
    # these test robots carry no geometry: every link with children gets the capsules from
    # its origin to its children's joint origins; leaves have no geometry
    model = KinematicModel.from_urdf(ROOT / "test" / "urdf" / f"{name}.urdf")
    r = 0.03
    rng = np.random.default_rng(30)
    q, d = random_state(model, rng, 4, batch=3)
    f = model.motion_fields(q, d)
    b = model.field_bounds(f, capsule_radius=r)
    children = {
        i: [c for c in range(1, len(model.link_names)) if model.parent[c] == i]
        for i in range(len(model.link_names))
    }
    assert set(b.no_geometry) == {model.link_names[i] for i, c in children.items() if not c}
    for i, kids in children.items():
        if not kids:
            continue
        assert b.source[i] == "capsule"
        ends = [model.origin[c][:3, 3] for c in kids]
        inside = np.concatenate([_capsule_points(np.zeros(3), e, r, 2000, rng) for e in ends])
        # a capsule is the hull of its two end balls: the maximum is on one of their surfaces
        surf = np.concatenate(
            [np.zeros(3) + r * _fib(20000)] + [e + r * _fib(20000) for e in ends]
        )
        for s in range(3):
            vals = field_norms(f, s, i, to_world(f.pose[s, i], inside))
            assert np.all(vals <= b.max_norm[s, i] * (1 + REL) + 1e-300)
            if i == 0:
                continue
            dense = field_norms(f, s, i, to_world(f.pose[s, i], surf)).max(axis=0)
            assert np.all(dense <= b.max_norm[s, i] * (1 + REL))
            assert np.all(b.max_norm[s, i] <= (1 + SPHERE_OVERSHOOT) * (1 + GAP) * dense)


def test_flat_mesh_is_exact(tmp_path):
    # a single triangle: degenerate for a 3-D hull, still exact (its three vertices)
    tri = np.array([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0], [0.05, 0.05, 0.0]])
    stl = tmp_path / "tri.stl"
    stl.write_text(
        "solid t\n facet normal 0 0 1\n  outer loop\n"
        + "".join(f"   vertex {x} {y} {z}\n" for x, y, z in tri)
        + "  endloop\n endfacet\nendsolid t\n"
    )
    urdf = (
        f"""<robot name="t"><link name="b"/><link name="m"><collision><geometry>
      <mesh filename="file://{stl}"/></geometry></collision></link>
      <joint name="j" type="continuous"><parent link="b"/><child link="m"/>"""
        '<axis xyz="1 0 0"/></joint></robot>'
    )
    m = KinematicModel.from_urdf(urdf)
    f = m.motion_fields([0.4], [[1.3], [0.2]])
    b = m.field_bounds(f)
    brute = field_norms(f, None, 1, to_world(f.pose[1], tri)).max(axis=0)
    np.testing.assert_allclose(b.max_norm[1], brute, rtol=1e-12)
    assert b.max_norm[1, 0] == pytest.approx(1.3 * 0.2, rel=1e-12)  # distance 0.2 from the x axis


def test_bounds_imports_numpy_only():
    import subprocess
    import sys

    code = (
        "import sys, hyperkin_ros.bounds, hyperkin_ros.geometry; "
        "print(sorted(m for m in ('trimesh', 'scipy', 'yourdfpy', 'lxml') if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=str(ROOT)
    )
    assert out.stdout.strip() == "[]"


def test_exact_rational_fields_are_bounded_in_floating_point():
    from fractions import Fraction

    m = KinematicModel.from_urdf(ROOT / "test" / "urdf" / "planar_2r.urdf")
    q = np.array([Fraction(0), Fraction(1, 3)], dtype=object)
    d = np.array([[Fraction(1), Fraction(1, 2)], [Fraction(0), Fraction(2)]], dtype=object)
    exact = m.field_bounds(m.motion_fields(q, d))
    flt = m.field_bounds(m.motion_fields(q.astype(float), d.astype(float)))
    assert exact.max_norm.dtype == float
    np.testing.assert_allclose(exact.max_norm, flt.max_norm, rtol=1e-13, atol=1e-15)


def test_resolved_limits_same_result_and_checked(iiwa, prims):
    b = _bounds_for_limits(iiwa, batch=4)
    lim = Limits(jerk=float(np.median(b.norm(3))), link_jerk={"iiwa_link_7": 1.0}, speed=0.3)
    res = hb.resolve_limits(lim, iiwa.link_names)
    assert (
        set(res.vectors) == {1, 3} and res.vectors[3][iiwa.link_names.index("iiwa_link_7")] == 1.0
    )
    direct, fast = check_limits(b, lim), check_limits(b, res)
    for name in ("exceeded", "margin", "any_exceeded"):
        np.testing.assert_array_equal(getattr(direct, name), getattr(fast, name))
    for j in (1, 3):
        np.testing.assert_array_equal(direct.margins[j], fast.margins[j])
    other = prims.field_bounds(
        prims.motion_fields(np.zeros(prims.dof), np.ones((3, prims.dof))), resolver=RESOLVER
    )
    with pytest.raises(ValueError, match="other links"):
        check_limits(other, res)
