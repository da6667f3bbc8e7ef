"""ω and ω̇ of MotionFields against central differences of the link rotations R(t).

Independent value: the rotations of every link along the polynomial joint trajectory
q(t) = q + q̇ t + q̈ t²/2 + q⃛ t³/6 (mimic joints follow their masters), by test/reference.py's
own URDF parser and forward kinematics (mpmath, no hyperkin_ros code) at 40 digits; Ṙ(0) and
R̈(0) by 5-point central differences with step h = 1e-6 s (truncation ~h⁴ ≈ 1e-24, rounding
~1e-40 / h² = 1e-28).  Then, in world axes,

    ω̂ = Ṙ Rᵀ,    d/dt(ω̂) = ω̇^ = R̈ Rᵀ + Ṙ Ṙᵀ,

and MotionFields.angular_velocity() (vee Φ₁) and angular_acceleration() (skew part of Φ₂,
i.e. vee(Φ₂ − Φ₁²)) must match to 1e-12 rad/s^j.  The tolerance is far below |ω| and
|ω̇| (order 1 here), so negating ω, or taking vee(Φ₂ + Φ₁) for ω̇, fails.
"""

import importlib.util
from pathlib import Path

import mpmath
import numpy as np
import pytest

from hyperkin_ros.kinematics import KinematicModel

HERE = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("hyperkin_test_reference", HERE / "reference.py")
reference = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(reference)
ROBOTS = [HERE.parent / "config" / "urdf" / "iiwa7.urdf", HERE / "urdf" / "panda_like.urdf"]
DIGITS = 40
STEP = mpmath.mpf("1e-6")
TOL = 1e-12  # rad/s, rad/s² (the fields agree to ~1e-15 here)


def _vee(m):
    """ω from a 3×3 matrix whose skew part is ω̂ (the skew part only)."""
    return 0.5 * np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])


def _rotations(ref, q, d, t):
    """{link: R(t)} (mpf 3×3 lists) along q(t) = q + Σ_j d[j-1] t^j / j!."""
    qt = {
        name: mpmath.mpf(q[c])
        + sum(
            mpmath.mpf(d[j, c]) * t ** (j + 1) / mpmath.factorial(j + 1) for j in range(d.shape[0])
        )
        for c, name in enumerate(ref.joint_names)
    }
    return {link: pose[0] for link, pose in ref.fk(qt).items()}


def _fd_angular(ref, q, d, links):
    """(ω, ω̇) of each link (L, 3) from 5-point central differences of R(t) at t = 0."""
    with mpmath.workdps(DIGITS):
        h = STEP
        r = {k: _rotations(ref, q, d, k * h) for k in (-2, -1, 0, 1, 2)}
        w, wd = [], []
        for link in links:
            m = [mpmath.matrix(r[k][link]) for k in (-2, -1, 0, 1, 2)]
            r0 = m[2]
            r1 = (m[0] - 8 * m[1] + 8 * m[3] - m[4]) / (12 * h)
            r2 = (-m[0] + 16 * m[1] - 30 * m[2] + 16 * m[3] - m[4]) / (12 * h**2)
            w_hat = r1 * r0.T
            wd_hat = r2 * r0.T + r1 * r1.T
            w.append(_vee(np.array(w_hat.tolist(), dtype=float)))
            wd.append(_vee(np.array(wd_hat.tolist(), dtype=float)))
    return np.array(w), np.array(wd)


def _states(model, count, seed):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        yield rng.uniform(-1.5, 1.5, model.dof), rng.uniform(-1.5, 1.5, (3, model.dof))


@pytest.mark.parametrize("urdf", ROBOTS, ids=lambda p: p.stem)
def test_angular_velocity_and_acceleration_match_differences_of_the_rotations(urdf):
    model = KinematicModel.from_urdf(urdf)
    ref = reference.load(str(urdf))
    assert list(ref.joint_names) == list(model.joint_names)
    moving = 0
    for q, d in _states(model, 3, seed=len(urdf.stem)):
        w_fd, wd_fd = _fd_angular(ref, q, d, model.link_names)
        f = model.motion_fields(q, d)
        w, wd = f.angular_velocity(), f.angular_acceleration()
        assert w.shape == wd.shape == (len(model.link_names), 3)
        err_w, err_wd = np.abs(w - w_fd).max(), np.abs(wd - wd_fd).max()
        assert err_w <= TOL, f"ω differs from Ṙ Rᵀ by {err_w:.3g} rad/s"
        assert err_wd <= TOL, f"ω̇ differs from d(Ṙ Rᵀ)/dt by {err_wd:.3g} rad/s²"
        # the states move: |ω|, |ω̇| of the distal link are far above the tolerance
        moving += np.linalg.norm(w_fd[-1]) > 0.1 and np.linalg.norm(wd_fd[-1]) > 0.1
        # batched fields give the same ω, ω̇ per sample
        fb = model.motion_fields(np.stack([q, q]), np.stack([d, d]))
        np.testing.assert_array_equal(fb.angular_velocity()[1], w)
        np.testing.assert_array_equal(fb.angular_acceleration()[0], wd)
    assert moving == 3


def test_angular_acceleration_is_vee_of_phi2_minus_phi1_squared():
    """Φ₂ = ω̇^ + ω̂² (ω̂² symmetric): its skew part is vee(Φ₂ − Φ₁²), as the docstring says."""
    model = KinematicModel.from_urdf(ROBOTS[0])
    q, d = next(_states(model, 1, seed=3))
    f = model.motion_fields(q, d)
    phi1, phi2 = f.phi[:, 0], f.phi[:, 1]
    want = np.array([_vee(p2 - p1 @ p1) for p1, p2 in zip(phi1, phi2)])
    np.testing.assert_allclose(f.angular_acceleration(), want, rtol=0, atol=1e-12)
    assert np.abs(want[-1]).max() > 0.1  # not a zero state


def test_angular_acceleration_needs_order_two():
    model = KinematicModel.from_urdf(ROBOTS[0])
    f = model.motion_fields(np.zeros(model.dof), np.ones((1, model.dof)))
    with pytest.raises(ValueError, match="order >= 2"):
        f.angular_acceleration()
