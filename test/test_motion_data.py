"""KinematicModel.create_data and motion_fields(..., out=data): the model/data split.

Both evaluation paths (the compiled kernel when numba is on, and the numpy paths): the
numbers written into ``out`` equal the plain call's bit for bit, single sample and batch;
``out`` is returned and keeps its arrays; an ``out`` of the wrong order, batch, links or
layout is refused with a ValueError naming the problem and left unchanged, as on a
non-finite input.
"""

from pathlib import Path

import numpy as np
import pytest

import hyperkin_ros.kinematics as kin
from hyperkin_ros.kinematics import KinematicModel, MotionFields

HERE = Path(__file__).resolve().parent
IIWA = HERE.parent / "config" / "urdf" / "iiwa7.urdf"
PANDA = HERE / "urdf" / "panda_like.urdf"


def _compiled_or_skip():
    if kin._compiled_kernel() is None:
        pytest.skip("compiled code is off (numba missing or HYPERKIN_FAST=0): the numpy case runs")


@pytest.fixture(params=["compiled", "numpy"])
def path(request, monkeypatch):
    """Which evaluation path motion_fields takes (the kernel switch of hyperkin_ros.kinematics)."""
    if request.param == "compiled":
        _compiled_or_skip()
    else:
        monkeypatch.setattr(kin, "_KERNEL", [None])
    return request.param


def _state(model, n, batch, seed):
    rng = np.random.default_rng(seed)
    lead = () if batch is None else (batch,)
    return rng.uniform(-2, 2, lead + (model.dof,)), rng.uniform(-2, 2, lead + (n, model.dof))


def _equal(got: MotionFields, want: MotionFields):
    assert got.order == want.order and got.link_names == want.link_names
    for name in ("phi", "a", "pose"):
        x, y = getattr(got, name), getattr(want, name)
        assert x.shape == y.shape, name
        assert np.array_equal(x, y), f"{name} differs by {np.abs(x - y).max():.3g}"


@pytest.mark.parametrize("urdf", [IIWA, PANDA], ids=lambda p: p.stem)
@pytest.mark.parametrize("batch", [None, 1, 7])
def test_out_equals_the_plain_call_bit_for_bit(path, urdf, batch):
    model = KinematicModel.from_urdf(urdf)
    n = 3
    data = model.create_data(n, batch=batch)
    arrays = data.phi, data.a, data.pose
    for seed in range(4):  # repeated calls: the first validates, the later ones reuse
        q, d = _state(model, n, batch, seed)
        got = model.motion_fields(q, d, out=data)
        assert got is data and (data.phi, data.a, data.pose) == arrays
        _equal(data, model.motion_fields(q, d))
        assert np.abs(data.phi).max() > 0.1  # filled, not the zeros of create_data


def test_create_data_shapes():
    model = KinematicModel.from_urdf(IIWA)
    nl = len(model.link_names)
    one, many = model.create_data(4), model.create_data(2, batch=5)
    assert (one.phi.shape, one.a.shape, one.pose.shape) == ((nl, 4, 3, 3), (nl, 4, 3), (nl, 4, 4))
    assert (many.phi.shape, many.a.shape, many.pose.shape) == (
        (5, nl, 2, 3, 3),
        (5, nl, 2, 3),
        (5, nl, 4, 4),
    )
    assert one.order == 4 and many.order == 2 and many.batched and not one.batched
    assert one.link_names == model.link_names
    for bad in (0, kin.MAX_ORDER + 1, 2.0, True, "3"):
        with pytest.raises(ValueError, match="order must be an integer"):
            model.create_data(bad)
    for bad in (-1, 2.5, False):
        with pytest.raises(ValueError, match="batch must be None"):
            model.create_data(3, batch=bad)


def _refused(model, q, d, out, match):
    kept = out.phi.copy(), out.a.copy(), out.pose.copy()
    with pytest.raises(ValueError, match=match):
        model.motion_fields(q, d, out=out)
    for x, y in zip((out.phi, out.a, out.pose), kept):
        assert np.array_equal(x, y), "a refused call changed out"


def test_wrong_out_is_refused_and_left_unchanged(path):
    model = KinematicModel.from_urdf(IIWA)
    q, d = _state(model, 3, None, 1)
    qb, db = _state(model, 3, 4, 2)
    single, batch = model.create_data(3), model.create_data(3, batch=4)
    model.motion_fields(q, d, out=single)  # validated once: the next checks still hold
    model.motion_fields(qb, db, out=batch)
    _refused(
        model,
        q,
        d[:2],
        single,
        r"out has order 3 but derivatives have n = 2 rows; use model\.create_data\(2\)",
    )
    _refused(
        model,
        qb,
        db,
        single,
        r"out\.phi has shape \(9, 3, 3, 3\) but q of shape \(4, 7\) needs "
        r"\(4, 9, 3, 3, 3\); use model\.create_data\(3, batch=4\)",
    )
    _refused(
        model, q, d, batch, r"out\.phi has shape \(4, 9, 3, 3, 3\) but q of shape \(7,\) needs"
    )
    _refused(
        model,
        qb[:3],
        db[:3],
        batch,
        r"needs \(3, 9, 3, 3, 3\); use model\.create_data\(3, batch=3\)",
    )
    other = KinematicModel.from_urdf(PANDA).create_data(3)
    _refused(model, q, d, other, "out was made for other links")
    same_size = MotionFields(("x",) * len(model.link_names), 3, single.phi, single.a, single.pose)
    _refused(model, q, d, same_size, "out was made for other links")
    foreign = MotionFields(
        model.link_names, 3, single.phi, single.a.astype(np.float32), single.pose
    )
    _refused(
        model, q, d, foreign, r"out\.a must be a writeable, aligned, C-contiguous float64 array"
    )
    strided = MotionFields(
        model.link_names, 3, single.phi, single.a, np.zeros((9, 4, 8))[:, :, ::2]
    )
    _refused(
        model, q, d, strided, r"out\.pose must be a writeable, aligned, C-contiguous float64 array"
    )
    raw = np.zeros(single.a.nbytes + 1, dtype=np.uint8)[1:]  # float64 data at an odd address
    unaligned = MotionFields(
        model.link_names, 3, single.phi, raw.view(np.float64).reshape(single.a.shape), single.pose
    )
    _refused(
        model, q, d, unaligned, r"out\.a must be a writeable, aligned, C-contiguous float64 array"
    )
    locked = model.create_data(3)
    locked.pose.setflags(write=False)
    _refused(model, q, d, locked, r"out\.pose must be a writeable")
    with pytest.raises(ValueError, match="out must be the MotionFields of model.create_data"):
        model.motion_fields(q, d, out=(single.phi, single.a, single.pose))
    bad = q.copy()
    bad[2] = np.nan
    _refused(
        model, bad, d, single, r"q has a non-finite value at index \(2,\) \(joint 'iiwa_joint_3'\)"
    )
    badb = db.copy()
    badb[3, 1, 6] = -np.inf
    _refused(
        model,
        qb,
        badb,
        batch,
        r"derivatives has a non-finite value at index \(3, 1, 6\) \(joint 'iiwa_joint_7'\)",
    )


def test_reshaped_out_array_is_caught_after_validation():
    """The fast path trusts an `out` it validated before, but the kernel still checks shapes."""
    _compiled_or_skip()
    model = KinematicModel.from_urdf(IIWA)
    q, d = _state(model, 3, None, 4)
    data = model.create_data(3)
    model.motion_fields(q, d, out=data)
    data.phi.shape = (data.phi.size,)  # same array object, other shape
    with pytest.raises(ValueError, match=r"out\.phi has shape \(243,\)"):
        model.motion_fields(q, d, out=data)


def test_inputs_of_any_layout_give_the_same_numbers(path):
    """Non-contiguous, read-only, Fortran-ordered or integer inputs take the checked path."""
    model = KinematicModel.from_urdf(IIWA)
    q, d = _state(model, 3, 5, 6)
    want = model.motion_fields(q, d)
    wide_q = np.zeros((5, 2 * model.dof))
    wide_q[:, ::2] = q
    locked_d = d.copy()
    locked_d.setflags(write=False)
    _equal(model.motion_fields(wide_q[:, ::2], np.asfortranarray(d)), want)
    _equal(model.motion_fields(q, locked_d), want)
    data = model.create_data(3, batch=5)
    _equal(model.motion_fields(wide_q[:, ::2], locked_d, out=data), want)
    qi, di = np.arange(model.dof), np.ones((2, model.dof), dtype=np.int32)
    _equal(model.motion_fields(qi, di), model.motion_fields(qi.astype(float), di.astype(float)))


def test_plain_results_are_fresh_arrays(path):
    model = KinematicModel.from_urdf(IIWA)
    q, d = _state(model, 2, None, 8)
    first, second = model.motion_fields(q, d), model.motion_fields(q, d)
    assert first.phi is not second.phi and not np.shares_memory(first.phi, second.phi)
    assert type(first) is MotionFields and first.phi.flags.writeable
    with pytest.raises(AttributeError):  # still the frozen dataclass
        first.order = 3


def test_validated_outs_take_the_fast_path_and_are_not_kept_alive(monkeypatch):
    """Two `out`s used in turn (e.g. one per thread) are each checked once; the model holds no
    strong reference to them."""
    import gc
    import weakref

    _compiled_or_skip()
    model = KinematicModel.from_urdf(IIWA)
    checked = []
    full = model._motion_fields_checked
    monkeypatch.setattr(
        model, "_motion_fields_checked", lambda *args: checked.append(1) or full(*args)
    )
    one, many = model.create_data(3), model.create_data(3, batch=6)
    q, d = _state(model, 3, None, 9)
    qb, db = _state(model, 3, 6, 10)
    for _ in range(3):
        model.motion_fields(q, d, out=one)
        model.motion_fields(qb, db, out=many)
    assert len(checked) == 2  # the first call with each out
    _equal(one, model.motion_fields(q, d))
    _equal(many, model.motion_fields(qb, db))
    gone = weakref.ref(many)
    del many
    gc.collect()
    assert gone() is None
