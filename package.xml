<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>hyperkin_ros</name>
  <version>0.1.0</version>
  <description>Per-link velocity, acceleration and jerk fields of robot arms from a URDF and a joint-space jet, with a numpy multidual product-of-exponentials core; CLI, ROS 2 node and jerk-bound monitor.</description>
  <maintainer email="maintainers@hyperkin-ros.example.com">hyperkin_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- Every key below is checked against the imports of hyperkin_ros/ and test/ by
       test/test_package_deps.py (its module to rosdep key table says which module
       each key is for). Keys ending in -pip are rosdep pip keys (no Debian/Ubuntu
       package); see README.md, "Building in your own ROS 2 Jazzy workspace". -->

  <!-- ROS 2 packages -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>hyperkin_msgs</exec_depend>
  <!-- launch/hyperkin.launch.py -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <!-- Python libraries -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-lxml</exec_depend>
  <exec_depend>python3-yourdfpy-pip</exec_depend>
  <exec_depend>python3-trimesh-pip</exec_depend>
  <!-- optional: mesh support functions (geometry), compiled kernels (numba) -->
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <!-- hyperkin symbolic, hyperkin analyze and the demo's plots -->
  <exec_depend>python3-sympy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- bags: rosbags; MCAP (mcap-ros2-support pip-installs mcap, which brings
       zstandard and lz4 for compressed chunks) -->
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>mcap-ros2-support</exec_depend>
  <!-- hyperkin fleet (the setup.py extra "fleet"): Dask's distributed scheduler, and pyarrow for
       the Parquet summary; rosdistro has no key for either (README: skip-keys) -->
  <exec_depend>python3-dask</exec_depend>
  <exec_depend>python3-pyarrow-pip</exec_depend>
  <!-- the HTML report of hyperkin analyze and fleet embeds plotly.js; rosdistro has
       no key (README: skip-keys) -->
  <exec_depend>python3-plotly</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <!-- test/test_workspace.py builds a colcon workspace and reads it as rosdep does -->
  <test_depend>python3-colcon-common-extensions</test_depend>
  <test_depend>python3-catkin-pkg</test_depend>
  <!-- test/test_report.py drives Debian's chromium with playwright (never a downloaded browser);
       rosdistro has no key (README: skip-keys) -->
  <test_depend>python3-playwright-pip</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
