<?xml version="1.0"?>
<!-- 3-dof test arm whose links carry box, cylinder, sphere and mesh collision
     elements (several per link, each with its own origin).  The mesh is
     test/urdf/meshes/wedge.stl (ASCII STL, metres, 6 vertices), referenced by a
     path relative to this file (so every loader that reads this file, the node's
     urdf_path included, finds it without a package resolver) with a scale. -->
<robot name="primitives">
  <link name="base">
    <collision>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <geometry><box size="0.3 0.2 0.05"/></geometry>
    </collision>
    <collision>
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.1"/></geometry>
    </collision>
  </link>
  <link name="link1">
    <visual>
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.2"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.2"/></geometry>
    </collision>
    <collision>
      <origin xyz="0 0 0.2" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.055" length="0.12"/></geometry>
    </collision>
    <collision>
      <origin xyz="0.04 0 0.05" rpy="0 0 0.4"/>
      <geometry><box size="0.04 0.06 0.08"/></geometry>
    </collision>
  </link>
  <link name="link2">
    <collision>
      <origin xyz="0.2 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.04" length="0.4"/></geometry>
    </collision>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.06"/></geometry>
    </collision>
    <collision>
      <origin xyz="0.4 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.05"/></geometry>
    </collision>
  </link>
  <link name="link3">
    <collision>
      <origin xyz="0.12 0 0" rpy="0.2 -0.1 0.3"/>
      <geometry><box size="0.24 0.05 0.05"/></geometry>
    </collision>
    <collision>
      <origin xyz="0.24 0 0" rpy="0 0 1.5707963267948966"/>
      <geometry><mesh filename="meshes/wedge.stl" scale="0.5 0.5 0.5"/></geometry>
    </collision>
    <collision>
      <origin xyz="0.26 0 0.02" rpy="0 0 0"/>
      <geometry><sphere radius="0.02"/></geometry>
    </collision>
  </link>
  <link name="tool"/>
  <joint name="joint1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0.15" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.0" upper="3.0" velocity="2.0" effort="40"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" velocity="2.0" effort="40"/>
  </joint>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.4 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.5" upper="2.5" velocity="2.5" effort="20"/>
  </joint>
  <joint name="tool_joint" type="fixed">
    <parent link="link3"/>
    <child link="tool"/>
    <origin xyz="0.28 0 0" rpy="0 0 0"/>
  </joint>
</robot>
