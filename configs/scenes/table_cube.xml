<!-- table_cube: a table top and a free cube to push, in the arm's world frame (the URDF's root frame, z up).
     Attached to the arm's model by teleop.physics (MjSpec.attach, names prefixed "scene/"). The table top
     (0.6 x 0.8 m, its surface at z = 0.20 m) starts 0.25 m in front of the base (+x), clear of the arm's own
     capsules; the cube (6 cm, 0.2 kg) rests on it at x = 0.5 m, y = 0, reachable by arm7 / the Panda.
     The arm's geoms collide with the scene only (teleop.physics: contype/conaffinity), never with
     themselves. -->
<mujoco model="table_cube">
  <worldbody>
    <body name="table" pos="0.55 0 0.175">
      <geom name="table_top" type="box" size="0.3 0.4 0.025" rgba="0.55 0.4 0.3 1"/>
    </body>
    <body name="cube" pos="0.5 0 0.23">
      <freejoint name="cube_free"/>
      <geom name="cube_geom" type="box" size="0.03 0.03 0.03" mass="0.2" rgba="0.2 0.5 0.9 1"/>
    </body>
  </worldbody>
</mujoco>
