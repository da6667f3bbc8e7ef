"""The evaluation paths of KinematicModel agree with each other and with a literal reference.

* ``_evaluate_small``: few samples, log-depth ("jump") scan, block-Toeplitz products;
* ``_evaluate_wide``: large batches, batch-last layout, depth-by-depth scan, O(n²) products;
* ``_evaluate_reference``: eq. (43)–(57) written out with the generic hyperkin_ros.multidual
  ops, one link at a time (also the dtype=object path).

All must agree to 1e-12 (relative to the size of the fields, which grows like j! for order j),
for single samples and batches, on the iiwa, every non-broken test URDF and a random DH chain
with prismatic joints, orders 1..6.
"""

from pathlib import Path

import numpy as np
import pytest

import hyperkin_ros.kinematics as kin
from hyperkin_ros.kinematics import KinematicModel

HERE = Path(__file__).resolve().parent
URDFS = [HERE.parent / "config" / "urdf" / "iiwa7.urdf"] + sorted(
    p for p in (HERE / "urdf").glob("*.urdf") if not p.name.startswith("broken_")
)
TOL = 1e-12


def _dh_chain():
    rng = np.random.default_rng(7)
    m = 6
    return KinematicModel.from_dh(
        rng.uniform(-0.4, 0.4, m),
        rng.uniform(-np.pi, np.pi, m),
        rng.uniform(-0.4, 0.4, m),
        rng.uniform(-1, 1, m),
        prismatic=[False, True, False, False, True, False],
    )


MODELS = [pytest.param(lambda p=p: KinematicModel.from_urdf(p), id=p.stem) for p in URDFS]
MODELS.append(pytest.param(_dh_chain, id="dh_prismatic"))


def _state(model, n, batch, seed):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-2.0, 2.0, (batch, model.dof))
    d = rng.uniform(-2.0, 2.0, (batch, n, model.dof))
    return q, d


def _close(got, want, what):
    phi, a, pose = got
    rphi, ra, rpose = want
    assert phi.shape == rphi.shape and a.shape == ra.shape and pose.shape == rpose.shape, what
    for x, y, name in ((phi, rphi, "phi"), (a, ra, "a"), (pose, rpose, "pose")):
        scale = max(1.0, float(np.abs(y).max(initial=0.0)))
        err = float(np.abs(x - y).max(initial=0.0))
        assert err <= TOL * scale, f"{what}: {name} differs by {err:.3g} (scale {scale:.3g})"


@pytest.mark.parametrize("make", MODELS)
@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 6])
def test_paths_agree_with_reference(make, n, monkeypatch):
    model = make()
    monkeypatch.setattr(kin, "_WIDE_CHUNK", 5)  # several chunks, one of them partial
    q, d = _state(model, n, 12, seed=n)
    ref = model._evaluate_reference(q, d, n)
    _close(model._evaluate_small(q, d, n), ref, "small (jump scan)")
    _close(model._evaluate_wide(q, d, n), ref, "wide (depth scan)")
    # The public entry point: single samples and batches on either side of the switch.
    for batch in (1, kin._SMALL_BATCH_MAX, kin._SMALL_BATCH_MAX + 1):
        qb, db = _state(model, n, batch, seed=100 + batch)
        rb = model._evaluate_reference(qb, db, n)
        f = model.motion_fields(qb, db)
        _close((f.phi, f.a, f.pose), rb, f"motion_fields batch {batch}")
    f = model.motion_fields(q[3], d[3])
    _close(
        (f.phi[None], f.a[None], f.pose[None]), tuple(x[3:4] for x in ref), "motion_fields single"
    )


@pytest.mark.parametrize("make", MODELS[:1] + MODELS[-1:])
def test_single_equals_batch_rows(make):
    model = make()
    q, d = _state(model, 3, 40, seed=3)
    batch = model.motion_fields(q, d)
    for i in (0, 17, 39):
        one = model.motion_fields(q[i], d[i])
        _close((one.phi, one.a, one.pose), (batch.phi[i], batch.a[i], batch.pose[i]), f"row {i}")


def test_results_are_not_shared_between_calls():
    model = KinematicModel.from_urdf(URDFS[0])
    q, d = _state(model, 3, 1, seed=0)
    first = model.motion_fields(q[0], d[0])
    kept = first.phi.copy(), first.a.copy(), first.pose.copy()
    model.motion_fields(q[0] + 0.5, d[0] * 2)
    model.motion_fields(np.tile(q, (50, 1)), np.tile(d, (50, 1, 1)))
    _close((first.phi, first.a, first.pose), kept, "earlier result after later calls")


def test_finite_check_messages_and_overflowing_sums():
    model = KinematicModel.from_urdf(URDFS[0])
    q, d = np.zeros(model.dof), np.zeros((3, model.dof))
    bad = d.copy()
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match=r"derivatives has a non-finite value at index \(1, 2\)"):
        model.motion_fields(q, bad)
    badq = q.copy()
    badq[4] = np.inf
    with pytest.raises(
        ValueError, match=r"q has a non-finite value at index \(4,\) \(joint 'iiwa_joint_5'\)"
    ):
        model.motion_fields(badq, d)
    huge = np.full((3, model.dof), 1e308)  # finite values whose sum overflows: still accepted
    with np.errstate(all="ignore"):  # (the fields themselves overflow, as they must)
        model.motion_fields(q, huge)


def test_sympy_objects_two_link_dh():
    sympy = pytest.importorskip("sympy")
    model = KinematicModel.from_dh(
        [0.2, 0.3], [np.pi / 2, 0.0], [0.38, 0.0], prismatic=[False, True]
    )
    qs = sympy.symbols("q1 q2")
    ds = sympy.symbols("dq1 dq2 ddq1 ddq2 dddq1 dddq2")
    f = model.motion_fields(np.array(qs, dtype=object), np.array(ds, dtype=object).reshape(3, 2))
    assert f.phi.dtype == object and f.phi.shape == (3, 3, 3, 3) and f.a.shape == (3, 3, 3)
    rng = np.random.default_rng(5)
    qv, dv = rng.uniform(-1, 1, 2), rng.uniform(-1, 1, (3, 2))
    subs = dict(zip(qs, qv)) | dict(zip(ds, dv.ravel()))
    num = model.motion_fields(qv, dv)
    to_float = np.vectorize(lambda e: float(sympy.sympify(e).subs(subs)))
    _close(
        (to_float(f.phi), to_float(f.a), to_float(f.pose)),
        (num.phi, num.a, num.pose),
        "sympy vs float",
    )


@pytest.mark.parametrize("make", MODELS)
@pytest.mark.parametrize("n", [1, 3, 6])
def test_compiled_path_agrees(make, n):
    """The compiled kernel (hyperkin_ros._poe_kernel), when numba is installed."""
    fast = kin._compiled_kernel()
    if fast is None:
        pytest.skip("numba not installed (or HYPERKIN_FAST=0): the compiled path is optional")
    model = make()
    for batch in (1, 9):
        q, d = _state(model, n, batch, seed=50 + n)
        _close(
            fast.evaluate(model, q, d, n),
            model._evaluate_reference(q, d, n),
            f"compiled, batch {batch}",
        )
