<!--
  KUKA youBot (omnidirectional base + 5-DOF arm + two-finger gripper), primitives only.

  This file holds the robot ONLY: its single top-level body is `base_link`, so Pinocchio's
  buildModelFromMJCF (which parses just the first top-level body) sees the whole robot.
  The world (floor, table, objects, cameras) lives in remote_site/world/scene.xml, which
  <include>s this file. common/robot_model.py is the Python side of this description.

  Frames (all body frames are axis-aligned with base_link at model zero):
    base_link   origin on the floor under the platform centre, x forward, z up.
                Planar joints base_x (slide x), base_y (slide y), base_yaw (hinge z), in
                that order: the two slides act before the yaw, so their axes stay
                world-aligned and the velocity actuators take WORLD-frame velocities.
                Platform box 0.58 x 0.38 m, top at z = 0.100 m; it never touches the floor
                (wheels are collision cylinders only, not joints, and the floor's collision
                bits exclude the robot - see "Collision bits" below).
    arm mount   site `arm_base` at (0.143, 0, 0.100) in base_link (platform top).
    joint 1     yaw at the mount, axis -z (youBot convention: positive = clockwise seen
                from above).
    joint 2     d1 = 0.147 above the mount, a1 = 0.033 ahead of the joint-1 axis, axis +y.
                POSITIVE j2 TILTS THE ARM FORWARD (towards +x of the arm plane).
    joint 3     a2 = 0.155 above joint 2, axis +y (positive bends further forward).
    joint 4     a3 = 0.135 above joint 3, axis +y (positive bends further forward).
    joint 5     roll about the tool axis, axis -z of the wrist (youBot convention).
    ee          site d5 = 0.2175 beyond the joint-4 axis, between the fingertips:
                z = approach direction (out of the gripper), x = finger opening direction.
                At model zero: ee = (0.176, 0, 0.7545) in base_link, rotation = identity.

  Joint convention: model zero is the youBot "candle" pose (arm straight up, arm plane
  facing +x of the base). model = youbot - CANDLE with
  CANDLE = (2.9496, 1.13446, -2.54818, 1.78896, 2.9234) rad; axis signs follow the
  youBot's own description (j1 and j5 about -z, j2..j4 about +y), so a youBot joint
  reading maps to the model by subtracting CANDLE only. Joint ranges are the published
  youBot limits (paper Table 3) minus CANDLE.

  Gripper: two slide joints, 0 = closed (finger pads touching on the tool axis),
  0.024 m = open, each finger moves 0.024 m, so the inner gap = q_left + q_right
  (0.048 m at full open). The real youBot finger travel is 0.0115 m; it is doubled here
  so a 4 cm object fits between the open fingers.

  Arm actuators are stiff position servos with exact gravity compensation routed through
  the actuators (gravcomp + actuatorgravcomp, counted against forcerange), standing in for
  the youBot's high-ratio geared joint controllers: the static error at rest is ~0 (a
  grasped 30 g cube adds ~0.01 mrad); a moving reference lags by (kv/kp) * velocity,
  15..21 ms * velocity (7..10 mrad at 0.5 rad/s); small steps overshoot < 2.5 %.

  Base actuators: velocity servos on base_x / base_y / base_yaw taking WORLD-frame
  velocities (kv 4000 N s/m, 4000, 1200 N m s/rad); with the joints' frictionloss the
  steady state falls 0.01 m/s (0.007 rad/s) short of the command. Mass ~19.9 kg.

  Colours: the robot is neutral grey/black on purpose, so colour segmentation in the
  world (red/green/yellow objects, orange/purple obstacles, blue marker) stays unambiguous.

  Collision bits: robot geoms contype=2 conaffinity=1, so robot-robot pairs never collide
  (2 & 1 == 0) while world geoms with the MuJoCo default contype=conaffinity=1 do collide
  with the robot. The floor must use contype=4 conaffinity=1 (objects still rest on it,
  the robot does not touch it). The blue marker sphere has contype=conaffinity=0.
-->
<mujoco model="youbot">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>

  <default>
    <default class="youbot">
      <geom contype="2" conaffinity="1" condim="3" friction="1 0.005 0.0001" material="yb_grey"/>
      <joint armature="0.3" damping="0" limited="true" actuatorgravcomp="true"/>
      <position ctrllimited="true" forcelimited="true"/>
      <default class="yb_base_joint">
        <joint limited="false" armature="0" damping="0" actuatorgravcomp="false"/>
      </default>
      <default class="yb_wheel">
        <geom type="cylinder" size="0.0475 0.028" quat="0.70710678 0.70710678 0 0" material="yb_black"/>
      </default>
      <default class="yb_finger">
        <joint type="slide" range="0 0.024" armature="0.02" damping="0"/>
        <geom type="box" size="0.006 0.01 0.0325" condim="4" friction="1.5 0.02 0.001"
              solref="0.01 1" solimp="0.95 0.99 0.001" material="yb_black"/>
        <position kp="300" kv="5" ctrlrange="0 0.024" forcerange="-10 10"/>
      </default>
      <default class="yb_marker">
        <geom contype="0" conaffinity="0" group="1"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="yb_grey" rgba="0.72 0.72 0.74 1"/>
    <material name="yb_dark" rgba="0.3 0.3 0.32 1"/>
    <material name="yb_black" rgba="0.12 0.12 0.12 1"/>
    <material name="yb_marker_blue" rgba="0.1 0.2 0.9 1"/>
  </asset>

  <worldbody>
    <body name="base_link" childclass="youbot">
      <!-- frictionloss stands in for wheel grip: arm reaction forces below ~40 N (arm
           swings, light contact with the table) do not make the base creep; pressing
           the gripper hard into the table still pushes the base back slowly -->
      <joint name="base_x" class="yb_base_joint" type="slide" axis="1 0 0" frictionloss="40"/>
      <joint name="base_y" class="yb_base_joint" type="slide" axis="0 1 0" frictionloss="40"/>
      <joint name="base_yaw" class="yb_base_joint" type="hinge" axis="0 0 1" frictionloss="8"/>
      <inertial pos="0 0 0.07" mass="15.5" diaginertia="0.20 0.45 0.63"/>
      <!-- platform: 0.58 x 0.38 footprint, z 0.06 .. 0.10 -->
      <geom name="base_platform" type="box" pos="0 0 0.08" size="0.29 0.19 0.02" material="yb_dark"/>
      <!-- chassis between the wheels, z 0.02 .. 0.06 (2 cm floor clearance) -->
      <geom name="base_chassis" type="box" pos="0 0 0.04" size="0.29 0.115 0.02" material="yb_black"/>
      <!-- mecanum wheels (radius 0.0475), collision/visual only, no joints -->
      <geom name="wheel_fl" class="yb_wheel" pos="0.228 0.158 0.0475"/>
      <geom name="wheel_fr" class="yb_wheel" pos="0.228 -0.158 0.0475"/>
      <geom name="wheel_bl" class="yb_wheel" pos="-0.228 0.158 0.0475"/>
      <geom name="wheel_br" class="yb_wheel" pos="-0.228 -0.158 0.0475"/>
      <!-- arm mount plate on the platform top -->
      <geom name="arm_mount" type="cylinder" pos="0.143 0 0.105" size="0.07 0.005" material="yb_black"/>
      <site name="arm_base" pos="0.143 0 0.1" size="0.01" rgba="1 1 1 0.3"/>

      <body name="arm_link_1" gravcomp="1" pos="0.143 0 0.1">
        <joint name="arm_joint_1" type="hinge" axis="0 0 -1" range="-2.9395308 2.89054"/>
        <inertial pos="0.01 0 0.07" mass="1.4" diaginertia="0.004 0.004 0.003"/>
        <geom name="arm_link_1_col" type="cylinder" pos="0 0 0.0575" size="0.06 0.0425"/>
        <geom name="arm_link_1_shoulder" type="box" pos="0.02 0 0.13" size="0.05 0.045 0.03" material="yb_dark"/>

        <body name="arm_link_2" gravcomp="1" pos="0.033 0 0.147">
          <joint name="arm_joint_2" type="hinge" axis="0 1 0" range="-1.1243908 1.48353"/>
          <inertial pos="0 0 0.075" mass="1.15" diaginertia="0.0025 0.0025 0.0006"/>
          <geom name="arm_link_2_col" type="capsule" pos="0 0 0.0775" size="0.035 0.0775" material="yb_dark"/>

          <body name="arm_link_3" gravcomp="1" pos="0 0 0.155">
            <joint name="arm_joint_3" type="hinge" axis="0 1 0" range="-2.47837 2.532472"/>
            <inertial pos="0 0 0.065" mass="0.9" diaginertia="0.0015 0.0015 0.0004"/>
            <geom name="arm_link_3_col" type="capsule" pos="0 0 0.0675" size="0.03 0.0675" material="yb_dark"/>

            <body name="arm_link_4" gravcomp="1" pos="0 0 0.135">
              <joint name="arm_joint_4" type="hinge" axis="0 1 0" range="-1.7668361 1.64024" armature="0.1"/>
              <inertial pos="0 0 0.04" mass="0.5" diaginertia="0.0005 0.0005 0.0003"/>
              <geom name="arm_link_4_col" type="capsule" pos="0 0 0.035" size="0.028 0.035" material="yb_dark"/>
              <!-- tracking marker: blue sphere on a stalk at the wrist's -y side (rigid
                   with link 4, so it does not spin with joint 5); never collides -->
              <geom name="marker_stalk" class="yb_marker" type="cylinder" pos="0 -0.032 0.045"
                    quat="0.70710678 0.70710678 0 0" size="0.006 0.008" material="yb_black"/>
              <geom name="marker_sphere" class="yb_marker" type="sphere" pos="0 -0.058 0.045" size="0.02"
                    material="yb_marker_blue"/>
              <site name="marker" pos="0 -0.058 0.045" size="0.005" rgba="0.1 0.2 0.9 1"/>

              <body name="arm_link_5" gravcomp="1" pos="0 0 0.075">
                <joint name="arm_joint_5" type="hinge" axis="0 0 -1" range="-2.812781 2.71819" armature="0.03"/>
                <inertial pos="0 0 0.06" mass="0.35" diaginertia="0.0004 0.0004 0.0003"/>
                <geom name="wrist_col" type="cylinder" pos="0 0 0.03" size="0.028 0.03"/>
                <geom name="palm_col" type="box" pos="0 0 0.075" size="0.045 0.025 0.015" material="yb_black"/>
                <site name="ee" pos="0 0 0.1425" size="0.006" rgba="1 0 0 0.5"/>

                <!-- fingers: inner pad face at x = +q (left) / -q (right); 0 = closed -->
                <body name="gripper_finger_left" gravcomp="1" pos="0 0 0.09">
                  <joint name="gripper_finger_left" class="yb_finger" axis="1 0 0"/>
                  <inertial pos="0.006 0 0.0325" mass="0.03" diaginertia="1e-5 1e-5 1e-5"/>
                  <geom name="gripper_finger_left_col" class="yb_finger" pos="0.006 0 0.0325"/>
                </body>
                <body name="gripper_finger_right" gravcomp="1" pos="0 0 0.09">
                  <joint name="gripper_finger_right" class="yb_finger" axis="-1 0 0"/>
                  <inertial pos="-0.006 0 0.0325" mass="0.03" diaginertia="1e-5 1e-5 1e-5"/>
                  <geom name="gripper_finger_right_col" class="yb_finger" pos="-0.006 0 0.0325"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <!-- base: WORLD-frame planar velocity servos. Time constant ~ mass / kv ~ 5 ms (force
         limited while accelerating: ~20 m/s^2); the joint frictionloss leaves a constant
         steady-state shortfall of 40 N / kv = 0.01 m/s (1.3 % at 0.8 m/s) and
         8 / 1200 = 0.007 rad/s in yaw. -->
    <velocity name="base_x_vel" joint="base_x" kv="4000" ctrlrange="-1.5 1.5" forcerange="-400 400"/>
    <velocity name="base_y_vel" joint="base_y" kv="4000" ctrlrange="-1.5 1.5" forcerange="-400 400"/>
    <velocity name="base_yaw_vel" joint="base_yaw" kv="1200" ctrlrange="-3 3" forcerange="-150 150"/>

    <!-- arm: position servos, kv ~ critical damping at the largest joint inertia
         (armature + links: j1 0.55, j2 0.5, j3 0.36, j4 0.11, j5 0.03 kg m^2) -->
    <position name="arm_joint_1_pos" class="youbot" joint="arm_joint_1" kp="5000" kv="105"
              ctrlrange="-2.9395308 2.89054" forcerange="-40 40"/>
    <position name="arm_joint_2_pos" class="youbot" joint="arm_joint_2" kp="5000" kv="100"
              ctrlrange="-1.1243908 1.48353" forcerange="-40 40"/>
    <position name="arm_joint_3_pos" class="youbot" joint="arm_joint_3" kp="5000" kv="85"
              ctrlrange="-2.47837 2.532472" forcerange="-30 30"/>
    <position name="arm_joint_4_pos" class="youbot" joint="arm_joint_4" kp="2000" kv="30"
              ctrlrange="-1.7668361 1.64024" forcerange="-15 15"/>
    <position name="arm_joint_5_pos" class="youbot" joint="arm_joint_5" kp="500" kv="8"
              ctrlrange="-2.812781 2.71819" forcerange="-5 5"/>

    <position name="gripper_finger_left_pos" class="yb_finger" joint="gripper_finger_left"/>
    <position name="gripper_finger_right_pos" class="yb_finger" joint="gripper_finger_right"/>
  </actuator>
</mujoco>
