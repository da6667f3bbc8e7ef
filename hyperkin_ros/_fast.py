"""Old name of :mod:`hyperkin_ros._poe_kernel`, kept until its last importers move.

``_fast_bounds`` imports ``AVAILABLE, numba`` from here and ``node._FastJet`` calls
``_compiled(q, dq, ints, floats, phi, a, pose)`` (the batch kernel); new code imports
:mod:`hyperkin_ros._jit` and :mod:`hyperkin_ros._poe_kernel` instead.
"""

from ._jit import AVAILABLE, numba
from ._poe_kernel import batch_kernel as _compiled

__all__ = ["AVAILABLE", "numba", "_compiled"]
