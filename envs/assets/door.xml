<!--
  fsrnn-jax door world: a 4-DoF position-controlled arm with a one-finger gripper in front of a
  door that opens by pushing, pulling or sliding.

  Everything is contact-free (contype=conaffinity=0): the only interactions are equality
  constraints (door-type locks and the grasp) and joint limits, which keeps MJX compile and
  step time small. Three door joints in a chain share one panel; per-world `eq_active`
  chooses which one is free, so the three door types are geometrically identical.

  Equality order is part of the API (envs/door.py relies on it):
    0 lock_push, 1 lock_pull, 2 lock_slide, 3 grasp.
-->
<mujoco model="fsrnn_door">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" integrator="implicitfast" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" density="500"/>
    <joint armature="0.05" damping="1"/>
    <equality solref="0.02 1" solimp="0.99 0.999 0.001"/>
  </default>

  <asset>
    <!-- mjx.ray indexes mat_rgba, so the model needs at least one material. -->
    <material name="floor" rgba="0.55 0.55 0.52 1"/>
    <material name="robot" rgba="0.85 0.45 0.15 1"/>
    <material name="robot_dark" rgba="0.25 0.25 0.28 1"/>
    <material name="frame" rgba="0.35 0.25 0.18 1"/>
    <material name="door" rgba="0.30 0.55 0.85 1"/>
    <material name="handle" rgba="0.95 0.85 0.20 1"/>
  </asset>

  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.05" material="floor"/>
    <geom name="pedestal" type="capsule" fromto="0 0 0 0 0 0.2" size="0.045" material="robot_dark"/>

    <!-- Arm. Pitch axes are -y so a positive angle raises the link (planar IK convention). -->
    <body name="turret" pos="0 0 0.25" gravcomp="1">
      <joint name="yaw" type="hinge" axis="0 0 1" damping="20" armature="0.1"/>
      <geom name="shoulder" type="sphere" size="0.045" material="robot_dark"/>
      <body name="upper_arm" gravcomp="1">
        <joint name="shoulder" type="hinge" axis="0 -1 0" damping="20" armature="0.1"/>
        <geom name="upper_arm" type="capsule" fromto="0 0 0 0.3 0 0" size="0.025" material="robot"/>
        <body name="forearm" pos="0.3 0 0" gravcomp="1">
          <joint name="elbow" type="hinge" axis="0 -1 0" damping="10" armature="0.05"/>
          <geom name="forearm" type="capsule" fromto="0 0 0 0.3 0 0" size="0.02" material="robot"/>
          <body name="hand" pos="0.3 0 0" gravcomp="1">
            <joint name="wrist" type="hinge" axis="0 -1 0" damping="4" armature="0.02"/>
            <geom name="palm" type="box" pos="0.02 0 0" size="0.018 0.05 0.018" material="robot_dark"/>
            <geom name="finger_fixed" type="box" pos="0.065 -0.016 0" size="0.03 0.006 0.014"
                  material="robot_dark"/>
            <site name="grip" pos="0.075 0 0" size="0.005"/>
            <body name="finger" pos="0.065 0.016 0" gravcomp="1">
              <!-- qpos = gripper opening beyond the closed gap: 0 closed, 0.04 open. -->
              <joint name="finger" type="slide" axis="0 1 0" damping="2" armature="0.05"/>
              <geom name="finger_moving" type="box" size="0.03 0.006 0.014" material="robot_dark"/>
            </body>
          </body>
        </body>
      </body>
    </body>

    <!-- The frame sits 0.2 m to the robot's right so the handle's slide path (y from -0.09 to
         +0.09) stays at a near-constant distance from the robot's base: a blocked slide demo
         then cannot extend the arm radially and lever a hinged door open.
         Door frame: a mocap body so its placement is per-world state (data.mocap_pos).
         MJX 3.17 does not carry mocap poses to child bodies; envs/door.py compensates. -->
    <body name="door_frame" mocap="true" pos="0.45 -0.2 0">
      <geom name="post_hinge" type="box" pos="0 -0.185 0.37" size="0.025 0.02 0.37" material="frame"/>
      <geom name="post_latch" type="box" pos="0 0.185 0.37" size="0.025 0.02 0.37" material="frame"/>
      <geom name="lintel" type="box" pos="0 0 0.755" size="0.025 0.205 0.02" material="frame"/>
      <!-- Door body origin = hinge edge. Joint order: slide, push hinge, pull hinge.
           The slide opens towards the latch side (+y): both swing arcs move the handle
           towards -y, so neither swing can open the slide. The hinge axis lies in the
           handle's plane (6 cm in front of the panel, an offset pivot), so a sideways pull on
           the handle is purely radial and cannot swing a hinged door open. -->
      <body name="door" pos="-0.06 -0.16 0">
        <joint name="door_slide" type="slide" axis="0 1 0" range="0 0.25" damping="8"
               armature="0.05" solreflimit="0.02 1" solimplimit="0.99 0.999 0.001"/>
        <joint name="door_push" type="hinge" axis="0 0 -1" range="0 1.0471976" damping="2"
               armature="0.02" solreflimit="0.02 1" solimplimit="0.99 0.999 0.001"/>
        <joint name="door_pull" type="hinge" axis="0 0 1" range="0 1.0471976" damping="2"
               armature="0.02" solreflimit="0.02 1" solimplimit="0.99 0.999 0.001"/>
        <geom name="panel" type="box" pos="0.06 0.16 0.37" size="0.012 0.158 0.34" material="door"/>
        <geom name="handle_bar" type="capsule" fromto="0 0.27 0.25 0 0.27 0.35" size="0.013"
              material="handle"/>
        <geom name="handle_top" type="box" pos="0.025 0.27 0.34" size="0.025 0.008 0.008"
              material="handle"/>
        <geom name="handle_bottom" type="box" pos="0.025 0.27 0.26" size="0.025 0.008 0.008"
              material="handle"/>
        <site name="handle" pos="0 0.27 0.3" size="0.005"/>
      </body>
    </body>
  </worldbody>

  <equality>
    <joint name="lock_push" joint1="door_push" polycoef="0 0 0 0 0"/>
    <joint name="lock_pull" joint1="door_pull" polycoef="0 0 0 0 0"/>
    <joint name="lock_slide" joint1="door_slide" polycoef="0 0 0 0 0"/>
    <connect name="grasp" site1="grip" site2="handle" active="false"/>
  </equality>

  <actuator>
    <!-- Force limits keep a blocked arm from overpowering the door's locks and limits. -->
    <position name="yaw" joint="yaw" kp="600" ctrlrange="-1.6 1.6" forcerange="-15 15"/>
    <position name="shoulder" joint="shoulder" kp="600" ctrlrange="-0.6 1.9" forcerange="-15 15"/>
    <position name="elbow" joint="elbow" kp="300" ctrlrange="-2.9 0.3" forcerange="-10 10"/>
    <position name="wrist" joint="wrist" kp="120" ctrlrange="-1.6 2.2" forcerange="-4 4"/>
    <position name="finger" joint="finger" kp="200" ctrlrange="0 0.04" forcerange="-10 10"/>
  </actuator>
</mujoco>
