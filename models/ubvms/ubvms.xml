<!--
  UBVMS: ribbon-fin propelled underwater biomimetic vehicle-manipulator system
  (He, Dong, Wang, Wang, Sensors 2023, 23, 7061). Planar (3-DOF) MuJoCo model.
  Every number is sourced in README.md beside this file.
  The fluid forces (damping, sway added mass, Munk moment, current, disturbance)
  are not in this file: twin/physics/fluid.py applies them every physics step.
-->
<mujoco model="ubvms">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="ubvms">
      <!-- Visual geoms carry no mass (every body has an explicit inertial) and never collide. -->
      <geom density="0" contype="0" conaffinity="0" group="2"/>
      <default class="visual">
        <geom group="2" contype="0" conaffinity="0"/>
      </default>
      <!-- Collision geoms: bit 1 = vehicle. They collide with bit 2 (pool walls, obstacles) only,
           never with each other, so the arm never jams against the hull. Group 3 lets the
           sonar exclude the vehicle's own geoms from its rays. -->
      <default class="collision">
        <geom group="3" contype="1" conaffinity="2" rgba="0.8 0.2 0.2 0.3"/>
      </default>
      <default class="arm">
        <joint damping="0.6" armature="0.002"/>
        <position kp="30" inheritrange="1" timeconst="0.5"/>
      </default>
      <default class="finger">
        <joint type="slide" axis="0 1 0" range="0 0.03" damping="2" armature="0.001"/>
      </default>
      <site group="4" size="0.015" rgba="1 0.8 0 1"/>
    </default>
  </default>

  <asset>
    <material name="hull" rgba="0.93 0.55 0.12 1"/>
    <material name="fin" rgba="0.15 0.35 0.75 0.85"/>
    <material name="dark" rgba="0.15 0.15 0.17 1"/>
    <material name="metal" rgba="0.65 0.67 0.7 1"/>
    <material name="marker" rgba="1 1 1 1" specular="0" shininess="0"/>
    <material name="marker_black" rgba="0.02 0.02 0.02 1" specular="0" shininess="0"/>
  </asset>

  <worldbody>
    <body name="hull" childclass="ubvms">
      <!-- Planar root, as the paper's 3-DOF model: world slide x, slide y, hinge z. Armature on
           the hinge is yaw added mass; twin/physics/world.py sets both armatures from the scenario's
           m11 and m33 at compile time (the values here are the paper's). -->
      <joint name="x" type="slide" axis="1 0 0" armature="0"/>
      <joint name="y" type="slide" axis="0 1 0" armature="0"/>
      <joint name="yaw" type="hinge" axis="0 0 1" armature="0.145342"/>
      <!-- 55 kg vehicle incl. ballast; centre of mass offset aft so that, with the arm stowed,
           the combined centre of mass is at the body origin (README: ballasting). -->
      <inertial pos="-0.022727 0 0.007545" mass="55" diaginertia="0.30 0.40 0.35"/>

      <geom name="hull_collision" class="collision" type="box" size="0.475 0.35 0.3"/>
      <geom name="hull" class="visual" type="ellipsoid" size="0.475 0.30 0.22" material="hull"/>
      <geom name="keel" class="visual" type="box" pos="0 0 -0.24" size="0.36 0.12 0.06" material="dark"/>
      <geom name="head" class="visual" type="cylinder" pos="0.36 0 0.08" size="0.14 0.11"
            zaxis="1 0 0" material="dark"/>
      <!-- Ribbon fins: 0.58 m long (Table 1), along the lower flanks. -->
      <geom name="fin_left_geom" class="visual" type="box" pos="0 0.32 -0.18" size="0.29 0.03 0.004"
            euler="-0.35 0 0" material="fin"/>
      <geom name="fin_right_geom" class="visual" type="box" pos="0 -0.32 -0.18" size="0.29 0.03 0.004"
            euler="0.35 0 0" material="fin"/>
      <!-- Fin thrust acts along body x at these sites: the effective lever arm a = 0.12107 m
           (README: fin map), not the fins' geometric offset. -->
      <site name="fin_left" pos="0 0.12107 -0.18"/>
      <site name="fin_right" pos="0 -0.12107 -0.18"/>

      <!-- Four small vertical propellers. Idle in the planar twin (no heave/roll/pitch joints). -->
      <geom name="thruster_fl_geom" class="visual" type="cylinder" pos="0.30 0.22 0.10" size="0.04 0.03" material="dark"/>
      <geom name="thruster_fr_geom" class="visual" type="cylinder" pos="0.30 -0.22 0.10" size="0.04 0.03" material="dark"/>
      <geom name="thruster_rl_geom" class="visual" type="cylinder" pos="-0.30 0.22 0.10" size="0.04 0.03" material="dark"/>
      <geom name="thruster_rr_geom" class="visual" type="cylinder" pos="-0.30 -0.22 0.10" size="0.04 0.03" material="dark"/>
      <site name="thruster_fl" pos="0.30 0.22 0.10"/>
      <site name="thruster_fr" pos="0.30 -0.22 0.10"/>
      <site name="thruster_rl" pos="-0.30 0.22 0.10"/>
      <site name="thruster_rr" pos="-0.30 -0.22 0.10"/>

      <!-- Two tail flippers (pitch/heave control on the real vehicle). Idle in the planar twin. -->
      <geom name="flipper_left_geom" class="visual" type="box" pos="-0.52 0.12 0" size="0.07 0.05 0.005" material="fin"/>
      <geom name="flipper_right_geom" class="visual" type="box" pos="-0.52 -0.12 0" size="0.07 0.05 0.005" material="fin"/>
      <site name="flipper_left" pos="-0.52 0.12 0"/>
      <site name="flipper_right" pos="-0.52 -0.12 0"/>

      <!-- Head sensors: the scanning sonar on top of the head, and the marker the overhead
           camera sees, flat on top of the hull: ArUco DICT_4X4_50 id 0, 0.4 m black square
           (6 x 6 cells of 66.7 mm, border included) on a 0.48 m white plate (one quiet-zone
           cell around it). Row 0 of the marker image lies toward the bow (+x), column 0 to
           port (+y), so seen from above it reads upright when the bow points up the image.
           The cells' top face is the marker plane, z = 0.302 m = the marker site.
           tests/test_camera.py checks these cells against OpenCV's dictionary. -->
      <geom name="sonar_geom" class="visual" type="cylinder" pos="0.36 0 0.25" size="0.045 0.04" material="dark"/>
      <site name="sonar" pos="0.36 0 0.29"/>
      <geom name="marker_geom" class="visual" type="box" pos="0 0 0.3005" size="0.24 0.24 0.0005" material="marker"/>
      <geom name="marker_cell_0" class="visual" type="box" pos="0.16667 0.00000 0.3015" size="0.03333 0.20000 0.0005" material="marker_black"/>
      <geom name="marker_cell_1" class="visual" type="box" pos="0.10000 0.16667 0.3015" size="0.03333 0.03333 0.0005" material="marker_black"/>
      <geom name="marker_cell_2" class="visual" type="box" pos="0.10000 0.03333 0.3015" size="0.03333 0.03333 0.0005" material="marker_black"/>
      <geom name="marker_cell_3" class="visual" type="box" pos="0.10000 -0.16667 0.3015" size="0.03333 0.03333 0.0005" material="marker_black"/>
      <geom name="marker_cell_4" class="visual" type="box" pos="0.03333 0.13333 0.3015" size="0.03333 0.06667 0.0005" material="marker_black"/>
      <geom name="marker_cell_5" class="visual" type="box" pos="0.03333 -0.03333 0.3015" size="0.03333 0.03333 0.0005" material="marker_black"/>
      <geom name="marker_cell_6" class="visual" type="box" pos="0.03333 -0.16667 0.3015" size="0.03333 0.03333 0.0005" material="marker_black"/>
      <geom name="marker_cell_7" class="visual" type="box" pos="-0.03333 0.10000 0.3015" size="0.03333 0.10000 0.0005" material="marker_black"/>
      <geom name="marker_cell_8" class="visual" type="box" pos="-0.03333 -0.16667 0.3015" size="0.03333 0.03333 0.0005" material="marker_black"/>
      <geom name="marker_cell_9" class="visual" type="box" pos="-0.10000 0.10000 0.3015" size="0.03333 0.10000 0.0005" material="marker_black"/>
      <geom name="marker_cell_10" class="visual" type="box" pos="-0.10000 -0.13333 0.3015" size="0.03333 0.06667 0.0005" material="marker_black"/>
      <geom name="marker_cell_11" class="visual" type="box" pos="-0.16667 0.00000 0.3015" size="0.03333 0.20000 0.0005" material="marker_black"/>
      <site name="marker" pos="0 0 0.302"/>

      <!-- Manipulator, 2.5 kg (Table 1), on the head below the sonar. Joint zero is the stowed
           pose: upper arm down, forearm folded back up along it. -->
      <body name="arm_base" pos="0.50 0 -0.10">
        <inertial pos="0 0 0" mass="0.60" diaginertia="0.0006 0.0006 0.0006"/>
        <geom class="visual" type="cylinder" size="0.045 0.03" material="metal"/>
        <joint name="shoulder_yaw" class="arm" axis="0 0 1" range="-1.57 1.57"/>
        <body name="upper_arm" pos="0 0 -0.03">
          <inertial pos="0 0 -0.09" mass="0.70" diaginertia="0.0022 0.0022 0.0003"/>
          <joint name="shoulder_pitch" class="arm" axis="0 1 0" range="-1.75 0.2"/>
          <geom class="visual" type="capsule" fromto="0 0 0 0 0 -0.18" size="0.03" material="metal"/>
          <geom name="upper_arm_collision" class="collision" type="capsule" fromto="0 0 0 0 0 -0.18" size="0.03"/>
          <body name="forearm" pos="0 0 -0.18">
            <inertial pos="0 0 0.08" mass="0.60" diaginertia="0.0014 0.0014 0.0002"/>
            <joint name="elbow" class="arm" axis="0 1 0" range="-2.9 0.1"/>
            <geom class="visual" type="capsule" fromto="0 0 0 0 0 0.16" size="0.025" material="metal"/>
            <geom name="forearm_collision" class="collision" type="capsule" fromto="0 0 0 0 0 0.16" size="0.025"/>
            <body name="wrist" pos="0 0 0.16">
              <inertial pos="0 0 0.02" mass="0.30" diaginertia="0.0002 0.0002 0.0001"/>
              <joint name="wrist_roll" class="arm" axis="0 0 1" range="-3.14 3.14"/>
              <geom class="visual" type="cylinder" pos="0 0 0.02" size="0.03 0.02" material="dark"/>
              <site name="gripper" pos="0 0 0.08"/>
              <body name="finger_left" pos="0 0.01 0.04">
                <inertial pos="0 0 0.03" mass="0.15" diaginertia="0.00005 0.00005 0.00001"/>
                <joint name="finger_left" class="finger" axis="0 1 0"/>
                <geom class="visual" type="box" pos="0 0.005 0.03" size="0.01 0.005 0.03" material="metal"/>
              </body>
              <body name="finger_right" pos="0 -0.01 0.04">
                <inertial pos="0 0 0.03" mass="0.15" diaginertia="0.00005 0.00005 0.00001"/>
                <joint name="finger_right" class="finger" axis="0 -1 0"/>
                <geom class="visual" type="box" pos="0 -0.005 0.03" size="0.01 0.005 0.03" material="metal"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <tendon>
    <!-- Both fingers open together: one command drives the pair symmetrically. -->
    <fixed name="grip">
      <joint joint="finger_left" coef="0.5"/>
      <joint joint="finger_right" coef="0.5"/>
    </fixed>
  </tendon>

  <actuator>
    <!-- Ribbon fins: ctrl is fin frequency (Hz, +-20, Table 1). Thrust = gain * lagged frequency,
         first-order build-up lag tau = 0.1 s (filterexact). gain 0.56975 N/Hz: both fins at 20 Hz
         give f_u = 22.79 N = d11 * 0.43 m/s (README: fin map). -->
    <general name="fin_left" site="fin_left" gear="1 0 0 0 0 0" ctrlrange="-20 20"
             dyntype="filterexact" dynprm="0.1" gaintype="fixed" gainprm="0.56975"/>
    <general name="fin_right" site="fin_right" gear="1 0 0 0 0 0" ctrlrange="-20 20"
             dyntype="filterexact" dynprm="0.1" gaintype="fixed" gainprm="0.56975"/>
    <!-- Vertical propellers and tail flippers: force along site z (N). They have no effect
         until depth is simulated. -->
    <motor name="thruster_fl" site="thruster_fl" gear="0 0 1 0 0 0" ctrlrange="-10 10"/>
    <motor name="thruster_fr" site="thruster_fr" gear="0 0 1 0 0 0" ctrlrange="-10 10"/>
    <motor name="thruster_rl" site="thruster_rl" gear="0 0 1 0 0 0" ctrlrange="-10 10"/>
    <motor name="thruster_rr" site="thruster_rr" gear="0 0 1 0 0 0" ctrlrange="-10 10"/>
    <motor name="flipper_left" site="flipper_left" gear="0 0 1 0 0 0" ctrlrange="-5 5"/>
    <motor name="flipper_right" site="flipper_right" gear="0 0 1 0 0 0" ctrlrange="-5 5"/>
    <!-- Manipulator: position servos (rad; gripper: m of finger opening). -->
    <position name="shoulder_yaw" class="arm" joint="shoulder_yaw"/>
    <position name="shoulder_pitch" class="arm" joint="shoulder_pitch"/>
    <position name="elbow" class="arm" joint="elbow"/>
    <position name="wrist_roll" class="arm" joint="wrist_roll" kp="5"/>
    <position name="gripper" class="ubvms" tendon="grip" kp="50" ctrlrange="0 0.03"/>
  </actuator>
</mujoco>
