<?xml version="1.0"?>
<!--
  arm7: a 7-DoF anthropomorphic right arm with humanoid proportions, written for this project
  (stand-in for CENTAURO's right arm, whose model is not available; docs/design.md section 4.1).

  Frames: the base link is the right shoulder (fixed to the torso, which is not modelled):
  x forward, y to the robot's left (towards the torso), z up. At q = 0 the arm hangs straight
  down (-z) and every frame is parallel to the base frame. Gravity (0, 0, -9.81) acts on the
  shoulder and elbow joints (their axes are horizontal at q = 0).

  Joints (axes in the joint frame; positive sense in words), limits [rad], damping [N m s/rad],
  velocity limit [rad/s], torque limit [N m]:
    shoulder_pitch  axis (0,-1,0)  flexion (arm forward/up)      [-1.00, 3.00]  1.0  3.0  40
    shoulder_roll   axis (-1,0,0)  abduction (arm out, away -y)  [-0.30, 2.80]  1.0  3.0  40
    shoulder_yaw    axis (0,0,1)   humeral rotation              [-1.60, 1.60]  1.0  3.0  15
    elbow           axis (0,-1,0)  flexion (forearm forward/up)  [-0.10, 2.60]  0.8  3.5  20
    wrist_yaw       axis (0,0,1)   pronation / supination        [-2.00, 2.00]  0.5  5.0   5
    wrist_pitch     axis (0,-1,0)  wrist flexion                 [-1.20, 1.20]  0.5  5.0   5
    wrist_roll      axis (1,0,0)   radial / ulnar deviation      [-0.60, 0.60]  0.5  5.0   5
  The three shoulder axes intersect at the shoulder, the three wrist axes at the wrist.

  Lengths: shoulder -> elbow 0.30 m (upper arm), elbow -> wrist 0.28 m (forearm),
           wrist -> palm centre (ee_link) 0.10 m; reach 0.68 m.

  Bodies (solid primitives, inertia about the COM in the link frame):
    shoulder_pitch_link  0.5 kg  motor, solid cylinder r 0.05 L 0.08, axis y, COM at the shoulder
    shoulder_roll_link   0.5 kg  motor, solid cylinder r 0.05 L 0.08, axis x, COM at the shoulder
    upper_arm            2.5 kg  solid cylinder r 0.045 L 0.30, axis z, COM 0.15 m below shoulder
    forearm              1.5 kg  solid cylinder r 0.04 L 0.28, axis z, COM 0.14 m below elbow
    wrist_yaw_link       0.3 kg  motor, solid cylinder r 0.035 L 0.05, axis z, COM at the wrist
    wrist_pitch_link     0.2 kg  motor, solid cylinder r 0.03 L 0.06, axis y, COM at the wrist
    hand                 0.5 kg  solid box 0.035 (x) x 0.09 (y) x 0.16 (z), COM 0.08 m below wrist
  Total mass 6.0 kg.

  Holding torque against gravity (max over the joint-limit box, computed from these masses and
  COMs, tau_g = sum_k J_com,k^T m_k g, 200000 random configurations plus the fully stretched
  horizontal arm): shoulder_pitch 16.24, shoulder_roll 16.24, shoulder_yaw 5.19, elbow 5.20,
  wrist_yaw 0.37, wrist_pitch 0.39, wrist_roll 0.39 N m. The torque limits above leave a margin
  of at least 2.4x on the shoulder, 3.8x on the elbow and more than 10x on the wrist.

  Stiffness note for integrators: over random configurations the largest eigenvalue of
  M(q)^-1 D is about 2.9e3 1/s (smallest eigenvalue of M about 1.7e-4 kg m^2, wrist), so damping
  integrated explicitly needs a physics step below about 0.69 ms; treat it implicitly otherwise.

  Collision: capsules (URDF <capsule>, length = distance between the hemisphere centres) around
  the upper arm, forearm and hand; the motors sit inside them.
-->
<robot name="arm7">
  <link name="shoulder_base"/>

  <joint name="shoulder_pitch" type="revolute">
    <parent link="shoulder_base"/>
    <child link="shoulder_pitch_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-1.0" upper="3.0" effort="40.0" velocity="3.0"/>
    <dynamics damping="1.0" friction="0.0"/>
  </joint>

  <link name="shoulder_pitch_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.00057916666666666667" ixy="0" ixz="0" iyy="0.000625" iyz="0" izz="0.00057916666666666667"/>
    </inertial>
  </link>

  <joint name="shoulder_roll" type="revolute">
    <parent link="shoulder_pitch_link"/>
    <child link="shoulder_roll_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="-1 0 0"/>
    <limit lower="-0.3" upper="2.8" effort="40.0" velocity="3.0"/>
    <dynamics damping="1.0" friction="0.0"/>
  </joint>

  <link name="shoulder_roll_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.000625" ixy="0" ixz="0" iyy="0.00057916666666666667" iyz="0" izz="0.00057916666666666667"/>
    </inertial>
  </link>

  <joint name="shoulder_yaw" type="revolute">
    <parent link="shoulder_roll_link"/>
    <child link="upper_arm"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.6" upper="1.6" effort="15.0" velocity="3.0"/>
    <dynamics damping="1.0" friction="0.0"/>
  </joint>

  <link name="upper_arm">
    <inertial>
      <origin xyz="0 0 -0.15" rpy="0 0 0"/>
      <mass value="2.5"/>
      <inertia ixx="0.020015625" ixy="0" ixz="0" iyy="0.020015625" iyz="0" izz="0.00253125"/>
    </inertial>
    <collision>
      <origin xyz="0 0 -0.15" rpy="0 0 0"/>
      <geometry><capsule radius="0.05" length="0.20"/></geometry>
    </collision>
  </link>

  <joint name="elbow" type="revolute">
    <parent link="upper_arm"/>
    <child link="forearm"/>
    <origin xyz="0 0 -0.30" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-0.1" upper="2.6" effort="20.0" velocity="3.5"/>
    <dynamics damping="0.8" friction="0.0"/>
  </joint>

  <link name="forearm">
    <inertial>
      <origin xyz="0 0 -0.14" rpy="0 0 0"/>
      <mass value="1.5"/>
      <inertia ixx="0.0104" ixy="0" ixz="0" iyy="0.0104" iyz="0" izz="0.0012"/>
    </inertial>
    <collision>
      <origin xyz="0 0 -0.14" rpy="0 0 0"/>
      <geometry><capsule radius="0.04" length="0.20"/></geometry>
    </collision>
  </link>

  <joint name="wrist_yaw" type="revolute">
    <parent link="forearm"/>
    <child link="wrist_yaw_link"/>
    <origin xyz="0 0 -0.28" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0" upper="2.0" effort="5.0" velocity="5.0"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>

  <link name="wrist_yaw_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.3"/>
      <inertia ixx="0.000154375" ixy="0" ixz="0" iyy="0.000154375" iyz="0" izz="0.00018375"/>
    </inertial>
  </link>

  <joint name="wrist_pitch" type="revolute">
    <parent link="wrist_yaw_link"/>
    <child link="wrist_pitch_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-1.2" upper="1.2" effort="5.0" velocity="5.0"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>

  <link name="wrist_pitch_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.2"/>
      <inertia ixx="0.000105" ixy="0" ixz="0" iyy="0.00009" iyz="0" izz="0.000105"/>
    </inertial>
  </link>

  <joint name="wrist_roll" type="revolute">
    <parent link="wrist_pitch_link"/>
    <child link="hand"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-0.6" upper="0.6" effort="5.0" velocity="5.0"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>

  <link name="hand">
    <inertial>
      <origin xyz="0 0 -0.08" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.0014041666666666667" ixy="0" ixz="0" iyy="0.0011177083333333333" iyz="0" izz="0.00038854166666666667"/>
    </inertial>
    <collision>
      <origin xyz="0 0 -0.08" rpy="0 0 0"/>
      <geometry><capsule radius="0.045" length="0.08"/></geometry>
    </collision>
  </link>

  <joint name="palm" type="fixed">
    <parent link="hand"/>
    <child link="ee_link"/>
    <origin xyz="0 0 -0.10" rpy="0 0 0"/>
  </joint>

  <!-- massless frame at the palm centre: the end effector -->
  <link name="ee_link">
    <inertial>
      <mass value="0"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
  </link>
</robot>
