<!--
  teledemo's built-in navigation scene, from MJCF primitives: a differential-drive base in
  a walled room with a few obstacles. The base moves on planar joints (x, y, yaw) driven by
  velocity servos, which the driver sets from the commanded linear and angular velocity:
  the unicycle model a diff-drive base follows, with real collisions against the walls.
-->
<mujoco model="teledemo_room_base">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.00208333" integrator="implicitfast"/>

  <visual>
    <global offwidth="1280" offheight="960"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
  </visual>

  <asset>
    <texture name="floor_tex" type="2d" builtin="checker" rgb1="0.55 0.55 0.52" rgb2="0.45 0.45 0.42" width="256" height="256"/>
    <material name="floor_mat" texture="floor_tex" texrepeat="8 8"/>
    <material name="wall_mat" rgba="0.78 0.76 0.72 1"/>
    <material name="obstacle_mat" rgba="0.25 0.45 0.70 1"/>
    <material name="base_mat" rgba="0.85 0.30 0.15 1"/>
    <material name="wheel_mat" rgba="0.12 0.12 0.12 1"/>
  </asset>

  <worldbody>
    <light name="key" pos="0 0 4" dir="0 0 -1" diffuse="0.6 0.6 0.6" castshadow="false"/>
    <geom name="floor" type="box" size="3 3 0.01" pos="0 0 -0.01" material="floor_mat"/>
    <geom name="wall_n" type="box" size="3 0.05 0.3" pos="0 3 0.3" material="wall_mat"/>
    <geom name="wall_s" type="box" size="3 0.05 0.3" pos="0 -3 0.3" material="wall_mat"/>
    <geom name="wall_e" type="box" size="0.05 3 0.3" pos="3 0 0.3" material="wall_mat"/>
    <geom name="wall_w" type="box" size="0.05 3 0.3" pos="-3 0 0.3" material="wall_mat"/>
    <geom name="crate" type="box" size="0.3 0.3 0.3" pos="1.5 1.0 0.3" material="obstacle_mat"/>
    <geom name="pillar" type="cylinder" size="0.2 0.5" pos="-1.2 1.5 0.5" material="obstacle_mat"/>
    <geom name="shelf" type="box" size="0.8 0.2 0.4" pos="0.5 -1.8 0.4" material="obstacle_mat"/>
    <camera name="top" pos="0 0 7" xyaxes="1 0 0 0 1 0" fovy="50"/>

    <body name="base" pos="0 0 0.1">
      <joint name="base_x" type="slide" axis="1 0 0" damping="0"/>
      <joint name="base_y" type="slide" axis="0 1 0" damping="0"/>
      <joint name="base_yaw" type="hinge" axis="0 0 1" damping="0"/>
      <geom name="chassis" type="box" size="0.25 0.18 0.06" material="base_mat" mass="10"/>
      <geom type="cylinder" size="0.08 0.02" pos="0 0.2 -0.02" zaxis="0 1 0" material="wheel_mat" contype="0" conaffinity="0"/>
      <geom type="cylinder" size="0.08 0.02" pos="0 -0.2 -0.02" zaxis="0 1 0" material="wheel_mat" contype="0" conaffinity="0"/>
      <geom type="box" size="0.04 0.06 0.04" pos="0.21 0 0.09" material="wheel_mat" contype="0" conaffinity="0"/>
      <camera name="front" pos="0.26 0 0.15" xyaxes="0 -1 0 0.2 0 1" fovy="70"/>
      <site name="base_site" pos="0 0 0" size="0.01"/>
    </body>
  </worldbody>

  <actuator>
    <velocity name="vx" joint="base_x" kv="400" forcerange="-400 400"/>
    <velocity name="vy" joint="base_y" kv="400" forcerange="-400 400"/>
    <velocity name="wz" joint="base_yaw" kv="100" forcerange="-100 100"/>
  </actuator>
</mujoco>
