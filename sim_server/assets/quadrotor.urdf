<?xml version="1.0"?>
<!-- chaser quadrotor airframe: X configuration, 0.45 m motor-to-motor diagonal,
     10 cm rotor discs (about 0.65 m tip to tip). One rigid link: the visual shapes
     make it look like a drone (body, 4 arms, motors, rotors, legs); one box is
     enough for collisions. Motor and controller constants: airframe.json. -->
<robot name="quadrotor">
  <material name="shell"><color rgba="0.12 0.12 0.14 1"/></material>
  <material name="arm"><color rgba="0.22 0.22 0.25 1"/></material>
  <material name="rotor"><color rgba="0.80 0.18 0.12 1"/></material>
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="1.5"/>
      <inertia ixx="0.0172" ixy="0" ixz="0" iyy="0.0172" iyz="0" izz="0.0302"/>
    </inertial>
    <visual name="body">
      <origin xyz="0.0000 0.0000 0.0000" rpy="0.0000 0.0000 0.0000"/>
      <geometry><box size="0.2000 0.1200 0.0700"/></geometry>
      <material name="shell"/>
    </visual>
    <visual name="arm_a">
      <origin xyz="0.0000 0.0000 0.0100" rpy="0.0000 0.0000 0.7854"/>
      <geometry><box size="0.4500 0.0300 0.0200"/></geometry>
      <material name="arm"/>
    </visual>
    <visual name="arm_b">
      <origin xyz="0.0000 0.0000 0.0100" rpy="0.0000 0.0000 -0.7854"/>
      <geometry><box size="0.4500 0.0300 0.0200"/></geometry>
      <material name="arm"/>
    </visual>
    <visual name="motor_0">
      <origin xyz="0.1591 -0.1591 0.0350" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0220" length="0.0300"/></geometry>
      <material name="arm"/>
    </visual>
    <visual name="rotor_0">
      <origin xyz="0.1591 -0.1591 0.0540" rpy="0 0 0"/>
      <geometry><cylinder radius="0.1000" length="0.0080"/></geometry>
      <material name="rotor"/>
    </visual>
    <visual name="motor_1">
      <origin xyz="0.1591 0.1591 0.0350" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0220" length="0.0300"/></geometry>
      <material name="arm"/>
    </visual>
    <visual name="rotor_1">
      <origin xyz="0.1591 0.1591 0.0540" rpy="0 0 0"/>
      <geometry><cylinder radius="0.1000" length="0.0080"/></geometry>
      <material name="rotor"/>
    </visual>
    <visual name="motor_2">
      <origin xyz="-0.1591 0.1591 0.0350" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0220" length="0.0300"/></geometry>
      <material name="arm"/>
    </visual>
    <visual name="rotor_2">
      <origin xyz="-0.1591 0.1591 0.0540" rpy="0 0 0"/>
      <geometry><cylinder radius="0.1000" length="0.0080"/></geometry>
      <material name="rotor"/>
    </visual>
    <visual name="motor_3">
      <origin xyz="-0.1591 -0.1591 0.0350" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0220" length="0.0300"/></geometry>
      <material name="arm"/>
    </visual>
    <visual name="rotor_3">
      <origin xyz="-0.1591 -0.1591 0.0540" rpy="0 0 0"/>
      <geometry><cylinder radius="0.1000" length="0.0080"/></geometry>
      <material name="rotor"/>
    </visual>
    <visual name="leg_0">
      <origin xyz="0.0600 0.0500 -0.0700" rpy="0.0000 0.0000 0.0000"/>
      <geometry><box size="0.0120 0.0120 0.0800"/></geometry>
      <material name="arm"/>
    </visual>
    <visual name="leg_1">
      <origin xyz="0.0600 -0.0500 -0.0700" rpy="0.0000 0.0000 0.0000"/>
      <geometry><box size="0.0120 0.0120 0.0800"/></geometry>
      <material name="arm"/>
    </visual>
    <visual name="leg_2">
      <origin xyz="-0.0600 0.0500 -0.0700" rpy="0.0000 0.0000 0.0000"/>
      <geometry><box size="0.0120 0.0120 0.0800"/></geometry>
      <material name="arm"/>
    </visual>
    <visual name="leg_3">
      <origin xyz="-0.0600 -0.0500 -0.0700" rpy="0.0000 0.0000 0.0000"/>
      <geometry><box size="0.0120 0.0120 0.0800"/></geometry>
      <material name="arm"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.01" rpy="0 0 0"/>
      <geometry><box size="0.5 0.5 0.14"/></geometry>
    </collision>
  </link>
</robot>
