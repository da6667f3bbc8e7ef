"""Old name of :mod:`hyperkin_ros._poe_kernel`: ``_fast_bounds`` still imports ``AVAILABLE, numba``
from here (new code imports them from :mod:`hyperkin_ros._jit`), and ``_compiled`` is the batch
kernel under its old name; remove with ``_fast_bounds``."""

from ._jit import AVAILABLE, numba


def __getattr__(name):  # ``_compiled``: the batch kernel, compiled on first use
    if name == "_compiled":
        from ._poe_kernel import batch_kernel

        return batch_kernel
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["AVAILABLE", "numba"]
