<?xml version="1.0"?>
<!--
  cbr insertion stage: a 4-DoF rigid base for a continuum robot (illustrative dimensions).
  World frame = base_link (z up).  Two horizontal translations (x, then y), then an insertion
  axis pointing straight down (world -z), then a roll about the insertion axis.  The continuum
  robot's BDS is attached to the frame `cbr_mount` (z_b along the insertion direction).

  Forward kinematics of cbr_mount (hand-computed, used by tests/test_base.py), q = (x, y, s, phi):
      T_world_mount = Trans(x, y, 0.30) Rx(pi) Trans(0, 0, s + 0.10) Rz(phi) Trans(0, 0, 0.02)
  i.e. position (x, y, 0.30 - s - 0.12), rotation Rx(pi) Rz(phi).
  Units: m, rad.
-->
<robot name="cbr_stage4">
  <material name="grey"><color rgba="0.6 0.6 0.6 1.0"/></material>
  <material name="blue"><color rgba="0.2 0.3 0.8 1.0"/></material>
  <material name="orange"><color rgba="0.9 0.5 0.1 1.0"/></material>

  <link name="base_link">
    <visual>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry><box size="0.30 0.30 0.02"/></geometry>
      <material name="grey"/>
    </visual>
    <visual>
      <origin xyz="-0.14 0 0.15" rpy="0 0 0"/>
      <geometry><box size="0.02 0.30 0.30"/></geometry>
      <material name="grey"/>
    </visual>
  </link>

  <joint name="x_joint" type="prismatic">
    <parent link="base_link"/>
    <child link="x_carriage"/>
    <origin xyz="0 0 0.30" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-0.05" upper="0.05" velocity="0.05" effort="100"/>
  </joint>
  <link name="x_carriage">
    <visual>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry><box size="0.08 0.20 0.02"/></geometry>
      <material name="blue"/>
    </visual>
  </link>

  <joint name="y_joint" type="prismatic">
    <parent link="x_carriage"/>
    <child link="y_carriage"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.05" upper="0.05" velocity="0.05" effort="100"/>
  </joint>
  <link name="y_carriage">
    <visual>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <geometry><box size="0.06 0.06 0.02"/></geometry>
      <material name="blue"/>
    </visual>
  </link>

  <!-- insertion: axis = the child frame's z, which points down in the world (Rx(pi)) -->
  <joint name="insertion_joint" type="prismatic">
    <parent link="y_carriage"/>
    <child link="insertion_slide"/>
    <origin xyz="0 0 0" rpy="3.141592653589793 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0.0" upper="0.10" velocity="0.02" effort="100"/>
  </joint>
  <link name="insertion_slide">
    <visual>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.006" length="0.10"/></geometry>
      <material name="orange"/>
    </visual>
  </link>

  <joint name="roll_joint" type="revolute">
    <parent link="insertion_slide"/>
    <child link="roll_link"/>
    <origin xyz="0 0 0.10" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" velocity="2.0" effort="10"/>
  </joint>
  <link name="roll_link">
    <visual>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.004" length="0.02"/></geometry>
      <material name="grey"/>
    </visual>
  </link>

  <joint name="mount_joint" type="fixed">
    <parent link="roll_link"/>
    <child link="cbr_mount"/>
    <origin xyz="0 0 0.02" rpy="0 0 0"/>
  </joint>
  <link name="cbr_mount"/>
</robot>
