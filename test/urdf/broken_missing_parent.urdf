<?xml version="1.0"?>
<!-- Broken: joint2 names a parent link that does not exist. -->
<robot name="broken_missing_parent">
  <link name="base"/>
  <link name="link1"/>
  <link name="link2"/>
  <joint name="joint1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" velocity="1" effort="1"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="no_such_link"/>
    <child link="link2"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" velocity="1" effort="1"/>
  </joint>
</robot>
