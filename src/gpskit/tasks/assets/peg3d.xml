<!--
  gpskit peg3d: a seven-joint arm with PR2-like kinematics holding a round peg over a square
  hole in a table.

  Kinematics (at q = 0 the arm points along +x; hinge axes in the local frame of each body):
    shoulder_pan (z) at (0, 0, 1.0) -> 0.2 offset along x -> shoulder_lift (y) -> upper_arm_roll (x)
    -> 0.8 upper arm -> elbow_flex (y) -> forearm_roll (x) -> 0.64 forearm -> wrist_flex (y)
    -> wrist_roll (x) -> peg, 0.7 from the wrist to its tip.
  These are the PR2's proportions (0.1 / 0.4 / 0.321) scaled by 2, so the start pose can sit
  1.5-2 units from the bottom of the hole, as in the 3D peg task of Levine et al.
  A positive lift / flex angle turns the arm downwards.
  Peg: a capsule of radius 0.05 (0.1 across), 0.7 long including its rounded end, mass 0.5.
  Table: top at z = 0, built from four boxes around a square hole 0.12 x 0.12 (0.01 clearance per
  side) and 0.5 deep, plus a bottom slab, all in the body "hole" whose origin is the centre of the
  hole's mouth (moving that body moves the hole). Only the peg and the table collide.
  Gravity off; joint damping 2.5 and armature 0.05; torque motors, gear 1, limits +-10.
  Damping 2.5 (peg2d has 1): the wrist and roll joints are light (inertia 0.05-0.13), and with
  less damping the exploration noise shakes the peg so that it jams part-way down the 0.01
  clearance (the damping study: docs/notes/2026-12-13-peg-insertion-lqr-flm.md).
-->
<mujoco model="peg3d">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" gravity="0 0 0"/>
  <size memory="2M"/>
  <visual>
    <global offwidth="1280" offheight="960" azimuth="120" elevation="-25"/>
    <quality shadowsize="2048"/>
  </visual>

  <default>
    <joint type="hinge" damping="2.5" armature="0.05"/>
    <geom contype="0" conaffinity="0" friction="0.5 0.005 0.0001" rgba="0.7 0.7 0.7 1"/>
    <motor gear="1" ctrllimited="true" ctrlrange="-10 10"/>
    <default class="collide">
      <geom contype="2" conaffinity="2"/>
    </default>
    <default class="table">
      <geom contype="2" conaffinity="2" type="box" material="table"/>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.3 0.35" rgb2="0.3 0.35 0.4" width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="6 6" reflectance="0"/>
  </asset>

  <worldbody>
    <light name="key" pos="0.5 -2 4" dir="0 0.45 -0.9" directional="true"/>
    <camera name="front" pos="3.4 -2.4 2.2" xyaxes="0.58 0.81 0 -0.35 0.25 0.9"/>
    <camera name="top" pos="0.8 0 4.0" xyaxes="1 0 0 0 1 0"/>

    <!-- The table: origin at the centre of the hole's mouth; the hole is 0.12 square. -->
    <body name="hole" pos="1.2 0 0">
      <geom name="table_px" class="table" size="1.25 2.5 0.25" pos="1.31 0 -0.25"/>
      <geom name="table_nx" class="table" size="1.25 2.5 0.25" pos="-1.31 0 -0.25"/>
      <geom name="table_py" class="table" size="0.06 1.22 0.25" pos="0 1.28 -0.25"/>
      <geom name="table_ny" class="table" size="0.06 1.22 0.25" pos="0 -1.28 -0.25"/>
      <geom name="table_bottom" class="table" size="2.56 2.5 0.25" pos="0 0 -0.75"/>
      <site name="hole_bottom" pos="0 0 -0.5" size="0.015" rgba="0 1 0 1"/>
    </body>

    <body name="torso" pos="0 0 1.0">
      <geom name="torso" type="cylinder" size="0.12 0.15" pos="0 0 0" rgba="0.3 0.3 0.3 1" mass="5"/>
      <body name="shoulder_pan_link">
        <joint name="shoulder_pan" axis="0 0 1"/>
        <geom name="shoulder_pan" type="capsule" fromto="0 0 0 0.2 0 0" size="0.06" mass="1" rgba="0.3 0.3 0.35 1"/>
        <body name="shoulder_lift_link" pos="0.2 0 0">
          <joint name="shoulder_lift" axis="0 1 0"/>
          <geom name="shoulder_lift" type="sphere" size="0.07" mass="0.5" rgba="0.3 0.3 0.35 1"/>
          <body name="upper_arm_link">
            <joint name="upper_arm_roll" axis="1 0 0"/>
            <geom name="upper_arm" type="capsule" fromto="0 0 0 0.8 0 0" size="0.045" mass="1" rgba="0.2 0.45 0.8 1"/>
            <body name="elbow_flex_link" pos="0.8 0 0">
              <joint name="elbow_flex" axis="0 1 0"/>
              <geom name="elbow" type="sphere" size="0.055" mass="0.25" rgba="0.3 0.3 0.35 1"/>
              <body name="forearm_link">
                <joint name="forearm_roll" axis="1 0 0"/>
                <geom name="forearm" type="capsule" fromto="0 0 0 0.64 0 0" size="0.04" mass="1" rgba="0.2 0.6 0.8 1"/>
                <body name="wrist_flex_link" pos="0.64 0 0">
                  <joint name="wrist_flex" axis="0 1 0"/>
                  <geom name="wrist" type="sphere" size="0.045" mass="0.1" rgba="0.3 0.3 0.35 1"/>
                  <body name="peg">
                    <joint name="wrist_roll" axis="1 0 0"/>
                    <geom name="peg" class="collide" type="capsule" fromto="0.05 0 0 0.65 0 0" size="0.05" mass="0.5" rgba="0.9 0.5 0.1 1"/>
                    <site name="tip" pos="0.7 0 0" size="0.02" rgba="1 0 0 1"/>
                    <site name="peg_point" pos="0.5 0 0" size="0.02" rgba="1 1 0 1"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="shoulder_pan" joint="shoulder_pan"/>
    <motor name="shoulder_lift" joint="shoulder_lift"/>
    <motor name="upper_arm_roll" joint="upper_arm_roll"/>
    <motor name="elbow_flex" joint="elbow_flex"/>
    <motor name="forearm_roll" joint="forearm_roll"/>
    <motor name="wrist_flex" joint="wrist_flex"/>
    <motor name="wrist_roll" joint="wrist_roll"/>
  </actuator>
</mujoco>
