"""The compiled check-and-gather of the bag decoder: rows of stacked CDR messages of one byte
size (any row stride: a view into an MCAP chunk, no copy) into the model-ordered arrays.

:func:`gather_rows` does for each row what :mod:`hyperkin_ros.bag.decoding`'s numpy path does
for a block: the layout bytes (``make_layout``'s static mask) compared with the template's,
the stamp read, the doubles gathered — the approach of the node's ``jet_input._read_jet``, on
many rows in one call.  Messages sit at any byte alignment: they are read as unaligned 8-byte
words through the (8, n) views of :func:`words` (no per-row array view: numba reference-counts
those).  Without numba (``HYPERKIN_FAST=0``) the decoder keeps its numpy path.
"""

from __future__ import annotations

import numpy as np

from .._jit import AVAILABLE, njit


def gather_rows(
    u8,
    w64,
    f64,
    stride,
    k,
    widx,
    wmask,
    wvals,
    bidx,
    bvals,
    doff,
    gather,
    rows,
    sec,
    nsec,
    q,
    d,
    pending,
    hit,
):
    """Message i of k lies at ``u8[i * stride : i * stride + size]`` (u8 1-D uint8;
    ``w64``/``f64``: the same bytes as (8, n) uint64 / float64, ``w64[s, j]`` the 8 bytes at
    ``8 j + s``: :func:`words`).  Those still ``pending`` whose layout bytes equal the
    template's — the message's 8-byte words ``widx`` (``(word ^ wvals) & wmask == 0``) and single
    bytes ``bidx`` (== ``bvals``) — get ``hit[i] = 1``, ``pending[i] = 0``, the stamp (int32
    sec, uint32 nsec at bytes 4..12) in ``sec``/``nsec`` [rows[i]] and the doubles ``gather``
    (R, dof) (float64 indices from byte ``doff`` of the message) in ``q[rows[i]]`` (row 0,
    rad or m) and ``d[rows[i], r - 1]`` (rows r >= 1; R = 0: stamps only).  Others:
    ``hit[i] = 0``, nothing written.  Returns the number hit."""
    nm = 0
    for i in range(k):
        hit[i] = 0
        if not pending[i]:
            continue
        base = i * stride
        s, jb = base & 7, base >> 3
        acc = np.uint64(0)
        for m in range(widx.shape[0]):
            acc |= (w64[s, jb + widx[m]] ^ wvals[m]) & wmask[m]
        for m in range(bidx.shape[0]):
            acc |= np.uint64(u8[base + bidx[m]] ^ bvals[m])
        if acc != 0:
            continue
        hit[i] = 1
        pending[i] = 0
        nm += 1
        o = rows[i]
        sec[o] = np.int64(np.int32(np.uint32(w64[s, jb] >> np.uint64(32))))
        nsec[o] = np.int64(w64[s, jb + 1] & np.uint64(0xFFFFFFFF))
        if gather.shape[0] == 0:
            continue
        p = base + doff
        s, jb = p & 7, p >> 3
        for c in range(gather.shape[1]):
            q[o, c] = f64[s, jb + gather[0, c]]
        for r in range(1, gather.shape[0]):
            for c in range(gather.shape[1]):
                d[o, r - 1, c] = f64[s, jb + gather[r, c]]
    return nm


def words(u8):
    """(8, n) uint64 and float64 views of the 1-D uint8 ``u8`` (at least 15 bytes): ``[s, j]``
    = its bytes ``8 j + s .. 8 j + s + 8`` (unaligned; no copy); n = (len - 7) // 8, so every
    column exists for every s: a word read through them may start up to 7 bytes before the
    end of ``u8`` minus 8."""
    m = (len(u8) - 7) // 8
    w = u8[: 8 * (len(u8) // 8)].view("<u8")
    shape, strides = (8, m), (1, 8)
    return (
        np.lib.stride_tricks.as_strided(w, shape, strides),
        np.lib.stride_tricks.as_strided(w.view("<f8"), shape, strides),
    )


if AVAILABLE:  # pragma: no cover - depends on the environment
    gather_rows = njit(gather_rows)
