<!--
  A UMI-like parallel gripper shared by every embodiment.
  Frame: origin at the mounting face (flange); +z is the approach direction, +y the finger
  opening direction, x = y cross z. The camera sits on the -x side of the palm and looks
  along +z between the fingers, as the handheld UMI gripper's camera does.
  Each finger slides 0..4 cm, so the opening (the sum of the two) is 0..8 cm.
  The finger servos are stiff position servos with a force cap (20 N per finger), which is
  what holds a grasp: a commanded width below the object's width squeezes it.
-->
<mujoco model="umi_gripper">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="finger">
      <joint type="slide" range="0 0.04" damping="2" armature="0.01"/>
      <geom type="box" condim="4" friction="1.2 0.02 0.0001" solimp="0.95 0.99 0.001" solref="0.004 1" rgba="0.15 0.15 0.15 1"/>
      <position kp="2000" dampratio="1" ctrlrange="0 0.04" forcerange="-20 20"/>
    </default>
  </default>
  <worldbody>
    <body name="mount">
      <inertial pos="0 0 0.03" mass="0.45" diaginertia="0.0008 0.0006 0.0006"/>
      <geom name="palm" type="box" pos="0 0 0.025" size="0.025 0.05 0.02" rgba="0.85 0.85 0.85 1" contype="1" conaffinity="1"/>
      <geom name="camera_housing" type="box" pos="-0.045 0 0.02" size="0.015 0.02 0.015" rgba="0.2 0.2 0.2 1"/>
      <camera name="wrist" pos="-0.045 0 0.038" xyaxes="0 -1 0 -1 0 0" fovy="90"/>
      <site name="tcp" pos="0 0 0.09" size="0.005" rgba="1 0 0 0.5" group="3"/>
      <body name="finger_left" pos="0 0 0.045">
        <joint name="finger_left" class="finger" axis="0 1 0"/>
        <geom name="finger_left" class="finger" pos="0 0.005 0.025" size="0.01 0.005 0.03" mass="0.04"/>
      </body>
      <body name="finger_right" pos="0 0 0.045">
        <joint name="finger_right" class="finger" axis="0 -1 0"/>
        <geom name="finger_right" class="finger" pos="0 -0.005 0.025" size="0.01 0.005 0.03" mass="0.04"/>
      </body>
    </body>
  </worldbody>
  <contact>
    <exclude body1="finger_left" body2="finger_right"/>
  </contact>
  <actuator>
    <position name="finger_left" class="finger" joint="finger_left"/>
    <position name="finger_right" class="finger" joint="finger_right"/>
  </actuator>
  <sensor>
    <jointpos name="finger_left" joint="finger_left"/>
    <jointpos name="finger_right" joint="finger_right"/>
  </sensor>
</mujoco>
