<!--
  gpskit basket2d: a planar three-link arm with a two-finger gripper, a ball and an open basket
  on a table.

  Geometry (x right, z up; everything moves in the x-z plane):
    base at (x, z) = (0, 0.7); links 1 and 2 are capsules 0.7 long (mass 1); link 3 is the hand:
    0.12 from the wrist joint to the palm, then two fingers 0.08 long.
    At q = 0 every link points along +x; a positive joint angle turns the link downwards.
    Arm joints: damping 1, armature 0.05 (the hand is light: 0.5 with the ball).
  Gripper: two fingers on slide joints across the hand (joint value = the gap from the hand's
    axis to the finger's inner face, 0 to 0.08). A spring on each finger closes it (stiffness
    150 towards -0.04: about 12 N on a held ball); one motor on the tendon finger_r + finger_l
    opens both (gear 2: 20 N at full action, the fingers let go at an action of about 7).
  Ball: a sphere of radius 0.04 and mass 0.1 on slide joints along x and z and a hinge about y,
    its body at the world origin, so its joint positions are its world (x, z).
  Table: top at z = 0. Basket: the body "basket" (its origin on the table top, at the basket's
    centre; moving it moves the basket): a floor 0.02 thick and two walls 0.02 thick and 0.17
    high (top at z = 0.17), 0.20 apart inside.
  Contacts: the ball, the palm and the fingers collide with the table, the basket and each
    other (the two fingers not with each other); the arm's links pass through everything.
  Gravity on; the arm's bodies are gravity-compensated (gravcomp), the ball is not.
  Elliptic friction cones with impratio 10, so that a pinched ball does not creep out of the
  fingers under gravity.
  Timestep 0.005 (gpskit steps 10 substeps per control step, dt = 0.05).
-->
<mujoco model="basket2d">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" gravity="0 0 -9.81" cone="elliptic" impratio="10"/>
  <size memory="4M"/>
  <visual>
    <global offwidth="1280" offheight="960"/>
    <quality shadowsize="2048"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/>
  </visual>

  <default>
    <joint type="hinge" axis="0 1 0" damping="1.0" armature="0.05"/>
    <geom contype="0" conaffinity="0" friction="0.5 0.005 0.0001" rgba="0.7 0.7 0.7 1"/>
    <motor gear="1" ctrllimited="true" ctrlrange="-10 10"/>
    <default class="scene">
      <geom contype="1" conaffinity="1"/>
    </default>
    <default class="hand">
      <geom contype="2" conaffinity="1" friction="1.0 0.005 0.0001"/>
    </default>
    <default class="finger">
      <joint type="slide" axis="0 0 1" range="0 0.08" damping="3" armature="0.05" stiffness="150" springref="-0.04"/>
      <geom contype="2" conaffinity="1" friction="1.0 0.005 0.0001" type="box" size="0.04 0.03 0.01" rgba="0.85 0.55 0.15 1"/>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.55 0.5 0.45" rgb2="0.6 0.55 0.5" width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="8 2" reflectance="0"/>
  </asset>

  <worldbody>
    <light name="key" pos="0.6 -3 3" dir="0 0.7 -0.7" directional="true" diffuse="0.7 0.7 0.7"/>
    <camera name="side" pos="0.6 -2.6 0.45" xyaxes="1 0 0 0 0 1"/>

    <geom name="table" class="scene" type="box" size="1.3 0.3 0.05" pos="0.7 0 -0.05" material="table"/>

    <body name="basket" pos="1.05 0 0">
      <geom name="basket_floor" class="scene" type="box" size="0.12 0.1 0.01" pos="0 0 0.01" rgba="0.35 0.55 0.3 1"/>
      <geom name="wall_left" class="scene" type="box" size="0.01 0.1 0.085" pos="-0.11 0 0.085" rgba="0.35 0.55 0.3 1"/>
      <geom name="wall_right" class="scene" type="box" size="0.01 0.1 0.085" pos="0.11 0 0.085" rgba="0.35 0.55 0.3 1"/>
    </body>

    <body name="base" pos="0 0 0.7" gravcomp="1">
      <geom name="base" type="cylinder" size="0.06 0.05" zaxis="0 1 0" rgba="0.3 0.3 0.3 1" mass="1"/>
      <body name="link1" gravcomp="1">
        <joint name="joint1"/>
        <geom name="link1" type="capsule" fromto="0 0 0 0.7 0 0" size="0.035" mass="1" rgba="0.2 0.45 0.8 1"/>
        <body name="link2" pos="0.7 0 0" gravcomp="1">
          <joint name="joint2"/>
          <geom name="link2" type="capsule" fromto="0 0 0 0.7 0 0" size="0.035" mass="1" rgba="0.2 0.6 0.8 1"/>
          <body name="hand" pos="0.7 0 0" gravcomp="1">
            <joint name="joint3"/>
            <geom name="hand" type="capsule" fromto="0 0 0 0.11 0 0" size="0.02" mass="0.2" rgba="0.3 0.3 0.35 1"/>
            <geom name="palm" class="hand" type="box" size="0.01 0.03 0.07" pos="0.12 0 0" mass="0.1" rgba="0.3 0.3 0.35 1"/>
            <site name="wrist" pos="0.05 0 0" size="0.015" rgba="1 1 0 1"/>
            <site name="grip" pos="0.175 0 0" size="0.015" rgba="1 0 0 1"/>
            <body name="finger_r" pos="0.13 0 0" gravcomp="1">
              <joint name="finger_r" class="finger"/>
              <geom name="finger_r" class="finger" pos="0.04 0 0.01" mass="0.05"/>
            </body>
            <body name="finger_l" pos="0.13 0 0" gravcomp="1">
              <joint name="finger_l" class="finger" axis="0 0 -1"/>
              <geom name="finger_l" class="finger" pos="0.04 0 -0.01" mass="0.05"/>
            </body>
          </body>
        </body>
      </body>
    </body>

    <body name="ball">
      <joint name="ball_x" type="slide" axis="1 0 0" damping="0" armature="0"/>
      <joint name="ball_z" type="slide" axis="0 0 1" damping="0" armature="0"/>
      <joint name="ball_rot" type="hinge" axis="0 1 0" damping="0.002" armature="0"/>
      <geom name="ball" class="scene" type="sphere" size="0.04" mass="0.1" friction="1.0 0.005 0.0001" rgba="0.85 0.15 0.15 1"/>
      <site name="ball" size="0.01" rgba="1 1 1 1"/>
    </body>
  </worldbody>

  <tendon>
    <fixed name="grip">
      <joint joint="finger_r" coef="1"/>
      <joint joint="finger_l" coef="1"/>
    </fixed>
  </tendon>

  <actuator>
    <motor name="joint1" joint="joint1"/>
    <motor name="joint2" joint="joint2"/>
    <motor name="joint3" joint="joint3"/>
    <motor name="grip" tendon="grip" gear="2"/>
  </actuator>
</mujoco>
