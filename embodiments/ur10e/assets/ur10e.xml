<!--
  UR10e arm, written here from Universal Robots' published standard DH parameters:
    d1 0.1807, a2 -0.6127, a3 -0.57155, d4 0.17415, d5 0.11985, d6 0.11655 m;
    alpha = (pi/2, 0, 0, pi/2, -pi/2, 0).
  Each body's frame is DH frame i-1 turned by its joint angle about z, so a child sits at
  (a_i, 0, d_i) turned by alpha_i about x. The zero pose stretches the arm along the base's -x.
  Masses from the datasheet's link breakdown; capsules approximate the link hulls.
  Joint speed limits (datasheet): base and shoulder 120 deg/s, elbow and wrists 180 deg/s;
  the controller (embodiments/ur10e.py) commands joint speeds within them (and within its
  acceleration limits), the servos' force limits here are the rated joint torques
  (330, 330, 150, 56, 56, 56 N m).
  Servos: one stiff velocity servo per joint (a UR's speedj): it tracks the commanded speed
  without overshoot, so no joint moves faster than it was told; the controller's IK closes
  the position loop at 50 Hz from the measured joints. Gravity compensation as the real
  controller does it (gravcomp).
-->
<mujoco model="ur10e">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="ur10e">
      <joint type="hinge" axis="0 0 1" damping="1" armature="0.2"/>
      <geom type="capsule" contype="2" conaffinity="1" rgba="0.65 0.7 0.75 1" group="0"/>
      <default class="wrist">
        <joint armature="0.05"/>
      </default>
    </default>
  </default>
  <worldbody>
    <body name="base" childclass="ur10e">
      <inertial pos="0 0 0.04" mass="4.0" diaginertia="0.0061 0.0061 0.01"/>
      <geom name="base" type="cylinder" size="0.075 0.045" pos="0 0 0.045"/>
      <body name="shoulder_link" gravcomp="1">
        <inertial pos="0 0 0.1" mass="7.369" diaginertia="0.0314 0.0314 0.0219"/>
        <joint name="shoulder_pan" range="-6.2832 6.2832"/>
        <geom name="shoulder" size="0.075" fromto="0 0 0.1 0 0 0.2"/>
        <body name="upper_arm_link" pos="0 0 0.1807" quat="0.70710678 0.70710678 0 0" gravcomp="1">
          <inertial pos="-0.3063 0 0.175" mass="13.051" diaginertia="0.0421 0.4620 0.4620"/>
          <joint name="shoulder_lift" range="-6.2832 6.2832"/>
          <geom name="upper_arm" size="0.06" fromto="-0.06 0 0.176 -0.56 0 0.176"/>
          <body name="forearm_link" pos="-0.6127 0 0" gravcomp="1">
            <inertial pos="-0.2858 0 0.04" mass="3.989" diaginertia="0.0108 0.1120 0.1120"/>
            <joint name="elbow" range="-3.1416 3.1416"/>
            <geom name="forearm" size="0.045" fromto="-0.05 0 0.04 -0.53 0 0.04"/>
            <body name="wrist_1_link" pos="-0.57155 0 0" gravcomp="1">
              <inertial pos="0 0 0.135" mass="2.1" diaginertia="0.0030 0.0030 0.0022"/>
              <joint name="wrist_1" class="wrist" range="-6.2832 6.2832"/>
              <geom name="wrist_1" size="0.045" fromto="0 0 0.11 0 0 0.2"/>
              <body name="wrist_2_link" pos="0 0 0.17415" quat="0.70710678 0.70710678 0 0" gravcomp="1">
                <inertial pos="0 0 0.1" mass="1.98" diaginertia="0.0030 0.0030 0.0022"/>
                <joint name="wrist_2" class="wrist" range="-6.2832 6.2832"/>
                <geom name="wrist_2" size="0.045" fromto="0 0 0.07 0 0 0.13"/>
                <body name="wrist_3_link" pos="0 0 0.11985" quat="0.70710678 -0.70710678 0 0" gravcomp="1">
                  <inertial pos="0 0 0.09" mass="0.615" diaginertia="0.0004 0.0004 0.0006"/>
                  <joint name="wrist_3" class="wrist" range="-6.2832 6.2832"/>
                  <geom name="wrist_3" type="cylinder" size="0.045 0.012" pos="0 0 0.1"/>
                  <site name="flange" pos="0 0 0.11655"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <!-- joint velocity servos, kv = M_ii / dt with M_ii the joint's smallest inertia at the
         tasks' postures (3.6, 4.5, 2.2, 0.11, 0.071, 0.051 kg m^2) and dt the 2 ms physics
         step: a joint reaches its commanded speed within 2-4 ms, and a step at the torque
         limit (which the implicit integrator treats explicitly) cannot overshoot it -->
    <velocity name="shoulder_pan_v" joint="shoulder_pan" kv="1750" forcerange="-330 330"/>
    <velocity name="shoulder_lift_v" joint="shoulder_lift" kv="2250" forcerange="-330 330"/>
    <velocity name="elbow_v" joint="elbow" kv="1100" forcerange="-150 150"/>
    <velocity name="wrist_1_v" joint="wrist_1" kv="200" forcerange="-56 56"/>
    <velocity name="wrist_2_v" joint="wrist_2" kv="140" forcerange="-56 56"/>
    <velocity name="wrist_3_v" joint="wrist_3" kv="100" forcerange="-56 56"/>
  </actuator>
</mujoco>
