<?xml version="1.0"?>
<!-- A low-poly Franka Emika Panda: the published kinematics, joint limits, efforts and
     velocity limits of franka_description, with one capsule per arm link and boxes for
     the hand and fingers. Masses are the published link masses; inertias are rough. -->
<robot name="panda_lowpoly">
  <material name="white"><color rgba="0.92 0.92 0.92 1"/></material>
  <material name="grey"><color rgba="0.35 0.35 0.38 1"/></material>
  <material name="dark"><color rgba="0.15 0.15 0.15 1"/></material>
  <link name="panda_link0">
    <visual><origin xyz="0 0 0.125" rpy="0 0 0"/><geometry><capsule radius="0.07" length="0.15"/></geometry><material name="white"/></visual>
    <collision><origin xyz="0 0 0.125" rpy="0 0 0"/><geometry><capsule radius="0.07" length="0.15"/></geometry></collision>
    <inertial><origin xyz="0 0 0"/><mass value="0.63"/><inertia ixx="0.0126" ixy="0" ixz="0" iyy="0.0126" iyz="0" izz="0.0126"/></inertial>
  </link>
  <link name="panda_link1">
    <visual><origin xyz="0 0 -0.11" rpy="0 0 0"/><geometry><capsule radius="0.065" length="0.18"/></geometry><material name="white"/></visual>
    <collision><origin xyz="0 0 -0.11" rpy="0 0 0"/><geometry><capsule radius="0.065" length="0.18"/></geometry></collision>
    <inertial><origin xyz="0 0 0"/><mass value="4.97"/><inertia ixx="0.0994" ixy="0" ixz="0" iyy="0.0994" iyz="0" izz="0.0994"/></inertial>
  </link>
  <link name="panda_link2">
    <visual><origin xyz="0 -0.115 0" rpy="0 1.5708 -1.5708"/><geometry><capsule radius="0.06" length="0.23"/></geometry><material name="white"/></visual>
    <collision><origin xyz="0 -0.115 0" rpy="0 1.5708 -1.5708"/><geometry><capsule radius="0.06" length="0.23"/></geometry></collision>
    <inertial><origin xyz="0 0 0"/><mass value="0.65"/><inertia ixx="0.013" ixy="0" ixz="0" iyy="0.013" iyz="0" izz="0.013"/></inertial>
  </link>
  <link name="panda_link3">
    <visual><origin xyz="0 0 -0.05" rpy="0 0 0"/><geometry><capsule radius="0.055" length="0.1"/></geometry><material name="white"/></visual>
    <collision><origin xyz="0 0 -0.05" rpy="0 0 0"/><geometry><capsule radius="0.055" length="0.1"/></geometry></collision>
    <inertial><origin xyz="0 0 0"/><mass value="3.23"/><inertia ixx="0.0646" ixy="0" ixz="0" iyy="0.0646" iyz="0" izz="0.0646"/></inertial>
  </link>
  <link name="panda_link4">
    <visual><origin xyz="-0.04125 0.15 0" rpy="0 1.5708 1.83916"/><geometry><capsule radius="0.055" length="0.311137"/></geometry><material name="grey"/></visual>
    <collision><origin xyz="-0.04125 0.15 0" rpy="0 1.5708 1.83916"/><geometry><capsule radius="0.055" length="0.311137"/></geometry></collision>
    <inertial><origin xyz="0 0 0"/><mass value="3.59"/><inertia ixx="0.0718" ixy="0" ixz="0" iyy="0.0718" iyz="0" izz="0.0718"/></inertial>
  </link>
  <link name="panda_link5">
    <visual><origin xyz="0 0 -0.14" rpy="0 0 0"/><geometry><capsule radius="0.05" length="0.16"/></geometry><material name="white"/></visual>
    <collision><origin xyz="0 0 -0.14" rpy="0 0 0"/><geometry><capsule radius="0.05" length="0.16"/></geometry></collision>
    <inertial><origin xyz="0 0 0"/><mass value="1.23"/><inertia ixx="0.0246" ixy="0" ixz="0" iyy="0.0246" iyz="0" izz="0.0246"/></inertial>
  </link>
  <link name="panda_link6">
    <visual><origin xyz="0.044 0 -0.01" rpy="0 1.34732 0"/><geometry><capsule radius="0.045" length="0.0902441"/></geometry><material name="white"/></visual>
    <collision><origin xyz="0.044 0 -0.01" rpy="0 1.34732 0"/><geometry><capsule radius="0.045" length="0.0902441"/></geometry></collision>
    <inertial><origin xyz="0 0 0"/><mass value="1.67"/><inertia ixx="0.0334" ixy="0" ixz="0" iyy="0.0334" iyz="0" izz="0.0334"/></inertial>
  </link>
  <link name="panda_link7">
    <visual><origin xyz="0 0 0.05" rpy="0 0 0"/><geometry><capsule radius="0.04" length="0.06"/></geometry><material name="grey"/></visual>
    <collision><origin xyz="0 0 0.05" rpy="0 0 0"/><geometry><capsule radius="0.04" length="0.06"/></geometry></collision>
    <inertial><origin xyz="0 0 0"/><mass value="0.74"/><inertia ixx="0.0148" ixy="0" ixz="0" iyy="0.0148" iyz="0" izz="0.0148"/></inertial>
  </link>
  <joint name="panda_joint1" type="revolute">
    <parent link="panda_link0"/><child link="panda_link1"/>
    <origin xyz="0 0 0.333" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="87" velocity="2.175"/>
  </joint>
  <joint name="panda_joint2" type="revolute">
    <parent link="panda_link1"/><child link="panda_link2"/>
    <origin xyz="0 0 0" rpy="-1.5708 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1.7628" upper="1.7628" effort="87" velocity="2.175"/>
  </joint>
  <joint name="panda_joint3" type="revolute">
    <parent link="panda_link2"/><child link="panda_link3"/>
    <origin xyz="0 -0.316 0" rpy="1.5708 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="87" velocity="2.175"/>
  </joint>
  <joint name="panda_joint4" type="revolute">
    <parent link="panda_link3"/><child link="panda_link4"/>
    <origin xyz="0.0825 0 0" rpy="1.5708 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3.0718" upper="-0.0698" effort="87" velocity="2.175"/>
  </joint>
  <joint name="panda_joint5" type="revolute">
    <parent link="panda_link4"/><child link="panda_link5"/>
    <origin xyz="-0.0825 0.384 0" rpy="-1.5708 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="12" velocity="2.61"/>
  </joint>
  <joint name="panda_joint6" type="revolute">
    <parent link="panda_link5"/><child link="panda_link6"/>
    <origin xyz="0 0 0" rpy="1.5708 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-0.0175" upper="3.7525" effort="12" velocity="2.61"/>
  </joint>
  <joint name="panda_joint7" type="revolute">
    <parent link="panda_link6"/><child link="panda_link7"/>
    <origin xyz="0.088 0 0" rpy="1.5708 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.8973" upper="2.8973" effort="12" velocity="2.61"/>
  </joint>
  <link name="panda_hand">
    <visual><origin xyz="0 0 0.03"/><geometry><box size="0.05 0.20 0.06"/></geometry><material name="grey"/></visual>
    <collision><origin xyz="0 0 0.03"/><geometry><box size="0.05 0.20 0.06"/></geometry></collision>
    <inertial><origin xyz="0 0 0"/><mass value="0.73"/><inertia ixx="0.003" ixy="0" ixz="0" iyy="0.003" iyz="0" izz="0.003"/></inertial>
  </link>
  <joint name="panda_hand_joint" type="fixed">
    <parent link="panda_link7"/><child link="panda_hand"/>
    <origin xyz="0 0 0.107" rpy="0 0 -0.785398"/>
  </joint>
  <link name="panda_leftfinger">
    <visual><origin xyz="0 0.01 0.025"/><geometry><box size="0.02 0.02 0.05"/></geometry><material name="dark"/></visual>
    <collision><origin xyz="0 0.01 0.025"/><geometry><box size="0.02 0.02 0.05"/></geometry></collision>
    <inertial><origin xyz="0 0 0"/><mass value="0.015"/><inertia ixx="2e-06" ixy="0" ixz="0" iyy="2e-06" iyz="0" izz="2e-06"/></inertial>
  </link>
  <joint name="panda_finger_joint1" type="prismatic">
    <parent link="panda_hand"/><child link="panda_leftfinger"/>
    <origin xyz="0 0 0.0584" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="0.0" upper="0.04" effort="20" velocity="0.2"/>
  </joint>
  <link name="panda_rightfinger">
    <visual><origin xyz="0 -0.01 0.025"/><geometry><box size="0.02 0.02 0.05"/></geometry><material name="dark"/></visual>
    <collision><origin xyz="0 -0.01 0.025"/><geometry><box size="0.02 0.02 0.05"/></geometry></collision>
    <inertial><origin xyz="0 0 0"/><mass value="0.015"/><inertia ixx="2e-06" ixy="0" ixz="0" iyy="2e-06" iyz="0" izz="2e-06"/></inertial>
  </link>
  <joint name="panda_finger_joint2" type="prismatic">
    <parent link="panda_hand"/><child link="panda_rightfinger"/>
    <origin xyz="0 0 0.0584" rpy="0 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="0.0" upper="0.04" effort="20" velocity="0.2"/>
    <mimic joint="panda_finger_joint1"/>
  </joint>
</robot>
