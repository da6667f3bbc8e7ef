"""The paper's printed example: link 2 of the iiwa, n = 3, joint-2 axis at 380 mm (eq. 61–79).

The printed Φ_3 and a_3 lost a dot on the third derivatives (q⃛ printed as q̈);
the expressions below carry the corrected symbols.
"""

import numpy as np
import pytest
import sympy as sp

from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.symbolic import DH_TABLES, direct_fields, hypercomplex_fields


def paper_fields(q1, d1, d2, dd1, dd2, ddd1, ddd2, cos, sin):
    c1, s1 = cos(q1), sin(q1)
    phi1 = [[0, -d1, c1 * d2], [d1, 0, s1 * d2], [-c1 * d2, -s1 * d2, 0]]  # (61)
    a1 = [-380 * c1 * d2, -380 * s1 * d2, 0]  # (62)
    phi2 = [
        [-(c1**2) * d2**2 - d1**2, -c1 * s1 * d2**2 - dd1, c1 * dd2 - 2 * s1 * d1 * d2],  # (63)
        [-c1 * s1 * d2**2 + dd1, -(d1**2) - s1**2 * d2**2, s1 * dd2 + 2 * c1 * d1 * d2],
        [-c1 * dd2, -s1 * dd2, -(d2**2)],
    ]
    a2 = [
        760 * s1 * d1 * d2 - 380 * c1 * dd2,
        -380 * s1 * dd2 - 760 * c1 * d1 * d2,
        380 * d2**2,
    ]  # (64)
    phi3 = [
        [
            -3 * c1**2 * d2 * dd2 + 3 * s1 * c1 * d1 * d2**2 - 3 * d1 * dd1,  # (66)
            d1**3 + 3 * d1 * d2**2 * s1**2 - 3 * c1 * s1 * d2 * dd2 - ddd1,  # (67)
            -3 * c1 * d1**2 * d2 - 3 * s1 * d1 * dd2 - c1 * d2**3 - 3 * s1 * dd1 * d2 + c1 * ddd2,
        ],  # (68)
        [
            -3 * c1**2 * d1 * d2**2 - 3 * s1 * c1 * d2 * dd2 - d1**3 + ddd1,  # (69)
            -3 * c1 * s1 * d1 * d2**2 - 3 * s1**2 * d2 * dd2 - 3 * d1 * dd1,  # (70)
            -3 * s1 * d1**2 * d2 + 3 * c1 * d1 * dd2 - s1 * d2**3 + 3 * c1 * dd1 * d2 + s1 * ddd2,
        ],  # (71)
        [c1 * d2**3 - c1 * ddd2, s1 * d2**3 - s1 * ddd2, -3 * d2 * dd2],
    ]  # (72)–(74)
    a3 = [
        1140 * c1 * d1**2 * d2
        + 1140 * s1 * d1 * dd2
        + 380 * c1 * d2**3
        + 1140 * s1 * dd1 * d2  # (76)
        - 380 * c1 * ddd2,
        1140 * s1 * d1**2 * d2
        - 1140 * c1 * d1 * dd2
        + 380 * s1 * d2**3
        - 1140 * c1 * dd1 * d2  # (77)
        - 380 * s1 * ddd2,
        1140 * d2 * dd2,
    ]  # (78)
    return [phi1, phi2, phi3], [a1, a2, a3]


def paper_model():
    t = DH_TABLES["paper"]
    return t.model()


def test_paper_example_numeric_random_states():
    model = paper_model()
    rng = np.random.default_rng(2024)
    link = model.link_names.index("link_2")
    for _ in range(20):
        q = rng.uniform(-2, 2, size=7)
        d = rng.normal(size=(3, 7))
        f = model.motion_fields(q, d)
        phi, a = paper_fields(
            q[0], d[0, 0], d[0, 1], d[1, 0], d[1, 1], d[2, 0], d[2, 1], np.cos, np.sin
        )
        scale = 1 + np.abs(np.asarray(a[2])).max()
        for j in range(3):
            np.testing.assert_allclose(f.phi[link, j], np.array(phi[j], float), rtol=0, atol=1e-12)
            np.testing.assert_allclose(
                f.a[link, j], np.array(a[j], float), rtol=0, atol=1e-12 * scale
            )


def test_paper_example_symbolic_closed_forms_equal_printed_equations():
    phi, a, q, d = hypercomplex_fields(DH_TABLES["paper"], link=2, order=3)
    want_phi, want_a = paper_fields(
        q[0], d[0][0], d[0][1], d[1][0], d[1][1], d[2][0], d[2][1], sp.cos, sp.sin
    )
    for j in range(3):
        assert (phi[j] - sp.Matrix(want_phi[j])).applyfunc(sp.simplify).is_zero_matrix
        assert (a[j] - sp.Matrix(want_a[j])).applyfunc(sp.simplify).is_zero_matrix


def test_direct_symbolic_differentiation_residuals_vanish():
    """Eq. (79): residuals against direct differentiation of the DH map simplify to zero."""
    phi, a, _, _ = hypercomplex_fields(DH_TABLES["paper"], link=2, order=3)
    phi_d, a_d, _, _ = direct_fields(DH_TABLES["paper"], link=2, order=3)
    for j in range(3):
        assert (phi[j] - phi_d[j]).applyfunc(sp.simplify).is_zero_matrix
        assert (a[j] - a_d[j]).applyfunc(sp.simplify).is_zero_matrix


def test_structural_identities_of_step7():
    """Φ_1 skew; screw axes unit and orthogonal to their moments."""
    phi, _, _, _ = hypercomplex_fields(DH_TABLES["paper"], link=2, order=3)
    assert (phi[0] + phi[0].T).applyfunc(sp.simplify).is_zero_matrix
    model = paper_model()
    w = model.twist[1:, :3]
    v = model.twist[1:, 3:]
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), 1, atol=1e-15)
    np.testing.assert_allclose(np.einsum("ij,ij->i", w, v), 0, atol=1e-12)


def _dh_frames(table, theta, scale=1.0):
    """World frames 0..7 of a standard-DH table, Rz(θ) Tz(d) Tx(a) Rx(α) (numpy, lengths ×
    scale)."""
    g, out = np.eye(4), [np.eye(4)]
    for k, th in enumerate(theta):
        al = float(table.alpha_over_pi[k]) * np.pi
        ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
        a, d = float(table.a[k]) * scale, float(table.d[k]) * scale
        g = g @ np.array(
            [
                [ct, -st * ca, st * sa, a * ct],
                [st, ct * ca, -ct * sa, a * st],
                [0, sa, ca, d],
                [0, 0, 0, 1],
            ]
        )
        out.append(g)
    return out


def _urdf_axes(refm, q):
    """World (point, unit direction) of every iiwa joint axis and the flange pose, from
    test/reference.py's independent URDF parser (mpmath FK)."""
    import mpmath

    with mpmath.workdps(30):
        poses = refm.fk({n: mpmath.mpf(float(v)) for n, v in zip(refm.joint_names, q)})
    as_np = lambda T: (  # noqa: E731
        np.array([[float(x) for x in r] for r in T[0]]),
        np.array([float(x) for x in T[1]]),
    )
    axes = []
    for name in refm.joint_names:
        joint = refm.joint_by_name[name]
        rot, p = as_np(poses[joint.child])
        axes.append((p, rot @ np.array([float(x) for x in joint.axis])))
    rot, p = as_np(poses["iiwa_link_ee"])
    flange = np.eye(4)
    flange[:3, :3], flange[:3, 3] = rot, p
    return axes, flange


def test_iiwa7_dh_matches_bundled_urdf_geometry():
    """DH_TABLES["iiwa7"] (340/400/400/126 mm) is config/urdf/iiwa7.urdf: at several configurations
    (θ_k = q_k, no sign flips or offsets) every DH joint axis z_{k-1} through o_{k-1} is the URDF's
    joint-k axis line with the same direction, and DH frame 7 is the URDF flange (position and
    orientation).  DH_TABLES["paper"] (axis 2 at 380 mm, lengths in mm) is not: it is the same
    arm lifted by exactly 40 mm, so it never matches the bundled URDF."""
    import importlib.util
    from pathlib import Path

    here = Path(__file__).resolve().parent
    spec = importlib.util.spec_from_file_location("hyperkin_test_reference", here / "reference.py")
    ref = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ref)
    urdf_path = here.parent / "config" / "urdf" / "iiwa7.urdf"
    refm = ref.load(urdf_path)
    assert refm.joint_names == [f"iiwa_joint_{k}" for k in range(1, 8)]
    urdf = KinematicModel.from_urdf(str(urdf_path))
    iiwa, paper = DH_TABLES["iiwa7"], DH_TABLES["paper"]
    assert (iiwa.unit, paper.unit) == ("m", "mm")
    dh_model = iiwa.model()
    ee = urdf.link_names.index("iiwa_link_ee")
    rng = np.random.default_rng(7)
    configs = [np.zeros(7), np.array([0.0, 0.5, 0.0, -1.0, 0.0, 0.7, 0.0])] + [
        rng.uniform(-2.0, 2.0, 7) for _ in range(4)
    ]
    for q in configs:
        axes, flange = _urdf_axes(refm, q)
        frames = _dh_frames(iiwa, q)
        for k, (p, u) in enumerate(axes):
            z, o = frames[k][:3, 2], frames[k][:3, 3]
            np.testing.assert_allclose(z, u, rtol=0, atol=1e-12, err_msg=f"axis {k + 1} direction")
            assert np.linalg.norm(np.cross(o - p, u)) < 1e-12, (
                f"axis {k + 1}: DH origin off the URDF axis"
            )
        for k in (
            2,
            4,
            6,
        ):  # DH frames k-1 and k sit where the URDF puts joint k (shoulder, elbow, wrist)
            np.testing.assert_allclose(frames[k - 1][:3, 3], axes[k - 1][0], rtol=0, atol=1e-12)
            np.testing.assert_allclose(frames[k][:3, 3], axes[k - 1][0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(frames[7], flange, rtol=0, atol=1e-12, err_msg="flange")
        # the package's own models agree with both
        f_dh = dh_model.motion_fields(q, np.zeros((1, 7)))
        f_urdf = urdf.motion_fields(q, np.zeros((1, 7)))
        for k in range(8):
            np.testing.assert_allclose(
                f_dh.pose[k], frames[k], rtol=0, atol=1e-12, err_msg=f"DH link_{k}"
            )
        np.testing.assert_allclose(f_urdf.pose[ee], flange, rtol=0, atol=1e-12)
        # the paper's table: the same frames 40 mm higher (mm -> m), so off the URDF by 0.040 m
        lifted = _dh_frames(paper, q, scale=1e-3)
        for k in range(1, 8):  # frame 0 is the base for both
            np.testing.assert_allclose(lifted[k][:3, :3], frames[k][:3, :3], rtol=0, atol=1e-12)
            np.testing.assert_allclose(
                lifted[k][:3, 3] - frames[k][:3, 3], [0, 0, 0.040], rtol=0, atol=1e-12
            )
        assert np.linalg.norm(lifted[7][:3, 3] - flange[:3, 3]) == pytest.approx(0.040, abs=1e-12)
    # the published heights at home: axis 2 at 0.340 m, then 0.400, 0.400, 0.126 m to the flange
    f = dh_model.motion_fields(np.zeros(7), np.zeros((1, 7)))
    z = f.pose[:, 2, 3]
    assert z[2] == pytest.approx(0.340)  # frame 2 sits on axis 2
    assert z[4] == pytest.approx(0.740)
    assert z[6] == pytest.approx(1.140)
    assert z[7] == pytest.approx(1.266)
    home_axes, home_flange = _urdf_axes(refm, np.zeros(7))
    np.testing.assert_allclose(
        [home_axes[k][0][2] for k in (1, 3, 5)], [0.340, 0.740, 1.140], rtol=0, atol=1e-15
    )
    assert home_flange[2, 3] == pytest.approx(1.266, abs=1e-15)
    # the paper: 380 mm
    assert _dh_frames(paper, np.zeros(7))[2][2, 3] == pytest.approx(380.0, abs=1e-12)
