"""Self-checks of the independent reference (test/reference.py).

These do not touch hyperkin_ros: they establish that the reference is
trustworthy far below the 1e-10 tolerance used against the core.
"""

import importlib.util
import math
from pathlib import Path

import mpmath
import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
URDF = HERE / "urdf"
IIWA = HERE.parent / "config" / "urdf" / "iiwa7.urdf"


def _load_reference():
    spec = importlib.util.spec_from_file_location("hyperkin_test_reference", HERE / "reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


ref = _load_reference()


def _random_state(model, n, rng, scale=2.0):
    lo, hi = model.limits()
    q = rng.uniform(lo + 0.05, hi - 0.05)
    vmax = model.velocity_limits()
    d = np.empty((n, model.dof))
    d[0] = rng.uniform(-vmax, vmax)
    for j in range(1, n):
        d[j] = rng.uniform(-scale, scale, model.dof) * (j + 1)
    return q, d


def _max_mp_diff(res1, res2):
    worst = mpmath.mpf(0)
    for link in res1:
        (R1, r1), p1, a1 = res1[link]
        (R2, r2), p2, a2 = res2[link]
        for X, Y in zip(p1, p2):
            worst = max(worst, max(abs(X[i][k] - Y[i][k]) for i in range(3) for k in range(3)))
        for X, Y in zip(a1, a2):
            worst = max(worst, max(abs(X[i] - Y[i]) for i in range(3)))
    return worst


def test_model_loads_iiwa_conventions():
    m = ref.load(IIWA)
    assert m.joint_names == ["iiwa_joint_%d" % i for i in range(1, 8)]
    assert m.link_names == ["iiwa_link_%d" % i for i in range(8)] + ["iiwa_link_ee"]
    assert m.root == "iiwa_link_0"
    lo, hi = m.limits()
    deg = np.array([170, 120, 170, 120, 170, 120, 175]) * math.pi / 180
    np.testing.assert_allclose(hi, deg, atol=1e-6)
    np.testing.assert_allclose(lo, -deg, atol=1e-6)
    vel = np.array([98, 98, 100, 130, 140, 180, 180]) * math.pi / 180
    np.testing.assert_allclose(m.velocity_limits(), vel, atol=1e-6)


def test_iiwa_home_pose_heights():
    f = ref.reference_fields(IIWA, np.zeros(7), np.zeros((1, 7)))
    idx = {n: i for i, n in enumerate(f["link_names"])}
    z = {n: f["pose"][i, 2, 3] for n, i in idx.items()}
    assert z["iiwa_link_2"] == pytest.approx(0.340, abs=1e-15)  # axis 2
    assert z["iiwa_link_4"] == pytest.approx(0.740, abs=1e-15)  # axis 4
    assert z["iiwa_link_6"] == pytest.approx(1.140, abs=1e-15)  # axis 6
    assert z["iiwa_link_ee"] == pytest.approx(1.266, abs=1e-15)  # flange
    for i in idx.values():
        np.testing.assert_allclose(f["pose"][i, :3, :3], np.eye(3), atol=0)
        np.testing.assert_allclose(f["pose"][i, :2, 3], 0, atol=0)


def test_iiwa_axes_alternate():
    m = ref.load(IIWA)
    axes = [[float(v) for v in m.joint_by_name[n].axis] for n in m.joint_names]
    assert axes == [[0, 0, 1], [0, 1, 0], [0, 0, 1], [0, -1, 0], [0, 0, 1], [0, 1, 0], [0, 0, 1]]


def test_iiwa_elbow_geometry():
    """Bending joint 4 by 90 deg puts the flange 0.400 + 0.126 m out horizontally."""
    q = np.zeros(7)
    q[3] = math.pi / 2  # the sign of x depends on the axis direction; test |x|
    f = ref.reference_fields(IIWA, q, np.zeros((1, 7)))
    p = f["pose"][f["link_names"].index("iiwa_link_ee"), :3, 3]
    assert abs(p[0]) == pytest.approx(0.526, abs=1e-14)
    assert p[2] == pytest.approx(0.740, abs=1e-14)


def test_axis_normalisation_and_default_axis():
    m = ref.load(URDF / "prismatic_rpy.urdf")
    ax = {n: np.array([float(v) for v in m.joint_by_name[n].axis]) for n in m.joint_names}
    np.testing.assert_allclose(ax["j2_prism"], [0, 0.6, 0.8], atol=1e-15)
    np.testing.assert_allclose(ax["j3_cont"], np.array([1, 1, 0]) / math.sqrt(2), atol=1e-15)
    np.testing.assert_allclose(ax["j5_prism"], [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(ax["j6_noaxis"], [1, 0, 0], atol=1e-15)
    for v in ax.values():
        assert np.linalg.norm(v) == pytest.approx(1.0, abs=1e-15)


def test_mimic_and_tree_conventions():
    m = ref.load(URDF / "panda_like.urdf")
    assert m.joint_names == ["panda_joint%d" % i for i in range(1, 8)] + ["panda_finger_joint1"]
    assert m.root == "panda_link0" and m.link_names[0] == "panda_link0"
    d = ref.load(URDF / "dual_arm.urdf")
    assert d.root == "base_link" and d.link_names[0] == "base_link"
    assert d.joint_names == [
        "left_shoulder_pan",
        "waist",
        "right_shoulder_pan",
        "left_shoulder_lift",
        "right_shoulder_lift",
        "left_elbow",
        "right_elbow",
    ]


def test_rpy_convention():
    """URDF rpy = Rz(yaw) Ry(pitch) Rx(roll) (fixed axes X, Y, Z)."""
    with mpmath.workdps(30):
        r, p, y = 0.3, -0.7, 1.1
        R = np.array(
            [
                [float(v) for v in row]
                for row in ref._rpy(mpmath.mpf(r), mpmath.mpf(p), mpmath.mpf(y))
            ]
        )

    def rx(a):
        return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])

    def ry(a):
        return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])

    def rz(a):
        return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])

    np.testing.assert_allclose(R, rz(y) @ ry(p) @ rx(r), atol=1e-15)


@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_planar_2r_numeric_equals_sympy(order):
    rng = np.random.default_rng(100 + order)
    m = ref.load(URDF / "planar_2r.urdf")
    for _ in range(2):
        q, d = _random_state(m, order, rng)
        num = ref.reference_fields(m, q, d)
        sym = ref.evaluate_planar_2r(q, d)
        assert sorted(num["link_names"]) == sorted(sym["link_names"])
        for name in sym["link_names"]:
            i, k = num["link_names"].index(name), sym["link_names"].index(name)
            np.testing.assert_allclose(num["pose"][i], sym["pose"][k], rtol=0, atol=1e-14)
            np.testing.assert_allclose(num["phi"][i], sym["phi"][k], rtol=0, atol=1e-12)
            np.testing.assert_allclose(num["a"][i], sym["a"][k], rtol=0, atol=1e-12)


def test_planar_2r_sympy_closed_form_structure():
    """For a planar 2R arm R(t) = Rz(q1 + q2): Phi_1 = (q1' + q2') [e_z]x exactly,
    Phi_2 = (q1''+q2'') [e_z]x - (q1'+q2')^2 diag(1, 1, 0)."""
    import sympy as sp

    sym = ref.symbolic_reference_planar_2r(2)
    (d11, d12), (d21, d22) = sym["dq"]
    w, al = d11 + d12, d21 + d22
    K = sp.Matrix([[0, -1, 0], [1, 0, 0], [0, 0, 0]])
    P = sp.diag(1, 1, 0)
    phi = sym["links"]["link2"]["phi"]
    assert sp.simplify(phi[0] - w * K) == sp.zeros(3, 3)
    assert sp.simplify(phi[1] - (al * K - w**2 * P)) == sp.zeros(3, 3)
    # link1 velocity field vanishes on its axis (x = y = 0)
    a1 = sym["links"]["link1"]["a"][0]
    assert sp.simplify(a1) == sp.zeros(3, 1)


@pytest.mark.parametrize("order", [4, 6])
def test_finite_difference_error_estimate_by_halving(order):
    """Halving h and widening the stencil changes the mp results by < 1e-30
    (the discretisation error of the default stencil is far below 1e-20)."""
    rng = np.random.default_rng(7 + order)
    m = ref.load(IIWA)
    q, d = _random_state(m, order, rng)
    _, base = ref.fields_mp(m, q, d)
    _, half = ref.fields_mp(m, q, d, step_divisor=2 * ref.STEP_DIVISOR)
    _, wide = ref.fields_mp(m, q, d, extra_points=ref.EXTRA_POINTS + 4)
    assert _max_mp_diff(base, half) < mpmath.mpf("1e-30")
    assert _max_mp_diff(base, wide) < mpmath.mpf("1e-30")


def test_against_mpmath_diff():
    """One entry of the iiwa flange trajectory differentiated by mpmath.diff."""
    rng = np.random.default_rng(3)
    m = ref.load(IIWA)
    n = 4
    q, d = _random_state(m, n, rng)
    _, pd = ref.pose_derivatives_mp(m, q, d, links=["iiwa_link_ee"])
    with mpmath.workdps(40):

        def x_of_t(t):
            qmap = {}
            for i, name in enumerate(m.joint_names):
                qmap[name] = mpmath.mpf(q[i]) + sum(
                    mpmath.mpf(d[j, i]) * t ** (j + 1) / mpmath.factorial(j + 1) for j in range(n)
                )
            return m.fk(qmap)["iiwa_link_ee"][1][0]

        def r01_of_t(t):
            qmap = {}
            for i, name in enumerate(m.joint_names):
                qmap[name] = mpmath.mpf(q[i]) + sum(
                    mpmath.mpf(d[j, i]) * t ** (j + 1) / mpmath.factorial(j + 1) for j in range(n)
                )
            return m.fk(qmap)["iiwa_link_ee"][0][0][1]

        for k in range(1, n + 1):
            assert abs(mpmath.diff(x_of_t, 0, k) - pd["iiwa_link_ee"][k][1][0]) < mpmath.mpf(
                "1e-30"
            )
            assert abs(mpmath.diff(r01_of_t, 0, k) - pd["iiwa_link_ee"][k][0][0][1]) < mpmath.mpf(
                "1e-30"
            )


def test_polynomial_trajectory_exact_for_prismatic_translation():
    """A single prismatic joint moves the child's origin along its (normalised)
    axis: r(t) = r0 + u (q(t) - q0), so r^{(j)} = u q^{(j)} exactly."""
    xml = """<robot name="p"><link name="a"/><link name="b"/>
      <joint name="s" type="prismatic"><parent link="a"/><child link="b"/>
      <origin xyz="0.1 0.2 0.3" rpy="0 0 0"/><axis xyz="0 3 4"/>
      <limit lower="-1" upper="1" velocity="1" effort="1"/></joint></robot>"""
    d = np.array([[0.7], [-1.3], [2.1], [0.4], [-5.0]])
    f = ref.reference_fields(xml, [0.25], d)
    i = f["link_names"].index("b")
    u = np.array([0, 0.6, 0.8])
    for j in range(5):
        np.testing.assert_allclose(f["a"][i, j], u * d[j, 0], rtol=0, atol=1e-15)
        np.testing.assert_allclose(f["phi"][i, j], 0, atol=1e-15)
    np.testing.assert_allclose(f["pose"][i, :3, 3], [0.1, 0.2 + 0.15, 0.3 + 0.2], atol=1e-15)


def test_single_revolute_exact_fields():
    """Rotation about the z axis through (x0, y0): Phi_1 = w K, a_1 = -w K p0."""
    xml = """<robot name="r"><link name="a"/><link name="b"/>
      <joint name="s" type="continuous"><parent link="a"/><child link="b"/>
      <origin xyz="0.4 -0.2 0.1" rpy="0 0 0"/><axis xyz="0 0 2"/></joint></robot>"""
    w, al, je = 1.3, -0.8, 2.5
    f = ref.reference_fields(xml, [0.6], [[w], [al], [je]])
    i = f["link_names"].index("b")
    K = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 0]])
    P = np.diag([1, 1, 0])
    p0 = np.array([0.4, -0.2, 0.1])
    exp = [w * K, al * K - w**2 * P, (je - w**3) * K - 3 * w * al * P]
    for j in range(3):
        np.testing.assert_allclose(f["phi"][i, j], exp[j], atol=1e-14)
        np.testing.assert_allclose(f["a"][i, j], -exp[j] @ p0, atol=1e-14)


def test_broken_urdfs_rejected_by_reference():
    """The reference's own refusals: ValueError naming the problem, ElementTree's ParseError for
    the non-XML file and the external entity (ElementTree never reads an external entity)."""
    import xml.etree.ElementTree as ET

    for name, kind, pattern in (
        (
            "broken_missing_parent",
            ValueError,
            r"joint 'joint2' references unknown link 'no_such_link'",
        ),
        ("broken_cycle", ValueError, r"expected exactly one root link, found \[\]"),
        ("broken_floating", ValueError, r"unsupported joint type 'floating' \(joint 'float'\)"),
        ("broken_xxe", ET.ParseError, r"reference to external entity"),
        ("broken_not_xml", ET.ParseError, r"syntax error"),
    ):
        with pytest.raises(kind, match=pattern) as info:
            ref.RefModel(URDF / (name + ".urdf"))
        assert "root:" not in str(info.value)


def test_primitives_urdf_parses():
    m = ref.load(URDF / "primitives.urdf")
    assert m.joint_names == ["joint1", "joint2", "joint3"]
    assert (URDF / "meshes" / "wedge.stl").read_text().startswith("solid")
