<?xml version="1.0"?>
<!-- Test robot for hyperkin_ros.bounds (owned by test/test_bounds.py):
     * base: no geometry, one child            -> fallback capsule to the joint origin
     * arm:  boxes and the wedge mesh only     -> exact bounds (vertices)
     * shell: visual elements only             -> visual fallback
     * tip:  no geometry, no children          -> no_geometry
     The mesh is test/urdf/meshes/wedge.stl through package "hyperkin_test". -->
<robot name="bounds_cases">
  <link name="base"/>
  <link name="arm">
    <collision>
      <origin xyz="0.1 0.01 0.02" rpy="0.3 -0.2 0.5"/>
      <geometry><box size="0.25 0.06 0.04"/></geometry>
    </collision>
    <collision>
      <origin xyz="0.25 -0.02 0.0" rpy="0.1 0.4 -0.7"/>
      <geometry><mesh filename="package://hyperkin_test/meshes/wedge.stl" scale="1.5 0.8 1.2"/></geometry>
    </collision>
    <collision>
      <geometry><box size="0.05 0.05 0.05"/></geometry>
    </collision>
  </link>
  <link name="shell">
    <visual>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.03" length="0.1"/></geometry>
    </visual>
    <visual>
      <origin xyz="0 0 0.12" rpy="0 0 0"/>
      <geometry><sphere radius="0.035"/></geometry>
    </visual>
  </link>
  <link name="tip"/>
  <joint name="j1" type="revolute">
    <parent link="base"/>
    <child link="arm"/>
    <origin xyz="0.02 0 0.3" rpy="0 0 0"/>
    <axis xyz="0 0.6 0.8"/>
    <limit lower="-3" upper="3" velocity="2" effort="10"/>
  </joint>
  <joint name="j2" type="prismatic">
    <parent link="arm"/>
    <child link="shell"/>
    <origin xyz="0.35 0 0" rpy="0 0.5 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-0.1" upper="0.1" velocity="0.5" effort="10"/>
  </joint>
  <joint name="j3" type="continuous">
    <parent link="shell"/>
    <child link="tip"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
  </joint>
</robot>
