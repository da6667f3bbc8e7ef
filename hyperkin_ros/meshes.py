"""Mesh files named by a URDF: where they are (``package://`` resolution), whether they may be
read (type, size and vertex caps, checked before the file is opened), and their vertices.

A published ``robot_description`` may name any readable file, so :func:`check_mesh_file` runs
before every read: the type must be one of :data:`MESH_SUFFIXES`, the size at most the cap of
:func:`mesh_limits` (default :data:`DEFAULT_MAX_MESH_BYTES`), and a binary STL's triangle count
(from its 84-byte header) within the vertex cap.  numpy only at import; trimesh lazily.
"""

from __future__ import annotations

import contextlib
import contextvars
import os
import struct
from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np

__all__ = [
    "Resolver",
    "resolve_mesh_uri",
    "DEFAULT_MAX_MESH_BYTES",
    "DEFAULT_MAX_MESH_VERTICES",
    "MESH_SUFFIXES",
    "MeshLimits",
    "mesh_limits",
    "check_mesh_file",
    "mesh_vertices",
]

Resolver = Mapping[str, str] | Callable[[str], str] | None


def resolve_mesh_uri(uri: str, resolver: Resolver = None, base_dir: str | None = None) -> str:
    """File path of a URDF mesh ``filename``.

    ``package://pkg/rest``: through ``resolver`` (a dict package → directory, or a
    callable uri → path, tried first), then ``$AMENT_PREFIX_PATH/<prefix>/share/pkg``
    and ``$ROS_PACKAGE_PATH`` (``<root>/pkg`` or a root that is itself ``pkg``).
    ``file://path`` and plain paths are used as given; relative plain paths are
    relative to the URDF's directory.  Returns the first existing candidate, or
    the first candidate when none exists (the caller reports it as missing).
    """
    if callable(resolver) and not isinstance(resolver, Mapping):
        out = resolver(uri)
        if out is not None:
            return os.fspath(out)
    if uri.startswith("package://"):
        rest = uri[len("package://") :]
        pkg, _, rel = rest.partition("/")
        candidates = []
        if isinstance(resolver, Mapping) and pkg in resolver:
            candidates.append(os.path.join(os.fspath(resolver[pkg]), rel))
        for prefix in filter(None, os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)):
            candidates.append(os.path.join(prefix, "share", pkg, rel))
        for root in filter(None, os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep)):
            candidates.append(os.path.join(root, pkg, rel))
            if os.path.basename(os.path.normpath(root)) == pkg:
                candidates.append(os.path.join(root, rel))
        for c in candidates:
            if os.path.isfile(c):
                return c
        return candidates[0] if candidates else uri
    if uri.startswith("file://"):
        return uri[len("file://") :]
    if base_dir is not None and not os.path.isabs(uri):
        return os.path.join(base_dir, uri)
    return uri


DEFAULT_MAX_MESH_BYTES = 64 * 1024 * 1024
"""Largest mesh file read (bytes): a URDF may name any readable file, a bigger one is refused
before it is opened."""

DEFAULT_MAX_MESH_VERTICES = 4_000_000
"""Most vertices of one mesh (binary STL: read from its 84-byte header before the body)."""

MESH_SUFFIXES = (".stl", ".obj", ".ply", ".off", ".dae", ".glb")
"""Mesh file types read (case-insensitive); others (archives that expand beyond the size cap,
glTF with external buffers) are refused."""


@dataclass(frozen=True)
class MeshLimits:
    """Caps on the mesh files read: ``max_bytes`` (file size), ``max_vertices`` (per mesh)."""

    max_bytes: int = DEFAULT_MAX_MESH_BYTES
    max_vertices: int = DEFAULT_MAX_MESH_VERTICES


_LIMITS: contextvars.ContextVar[MeshLimits] = contextvars.ContextVar(
    "hyperkin_mesh_limits", default=MeshLimits()
)


@contextlib.contextmanager
def mesh_limits(max_bytes: int | None = None, max_vertices: int | None = None):
    """Within the block (this thread/context only), meshes are read under these caps (None: the
    default); e.g. the node wraps a model swap in its ``bounds.max_mesh_*`` parameters."""
    lim = MeshLimits(
        DEFAULT_MAX_MESH_BYTES if max_bytes is None else int(max_bytes),
        DEFAULT_MAX_MESH_VERTICES if max_vertices is None else int(max_vertices),
    )
    token = _LIMITS.set(lim)
    try:
        yield lim
    finally:
        _LIMITS.reset(token)


def _mib(n: int) -> str:
    return f"{n / 2**20:.4g} MiB"


def check_mesh_file(path: str) -> None:
    """``ValueError`` naming ``path`` and the cap if the file may not be read: a type not in
    :data:`MESH_SUFFIXES`, larger than the size cap, or a binary STL with more vertices than
    the vertex cap (from its header).  Only the size (stat) and the STL header are read."""
    lim = _LIMITS.get()
    if not path.lower().endswith(MESH_SUFFIXES):
        raise ValueError(f"mesh file {path!r}: type not read (only {', '.join(MESH_SUFFIXES)})")
    size = os.stat(path).st_size
    if size > lim.max_bytes:
        raise ValueError(
            f"mesh file {path!r} is {size} bytes ({_mib(size)}), over the cap of "
            f"{lim.max_bytes} bytes ({_mib(lim.max_bytes)}); not read"
        )
    if path.lower().endswith(".stl") and size >= 84:
        with open(path, "rb") as fh:
            head = fh.read(84)
        (triangles,) = struct.unpack_from("<I", head, 80)
        if size == 84 + 50 * triangles and 3 * triangles > lim.max_vertices:  # binary STL
            raise ValueError(
                f"mesh file {path!r} has {3 * triangles} vertices ({triangles} triangles), "
                f"over the cap of {lim.max_vertices}; not read"
            )


def mesh_vertices(path: str) -> np.ndarray:
    """Vertices (m, 3) of a mesh file (STL, OBJ, PLY, ... via trimesh) within the caps of
    :func:`mesh_limits` (:func:`check_mesh_file` first); raises on failure."""
    import trimesh  # lazy: only needed for URDFs with meshes

    check_mesh_file(path)
    loaded = trimesh.load(path, force="mesh", process=False)
    v = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=float)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError("the file has no vertices")
    cap = _LIMITS.get().max_vertices
    if len(v) > cap:
        raise ValueError(f"mesh file {path!r} has {len(v)} vertices, over the cap of {cap}")
    return v
