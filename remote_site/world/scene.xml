<!--
  farside remote-site world: the youBot (included, robot only, first top-level body) in
  front of a low table with a static workpiece plate and three graspable cubes, a few
  static floor obstacles, a side camera (`main`, Kinect-like) and an `overhead` camera.

  Collision bits (see common/robot/youbot.xml): robot geoms are contype=2 conaffinity=1.
  World geoms keep the default contype=conaffinity=1, so they collide with the robot and
  with each other; only the floor is contype=4 conaffinity=1, so objects rest on it but
  the robot (held at fixed height by its planar joints) never touches it.

  Layout (world frame = base frame at the start pose, x forward, z up):
    table top   x 0.33 .. 0.73, y -0.35 .. 0.35, top surface z = 0.11
    workpiece   static plate 0.08 x 0.16 x 0.004, centre (0.47, 0), top z = 0.114
    cubes       3.5 cm, 30 g, resting on the table (centre z = 0.1275), each yawed to face
                the joint-1 axis: red (0.38, -0.15), yellow (0.40, 0), green (0.38, 0.15).
    reach       top-down grasps reach the cubes only at table height; lifting them, or
                reaching the plate, needs the approach tilted 20..45 deg forward (the
                joint-4 limit of 1.64 rad stops the wrist bending straight down higher up).
    obstacles   static boxes >= 1.3 m from the robot
-->
<mujoco model="farside_remote_scene">
  <include file="../../common/robot/youbot.xml"/>

  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>

  <visual>
    <quality offsamples="0" shadowsize="0"/>
    <global offwidth="1280" offheight="960"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0.05 0.05 0.05"/>
  </visual>

  <asset>
    <material name="floor_mat" rgba="0.62 0.62 0.6 1"/>
    <material name="table_mat" rgba="0.55 0.4 0.25 1"/>
    <material name="workpiece_mat" rgba="0.9 0.9 0.85 1"/>
    <material name="red_mat" rgba="0.9 0.1 0.1 1"/>
    <material name="green_mat" rgba="0.1 0.8 0.15 1"/>
    <material name="yellow_mat" rgba="0.95 0.85 0.05 1"/>
    <material name="orange_mat" rgba="1.0 0.45 0.0 1"/>
    <material name="purple_mat" rgba="0.55 0.1 0.6 1"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0.5 -0.5 3" dir="0 0.2 -1" directional="true" castshadow="false"
           diffuse="0.6 0.6 0.6" specular="0.1 0.1 0.1"/>
    <geom name="floor" type="plane" size="5 5 0.05" material="floor_mat" contype="4" conaffinity="1"/>

    <!-- low table; the top slab (z 0.08 .. 0.11) is low enough that the platform
         (top z 0.10) hits its edge rather than sliding under it -->
    <body name="table" pos="0.53 0 0">
      <geom name="table_top" type="box" pos="0 0 0.095" size="0.2 0.35 0.015" material="table_mat"/>
      <geom name="table_leg_1" type="box" pos="0.18 0.33 0.04" size="0.015 0.015 0.04" material="table_mat"/>
      <geom name="table_leg_2" type="box" pos="0.18 -0.33 0.04" size="0.015 0.015 0.04" material="table_mat"/>
      <geom name="table_leg_3" type="box" pos="-0.18 0.33 0.04" size="0.015 0.015 0.04" material="table_mat"/>
      <geom name="table_leg_4" type="box" pos="-0.18 -0.33 0.04" size="0.015 0.015 0.04" material="table_mat"/>
      <site name="table_top_centre" pos="0 0 0.11" size="0.005" rgba="1 1 1 0"/>
    </body>

    <!-- static workpiece plate on the table (the place target) -->
    <body name="workpiece" pos="0.47 0 0.112">
      <geom name="workpiece" type="box" size="0.04 0.08 0.002" material="workpiece_mat"/>
    </body>

    <!-- graspable cubes (free joints), 3.5 cm, 30 g. Each is turned to face the arm's
         joint-1 axis (x = 0.143) so a 5-DOF grasp in the arm plane meets flat faces. -->
    <body name="object_red" pos="0.38 -0.15 0.1275" quat="0.96046348 0 0 -0.278406">
      <freejoint name="object_red_joint"/>
      <geom name="object_red" type="box" size="0.0175 0.0175 0.0175" mass="0.03" friction="1 0.01 0.001"
            condim="4" material="red_mat"/>
    </body>
    <body name="object_yellow" pos="0.40 0 0.1275">
      <freejoint name="object_yellow_joint"/>
      <geom name="object_yellow" type="box" size="0.0175 0.0175 0.0175" mass="0.03" friction="1 0.01 0.001"
            condim="4" material="yellow_mat"/>
    </body>
    <body name="object_green" pos="0.38 0.15 0.1275" quat="0.96046348 0 0 0.278406">
      <freejoint name="object_green_joint"/>
      <geom name="object_green" type="box" size="0.0175 0.0175 0.0175" mass="0.03" friction="1 0.01 0.001"
            condim="4" material="green_mat"/>
    </body>

    <!-- static floor obstacles, all >= 1.3 m from the robot start -->
    <body name="obstacle_1" pos="1.6 0.9 0.15">
      <geom name="obstacle_1" type="box" size="0.15 0.15 0.15" material="orange_mat"/>
    </body>
    <body name="obstacle_2" pos="-1.3 -0.9 0.175">
      <geom name="obstacle_2" type="box" size="0.2 0.125 0.175" material="purple_mat"/>
    </body>
    <body name="obstacle_3" pos="-1.1 1.4 0.125">
      <geom name="obstacle_3" type="box" size="0.25 0.1 0.125" material="orange_mat"/>
    </body>

    <!-- side camera, Kinect-like (fovy 58 deg) on the robot's right (-y) side, 1.34 m from
         the table centre, looking along +y and tilted 25.7 deg down at (0.33, 0, 0.32) -->
    <camera name="main" mode="fixed" pos="0.33 -1.1 0.85" xyaxes="1 0 0 0 0.4341 0.9009" fovy="58"/>
    <!-- straight down on the floor around the robot (image x = world x, image up = world y) -->
    <camera name="overhead" mode="fixed" pos="0.3 0 4.0" xyaxes="1 0 0 0 1 0" fovy="60"/>
  </worldbody>
</mujoco>
