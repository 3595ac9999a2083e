<!--
  KUKA LBR iiwa 14 R820 with a two-pad force-controlled hand, written for torchmosaic.

  Written from published numbers; no file was copied. Sources (see the project's
  shared/reference/iiwa14-parameters.md):
    [M] mujoco_menagerie kuka_iiwa_14 (BSD-3, derived from Drake): flange site, home pose,
        contact exclusions;
    [D] Drake v1.27.0 iiwa_description (BSD-3): link offsets, joint axes and ranges, masses,
        CoM, inertia diagonals, torque limits 320/320/176/176/110/40/40 N·m, damping
        0.5 N·m·s/rad, gear ratios and rotor inertias (armature = G^2 J, an estimate);
    [S] IFL-CAMP/iiwa_stack (BSD-2) and [P] pytorch_kinematics tests: cross-checks.
  Collision capsules are estimates enclosing the link meshes (reference table section 5).

  The hand (not a KUKA part) stands in for the paper's Barrett hand: a palm on the flange and
  two fingers on slide joints that close along the flange x axis, each driven by a force motor
  (N) and carrying a touch sensor on its pad. `grasp_site` lies between the pads on the flange
  axis, where the cap axis should be.
  Same file is loaded by MuJoCo (scene) and by pytorch-kinematics (torchmosaic.robot.kinematics).
-->
<mujoco model="iiwa14_hand">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="iiwa">
      <joint axis="0 0 1" damping="0.5"/>
      <geom type="capsule" contype="1" conaffinity="1" rgba="0.9 0.5 0.1 1" group="2"/>
      <default class="j1234"><joint armature="3.382"/></default>
      <default class="j5"><joint armature="1.321"/></default>
      <default class="j67"><joint armature="1.162"/></default>
    </default>
    <default class="hand">
      <geom contype="1" conaffinity="1" rgba="0.25 0.25 0.28 1" group="2"/>
      <default class="finger">
        <joint type="slide" damping="20" armature="0.1" range="0 0.045"/>
      </default>
      <default class="pad">
        <geom type="box" size="0.004 0.012 0.011" friction="0.8 0.02 0.0001" condim="4"
              solref="0.004 1" solimp="0.99 0.999 0.001" rgba="0.15 0.6 0.9 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="base" childclass="iiwa">
      <inertial pos="-0.1 0 0.07" mass="5" diaginertia="0.05 0.06 0.03"/>
      <geom name="base_geom" type="cylinder" size="0.12 0.07875" pos="0 0 0.07875"/>
      <body name="link1" pos="0 0 0.1575">
        <inertial pos="0 -0.03 0.12" mass="5.76" diaginertia="0.033 0.0333 0.0123"/>
        <joint name="joint1" class="j1234" range="-2.96706 2.96706"/>
        <geom name="link1_geom" fromto="0 0 0.03 0 -0.03 0.2025" size="0.091"/>
        <body name="link2" pos="0 0 0.2025" quat="0 0 0.707107 0.707107">
          <inertial pos="0.0003 0.059 0.042" mass="6.35" diaginertia="0.0305 0.011 0.0304"/>
          <joint name="joint2" class="j1234" range="-2.0944 2.0944"/>
          <geom name="link2_geom" fromto="0 0 0.04 0 0.14 0" size="0.095"/>
          <body name="link3" pos="0 0.2045 0" quat="0 0 0.707107 0.707107">
            <inertial pos="0 0.03 0.13" mass="3.5" diaginertia="0.025 0.0238 0.0076"/>
            <joint name="joint3" class="j1234" range="-2.96706 2.96706"/>
            <geom name="link3_geom" fromto="0 0 0.035 0 0.04 0.2155" size="0.080"/>
            <body name="link4" pos="0 0 0.2155" quat="0.707107 0.707107 0 0">
              <inertial pos="0 0.067 0.034" mass="3.5" diaginertia="0.017 0.006 0.0164"/>
              <joint name="joint4" class="j1234" range="-2.0944 2.0944"/>
              <geom name="link4_geom" fromto="0 0 0.04 0 0.14 0" size="0.081"/>
              <body name="link5" pos="0 0.1845 0" quat="0 0 0.707107 0.707107">
                <inertial pos="0.0001 0.021 0.076" mass="3.5" diaginertia="0.01 0.0087 0.00449"/>
                <joint name="joint5" class="j5" range="-2.96706 2.96706"/>
                <geom name="link5_geom" fromto="0 0 0.02 0 0.044 0.2" size="0.072"/>
                <body name="link6" pos="0 0 0.2155" quat="0.707107 0.707107 0 0">
                  <inertial pos="0 0.0006 0.0004" mass="1.8" diaginertia="0.0049 0.0047 0.0036"/>
                  <joint name="joint6" class="j67" range="-2.0944 2.0944"/>
                  <geom name="link6_geom" fromto="0 -0.015 0 0 0.02 0" size="0.080"/>
                  <body name="link7" pos="0 0.081 0" quat="0 0 0.707107 0.707107">
                    <inertial pos="0 0 0.02" mass="1.2" diaginertia="0.001 0.001 0.001"/>
                    <joint name="joint7" class="j67" range="-3.05433 3.05433"/>
                    <geom name="link7_geom" type="cylinder" size="0.052 0.0275" pos="0 0 0.0175"/>
                    <site name="attachment_site" pos="0 0 0.045"/>
                    <!-- the hand, bolted to the flange -->
                    <body name="hand" pos="0 0 0.045" childclass="hand">
                      <inertial pos="0 0 0.02" mass="0.6" diaginertia="0.0006 0.0006 0.0004"/>
                      <geom name="palm" type="cylinder" size="0.045 0.015" pos="0 0 0.015"/>
                      <geom name="palm_bar" type="box" size="0.065 0.014 0.006" pos="0 0 0.036"/>
                      <site name="grasp_site" pos="0 0 0.098" size="0.004" rgba="1 0 0 1"/>
                      <body name="finger_left" pos="-0.055 0 0.042">
                        <inertial pos="0 0 0.03" mass="0.05" diaginertia="2e-5 2e-5 5e-6"/>
                        <joint name="finger_left" class="finger" axis="1 0 0"/>
                        <geom name="finger_left_link" type="box" size="0.005 0.010 0.025" pos="-0.004 0 0.025"/>
                        <geom name="pad_left" class="pad" pos="0.004 0 0.056"/>
                        <site name="pad_left" type="box" size="0.006 0.014 0.013" pos="0.004 0 0.056" rgba="0 0 0 0"/>
                      </body>
                      <body name="finger_right" pos="0.055 0 0.042" quat="0 0 0 1">
                        <inertial pos="0 0 0.03" mass="0.05" diaginertia="2e-5 2e-5 5e-6"/>
                        <joint name="finger_right" class="finger" axis="1 0 0"/>
                        <geom name="finger_right_link" type="box" size="0.005 0.010 0.025" pos="-0.004 0 0.025"/>
                        <geom name="pad_right" class="pad" pos="0.004 0 0.056"/>
                        <site name="pad_right" type="box" size="0.006 0.014 0.013" pos="0.004 0 0.056" rgba="0 0 0 0"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <!-- [M]: base-link1 always touch (base is welded); link5-link7 touch at |q6| >= ~90 deg -->
    <exclude body1="base" body2="link1"/>
    <exclude body1="base" body2="link2"/>
    <exclude body1="base" body2="link3"/>
    <exclude body1="link1" body2="link3"/>
    <exclude body1="link3" body2="link5"/>
    <exclude body1="link4" body2="link7"/>
    <exclude body1="link5" body2="link7"/>
    <exclude body1="link6" body2="hand"/>
    <exclude body1="link7" body2="finger_left"/>
    <exclude body1="link7" body2="finger_right"/>
    <exclude body1="finger_left" body2="finger_right"/>
  </contact>

  <actuator>
    <!-- torque-controlled arm; limits from [D] -->
    <motor name="joint1" joint="joint1" ctrlrange="-320 320" forcerange="-320 320"/>
    <motor name="joint2" joint="joint2" ctrlrange="-320 320" forcerange="-320 320"/>
    <motor name="joint3" joint="joint3" ctrlrange="-176 176" forcerange="-176 176"/>
    <motor name="joint4" joint="joint4" ctrlrange="-176 176" forcerange="-176 176"/>
    <motor name="joint5" joint="joint5" ctrlrange="-110 110" forcerange="-110 110"/>
    <motor name="joint6" joint="joint6" ctrlrange="-40 40" forcerange="-40 40"/>
    <motor name="joint7" joint="joint7" ctrlrange="-40 40" forcerange="-40 40"/>
    <!-- finger squeeze (N per finger; the total grip is the sum of both) -->
    <motor name="finger_left" joint="finger_left" ctrlrange="-20 150" forcerange="-20 150"/>
    <motor name="finger_right" joint="finger_right" ctrlrange="-20 150" forcerange="-20 150"/>
  </actuator>

  <sensor>
    <touch name="pad_left" site="pad_left"/>
    <touch name="pad_right" site="pad_right"/>
  </sensor>

  <keyframe>
    <!-- [M] home -->
    <key name="home" qpos="0 0.785398 0 -1.5708 0 0 0 0 0" ctrl="0 0 0 0 0 0 0 0 0"/>
  </keyframe>
</mujoco>
