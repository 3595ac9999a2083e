<!--
  The robot cap-opening scene of torchmosaic (paper sec. 4.4): the iiwa 14 with its hand
  (iiwa14.xml), a table, a bottle fixed to it on a force-torque sensor, and a cap on a hinge
  about the bottle axis that rises with the thread (equality `thread`). The thread friction is
  not a MuJoCo parameter here: torchmosaic.robot.scene.CapHinge applies torchmosaic.bottle's
  CapFriction on `cap_hinge` every physics step, holding a stuck cap with the equality
  `seal_lock` and a sliding one with the hinge's frictionloss. scene.py sets the cap size, mass,
  friction, thread pitch and the bottle position from the configs before compiling.
-->
<mujoco model="iiwa14_bottle">
  <include file="iiwa14.xml"/>
  <option timestep="0.002" cone="elliptic" impratio="100" noslip_iterations="3" integrator="implicitfast"
          jacobian="dense"/>
  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.1 0.2 0.3"
             width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
  </asset>
  <worldbody>
    <light pos="0.5 -0.5 2" dir="0 0.3 -1" directional="true"/>
    <camera name="side" pos="0.8 -0.28 0.33" mode="targetbody" target="cap"/>
    <geom name="floor" type="plane" size="2 2 0.1" material="grid" contype="0" conaffinity="0"/>
    <body name="table" pos="0.55 0 0.05">
      <geom name="table_top" type="box" size="0.2 0.2 0.05" rgba="0.55 0.4 0.3 1"/>
      <body name="bottle" pos="0 0 0.05">
        <site name="bottle_ft" pos="0 0 0" size="0.005"/>
        <inertial pos="0 0 0.04" mass="0.3" diaginertia="2e-4 2e-4 1e-4"/>
        <geom name="bottle_body" type="cylinder" size="0.03 0.035" pos="0 0 0.035"
              rgba="0.7 0.85 0.95 0.8"/>
        <geom name="bottle_neck" type="cylinder" size="0.013 0.008" pos="0 0 0.078"
              rgba="0.7 0.85 0.95 0.8"/>
        <body name="cap" pos="0 0 0.1">
          <joint name="cap_hinge" type="hinge" axis="0 0 1" armature="1e-4"
                 solreffriction="0.004 1"/>
          <joint name="cap_rise" type="slide" axis="0 0 1" range="-0.0001 0.08" armature="1e-3"/>
          <geom name="cap_geom" type="cylinder" size="0.019 0.011" mass="0.02" condim="4"
                friction="0.8 0.02 0.0001" solref="0.004 1" solimp="0.99 0.999 0.001"
                rgba="0.9 0.15 0.15 1"/>
          <geom name="cap_marker" type="box" size="0.012 0.002 0.002" pos="0.006 0 0.012"
                contype="0" conaffinity="0" mass="0" rgba="1 1 1 1"/>
        </body>
      </body>
    </body>
  </worldbody>
  <equality>
    <!-- thread: rise = pitch / (2 pi) * angle (scene.py writes the pitch) -->
    <joint name="thread" joint1="cap_rise" joint2="cap_hinge" polycoef="0 0.00043 0 0 0"
           solref="0.004 1" solimp="0.999 0.9999 0.001"/>
    <!-- holds a stuck cap at the angle scene.py writes into eq_data -->
    <joint name="seal_lock" joint1="cap_hinge" polycoef="0 0 0 0 0"
           solref="0.004 1" solimp="0.999 0.9999 0.001"/>
  </equality>
  <contact>
    <exclude body1="finger_left" body2="bottle"/>
    <exclude body1="finger_right" body2="bottle"/>
    <exclude body1="hand" body2="bottle"/>
    <exclude body1="hand" body2="cap"/>
    <exclude body1="table" body2="bottle"/>
  </contact>
  <sensor>
    <force name="bottle_force" site="bottle_ft"/>
    <torque name="bottle_torque" site="bottle_ft"/>
  </sensor>
</mujoco>
