<?xml version="1.0"?>
<!--
  mrm2: the paper's 2-DOF modular arm as the emulator models it (see
  shared/design/model-decisions.md, "The plant the emulator models").

  Vertical x-z plane, gravity along -z, both joint axes horizontal and parallel
  (axis 0 -1 0, so positive q lifts the link; q = 0 is the link along +x).
  The motor rotors are bodies of their own: rotor1 turns on the base, rotor2 on
  link1 at the joint-2 axis, so the rotor of motor 2 is carried by link 1 and the
  paper's interconnection coupling (eq. 23, Z2 = Im*q1dd) arises from the
  multibody dynamics instead of being added by hand. The harmonic drives are
  massless: their torques are applied by virtual_bus/arm.py on the rotor and link
  joints (rotor joint angle = motor angle relative to its stator).

  Masses (model-decisions):
    link1 = 1.0 kg tube (0.30 m, COM 0.15 m) + joint-2 module 1.2 kg at the tip,
            of which 0.1 kg is rotor2 (its own body) and 1.1 kg is a cylinder
            r = 0.04 m rigidly on link1:
            m = 2.1 kg, COM x = 0.228571 m,
            Iyy(COM) = 1.0*0.3^2/12 + 1.0*(0.15-c)^2 + 0.5*1.1*0.04^2 + 1.1*(0.3-c)^2
                     = 0.0201657 kg m^2
    link2 = 0.6 kg rod (0.25 m) + 0.5 kg payload (sphere r = 0.02 m) at the tip:
            m = 1.1 kg, COM x = 0.181818 m, Iyy(COM) = 0.00746636 kg m^2
    rotors: Iyy = 108 g cm^2 = 1.08e-5 kg m^2 about the motor axis (rotor + wave
            generator); rotor1 sits on the fixed base so its mass is irrelevant.
  Gravity torque at q = 0: 10.2024 Nm (joint 1), 1.962 Nm (joint 2) at g = 9.81.
  No collision shapes: nothing collides, and the solver has less to do.
  Load with flags=URDF_USE_INERTIA_FROM_FILE (arm.py does).
-->
<robot name="mrm2">
  <link name="base">
    <inertial>
      <origin xyz="0 0 0"/>
      <mass value="5.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/>
    </inertial>
    <visual>
      <origin xyz="0 0.05 -0.1"/>
      <geometry><box size="0.1 0.06 0.2"/></geometry>
    </visual>
  </link>

  <link name="rotor1">
    <inertial>
      <origin xyz="0 0 0"/>
      <mass value="0.1"/>
      <inertia ixx="6.0e-6" ixy="0" ixz="0" iyy="1.08e-5" iyz="0" izz="6.0e-6"/>
    </inertial>
  </link>
  <joint name="rotor1_joint" type="continuous">
    <parent link="base"/>
    <child link="rotor1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <dynamics damping="0" friction="0"/>
  </joint>

  <link name="link1">
    <inertial>
      <origin xyz="0.228571428571 0 0"/>
      <mass value="2.1"/>
      <inertia ixx="0.0015" ixy="0" ixz="0" iyy="0.0201657142857" iyz="0" izz="0.0201657142857"/>
    </inertial>
    <visual>
      <origin xyz="0.15 0 0" rpy="0 1.5707963 0"/>
      <geometry><cylinder radius="0.02" length="0.30"/></geometry>
    </visual>
    <visual>
      <origin xyz="0.30 0 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.04" length="0.08"/></geometry>
    </visual>
  </link>
  <joint name="joint1" type="continuous">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <dynamics damping="0" friction="0"/>
  </joint>

  <link name="rotor2">
    <inertial>
      <origin xyz="0 0 0"/>
      <mass value="0.1"/>
      <inertia ixx="6.0e-6" ixy="0" ixz="0" iyy="1.08e-5" iyz="0" izz="6.0e-6"/>
    </inertial>
  </link>
  <joint name="rotor2_joint" type="continuous">
    <parent link="link1"/>
    <child link="rotor2"/>
    <origin xyz="0.30 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <dynamics damping="0" friction="0"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="0.181818181818 0 0"/>
      <mass value="1.1"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.00746636363636" iyz="0" izz="0.00746636363636"/>
    </inertial>
    <visual>
      <origin xyz="0.125 0 0" rpy="0 1.5707963 0"/>
      <geometry><cylinder radius="0.015" length="0.25"/></geometry>
    </visual>
    <visual>
      <origin xyz="0.25 0 0"/>
      <geometry><sphere radius="0.02"/></geometry>
    </visual>
  </link>
  <joint name="joint2" type="continuous">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.30 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <dynamics damping="0" friction="0"/>
  </joint>
</robot>
