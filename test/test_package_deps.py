"""package.xml declares what the code imports, with rosdep keys; versions, changelogs, licenses.

Every import of ``hyperkin_ros/`` (and ``launch/``) -- at module level, inside functions,
inside ``try`` blocks, and ``importlib.import_module('literal')`` -- is mapped to the rosdep
key that installs it (ROSDEP_KEYS below) and must be an ``exec_depend`` (or ``depend``) of
package.xml; every import of ``test/`` must be one of those or a ``test_depend``.  A module
missing from the table, or a key missing from package.xml, fails with its name and the files
that import it.  When you add an import: add its key to ROSDEP_KEYS and to package.xml.
"""

from __future__ import annotations

import ast
import functools
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# Top-level module -> the rosdep key that installs it.  Python keys are rosdistro's
# (rosdep/python.yaml of ros/rosdistro, checked 2026-12-17 against its 2026-08-22 head):
# python3-<name> where Debian/Ubuntu package the library, python3-<name>-pip where rosdep
# installs it with pip.  ROS 2 packages are their own keys.
ROSDEP_KEYS = {
    # ROS 2 Jazzy packages
    "rclpy": "rclpy",
    "ament_index_python": "ament_index_python",
    "builtin_interfaces": "builtin_interfaces",
    "rcl_interfaces": "rcl_interfaces",
    "std_msgs": "std_msgs",
    "sensor_msgs": "sensor_msgs",
    "geometry_msgs": "geometry_msgs",
    "diagnostic_msgs": "diagnostic_msgs",
    "visualization_msgs": "visualization_msgs",
    "rosgraph_msgs": "rosgraph_msgs",
    "trajectory_msgs": "trajectory_msgs",
    "lifecycle_msgs": "lifecycle_msgs",
    "std_srvs": "std_srvs",
    "hyperkin_msgs": "hyperkin_msgs",
    "launch": "launch",
    "launch_ros": "launch_ros",
    "pinocchio": "pinocchio",
    # Python libraries with a Debian/Ubuntu package
    "numpy": "python3-numpy",
    "scipy": "python3-scipy",
    "sympy": "python3-sympy",
    "mpmath": "python3-sympy",  # Debian's python3-sympy depends on python3-mpmath
    "matplotlib": "python3-matplotlib",
    "yaml": "python3-yaml",
    "lxml": "python3-lxml",
    "numba": "python3-numba",
    "llvmlite": "python3-numba",  # numba's code generator: python3-numba depends on it
    "pytest": "python3-pytest",
    "hypothesis": "python3-hypothesis",
    "catkin_pkg": "python3-catkin-pkg",
    "dask": "python3-dask",  # not in rosdistro (see NOT_IN_ROSDISTRO)
    "distributed": "python3-dask",
    "plotly": "python3-plotly",  # not in rosdistro
    # pip keys
    "yourdfpy": "python3-yourdfpy-pip",
    "trimesh": "python3-trimesh-pip",
    "rosbags": "python3-rosbags-pip",
    # rosdistro has no key for mcap itself: mcap-ros2-support (pip) requires mcap>=1.6,
    # which requires zstandard and lz4 (its chunk compressions)
    "mcap_ros2": "mcap-ros2-support",
    "mcap": "mcap-ros2-support",
    "zstandard": "mcap-ros2-support",
    "lz4": "mcap-ros2-support",
    "pyarrow": "python3-pyarrow-pip",  # not in rosdistro; no Debian/Ubuntu package
    "playwright": "python3-playwright-pip",  # not in rosdistro; test/test_report.py only
}

# Keys of the table that rosdep's database does not define (yet): `rosdep install` stops on
# them, so if package.xml declares one, the README's rosdep line must --skip-keys it (and the
# README says how to install it by hand).
NOT_IN_ROSDISTRO = {
    "python3-dask",
    "python3-plotly",
    "python3-pyarrow-pip",
    "python3-playwright-pip",
}

# Keys that no import needs but a tool does.
TOOL_KEYS = {
    "python3-colcon-common-extensions": "test/test_workspace.py runs colcon build",
}

PACKAGE_ITSELF = {"hyperkin_ros"}

WORKSPACE_SECTION = "## Building in your own ROS 2 Jazzy workspace"


def imported_modules(path: Path) -> set[str]:
    """Top-level names of the absolute imports anywhere in ``path`` (functions, try blocks,
    ...)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
        elif (
            isinstance(node, ast.Call)
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
            and _call_name(node.func) in ("import_module", "__import__")
        ):
            names.add(node.args[0].value.split(".")[0])
    return names


def _call_name(func: ast.expr) -> str:
    if isinstance(func, ast.Name):
        return func.id
    if isinstance(func, ast.Attribute):
        return func.attr
    return ""


def third_party_imports(files, local: set[str]) -> dict[str, list[str]]:
    """{module: [files importing it]} without the standard library and the ``local`` names."""
    found: dict[str, list[str]] = {}
    for path in files:
        for name in imported_modules(path):
            if name in sys.stdlib_module_names or name in local or not name:
                continue
            found.setdefault(name, []).append(path.relative_to(ROOT).as_posix())
    return found


def manifest_keys(path: Path) -> dict[str, set[str]]:
    """{'exec': keys, 'test': keys} of a format-3 package.xml (depend counts as both)."""
    root = ET.parse(path).getroot()

    def texts(*tags):
        return {el.text.strip() for tag in tags for el in root.findall(tag) if el.text}

    return {
        "exec": texts("exec_depend", "depend", "run_depend"),
        "test": texts("test_depend", "depend"),
    }


def missing_keys(imports: dict[str, list[str]], declared: set[str], tag: str) -> list[str]:
    """One line per module that has no key in ROSDEP_KEYS or whose key is not declared."""
    problems = []
    for module in sorted(imports):
        where = ", ".join(sorted(imports[module])[:3])
        key = ROSDEP_KEYS.get(module)
        if key is None:
            problems.append(
                f"module {module!r} (imported in {where}) has no rosdep key in "
                f"ROSDEP_KEYS of test/test_package_deps.py"
            )
        elif key not in declared:
            problems.append(
                f"module {module!r} (imported in {where}) needs <{tag}>{key}</{tag}> "
                f"in package.xml"
            )
    return problems


def _py_files(*dirs: str):
    return sorted(
        p for d in dirs for p in (ROOT / d).rglob("*.py") if "__pycache__" not in p.parts
    )


@functools.lru_cache(maxsize=None)
def _runtime_imports():
    return third_party_imports(_py_files("hyperkin_ros", "launch"), PACKAGE_ITSELF)


@functools.lru_cache(maxsize=None)
def _test_imports():
    # modules of test/ and benchmarks/ that tests import by name (conftest puts them on sys.path)
    local = PACKAGE_ITSELF | {p.stem for p in _py_files("test", "benchmarks")}
    return third_party_imports(_py_files("test"), local)


def test_every_runtime_import_has_an_exec_depend_key():
    imports = _runtime_imports()
    assert "numpy" in imports and "rclpy" in imports, "the import scan found nothing"
    problems = missing_keys(imports, manifest_keys(ROOT / "package.xml")["exec"], "exec_depend")
    assert not problems, "\n".join(problems)


def test_every_test_import_has_a_test_or_exec_depend_key():
    imports = _test_imports()
    assert "pytest" in imports, "the import scan of test/ found nothing"
    keys = manifest_keys(ROOT / "package.xml")
    problems = missing_keys(imports, keys["exec"] | keys["test"], "test_depend")
    assert not problems, "\n".join(problems)


def test_package_xml_declares_no_key_that_nothing_needs():
    keys = manifest_keys(ROOT / "package.xml")
    used = {ROSDEP_KEYS[m] for m in {**_runtime_imports(), **_test_imports()} if m in ROSDEP_KEYS}
    unused = sorted((keys["exec"] | keys["test"]) - used - set(TOOL_KEYS))
    assert not unused, (
        f"package.xml declares {unused}, which no import of hyperkin_ros/, "
        "launch/ or test/ needs (remove them, or name the tool in TOOL_KEYS)"
    )


def _readme_section(title: str) -> str:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    start = text.index(title)
    end = text.find("\n## ", start + len(title))
    return text[start : end if end >= 0 else len(text)]


def test_readme_rosdep_line_skips_exactly_the_keys_rosdep_does_not_know():
    section = _readme_section(WORKSPACE_SECTION)
    lines = [ln.strip() for ln in section.splitlines() if ln.strip().startswith("rosdep install")]
    assert lines, f"no `rosdep install` line in the README section {WORKSPACE_SECTION!r}"
    skipped = set()
    for match in re.finditer(r'--skip-keys[ =]("[^"]*"|\'[^\']*\'|\S+)', lines[0]):
        skipped.update(match.group(1).strip("\"'").split())
    keys = manifest_keys(ROOT / "package.xml")
    unknown = (keys["exec"] | keys["test"]) & NOT_IN_ROSDISTRO
    assert skipped == unknown, (
        f"the README rosdep line skips {sorted(skipped)}; package.xml "
        f"keys rosdep cannot resolve: {sorted(unknown)}"
    )


def test_the_scan_sees_imports_in_functions_try_blocks_and_import_module(tmp_path):
    source = tmp_path / "probe.py"
    source.write_text(
        "import os\n"
        "from . import sibling\n"
        "def load():\n"
        "    try:\n"
        "        import not_a_real_module_xyz.sub\n"
        "    except ImportError:\n"
        "        from numpy import linalg\n"
        '    return importlib.import_module("another_fake_module")\n'
    )
    assert imported_modules(source) == {
        "os",
        "not_a_real_module_xyz",
        "numpy",
        "another_fake_module",
    }
    imports = {"not_a_real_module_xyz": ["probe.py"], "numpy": ["probe.py"]}
    problems = missing_keys(imports, {"python3-numpy"}, "exec_depend")
    assert len(problems) == 1 and "'not_a_real_module_xyz'" in problems[0]
    assert missing_keys({"numpy": ["probe.py"]}, set(), "exec_depend") == [
        "module 'numpy' (imported in probe.py) needs <exec_depend>python3-numpy</exec_depend> "
        "in package.xml"
    ]


# --- versions, changelogs, licenses -------------------------------------------------------


def _manifest_version(path: Path) -> str:
    return ET.parse(path).getroot().findtext("version").strip()


def _setup_py_version() -> str:
    tree = ast.parse((ROOT / "setup.py").read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and _call_name(node.func) == "setup":
            for kw in node.keywords:
                if kw.arg == "version" and isinstance(kw.value, ast.Constant):
                    return kw.value.value
    raise AssertionError("setup.py: no setup(version=<string>)")


def test_package_versions_agree():
    versions = {
        "package.xml": _manifest_version(ROOT / "package.xml"),
        "hyperkin_msgs/package.xml": _manifest_version(ROOT / "hyperkin_msgs" / "package.xml"),
        "setup.py": _setup_py_version(),
    }
    assert len(set(versions.values())) == 1, f"package versions differ: {versions}"
    assert re.fullmatch(r"\d+\.\d+\.\d+", versions["setup.py"]), versions


@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # catkin_pkg's use of docutils
def test_changelogs_are_catkin_changelogs_whose_latest_version_is_the_package_version():
    from catkin_pkg.changelog import get_changelog_from_path

    for package_dir, name in ((ROOT, "hyperkin_ros"), (ROOT / "hyperkin_msgs", "hyperkin_msgs")):
        path = package_dir / "CHANGELOG.rst"
        assert path.is_file(), f"{path.relative_to(ROOT)} is missing"
        changelog = get_changelog_from_path(str(path), package_name=name)
        assert changelog is not None, f"{path.relative_to(ROOT)} does not parse as a changelog"
        first_line = path.read_text(encoding="utf-8").splitlines()[1]
        assert first_line == f"Changelog for package {name}", (path, first_line)
        versions = [version for version, _date, _content in changelog.foreach_version()]
        assert versions, f"{path.relative_to(ROOT)} has no version heading"
        assert versions[0] == _manifest_version(package_dir / "package.xml"), (path, versions)


def test_license_files_are_the_apache_2_0_text_package_xml_names():
    for package_dir in (ROOT, ROOT / "hyperkin_msgs"):
        manifest = ET.parse(package_dir / "package.xml").getroot()
        assert manifest.findtext("license").strip() == "Apache-2.0"
        text = (package_dir / "LICENSE").read_text(encoding="utf-8")
        assert "Apache License" in text and "Version 2.0, January 2004" in text
        assert "TERMS AND CONDITIONS FOR USE, REPRODUCTION, AND DISTRIBUTION" in text
        assert "END OF TERMS AND CONDITIONS" in text
        assert len(text.split()) > 1500, "LICENSE is not the full Apache-2.0 text"
