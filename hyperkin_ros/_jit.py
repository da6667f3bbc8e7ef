"""The one switch for compiled code: numba's ``njit`` when numba is importable, unless the
environment sets ``HYPERKIN_FAST=0`` (then every caller takes its numpy reference path).

Every compiled kernel of the package imports ``AVAILABLE`` / ``njit`` from here, so one
environment variable turns all of them off at once; nothing else is a switch.
"""

from __future__ import annotations

import os

try:  # pragma: no cover - depends on the environment
    if os.environ.get("HYPERKIN_FAST", "1") == "0":
        raise ImportError("disabled by HYPERKIN_FAST=0")
    import numba
except ImportError:  # pragma: no cover
    numba = None

AVAILABLE = numba is not None
"""True when compiled kernels are used (numba importable and HYPERKIN_FAST != 0)."""


def njit(fn=None, *, inline: bool = False):
    """``numba.njit(cache=True, nogil=True, fastmath=False)`` of ``fn`` (``inline``: inlined into
    its callers), or ``fn`` itself when compiled code is off."""
    def wrap(f):
        if not AVAILABLE:
            return f
        if inline:
            return numba.njit(inline="always", cache=True)(f)
        return numba.njit(cache=True, fastmath=False, nogil=True)(f)

    return wrap if fn is None else wrap(fn)
