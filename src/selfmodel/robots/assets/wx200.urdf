<?xml version="1.0"?>
<!-- selfmodel built-in robot: a WidowX 200 (4 active DoF) made of primitive shapes.
     Joint origins, axes and limits follow the public Interbotix description; the link
     shapes are boxes and cylinders sized like the real links. Written for selfmodel. -->
<robot name="wx200">
  <material name="grey"><color rgba="0.55 0.55 0.6 1"/></material>
  <link name="base_link">
    <inertial>
      <origin xyz="0.0000 0.0000 0.0300" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
    <visual>
      <origin xyz="0.00000 0.00000 0.03250" rpy="0.000000 0.000000 0.000000"/>
      <geometry><box size="0.12000 0.12000 0.06500"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.00000 0.00000 0.03250" rpy="0.000000 0.000000 0.000000"/>
      <geometry><box size="0.12000 0.12000 0.06500"/></geometry>
    </collision>
  </link>

  <joint name="waist" type="revolute">
    <parent link="base_link"/>
    <child link="shoulder_link"/>
    <origin xyz="0 0 0.0716" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.1416" upper="3.1416" effort="10" velocity="3.14"/>
  </joint>

  <link name="shoulder_link">
    <inertial>
      <origin xyz="0.0000 0.0000 0.0100" rpy="0 0 0"/>
      <mass value="0.3"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
    <visual>
      <origin xyz="0.00000 0.00000 -0.00500" rpy="0.000000 0.000000 0.000000"/>
      <geometry><cylinder radius="0.04500" length="0.02000"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.00000 0.00000 -0.00500" rpy="0.000000 0.000000 0.000000"/>
      <geometry><cylinder radius="0.04500" length="0.02000"/></geometry>
    </collision>
    <visual>
      <origin xyz="0.00000 0.00000 0.02000" rpy="0.000000 0.000000 0.000000"/>
      <geometry><box size="0.04000 0.07000 0.03000"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.00000 0.00000 0.02000" rpy="0.000000 0.000000 0.000000"/>
      <geometry><box size="0.04000 0.07000 0.03000"/></geometry>
    </collision>
  </link>

  <joint name="shoulder" type="revolute">
    <parent link="shoulder_link"/>
    <child link="upper_arm_link"/>
    <origin xyz="0 0 0.03865" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.885" upper="1.9722" effort="10" velocity="3.14"/>
  </joint>

  <link name="upper_arm_link">
    <inertial>
      <origin xyz="0.0200 0.0000 0.1000" rpy="0 0 0"/>
      <mass value="0.3"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
    <visual>
      <origin xyz="0.00000 0.00000 0.00000" rpy="1.570796 0.000000 0.000000"/>
      <geometry><cylinder radius="0.02500" length="0.04500"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.00000 0.00000 0.00000" rpy="1.570796 0.000000 0.000000"/>
      <geometry><cylinder radius="0.02500" length="0.04500"/></geometry>
    </collision>
    <visual>
      <origin xyz="0.02500 0.00000 0.10000" rpy="0.000000 0.244979 0.000000"/>
      <geometry><box size="0.03500 0.04000 0.20616"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.02500 0.00000 0.10000" rpy="0.000000 0.244979 0.000000"/>
      <geometry><box size="0.03500 0.04000 0.20616"/></geometry>
    </collision>
  </link>

  <joint name="elbow" type="revolute">
    <parent link="upper_arm_link"/>
    <child link="upper_forearm_link"/>
    <origin xyz="0.05 0 0.2" rpy="3.141592653589793 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.6232" upper="1.885" effort="10" velocity="3.14"/>
  </joint>

  <link name="upper_forearm_link">
    <inertial>
      <origin xyz="0.1000 0.0000 0.0000" rpy="0 0 0"/>
      <mass value="0.2"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
    <visual>
      <origin xyz="0.00000 0.00000 0.00000" rpy="1.570796 0.000000 0.000000"/>
      <geometry><cylinder radius="0.02200" length="0.04000"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.00000 0.00000 0.00000" rpy="1.570796 0.000000 0.000000"/>
      <geometry><cylinder radius="0.02200" length="0.04000"/></geometry>
    </collision>
    <visual>
      <origin xyz="0.10000 0.00000 0.00000" rpy="0.000000 0.000000 0.000000"/>
      <geometry><box size="0.20000 0.03200 0.03200"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.10000 0.00000 0.00000" rpy="0.000000 0.000000 0.000000"/>
      <geometry><box size="0.20000 0.03200 0.03200"/></geometry>
    </collision>
  </link>

  <joint name="wrist_angle" type="revolute">
    <parent link="upper_forearm_link"/>
    <child link="wrist_link"/>
    <origin xyz="0.2 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.1468" upper="1.7453" effort="10" velocity="3.14"/>
  </joint>

  <link name="wrist_link">
    <inertial>
      <origin xyz="0.0300 0.0000 0.0000" rpy="0 0 0"/>
      <mass value="0.1"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
    <visual>
      <origin xyz="0.00000 0.00000 0.00000" rpy="1.570796 0.000000 0.000000"/>
      <geometry><cylinder radius="0.02000" length="0.03600"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.00000 0.00000 0.00000" rpy="1.570796 0.000000 0.000000"/>
      <geometry><cylinder radius="0.02000" length="0.03600"/></geometry>
    </collision>
    <visual>
      <origin xyz="0.03250 0.00000 0.00000" rpy="0.000000 0.000000 0.000000"/>
      <geometry><box size="0.06500 0.03000 0.03000"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.03250 0.00000 0.00000" rpy="0.000000 0.000000 0.000000"/>
      <geometry><box size="0.06500 0.03000 0.03000"/></geometry>
    </collision>
  </link>

  <joint name="wrist_rotate" type="revolute">
    <parent link="wrist_link"/>
    <child link="gripper_link"/>
    <origin xyz="0.065 0 0" rpy="-3.141592653589793 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-3.1416" upper="3.1416" effort="10" velocity="3.14"/>
  </joint>

  <link name="gripper_link">
    <inertial>
      <origin xyz="0.0300 0.0000 0.0000" rpy="0 0 0"/>
      <mass value="0.1"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/>
    </inertial>
    <visual>
      <origin xyz="0.02150 0.00000 0.00000" rpy="0.000000 0.000000 0.000000"/>
      <geometry><box size="0.04300 0.06000 0.03500"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.02150 0.00000 0.00000" rpy="0.000000 0.000000 0.000000"/>
      <geometry><box size="0.04300 0.06000 0.03500"/></geometry>
    </collision>
    <visual>
      <origin xyz="0.07150 0.02200 0.00000" rpy="0.000000 0.000000 0.000000"/>
      <geometry><box size="0.05700 0.01200 0.02500"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.07150 0.02200 0.00000" rpy="0.000000 0.000000 0.000000"/>
      <geometry><box size="0.05700 0.01200 0.02500"/></geometry>
    </collision>
    <visual>
      <origin xyz="0.07150 -0.02200 0.00000" rpy="0.000000 0.000000 0.000000"/>
      <geometry><box size="0.05700 0.01200 0.02500"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.07150 -0.02200 0.00000" rpy="0.000000 0.000000 0.000000"/>
      <geometry><box size="0.05700 0.01200 0.02500"/></geometry>
    </collision>
  </link>

  <joint name="ee_joint" type="fixed">
    <parent link="gripper_link"/>
    <child link="ee_link"/>
    <origin xyz="0.043 0 0" rpy="0 0 0"/>
  </joint>

  <link name="ee_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1e-7" ixy="0" ixz="0" iyy="1e-7" iyz="0" izz="1e-7"/>
    </inertial>
  </link>

</robot>
