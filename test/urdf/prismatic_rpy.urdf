<?xml version="1.0"?>
<!-- 6-dof test arm: prismatic joints, fixed joints in the middle of the chain,
     nontrivial rpy origins, non-unit and non-axis-aligned axes (parsers must
     normalise them), a continuous joint and a joint without <axis> (default 1 0 0). -->
<robot name="prismatic_rpy">
  <link name="base"/>
  <link name="l1"/>
  <link name="l2"/>
  <link name="l2_fixed"/>
  <link name="l3"/>
  <link name="l4"/>
  <link name="l4_fixed"/>
  <link name="l4_fixed2"/>
  <link name="l5"/>
  <link name="l6"/>
  <link name="tool"/>
  <joint name="j1_rev" type="revolute">
    <parent link="base"/>
    <child link="l1"/>
    <origin xyz="0.05 0 0.2" rpy="0.1 -0.2 0.3"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" velocity="2.0" effort="50"/>
  </joint>
  <joint name="j2_prism" type="prismatic">
    <parent link="l1"/>
    <child link="l2"/>
    <origin xyz="0.1 0.02 0.3" rpy="0.5 0.2 -0.4"/>
    <axis xyz="0 0.6 0.8"/>
    <limit lower="-0.2" upper="0.4" velocity="0.5" effort="100"/>
  </joint>
  <joint name="f1_fixed" type="fixed">
    <parent link="l2"/>
    <child link="l2_fixed"/>
    <origin xyz="0.03 -0.04 0.12" rpy="0.3 0.4 0.5"/>
  </joint>
  <joint name="j3_cont" type="continuous">
    <parent link="l2_fixed"/>
    <child link="l3"/>
    <origin xyz="0 0.15 0" rpy="-1.2 0 0.7"/>
    <axis xyz="1 1 0"/>
    <limit velocity="3.0" effort="20"/>
  </joint>
  <joint name="j4_rev" type="revolute">
    <parent link="l3"/>
    <child link="l4"/>
    <origin xyz="0.25 0 -0.05" rpy="0 1.1 0"/>
    <axis xyz="0.2 -0.3 0.9"/>
    <limit lower="-1.5" upper="1.8" velocity="2.5" effort="20"/>
  </joint>
  <joint name="f2_fixed" type="fixed">
    <parent link="l4"/>
    <child link="l4_fixed"/>
    <origin xyz="0.1 0.1 0.1" rpy="3.0 -0.5 1.5"/>
  </joint>
  <joint name="f3_fixed" type="fixed">
    <parent link="l4_fixed"/>
    <child link="l4_fixed2"/>
    <origin xyz="-0.02 0 0.07" rpy="0 0 -2.2"/>
  </joint>
  <joint name="j5_prism" type="prismatic">
    <parent link="l4_fixed2"/>
    <child link="l5"/>
    <origin xyz="0 0 0.05" rpy="0.2 0.2 0.2"/>
    <axis xyz="2 0 0"/>
    <limit lower="0" upper="0.3" velocity="0.4" effort="80"/>
  </joint>
  <joint name="j6_noaxis" type="revolute">
    <parent link="l5"/>
    <child link="l6"/>
    <origin xyz="0.12 -0.03 0.02" rpy="-0.6 0.9 2.4"/>
    <limit lower="-3.0" upper="3.0" velocity="3.0" effort="10"/>
  </joint>
  <joint name="tool_fixed" type="fixed">
    <parent link="l6"/>
    <child link="tool"/>
    <origin xyz="0.02 0.03 0.15" rpy="1.0 -1.0 0.5"/>
  </joint>
</robot>
