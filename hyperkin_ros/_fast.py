"""Old name of :mod:`hyperkin_ros._poe_kernel`: ``_fast_bounds`` still imports ``AVAILABLE, numba``
from here (new code imports them from :mod:`hyperkin_ros._jit`); remove with ``_fast_bounds``."""

from ._jit import AVAILABLE, numba

__all__ = ["AVAILABLE", "numba"]
