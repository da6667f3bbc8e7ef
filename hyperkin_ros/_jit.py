"""The one switch for compiled code: numba's ``njit`` when numba is installed, unless the
environment sets ``HYPERKIN_FAST=0`` (then every caller takes its numpy reference path).

Every compiled kernel of the package imports ``AVAILABLE`` / ``njit`` from here, so one
environment variable turns all of them off at once; nothing else is a switch.  Numba itself
(which imports scipy) is imported only when a kernel is compiled, so the math modules that
merely ask ``AVAILABLE`` (``bounds``) stay numpy-only at import time.
"""

from __future__ import annotations

import importlib.util
import os

AVAILABLE = (
    os.environ.get("HYPERKIN_FAST", "1") != "0" and importlib.util.find_spec("numba") is not None
)
"""True when compiled kernels are used (numba installed and HYPERKIN_FAST != 0)."""


def __getattr__(name):  # ``_jit.numba``: the numba module (imported on first use), or None
    if name == "numba":
        if not AVAILABLE:
            return None
        import numba

        return numba
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def njit(fn=None, *, inline: bool = False):
    """``numba.njit(cache=True, nogil=True, fastmath=False)`` of ``fn`` (``inline``: inlined into
    its callers), or ``fn`` itself when compiled code is off."""

    def wrap(f):
        if not AVAILABLE:
            return f
        import numba

        if inline:
            return numba.njit(inline="always", cache=True)(f)
        return numba.njit(cache=True, fastmath=False, nogil=True)(f)

    return wrap if fn is None else wrap(fn)


def worker_threads() -> int:
    """Python threads a large batch is split over (the bag analysis's link stage; the compiled
    kernels release the GIL): ``HYPERKIN_THREADS`` (an integer ≥ 1; 1: no split), by default
    the CPUs this process may run on.  A bad value raises ``ValueError`` naming it."""
    raw = os.environ.get("HYPERKIN_THREADS", "").strip()
    if not raw:
        cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
        return max(1, len(cpus) if cpus is not None else os.cpu_count() or 1)
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"HYPERKIN_THREADS must be an integer >= 1, got {raw!r}")
    return n
