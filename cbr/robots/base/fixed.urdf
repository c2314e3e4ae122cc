<?xml version="1.0"?>
<!--
  cbr fixed base: no joints.  The continuum robot's BDS sits at the world origin (the mount pose of the
  robot description's [base] position_mm / rpy_deg applies).  Used when a description has no [base] urdf,
  so that every robot is a cbr.wholebody.WholeBodyRobot (nq = nv = 0 for this base).
-->
<robot name="cbr_fixed">
  <link name="base_link"/>
  <joint name="mount_joint" type="fixed">
    <parent link="base_link"/>
    <child link="cbr_mount"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="cbr_mount"/>
</robot>
