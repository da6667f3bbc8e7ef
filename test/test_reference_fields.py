"""hyperkin_ros.kinematics.KinematicModel against the independent reference
(test/reference.py: ElementTree parser + mpmath FK at 60 digits + wide-stencil
finite differences in time; sympy closed form for the planar 2R).

Conventions assumed (and asserted in test_conventions):
* model.joint_names = movable (revolute/continuous/prismatic), non-mimic
  joints in URDF document order; q and derivative columns follow it;
* model.link_names = every URDF link, root first; results are compared by
  link name, so the order of the other links is free;
* world frame = root link frame; Phi_j = R^{(j)} R^T, a_j = r^{(j)} - Phi_j r.
"""

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from hyperkin_ros.kinematics import KinematicModel

HERE = Path(__file__).resolve().parent
URDF = HERE / "urdf"
IIWA = HERE.parent / "config" / "urdf" / "iiwa7.urdf"
TOL = 1e-10  # max |delta| for Phi, a and pose


def _load_reference():
    spec = importlib.util.spec_from_file_location("hyperkin_test_reference", HERE / "reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


ref = _load_reference()

ROBOTS = {
    "iiwa7": IIWA,
    "planar_2r": URDF / "planar_2r.urdf",
    "prismatic_rpy": URDF / "prismatic_rpy.urdf",
    "panda_like": URDF / "panda_like.urdf",
    "dual_arm": URDF / "dual_arm.urdf",
    "primitives": URDF / "primitives.urdf",
}

_models = {}


def _model(name):
    if name not in _models:
        _models[name] = KinematicModel.from_urdf(str(ROBOTS[name]))
    return _models[name]


def _random_state(refm, n, rng, scale=2.0):
    """q strictly inside the limits; qdot within the velocity limits;
    higher derivatives of moderate size (|q^(j)| <= scale * j)."""
    lo, hi = refm.limits()
    q = rng.uniform(lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo))
    vmax = refm.velocity_limits()
    d = np.empty((n, refm.dof))
    d[0] = rng.uniform(-vmax, vmax)
    for j in range(1, n):
        d[j] = rng.uniform(-scale, scale, refm.dof) * (j + 1)
    return q, d


def _to_model_order(model, refm, q, d):
    """Reorder (ref order) q/derivatives into model.joint_names order by name."""
    perm = [refm.joint_names.index(n) for n in model.joint_names]
    return q[..., perm], d[..., perm]


def _close(got, exp, rel=1e-13):
    """Equal up to float64 rounding: |delta| <= rel * (1 + max|exp|) (different
    code paths, e.g. batch vs single, may round differently)."""
    got, exp = np.asarray(got), np.asarray(exp)
    assert got.shape == exp.shape
    err = np.max(np.abs(got - exp)) if got.size else 0.0
    bound = rel * (1.0 + (np.max(np.abs(exp)) if exp.size else 0.0))
    assert err <= bound, "max|delta| = %.3e > %.3e" % (err, bound)


def _compare(model, f, r, tol=TOL, what=""):
    assert f.order == r["phi"].shape[-3]
    for i, name in enumerate(r["link_names"]):
        k = list(f.link_names).index(name)
        for key, got, exp in (
            ("phi", f.phi[k], r["phi"][i]),
            ("a", f.a[k], r["a"][i]),
            ("pose", f.pose[k], r["pose"][i]),
        ):
            err = np.max(np.abs(np.asarray(got) - exp))
            assert err <= tol, "%s %s link %s: max|delta| = %.3e" % (what, key, name, err)


def _check_against_reference(robot, order, seed, scale=2.0):
    model = _model(robot)
    refm = ref.load(ROBOTS[robot])
    rng = np.random.default_rng(seed)
    q, d = _random_state(refm, order, rng, scale)
    r = ref.reference_fields(refm, q, d)
    qm, dm = _to_model_order(model, refm, q, d)
    f = model.motion_fields(qm, dm)
    _compare(model, f, r, what="%s n=%d seed=%d" % (robot, order, seed))


# --------------------------------------------------------------------------
# conventions
# --------------------------------------------------------------------------
@pytest.mark.parametrize("robot", sorted(ROBOTS))
def test_conventions(robot):
    model = _model(robot)
    refm = ref.load(ROBOTS[robot])
    assert list(model.joint_names) == refm.joint_names  # document order, no mimics
    assert sorted(model.link_names) == sorted(refm.link_names)  # every link
    assert model.link_names[0] == refm.root  # root first
    f = model.motion_fields(np.zeros(refm.dof), np.zeros((2, refm.dof)))
    assert list(f.link_names) == list(model.link_names)
    assert f.order == 2


def test_expected_names():
    assert list(_model("iiwa7").joint_names) == ["iiwa_joint_%d" % i for i in range(1, 8)]
    assert _model("iiwa7").link_names[0] == "iiwa_link_0"
    assert "iiwa_link_ee" in _model("iiwa7").link_names
    p = _model("panda_like")
    assert "panda_finger_joint2" not in p.joint_names and "hand_camera_joint" not in p.joint_names
    assert len(p.joint_names) == 8
    assert _model("dual_arm").link_names[0] == "base_link"  # not the first declared link


def test_xml_string_equals_path():
    xml = Path(ROBOTS["prismatic_rpy"]).read_text()
    m1, m2 = _model("prismatic_rpy"), KinematicModel.from_urdf(xml)
    rng = np.random.default_rng(5)
    q, d = rng.uniform(-1, 1, m1.dof), rng.uniform(-1, 1, (3, m1.dof))
    f1, f2 = m1.motion_fields(q, d), m2.motion_fields(q, d)
    assert list(f1.link_names) == list(f2.link_names)
    np.testing.assert_array_equal(f1.phi, f2.phi)
    np.testing.assert_array_equal(f1.a, f2.a)


# --------------------------------------------------------------------------
# numeric agreement with the reference
# --------------------------------------------------------------------------
@pytest.mark.parametrize("order", [1, 2, 3, 4])
@pytest.mark.parametrize("seed", [11, 12, 13])
def test_iiwa_matches_reference(order, seed):
    _check_against_reference("iiwa7", order, seed)


def test_iiwa_order6_matches_reference():
    _check_against_reference("iiwa7", 6, 99)


def test_iiwa_home_flange():
    f = _model("iiwa7").motion_fields(np.zeros(7), np.zeros((1, 7)))
    k = list(f.link_names).index("iiwa_link_ee")
    np.testing.assert_allclose(
        f.pose[k], [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 1.266], [0, 0, 0, 1]], atol=1e-15
    )


@pytest.mark.parametrize(
    "robot", ["prismatic_rpy", "panda_like", "dual_arm", "planar_2r", "primitives"]
)
@pytest.mark.parametrize("order", [1, 3, 5])
def test_other_robots_match_reference(robot, order):
    for seed in (21, 22):
        _check_against_reference(robot, order, seed)


def test_panda_mimic_joints():
    """Mimic links follow q_mimic = m q_master + o, derivatives scaled by m:
    compare the finger and the camera (multiplier -0.5, offset 0.01) in
    particular, at a state with large finger/joint-7 rates."""
    model = _model("panda_like")
    refm = ref.load(ROBOTS["panda_like"])
    q = np.array([0.3, -0.4, 0.2, -1.8, 0.5, 1.6, -0.7, 0.02])
    d = np.array(
        [
            [0.5, -0.3, 0.4, 0.6, -0.8, 1.1, 2.4, 0.15],
            [1.0, 2.0, -1.5, 0.3, 0.2, -0.4, -3.0, 0.5],
            [-2.0, 1.0, 0.5, 1.5, -1.0, 2.0, 4.0, -1.0],
        ]
    )
    r = ref.reference_fields(refm, q, d)
    f = model.motion_fields(*_to_model_order(model, refm, q, d))
    _compare(model, f, r, what="panda mimic")
    # the right finger moves opposite to the left one relative to the hand
    names = list(f.link_names)
    hand, lf, rf = (
        names.index(x) for x in ("panda_hand", "panda_leftfinger", "panda_rightfinger")
    )
    Rh = f.pose[hand, :3, :3]
    rel_l = Rh.T @ (f.pose[lf, :3, 3] - f.pose[hand, :3, 3])
    rel_r = Rh.T @ (f.pose[rf, :3, 3] - f.pose[hand, :3, 3])
    np.testing.assert_allclose(rel_l, [0, 0.02, 0.0584], atol=1e-12)
    np.testing.assert_allclose(rel_r, [0, -0.02, 0.0584], atol=1e-12)


def test_planar_2r_matches_sympy_closed_form():
    model = _model("planar_2r")
    rng = np.random.default_rng(4)
    for order in (1, 2, 3):
        q, d = rng.uniform(-2, 2, 2), rng.uniform(-3, 3, (order, 2))
        s = ref.evaluate_planar_2r(q, d)
        f = model.motion_fields(q, d)
        _compare(model, f, s, what="planar 2R sympy n=%d" % order)


# --------------------------------------------------------------------------
# structural identities
# --------------------------------------------------------------------------
def _iiwa_state(order, seed):
    refm = ref.load(IIWA)
    return _random_state(refm, order, np.random.default_rng(seed))


@pytest.mark.parametrize("robot", ["iiwa7", "prismatic_rpy", "panda_like"])
def test_phi1_skew_symmetric(robot):
    model = _model(robot)
    refm = ref.load(ROBOTS[robot])
    q, d = _random_state(refm, 3, np.random.default_rng(31))
    f = model.motion_fields(*_to_model_order(model, refm, q, d))
    P1 = np.asarray(f.phi)[:, 0]
    _close(P1, -np.swapaxes(P1, -1, -2))


@pytest.mark.parametrize("robot", ["iiwa7", "prismatic_rpy", "dual_arm"])
def test_rotational_block_orthogonal_to_order_n(robot):
    """Phi_hat = sum_j eps^j/j! Phi_j (Phi_0 = I) satisfies Phi_hat Phi_hat^T = I
    mod eps^{n+1}: for every j >= 1, sum_i C(j,i) Phi_i Phi_{j-i}^T = 0."""
    n = 6
    model = _model(robot)
    refm = ref.load(ROBOTS[robot])
    q, d = _random_state(refm, n, np.random.default_rng(41))
    f = model.motion_fields(*_to_model_order(model, refm, q, d))
    L = len(f.link_names)
    P = np.concatenate([np.broadcast_to(np.eye(3), (L, 1, 3, 3)), np.asarray(f.phi)], axis=1)
    for j in range(1, n + 1):
        S = sum(math.comb(j, i) * P[:, i] @ np.swapaxes(P[:, j - i], -1, -2) for i in range(j + 1))
        scale = 1.0 + max(
            np.max(np.abs(P[:, i])) * np.max(np.abs(P[:, j - i])) * math.comb(j, i)
            for i in range(j + 1)
        )
        assert np.max(np.abs(S)) <= 1e-13 * scale, "order %d: %.3e" % (j, np.max(np.abs(S)))


def test_point_field_equals_differentiated_point_trajectory():
    """a_j + Phi_j x equals d^j/dt^j of a body-fixed point's world trajectory
    (differentiated directly by the reference), via f.at and via a + Phi x."""
    model = _model("iiwa7")
    refm = ref.load(IIWA)
    n = 4
    q, d = _iiwa_state(n, 51)
    f = model.motion_fields(q, d)
    rng = np.random.default_rng(52)
    for link in ("iiwa_link_3", "iiwa_link_7", "iiwa_link_ee"):
        k = list(f.link_names).index(link)
        for _ in range(3):
            p_local = rng.uniform(-0.3, 0.3, 3)
            traj = ref.reference_point_derivatives(refm, link, p_local, q, d)
            x = f.pose[k, :3, :3] @ p_local + f.pose[k, :3, 3]
            np.testing.assert_allclose(x, traj[0], rtol=0, atol=1e-13)
            got = np.asarray(f.at(link, x))
            assert got.shape == (n, 3)
            np.testing.assert_allclose(got, traj[1:], rtol=0, atol=TOL)
            manual = f.a[k] + np.einsum("jab,b->ja", f.phi[k], x)
            _close(got, manual)
        # several points at once
        pts = rng.uniform(-1, 1, (5, 3))
        many = np.asarray(f.at(link, pts))
        for i in range(5):
            _close(many[i], f.at(link, pts[i]))


def test_point_field_prismatic_rpy():
    model = _model("prismatic_rpy")
    refm = ref.load(ROBOTS["prismatic_rpy"])
    n = 3
    q, d = _random_state(refm, n, np.random.default_rng(61))
    f = model.motion_fields(*_to_model_order(model, refm, q, d))
    p_local = np.array([0.05, -0.1, 0.2])
    for link in ("l2_fixed", "l4_fixed2", "tool"):
        k = list(f.link_names).index(link)
        traj = ref.reference_point_derivatives(refm, link, p_local, q, d)
        x = f.pose[k, :3, :3] @ p_local + f.pose[k, :3, 3]
        np.testing.assert_allclose(np.asarray(f.at(link, x)), traj[1:], rtol=0, atol=TOL)


@pytest.mark.parametrize("robot", ["iiwa7", "panda_like"])
def test_raising_order_keeps_lower_coefficients(robot):
    model = _model(robot)
    refm = ref.load(ROBOTS[robot])
    q, d = _random_state(refm, 6, np.random.default_rng(71))
    q, d = _to_model_order(model, refm, q, d)
    full = model.motion_fields(q, d)
    for n in range(1, 6):
        part = model.motion_fields(q, d[:n])
        assert part.order == n
        _close(part.phi, np.asarray(full.phi)[:, :n])
        _close(part.a, np.asarray(full.a)[:, :n])
        _close(part.pose, full.pose, rel=1e-15)


@pytest.mark.parametrize("robot", ["iiwa7", "dual_arm", "panda_like"])
def test_batch_equals_per_sample(robot):
    model = _model(robot)
    refm = ref.load(ROBOTS[robot])
    rng = np.random.default_rng(81)
    N, n = 5, 3
    states = [_to_model_order(model, refm, *_random_state(refm, n, rng)) for _ in range(N)]
    Q = np.stack([s[0] for s in states])
    D = np.stack([s[1] for s in states])
    fb = model.motion_fields(Q, D)
    L = len(model.link_names)
    assert np.shape(fb.phi) == (N, L, n, 3, 3)
    assert np.shape(fb.a) == (N, L, n, 3)
    assert np.shape(fb.pose) == (N, L, 4, 4)
    for i in range(N):
        fi = model.motion_fields(Q[i], D[i])
        assert np.shape(fi.phi) == (L, n, 3, 3)
        _close(fb.phi[i], fi.phi)
        _close(fb.a[i], fi.a)
        _close(fb.pose[i], fi.pose, rel=1e-15)
    # and one batch sample against the reference
    r = ref.reference_fields(refm, *_back_to_ref(model, refm, Q[2], D[2]))

    class _F:  # view of sample 2 with the MotionFields attribute names
        link_names, order = fb.link_names, fb.order
        phi, a, pose = np.asarray(fb.phi)[2], np.asarray(fb.a)[2], np.asarray(fb.pose)[2]

    _compare(model, _F, r, what="%s batch sample" % robot)


def _back_to_ref(model, refm, q, d):
    perm = [list(model.joint_names).index(n) for n in refm.joint_names]
    return q[..., perm], d[..., perm]


@pytest.mark.parametrize("robot", sorted(ROBOTS))
def test_root_link_fields_zero(robot):
    model = _model(robot)
    refm = ref.load(ROBOTS[robot])
    q, d = _to_model_order(model, refm, *_random_state(refm, 4, np.random.default_rng(91)))
    f = model.motion_fields(q, d)
    k = list(f.link_names).index(refm.root)
    assert k == 0
    np.testing.assert_array_equal(np.asarray(f.phi)[k], 0)
    np.testing.assert_array_equal(np.asarray(f.a)[k], 0)
    np.testing.assert_allclose(f.pose[k], np.eye(4), atol=0)


def test_fixed_child_shares_parent_field():
    """A link attached by a fixed joint has exactly its parent's field."""
    model = _model("prismatic_rpy")
    refm = ref.load(ROBOTS["prismatic_rpy"])
    q, d = _to_model_order(model, refm, *_random_state(refm, 4, np.random.default_rng(93)))
    f = model.motion_fields(q, d)
    names = list(f.link_names)
    for parent, child in (
        ("l2", "l2_fixed"),
        ("l4", "l4_fixed"),
        ("l4_fixed", "l4_fixed2"),
        ("l6", "tool"),
    ):
        np.testing.assert_allclose(
            f.phi[names.index(child)], f.phi[names.index(parent)], rtol=0, atol=1e-12
        )
        np.testing.assert_allclose(
            f.a[names.index(child)], f.a[names.index(parent)], rtol=0, atol=1e-12
        )


# --------------------------------------------------------------------------
# malformed URDFs
# --------------------------------------------------------------------------
BROKEN = {  # file -> what the ValueError must name (hyperkin_ros/urdf.py words it so)
    "broken_missing_parent": r"^URDF joint 'joint2' refers to missing parent link 'no_such_link'$",
    "broken_cycle": (
        r"^URDF .*broken_cycle\.urdf: no root link "
        r"\(every link has a parent: the joints form a cycle\)$"
    ),
    "broken_floating": (
        r"^URDF joint 'float' has type 'floating'; "
        r"supported: revolute, continuous, prismatic, fixed$"
    ),
    "broken_not_xml": r"^URDF .*broken_not_xml\.urdf is not well-formed XML: ",
}


@pytest.mark.parametrize("name", sorted(BROKEN))
def test_broken_urdf_rejected(name):
    """Each broken file: a ValueError whose one-line message names the problem."""
    with pytest.raises(ValueError, match=BROKEN[name]) as info:
        KinematicModel.from_urdf(str(URDF / (name + ".urdf")))
    assert type(info.value) is ValueError and "\n" not in str(info.value)


XXE_REFUSAL = (
    r"^URDF {where} declares a DOCTYPE or XML entities; entity expansion is refused "
    r"\(external entities and entity bombs are never resolved\)$"
)


def _entity_text_absent(message):
    """Nothing of /etc/passwd (the entity's target) or of an internal entity's value in
    ``message``."""
    with open("/etc/passwd") as fh:
        passwd = [line.strip() for line in fh if line.strip()]
    assert not any(line in message for line in passwd), message
    assert "root:" not in message and "/bin/" not in message and "EXPANDED" not in message, message


def test_xxe_never_expanded():
    """The XXE file, the same XML as a string and as bytes, and an internal entity: all refused
    before parsing with the one DOCTYPE/entity ValueError; no entity text in the message."""
    path = URDF / "broken_xxe.urdf"
    text = path.read_text()
    assert '<!ENTITY x SYSTEM "file:///etc/passwd">' in text and 'name="&x;"' in text
    internal = text.replace('SYSTEM "file:///etc/passwd"', '"EXPANDED"')
    for source, where in (
        (str(path), ".*broken_xxe\\.urdf"),
        (text, "<string>"),
        (text.encode(), "<string>"),
        (internal, "<string>"),
    ):
        with pytest.raises(ValueError, match=XXE_REFUSAL.format(where=where)) as info:
            KinematicModel.from_urdf(source)
        assert type(info.value) is ValueError
        # refused, not parsed
        assert info.value.__cause__ is None and info.value.__context__ is None
        _entity_text_absent(str(info.value))
