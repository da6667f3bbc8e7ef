"""launch/hyperkin.launch.py, checked without ROS's launch packages (they are not on PyPI).

Statically (ast): it parses, imports only names that exist in ROS 2 Jazzy's launch (3.4) and
launch_ros (0.26) (JAZZY_NAMES below, from their jazzy branches' ``__all__``), starts the
executable and package that setup.py installs (its entry_points), declares the arguments
urdf_path, params_file, namespace and use_sim_time -- each one a node parameter of
config/hyperkin.yaml, ROS's use_sim_time, or launch-only (params_file, namespace) -- uses
no undeclared LaunchConfiguration, and defaults params_file to the config/hyperkin.yaml that
setup.py installs.  Then it runs generate_launch_description() and the node function
against recording stand-ins for those names, to check which parameters reach the node.
"""

from __future__ import annotations

import ast
import glob
import sys
import types
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
LAUNCH_FILE = ROOT / "launch" / "hyperkin.launch.py"
REQUIRED_ARGUMENTS = {"urdf_path", "params_file", "namespace", "use_sim_time"}
LAUNCH_ONLY_ARGUMENTS = {"params_file", "namespace"}
ROS_PARAMETERS = {"use_sim_time"}  # declared by every rclpy node

# Public names of ROS 2 Jazzy's launch 3.4 and launch_ros 0.26 (jazzy branches of
# ros2/launch and ros2/launch_ros), and of ament_index_python.packages.
JAZZY_NAMES = {
    "launch": {
        "actions",
        "conditions",
        "descriptions",
        "events",
        "frontend",
        "logging",
        "substitutions",
        "Action",
        "Condition",
        "Event",
        "EventHandler",
        "InvalidLaunchFileError",
        "LaunchContext",
        "LaunchDescription",
        "LaunchDescriptionEntity",
        "LaunchDescriptionSource",
        "LaunchIntrospector",
        "LaunchService",
        "SomeEntitiesType",
        "SomeSubstitutionsType",
        "Substitution",
    },
    "launch.actions": {
        "AppendEnvironmentVariable",
        "DeclareLaunchArgument",
        "EmitEvent",
        "ExecuteLocal",
        "ExecuteProcess",
        "GroupAction",
        "IncludeLaunchDescription",
        "LogInfo",
        "OpaqueCoroutine",
        "OpaqueFunction",
        "PopEnvironment",
        "PopLaunchConfigurations",
        "PushEnvironment",
        "PushLaunchConfigurations",
        "ResetEnvironment",
        "ResetLaunchConfigurations",
        "RegisterEventHandler",
        "SetEnvironmentVariable",
        "SetLaunchConfiguration",
        "Shutdown",
        "TimerAction",
        "UnregisterEventHandler",
        "UnsetEnvironmentVariable",
        "UnsetLaunchConfiguration",
    },
    "launch.substitutions": {
        "AllSubstitution",
        "AndSubstitution",
        "AnySubstitution",
        "AnonName",
        "Command",
        "EqualsSubstitution",
        "EnvironmentVariable",
        "FileContent",
        "FindExecutable",
        "IfElseSubstitution",
        "LaunchConfiguration",
        "LaunchLogDir",
        "LocalSubstitution",
        "NotSubstitution",
        "NotEqualsSubstitution",
        "OrSubstitution",
        "PathJoinSubstitution",
        "PythonExpression",
        "SubstitutionFailure",
        "TextSubstitution",
        "ThisLaunchFile",
        "ThisLaunchFileDir",
    },
    "launch.conditions": {
        "evaluate_condition_expression",
        "IfCondition",
        "InvalidConditionExpressionError",
        "LaunchConfigurationEquals",
        "LaunchConfigurationNotEquals",
        "UnlessCondition",
    },
    "launch_ros": {
        "actions",
        "descriptions",
        "event_handlers",
        "events",
        "ros_adapters",
        "substitutions",
    },
    "launch_ros.actions": {
        "ComposableNodeContainer",
        "LifecycleNode",
        "LifecycleTransition",
        "LoadComposableNodes",
        "Node",
        "PushROSNamespace",
        "PushRosNamespace",
        "ROSTimer",
        "RosTimer",
        "SetParameter",
        "SetParametersFromFile",
        "SetRemap",
        "SetROSLogDir",
        "SetUseSimTime",
    },
    "launch_ros.substitutions": {
        "ExecutableInPackage",
        "FindPackage",
        "FindPackagePrefix",
        "FindPackageShare",
        "Parameter",
    },
    "launch_ros.descriptions": {"ComposableNode", "Parameter", "ParameterFile", "ParameterValue"},
    "launch_ros.parameter_descriptions": {"Parameter", "ParameterFile", "ParameterValue"},
    "ament_index_python.packages": {
        "get_package_prefix",
        "get_package_share_directory",
        "get_package_share_path",
        "get_packages_with_prefixes",
        "PackageNotFoundError",
    },
}


def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(encoding="utf-8"), filename=str(path))


def _calls(tree: ast.AST, name: str) -> list[ast.Call]:
    return [
        n
        for n in ast.walk(tree)
        if isinstance(n, ast.Call) and getattr(n.func, "id", getattr(n.func, "attr", None)) == name
    ]


def _first_string(call: ast.Call) -> str:
    assert (
        call.args
        and isinstance(call.args[0], ast.Constant)
        and isinstance(call.args[0].value, str)
    ), ast.unparse(call)
    return call.args[0].value


def _keyword(call: ast.Call, name: str) -> ast.expr | None:
    return next((kw.value for kw in call.keywords if kw.arg == name), None)


# --- setup.py -----------------------------------------------------------------------------


def _setup_py():
    """(package name, console script names, {data_files destination: [glob patterns]})."""
    tree = _tree(ROOT / "setup.py")
    constants = {
        t.id: node.value.value
        for node in tree.body
        if isinstance(node, ast.Assign) and isinstance(node.value, ast.Constant)
        for t in node.targets
        if isinstance(t, ast.Name)
    }

    def value(expr):
        if isinstance(expr, ast.Constant):
            return expr.value
        if isinstance(expr, ast.Name):
            return constants[expr.id]
        if isinstance(expr, ast.BinOp) and isinstance(expr.op, ast.Add):
            return value(expr.left) + value(expr.right)
        raise AssertionError(f"setup.py: cannot evaluate {ast.unparse(expr)}")

    (setup,) = _calls(tree, "setup")
    scripts = []
    entry_points = _keyword(setup, "entry_points")
    for key, val in zip(entry_points.keys, entry_points.values):
        if value(key) == "console_scripts":
            scripts = [value(item).split("=")[0].strip() for item in val.elts]
    data_files = {}
    for entry in _keyword(setup, "data_files").elts:
        destination, sources = entry.elts
        data_files[value(destination)] = [value(c.args[0]) for c in _calls(sources, "glob")]
    return value(_keyword(setup, "name")), scripts, data_files


def _node_parameters() -> set[str]:
    """Parameter names of config/hyperkin.yaml (nested ones dotted, as ROS names them)."""
    document = yaml.safe_load((ROOT / "config" / "hyperkin.yaml").read_text(encoding="utf-8"))
    (node_parameters,) = [v["ros__parameters"] for v in document.values()]
    names = set()

    def walk(prefix, mapping):
        for key, val in mapping.items():
            names.add(prefix + key)
            if isinstance(val, dict):
                walk(prefix + key + ".", val)

    walk("", node_parameters)
    return names


# --- static checks ------------------------------------------------------------------------


def test_launch_file_imports_only_names_jazzy_has():
    tree = _tree(LAUNCH_FILE)
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            assert node.level == 0 and node.module, ast.unparse(node)
            if node.module.split(".")[0] in sys.stdlib_module_names:
                continue
            assert node.module in JAZZY_NAMES, f"{node.module} is not a known Jazzy module"
            unknown = {a.name for a in node.names} - JAZZY_NAMES[node.module]
            assert not unknown, f"{node.module} has no {sorted(unknown)} in ROS 2 Jazzy"
        elif isinstance(node, ast.Import):
            for alias in node.names:
                assert (
                    alias.name.split(".")[0] in sys.stdlib_module_names
                    or alias.name in JAZZY_NAMES
                ), f"import {alias.name}: not a known Jazzy module"
    assert any(
        isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description"
        for n in tree.body
    ), "no module-level generate_launch_description()"


def test_launch_file_starts_the_executable_and_package_setup_py_installs():
    package, scripts, _ = _setup_py()
    (node,) = _calls(_tree(LAUNCH_FILE), "Node")
    assert ast.literal_eval(_keyword(node, "package")) == package == "hyperkin_ros"
    executable = ast.literal_eval(_keyword(node, "executable"))
    # README: `ros2 run hyperkin_ros hyperkin_node`
    assert executable == "hyperkin_node" and executable in scripts, (executable, scripts)
    assert _keyword(node, "parameters") is not None, "the node gets no parameters"


def test_launch_arguments_are_node_parameters_or_launch_only():
    tree = _tree(LAUNCH_FILE)
    declared = [_first_string(c) for c in _calls(tree, "DeclareLaunchArgument")]
    assert len(declared) == len(set(declared)), declared
    assert set(declared) >= REQUIRED_ARGUMENTS, sorted(REQUIRED_ARGUMENTS - set(declared))
    known = _node_parameters() | ROS_PARAMETERS | LAUNCH_ONLY_ARGUMENTS
    assert "urdf_path" in _node_parameters()
    assert set(declared) <= known, f"not node parameters: {sorted(set(declared) - known)}"
    used = {_first_string(c) for c in _calls(tree, "LaunchConfiguration")}
    assert used <= set(declared), f"undeclared LaunchConfiguration {sorted(used - set(declared))}"


def test_params_file_defaults_to_the_installed_config_and_setup_py_installs_the_launch_file():
    package, _, data_files = _setup_py()
    (params,) = [
        c
        for c in _calls(_tree(LAUNCH_FILE), "DeclareLaunchArgument")
        if _first_string(c) == "params_file"
    ]
    default = _keyword(params, "default_value")
    (join,) = _calls(default, "PathJoinSubstitution")
    share, *parts = join.args[0].elts
    assert ast.unparse(share) == f"FindPackageShare('{package}')", ast.unparse(share)
    assert [ast.literal_eval(p) for p in parts] == ["config", "hyperkin.yaml"]
    installed_configs = [
        Path(f).name
        for pattern in data_files[f"share/{package}/config"]
        for f in glob.glob(str(ROOT / pattern))
    ]
    assert "hyperkin.yaml" in installed_configs, data_files
    installed_launch = [
        Path(f)
        for pattern in data_files[f"share/{package}/launch"]
        for f in glob.glob(str(ROOT / pattern))
    ]
    assert LAUNCH_FILE in installed_launch, data_files


# --- run it against recording stand-ins ---------------------------------------------------


class _Recorded:
    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


class _LaunchConfiguration(_Recorded):
    def perform(self, context):
        return context[self.args[0]]


@pytest.fixture
def launch_module(monkeypatch):
    """The launch file executed with stand-ins (recording classes) for every Jazzy name."""
    for module_name, names in JAZZY_NAMES.items():
        module = types.ModuleType(module_name)
        for name in names:
            setattr(module, name, type(name, (_Recorded,), {}))
        monkeypatch.setitem(sys.modules, module_name, module)
    sys.modules["launch.substitutions"].LaunchConfiguration = _LaunchConfiguration
    namespace = {"__name__": "hyperkin_launch", "__file__": str(LAUNCH_FILE)}
    exec(compile(LAUNCH_FILE.read_text(encoding="utf-8"), str(LAUNCH_FILE), "exec"), namespace)
    return namespace


def _node_for(launch_module, **arguments):
    description = launch_module["generate_launch_description"]()
    (entities,) = description.args
    defaults = {
        e.args[0]: e.kwargs.get("default_value")
        for e in entities
        if type(e).__name__ == "DeclareLaunchArgument"
    }
    assert set(defaults) == REQUIRED_ARGUMENTS
    assert defaults["urdf_path"] == "" and defaults["use_sim_time"] == "false"
    context = {**{k: v for k, v in defaults.items() if isinstance(v, str)}, **arguments}
    (opaque,) = [e for e in entities if type(e).__name__ == "OpaqueFunction"]
    (node,) = opaque.kwargs["function"](context)
    assert type(node).__name__ == "Node"
    return node


def test_the_node_gets_the_params_file_then_use_sim_time_and_urdf_path_only_when_given(
    launch_module,
):
    node = _node_for(launch_module, params_file="/p.yaml")
    params_file, overrides = node.kwargs["parameters"]
    assert params_file.args == ("params_file",)
    assert overrides == {"use_sim_time": False}  # the params file's urdf_path stays
    assert node.kwargs["namespace"].args == ("namespace",)
    node = _node_for(
        launch_module, params_file="/p.yaml", urdf_path="/robot.urdf", use_sim_time="True"
    )
    assert node.kwargs["parameters"][1] == {"use_sim_time": True, "urdf_path": "/robot.urdf"}
