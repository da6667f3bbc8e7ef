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


def njit(fn=None, *, inline: bool = False, parallel: bool = False):
    """``numba.njit(cache=True, nogil=True, fastmath=False)`` of ``fn`` (``inline``: inlined into
    its callers; ``parallel``: ``parallel=True``, its ``prange`` loops on numba's threads, see
    :func:`parallel_threads`), or ``fn`` itself when compiled code is off."""

    def wrap(f):
        if not AVAILABLE:
            return f
        import numba

        if inline:
            return numba.njit(inline="always", cache=True)(f)
        return numba.njit(cache=True, fastmath=False, nogil=True, parallel=parallel)(f)

    return wrap if fn is None else wrap(fn)


_THREADS: list = []


def parallel_threads() -> int:
    """Threads of the ``parallel`` kernels: numba's thread count (``NUMBA_NUM_THREADS``, default
    the CPU count) when a thread-safe threading layer loads (OpenMP or TBB, chosen here on first
    use: numba's ``workqueue`` layer aborts the process when two Python threads launch parallel
    kernels at once), else 1 (the callers then run the serial kernels).  OpenMP threads wait
    passively between kernels (``OMP_WAIT_POLICY=PASSIVE`` unless the environment sets it: the
    default spin would take the CPU of the caller's other threads).  GNU OpenMP is not fork-safe:
    a process that forks after a parallel kernel ran must not use them in the child (Dask's
    workers are spawned)."""
    if not _THREADS:
        n = 1
        if AVAILABLE:
            os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
            import numba

            try:  # (the layer loads on the first launch or thread count, once per process)
                if numba.config.THREADING_LAYER == "default":
                    numba.config.THREADING_LAYER = "threadsafe"
                count = numba.get_num_threads()
                if numba.threading_layer() in ("omp", "tbb"):
                    n = count
            except Exception:  # no thread-safe layer here: serial
                n = 1
        _THREADS.append(n)
    return _THREADS[0]
