"""The node's steady JointJet step: one message's CDR bytes in, both outputs' CDR bytes out.

Once the handler has accepted a JointJet of one layout (``jet_input.SteadyJetReader``), each
later message of that layout takes :class:`SteadyStep`: with compiled code on, ONE compiled call
that runs, in this order, the package's own kernels on arrays owned by the step and the
workspace — the reader's layout, stamp-free byte and finite checks and gather
(``jet_input._read_jet``), the POE kernel of ``KinematicModel.motion_fields``
(``_poe_kernel.batch_kernel``), the per-link pass of ``pipeline.link_outputs``
(``_link_kernel.link_pass``, with the workspace's own argument list
``Workspace.pass_args``) and the two encoders of ``wire`` (``_fill_bounds``,
``_fill_fields``).  No math lives here; it is the same calls as the general path without the
~60 Python-level steps between them (argument unboxing is the cost that is left, so the
call goes to the entry point compiled for the step's exact argument types).
``HYPERKIN_FAST=0``: the same step from the reader's numpy read, ``link_outputs`` and the
numpy encoders.  test/test_node.py and test/test_fuzz.py hold its published bytes equal to the
general path's.
"""

from __future__ import annotations

import struct

import numpy as np

from .. import _link_kernel, _poe_kernel, wire
from .._jit import AVAILABLE, njit
from ..pipeline import link_outputs
from .jet_input import _read_jet

__all__ = ["SteadyStep", "OK", "OVER", "NOT_FINITE"]

OK, OVER, NOT_FINITE = 1, 2, 3
"""Step results: published outputs, the same with a link over its limit, outputs not finite."""

_STAMP = struct.Struct("<iI")
_SEQ = struct.Struct("<Q")
_DBL_MAX = wire.DBL_MAX


def _step(
    u8,
    stamps,
    doff,
    nd,
    idx,
    vals,
    rows,
    gather,
    q,
    jet,
    ints,
    floats,
    phi,
    a,
    pose,
    sel,
    verts,
    feats,
    start,
    count,
    bound_col,
    lim,
    check,
    jerk_col,
    position,
    origin,
    angular,
    bound,
    point,
    exceeded,
    margin,
    finite,
    take,
    phi_sel,
    a_sel,
    fu8,
    ff64,
    fslots,
    est_at,
    bu8,
    bf64,
    bslots,
    bool_at,
    limit,
    sigma,
    est,
):
    """One message (``u8``: its bytes, stamped ``stamps[0]`` ns; doubles from byte ``doff``,
    ``nd`` of them) through the kernels of the module docstring; 0 when it must take the
    general path, else OK, OVER or NOT_FINITE (then nothing is encoded).  Flat arguments: one
    call; ``stamps`` (1,) and ``est`` (1,) (estimated: false) are the step's own arrays.
    (Longer than 60 lines: its argument list is the kernels' argument lists, one per line.)"""
    d = u8[doff : doff + 8 * nd].view(np.float64)
    if not _read_jet(u8, idx, vals, d, rows, gather, q, jet, 0):
        return 0
    if _poe_kernel.batch_kernel(q, jet, ints, floats, phi, a, pose) != _poe_kernel.OK:
        return 0
    _link_kernel.link_pass(
        phi,
        a,
        pose,
        sel,
        verts,
        feats,
        start,
        count,
        bound_col,
        lim,
        check,
        jerk_col,
        position,
        origin,
        angular,
        bound,
        point,
        exceeded,
        margin,
        finite,
    )
    if not finite[0]:
        return NOT_FINITE
    for i in range(take.shape[0]):  # a link selection that is not one slice: its gather
        phi_sel[0, i] = phi[0, take[i]]
        a_sel[0, i] = a[0, take[i]]
    wire._fill_bounds(
        bu8,
        bf64,
        bslots,
        bool_at,
        bound,
        sigma,
        point,
        position,
        limit,
        exceeded,
        margin,
        stamps,
        _DBL_MAX,
    )
    wire._fill_fields(fu8, ff64, fslots, est_at, phi_sel, a_sel, origin, angular, stamps, est)
    return OVER if exceeded[0].any() else OK


if AVAILABLE:  # pragma: no cover - depends on the environment
    _step = njit(_step)


def link_take(ws) -> np.ndarray:
    """The model links the compiled gather copies out (int64), or none (empty) when the
    workspace keeps every link (``ws._take`` a slice: no gather)."""
    if isinstance(ws._take, slice):
        return np.zeros(0, np.int64)
    return np.ascontiguousarray(ws.links, dtype=np.int64)


def _fixed(read, ws, writer, frows, brows) -> tuple:
    """The arguments of :func:`_step` after ``nd``: the reader's (``read``), then the POE
    kernel's, link_pass's (``Workspace.pass_args``), the gather's and both encoders' (the bounds'
    with its own zero ``max_jerk_sigma``: a JointJet is exact, whatever the workspace's reused
    arrays last held)."""
    fields, buf, result = ws.reused(1)
    take = link_take(ws)
    f, b = writer.fields, writer.bounds
    return (
        read
        + ws.model._kernel_args
        + ws.pass_args(fields, buf)
        + (take, result.phi, result.a)
        + (frows, f._f64(frows), f.slots, f.estimated_at)
        + (brows, b._f64(brows), b.slots, b.bool_at, result.limit)
        + (np.zeros((1, len(ws.link_names))),)  # max_jerk_sigma: 0, JointJet input is exact
        + (np.zeros(1, np.uint8),)  # estimated: false (JointJet outputs are exact)
    )


def _entry(size: int, head: tuple, fixed: tuple):
    """The compiled :func:`_step` for exactly these argument types (a message of ``size``
    bytes): called directly it skips numba's per-call type dispatch."""
    import numba

    probe = np.frombuffer(bytes(size), np.uint8)  # (read-only, as a received message)
    stamps = np.zeros(1, np.int64)
    return _step.compile(tuple(numba.typeof(x) for x in (probe, stamps, *head, *fixed)))


class SteadyStep:
    """The steady step of ``reader``'s layout into ``writer``'s two layouts on the workspace
    ``ws`` (the reader's state's): :meth:`step` returns (stamp, seq, code) with code OK / OVER /
    NOT_FINITE, or None when the message must take the general path (another layout, a bad or
    backwards stamp, a non-finite input).  After OK / OVER, :attr:`bounds_bytes` and
    :attr:`fields_bytes` give the two messages (``bview``/``fview``: their uint8 rows) and
    :attr:`result` the LinkOutputs (batch of one, the workspace's reused arrays, ``finite``
    its flag: valid until the next step)."""

    OK, OVER, NOT_FINITE = OK, OVER, NOT_FINITE

    def __init__(self, reader, ws, writer):
        self.reader, self.ws, self.writer = reader, ws, writer
        reader.reserve(1)
        self.result = None
        self.frows = writer.fields.rows(1)
        self.brows = writer.bounds.rows(1)
        self.fview = self.frows[0, : writer.fields.size]
        self.bview = self.brows[0, : writer.bounds.size]
        self._call = None
        self._stamps = np.zeros(1, np.int64)  # the compiled step's stamp (ns), set per message
        if AVAILABLE:
            self._call = self._bind()

    def _bind(self):
        """The compiled entry for the step's argument types; ``_args``: its fixed arguments."""
        reader = self.reader
        fields, buf, self.result = self.ws.reused(1)
        self._q = np.empty((1, reader.q.shape[1]))
        self._jet = np.empty((1,) + reader.jet.shape[1:])
        read = (reader._idx, reader._vals, reader._r64, reader._g64, self._q, self._jet)
        self._head = (int(reader.layout.doff), int(reader.layout.nd))
        fixed = _fixed(read, self.ws, self.writer, self.frows, self.brows)
        self._args = self._head + fixed
        return _entry(reader.layout.size, self._head, fixed)

    @staticmethod
    def warm(ws, writer) -> None:
        """Compile (or load from numba's cache) the step for this workspace and writer ahead of
        the stream (the node's warm-up): the first steady message then pays nothing."""
        if not AVAILABLE:
            return
        dof, n = ws.model.dof, ws.order
        i8, ix = np.zeros(1, np.int64), np.zeros((1, 1), np.int64)
        read = (i8, np.zeros(1, np.uint8), ix, ix, np.empty((1, dof)), np.empty((1, n, dof)))
        fixed = _fixed(read, ws, writer, writer.fields.rows(1), writer.bounds.rows(1))
        _entry(8, (4, 0), fixed)

    def step(self, raw, last):
        lay = self.reader.layout
        if len(raw) != lay.size:
            return None
        stamp = _STAMP.unpack_from(raw, 4)
        if stamp[1] >= 1_000_000_000 or (last is not None and stamp < last):
            return None
        ns = stamp[0] * 1_000_000_000 + stamp[1]
        if self._call is not None:
            self._stamps[0] = ns
            code = self._call(np.frombuffer(raw, np.uint8), self._stamps, *self._args)
        else:
            code = self._numpy(raw, last, ns)
        if not code:
            return None
        return stamp, _SEQ.unpack_from(raw, lay.seq_at)[0], code

    def _numpy(self, raw, last, ns) -> int:
        """The step without compiled code: the reader's numpy read, link_outputs, the numpy
        encoders."""
        r = self.reader
        if r.read(raw, last, 0) is None:
            return 0
        lo = self.result = link_outputs(self.ws, r.q[:1], r.jet[:1], reuse=True)
        if not lo.finite[0]:
            return NOT_FINITE
        self.writer.bounds.encode(lo, [ns], rows=self.brows)
        self.writer.fields.encode(lo, [ns], 0, rows=self.frows)
        return OVER if lo.exceeded[0].any() else OK

    @property
    def bounds_bytes(self) -> bytes:
        return self.bview.tobytes()

    @property
    def fields_bytes(self) -> bytes:
        return self.fview.tobytes()

    def exceeded_names(self) -> list[str]:
        """Links the last step found over their limit."""
        return [n for n, e in zip(self.ws.link_names, self.result.exceeded[0].tolist()) if e]
