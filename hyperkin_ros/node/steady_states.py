"""The node's steady JointState step: one message's CDR bytes in, both outputs' CDR bytes out.

Once the handler has accepted a JointState of one layout (frame id, names, array lengths:
:func:`hyperkin_ros.wire.joint_layout`) naming every model joint, each later message of that
layout takes :class:`SteadyStateStep` (compiled code only; ``HYPERKIN_FAST=0``: every message
takes the general path):

1. :func:`_read_state`, compiled: the layout's bytes compared, position (rad | m) and velocity
   (rad/s | m/s, when the layout has them) gathered into model order, every gathered value
   finite — else the general path, before anything changed;
2. ``InputHandler.estimate_joint_state`` (its bookkeeping and the estimator's push);
3. for an answer of one sample, :func:`_answer_step`, compiled: the POE kernel, the per-link
   pass with the workspace's own argument tuple (``Workspace.pass_args``), the σ pass and the
   limit test at ``limit_confidence`` (``pipeline._apply_sigma``), the link gather and both
   encoders (``wire._fill_bounds`` / ``_fill_fields``, ``estimated`` true) — the calls of
   ``InputHandler.compute`` + ``OutputWriter.write`` without the Python between them.

In the estimator's steady state (``InputHandler.steady_state_due``: a stamp before, no
retune under way or due, nothing flushed waiting, a single-message stream) the three are ONE
compiled call, :func:`_fused_step`: the stamp after the last accepted one within
estimator.timeout (else the steps above: a rejection, a time jump or a gap's flush), 1., the
estimator's compiled push (``_estimator_kernel._push``) and, when it answered exactly the
sample the handler expects (the oldest held, or this one without a delay) with finite
derivatives and σ, 3. on the estimator's output row; the handler's bookkeeping of the sample
is then one call (``InputHandler.steady_state_pushed``; any other answer: its general code).

No math lives here.  test/test_node_steady_states.py holds the published bytes equal to the
general path's.
"""

from __future__ import annotations

import struct

import numpy as np

from .. import _estimator_kernel as _ek
from .. import _link_kernel, _poe_kernel, _sigma_kernel, wire
from .._jit import AVAILABLE, njit
from ..pipeline import _owner
from .steady import link_take

__all__ = ["SteadyStateStep"]

OK, OVER, NOT_FINITE = 1, 2, 3
"""Answer-step results: outputs encoded, the same with a link over its limit, not finite."""

_STAMP = struct.Struct("<iI")
_KBUF_PROBE = (np.zeros(1), np.zeros(1, np.int64), np.zeros(1))  # StreamEstimator's buffers
_OUTS = ("position", "origin", "angular", "bound", "point", "exceeded", "margin", "finite")
_DBL_MAX = wire.DBL_MAX


def _read_state(u8, doff, nd, idx, vals, gather, q, dq):
    """The bytes u8[idx] equal vals (the layout) and the doubles d[gather] ((1 or 2) x dof:
    positions, then velocities, message indices in model order; d: the ``nd`` doubles from byte
    ``doff``) are finite: then copied into q (dof,) and dq (dof,) and True returned."""
    d = u8[doff : doff + 8 * nd].view(np.float64)
    for k in range(idx.shape[0]):
        if u8[idx[k]] != vals[k]:
            return False
    dof = q.shape[0]
    for c in range(dof):
        q[c] = d[gather[0, c]]
    if gather.shape[0] > 1:
        for c in range(dof):
            dq[c] = d[gather[1, c]]
    acc = 0.0
    for c in range(dof):
        acc += q[c]
    if gather.shape[0] > 1:
        for c in range(dof):
            acc += dq[c]
    if np.isfinite(acc):  # a sum is finite iff every term is (or it overflowed: checked below)
        return True
    for c in range(dof):
        if not np.isfinite(q[c]) or (gather.shape[0] > 1 and not np.isfinite(dq[c])):
            return False
    return True


def _answer_step(q, d, sig, stamp, est, conf, poe, pargs, outs, smodel, take, sels, enc):
    """One answered sample (``q`` (1, dof), derivatives ``d`` (1, n, dof) and their 1σ ``sig``,
    stamp ``stamp`` (1,) ns) through the kernels of the module docstring into the encoders'
    rows; 0 when it must take the general path, else OK, OVER or NOT_FINITE (nothing encoded).
    Argument groups (tuples): ``poe`` the POE kernel's model arrays, ``pargs`` link_pass's
    (``Workspace.pass_args``: the fields phi, a, pose and the links first, its eight output
    arrays last — each array passed once, unboxed once per call), ``outs`` (max_jerk_sigma,
    limit), ``smodel`` the σ pass's model, ``take``/``sels`` the link gather, ``enc`` both
    encoders' rows and slots."""
    ints, floats = poe
    phi, a, pose, sel = pargs[0], pargs[1], pargs[2], pargs[3]
    if _poe_kernel.batch_kernel(q, d, ints, floats, phi, a, pose) != _poe_kernel.OK:
        return 0
    _link_kernel.link_pass(*pargs)
    position, origin, angular, bound, point, exceeded, margin, finite = pargs[-8:]
    msig, limit = outs
    if not finite[0]:
        return NOT_FINITE
    if d.shape[1] >= 3:
        parent, moving, qidx, mult, twist = smodel
        _sigma_kernel.sigma_pass(
            phi, a, pose, d, sig, point[:, :, 2, :], sel, parent, moving, qidx, mult, twist, msig
        )
        if conf[1] > 0.0 and conf[0] > 0.0:  # (check, K): max_jerk − K·σ > limit
            for i in range(exceeded.shape[1]):
                exceeded[0, i] = bound[0, i, 2] - conf[0] * msig[0, i] > conf[2 + i]
    else:
        msig[0, :] = 0.0
    phi_sel, a_sel = sels
    for i in range(take.shape[0]):  # a link selection that is not one slice: its gather
        phi_sel[0, i] = phi[0, take[i]]
        a_sel[0, i] = a[0, take[i]]
    fu8, ff64, fslots, est_at, bu8, bf64, bslots, bool_at = enc
    wire._fill_bounds(
        bu8,
        bf64,
        bslots,
        bool_at,
        bound,
        msig,
        point,
        position,
        limit,
        exceeded,
        margin,
        stamp,
        _DBL_MAX,
    )
    wire._fill_fields(fu8, ff64, fslots, est_at, phi_sel, a_sel, origin, angular, stamp, est)
    return OVER if exceeded[0].any() else OK


def _finite(x) -> bool:
    """Every value of ``x`` (1, n, dof) is finite."""
    for j in range(x.shape[1]):
        for c in range(x.shape[2]):
            if not np.isfinite(x[0, j, c]):
                return False
    return True


def _fused_step(
    u8,
    stamp,
    last,
    timeout,
    expect,
    nheld,
    doff,
    nd,
    idx,
    vals,
    gather,
    q,
    dq,
    has_dq,
    kbuf,
    fixed,
):
    """One message (``u8``, stamped ``stamp`` ns) in the estimator's steady state: -1 (nothing
    changed) unless its stamp is after ``last`` by at most ``timeout`` ns and
    :func:`_read_state` takes it; then pushed (``kbuf``: the estimator's fbuf, ibuf, taps) and
    ``4 k + code``: ``k`` samples answered, ``code`` :func:`_answer_step`'s (``fixed``: its
    arguments after the stamp) when the one answered is ``expect`` (the oldest of the
    ``nheld`` held; none held: this sample), the estimator then holding ``nheld``, with
    finite derivatives and σ — else 0 (the caller takes the answers its general way)."""
    if stamp <= last or stamp - last > timeout:
        return -1
    if not _read_state(u8, doff, nd, idx, vals, gather, q, dq):
        return -1
    a = _ek._views(kbuf[0], kbuf[1], kbuf[2])
    k = _ek._push(stamp, q, dq, has_dq, a)
    if k < 0:  # (refused, nothing changed: not expected after the checks above)
        return -1
    st, ost, oq, od, osg = a[3], a[9], a[10], a[11], a[12]
    want = expect if nheld > 0 else stamp
    if k != 1 or ost[0] != want or st[_ek.ST_HELD] != nheld:
        return 4 * k
    d, sig = od[:1], osg[:1]
    if not (_finite(d) and _finite(sig)):
        return 4 * k
    return 4 * k + _answer_step(oq[:1], d, sig, ost[:1], *fixed)


if AVAILABLE:  # pragma: no cover - depends on the environment
    _read_state, _answer_step = njit(_read_state), njit(_answer_step)
    _finite, _fused_step = njit(_finite), njit(_fused_step)


def _fixed(ws, writer, frows, brows) -> tuple:
    """The arguments of :func:`_answer_step` after ``stamp``, on the workspace's reused arrays
    for one sample and the encoders' rows ``frows``/``brows``."""
    fields, buf, r = ws.reused(1)
    take = link_take(ws)
    f, b = writer.fields, writer.bounds
    pargs = ws.pass_args(fields, buf)
    expected = (fields.phi, fields.a, fields.pose, ws.links) + tuple(buf[k] for k in _OUTS)
    if not all(x is y for x, y in zip(pargs[:4] + pargs[-8:], expected)):
        raise RuntimeError("Workspace.pass_args is not the list _answer_step reads")
    return (
        np.ones(1, np.uint8),  # estimated: true
        np.concatenate(([ws.limit_confidence, float(ws.check)], ws.limit)),
        tuple(ws.model._kernel_args),
        pargs,
        (r.max_jerk_sigma, r.limit),
        tuple(ws._sigma_model),
        take,
        (r.phi, r.a),
        (frows, f._f64(frows), f.slots, f.estimated_at, brows, b._f64(brows), b.slots, b.bool_at),
    )


def _c_f64(x) -> bool:
    """``x`` is a C-contiguous float64 array (what the compiled entries are typed for)."""
    return type(x) is np.ndarray and x.dtype == np.float64 and x.flags.c_contiguous


def _entry(args):
    """The compiled :func:`_answer_step` for exactly these arguments' types (called directly
    it skips numba's per-call type dispatch)."""
    import numba

    return _answer_step.compile(tuple(numba.typeof(x) for x in args))


def _fused_entry(args):
    """The compiled :func:`_fused_step` for a message's read-only bytes and these arguments'
    types (after the bytes)."""
    import numba

    probe = np.frombuffer(bytes(8), np.uint8)
    return _fused_step.compile(tuple(numba.typeof(x) for x in (probe, *args)))


def _fused_probe(est_buffers, read_args, has: int, fixed) -> tuple:
    """Arguments of :func:`_fused_step` after the bytes, of the types the step calls it with."""
    return (0, 0, 0, 0, 0, *read_args, has, est_buffers, fixed)


def _read_entry(args):
    """The compiled :func:`_read_state` for a message's read-only bytes and these arguments'
    types."""
    import numba

    probe = np.frombuffer(bytes(8), np.uint8)  # (read-only, as a received message)
    return _read_state.compile(tuple(numba.typeof(x) for x in (probe, *args)))


class SteadyStateStep:
    """The steady step of one JointState layout (``layout``, message columns ``cols`` of the
    model joints, ``unknown`` names) on the handler state ``state`` (its workspace) into
    ``writer``'s two layouts.  :meth:`read` decodes a message (stamp (sec, nanosec) and
    ``q``/``dq`` filled, or None: the general path); :meth:`answer` computes and encodes one
    answered sample (OK / OVER / NOT_FINITE, or 0: the general path), after which
    ``bview``/``fview`` are the two messages' bytes and :attr:`result` the LinkOutputs (batch
    of one, the workspace's reused arrays; valid until the next step)."""

    OK, OVER, NOT_FINITE = OK, OVER, NOT_FINITE

    def __init__(self, layout, cols, unknown, hasv: bool, state, writer):
        ws = state.workspace
        self.layout, self.unknown, self.state, self.ws, self.writer = (
            layout,
            tuple(unknown),
            state,
            ws,
            writer,
        )
        cols = np.asarray(cols, dtype=np.int64)
        first = [layout.arrays["position"][0]] + ([layout.arrays["velocity"][0]] if hasv else [])
        self._gather = np.ascontiguousarray(np.array(first, np.int64)[:, None] + cols[None, :])
        self._idx = np.ascontiguousarray(layout.idx, dtype=np.int64)
        self._vals = np.ascontiguousarray(layout.vals, dtype=np.uint8)
        dof = len(cols)
        self.q, self.dq = np.empty(dof), np.empty(dof)
        self.dq_or_none = self.dq if hasv else None
        self._read_args = (
            int(layout.doff),
            int(layout.nd),
            self._idx,
            self._vals,
            self._gather,
            self.q,
            self.dq,
        )
        self._read = _read_entry(self._read_args)
        self.result = ws.reused(1)[2]
        f, b = writer.fields, writer.bounds
        self.frows, self.brows = f.rows(1), b.rows(1)
        self.fview = self.frows[0, : f.size]
        self.bview = self.brows[0, : b.size]
        self._stamp = np.zeros(1, np.int64)
        self._fixed = _fixed(ws, writer, self.frows, self.brows)
        # the reused σ array this step writes: marked for link_outputs (it zeroes it before a
        # reuse without σ)
        self._sigma_owner = id(_owner(self.result.max_jerk_sigma))
        n, dof = ws.order, ws.model.dof
        self._entry = _entry(
            (np.zeros((1, dof)), np.zeros((1, n, dof)), np.zeros((1, n, dof)), self._stamp)
            + self._fixed
        )
        self._has = int(hasv)
        self._fused = _fused_entry(
            _fused_probe(_KBUF_PROBE, self._read_args, self._has, self._fixed)
        )

    @staticmethod
    def for_message(handler, writer, msg) -> "SteadyStateStep | None":
        """The step for the layout of ``msg``, a DecodedJointState the handler has just taken
        (every model joint named, position complete, velocity empty or complete), or None."""
        st = handler._state
        lay = getattr(msg, "layout", None)
        if not AVAILABLE or lay is None or st is None or handler._merge is not None:
            return None
        match = st.match_cache.get(lay.names)
        if match is None or isinstance(match[0], str):
            return None
        k = len(lay.names)
        npos, nvel = lay.arrays["position"][1], lay.arrays["velocity"][1]
        if npos != k or nvel not in (0, k):
            return None
        return SteadyStateStep(lay, match[0], match[1], nvel == k, st, writer)

    def read(self, raw):
        """``raw`` (bytes) of this layout with finite model-joint values: its stamp (sec,
        nanosec), ``q``/``dq`` filled; else None."""
        lay = self.layout
        if len(raw) != lay.size:
            return None
        stamp = _STAMP.unpack_from(raw, 4)
        if stamp[1] >= 1_000_000_000:
            return None
        if not self._read(np.frombuffer(raw, np.uint8), *self._read_args):
            return None
        return stamp

    def fused(self, raw, handler):
        """``raw`` (bytes) of this layout in ONE compiled call (module docstring) when the
        handler's estimator is in its steady state: (stamp (sec, nanosec), stamp ns, samples
        answered, code: OK / OVER / NOT_FINITE with both messages encoded, or 0: the answers
        are for the handler's general code), the sample pushed; else None (nothing changed)."""
        if len(raw) != self.layout.size:
            return None
        due = handler.steady_state_due()
        if due is None:
            return None
        stamp = _STAMP.unpack_from(raw, 4)
        if stamp[1] >= 1_000_000_000:
            return None
        t = stamp[0] * 1_000_000_000 + stamp[1]
        last, timeout, expect, nheld, kbuf = due
        r = self._fused(
            np.frombuffer(raw, np.uint8),
            t,
            last,
            timeout,
            expect,
            nheld,
            *self._read_args,
            self._has,
            kbuf,
            self._fixed,
        )
        if r < 0:  # (nothing read, pushed or computed)
            return None
        self.ws._sigma_dirty.add(self._sigma_owner)  # the answer step may have written σ
        return stamp, t, r >> 2, r & 3

    def answer(self, stamp_ns: int, q, d, sig) -> int:
        """One answered sample: q (1, dof), d and sig (1, n, dof), made C-contiguous float64
        here when they are not (the compiled entry is typed for exactly that and checks
        nothing: a strided view would be read as if contiguous); another shape raises."""
        if not (_c_f64(q) and _c_f64(d) and _c_f64(sig)):
            q, d, sig = (np.ascontiguousarray(x, dtype=np.float64) for x in (q, d, sig))
        if q.ndim != 2 or d.ndim != 3 or sig.ndim != 3:
            raise ValueError(f"answer shapes {q.shape}, {d.shape}, {sig.shape}")
        self._stamp[0] = stamp_ns
        self.ws._sigma_dirty.add(self._sigma_owner)
        return self._entry(q, d, sig, self._stamp, *self._fixed)

    @staticmethod
    def warm(ws, writer) -> None:
        """Compile (or load from numba's cache) the step for this workspace and writer ahead of
        the stream (the node's warm-up), for the StreamEstimator's answers' types."""
        if not AVAILABLE:
            return
        n, dof = ws.order, ws.model.dof
        q, d = np.zeros((1, dof)), np.zeros((1, n, dof))
        _entry(
            (q, d, d, np.zeros(1, np.int64))
            + _fixed(ws, writer, writer.fields.rows(1), writer.bounds.rows(1))
        )
        i8, g = np.zeros(1, np.int64), np.zeros((1, dof), np.int64)
        read = (0, 0, i8, np.zeros(1, np.uint8), g, np.empty(dof), np.empty(dof))
        _read_entry(read)
        fixed = _fixed(ws, writer, writer.fields.rows(1), writer.bounds.rows(1))
        _fused_entry(_fused_probe(_KBUF_PROBE, read, 1, fixed))

    def exceeded_names(self) -> list[str]:
        """Links the last answer found over their limit."""
        return [n for n, e in zip(self.ws.link_names, self.result.exceeded[0].tolist()) if e]
