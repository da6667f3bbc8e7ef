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
    phi2 = [[-c1**2 * d2**2 - d1**2, -c1 * s1 * d2**2 - dd1, c1 * dd2 - 2 * s1 * d1 * d2],  # (63)
            [-c1 * s1 * d2**2 + dd1, -d1**2 - s1**2 * d2**2, s1 * dd2 + 2 * c1 * d1 * d2],
            [-c1 * dd2, -s1 * dd2, -d2**2]]
    a2 = [760 * s1 * d1 * d2 - 380 * c1 * dd2, -380 * s1 * dd2 - 760 * c1 * d1 * d2, 380 * d2**2]  # (64)
    phi3 = [[-3 * c1**2 * d2 * dd2 + 3 * s1 * c1 * d1 * d2**2 - 3 * d1 * dd1,  # (66)
             d1**3 + 3 * d1 * d2**2 * s1**2 - 3 * c1 * s1 * d2 * dd2 - ddd1,  # (67)
             -3 * c1 * d1**2 * d2 - 3 * s1 * d1 * dd2 - c1 * d2**3 - 3 * s1 * dd1 * d2 + c1 * ddd2],  # (68)
            [-3 * c1**2 * d1 * d2**2 - 3 * s1 * c1 * d2 * dd2 - d1**3 + ddd1,  # (69)
             -3 * c1 * s1 * d1 * d2**2 - 3 * s1**2 * d2 * dd2 - 3 * d1 * dd1,  # (70)
             -3 * s1 * d1**2 * d2 + 3 * c1 * d1 * dd2 - s1 * d2**3 + 3 * c1 * dd1 * d2 + s1 * ddd2],  # (71)
            [c1 * d2**3 - c1 * ddd2, s1 * d2**3 - s1 * ddd2, -3 * d2 * dd2]]  # (72)–(74)
    a3 = [1140 * c1 * d1**2 * d2 + 1140 * s1 * d1 * dd2 + 380 * c1 * d2**3 + 1140 * s1 * dd1 * d2  # (76)
          - 380 * c1 * ddd2,
          1140 * s1 * d1**2 * d2 - 1140 * c1 * d1 * dd2 + 380 * s1 * d2**3 - 1140 * c1 * dd1 * d2  # (77)
          - 380 * s1 * ddd2,
          1140 * d2 * dd2]  # (78)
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
        phi, a = paper_fields(q[0], d[0, 0], d[0, 1], d[1, 0], d[1, 1], d[2, 0], d[2, 1], np.cos, np.sin)
        scale = 1 + np.abs(np.asarray(a[2])).max()
        for j in range(3):
            np.testing.assert_allclose(f.phi[link, j], np.array(phi[j], float), rtol=0, atol=1e-12)
            np.testing.assert_allclose(f.a[link, j], np.array(a[j], float), rtol=0, atol=1e-12 * scale)


def test_paper_example_symbolic_closed_forms_equal_printed_equations():
    phi, a, q, d = hypercomplex_fields(DH_TABLES["paper"], link=2, order=3)
    want_phi, want_a = paper_fields(q[0], d[0][0], d[0][1], d[1][0], d[1][1], d[2][0], d[2][1],
                                    sp.cos, sp.sin)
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


def test_iiwa7_dh_matches_bundled_urdf_geometry():
    """The real iiwa 7 (340/400/400/126 mm): axis heights at home from the DH table."""
    model = DH_TABLES["iiwa7"].model()
    f = model.motion_fields(np.zeros(7), np.zeros((1, 7)))
    z = f.pose[:, 2, 3]
    assert z[2] == pytest.approx(0.340)  # frame 2 sits on axis 2
    assert z[4] == pytest.approx(0.740)
    assert z[6] == pytest.approx(1.140)
    assert z[7] == pytest.approx(1.266)
