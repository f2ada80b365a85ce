<!-- The UBVMS alone in open water, for viewing: `python -m mujoco.viewer --mjcf models/ubvms/scene.xml`.
     The twin composes the vehicle into models/pool/ instead (twin/world.py). -->
<mujoco model="ubvms scene">
  <include file="ubvms.xml"/>
  <option timestep="0.002" integrator="Euler" density="0" viscosity="0"/>
  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="140" elevation="-25"/>
  </visual>
  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.2 0.45 0.6" rgb2="0 0.05 0.15" width="512" height="3072"/>
    <texture type="2d" name="sand" builtin="checker" mark="edge" rgb1="0.76 0.7 0.5" rgb2="0.7 0.64 0.45"
             markrgb="0.6 0.6 0.6" width="300" height="300"/>
    <material name="sand" texture="sand" texuniform="true" texrepeat="5 5" reflectance="0"/>
  </asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" size="0 0 0.05" pos="0 0 -1" type="plane" material="sand" contype="0" conaffinity="0"/>
  </worldbody>
</mujoco>
