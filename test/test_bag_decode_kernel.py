"""The bag decoder's compiled check-and-gather (bag/_decode_kernel.py) against its numpy path and
against rosbags' own deserialisation, on messages of one byte size with many layouts, bad bytes,
odd stamps, and rows that are strided views into a larger buffer (as the MCAP chunk reader
passes them)."""

import numpy as np
import pytest

from hyperkin_ros import bag as B
from hyperkin_ros._jit import AVAILABLE
from hyperkin_ros.bag import decoding
from hyperkin_ros.bag.msgtypes import typestore
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf

pytestmark = pytest.mark.skipif(not AVAILABLE, reason="compiled code off (HYPERKIN_FAST=0)")

NAMES = tuple(KinematicModel.from_urdf(bundled_urdf()).joint_names)


def _messages(kind: str, rng, m: int):
    """m CDR messages: mostly the normal layout, then permuted names, another frame id of the same
    length, an unknown extra joint, a missing joint, duplicate names, short / missing arrays,
    negative and out-of-range stamps, random bytes."""
    raws = []
    for i in range(m):
        names = list(NAMES)
        frame = "base"
        case = i % 11
        if case == 1:
            names = [names[k] for k in rng.permutation(7)]
        elif case == 2:
            frame = "wrld"
        elif case == 3:
            names = names + ["extra"]
        elif case == 4:
            names = names[:6] + ["other_7"]
        elif case == 5:
            names = names[:6] + [names[0]]
        k = len(names)
        sec = int(rng.integers(-(2**31), 2**31)) if case == 6 else 1_700_000_000 + i
        nsec = int(rng.integers(10**9, 2**32)) if case == 7 else int(rng.integers(0, 10**9))
        stamp = sec * 10**9 + nsec
        q = rng.normal(size=k)
        if kind == "jet":
            nd = 2 if case == 8 else 4  # case 8: missing jerk (order 3 needs it)
            d = rng.normal(size=(nd, k))
            raw = B.encode_joint_jet(0, names, q, d, frame_id=frame, seq=i)
        else:
            v = () if case == 8 else rng.normal(size=k)
            raw = B.encode_joint_state(0, names, q, v, frame_id=frame)
        raw = bytearray(raw)
        raw[4:12] = np.array([sec], "<i4").tobytes() + np.array([nsec], "<u4").tobytes()
        if case == 9:  # a byte of the layout changed: the name count
            raw[-20:] = rng.integers(0, 256, 20, dtype=np.uint8).tobytes()
        if case == 10 and i % 2:
            raw = bytearray(rng.integers(0, 256, len(raw), dtype=np.uint8).tobytes())
        raws.append((bytes(raw), stamp))
    return raws


def _decode(dec, raws, stacked, compiled: bool, monkeypatch):
    monkeypatch.setattr(decoding, "AVAILABLE", compiled)
    try:
        return dec.decode(np.arange(len(raws or stacked)), raws, stacked)
    finally:
        monkeypatch.setattr(decoding, "AVAILABLE", AVAILABLE)


def _same(a, b):
    for f in ("stamps", "log_times", "q", "velocity", "derivs", "has_velocity", "status"):
        x, y = getattr(a, f), getattr(b, f)
        if x is None or y is None:
            assert x is y, f
        else:
            np.testing.assert_array_equal(x, y, err_msg=f)
    assert a.unknown_names == b.unknown_names


@pytest.mark.parametrize("kind", ["jet", "state"])
@pytest.mark.parametrize("order", [1, 3])
def test_compiled_decode_equals_numpy_path(kind, order, monkeypatch):
    """Same arrays, statuses and unknown-name counts as the numpy path: as bytes of mixed sizes
    (grouped by size), and as strided rows of one size (stride > size, garbage between)."""
    rng = np.random.default_rng(7)
    msgs = _messages(kind, rng, 400)
    raws = [r for r, _ in msgs]
    msgtype = B.JOINT_JET if kind == "jet" else B.JOINT_STATE
    dec = B.Decoder(msgtype, NAMES, order)
    _same(
        _decode(dec, raws, None, True, monkeypatch), _decode(dec, raws, None, False, monkeypatch)
    )
    size = max({len(r) for r in raws}, key=[len(r) for r in raws].count)
    one = [r for r in raws if len(r) == size]
    assert len(one) > 200
    stride = size + 13
    buf = rng.integers(0, 256, stride * len(one) + 5, dtype=np.uint8)
    for i, r in enumerate(one):
        buf[5 + i * stride : 5 + i * stride + size] = np.frombuffer(r, np.uint8)
    rows = np.lib.stride_tricks.as_strided(buf[5:], (len(one), size), (stride, 1))
    got = _decode(dec, None, rows, True, monkeypatch)
    _same(got, _decode(dec, None, np.ascontiguousarray(rows), False, monkeypatch))
    _same(got, _decode(dec, one, None, False, monkeypatch))
    assert set(np.unique(got.status)) >= {
        decoding.S_OK,
        decoding.S_BAD_STAMP,
    }


def test_compiled_decode_equals_rosbags_deserialisation():
    """Accepted rows hold exactly the values and stamps rosbags deserialises, in model order."""
    rng = np.random.default_rng(3)
    msgs = _messages("jet", rng, 300)
    raws = [r for r, _ in msgs]
    ch = B.Decoder(B.JOINT_JET, NAMES, 3).decode(np.arange(len(raws)), raws)
    ts = typestore()
    ok = 0
    for i, raw in enumerate(raws):
        if ch.status[i] != decoding.S_OK:
            continue
        ok += 1
        m = ts.deserialize_cdr(raw, B.JOINT_JET)
        col = [list(m.name).index(n) for n in NAMES]
        assert ch.stamps[i] == m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
        np.testing.assert_array_equal(ch.q[i], np.asarray(m.position)[col])
        for j, f in enumerate(("velocity", "acceleration", "jerk")):
            np.testing.assert_array_equal(ch.derivs[i, j], np.asarray(getattr(m, f))[col])
    assert ok > 100


def test_decode_batches_regroups_into_chunks(monkeypatch):
    """Batches of odd sizes (stacked, raws, empty) come out as chunks of exactly ``size``, the
    same samples in order as one decode of everything."""
    rng = np.random.default_rng(5)
    raws = [r for r, _ in _messages("jet", rng, 500)]
    dec = B.Decoder(B.JOINT_JET, NAMES, 3)
    whole = dec.decode(np.arange(500), raws)
    pieces, s = [], 0
    for n in (0, 37, 1, 120, 0, 200, 142):
        part = raws[s : s + n]
        lt = np.arange(s, s + n)
        sizes = {len(r) for r in part}
        if len(sizes) == 1 and n % 2:
            pieces.append((lt, np.frombuffer(b"".join(part), np.uint8).reshape(n, -1), None))
        else:
            pieces.append((lt, None, part))
        s += n
    assert s == 500
    chunks = list(decoding.decode_batches(dec, iter(pieces), 64))
    assert [len(c.stamps) for c in chunks] == [64] * 7 + [52]
    for f in ("stamps", "log_times", "q", "derivs", "status"):
        np.testing.assert_array_equal(
            np.concatenate([getattr(c, f) for c in chunks]), getattr(whole, f), err_msg=f
        )
