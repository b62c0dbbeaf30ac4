<?xml version="1.0"?>
<!--
  planar3: the paper's 3-DoF planar arm (docs/design.md section 4.1), written for this project.

  Frames: base frame x forward, z up. All joint axes are vertical (+z), so the arm moves in the
  horizontal plane z = 0 and gravity (0, 0, -9.81) does no work on the joints. Every link lies
  along its own local x axis.

  Kinematics:  joint1 -> joint2 0.335 m, joint2 -> joint3 0.27 m,
               joint3 -> gripper centre (link ee_link) 0.195 m; reach 0.8 m.
  Links: solid cylinders, radius 0.025 m, axis along local x:
    link1  1.272 kg  length 0.30 m  starts at joint1          COM x = 0.150 m
    link2  0.848 kg  length 0.20 m  starts 0.035 m after j2   COM x = 0.135 m
    link3  0.424 kg  length 0.10 m  starts 0.035 m after j3   COM x = 0.085 m
    inertia about the COM: Ixx = m r^2 / 2, Iyy = Izz = m (3 r^2 + L^2) / 12.
  gripper: 0.1 kg solid sphere of radius 0.02 m at the gripper centre (I = 2/5 m r^2 = 1.6e-5),
    fixed to link3 (the loader folds it into body 3). ee_link is a massless frame at the gripper
    centre. Total mass 2.644 kg.
  Joints: limits +-2.18 rad, torque (effort) 3 N m, damping 0.7 N m s/rad. The velocity limit
    (10 rad/s) is not a paper fact; the original simulation did not enforce one.
  Collision: one cylinder per link, matching the link solid.
-->
<robot name="planar3">
  <link name="base"/>

  <joint name="joint1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.18" upper="2.18" effort="3.0" velocity="10.0"/>
    <dynamics damping="0.7" friction="0.0"/>
  </joint>

  <link name="link1">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="1.272"/>
      <inertia ixx="0.0003975" ixy="0" ixz="0" iyy="0.00973875" iyz="0" izz="0.00973875"/>
    </inertial>
    <collision>
      <origin xyz="0.15 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.025" length="0.30"/></geometry>
    </collision>
  </link>

  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.335 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.18" upper="2.18" effort="3.0" velocity="10.0"/>
    <dynamics damping="0.7" friction="0.0"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="0.135 0 0" rpy="0 0 0"/>
      <mass value="0.848"/>
      <inertia ixx="0.000265" ixy="0" ixz="0" iyy="0.0029591666666666667" iyz="0" izz="0.0029591666666666667"/>
    </inertial>
    <collision>
      <origin xyz="0.135 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.025" length="0.20"/></geometry>
    </collision>
  </link>

  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.27 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.18" upper="2.18" effort="3.0" velocity="10.0"/>
    <dynamics damping="0.7" friction="0.0"/>
  </joint>

  <link name="link3">
    <inertial>
      <origin xyz="0.085 0 0" rpy="0 0 0"/>
      <mass value="0.424"/>
      <inertia ixx="0.0001325" ixy="0" ixz="0" iyy="0.00041958333333333333" iyz="0" izz="0.00041958333333333333"/>
    </inertial>
    <collision>
      <origin xyz="0.085 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.025" length="0.10"/></geometry>
    </collision>
  </link>

  <joint name="gripper_mount" type="fixed">
    <parent link="link3"/>
    <child link="gripper"/>
    <origin xyz="0.195 0 0" rpy="0 0 0"/>
  </joint>

  <link name="gripper">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.1"/>
      <inertia ixx="1.6e-5" ixy="0" ixz="0" iyy="1.6e-5" iyz="0" izz="1.6e-5"/>
    </inertial>
  </link>

  <joint name="ee_fixed" type="fixed">
    <parent link="gripper"/>
    <child link="ee_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>

  <!-- massless frame at the gripper centre: the end effector -->
  <link name="ee_link">
    <inertial>
      <mass value="0"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
  </link>
</robot>
