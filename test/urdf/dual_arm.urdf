<?xml version="1.0"?>
<!-- Dual-arm test robot (tree): base_link -waist(revolute z)-> torso, and two
     3-dof arms on the torso.  Links and joints are deliberately declared out of
     tree order (left/right interleaved, root not declared first) so that the
     root must be found from the tree and joint order = document order. -->
<robot name="dual_arm">
  <link name="torso"/>
  <link name="left_upper"/>
  <link name="right_upper"/>
  <link name="base_link"/>
  <link name="left_shoulder"/>
  <link name="right_shoulder"/>
  <link name="left_forearm"/>
  <link name="right_forearm"/>
  <link name="left_tool"/>
  <link name="right_tool"/>
  <joint name="left_shoulder_pan" type="revolute">
    <parent link="torso"/>
    <child link="left_shoulder"/>
    <origin xyz="0 0.22 0.45" rpy="-0.3 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0" upper="3.0" velocity="2.0" effort="50"/>
  </joint>
  <joint name="waist" type="revolute">
    <parent link="base_link"/>
    <child link="torso"/>
    <origin xyz="0 0 0.8" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0" upper="2.0" velocity="1.5" effort="200"/>
  </joint>
  <joint name="right_shoulder_pan" type="revolute">
    <parent link="torso"/>
    <child link="right_shoulder"/>
    <origin xyz="0 -0.22 0.45" rpy="0.3 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0" upper="3.0" velocity="2.0" effort="50"/>
  </joint>
  <joint name="left_shoulder_lift" type="revolute">
    <parent link="left_shoulder"/>
    <child link="left_upper"/>
    <origin xyz="0 0.05 0.1" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" velocity="2.0" effort="50"/>
  </joint>
  <joint name="right_shoulder_lift" type="revolute">
    <parent link="right_shoulder"/>
    <child link="right_upper"/>
    <origin xyz="0 -0.05 0.1" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" velocity="2.0" effort="50"/>
  </joint>
  <joint name="left_elbow" type="revolute">
    <parent link="left_upper"/>
    <child link="left_forearm"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.5" upper="2.5" velocity="2.5" effort="30"/>
  </joint>
  <joint name="right_elbow" type="revolute">
    <parent link="right_upper"/>
    <child link="right_forearm"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.5" upper="2.5" velocity="2.5" effort="30"/>
  </joint>
  <joint name="left_tool_joint" type="fixed">
    <parent link="left_forearm"/>
    <child link="left_tool"/>
    <origin xyz="0.25 0 0" rpy="0 1.5707963267948966 0"/>
  </joint>
  <joint name="right_tool_joint" type="fixed">
    <parent link="right_forearm"/>
    <child link="right_tool"/>
    <origin xyz="0.25 0 0" rpy="0 1.5707963267948966 0"/>
  </joint>
</robot>
