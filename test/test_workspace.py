"""A ROS 2 workspace with this repository in ws/src/hyperkin_ros builds as the README says.

The commands come from the README section "Building in your own ROS 2 Jazzy workspace":
its first code block is the ROS-install recipe (rosdep + colcon), and the block with
``cmake/fix_opt_python.cmake`` is the same colcon line for ROS 2 from PyPI wheels (this
environment).  The module fixture copies a clean tree of the repository (``git ls-files``:
tracked and new unignored files, never build/, install/, log/ or .venv/) to a temporary
``ws/src/hyperkin_ros``, links the repository's .venv into it (as ``make setup`` would have
made it there) and runs that block: env.sh, ``cd ~/ws``, the colcon build, ``source
install/setup.bash``.  The tests then check what it built: both packages, the launch file,
the executable (started with the bundled URDF until it logs "ready", stopped with SIGINT,
exit 0), and that ``hyperkin_msgs.msg`` and ``hyperkin_ros`` import from that workspace.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SECTION = "## Building in your own ROS 2 Jazzy workspace"
BUILD_TIMEOUT = 900.0  # s; 154 s at load 4 on 2 cores, 214 s at load 7
READY_TIMEOUT = (
    300.0  # s; a fresh install compiles its numba kernels: 38 s at load 4, 95 s at load 7
)
# the only CMake arguments the PyPI wheels need on top of the ROS-install colcon line
PYPI_CMAKE_ARGS = {
    "-DCMAKE_PROJECT_INCLUDE=$PWD/src/hyperkin_ros/cmake/fix_opt_python.cmake",
    "-DPython3_EXECUTABLE=$VIRTUAL_ENV/bin/python",
    "-DBUILD_TESTING=OFF",
}
NOT_COPIED = {".git", ".venv", "build", "install", "log"}


# --- the README ---------------------------------------------------------------------------


def _section() -> str:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert SECTION in text, f"README.md has no section {SECTION!r}"
    start = text.index(SECTION)
    end = text.find("\n## ", start + len(SECTION))
    return text[start : end if end >= 0 else len(text)]


def _commands(block: str) -> list[str]:
    """The block's commands: continuation lines joined, comments and blank lines dropped."""
    joined = re.sub(r"\\\n\s*", " ", block)
    commands = []
    for line in joined.splitlines():
        line = re.sub(r"\s+#\s.*$", "", line).strip()
        if line and not line.startswith("#"):
            commands.append(" ".join(line.split()))
    return commands


def _bash_blocks() -> list[list[str]]:
    return [_commands(b) for b in re.findall(r"```bash\n(.*?)```", _section(), flags=re.S)]


def _ros_install_block() -> list[str]:
    blocks = [b for b in _bash_blocks() if any(c.startswith("rosdep install") for c in b)]
    assert blocks, "the README workspace section has no block with `rosdep install`"
    return blocks[0]


def _pypi_block() -> list[str]:
    blocks = [b for b in _bash_blocks() if any("fix_opt_python.cmake" in c for c in b)]
    assert blocks, "the README workspace section has no colcon block for the PyPI wheels"
    return blocks[0]


def _one(commands: list[str], prefix: str) -> str:
    found = [c for c in commands if c.startswith(prefix)]
    assert len(found) == 1, f"expected one `{prefix} ...` line in {commands}"
    return found[0]


def _option_values(command: str, option: str) -> list[str]:
    words = command.split()
    values = words[words.index(option) + 1 :]
    return values[: next((i for i, w in enumerate(values) if w.startswith("-")), len(values))]


def test_readme_pypi_build_is_the_ros_install_build_plus_the_wheel_cmake_args():
    ros = _ros_install_block()
    ros_colcon = _one(ros, "colcon build")
    pypi_colcon = _one(_pypi_block(), "colcon build")
    assert pypi_colcon.startswith(ros_colcon + " --cmake-args "), (ros_colcon, pypi_colcon)
    extra = set(pypi_colcon[len(ros_colcon + " --cmake-args ") :].split())
    assert extra == PYPI_CMAKE_ARGS, extra
    # rosdep reads the same package paths as colcon builds
    rosdep = _one(ros, "rosdep install")
    assert _option_values(rosdep, "--from-paths") == _option_values(ros_colcon, "--base-paths")
    assert _option_values(ros_colcon, "--base-paths") == ["src", "src/hyperkin_ros/hyperkin_msgs"]
    assert _one(ros, "ros2 run") == "ros2 run hyperkin_ros hyperkin_node"


# --- the workspace ------------------------------------------------------------------------


def _clean_tree_files() -> list[str]:
    """Repository files a fresh clone has (plus new unignored ones), relative to ROOT."""
    try:
        out = subprocess.run(
            [
                "git",
                "-C",
                str(ROOT),
                "ls-files",
                "-z",
                "--cached",
                "--others",
                "--exclude-standard",
            ],
            check=True,
            capture_output=True,
            timeout=60,
        ).stdout
        names = [n for n in out.decode().split("\0") if n]
    except (OSError, subprocess.CalledProcessError):  # not a git checkout: walk the tree
        names = [
            p.relative_to(ROOT).as_posix()
            for p in ROOT.rglob("*")
            if p.is_file() and "__pycache__" not in p.parts
        ]
    return sorted(
        n
        for n in names
        if n.split("/")[0] not in NOT_COPIED and ".egg-info" not in n and (ROOT / n).is_file()
    )


def _scrubbed_environ() -> dict[str, str]:
    """os.environ without what this repository's own install/ and build/ put into it."""
    env = dict(os.environ)
    own = (str(ROOT / "install"), str(ROOT / "build"))
    for var in (
        "PATH",
        "LD_LIBRARY_PATH",
        "PYTHONPATH",
        "AMENT_PREFIX_PATH",
        "CMAKE_PREFIX_PATH",
        "COLCON_PREFIX_PATH",
    ):
        if var in env:
            kept = [p for p in env[var].split(os.pathsep) if p and not p.startswith(own)]
            env[var] = os.pathsep.join(kept)
    env.pop("COLCON_CURRENT_PREFIX", None)
    env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)  # rclpy's re-exec recomputes it
    return env


class Workspace:
    def __init__(self, ws: Path, colcon_output: str):
        self.ws = ws
        self.colcon_output = colcon_output
        block = _pypi_block()
        env_line = block[0]
        assert env_line.startswith("HYPERKIN_ENV_NO_WORKSPACE=1 ") and env_line.endswith(
            "/scripts/env.sh"
        ), f"the PyPI block should start with the env.sh shell: {env_line}"
        self.env_command = env_line.replace("~/ws", str(ws))
        self.cd = _one(block, "cd ").replace("~/ws", str(ws))
        self.source = _one(block, "set +u && source install/setup.bash")
        self.node = _one(block, "install/hyperkin_ros/lib/hyperkin_ros/hyperkin_node")

    def bash(self, script: str, **kwargs) -> subprocess.Popen | subprocess.CompletedProcess:
        """Run ``script`` as the README does: env.sh, cd ~/ws, source install/setup.bash."""
        argv = [
            "bash",
            "-c",
            f'{self.env_command} bash -c "$1"',
            "bash",
            f"set -e; {self.cd}; {self.source}; {script}",
        ]
        if kwargs.pop("background", False):
            return subprocess.Popen(
                argv,
                env=_scrubbed_environ(),
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
                start_new_session=True,
            )
        return subprocess.run(
            argv, env=_scrubbed_environ(), capture_output=True, text=True, **kwargs
        )


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    if not (ROOT / ".venv" / "bin" / "python").exists():
        pytest.fail("no .venv in the repository: run `make setup` first")
    ws = tmp_path_factory.mktemp("hyperkin_ws")
    repo = ws / "src" / "hyperkin_ros"
    for name in _clean_tree_files():
        (repo / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, repo / name, follow_symlinks=False)
    (repo / ".venv").symlink_to(ROOT / ".venv")  # where `make setup` leaves it in a clone

    block = _pypi_block()
    steps = [c for c in block[1:] if not c.startswith("install/")]  # all but the node
    script = "; ".join(["set -e"] + [s.replace("~/ws", str(ws)) for s in steps])
    env_line = block[0].replace("~/ws", str(ws))
    started = time.monotonic()
    done = subprocess.run(
        ["bash", "-c", f'{env_line} bash -c "$1"', "bash", script],
        env=_scrubbed_environ(),
        capture_output=True,
        text=True,
        timeout=BUILD_TIMEOUT,
    )
    output = done.stdout + done.stderr
    assert done.returncode == 0, (
        f"the README workspace build failed (exit {done.returncode}) "
        f"after {time.monotonic() - started:.0f} s:\n{output[-4000:]}"
    )
    return Workspace(ws, output)


def test_colcon_builds_both_packages(workspace):
    assert re.search(r"Summary: 2 packages finished", workspace.colcon_output), (
        workspace.colcon_output[-2000:]
    )
    install = workspace.ws / "install"
    assert (install / "hyperkin_msgs" / "share" / "hyperkin_msgs" / "package.xml").is_file()
    assert (install / "hyperkin_ros" / "share" / "hyperkin_ros" / "package.xml").is_file()


def test_colcon_installs_the_launch_file_and_the_config(workspace):
    share = workspace.ws / "install" / "hyperkin_ros" / "share" / "hyperkin_ros"
    assert (share / "launch" / "hyperkin.launch.py").is_file()
    assert (share / "config" / "hyperkin.yaml").is_file()
    assert (share / "config" / "urdf" / "iiwa7.urdf").is_file()


def test_base_paths_are_needed_colcon_alone_in_src_misses_hyperkin_msgs(workspace):
    listed = workspace.bash(
        "colcon list --names-only --base-paths src; echo ---; "
        "colcon list --names-only --base-paths src "
        "src/hyperkin_ros/hyperkin_msgs",
        timeout=120,
    )
    assert listed.returncode == 0, listed.stdout + listed.stderr
    src_only, both = listed.stdout.split("---")
    assert src_only.split() == ["hyperkin_ros"], listed.stdout
    assert sorted(both.split()) == ["hyperkin_msgs", "hyperkin_ros"], listed.stdout


def test_rosdep_from_paths_finds_both_packages(workspace):
    # rosdep finds the packages of --from-paths with catkin_pkg, which (like colcon) stops
    # at a package directory
    from catkin_pkg.packages import find_packages

    paths = _option_values(_one(_ros_install_block(), "rosdep install"), "--from-paths")
    found = {pkg.name for p in paths for pkg in find_packages(str(workspace.ws / p)).values()}
    assert found == {"hyperkin_ros", "hyperkin_msgs"}, (paths, found)
    only_src = {pkg.name for pkg in find_packages(str(workspace.ws / "src")).values()}
    assert only_src == {"hyperkin_ros"}, only_src


def test_hyperkin_msgs_and_hyperkin_ros_import_from_the_workspace(workspace):
    probe = workspace.bash(
        'python -c "import hyperkin_msgs.msg, hyperkin_ros; '
        "from hyperkin_msgs.msg import JointJet; JointJet(); "
        'print(hyperkin_msgs.msg.__file__); print(hyperkin_ros.__file__)"',
        timeout=120,
    )
    assert probe.returncode == 0, probe.stdout + probe.stderr
    msgs_file, ros_file = [Path(line) for line in probe.stdout.split()[-2:]]
    assert msgs_file.is_relative_to(workspace.ws / "install" / "hyperkin_msgs"), msgs_file
    assert ros_file.resolve().is_relative_to(workspace.ws), ros_file


def test_hyperkin_node_starts_logs_ready_and_exits_0_on_sigint(workspace):
    node = workspace.ws / "install" / "hyperkin_ros" / "lib" / "hyperkin_ros" / "hyperkin_node"
    assert node.is_file() and os.access(node, os.X_OK), node
    urdf = (
        workspace.ws
        / "install"
        / "hyperkin_ros"
        / "share"
        / "hyperkin_ros"
        / "config"
        / "urdf"
        / "iiwa7.urdf"
    )
    proc = workspace.bash(
        f"exec {workspace.node} --ros-args -p urdf_path:={urdf}", background=True
    )
    lines: list[str] = []
    ready = threading.Event()

    def read():
        for line in proc.stdout:
            lines.append(line)
            if "] ready:" in line or "]: ready" in line:
                ready.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + READY_TIMEOUT
        while not ready.is_set() and proc.poll() is None and time.monotonic() < deadline:
            ready.wait(0.2)
        assert ready.is_set(), (
            f'hyperkin_node did not log "ready" (exit {proc.poll()}):\n' + "".join(lines)[-3000:]
        )
        assert str(urdf) in "".join(lines), "".join(lines)[-3000:]
        os.killpg(proc.pid, signal.SIGINT)
        code = proc.wait(timeout=30)
        assert code == 0, f"hyperkin_node exited {code} on SIGINT:\n" + "".join(lines)[-3000:]
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        reader.join(timeout=5)
