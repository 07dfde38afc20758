<!--
  teledemo's built-in pick-and-place scene, written from MJCF primitives so that
  nothing is downloaded: a 6-DOF arm with a parallel gripper, a table and a cube.
  The arm bodies carry gravcomp so that position servos track without sag.
-->
<mujoco model="teledemo_arm_table">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.00208333" integrator="implicitfast" cone="elliptic" impratio="10" noslip_iterations="3"/>

  <visual>
    <global offwidth="1280" offheight="960"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0.1 0.1 0.1"/>
  </visual>

  <asset>
    <texture name="floor_tex" type="2d" builtin="checker" rgb1="0.30 0.32 0.35" rgb2="0.24 0.26 0.29" width="256" height="256"/>
    <material name="floor_mat" texture="floor_tex" texrepeat="6 6"/>
    <material name="table_mat" rgba="0.62 0.48 0.34 1"/>
    <material name="link_mat" rgba="0.85 0.86 0.88 1"/>
    <material name="joint_mat" rgba="0.20 0.22 0.26 1"/>
    <material name="finger_mat" rgba="0.15 0.15 0.17 1"/>
    <material name="cube_mat" rgba="0.85 0.15 0.12 1"/>
    <material name="bin_mat" rgba="0.15 0.45 0.80 1"/>
  </asset>

  <default>
    <!-- The servos' damping is the joints', not the actuators' kv: MuJoCo integrates joint
         damping implicitly, while kv inside a clamped forcerange turned a fast stop into a
         bang-bang limit cycle (the elbow flipping +-150 N m every step and creeping away). -->
    <joint damping="30" armature="0.05"/>
    <geom condim="4" friction="1.2 0.02 0.001" solref="0.01 1"/>
    <position kp="1000" forcerange="-150 150"/>
    <default class="finger">
      <joint type="slide" damping="5" armature="0.01" range="0 0.04"/>
      <position kp="400" kv="20" forcerange="-25 25" ctrlrange="0 0.04"/>
      <geom type="box" material="finger_mat" friction="2 0.05 0.001" mass="0.05" solref="0.004 1" solimp="0.95 0.99 0.001"/>
    </default>
  </default>

  <worldbody>
    <light name="key" pos="0.4 -0.6 1.8" dir="-0.2 0.3 -1" diffuse="0.6 0.6 0.6" castshadow="false"/>
    <geom name="floor" type="box" size="3 3 0.01" pos="0 0 -0.76" material="floor_mat"/>
    <body name="table" pos="0.35 0 -0.025">
      <geom name="table_top" type="box" size="0.55 0.6 0.025" material="table_mat"/>
      <geom type="box" size="0.03 0.03 0.35" pos="0.5 0.55 -0.375" material="table_mat"/>
      <geom type="box" size="0.03 0.03 0.35" pos="0.5 -0.55 -0.375" material="table_mat"/>
      <geom type="box" size="0.03 0.03 0.35" pos="-0.5 0.55 -0.375" material="table_mat"/>
      <geom type="box" size="0.03 0.03 0.35" pos="-0.5 -0.55 -0.375" material="table_mat"/>
    </body>
    <body name="workspace_center" pos="0.35 0 0.05"/>
    <camera name="front" pos="1.0 0 0.55" mode="targetbody" target="workspace_center" fovy="50"/>
    <camera name="top" pos="0.35 0 1.4" xyaxes="0 -1 0 1 0 0" fovy="55"/>

    <body name="bin" pos="0.30 0.28 0">
      <geom type="box" size="0.08 0.08 0.004" pos="0 0 0.004" material="bin_mat"/>
      <geom type="box" size="0.08 0.004 0.03" pos="0 0.078 0.03" material="bin_mat"/>
      <geom type="box" size="0.08 0.004 0.03" pos="0 -0.078 0.03" material="bin_mat"/>
      <geom type="box" size="0.004 0.08 0.03" pos="0.078 0 0.03" material="bin_mat"/>
      <geom type="box" size="0.004 0.08 0.03" pos="-0.078 0 0.03" material="bin_mat"/>
    </body>

    <body name="cube" pos="0.40 0 0.02">
      <freejoint name="cube_free"/>
      <geom name="cube" type="box" size="0.02 0.02 0.02" material="cube_mat" mass="0.05"/>
    </body>

    <body name="base" pos="0 0 0">
      <geom type="cylinder" size="0.07 0.03" pos="0 0 0.03" material="joint_mat"/>
      <body name="waist_link" pos="0 0 0.06" gravcomp="1">
        <joint name="waist" axis="0 0 1" range="-2.8 2.8"/>
        <geom type="cylinder" size="0.055 0.04" pos="0 0 0.04" material="link_mat" mass="1"/>
        <body name="upper_arm" pos="0 0 0.09" gravcomp="1">
          <joint name="shoulder" axis="0 1 0" range="-1.8 1.8"/>
          <geom type="cylinder" size="0.045 0.05" zaxis="0 1 0" material="joint_mat" mass="0.4"/>
          <geom type="capsule" fromto="0 0 0 0 0 0.28" size="0.035" material="link_mat" mass="0.8"/>
          <body name="forearm" pos="0 0 0.28" gravcomp="1">
            <joint name="elbow" axis="0 1 0" range="-2.4 1.6"/>
            <geom type="cylinder" size="0.04 0.045" zaxis="0 1 0" material="joint_mat" mass="0.3"/>
            <geom type="capsule" fromto="0 0 0 0.24 0 0" size="0.03" material="link_mat" mass="0.6"/>
            <body name="forearm_link" pos="0.12 0 0" gravcomp="1">
              <joint name="forearm_roll" axis="1 0 0" range="-2.8 2.8"/>
              <geom type="cylinder" size="0.032 0.02" zaxis="1 0 0" material="joint_mat" mass="0.1"/>
              <body name="wrist" pos="0.12 0 0" gravcomp="1">
                <joint name="wrist_pitch" axis="0 1 0" range="-2.0 2.0"/>
                <geom type="cylinder" size="0.03 0.035" zaxis="0 1 0" material="joint_mat" mass="0.2"/>
                <body name="hand" pos="0.05 0 0" gravcomp="1">
                  <joint name="wrist_roll" axis="1 0 0" range="-2.8 2.8"/>
                  <geom type="box" size="0.02 0.055 0.025" pos="0.02 0 0" material="link_mat" mass="0.2"/>
                  <camera name="wrist" pos="0.0 0 0.06" xyaxes="0 -1 0 0.45 0 0.9" fovy="70"/>
                  <body name="left_finger" pos="0.06 0 0" gravcomp="1">
                    <joint name="left_finger" class="finger" axis="0 1 0"/>
                    <geom class="finger" size="0.025 0.006 0.015" pos="0.025 0.006 0"/>
                  </body>
                  <body name="right_finger" pos="0.06 0 0" gravcomp="1">
                    <joint name="right_finger" class="finger" axis="0 -1 0"/>
                    <geom class="finger" size="0.025 0.006 0.015" pos="0.025 -0.006 0"/>
                  </body>
                  <site name="ee" pos="0.09 0 0" size="0.006" rgba="0.1 0.9 0.2 0.6"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <!-- the wrist's hub sits inside the forearm's capsule end: they are one joint, not a collision -->
    <exclude body1="forearm" body2="wrist"/>
    <exclude body1="hand" body2="left_finger"/>
    <exclude body1="hand" body2="right_finger"/>
    <exclude body1="left_finger" body2="right_finger"/>
  </contact>

  <actuator>
    <position name="waist" joint="waist" ctrlrange="-2.8 2.8"/>
    <position name="shoulder" joint="shoulder" ctrlrange="-1.8 1.8"/>
    <position name="elbow" joint="elbow" ctrlrange="-2.4 1.6"/>
    <position name="forearm_roll" joint="forearm_roll" ctrlrange="-2.8 2.8"/>
    <position name="wrist_pitch" joint="wrist_pitch" ctrlrange="-2.0 2.0"/>
    <position name="wrist_roll" joint="wrist_roll" ctrlrange="-2.8 2.8"/>
    <position name="left_finger" joint="left_finger" class="finger"/>
    <position name="right_finger" joint="right_finger" class="finger"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="0.40 0 0.02 1 0 0 0 0 0.437 -0.169 0 1.302 0 0.04 0.04"
         ctrl="0 0.437 -0.169 0 1.302 0 0.04 0.04"/>
  </keyframe>
</mujoco>
