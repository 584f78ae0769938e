<!--
  UR10 (CB-series) arm. Kinematic chain from Universal Robots' published Denavit-Hartenberg
  table (see README.md in this folder for the source of every number). Body i carries joint i
  and sits at DH frame i-1; its child sits at (a_i, 0, d_i) rotated by alpha_i about x, so the
  flange site is exactly DH frame 6. Link radii and the split of the arm's mass between links
  are approximations, not published figures.
-->
<mujoco model="ur10">
  <compiler angle="degree" autolimits="true"/>

  <default>
    <default class="ur10">
      <joint axis="0 0 1" range="-360 360"/>
      <geom type="capsule" contype="1" conaffinity="0" condim="1" material="aluminium"/>
      <site group="4" size="0.01" rgba="1 0 0 1"/>
      <!-- A rotary joint cap: a cylinder along the joint axis; its mass is counted in its link. -->
      <default class="cap">
        <geom type="cylinder" mass="0" material="cap"/>
      </default>
      <!-- Held joints (1, 4, 5, 6): stiff position servos at the home pose. -->
      <default class="hold">
        <position kp="4000" kv="400" ctrlrange="-6.2832 6.2832"/>
      </default>
      <!-- Task joints (2, 3): velocity servos; ctrl is the commanded speed in rad/s. -->
      <default class="speed">
        <velocity kv="2000" ctrlrange="-0.5 0.5"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="aluminium" rgba="0.82 0.84 0.86 1" specular="0.3" shininess="0.3"/>
    <material name="cap" rgba="0.25 0.42 0.62 1" specular="0.2" shininess="0.2"/>
    <material name="base" rgba="0.45 0.47 0.5 1"/>
  </asset>

  <worldbody>
    <!-- DH frame 0: the mounting face, z up. The base is fixed to the world. -->
    <body name="base" childclass="ur10">
      <geom name="base" type="cylinder" size="0.09 0.035" pos="0 0 0.035" mass="4.0" material="base"/>
      <body name="shoulder_link" gravcomp="1">
        <joint name="shoulder_pan_joint"/>
        <geom name="shoulder" type="cylinder" size="0.075 0.03" pos="0 0 0.1" mass="7.0"/>
        <!-- DH row 1: d1 = 0.1273, alpha1 = 90 deg. -->
        <body name="upper_arm_link" pos="0 0 0.1273" axisangle="1 0 0 90" gravcomp="1">
          <joint name="shoulder_lift_joint"/>
          <geom name="shoulder_cap" class="cap" size="0.08 0.09"/>
          <geom name="upper_arm" size="0.06" fromto="-0.07 0 0 -0.542 0 0" mass="10.0"/>
          <!-- DH row 2: a2 = -0.612. -->
          <body name="forearm_link" pos="-0.612 0 0" gravcomp="1">
            <joint name="elbow_joint"/>
            <geom name="elbow_cap" class="cap" size="0.065 0.08"/>
            <geom name="forearm" size="0.045" fromto="-0.06 0 0 -0.52 0 0" mass="4.5"/>
            <!-- DH row 3: a3 = -0.5723. -->
            <body name="wrist_1_link" pos="-0.5723 0 0" gravcomp="1">
              <joint name="wrist_1_joint"/>
              <geom name="wrist_1_cap" class="cap" size="0.05 0.06"/>
              <geom name="wrist_1" type="cylinder" size="0.045 0.05" pos="0 0 0.11" mass="1.3"/>
              <!-- DH row 4: d4 = 0.163941, alpha4 = 90 deg. -->
              <body name="wrist_2_link" pos="0 0 0.163941" axisangle="1 0 0 90" gravcomp="1">
                <joint name="wrist_2_joint"/>
                <geom name="wrist_2" type="cylinder" size="0.045 0.05" pos="0 0 0.05" mass="1.3"/>
                <!-- DH row 5: d5 = 0.1157, alpha5 = -90 deg. -->
                <body name="wrist_3_link" pos="0 0 0.1157" axisangle="1 0 0 -90" gravcomp="1">
                  <joint name="wrist_3_joint"/>
                  <geom name="wrist_3" type="cylinder" size="0.04 0.04" pos="0 0 0.05" mass="0.8"/>
                  <!-- DH row 6: d6 = 0.0922; the tool flange, DH frame 6. -->
                  <site name="flange" pos="0 0 0.0922"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="shoulder_pan" class="hold" joint="shoulder_pan_joint"/>
    <velocity name="shoulder_lift" class="speed" joint="shoulder_lift_joint"/>
    <velocity name="elbow" class="speed" joint="elbow_joint"/>
    <position name="wrist_1" class="hold" joint="wrist_1_joint"/>
    <position name="wrist_2" class="hold" joint="wrist_2_joint"/>
    <position name="wrist_3" class="hold" joint="wrist_3_joint"/>
  </actuator>
</mujoco>
