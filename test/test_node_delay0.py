"""The node's handler at ``estimator.delay`` 0 (issue 15): the self-tuned StreamEstimator answers
the single-message and the split (merged) JointState paths alike, accurate from the first
output on (the old path, a 15-sample CausalPolyEstimator fit before its first tuning, was
~1 800 % off in jerk on this stream), and a stream that turns split keeps its window."""

import sys
from pathlib import Path

import numpy as np
import pytest

from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.node import HandlerConfig, InputHandler, Output
from hyperkin_ros.node.joint_merge import StreamGroupFit
from hyperkin_ros.pipeline import link_outputs
from hyperkin_ros.resources import bundled_urdf

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_estimation as BE  # noqa: E402

IIWA = KinematicModel.from_urdf(str(bundled_urdf()))
ARM, WRIST = [0, 1, 2, 3], [4, 5, 6]


class JS:
    """A duck-typed JointState."""

    def __init__(self, t_ns, cols, q, dq):
        sec, nsec = divmod(int(t_ns), 10**9)
        self.header = type("H", (), {"stamp": type("S", (), {"sec": sec, "nanosec": nsec})})
        self.name = [IIWA.joint_names[c] for c in cols]
        self.position, self.velocity = q[cols], dq[cols]


@pytest.mark.parametrize("split", [False, True])
def test_delay_zero_is_accurate_over_every_output(split):
    """The issue's noisy 1 kHz stream (2 s, seed 21) through an InputHandler at delay 0: one
    output per sample from the 64th (the first 63 are estimator_warmup), stamped with its own
    stamp; the worst link's RMS max_jerk error over every output < 30 % (measured 21 %
    single and split: the 64-sample polynomial fit until the first tuned taps; the old
    CausalPolyEstimator path's 15-sample fit: > 1 000 %)."""
    s = BE.stream(IIWA, 21, seconds=2.0)
    h = InputHandler(IIWA, HandlerConfig(order=3, estimator_delay=0.0))
    n = len(s["stamps"])
    got = {}
    for i in range(n):
        t, q, dq = s["stamps"][i], s["q"][i], s["dq"][i]
        groups = (ARM, WRIST) if split else (list(range(7)),)
        for cols in groups:
            for r in h.handle_joint_state_merged(JS(t, cols, q, dq)):
                if isinstance(r, Output):
                    st = r.stamp_sec * 10**9 + r.stamp_nanosec
                    assert st == t and st not in got
                    got[st] = r.max_jerk.copy()
                else:
                    assert r.reason == "estimator_warmup" and i < 63, (i, r)
    assert sorted(got) == list(s["stamps"][63:])
    assert h.accepted == n - 63 and h.rejected["estimator_warmup"] == 63
    exact = link_outputs(h.workspace, s["q_exact"], s["d_exact"]).max_jerk[63:]
    mj = np.array([got[t] for t in s["stamps"][63:]])
    err = np.sqrt(np.mean((mj - exact) ** 2, 0) / np.mean(exact**2, 0))
    assert err.max() < 0.3, err.max()


def test_stream_turning_split_at_delay_zero_keeps_the_stream_estimator():
    """At delay 0 the merger adopts the single-message StreamEstimator as the group of every
    joint: the full messages after a stray partial one give outputs at once, equal to a handler
    that never saw it (1e-12)."""
    s = BE.stream(IIWA, 5, seconds=0.2)
    cfg = HandlerConfig(order=3, estimator_delay=0.0)
    a, b = InputHandler(IIWA, cfg), InputHandler(IIWA, cfg)
    every = list(range(7))
    for i in range(100):
        t, q, dq = s["stamps"][i], s["q"][i], s["dq"][i]
        ra, rb = (
            a.handle_joint_state(JS(t, every, q, dq)),
            b.handle_joint_state(JS(t, every, q, dq)),
        )
        assert isinstance(ra, Output) == isinstance(rb, Output) == (i >= 63)
    est = b._estimator
    t = (s["stamps"][99] + s["stamps"][100]) // 2
    (r,) = b.handle_joint_state_merged(JS(t, ARM, s["q"][100], s["dq"][100]))
    assert r.reason == "estimator_warmup" and b._estimator is None
    assert any(
        isinstance(g.estimator, StreamGroupFit) and g.estimator.stream is est
        for g in b._merge.groups.values()
    )
    for i in range(100, 140):
        t, q, dq = s["stamps"][i], s["q"][i], s["dq"][i]
        ra = a.handle_joint_state(JS(t, every, q, dq))
        (rb,) = b.handle_joint_state_merged(JS(t, every, q, dq))
        assert isinstance(ra, Output) and isinstance(rb, Output)
        np.testing.assert_allclose(rb.derivatives, ra.derivatives, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(rb.max_jerk, ra.max_jerk, rtol=1e-12, atol=1e-12)
