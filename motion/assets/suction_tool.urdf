<?xml version="1.0"?>
<!-- A suction tool for the Franka Panda's flange (panda_link8): a rigid tube ending in a cup.
     motion/robot.py splices these links and joints into the Panda's URDF in place of the hand.
     Lengths in metres, masses in kilograms. The tip frame lies on the cup's axis at its face,
     z along the tool's axis, pointing away from the flange (the approach direction). -->
<robot name="suction_tool">
  <joint name="suction_mount" type="fixed">
    <parent link="panda_link8"/>
    <child link="suction_tube"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="suction_tube">
    <visual>
      <origin xyz="0 0 0.075" rpy="0 0 0"/>
      <geometry><cylinder radius="0.012" length="0.15"/></geometry>
      <material name="tube_grey"><color rgba="0.6 0.6 0.62 1"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0.075" rpy="0 0 0"/>
      <geometry><cylinder radius="0.012" length="0.15"/></geometry>
    </collision>
    <inertial>
      <origin xyz="0 0 0.075" rpy="0 0 0"/>
      <mass value="0.20"/>
      <inertia ixx="3.82e-4" ixy="0" ixz="0" iyy="3.82e-4" iyz="0" izz="1.44e-5"/>
    </inertial>
  </link>
  <joint name="suction_cup_joint" type="fixed">
    <parent link="suction_tube"/>
    <child link="suction_cup"/>
    <origin xyz="0 0 0.15" rpy="0 0 0"/>
  </joint>
  <link name="suction_cup">
    <visual>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.019" length="0.02"/></geometry>
      <material name="cup_black"><color rgba="0.1 0.1 0.1 1"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.019" length="0.02"/></geometry>
    </collision>
    <inertial>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <mass value="0.03"/>
      <inertia ixx="4.0e-6" ixy="0" ixz="0" iyy="4.0e-6" iyz="0" izz="6.0e-6"/>
    </inertial>
  </link>
  <joint name="suction_tip_joint" type="fixed">
    <parent link="suction_cup"/>
    <child link="suction_tip"/>
    <origin xyz="0 0 0.02" rpy="0 0 0"/>
  </joint>
  <link name="suction_tip">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0"/>
      <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/>
    </inertial>
  </link>
</robot>
