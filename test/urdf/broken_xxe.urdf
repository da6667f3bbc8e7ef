<?xml version="1.0"?>
<!DOCTYPE robot [
  <!ENTITY x SYSTEM "file:///etc/passwd">
]>
<!-- Broken / hostile: an external entity (XXE) used in a link name.  A parser
     must refuse it (or at least never expand it into file contents). -->
<robot name="broken_xxe">
  <link name="base"/>
  <link name="&x;"/>
  <joint name="joint1" type="revolute">
    <parent link="base"/>
    <child link="&x;"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" velocity="1" effort="1"/>
  </joint>
</robot>
