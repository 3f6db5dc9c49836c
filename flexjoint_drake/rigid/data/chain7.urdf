<?xml version="1.0"?>
<!--
  chain7: a 7-joint serial arm in the style of a KUKA iiwa 14 (revolute axes
  alternating z, y, z, y, z, y, z; link lengths and masses of that size),
  written for flexjoint_drake's tests and benchmarks. It is not the vendor's
  model: the real iiwa models (drake_models) are not available offline.

  Centres of mass are off the joint axes and some products of inertia are
  non-zero, so that no inertial parameter vanishes by accident. A tool
  (fixed joint) exercises bodies welded to a moving link. Every inertia is
  about the link's centre of mass and physically valid.
-->
<robot name="chain7">
  <link name="link_0">
    <inertial>
      <origin xyz="-0.1 0 0.07"/>
      <mass value="5.0"/>
      <inertia ixx="0.05" iyy="0.06" izz="0.03" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <!-- visual only (animation): a cylinder from this joint to the next -->
    <visual>
      <origin xyz="0 0 0.07875"/>
      <geometry><cylinder radius="0.08" length="0.1575"/></geometry>
      <material name="link_0_color"><color rgba="0.3 0.3 0.35 1"/></material>
    </visual>
  </link>
  <joint name="base_weld" type="fixed">
    <parent link="world"/>
    <child link="link_0"/>
  </joint>

  <link name="link_1">
    <inertial>
      <origin xyz="0.002 -0.03 0.12"/>
      <mass value="4.0"/>
      <inertia ixx="0.10" iyy="0.09" izz="0.02" ixy="0.001" ixz="0" iyz="0.002"/>
    </inertial>
    <!-- visual only (animation): a cylinder from this joint to the next -->
    <visual>
      <origin xyz="0 0 0.10125"/>
      <geometry><cylinder radius="0.065" length="0.2025"/></geometry>
      <material name="link_1_color"><color rgba="0.95 0.5 0.1 1"/></material>
    </visual>
  </link>
  <joint name="joint_1" type="revolute">
    <parent link="link_0"/>
    <child link="link_1"/>
    <origin xyz="0 0 0.1575"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.97" upper="2.97" effort="320" velocity="1.48"/>
  </joint>

  <link name="link_2">
    <inertial>
      <origin xyz="0.0003 0.059 0.042"/>
      <mass value="4.0"/>
      <inertia ixx="0.05" iyy="0.018" izz="0.044" ixy="0" ixz="0.0005" iyz="0.001"/>
    </inertial>
    <!-- visual only (animation): a cylinder from this joint to the next -->
    <visual>
      <origin xyz="0 0 0.10225"/>
      <geometry><cylinder radius="0.065" length="0.2045"/></geometry>
      <material name="link_2_color"><color rgba="0.3 0.3 0.35 1"/></material>
    </visual>
  </link>
  <joint name="joint_2" type="revolute">
    <parent link="link_1"/>
    <child link="link_2"/>
    <origin xyz="0 0 0.2025"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.09" upper="2.09" effort="320" velocity="1.48"/>
  </joint>

  <link name="link_3">
    <inertial>
      <origin xyz="0.001 0.03 0.13"/>
      <mass value="3.0"/>
      <inertia ixx="0.08" iyy="0.075" izz="0.01" ixy="0" ixz="0.001" iyz="0"/>
    </inertial>
    <!-- visual only (animation): a cylinder from this joint to the next -->
    <visual>
      <origin xyz="0 0 0.10775"/>
      <geometry><cylinder radius="0.06" length="0.2155"/></geometry>
      <material name="link_3_color"><color rgba="0.95 0.5 0.1 1"/></material>
    </visual>
  </link>
  <joint name="joint_3" type="revolute">
    <parent link="link_2"/>
    <child link="link_3"/>
    <origin xyz="0 0 0.2045"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.97" upper="2.97" effort="176" velocity="1.75"/>
  </joint>

  <link name="link_4">
    <inertial>
      <origin xyz="0 0.067 0.034"/>
      <mass value="2.7"/>
      <inertia ixx="0.03" iyy="0.01" izz="0.029" ixy="0.0004" ixz="0" iyz="0"/>
    </inertial>
    <!-- visual only (animation): a cylinder from this joint to the next -->
    <visual>
      <origin xyz="0 0 0.09225"/>
      <geometry><cylinder radius="0.06" length="0.1845"/></geometry>
      <material name="link_4_color"><color rgba="0.3 0.3 0.35 1"/></material>
    </visual>
  </link>
  <joint name="joint_4" type="revolute">
    <parent link="link_3"/>
    <child link="link_4"/>
    <origin xyz="0 0 0.2155"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.09" upper="2.09" effort="176" velocity="1.31"/>
  </joint>

  <link name="link_5">
    <inertial>
      <origin xyz="0.0001 0.021 0.076"/>
      <mass value="1.7"/>
      <inertia ixx="0.02" iyy="0.018" izz="0.005" ixy="0" ixz="0" iyz="0.0006"/>
    </inertial>
    <!-- visual only (animation): a cylinder from this joint to the next -->
    <visual>
      <origin xyz="0 0 0.10775"/>
      <geometry><cylinder radius="0.055" length="0.2155"/></geometry>
      <material name="link_5_color"><color rgba="0.95 0.5 0.1 1"/></material>
    </visual>
  </link>
  <joint name="joint_5" type="revolute">
    <parent link="link_4"/>
    <child link="link_5"/>
    <origin xyz="0 0 0.1845"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.97" upper="2.97" effort="110" velocity="2.27"/>
  </joint>

  <link name="link_6">
    <inertial>
      <origin xyz="0.001 0.0006 0.0004"/>
      <mass value="1.8"/>
      <inertia ixx="0.005" iyy="0.0036" izz="0.0047" ixy="0" ixz="0.0001" iyz="0"/>
    </inertial>
    <!-- visual only (animation): a cylinder from this joint to the next -->
    <visual>
      <origin xyz="0 0 0.0405"/>
      <geometry><cylinder radius="0.05" length="0.081"/></geometry>
      <material name="link_6_color"><color rgba="0.3 0.3 0.35 1"/></material>
    </visual>
  </link>
  <joint name="joint_6" type="revolute">
    <parent link="link_5"/>
    <child link="link_6"/>
    <origin xyz="0 0 0.2155"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.09" upper="2.09" effort="40" velocity="2.36"/>
  </joint>

  <link name="link_7">
    <inertial>
      <origin xyz="0.0005 0.0003 0.02"/>
      <mass value="0.3"/>
      <inertia ixx="0.001" iyy="0.001" izz="0.001" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <!-- visual only (animation): a cylinder from this joint to the next -->
    <visual>
      <origin xyz="0 0 0.0225"/>
      <geometry><cylinder radius="0.045" length="0.045"/></geometry>
      <material name="link_7_color"><color rgba="0.95 0.5 0.1 1"/></material>
    </visual>
  </link>
  <joint name="joint_7" type="revolute">
    <parent link="link_6"/>
    <child link="link_7"/>
    <origin xyz="0 0 0.081"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.05" upper="3.05" effort="40" velocity="2.36"/>
  </joint>

  <link name="tool">
    <inertial>
      <origin xyz="0.01 0 0.05"/>
      <mass value="0.5"/>
      <inertia ixx="0.0008" iyy="0.0008" izz="0.0004" ixy="0" ixz="0" iyz="0"/>
    </inertial>
    <!-- visual only (animation) -->
    <visual>
      <origin xyz="0 0 0.04"/>
      <geometry><box size="0.04 0.12 0.08"/></geometry>
      <material name="tool_color"><color rgba="0.2 0.5 0.9 1"/></material>
    </visual>
  </link>
  <joint name="tool_weld" type="fixed">
    <parent link="link_7"/>
    <child link="tool"/>
    <origin xyz="0 0 0.045" rpy="0 0 0.5"/>
  </joint>
</robot>
