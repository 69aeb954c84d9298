<!--
  gpskit peg2d: a planar three-link arm (hinges about y) holding a peg over a hole in the floor.

  Geometry (x right, z up; the arm moves in the x-z plane):
    base at (x, z) = (0, 1.0); links 1 and 2 are capsules 0.8 long, radius 0.04, mass 1;
    link 3 is the peg, a box 0.7 long and 0.1 wide, mass 0.5, its tip 0.7 from the wrist.
    At q = 0 every link points along +x; a positive joint angle turns the link downwards.
  Floor: top at z = 0, built from three boxes in the body "hole" whose origin is the centre of
  the hole's mouth, so moving that body (model.body_pos) moves the hole: a 0.12 wide,
  0.5 deep slot (0.01 clearance per side of the peg).
  Only the peg and the floor collide (contype/conaffinity 2); the links pass through everything.
  Gravity off; timestep 0.01 (gpskit steps 5 substeps per control step, dt = 0.05).
-->
<mujoco model="peg2d">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" gravity="0 0 0"/>
  <size memory="2M"/>
  <visual>
    <global offwidth="1280" offheight="960"/>
    <quality shadowsize="2048"/>
  </visual>

  <default>
    <joint type="hinge" axis="0 1 0" damping="1.0"/>
    <geom contype="0" conaffinity="0" friction="0.5 0.005 0.0001" rgba="0.7 0.7 0.7 1"/>
    <motor gear="1" ctrllimited="true" ctrlrange="-10 10"/>
    <default class="collide">
      <geom contype="2" conaffinity="2"/>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.3 0.35" rgb2="0.3 0.35 0.4" width="256" height="256"/>
    <material name="ground" texture="grid" texrepeat="8 8" reflectance="0"/>
  </asset>

  <worldbody>
    <light name="key" pos="0.5 -3 4" dir="0 0.6 -0.8" directional="true"/>
    <camera name="side" pos="0.7 -4.2 0.35" xyaxes="1 0 0 0 0 1"/>

    <!-- The floor: origin at the centre of the hole's mouth. -->
    <body name="hole" pos="1.0 0 0">
      <geom name="floor_left" class="collide" type="box" size="2.5 0.5 0.25" pos="-2.56 0 -0.25" material="ground"/>
      <geom name="floor_right" class="collide" type="box" size="2.5 0.5 0.25" pos="2.56 0 -0.25" material="ground"/>
      <geom name="floor_bottom" class="collide" type="box" size="5.06 0.5 0.25" pos="0 0 -0.75" material="ground"/>
      <site name="hole_bottom" pos="0 0 -0.5" size="0.015" rgba="0 1 0 1"/>
    </body>

    <body name="base" pos="0 0 1.0">
      <geom name="base" type="cylinder" size="0.08 0.06" zaxis="0 1 0" rgba="0.3 0.3 0.3 1" mass="1"/>
      <body name="link1">
        <joint name="joint1"/>
        <geom name="link1" type="capsule" fromto="0 0 0 0.8 0 0" size="0.04" mass="1" rgba="0.2 0.45 0.8 1"/>
        <body name="link2" pos="0.8 0 0">
          <joint name="joint2"/>
          <geom name="link2" type="capsule" fromto="0 0 0 0.8 0 0" size="0.04" mass="1" rgba="0.2 0.6 0.8 1"/>
          <body name="peg" pos="0.8 0 0">
            <joint name="joint3"/>
            <geom name="peg" class="collide" type="box" size="0.35 0.05 0.05" pos="0.35 0 0" mass="0.5" rgba="0.9 0.5 0.1 1"/>
            <site name="tip" pos="0.7 0 0" size="0.02" rgba="1 0 0 1"/>
            <site name="peg_point" pos="0.5 0 0" size="0.02" rgba="1 1 0 1"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="joint1" joint="joint1"/>
    <motor name="joint2" joint="joint2"/>
    <motor name="joint3" joint="joint3"/>
  </actuator>
</mujoco>
