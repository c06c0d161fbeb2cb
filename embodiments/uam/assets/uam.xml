<!--
  A fully actuated hexarotor aerial manipulator (UAM): a 4.7 kg airframe (6 kg with arm and gripper) commanded by a 6-D
  body wrench, and a 4-DoF arm (pitch, pitch, pitch, roll) carrying the shared gripper.

  Airframe: a central body with six arms at 30 + 60k degrees (none straight ahead, so the
  manipulator swings between the two front rotors), rotor discs of 12 cm radius at 0.35 m.
  The free joint is added by the embodiment on the attachment frame (dm_control needs it
  there). The wrench actuators act at the "thrust" site in the body frame: force +-120 N,
  torque +-20 N m per axis (ctrlrange), each through a first-order filter with a 0.03 s time
  constant (dyntype="filter"): the rotors' speed response, which the MPC models.

  Arm: mounted under the front of the airframe; at zero it stretches straight ahead (+x).
  Pitch 1 (shoulder) turns the arm down, pitch 2 (elbow) bends it back up, pitch 3 (wrist)
  turns the hand down again, ranges [0, 130], [0, 130], [0, 150] deg, so the tool's pitch
  below the horizon is pitch1 - pitch2 + pitch3: pointing down (90 deg) or straight ahead
  (0 deg) with the hand well below the airframe, which low grasps need (the rotors must
  stay above the table). The roll joint turns the gripper about the last link,
  [-360, 360] deg; at zero the fingers open along the body y axis. Position servos (stiff, heavily damped: a first-order response with
  a time constant of about kv/kp = 0.08 s, which the MPC models) with a joint-speed cap
  (forcerange keeps the response finite).
-->
<mujoco model="uam">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="uam">
      <geom contype="1" conaffinity="1" rgba="0.25 0.27 0.3 1"/>
      <default class="rotor">
        <geom type="cylinder" size="0.12 0.006" rgba="0.6 0.6 0.65 0.35" mass="0.12"/>
      </default>
      <default class="pitch">
        <joint type="hinge" axis="0 1 0" damping="0.2" armature="0.01"/>
        <position kp="600" kv="48" forcerange="-20 20"/>
      </default>
    </default>
  </default>
  <worldbody>
    <body name="base" childclass="uam">
      <inertial pos="0 0 0" mass="4.7" diaginertia="0.1 0.1 0.18"/>
      <geom name="hub" type="box" size="0.13 0.13 0.04" mass="0" rgba="0.2 0.22 0.25 1"/>
      <geom name="arm0" type="capsule" fromto="0 0 0 0.3031 0.175 0" size="0.015" mass="0"/>
      <geom name="arm1" type="capsule" fromto="0 0 0 0 0.35 0" size="0.015" mass="0"/>
      <geom name="arm2" type="capsule" fromto="0 0 0 -0.3031 0.175 0" size="0.015" mass="0"/>
      <geom name="arm3" type="capsule" fromto="0 0 0 -0.3031 -0.175 0" size="0.015" mass="0"/>
      <geom name="arm4" type="capsule" fromto="0 0 0 0 -0.35 0" size="0.015" mass="0"/>
      <geom name="arm5" type="capsule" fromto="0 0 0 0.3031 -0.175 0" size="0.015" mass="0"/>
      <geom name="rotor0" class="rotor" pos="0.3031 0.175 0.03"/>
      <geom name="rotor1" class="rotor" pos="0 0.35 0.03"/>
      <geom name="rotor2" class="rotor" pos="-0.3031 0.175 0.03"/>
      <geom name="rotor3" class="rotor" pos="-0.3031 -0.175 0.03"/>
      <geom name="rotor4" class="rotor" pos="0 -0.35 0.03"/>
      <geom name="rotor5" class="rotor" pos="0.3031 -0.175 0.03"/>
      <site name="thrust" pos="0 0 0"/>
      <body name="link1" pos="0.16 0 -0.05">
        <inertial pos="0.12 0 0" mass="0.3" diaginertia="0.0001 0.0016 0.0016"/>
        <joint name="pitch1" class="pitch" axis="0 1 0" range="0 2.268928"/>
        <geom name="link1" type="capsule" fromto="0 0 0 0.25 0 0" size="0.018" mass="0"/>
        <body name="link2" pos="0.25 0 0">
          <inertial pos="0.12 0 0" mass="0.25" diaginertia="0.0001 0.0013 0.0013"/>
          <joint name="pitch2" class="pitch" axis="0 -1 0" range="0 2.268928"/>
          <geom name="link2" type="capsule" fromto="0 0 0 0.25 0 0" size="0.016" mass="0"/>
          <body name="link3" pos="0.25 0 0">
            <inertial pos="0.04 0 0" mass="0.15" diaginertia="0.0001 0.0002 0.0002"/>
            <joint name="pitch3" class="pitch" axis="0 1 0" range="0 2.617994"/>
            <geom name="link3" type="capsule" fromto="0 0 0 0.06 0 0" size="0.016" mass="0"/>
            <body name="wrist" pos="0.08 0 0">
              <inertial pos="0.01 0 0" mass="0.1" diaginertia="0.0001 0.0001 0.0001"/>
              <joint name="roll" type="hinge" axis="1 0 0" range="-6.283185 6.283185" damping="0.1" armature="0.005"/>
              <site name="flange" pos="0 0 0" quat="0.70710678 0 0.70710678 0"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <general name="fx" site="thrust" gear="1 0 0 0 0 0" ctrlrange="-120 120" dyntype="filter" dynprm="0.03"/>
    <general name="fy" site="thrust" gear="0 1 0 0 0 0" ctrlrange="-120 120" dyntype="filter" dynprm="0.03"/>
    <general name="fz" site="thrust" gear="0 0 1 0 0 0" ctrlrange="-120 120" dyntype="filter" dynprm="0.03"/>
    <general name="tx" site="thrust" gear="0 0 0 1 0 0" ctrlrange="-20 20" dyntype="filter" dynprm="0.03"/>
    <general name="ty" site="thrust" gear="0 0 0 0 1 0" ctrlrange="-20 20" dyntype="filter" dynprm="0.03"/>
    <general name="tz" site="thrust" gear="0 0 0 0 0 1" ctrlrange="-20 20" dyntype="filter" dynprm="0.03"/>
    <position name="pitch1" class="pitch" joint="pitch1" ctrlrange="0 2.268928"/>
    <position name="pitch2" class="pitch" joint="pitch2" ctrlrange="0 2.268928"/>
    <position name="pitch3" class="pitch" joint="pitch3" ctrlrange="0 2.617994"/>
    <position name="roll" class="pitch" joint="roll" ctrlrange="-6.283185 6.283185" kp="200" kv="16" forcerange="-5 5"/>
  </actuator>
</mujoco>
