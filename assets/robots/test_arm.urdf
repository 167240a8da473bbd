<?xml version="1.0"?>
<!-- A small non-Panda test arm: a turntable, a prismatic lift, a revolute shoulder, a
     continuous wrist and a tool with a TCP, plus a prismatic finger on a side branch and
     a visual mesh that does not exist (the loader falls back to a primitive). Numbers
     are arbitrary but physical; the axes are deliberately not all unit or aligned. -->
<robot name="test_arm">
  <link name="base">
    <inertial><origin xyz="0 0 0.05"/><mass value="5"/><inertia ixx="0.05" ixy="0" ixz="0" iyy="0.05" iyz="0" izz="0.05"/></inertial>
    <visual><geometry><cylinder radius="0.1" length="0.1"/></geometry></visual>
  </link>
  <link name="turntable">
    <inertial><origin xyz="0.01 0 0.05" rpy="0.1 0 0"/><mass value="2"/><inertia ixx="0.01" ixy="0.001" ixz="0" iyy="0.012" iyz="0" izz="0.008"/></inertial>
    <visual><geometry><mesh filename="package://test_arm/meshes/turntable.stl"/></geometry></visual>
    <collision><origin xyz="0 0 0.05"/><geometry><box size="0.1 0.1 0.1"/></geometry></collision>
  </link>
  <link name="column">
    <inertial><origin xyz="0 0.02 0.2"/><mass value="1.5"/><inertia ixx="0.02" ixy="0" ixz="0.001" iyy="0.02" iyz="0" izz="0.002"/></inertial>
    <collision><origin xyz="0 0 0.2"/><geometry><cylinder radius="0.04" length="0.4"/></geometry></collision>
  </link>
  <link name="upper">
    <inertial><origin xyz="0.15 0 0" rpy="0 0.2 0"/><mass value="1.2"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.01" iyz="0.0005" izz="0.01"/></inertial>
    <collision><origin xyz="0.15 0 0" rpy="0 1.5707963 0"/><geometry><capsule radius="0.03" length="0.3"/></geometry></collision>
  </link>
  <link name="wrist">
    <inertial><origin xyz="0.03 0.01 0"/><mass value="0.6"/><inertia ixx="0.0008" ixy="0" ixz="0" iyy="0.0006" iyz="0" izz="0.0007"/></inertial>
    <visual><geometry><sphere radius="0.04"/></geometry></visual>
  </link>
  <link name="tool">
    <inertial><origin xyz="0 0 0.04"/><mass value="0.3"/><inertia ixx="0.0002" ixy="0" ixz="0" iyy="0.0002" iyz="0" izz="0.0001"/></inertial>
  </link>
  <link name="tcp"/>
  <link name="finger">
    <inertial><origin xyz="0 0 0.01"/><mass value="0.05"/><inertia ixx="1e-5" ixy="0" ixz="0" iyy="1e-5" iyz="0" izz="1e-5"/></inertial>
  </link>
  <joint name="turn" type="revolute">
    <origin xyz="0 0 0.1"/>
    <parent link="base"/><child link="turntable"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="50" velocity="2"/>
    <dynamics damping="0.2"/>
  </joint>
  <joint name="lift" type="prismatic">
    <origin xyz="0.05 0 0.1" rpy="0 0.1 0"/>
    <parent link="turntable"/><child link="column"/>
    <axis xyz="0 0 2"/>
    <limit lower="-0.1" upper="0.3" effort="200" velocity="0.5"/>
    <dynamics damping="5"/>
  </joint>
  <joint name="shoulder" type="revolute">
    <origin xyz="0 0 0.4" rpy="0.3 0 0.2"/>
    <parent link="column"/><child link="upper"/>
    <axis xyz="0 1 0.2"/>
    <limit lower="-2" upper="2" effort="40" velocity="2"/>
  </joint>
  <joint name="wrist_roll" type="continuous">
    <origin xyz="0.3 0 0"/>
    <parent link="upper"/><child link="wrist"/>
    <axis xyz="1 0 0"/>
    <limit effort="10" velocity="3"/>
  </joint>
  <joint name="tool_mount" type="fixed">
    <origin xyz="0.06 0 0" rpy="0 1.5707963 0"/>
    <parent link="wrist"/><child link="tool"/>
  </joint>
  <joint name="tcp_joint" type="fixed">
    <origin xyz="0 0 0.08"/>
    <parent link="tool"/><child link="tcp"/>
  </joint>
  <joint name="finger_joint" type="prismatic">
    <origin xyz="0.02 0.03 0"/>
    <parent link="wrist"/><child link="finger"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="0.03" effort="5" velocity="0.1"/>
  </joint>
</robot>
