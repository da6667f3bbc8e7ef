"""Start the hyperkin node (package hyperkin_ros, executable hyperkin_node) on a ROS 2 install.

    ros2 launch hyperkin_ros hyperkin.launch.py
    ros2 launch hyperkin_ros hyperkin.launch.py urdf_path:=/path/robot.urdf namespace:=arm
    ros2 launch hyperkin_ros hyperkin.launch.py params_file:=/path/params.yaml use_sim_time:=true

It runs the same executable as ``ros2 run hyperkin_ros hyperkin_node --ros-args
--params-file <params_file> [-p urdf_path:=...] -p use_sim_time:=...``, with the node's own name
(``hyperkin``).  Arguments:

- ``urdf_path``: URDF file of the robot; empty (the default) keeps the params file's
  ``urdf_path`` (whose default, with ``robot_description`` also empty, is to follow the
  ``robot_description`` topic, as robot_state_publisher publishes it; ``use_bundled_model:
  true`` in the params file for the bundled iiwa 7).
- ``params_file``: the node's parameters; default the installed
  ``share/hyperkin_ros/config/hyperkin.yaml`` (the node's defaults).
- ``namespace``: ROS namespace of the node (its topics move with it).  A params file keyed
  ``hyperkin:`` matches only the node without a namespace; key yours ``/**:`` or
  ``/<namespace>/hyperkin:`` to use it with one.
- ``use_sim_time``: take the time from ``/clock``.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare


def _hyperkin_node(context):
    """The node action, with ``urdf_path`` passed only when it is given."""
    overrides = {
        "use_sim_time": LaunchConfiguration("use_sim_time").perform(context).strip().lower()
        in ("true", "1", "yes", "on"),
    }
    urdf_path = LaunchConfiguration("urdf_path").perform(context)
    if urdf_path:
        overrides["urdf_path"] = urdf_path
    return [
        Node(
            package="hyperkin_ros",
            executable="hyperkin_node",
            namespace=LaunchConfiguration("namespace"),
            parameters=[LaunchConfiguration("params_file"), overrides],
            output="screen",
            emulate_tty=True,
        )
    ]


def generate_launch_description():
    return LaunchDescription(
        [
            DeclareLaunchArgument(
                "urdf_path",
                default_value="",
                description="URDF file of the robot; empty keeps the params file value",
            ),
            DeclareLaunchArgument(
                "params_file",
                default_value=PathJoinSubstitution(
                    [FindPackageShare("hyperkin_ros"), "config", "hyperkin.yaml"]
                ),
                description="YAML file with the node parameters",
            ),
            DeclareLaunchArgument(
                "namespace", default_value="", description="ROS namespace of the node"
            ),
            DeclareLaunchArgument(
                "use_sim_time",
                default_value="false",
                description="use the /clock topic as the time source (true/false)",
            ),
            OpaqueFunction(function=_hyperkin_node),
        ]
    )
