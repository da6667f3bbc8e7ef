"""Locate the package's bundled files (URDFs, parameter files).

Lookup order: the ament index share directory of ``hyperkin_ros`` (a colcon
install, ``pip install .``, or ``make setup`` through ``AMENT_PREFIX_PATH``),
then the source checkout this module lives in (``<repo>/config``), so the
node also runs from a plain ``git clone`` with ``PYTHONPATH`` set.
"""

from __future__ import annotations

from pathlib import Path

PACKAGE = "hyperkin_ros"
DEFAULT_URDF = "iiwa7.urdf"

_SOURCE_ROOT = Path(__file__).resolve().parent.parent


def share_dirs() -> list[Path]:
    """Candidate share directories, best first (existing ones only)."""
    out: list[Path] = []
    try:
        from ament_index_python.packages import get_package_share_directory

        out.append(Path(get_package_share_directory(PACKAGE)))
    except Exception:  # not installed / no AMENT_PREFIX_PATH / ament_index missing
        pass
    if (_SOURCE_ROOT / "config").is_dir():
        out.append(_SOURCE_ROOT)
    return [p for p in out if p.is_dir()]


def find_file(relative: str) -> Path:
    """The first existing ``<share>/<relative>``; ``FileNotFoundError`` listing where it looked."""
    tried = []
    for base in share_dirs():
        p = base / relative
        tried.append(str(p))
        if p.is_file():
            return p
    raise FileNotFoundError(
        f"{relative!r} not found in the hyperkin_ros share directory or the "
        f"source checkout (tried: {', '.join(tried) or 'nothing found'})"
    )


def bundled_urdf(name: str = DEFAULT_URDF) -> Path:
    """Path of a bundled URDF (default: the iiwa 7)."""
    return find_file(f"config/urdf/{name}")
