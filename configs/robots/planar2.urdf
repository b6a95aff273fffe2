<?xml version="1.0"?>
<!-- The lecture's planar 2-link arm ("Inverse of the Jacobian"): two revolute joints about z,
     moving in the x-y plane of the base.
       l1 = 1.0 m (joint1 -> joint2), l2 = 0.7 m (joint2 -> end-effector frame "ee")
       px = l1 c1 + l2 c12,  py = l1 s1 + l2 s12
     joint1 in [-pi, pi]; joint2 in [-2.8, 2.8] rad (the links would collide when folded flat).
     Mesh-free on purpose. The non-standard `acceleration` attribute on <limit> (rad/s^2) is read by
     teleop; URDF parsers that do not know it ignore it. -->
<robot name="planar2">
  <link name="base"/>
  <link name="link1"/>
  <link name="link2"/>
  <link name="ee"/>
  <joint name="joint1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" velocity="3.0" effort="10" acceleration="20.0"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="1.0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.8" upper="2.8" velocity="3.0" effort="10" acceleration="20.0"/>
  </joint>
  <joint name="ee_joint" type="fixed">
    <parent link="link2"/>
    <child link="ee"/>
    <origin xyz="0.7 0 0" rpy="0 0 0"/>
  </joint>
</robot>
