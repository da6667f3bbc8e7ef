"""max_jerk_sigma through ``hyperkin analyze``: the CSV column and the output bag's JerkBoundArray
carry the library's σ (the self-tuned fit's derivative σ through ``pipeline.link_outputs``);
JointJet input has σ = 0; ``--limit-confidence`` is applied and a bad one refused in one line."""

from __future__ import annotations

import csv
import os
import shutil
import subprocess

import numpy as np
import pytest
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from hyperkin_ros import autofit, pipeline
from hyperkin_ros import bag as B
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf

RATE, N, T0 = 500.0, 1500, 1_700_000_000 * 10**9


@pytest.fixture(scope="module")
def model():
    return KinematicModel.from_urdf(bundled_urdf())


def _motion(model, seed=3):
    """A noisy JointState stream (quantised, noisy positions and velocities, jittered stamps) and
    its exact derivatives: stamps (N,) ns, q, dq, exact derivs (N, 3, dof)."""
    rng = np.random.default_rng(seed)
    t = np.arange(N) / RATE
    w = 2 * np.pi * rng.uniform(0.3, 1.5, model.dof)
    amp, ph = rng.uniform(0.2, 0.6, model.dof), rng.uniform(0, 2 * np.pi, model.dof)
    arg = t[:, None] * w + ph
    q = amp * np.sin(arg)
    d = np.stack([amp * w**k * np.sin(arg + k * np.pi / 2) for k in (1, 2, 3)], axis=1)
    qm = np.round((q + rng.normal(0, 2e-6, q.shape)) / 1e-6) * 1e-6
    dqm = d[:, 0] + rng.normal(0, 1e-3, q.shape)
    stamps = T0 + np.round(t * 1e9 + rng.normal(0, 0.01e9 / RATE, N)).astype(np.int64)
    return stamps, qm, dqm, d


def _write(path, msgtype, rows):
    ts = B.typestore()
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/joints", msgtype, typestore=ts)
        for st, raw in rows:
            w.write(c, int(st), raw)


@pytest.fixture(scope="module")
def bags(tmp_path_factory, model):
    d = tmp_path_factory.mktemp("sigma_bags")
    stamps, q, dq, exact = _motion(model)
    names = list(model.joint_names)
    _write(
        d / "js",
        B.JOINT_STATE,
        [(st, B.encode_joint_state(int(st), names, q[i], dq[i])) for i, st in enumerate(stamps)],
    )
    _write(
        d / "jet",
        B.JOINT_JET,
        [(st, B.encode_joint_jet(int(st), names, q[i], exact[i])) for i, st in enumerate(stamps)],
    )
    return dict(dir=d, stamps=stamps, q=q, dq=dq, exact=exact)


def _csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def _bounds(path):
    ts = B.typestore()
    with Reader(path) as r:
        return [
            ts.deserialize_cdr(raw, c.msgtype)
            for c, _, raw in r.messages()
            if c.topic == B.BOUNDS_TOPIC
        ]


def test_csv_and_bag_carry_the_library_sigma(bags, model, tmp_path):
    out, table = tmp_path / "out", tmp_path / "b.csv"
    B.analyze_bag(str(bags["dir"] / "js"), out=str(out), csv=str(table), progress=False)
    rows = _csv(table)
    assert list(rows[0])[4:6] == ["max_jerk", "max_jerk_sigma"]
    links = model.link_names[1:]
    got = np.array([float(r["max_jerk_sigma"]) for r in rows]).reshape(-1, len(links))
    mj = np.array([float(r["max_jerk"]) for r in rows]).reshape(-1, len(links))
    # the library: the self-tuned fit's σ through link_outputs (one block: the whole stream)
    est = autofit.auto_derivatives(bags["stamps"], bags["q"], 3, dq=bags["dq"])
    keep = est.valid
    ws = pipeline.Workspace(model, 3, missing_mesh="warn")
    lib = pipeline.link_outputs(ws, bags["q"][keep], est.derivs[keep], sigma=est.sigma[keep])
    assert got.shape == lib.max_jerk_sigma.shape and (got > 0).all()
    np.testing.assert_allclose(mj, lib.max_jerk, rtol=1e-12)
    np.testing.assert_allclose(got, lib.max_jerk_sigma, rtol=1e-12)
    # the output bag's JerkBoundArray: the same σ
    msgs = _bounds(out)
    inbag = np.array([[jb.max_jerk_sigma for jb in m.links] for m in msgs])
    np.testing.assert_array_equal(inbag, got)
    # and σ is honest here: the true max_jerk is within 3σ almost everywhere
    true = pipeline.link_outputs(ws, bags["q"][keep], bags["exact"][keep]).max_jerk
    assert np.mean(np.abs(mj - true) <= 3 * got) > 0.9


def test_joint_jet_sigma_is_zero(bags, tmp_path):
    out, table = tmp_path / "out", tmp_path / "j.csv"
    B.analyze_bag(str(bags["dir"] / "jet"), out=str(out), csv=str(table), progress=False)
    assert {float(r["max_jerk_sigma"]) for r in _csv(table)} == {0.0}
    assert all(jb.max_jerk_sigma == 0.0 for m in _bounds(out) for jb in m.links)


def test_limit_confidence_in_analyze(bags, model, tmp_path):
    """A limit between max_jerk − 2σ and max_jerk of a sample: exceeded there at K = 0, not at
    K = 2, and each sample's flag is max_jerk − Kσ > limit."""
    base = tmp_path / "k0.csv"
    B.analyze_bag(str(bags["dir"] / "js"), csv=str(base), progress=False)
    rows = [r for r in _csv(base) if r["link"] == "iiwa_link_7"]
    mj = np.array([float(r["max_jerk"]) for r in rows])
    sg = np.array([float(r["max_jerk_sigma"]) for r in rows])
    i = int(np.argmax(sg))
    limit = float(mj[i] - sg[i])  # sample i: over the limit, but within 2σ of it
    flags = {}
    for k in (0.0, 2.0):
        path = tmp_path / f"k{k}.csv"
        B.analyze_bag(
            str(bags["dir"] / "js"),
            csv=str(path),
            progress=False,
            link_jerk={"iiwa_link_7": limit},
            limit_confidence=k,
        )
        flags[k] = np.array(
            [r["exceeded"] == "1" for r in _csv(path) if r["link"] == "iiwa_link_7"]
        )
        np.testing.assert_array_equal(flags[k], mj - k * sg > limit)
    between = (mj > limit) & (mj - 2 * sg <= limit)
    assert between.any()
    assert flags[0.0][between].all() and not flags[2.0][between].any()


@pytest.mark.parametrize("bad", ["-1", "nan", "inf", "x"])
def test_bad_limit_confidence_is_one_line(bags, bad, tmp_path):
    exe = shutil.which("hyperkin")
    assert exe, "console script hyperkin is not installed"
    proc = subprocess.run(
        [exe, "analyze", str(bags["dir"] / "js"), f"--limit-confidence={bad}"],
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST"),
    )
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert "--limit-confidence" in err[-1] or "limit-confidence" in err[-1], err
    if bad != "x":  # (argparse's own type error prints its usage line first)
        assert len(err) == 1, err
