<?xml version="1.0"?>
<!--
  KUKA LBR iiwa 7 R800 (7-dof), hand-written for hyperkin_ros.

  Kinematics: taken from the manufacturer's published kinematic figures for the
  LBR iiwa 7 R800 (KUKA "LBR iiwa" specification / data sheet):
    * axis 1 is the base z axis; axis 2 is 0.340 m above the mounting flange,
    * axis 2 -> axis 4 = 0.400 m, axis 4 -> axis 6 = 0.400 m,
    * axis 6 -> tool flange = 0.126 m (flange at z = 1.266 m at home).
  The joint-1/3/5/7 frame heights are placed as in the common iiwa7 description
  (joint 1 at 0.150 m, joint 3 at 0.530 m, joint 5 at 0.930 m, joint 7 at 1.221 m);
  they lie on the column and do not change the kinematics.  At home every link
  frame is parallel to the base frame; the axes alternate z, y, z, -y, z, y, z.
  Joint limits (deg): +-170, +-120, +-170, +-120, +-170, +-120, +-175.
  Velocity limits (deg/s, iiwa 7 R800 values, NOT the iiwa 14 ones):
    98, 98, 100, 130, 140, 180, 180.
  Efforts (N m): 176, 176, 110, 110, 110, 40, 40 (iiwa 7 max torques).
  Collision/visual geometry: primitive cylinders/boxes/spheres that roughly
  enclose the real link shells (0.12-0.14 m diameter).  Masses and inertias are
  plausible approximations (solid cylinders), not CAD values.
-->
<robot name="iiwa7">
  <link name="iiwa_link_0">
    <inertial>
      <origin xyz="0 0 0.070" rpy="0 0 0"/>
      <mass value="5.000"/>
      <inertia ixx="0.019500" ixy="0" ixz="0" iyy="0.019500" iyz="0" izz="0.020250"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry>
        <box size="0.24 0.24 0.02"/>
      </geometry>
      <material name="orange"><color rgba="1.0 0.42 0.04 1.0"/></material>
    </visual>
    <visual>
      <origin xyz="0 0 0.085" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.09" length="0.13"/>
      </geometry>
      <material name="orange"><color rgba="1.0 0.42 0.04 1.0"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry>
        <box size="0.24 0.24 0.02"/>
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 0 0.085" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.09" length="0.13"/>
      </geometry>
    </collision>
  </link>
  <link name="iiwa_link_1">
    <inertial>
      <origin xyz="0 0 0.100" rpy="0 0 0"/>
      <mass value="3.400"/>
      <inertia ixx="0.014393" ixy="0" ixz="0" iyy="0.014393" iyz="0" izz="0.008330"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.07" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.07" length="0.14"/>
      </geometry>
      <material name="orange"><color rgba="1.0 0.42 0.04 1.0"/></material>
    </visual>
    <visual>
      <origin xyz="0 0 0.19" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.07" length="0.14"/>
      </geometry>
      <material name="orange"><color rgba="1.0 0.42 0.04 1.0"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0.07" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.07" length="0.14"/>
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 0 0.19" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.07" length="0.14"/>
      </geometry>
    </collision>
  </link>
  <link name="iiwa_link_2">
    <inertial>
      <origin xyz="0 0 0.090" rpy="0 0 0"/>
      <mass value="3.400"/>
      <inertia ixx="0.014393" ixy="0" ixz="0" iyy="0.014393" iyz="0" izz="0.008330"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.07" length="0.14"/>
      </geometry>
      <material name="orange"><color rgba="1.0 0.42 0.04 1.0"/></material>
    </visual>
    <visual>
      <origin xyz="0 0 0.11" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.065" length="0.16"/>
      </geometry>
      <material name="orange"><color rgba="1.0 0.42 0.04 1.0"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.07" length="0.14"/>
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 0 0.11" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.065" length="0.16"/>
      </geometry>
    </collision>
  </link>
  <link name="iiwa_link_3">
    <inertial>
      <origin xyz="0 0 0.110" rpy="0 0 0"/>
      <mass value="2.900"/>
      <inertia ixx="0.013721" ixy="0" ixz="0" iyy="0.013721" iyz="0" izz="0.006126"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.08" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.065" length="0.16"/>
      </geometry>
      <material name="orange"><color rgba="1.0 0.42 0.04 1.0"/></material>
    </visual>
    <visual>
      <origin xyz="0 0 0.21" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.065" length="0.13"/>
      </geometry>
      <material name="orange"><color rgba="1.0 0.42 0.04 1.0"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0.08" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.065" length="0.16"/>
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 0 0.21" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.065" length="0.13"/>
      </geometry>
    </collision>
  </link>
  <link name="iiwa_link_4">
    <inertial>
      <origin xyz="0 0 0.090" rpy="0 0 0"/>
      <mass value="2.700"/>
      <inertia ixx="0.010974" ixy="0" ixz="0" iyy="0.010974" iyz="0" izz="0.005704"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.065" length="0.13"/>
      </geometry>
      <material name="orange"><color rgba="1.0 0.42 0.04 1.0"/></material>
    </visual>
    <visual>
      <origin xyz="0 0 0.115" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.06" length="0.15"/>
      </geometry>
      <material name="orange"><color rgba="1.0 0.42 0.04 1.0"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.065" length="0.13"/>
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 0 0.115" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.06" length="0.15"/>
      </geometry>
    </collision>
  </link>
  <link name="iiwa_link_5">
    <inertial>
      <origin xyz="0 0 0.100" rpy="0 0 0"/>
      <mass value="1.700"/>
      <inertia ixx="0.007777" ixy="0" ixz="0" iyy="0.007777" iyz="0" izz="0.003060"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.08" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.06" length="0.16"/>
      </geometry>
      <material name="orange"><color rgba="1.0 0.42 0.04 1.0"/></material>
    </visual>
    <visual>
      <origin xyz="0 0 0.21" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.06" length="0.12"/>
      </geometry>
      <material name="orange"><color rgba="1.0 0.42 0.04 1.0"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0.08" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.06" length="0.16"/>
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 0 0.21" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.06" length="0.12"/>
      </geometry>
    </collision>
  </link>
  <link name="iiwa_link_6">
    <inertial>
      <origin xyz="0 0 0.020" rpy="0 0 0"/>
      <mass value="1.800"/>
      <inertia ixx="0.003780" ixy="0" ixz="0" iyy="0.003780" iyz="0" izz="0.003240"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.06" length="0.12"/>
      </geometry>
      <material name="orange"><color rgba="1.0 0.42 0.04 1.0"/></material>
    </visual>
    <visual>
      <origin xyz="0 0 0.04" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.055"/>
      </geometry>
      <material name="orange"><color rgba="1.0 0.42 0.04 1.0"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry>
        <cylinder radius="0.06" length="0.12"/>
      </geometry>
    </collision>
    <collision>
      <origin xyz="0 0 0.04" rpy="0 0 0"/>
      <geometry>
        <sphere radius="0.055"/>
      </geometry>
    </collision>
  </link>
  <link name="iiwa_link_7">
    <inertial>
      <origin xyz="0 0 0.020" rpy="0 0 0"/>
      <mass value="0.300"/>
      <inertia ixx="0.000238" ixy="0" ixz="0" iyy="0.000238" iyz="0" izz="0.000375"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.0225" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.05" length="0.045"/>
      </geometry>
      <material name="orange"><color rgba="1.0 0.42 0.04 1.0"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0.0225" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.05" length="0.045"/>
      </geometry>
    </collision>
  </link>
  <link name="iiwa_link_ee">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1e-6" ixy="0" ixz="0" iyy="1e-6" iyz="0" izz="1e-6"/>
    </inertial>
  </link>
  <joint name="iiwa_joint_1" type="revolute">
    <parent link="iiwa_link_0"/>
    <child link="iiwa_link_1"/>
    <origin xyz="0 0 0.150" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.967060" upper="2.967060" velocity="1.710423" effort="176"/>
  </joint>
  <joint name="iiwa_joint_2" type="revolute">
    <parent link="iiwa_link_1"/>
    <child link="iiwa_link_2"/>
    <origin xyz="0 0 0.190" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.094395" upper="2.094395" velocity="1.710423" effort="176"/>
  </joint>
  <joint name="iiwa_joint_3" type="revolute">
    <parent link="iiwa_link_2"/>
    <child link="iiwa_link_3"/>
    <origin xyz="0 0 0.190" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.967060" upper="2.967060" velocity="1.745329" effort="110"/>
  </joint>
  <joint name="iiwa_joint_4" type="revolute">
    <parent link="iiwa_link_3"/>
    <child link="iiwa_link_4"/>
    <origin xyz="0 0 0.210" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.094395" upper="2.094395" velocity="2.268928" effort="110"/>
  </joint>
  <joint name="iiwa_joint_5" type="revolute">
    <parent link="iiwa_link_4"/>
    <child link="iiwa_link_5"/>
    <origin xyz="0 0 0.190" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.967060" upper="2.967060" velocity="2.443461" effort="110"/>
  </joint>
  <joint name="iiwa_joint_6" type="revolute">
    <parent link="iiwa_link_5"/>
    <child link="iiwa_link_6"/>
    <origin xyz="0 0 0.210" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.094395" upper="2.094395" velocity="3.141593" effort="40"/>
  </joint>
  <joint name="iiwa_joint_7" type="revolute">
    <parent link="iiwa_link_6"/>
    <child link="iiwa_link_7"/>
    <origin xyz="0 0 0.081" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.054326" upper="3.054326" velocity="3.141593" effort="40"/>
  </joint>
  <joint name="iiwa_joint_ee" type="fixed">
    <parent link="iiwa_link_7"/>
    <child link="iiwa_link_ee"/>
    <origin xyz="0 0 0.045" rpy="0 0 0"/>
  </joint>
</robot>
