<!-- planar3: three capsule links on hinges about the world y axis, links along +z at q = 0 (keyservo's fast
     test arm). Lengths 0.40, 0.32 and 0.24 m, radius 0.04 m; the pedestal is fixed to the world. -->
<mujoco model="planar3">
  <compiler angle="radian"/>
  <worldbody>
    <geom name="pedestal" type="box" size="0.07 0.07 0.04" pos="0 0 0.04" rgba="0.6 0.6 0.6 1"/>
    <body name="planar_link1" pos="0 0 0.13">
      <joint name="planar_joint1" type="hinge" axis="0 1 0" range="-1.6 1.6"/>
      <geom name="planar_capsule1" type="capsule" fromto="0 0 0 0 0 0.4" size="0.04" density="1000" rgba="0.85 0.85 0.82 1"/>
      <body name="planar_link2" pos="0 0 0.4">
        <joint name="planar_joint2" type="hinge" axis="0 1 0" range="-2.6 2.6"/>
        <geom name="planar_capsule2" type="capsule" fromto="0 0 0 0 0 0.32" size="0.04" density="1000" rgba="0.85 0.85 0.82 1"/>
        <body name="planar_link3" pos="0 0 0.32">
          <joint name="planar_joint3" type="hinge" axis="0 1 0" range="-2.6 2.6"/>
          <geom name="planar_capsule3" type="capsule" fromto="0 0 0 0 0 0.24" size="0.04" density="1000" rgba="0.85 0.85 0.82 1"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
