<?xml version="1.0"?>
<!-- A deliberately messy arm, like URDFs in the wild: a `world` root, a continuous joint (nq != nv),
     a joint and a link with the same name ("wrist"), a revolute joint without <limit> bounds, a
     prismatic gripper with a mimic finger, and a side branch that does not move the end-effector. -->
<robot name="messy">
  <link name="world"/>
  <link name="base"/>
  <link name="l1"/>
  <link name="l2"/>
  <link name="wrist"/>
  <link name="tool"/>
  <link name="finger_a"/>
  <link name="finger_b"/>
  <link name="camera"/>
  <joint name="world_joint" type="fixed">
    <parent link="world"/><child link="base"/><origin xyz="0 0 0.1"/>
  </joint>
  <joint name="turntable" type="continuous">
    <parent link="base"/><child link="l1"/><origin xyz="0 0 0.2"/><axis xyz="0 0 1"/>
    <limit velocity="2.0" effort="10"/>
  </joint>
  <joint name="shoulder" type="revolute">
    <parent link="l1"/><child link="l2"/><origin xyz="0 0 0.1"/><axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" velocity="2.0" effort="10"/>
  </joint>
  <joint name="wrist" type="revolute">
    <parent link="l2"/><child link="wrist"/><origin xyz="0.4 0 0"/><axis xyz="0 1 0"/>
    <limit velocity="3.0" effort="10"/>
  </joint>
  <joint name="roll" type="revolute">
    <parent link="wrist"/><child link="tool"/><origin xyz="0.3 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-3.0" upper="3.0" velocity="3.0" effort="10"/>
  </joint>
  <joint name="finger_a_joint" type="prismatic">
    <parent link="tool"/><child link="finger_a"/><origin xyz="0.05 0 0"/><axis xyz="0 1 0"/>
    <limit lower="0" upper="0.04" velocity="0.1" effort="10"/>
  </joint>
  <joint name="finger_b_joint" type="prismatic">
    <parent link="tool"/><child link="finger_b"/><origin xyz="0.05 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="0" upper="0.04" velocity="0.1" effort="10"/>
    <mimic joint="finger_a_joint"/>
  </joint>
  <joint name="camera_pan" type="revolute">
    <parent link="base"/><child link="camera"/><origin xyz="0.1 0 0.3"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" velocity="1.0" effort="1"/>
  </joint>
</robot>
