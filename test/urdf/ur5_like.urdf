<?xml version="1.0"?>
<!-- A UR5-like arm (the UR5's published joint origins and axes) whose meshes are package://
     URIs of a package that is not installed, as a robot_state_publisher stack publishes them:
     the node bounds those links with its fallback capsules.  tool0 has no geometry. -->
<robot name="ur5_like">
  <link name="base_link">
    <visual><geometry><mesh filename="package://ur_description/meshes/ur5/visual/base.dae"/></geometry></visual>
    <collision><geometry><mesh filename="package://ur_description/meshes/ur5/collision/base.stl"/></geometry></collision>
  </link>
  <link name="shoulder_link">
    <collision><geometry><mesh filename="package://ur_description/meshes/ur5/collision/shoulder.stl"/></geometry></collision>
  </link>
  <link name="upper_arm_link">
    <collision><geometry><mesh filename="package://ur_description/meshes/ur5/collision/upperarm.stl"/></geometry></collision>
  </link>
  <link name="forearm_link">
    <collision><geometry><mesh filename="package://ur_description/meshes/ur5/collision/forearm.stl"/></geometry></collision>
  </link>
  <link name="wrist_1_link">
    <collision><geometry><mesh filename="package://ur_description/meshes/ur5/collision/wrist1.stl"/></geometry></collision>
  </link>
  <link name="wrist_2_link">
    <collision><geometry><mesh filename="package://ur_description/meshes/ur5/collision/wrist2.stl"/></geometry></collision>
  </link>
  <link name="wrist_3_link">
    <collision><geometry><cylinder radius="0.0375" length="0.0345"/></geometry></collision>
  </link>
  <link name="tool0"/>
  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base_link"/><child link="shoulder_link"/>
    <origin xyz="0 0 0.089159" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.2832" upper="6.2832" effort="150" velocity="3.15"/>
  </joint>
  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_link"/><child link="upper_arm_link"/>
    <origin xyz="0 0.13585 0" rpy="0 1.570796325 0"/><axis xyz="0 1 0"/>
    <limit lower="-6.2832" upper="6.2832" effort="150" velocity="3.15"/>
  </joint>
  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm_link"/><child link="forearm_link"/>
    <origin xyz="0 -0.1197 0.425" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3.1416" upper="3.1416" effort="150" velocity="3.15"/>
  </joint>
  <joint name="wrist_1_joint" type="revolute">
    <parent link="forearm_link"/><child link="wrist_1_link"/>
    <origin xyz="0 0 0.39225" rpy="0 1.570796325 0"/><axis xyz="0 1 0"/>
    <limit lower="-6.2832" upper="6.2832" effort="28" velocity="3.2"/>
  </joint>
  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link"/><child link="wrist_2_link"/>
    <origin xyz="0 0.093 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.2832" upper="6.2832" effort="28" velocity="3.2"/>
  </joint>
  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link"/><child link="wrist_3_link"/>
    <origin xyz="0 0 0.09465" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-6.2832" upper="6.2832" effort="28" velocity="3.2"/>
  </joint>
  <joint name="ee_fixed_joint" type="fixed">
    <parent link="wrist_3_link"/><child link="tool0"/>
    <origin xyz="0 0.0823 0" rpy="0 0 1.570796325"/>
  </joint>
</robot>
