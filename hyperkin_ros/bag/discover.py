"""Finding the bags under some paths, for ``hyperkin fleet``: :func:`discover_bags`.

A bag is

* a rosbag2 directory (it has ``metadata.yaml``; MCAP or sqlite3 storage), not searched further;
* a directory without ``metadata.yaml`` whose ``.mcap`` files are all named as ``ros2 bag
  record`` names its splits, ``<directory name>_<k>.mcap`` (a recording whose metadata.yaml was
  never written): one bag;
* any other ``.mcap`` file (what Foxglove, the ``mcap`` tools and loggers write): one bag each.

Hidden directories (``.name``) and everything under ``exclude`` (the fleet's own output) are
skipped; a bag reached through two paths is listed once.  Plain Python, no dependencies.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

RESERVED = {"summary.csv", "summary.parquet", "report.html", "fleet.log"}
"""Names of the fleet's own files in its output directory (no bag gets one of them)."""


@dataclass(frozen=True)
class FoundBag:
    """One bag: its path (a directory or an ``.mcap`` file) and a unique name for its outputs."""

    path: Path
    name: str


def _is_split_recording(directory: Path, mcaps: list[str]) -> bool:
    pattern = re.compile(re.escape(directory.name) + r"_\d+\.mcap")
    return bool(mcaps) and all(pattern.fullmatch(m) for m in mcaps)


def _walk(root: Path, exclude: Path | None) -> list[Path]:
    found = []
    for here, dirs, files in os.walk(root):
        d = Path(here)
        if exclude is not None and (d == exclude or exclude in d.parents):
            dirs[:] = []
            continue
        if "metadata.yaml" in files:
            found.append(d)
            dirs[:] = []
            continue
        dirs[:] = sorted(x for x in dirs if not x.startswith("."))
        mcaps = sorted(f for f in files if f.endswith(".mcap"))
        if _is_split_recording(d, mcaps):
            found.append(d)
        else:
            found += [d / f for f in mcaps]
    return found


def _one_path(p: Path, exclude: Path | None) -> list[Path]:
    if not p.exists():
        raise ValueError(f"{str(p)!r} does not exist")
    if p.is_dir():
        return _walk(p, exclude)
    if (p.parent / "metadata.yaml").is_file():
        return [p.parent]  # a storage file of a rosbag2 directory
    if p.suffix == ".mcap":
        return [p]
    raise ValueError(
        f"{str(p)!r} is not a bag (a rosbag2 directory, an .mcap file or a directory)"
    )


def unique_names(paths: list[Path]) -> list[str]:
    """Output names: the bag's directory name or file stem, with as many parent directory names
    (joined by ``__``) as it takes to tell equal names apart."""

    def name(p: Path, depth: int) -> str:
        parts = list(p.parent.parts[-depth:]) if depth else []
        n = "__".join(parts + [p.stem if p.is_file() else p.name])
        return n + "_bag" if n in RESERVED or n.startswith(".") else n

    depth = [0] * len(paths)
    while True:
        names = [name(p, k) for p, k in zip(paths, depth)]
        seen: dict[str, list[int]] = {}
        for i, n in enumerate(names):
            seen.setdefault(n, []).append(i)
        clashes = [i for idx in seen.values() if len(idx) > 1 for i in idx]
        if not clashes:
            return names
        grown = False
        for i in clashes:
            if depth[i] < len(paths[i].parent.parts):
                depth[i] += 1
                grown = True
        if not grown:  # the same path spelt twice cannot happen (deduplicated)
            return [f"{n}_{i}" for i, n in enumerate(names)]


def discover_bags(paths, exclude=None) -> list[FoundBag]:
    """The bags under ``paths`` (files or directories), sorted by path, with unique names;
    ``exclude``: a directory not to search (the output).  Bad paths raise ``ValueError``."""
    ex = Path(exclude).resolve() if exclude is not None else None
    found: dict[Path, None] = {}
    for p in paths:
        for b in _one_path(Path(p), ex):
            found.setdefault(b.resolve(), None)
    if not found:
        listed = ", ".join(repr(str(p)) for p in paths)
        raise ValueError(f"no bags found under {listed} (rosbag2 directories or .mcap files)")
    ordered = sorted(found)
    return [FoundBag(p, n) for p, n in zip(ordered, unique_names(ordered))]
