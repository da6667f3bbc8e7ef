"""The worst-case envelope search (issue 17): rigour against dense search, the iiwa against
random states and local maximisation, witnesses through KinematicModel, bad input.

Every reference here goes through ``KinematicModel.motion_fields`` + ``field_bounds`` only
(not through the search's own tensors), so the tests check the search against the core.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os

import numpy as np
import pytest

from hyperkin_ros.bounds import field_bounds, prepare_geometry
from hyperkin_ros.envelope import Envelope, JointLimits, envelope
from hyperkin_ros.envelope import enclosure
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf

HERE = os.path.dirname(__file__)
ROUND = 1e-12  # relative rounding allowance of "never above upper"


def _limits(model, lower, upper, v, a, j):
    n = model.dof

    def full(x):
        return np.full(n, float(x)) if np.isscalar(x) else np.asarray(x, float)

    return JointLimits(
        tuple(model.joint_names), full(lower), full(upper), full(v), full(a), full(j)
    )


def _values(model, q, d, order, link):
    """max |d^order p/dt^order| over the link's vertices at states q (B, dof), d (B, n, dof)."""
    f = model.motion_fields(q, d)
    return field_bounds(model, f, orders=[order]).max_norm[:, link, 0]


def _inner_states(model, q, qd, lim, order):
    """Every state with the inner derivatives at the vertices of their boxes: the exact inner
    maximum (the field is affine in them, its norm convex)."""
    n = model.dof
    if order == 1:
        signs = np.array(list(itertools.product([-1.0, 1.0], repeat=n)))
        d = (signs * lim.velocity)[:, None, :]
        return np.repeat(q, len(signs), 0), np.tile(d, (len(q), 1, 1))
    nin = n if order == 2 else 2 * n
    signs = np.array(list(itertools.product([-1.0, 1.0], repeat=nin)))
    b = len(q) * len(signs)
    d = np.zeros((b, order, n))
    d[:, 0] = np.repeat(qd, len(signs), 0)
    sg = np.tile(signs, (len(q), 1))
    if order == 2:
        d[:, 1] = sg * lim.acceleration
    else:
        d[:, 1] = sg[:, :n] * lim.acceleration
        d[:, 2] = sg[:, n:] * lim.jerk
    return np.repeat(q, len(signs), 0), d


def _dense_max(model, lim, order, link, grid=7):
    """The maximum by a grid over (q, q̇) with the exact inner maximum, then a pattern search
    from the best grid points (with the inner maximum at every step)."""
    n = model.dof
    axes = [np.linspace(lim.lower[i], lim.upper[i], grid if i else 3) for i in range(n)]
    if order >= 2:
        axes += [np.linspace(-lim.velocity[i], lim.velocity[i], 3) for i in range(n)]
    pts = np.array(list(itertools.product(*axes)))

    def value(x):
        q = x[:, :n]
        qd = x[:, n:] if order >= 2 else np.zeros_like(q)
        qq, d = _inner_states(model, q, qd, lim, order)
        v = _values(model, qq, d, order, link)
        return v.reshape(len(x), -1).max(axis=1)

    vals = value(pts)
    lo = np.r_[lim.lower, -lim.velocity] if order >= 2 else lim.lower
    hi = np.r_[lim.upper, lim.velocity] if order >= 2 else lim.upper
    best = vals.max()
    for k in np.argsort(-vals)[:4]:
        x, fx = pts[k].copy(), vals[k]
        step = (hi - lo) / (grid - 1)
        for _ in range(40):
            cand = np.repeat(x[None], 2 * len(x), 0)
            idx = np.arange(len(x))
            cand[idx, idx] += step
            cand[len(x) + idx, idx] -= step
            cand = np.clip(cand, lo, hi)
            cv = value(cand)
            if cv.max() > fx:
                x, fx = cand[np.argmax(cv)], cv.max()
            else:
                step = step / 2
        best = max(best, fx)
    return best


def _paper_chain(joints):
    """The paper's DH table (Section VI), first ``joints`` rows, in metres."""
    alpha = np.array([-0.5, 0.5, 0.5])[:joints] * np.pi
    d = np.array([0.38, 0.0, 0.40])[:joints]
    return KinematicModel.from_dh(np.zeros(joints), alpha, d)


SMALL = [  # (name, model, gap asked)
    ("planar_2r", lambda: _planar_2r(), 0.05, ["link1", "tool"]),
    ("paper_2", lambda: _paper_chain(2), 0.02, None),
    ("paper_3", lambda: _paper_chain(3), 0.2, ["link_3"]),
]


def _planar_2r():
    return KinematicModel.from_urdf(os.path.join(HERE, "urdf", "planar_2r.urdf"))


@pytest.mark.parametrize("name,build,gap,links", SMALL, ids=[s[0] for s in SMALL])
def test_small_chain_exact_maximum_lies_in_lower_upper(name, build, gap, links):
    model = build()
    n = model.dof
    lim = _limits(
        model, -2.0, 2.0, [1.5, 2.0, 1.0][:n], [6.0, 4.0, 5.0][:n], [40.0, 30.0, 50.0][:n]
    )
    env = envelope(model, lim, links=links, order=3, gap=gap, time_limit=60)
    assert env.stopped == "gap"
    grid = 9 if n < 3 else 5
    for lname, per in env.links.items():
        li = model.link_names.index(lname)
        for j, e in per.items():
            assert e.gap <= gap + 1e-12
            assert 0.0 <= e.lower <= e.upper
            dense = _dense_max(model, lim, j, li, grid=grid)
            # the exact maximum is >= the witness and >= the dense estimate, and <= upper
            assert dense <= e.upper * (1 + ROUND), (lname, j, dense, e.upper)
            assert e.lower <= e.upper
            # the dense search is good: it finds the witness's value to 0.5 % or better
            assert dense >= e.lower * (1 - 5e-3), (lname, j, dense, e.lower)
            # the witness reproduces lower through KinematicModel
            v = _values(model, e.witness_q[None], e.witness_derivatives[None], j, li)[0]
            assert v == pytest.approx(e.lower, rel=1e-12)


@pytest.fixture(scope="module")
def iiwa():
    model = KinematicModel.from_urdf(bundled_urdf())
    lim = JointLimits(
        tuple(model.joint_names),
        np.asarray(model.lower),
        np.asarray(model.upper),
        np.asarray(model.velocity_limit),
        np.array([15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0]),
        np.array([7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0]),
    )
    links = ["iiwa_link_3", "iiwa_link_ee"]
    env = envelope(model, lim, links=links, order=3, gap=0.3, time_limit=8)
    return model, lim, env


def test_iiwa_random_states_never_exceed_upper(iiwa):
    model, lim, env = iiwa
    rng = np.random.default_rng(7)
    n, count = model.dof, 100_000
    q = rng.uniform(lim.lower, lim.upper, (count, n))
    d = np.empty((count, 3, n))
    d[:, 0] = rng.uniform(-lim.velocity, lim.velocity, (count, n))
    half = count // 2  # half at the vertices of the q̈, q⃛ boxes, half uniform inside them
    d[:half, 1] = rng.choice([-1.0, 1.0], (half, n)) * lim.acceleration
    d[:half, 2] = rng.choice([-1.0, 1.0], (half, n)) * lim.jerk
    d[half:, 1] = rng.uniform(-lim.acceleration, lim.acceleration, (count - half, n))
    d[half:, 2] = rng.uniform(-lim.jerk, lim.jerk, (count - half, n))
    f = model.motion_fields(q, d)
    b = field_bounds(model, f)
    for lname, per in env.links.items():
        li = model.link_names.index(lname)
        for j, e in per.items():
            assert b.max_norm[:, li, j - 1].max() <= e.upper * (1 + ROUND), (lname, j)
            assert e.lower <= e.upper


def test_iiwa_local_maximisation_never_exceeds_upper(iiwa):
    """100 starts of a coordinate ascent over (q, q̇, the signs of q̈ and q⃛)."""
    model, lim, env = iiwa
    rng = np.random.default_rng(11)
    n, starts = model.dof, 100
    lo = np.r_[lim.lower, -lim.velocity]
    hi = np.r_[lim.upper, lim.velocity]
    for lname, per in env.links.items():
        li = model.link_names.index(lname)
        x = rng.uniform(lo, hi, (starts, 2 * n))
        s = rng.choice([-1.0, 1.0], (starts, 2 * n))

        def value(x, s):
            d = np.zeros((len(x), 3, n))
            d[:, 0] = x[:, n:]
            d[:, 1] = s[:, :n] * lim.acceleration
            d[:, 2] = s[:, n:] * lim.jerk
            return _values(model, x[:, :n], d, 3, li)

        fx = value(x, s)
        step = 0.25 * (hi - lo)
        for _ in range(25):
            improved = np.zeros(starts, bool)
            for k in range(2 * n):
                for sign in (1.0, -1.0):
                    xc = x.copy()
                    xc[:, k] = np.clip(xc[:, k] + sign * step[k], lo[k], hi[k])
                    v = value(xc, s)
                    up = v > fx
                    x[up], fx[up], improved = xc[up], v[up], improved | up
                sc = s.copy()
                sc[:, k] *= -1
                v = value(x, sc)
                up = v > fx
                s[up], fx[up], improved = sc[up], v[up], improved | up
            step = np.where(improved.any(), step, step / 2)
        assert fx.max() <= per[3].upper * (1 + ROUND), (lname, fx.max(), per[3].upper)


def test_iiwa_witness_reproduces_lower(iiwa):
    model, lim, env = iiwa
    geo = prepare_geometry(model)
    for lname, per in env.links.items():
        li = model.link_names.index(lname)
        for j, e in per.items():
            assert e.witness_derivatives.shape == (j, model.dof)
            assert np.all(e.witness_q >= lim.lower) and np.all(e.witness_q <= lim.upper)
            bounds = [lim.velocity, lim.acceleration, lim.jerk]
            for r in range(j):
                assert np.all(np.abs(e.witness_derivatives[r]) <= bounds[r] * (1 + 1e-15))
            f = model.motion_fields(e.witness_q, e.witness_derivatives)
            v = field_bounds(model, f, orders=[j], geometry=geo).max_norm[li, 0]
            assert v == pytest.approx(e.lower, rel=1e-12)
            assert e.lower > 0 and e.gap == pytest.approx((e.upper - e.lower) / e.upper)
            assert e.share.shape == (model.dof,) and e.share.sum() == pytest.approx(1.0)


def test_iiwa_json_schema(iiwa):
    model, lim, env = iiwa
    assert isinstance(env, Envelope)
    js = env.as_json()
    assert js["robot"] == "iiwa7" or isinstance(js["robot"], str)
    assert js["order"] == 3 and js["joint_names"] == list(model.joint_names)
    assert js["stopped"] in ("gap", "time_limit")
    entry = js["links"]["iiwa_link_ee"]["jerk"]
    assert set(entry) >= {"upper", "lower", "gap", "witness"}
    assert len(entry["witness"]["q"]) == model.dof
    assert np.shape(entry["witness"]["derivatives"]) == (3, model.dof)
    assert set(js["links"]["iiwa_link_3"]) == {"speed", "acceleration", "jerk"}
    assert entry["upper"] == env.links["iiwa_link_ee"][3].upper


def test_prismatic_and_mimic_chain_random_states():
    """panda_like: a prismatic finger and a camera mimicking joint 7 (-0.5, offset 0.01)."""
    model = KinematicModel.from_urdf(os.path.join(HERE, "urdf", "panda_like.urdf"))
    n = model.dof
    lim = _limits(model, model.lower, model.upper, model.velocity_limit, 5.0, 50.0)
    links = ["panda_leftfinger", "hand_camera_link"]
    env = envelope(model, lim, links=links, order=3, gap=0.5, time_limit=4)
    rng = np.random.default_rng(5)
    count = 20_000
    q = rng.uniform(lim.lower, lim.upper, (count, n))
    d = np.empty((count, 3, n))
    d[:, 0] = rng.choice([-1.0, 1.0], (count, n)) * lim.velocity
    d[:, 1] = rng.choice([-1.0, 1.0], (count, n)) * lim.acceleration
    d[:, 2] = rng.choice([-1.0, 1.0], (count, n)) * lim.jerk
    b = field_bounds(model, model.motion_fields(q, d))
    for lname in links:
        li = model.link_names.index(lname)
        for j, e in env.links[lname].items():
            assert b.max_norm[:, li, j - 1].max() <= e.upper * (1 + ROUND), (lname, j)
            v = _values(model, e.witness_q[None], e.witness_derivatives[None], j, li)[0]
            assert v == pytest.approx(e.lower, rel=1e-12)


def test_chain_tensors_match_the_core_and_finite_differences():
    """The search's generators give the core's field; their Jacobians match differences."""
    model = KinematicModel.from_urdf(os.path.join(HERE, "urdf", "panda_like.urdf"))
    geo = prepare_geometry(model)
    rng = np.random.default_rng(2)
    lo = np.where(np.isfinite(model.lower), model.lower, -3.0)
    hi = np.where(np.isfinite(model.upper), model.upper, 3.0)
    for name in ("panda_link7", "panda_leftfinger", "hand_camera_link"):
        li = model.link_names.index(name)
        ch = enclosure.link_chain(model, li, geo.shapes.vertices[li], lo, hi)
        q = rng.uniform(lo, hi, (2, model.dof))
        qd, qdd, qddd = rng.normal(size=(3, 2, model.dof))
        c, jc, g, jg = enclosure.chain_state(model, ch, q, qd, 3)
        z = np.concatenate([qddd[:, ch.cols], qdd[:, ch.cols]], axis=1)
        pred = c + np.einsum("bvkx,bk->bvx", g, z)
        f = model.motion_fields(q, np.stack([qd, qdd, qddd], 1))
        pose = f.pose[:, li]
        p = np.einsum("bxy,vy->bvx", pose[:, :3, :3], ch.vertices) + pose[:, None, :3, 3]
        true = np.einsum("bxy,bvy->bvx", f.phi[:, li, 2], p) + f.a[:, li, 2][:, None]
        assert np.abs(pred - true).max() <= 1e-12 * max(1.0, np.abs(true).max())
        nc, h = len(ch.cols), 1e-6
        for ci, col in enumerate(ch.cols):
            for which, arr in ((0, q), (1, qd)):
                up, dn = arr.copy(), arr.copy()
                up[:, col] += h
                dn[:, col] -= h
                args_up = (up, qd) if which == 0 else (q, up)
                args_dn = (dn, qd) if which == 0 else (q, dn)
                cu, _, gu, _ = enclosure.chain_state(model, ch, *args_up, 3)
                cd, _, gd, _ = enclosure.chain_state(model, ch, *args_dn, 3)
                k = ci + which * nc
                scale = max(1.0, np.abs(jg).max(), np.abs(jc).max())
                assert np.abs((cu - cd) / (2 * h) - jc[..., k]).max() <= 1e-7 * scale
                assert np.abs((gu - gd) / (2 * h) - jg[..., k]).max() <= 1e-7 * scale


def test_vertex_patterns_compiled_and_numpy_agree_with_brute_force(monkeypatch):
    rng = np.random.default_rng(3)
    for n in (1, 2, 5, 8):
        c, g = rng.normal(size=(40, 3)), rng.normal(size=(40, n, 3))
        allp = np.array(list(itertools.product([-1.0, 1.0], repeat=n)))
        brute = np.linalg.norm(c[:, None] + allp @ g, axis=-1).max(1)
        for fast in (True, False):
            monkeypatch.setattr(enclosure, "AVAILABLE", fast and enclosure.AVAILABLE)
            pats, vals, _ = enclosure.top_patterns(c, g, 4)
            assert np.allclose(vals.max(1), brute, rtol=1e-13)
            got = np.linalg.norm(c[:, None] + np.einsum("rkn,rnx->rkx", pats, g), axis=-1)
            ok = np.isfinite(vals)
            assert np.allclose(got[ok], vals[ok], rtol=1e-13)
    # degenerate (planar) generators: all in one plane, the perturbation makes them generic
    g = np.zeros((10, 4, 3))
    g[..., :2] = rng.normal(size=(10, 4, 2))
    c = rng.normal(size=(10, 3))
    allp = np.array(list(itertools.product([-1.0, 1.0], repeat=4)))
    brute = np.linalg.norm(c[:, None] + allp @ g, axis=-1).max(1)
    xi = 1e-9 * enclosure._perturbation(4)
    _, vals, _ = enclosure.top_patterns(c, g + xi, 4)
    assert np.allclose(vals.max(1), brute, rtol=1e-8)


# ------------------------------------------------------------------------------ bad input
@pytest.fixture(scope="module")
def r2():
    return KinematicModel.from_urdf(os.path.join(HERE, "urdf", "planar_2r.urdf"))


def _bad(r2, **kw):
    lim = dict(lower=[-1.0, -1.0], upper=[1.0, 1.0], v=[1.0, 1.0], a=[1.0, 1.0], j=[1.0, 1.0])
    names = kw.pop("names", tuple(r2.joint_names))
    lim.update(kw.pop("lim", {}))
    jl = JointLimits(
        names, *(np.asarray(lim[k], float) for k in ("lower", "upper", "v", "a", "j"))
    )
    return jl, kw


@pytest.mark.parametrize(
    "case,needle",
    [
        (dict(names=("joint1", "elbow")), "missing ['joint2']"),
        (dict(names=("joint2", "joint1")), "model's order"),
        (dict(lim=dict(j=[1.0, np.nan])), "jerk of joint 'joint2'"),
        (dict(lim=dict(v=[0.0, 1.0])), "velocity of joint 'joint1' must be > 0"),
        (dict(lim=dict(lower=[1.5, -1.0])), "inverted"),
        (dict(lim=dict(upper=[np.inf, 1.0])), "upper of joint 'joint1'"),
        (dict(order=4), "order 4 not available"),
        (dict(order=0), "order 0 not available"),
        (dict(gap=0.0), "gap must be in (0, 1)"),
        (dict(time_limit=-1), "time_limit"),
        (dict(links=["nope"]), "unknown link 'nope'"),
    ],
)
def test_bad_input_one_line(r2, case, needle):
    jl, kw = _bad(r2, **case)
    with pytest.raises(ValueError) as err:
        envelope(r2, jl, **kw)
    msg = str(err.value)
    assert needle in msg and "\n" not in msg


def test_order_two_does_not_need_a_jerk_limit(r2):
    jl, _ = _bad(r2, lim=dict(j=[np.nan, np.nan]))
    env = envelope(r2, jl, order=2, gap=0.1, time_limit=10)
    assert set(env.links["link2"]) == {1, 2}
    assert env.links["tool"][2].upper >= env.links["tool"][2].lower > 0


def _box_samples(rng, lo, hi, count):
    """Uniform points of a box plus its corners (at most 64 of them)."""
    pts = rng.uniform(lo, hi, (count, len(lo)))
    free = np.flatnonzero(hi > lo)[:6]
    corners = np.repeat(((lo + hi) / 2)[None], 2 ** len(free), 0)
    for k, bits in enumerate(itertools.product([0, 1], repeat=len(free))):
        corners[k, free] = np.where(np.array(bits) == 1, hi[free], lo[free])
    return np.concatenate([pts, corners])


@pytest.mark.parametrize("name", ["paper_3", "iiwa_link_3"])
def test_node_bound_encloses_every_state_of_the_box(name):
    """The enclosure alone: for boxes of (q, q̇) from large to small, the bound of a node is at
    least the field at every sampled state of the box (the inner derivatives at every vertex
    of their boxes, the first joint anywhere in its range)."""
    if name == "paper_3":
        model, li = _paper_chain(3), 3
        lim = _limits(model, -2.0, 2.0, [1.5, 2.0, 1.0], [6.0, 4.0, 5.0], [40.0, 30.0, 50.0])
    else:
        model = KinematicModel.from_urdf(bundled_urdf())
        li = model.link_names.index(name)
        lim = _limits(model, model.lower, model.upper, model.velocity_limit, 5.0, 50.0)
    geo = prepare_geometry(model)
    chain = enclosure.link_chain(model, li, geo.shapes.vertices[li], lim.lower, lim.upper)
    cols, n = chain.cols, model.dof
    rng = np.random.default_rng(23)
    for order in (1, 2, 3):
        const = enclosure.order_constants(
            chain, order, lim.velocity[cols], lim.acceleration[cols], lim.jerk[cols]
        )
        # the centred form alone (not its minimum with the global first-order bound)
        const = dataclasses.replace(const, f_grad=np.full_like(const.f_grad, 1e300))
        const = dataclasses.replace(const, f_max=1e300)
        # (position size, velocity size, centre velocity): the last is a box of velocities only
        # about q̇ = 0, where the field grows quadratically (only the remainder covers it)
        for size, vsize, still in ((0.5, 0.5, 0), (0.15, 0.15, 0), (0.04, 0.04, 0), (0, 1, 1)):
            q0 = rng.uniform(lim.lower, lim.upper)
            qd0 = 0.0 * lim.velocity if still else rng.uniform(-lim.velocity, lim.velocity)
            hq = size * (lim.upper - lim.lower)[cols] / 2
            hv = vsize * lim.velocity[cols] if order > 1 else np.zeros(len(cols))
            node = {"q": q0[None], "qd": qd0[None], "hq": hq[None], "hv": hv[None]}
            upper = enclosure.node_bounds(model, chain, const, node)["upper"][0]
            lo = np.r_[lim.lower, -lim.velocity]
            hi = np.r_[lim.upper, lim.velocity]
            blo, bhi = lo.copy(), hi.copy()
            blo[cols], bhi[cols] = q0[cols] - hq, q0[cols] + hq
            blo[n + cols], bhi[n + cols] = qd0[cols] - hv, qd0[cols] + hv
            other = np.setdiff1d(np.arange(n), cols)
            blo[n + other] = bhi[n + other] = 0.0
            x = np.clip(_box_samples(rng, blo, bhi, 60), lo, hi)
            qd = x[:, n:] if order > 1 else np.zeros((len(x), n))
            qq, d = _inner_states_cols(model, x[:, :n], qd, lim, order, cols)
            worst = _values(model, qq, d, order, li).max()
            assert worst <= upper * (1 + ROUND), (order, size, worst, upper)


def _inner_states_cols(model, q, qd, lim, order, cols):
    """_inner_states over the columns ``cols`` only (the others' inner derivatives 0)."""
    n, nc = model.dof, len(cols)
    nin = nc if order < 3 else 2 * nc
    signs = np.array(list(itertools.product([-1.0, 1.0], repeat=nin)))
    d = np.zeros((len(q) * len(signs), order, n))
    sg = np.tile(signs, (len(q), 1))
    if order == 1:
        d[:, 0][:, cols] = sg * lim.velocity[cols]
    else:
        d[:, 0] = np.repeat(qd, len(signs), 0)
        if order == 2:
            d[:, 1][:, cols] = sg * lim.acceleration[cols]
        else:
            d[:, 1][:, cols] = sg[:, :nc] * lim.acceleration[cols]
            d[:, 2][:, cols] = sg[:, nc:] * lim.jerk[cols]
    return np.repeat(q, len(signs), 0), d


MIMIC_2R = """<?xml version="1.0"?>
<robot name="mimic_2r">
  <link name="base"/><link name="a"/><link name="b"/><link name="c"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="a"/>
    <origin xyz="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" velocity="1" effort="1"/></joint>
  <joint name="j2" type="revolute"><parent link="a"/><child link="b"/>
    <origin xyz="0.5 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" velocity="1" effort="1"/>
    <mimic joint="j1" multiplier="1.5" offset="1.0"/>
  </joint>
  <joint name="tool" type="fixed"><parent link="b"/><child link="c"/>
    <origin xyz="0.3 0 0"/></joint>
</robot>"""


def test_first_joint_symmetry_needs_its_column_alone_on_the_path():
    """j2 mimics j1: the first joint's position does change the norms of the tool c (the elbow
    angle is 1.5 q1 + 1, straight at q1 = -2/3), so it must not be fixed; the envelope still
    encloses the dense maximum."""
    model = KinematicModel.from_urdf(MIMIC_2R)
    geo = prepare_geometry(model)
    li = model.link_names.index("c")
    chain = enclosure.link_chain(model, li, geo.shapes.vertices[li], [-1.0], [1.0])
    assert chain.symmetric == -1
    lim = _limits(model, -1.0, 1.0, 1.0, 3.0, 20.0)
    env = envelope(model, lim, links=["c"], order=3, gap=0.05, time_limit=30)
    assert env.stopped == "gap"
    for j, e in env.links["c"].items():
        dense = _dense_max(model, lim, j, li, grid=21)
        assert e.lower <= dense * (1 + 1e-9) and dense <= e.upper * (1 + ROUND), (j, dense)


def test_a_time_limit_that_ends_at_once_still_bounds_every_link_and_order(r2):
    """The review's case: a deadline passed while the searches were built dropped orders 2 and
    3 of every link after the first (exit 0, a JSON without 'jerk').  Every (link, order) has
    its root-box bound, rigorous however short the search."""
    jl, _ = _bad(r2)
    env = envelope(r2, jl, links=["link2", "tool", "link2"], order=3, gap=1e-9, time_limit=1e-9)
    assert env.stopped == "time_limit" and list(env.links) == ["link2", "tool"]
    full = envelope(r2, jl, links=["tool"], order=3, gap=0.02, time_limit=20)
    for link, orders in env.links.items():
        assert sorted(orders) == [1, 2, 3], link
        for j, e in orders.items():
            assert math.isfinite(e.upper) and e.upper >= e.lower > 0
            assert e.gap == pytest.approx((e.upper - e.lower) / e.upper)
            if link == "tool":  # the quick bound is looser, never below the long search's value
                assert e.upper >= full.links["tool"][j].lower
    assert set(env.as_json()["links"]["tool"]) == {"speed", "acceleration", "jerk"}
