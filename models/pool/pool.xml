<!--
  Test pool: floor, four walls, water surface, an overhead camera looking straight down, lights.
  The numbers here are the defaults (a 14 x 10 x 2 m pool centred on the paper's curved path);
  twin/physics/world.py resizes floor, walls, surface and camera to the scenario's [pool] section.
  Sources: README.md beside this file.
-->
<mujoco model="pool">
  <compiler angle="radian" autolimits="true"/>
  <!-- Euler integrates joint damping implicitly; MuJoCo's fluid model stays off (density 0):
       twin/physics/fluid.py applies the paper's fluid forces. -->
  <option timestep="0.002" integrator="Euler" density="0" viscosity="0"/>
  <visual>
    <headlight diffuse="0.5 0.5 0.5" ambient="0.35 0.35 0.35" specular="0 0 0"/>
    <global azimuth="120" elevation="-35" offwidth="1280" offheight="960"/>
    <!-- Offscreen multisampling off: about 3x cheaper on the CPU renderer. -->
    <quality offsamples="0"/>
  </visual>

  <default>
    <default class="pool">
      <!-- Bit 2: pool walls. They collide with the vehicle (bit 1), not with obstacles. -->
      <geom contype="2" conaffinity="1" group="0"/>
      <default class="pool_visual">
        <geom contype="0" conaffinity="0" group="1"/>
      </default>
    </default>
  </default>

  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.3 0.5 0.7" rgb2="0 0 0" width="512" height="3072"/>
    <texture type="2d" name="tiles" builtin="checker" mark="edge" rgb1="0.55 0.75 0.85" rgb2="0.5 0.7 0.8"
             markrgb="0.35 0.5 0.6" width="300" height="300"/>
    <material name="tiles" texture="tiles" texuniform="true" texrepeat="2 2" reflectance="0"/>
    <material name="wall" rgba="0.82 0.88 0.9 1"/>
    <material name="water" rgba="0.2 0.5 0.8 0.12"/>
  </asset>

  <worldbody>
    <light name="sun" pos="3.5 3.8 6" dir="0 0 -1" directional="true" diffuse="0.7 0.7 0.7"/>
    <light name="fill" pos="3.5 3.8 4" dir="0 0 -1" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <!-- The floor is a thin box, not a plane: MuJoCo draws a plane as a grid of small quads, which
         made it 40 % of an overhead-camera frame on the CPU renderer (a box: 12 triangles). Its
         top face is z = 0. -->
    <geom name="floor" class="pool_visual" type="box" pos="3.5 3.8 -0.05" size="7 5 0.05" material="tiles"/>
    <!-- Walls: 0.2 m thick boxes, inner faces on the pool boundary; height = depth + 0.2 m. -->
    <geom name="wall_east" class="pool" type="box" pos="10.6 3.8 1.1" size="0.1 5.2 1.1" material="wall"/>
    <geom name="wall_west" class="pool" type="box" pos="-3.6 3.8 1.1" size="0.1 5.2 1.1" material="wall"/>
    <geom name="wall_north" class="pool" type="box" pos="3.5 8.9 1.1" size="7.2 0.1 1.1" material="wall"/>
    <geom name="wall_south" class="pool" type="box" pos="3.5 -1.3 1.1" size="7.2 0.1 1.1" material="wall"/>
    <geom name="water_surface" class="pool_visual" group="5" type="box" pos="3.5 3.8 2" size="7 5 0.001" material="water"/>
    <!-- Overhead camera: above the pool centre, looking straight down (MuJoCo cameras look
         along their -z), image right = world +x, image up = world +y. -->
    <camera name="overhead" pos="3.5 3.8 12" xyaxes="1 0 0 0 1 0" fovy="50"/>
  </worldbody>
</mujoco>
