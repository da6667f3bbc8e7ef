<?xml version="1.0"?>
<!-- Broken (unsupported): a floating joint (6-dof, not a single joint variable). -->
<robot name="broken_floating">
  <link name="world"/>
  <link name="body"/>
  <link name="arm"/>
  <joint name="float" type="floating">
    <parent link="world"/>
    <child link="body"/>
  </joint>
  <joint name="shoulder" type="revolute">
    <parent link="body"/>
    <child link="arm"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" velocity="1" effort="1"/>
  </joint>
</robot>
