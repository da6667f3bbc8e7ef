"""JointStates split over several messages: the merge rule (hyperkin_ros/node/joint_merge.py) on
its own and through InputHandler, checked against an unsplit stream and exact polynomials."""

import math
from pathlib import Path

import numpy as np
import pytest
from numpy.polynomial import polynomial as P

from hyperkin_ros.estimator import CausalPolyEstimator
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.node import REASONS, HandlerConfig, InputHandler, Output, Rejection
from hyperkin_ros.node.joint_merge import MAX_GROUPS, JointStateMerger, taylor_shift
from hyperkin_ros.resources import bundled_urdf

IIWA = KinematicModel.from_urdf(str(bundled_urdf()))
PANDA = KinematicModel.from_urdf(Path(__file__).parent / "urdf" / "panda_like.urdf")
T0 = 50 * 10**9  # ns
MS = 10**6
FIXED = {"estimator_window": 15}  # the fixed causal fit (exact for cubics): the merging under test


class _Obj:
    pass


def js(t_ns, names, q, v=()):
    """A duck-typed sensor_msgs/JointState."""
    m = _Obj()
    m.header = _Obj()
    m.header.stamp = _Obj()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(int(t_ns), 10**9)
    m.name, m.position, m.velocity, m.effort = list(names), list(q), list(v), []
    return m


class Cubic:
    """Exact joint trajectories q_j(t) = Σ_k c_kj (t - T0)^k (t in ns, degree 3)."""

    def __init__(self, dof, seed=0):
        self.c = np.random.default_rng(seed).uniform(-1, 1, size=(4, dof))

    def jet(self, t_ns, order=3):
        """(q (dof,), derivatives (order, dof)) at ``t_ns``: polyder / polyval (independent of
        the Taylor shift under test)."""
        x = (t_ns - T0) * 1e-9
        rows = [P.polyval(x, P.polyder(self.c, j)) for j in range(order + 1)]
        return rows[0], np.array(rows[1:])


def merger(dof=7, max_age=0.1, order=3, window=15):
    names = [f"j{i}" for i in range(dof)]
    make = lambda k: CausalPolyEstimator(k, order, window=window, timeout=max(0.1, max_age))  # noqa: E731
    return JointStateMerger(names, order, make, max_age)


def add(m, cols, t, traj):
    q, _ = traj.jet(t)
    cols = np.asarray(cols, dtype=np.intp)
    return m.add(tuple(cols.tolist()), cols, t, q[cols], None)


# ----------------------------------------------------------------------------- the math
def test_taylor_shift_is_exact_for_polynomials():
    """A jet moved dt by its Taylor series equals the polynomial's jet at t + dt (polyval)."""
    traj = Cubic(5, seed=3)
    t, dt = T0 + 7 * MS, 0.037
    q, d = traj.jet(t)
    moved = taylor_shift(np.vstack([q[None], d]), dt)
    q2, d2 = traj.jet(t + int(round(dt * 1e9)))
    np.testing.assert_allclose(moved, np.vstack([q2[None], d2]), rtol=0, atol=1e-13)
    np.testing.assert_array_equal(taylor_shift(np.vstack([q[None], d]), 0.0)[0], q)


# ----------------------------------------------------------------------------- the instants
A, B = [0, 1, 2, 3], [4, 5, 6]


def test_shared_stamps_one_instant_when_every_group_arrived_in_any_order():
    """4 + 3 at the same stamps: each instant closes when its second message arrives, whichever
    group comes first, once; the values equal one estimator over all seven joints (1e-12)."""
    traj, m = Cubic(7), merger()
    full = CausalPolyEstimator(7, 3, window=15, timeout=0.1)
    rng = np.random.default_rng(1)
    closed = []
    for i in range(40):
        t = T0 + i * MS
        first, second = (A, B) if rng.random() < 0.5 else (B, A)
        r1, r2 = add(m, first, t, traj), add(m, second, t, traj)
        d_full = full.update(t, traj.jet(t)[0])
        if i >= 1:  # (the first instant: until every joint was seen)
            assert r1 == [] and [s for s, _ in r2] == [t]
        closed += r1 + r2
        t_c, sample = (r1 + r2)[-1]
        assert t_c == t
        if d_full is None:
            assert sample[0] == "estimator_warmup"
        else:
            np.testing.assert_array_equal(sample[0], traj.jet(t)[0])
            np.testing.assert_allclose(sample[1], d_full, rtol=1e-12, atol=1e-12)
    assert [s for s, _ in closed] == [T0 + i * MS for i in range(40)]  # one per instant


def test_a_later_stamp_closes_an_open_instant_and_late_messages_only_update():
    """B's message at t lost / delayed past A's t + 1: instant t closes on A(t + 1) with B
    extrapolated from t - 1; B(t) then arrives late (history only, no output); the next
    instants are in step again."""
    traj, m = Cubic(7, seed=2), merger()
    for i in range(20):
        add(m, A, T0 + i * MS, traj), add(m, B, T0 + i * MS, traj)
    t = T0 + 20 * MS
    assert add(m, A, t, traj) == []  # waits for B
    r = add(m, A, t + MS, traj)  # B(t) not there: t closes, t + 1 (B not due) too
    assert [s for s, _ in r] == [t, t + MS]
    for (s, (q, d)), age in zip(r, (MS, 2 * MS)):
        want_q, want_d = traj.jet(s)
        np.testing.assert_allclose(q, want_q, rtol=0, atol=1e-12)  # B extrapolated 1 and 2 ms
        np.testing.assert_allclose(d, want_d, rtol=0, atol=1e-7)
    assert add(m, B, t, traj) == [] and add(m, B, t + MS, traj) == []  # late: history only
    assert m.last_stamp(tuple(B)) == t + MS
    assert add(m, B, t + 2 * MS, traj) == []  # in step again: waits for A
    assert [s for s, _ in add(m, A, t + 2 * MS, traj)] == [t + 2 * MS]


def test_slow_group_does_not_hold_back_and_is_waited_for_at_its_own_instants():
    """Gripper (one joint) at a tenth of the arm's rate, same clock: every arm message closes
    its instant at once, except at the gripper's instants (it is due), where the instant closes
    on the gripper's message, arm first or gripper first; the gripper's joint is extrapolated
    to the arm's stamps exactly (cubic, Taylor of the fitted jet)."""
    traj, m = Cubic(7, seed=4), merger(dof=7)
    arm, grip = list(range(6)), [6]
    outs = {}
    for i in range(200):
        t = T0 + i * 10 * MS  # arm at 100 Hz, gripper at 10 Hz
        due = i % 10 == 0
        if due and i % 20 == 0:  # gripper first: waits for the arm (due at t)
            r = add(m, grip, t, traj)
            assert r == [] or i < 30
            r += add(m, arm, t, traj)
        else:
            r = add(m, arm, t, traj)
            if due:
                assert r == [] or i < 30  # waits for the gripper
                r += add(m, grip, t, traj)
            elif i == 1:  # the gripper, seen once with the arm, is due the next time
                assert r == []
            elif i == 2:  # it was not: a later stamp closes that instant
                assert [s for s, _ in r] == [t - 10 * MS, t]
            else:
                assert [s for s, _ in r] == [t]  # not held back
        outs.update(r)
    assert sorted(outs) == [T0 + i * 10 * MS for i in range(200)]
    for t, sample in outs.items():
        if t < T0 + 400 * MS:
            continue  # (warm-up of the 10 Hz fit)
        want_q, want_d = traj.jet(t)
        q, d = sample
        np.testing.assert_allclose(q, want_q, rtol=0, atol=1e-10)
        np.testing.assert_allclose(d, want_d, rtol=0, atol=1e-6)


def test_stale_joint_after_max_age_and_first_instant_waits_for_every_joint():
    """Until every joint was seen, an instant closes only on a later stamp (missing_joint);
    a group silent for more than max_age makes stale_joint (exactly max_age is still merged)."""
    traj, m = Cubic(7, seed=5), merger(max_age=0.05)
    assert add(m, A, T0, traj) == []
    r = add(m, A, T0 + MS, traj)
    assert [(s, x[0]) for s, x in r] == [(T0, "missing_joint")]
    assert "j4" in r[0][1][1] and "j0" not in r[0][1][1]
    for i in range(1, 30):
        add(m, B, T0 + i * MS, traj), add(m, A, T0 + (i + 1) * MS, traj)
    last_b = T0 + 29 * MS
    r = add(m, A, last_b + 50 * MS, traj) + add(m, A, last_b + 50 * MS + 1, traj)
    assert [s for s, _ in r][-2:] == [last_b + 50 * MS, last_b + 50 * MS + 1]
    assert isinstance(r[-2][1][0], np.ndarray)  # 50 ms old: merged
    reason, detail = r[-1][1]
    assert reason == "stale_joint" and reason in REASONS
    assert "['j4', 'j5', 'j6']" in detail and "0.050 s" in detail and "max_age 0.05" in detail


@pytest.mark.filterwarnings("ignore:overflow encountered")
def test_warmup_overflow_and_group_bound():
    """The reasons of a merged sample still warming up / overflowed; at most MAX_GROUPS kept."""
    traj, m = Cubic(7, seed=6), merger()
    add(m, A, T0, traj)
    ((s, (reason, detail)),) = add(m, B, T0, traj)
    assert reason == "estimator_warmup" and "1 of the samples" in detail
    m2 = merger()
    for i in range(4):  # (4 samples fill a cubic fit without velocities)
        t = T0 + i * MS
        q = np.full(7, 1e300 * (-1) ** i)  # a fit of ±1e300 over 1 ms overflows
        m2.add(tuple(A), np.array(A), t, q[A], None)
        r = m2.add(tuple(B), np.array(B), t, q[B], None)
    assert r[-1][1][0] == "non_finite_output" and m2.groups[tuple(A)].estimator.count == 0
    m3 = merger(dof=40)
    for i in range(MAX_GROUPS + 5):  # distinct groups: the oldest ones are dropped
        cols = np.array([i % 40, (i + 1) % 40])
        m3.add(tuple(cols.tolist()), cols, T0 + i * MS, np.zeros(2), None)
    assert len(m3.groups) == MAX_GROUPS


# ----------------------------------------------------------------------------- the handler
def _stream_4_3(h, traj, t, order_first):
    names = IIWA.joint_names
    q = traj.jet(t)[0]
    parts = (A, B) if order_first else (B, A)
    res = []
    for cols in parts:  # unknown names mixed in: ignored and counted
        nm = [names[c] for c in cols] + ["gripper_aux"]
        pos = [q[c] for c in cols] + [9.0]
        res += h.handle_joint_state_merged(js(t, nm, pos))
    return res


def test_handler_split_4_3_equals_the_unsplit_stream():
    """The handler fed 4 + 3 (random order, an unknown joint in each) gives one Output per stamp
    equal to the unsplit stream's to 1e-12 (fields, bounds, inputs), stamps and counters."""
    traj = Cubic(7, seed=7)
    cfg = HandlerConfig(order=3, jerk_limit=5.0, **FIXED)
    one, split = InputHandler(IIWA, cfg), InputHandler(IIWA, cfg)
    rng = np.random.default_rng(2)
    n_out = 0
    for i in range(60):
        t = T0 + i * MS
        ref = one.handle_joint_state(js(t, IIWA.joint_names, traj.jet(t)[0]))
        got = _stream_4_3(split, traj, t, rng.random() < 0.5)
        assert len(got) == 1 and type(got[0]) is type(ref)
        if isinstance(ref, Rejection):
            assert ref.reason == got[0].reason == "estimator_warmup"
            continue
        g = got[0]
        n_out += 1
        assert (g.stamp_sec, g.stamp_nanosec) == (ref.stamp_sec, ref.stamp_nanosec)
        assert g.estimated and g.frame_id == ref.frame_id
        for name in ("q", "derivatives", "phi", "a", "origin", "max_jerk", "margin", "max_speed"):
            np.testing.assert_allclose(
                getattr(g, name), getattr(ref, name), rtol=1e-12, atol=1e-12, err_msg=name
            )
        np.testing.assert_array_equal(g.exceeded, ref.exceeded)
    assert n_out == 60 - 3 and split.accepted == one.accepted == n_out
    assert split.accepted_by_input["joint_states"] == n_out
    assert split.rejected == one.rejected and split.unknown_joints["gripper_aux"] == 120
    assert one._merge is None  # the unsplit stream never builds a merger (the old path)


def test_handler_gripper_at_a_tenth_of_the_arm_rate_with_a_mimic_joint():
    """Panda-like: arm (7 joints) at 1 kHz, gripper (finger_joint1 and its mimic finger_joint2)
    at 100 Hz on the same clock: an Output for every arm stamp, each returned by the message
    that completes it (the arm's, except at the gripper's own instants); the gripper's joint
    extrapolated to the arm's stamps equals the exact polynomial, the mimic finger's fields
    (given 9.0 in the message: ignored) equal the model's for the exact joint values."""
    traj = Cubic(8, seed=9)
    h = InputHandler(PANDA, HandlerConfig(order=3, **FIXED))
    arm, finger = list(PANDA.joint_names[:7]), PANDA.joint_names[7]
    outs = []
    for i in range(400):
        t = T0 + i * MS
        q = traj.jet(t)[0]
        r = h.handle_joint_state_merged(js(t, arm, q[:7]))
        if i % 10 == 0 and i >= 20:
            assert r == []  # the gripper is due (its last period foresees it): wait for it
        if i % 10 == 0:
            # the mimic's value in the message is ignored: the model derives it from finger 1
            r += h.handle_joint_state_merged(js(t, [finger, "panda_finger_joint2"], [q[7], 9.0]))
        if i == 1:  # the gripper, seen once with the arm, is due the next time: waits
            assert r == []
            continue
        if i == 2:  # it was not: a later stamp closes that instant
            assert r[0].reason == "estimator_warmup"
            r = r[1:]
        assert len(r) == 1  # one result per instant, from the message that completes it
        if i >= 30:  # (4 samples fill the cubic fit: the gripper's from 30 ms on)
            assert (r[0].stamp_sec, r[0].stamp_nanosec) == divmod(t, 10**9)
        else:
            assert r[0].reason == "estimator_warmup"
        outs += r
    good = [o for o in outs if isinstance(o, Output)]
    assert len(good) == 370 == h.accepted and h.rejected["estimator_warmup"] == 30
    assert h.unknown_joints["panda_finger_joint2"] == 40  # (not a column of q: as today)
    for o in good[200:]:
        t = o.stamp_sec * 10**9 + o.stamp_nanosec
        want_q, want_d = traj.jet(t)
        np.testing.assert_allclose(o.q, want_q, rtol=0, atol=1e-10)
        np.testing.assert_allclose(o.derivatives, want_d, rtol=0, atol=2e-6)
        f = PANDA.motion_fields(want_q, want_d)
        k = o.link_names.index("panda_rightfinger")
        np.testing.assert_allclose(o.origin[k], f.origin()[1:][k], rtol=0, atol=1e-4)


def test_handler_stale_joint_stamp_rules_and_time_jump():
    """A wrist silent for more than joint_states.max_age: stale_joint, counted; a group's stamp
    that does not increase: stamp_backwards; a jump back restarts the merger."""
    traj = Cubic(7, seed=10)
    h = InputHandler(IIWA, HandlerConfig(order=3, joint_states_max_age=0.02, **FIXED))
    for i in range(20):
        _stream_4_3(h, traj, T0 + i * MS, True)
    names = IIWA.joint_names
    arm = [names[c] for c in A]
    t = T0 + 19 * MS
    (r,) = h.handle_joint_state_merged(js(t + 21 * MS, arm, traj.jet(t + 21 * MS)[0][A]))
    assert r.reason == "stale_joint" and h.rejected["stale_joint"] == 1
    assert "['iiwa_joint_5', 'iiwa_joint_6', 'iiwa_joint_7']" in r.detail
    (r,) = h.handle_joint_state_merged(js(t + 21 * MS, arm, traj.jet(t)[0][A]))
    assert r.reason == "stamp_backwards" and "last of its joints" in r.detail
    assert h.handle_joint_state_merged(js(t - 2 * 10**9, arm, traj.jet(t)[0][A])) == []
    assert h.time_jumps == 1 and h._merge.last is None
    with pytest.raises(ValueError, match="joint_states.max_age"):
        InputHandler(IIWA, HandlerConfig(joint_states_max_age=0.0))
    with pytest.raises(ValueError, match="joint_states.max_age"):
        InputHandler(IIWA, HandlerConfig(joint_states_max_age=math.nan))


def test_handler_message_with_no_model_joint_is_still_missing_joint():
    """A JointState naming none of the model's joints is rejected as today (missing_joint), and a
    JointJet with a part of them too (JointJets are never merged)."""
    h = InputHandler(IIWA)
    (r,) = h.handle_joint_state_merged(js(T0, ["other_a", "other_b"], [0.0, 1.0]))
    assert r.reason == "missing_joint" and h._merge is None
    jet = js(T0, IIWA.joint_names[:4], [0.0] * 4)
    jet.velocity = jet.acceleration = jet.jerk = [0.0] * 4
    jet.higher = []
    r = h.handle_joint_jet(jet)
    assert r.reason == "missing_joint" and h._merge is None


def test_handler_stream_turning_split_keeps_the_window():
    """A full stream that turns split (one stray partial message): the merger takes over the
    single-message window, so the full messages after it give outputs at once (no new warm-up),
    equal to a handler that never saw the stray message (1e-12); the stray one closes its own
    instant as estimator_warmup (its group has one sample)."""
    traj = Cubic(7, seed=11)
    a, b = InputHandler(IIWA, HandlerConfig(**FIXED)), InputHandler(IIWA, HandlerConfig(**FIXED))
    names = IIWA.joint_names
    for i in range(20):
        t = T0 + i * MS
        (
            a.handle_joint_state(js(t, names, traj.jet(t)[0])),
            b.handle_joint_state(js(t, names, traj.jet(t)[0])),
        )
    t = T0 + 20 * MS
    (r,) = b.handle_joint_state_merged(js(t - MS // 2, names[:6], traj.jet(t - MS // 2)[0][:6]))
    assert r.reason == "estimator_warmup" and b._estimator is None
    for i in range(20, 30):
        t = T0 + i * MS
        ra = a.handle_joint_state(js(t, names, traj.jet(t)[0]))
        (rb,) = b.handle_joint_state_merged(js(t, names, traj.jet(t)[0]))
        assert isinstance(ra, Output) and isinstance(rb, Output)
        np.testing.assert_allclose(rb.max_jerk, ra.max_jerk, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(rb.derivatives, ra.derivatives, rtol=1e-12, atol=1e-12)
    assert b.estimator_resets == a.estimator_resets == 0


def test_handler_stream_turning_split_with_an_older_partial_message_only_updates_its_group():
    """The single-message path answered its last stamp: after adoption that instant counts as
    closed, so a partial message older than it updates its group only (no output, no
    rejection; found by the fuzz test: it was answered as a new instant at the older stamp)."""
    traj = Cubic(7, seed=12)
    h = InputHandler(IIWA, HandlerConfig(**FIXED))
    names = IIWA.joint_names
    for i in range(20):
        t = T0 + i * MS
        assert isinstance(h.handle_joint_state(js(t, names, traj.jet(t)[0])), Output) or i < 4
    accepted, rejected = h.accepted, sum(h.rejected.values())
    t_old = T0 + 19 * MS - MS // 2
    assert h.handle_joint_state_merged(js(t_old, names[:4], traj.jet(t_old)[0][:4])) == []
    assert (h.accepted, sum(h.rejected.values())) == (accepted, rejected)
    assert h._merge.last == T0 + 19 * MS
