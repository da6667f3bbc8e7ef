<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>hyperkin_ros</name>
  <version>0.1.0</version>
  <description>Per-link velocity, acceleration and jerk fields of robot arms from a URDF and a joint-space jet, with a numpy multidual product-of-exponentials core; CLI, ROS 2 node and jerk-bound monitor.</description>
  <maintainer email="maintainers@hyperkin-ros.example.com">hyperkin_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>hyperkin_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <!-- yourdfpy has no Debian/Ubuntu package; the rosdep pip-key convention is
       python3-<name>-pip. If your rosdep database does not define it, run
       skip this key in rosdep and install yourdfpy==0.0.60 with pip
       (see README.md). -->
  <exec_depend>python3-yourdfpy-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
