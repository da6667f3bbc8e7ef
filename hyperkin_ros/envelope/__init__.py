"""Worst-case envelope of the motion fields under joint limits (numpy and numba only).

:mod:`.limits` (the joint limits and their YAML), :mod:`.search` (branch and bound,
rigorous upper bounds and witnesses), :mod:`.scaling` (the time scale that keeps a
Cartesian budget), :mod:`.cli` (``hyperkin envelope``).

The names below are imported on first use (PEP 562): every ``hyperkin`` command builds its
parser with :mod:`.cli`, which must not pay for the search's imports (numba, the bounds).
"""

from importlib import import_module

_MODULE_OF = {
    "JointLimits": "limits",
    "read_joint_limits": "limits",
    "write_joint_limits": "limits",
    "budget_scale": "scaling",
    "Envelope": "search",
    "OrderEnvelope": "search",
    "envelope": "search",
}

__all__ = list(_MODULE_OF)


def __getattr__(name: str):
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
