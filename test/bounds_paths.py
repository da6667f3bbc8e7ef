"""field_bounds numbers of three test robots on whichever path this process runs (compiled unless
``HYPERKIN_FAST=0``), for test_bounds.py::test_compiled_and_numpy_paths_agree.

    python test/bounds_paths.py OUT.npz     # saves the numbers and the path that made them

The states are drawn from fixed seeds, so two processes (one with ``HYPERKIN_FAST=0``) compute
the same cases; only the public switch tells them apart.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MODELS = {
    "iiwa": ROOT / "config" / "urdf" / "iiwa7.urdf",
    "prims": ROOT / "test" / "urdf" / "primitives.urdf",
    "cases": ROOT / "test" / "urdf" / "bounds_cases.urdf",
}
RESOLVER = {"hyperkin_test": str(ROOT / "test" / "urdf")}
ORDERS = {"all": None, "3": [3], "5,1": [5, 1], "2": 2}


def states(model):
    """Batch (30 samples, n = 5) and the single sample (its first), from seed 12."""
    rng = np.random.default_rng(12)
    q = rng.uniform(-2.0, 2.0, (30, model.dof))
    d = rng.normal(scale=2.0, size=(30, 5, model.dof))
    return {"batch": (q, d), "single": (q[0], d[0])}


def path_numbers() -> dict[str, np.ndarray]:
    """{"<robot>/<orders>/<batch|single>/max_norm|argmax|orders": array,
    "<robot>/nan/max_norm": ..., "compiled": bool}: every case of the comparison, on this
    process's path."""
    from hyperkin_ros import _jit
    from hyperkin_ros.bounds import prepare_geometry
    from hyperkin_ros.kinematics import KinematicModel, MotionFields

    out = {"compiled": np.array(_jit.AVAILABLE)}
    for robot, path in MODELS.items():
        model = KinematicModel.from_urdf(str(path))
        geom = prepare_geometry(model, resolver=RESOLVER)
        for kind, (q, d) in states(model).items():
            fields = model.motion_fields(q, d)
            for label, orders in ORDERS.items():
                b = model.field_bounds(fields, orders=orders, geometry=geom)
                key = f"{robot}/{label}/{kind}"
                out[key + "/max_norm"], out[key + "/argmax"] = b.max_norm, b.argmax
                out[key + "/orders"] = np.array(b.orders)
        # a NaN in one field entry (link 1, order 3): that bound must be NaN, the others finite
        q, d = states(model)["single"]
        f = model.motion_fields(q, d)
        phi = f.phi.copy()
        phi[1, 2, 0, 0] = np.nan
        out[f"{robot}/nan/max_norm"] = model.field_bounds(
            MotionFields(f.link_names, f.order, phi, f.a, f.pose), geometry=geom
        ).max_norm
    return out


if __name__ == "__main__":
    np.savez(sys.argv[1], **path_numbers())
