"""The bag analysis' overlapped stages: a batch's link results stay valid while the next batch is
computed (the output stage writes batch i during the link stage's batch i + 1), and the
threaded analysis writes exactly what the inline one writes."""

import sys
from pathlib import Path

import numpy as np
import pytest

from hyperkin_ros import bag as B
from hyperkin_ros.bag import steps
from hyperkin_ros.bag.compute import LinkStep
from hyperkin_ros.bag.options import robot, validated


def _batch(m, seed):
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, (m, 7)), rng.uniform(-1, 1, (m, 3, 7))


@pytest.mark.parametrize("m", [100, LinkStep.SPLIT + 10])
def test_results_survive_the_next_call(m):
    """Results of call i are unchanged by call i + 1 (other inputs, same size), and equal to a
    fresh step's."""
    model, links, limits, geometry = robot(validated(None, {"jerk_limit": 5.0}))
    step = LinkStep(model, 3, links, limits, geometry)
    t = np.arange(m, dtype=np.int64)
    q1, d1 = _batch(m, 1)
    first, _ = step(t, t, q1, d1)
    kept = [(r.out.max_jerk.copy(), r.out.position.copy()) for r in first]
    q2, d2 = _batch(m, 2)
    second, _ = step(t, t, q2, d2)
    for r, (mj, pos) in zip(first, kept):
        np.testing.assert_array_equal(r.out.max_jerk, mj)
        np.testing.assert_array_equal(r.out.position, pos)
    assert not np.array_equal(second[0].out.max_jerk, kept[0][0])
    fresh = LinkStep(model, 3, links, limits, geometry)
    (one, *rest), _ = fresh(t, t, q2, d2)
    np.testing.assert_array_equal(one.out.max_jerk, second[0].out.max_jerk)
    step.close()
    fresh.close()


def test_threaded_stages_write_what_inline_writes(tmp_path, monkeypatch):
    """CSV and summary of a bag analysed in small chunks through the three threads equal the
    inline (single-thread) analysis."""
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    from bench_bag import generate

    bag = tmp_path / "jet"
    generate(bag, 12.0, kind="jet")
    res = {}
    for threaded in (True, False):
        monkeypatch.setattr(steps.Analysis, "threaded", property(lambda self, t=threaded: t))
        csv = tmp_path / f"{threaded}.csv"
        s = B.analyze_bag(bag, csv=str(csv), jerk_limit=5.0, chunk=2500, progress=False)
        res[threaded] = (csv.read_bytes(), s.analysed)
    assert res[True] == res[False]
    assert res[True][1] == 12000
