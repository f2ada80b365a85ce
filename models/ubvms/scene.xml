<!-- The UBVMS alone in open water, for viewing: `python -m twin.physics.native.view` (it loads the twin's
     plugin library, then opens MuJoCo's viewer on this file). The twin composes the vehicle into
     models/pool/ instead (twin/physics/world.py).
     The water is the "ubvms.fluid" plugin (twin/physics/native/fluid.cc, the native twin/physics/fluid.py) with
     the default scenario's vehicle (scenarios/paper_curve_1obs.toml, twin/scenario/: m11 = 57.5
     = the rigid mass, so a11 = 0 = a_iso, the slides' armature in ubvms.xml; a22 = m22 - m11 =
     3.8 kg; Munk coefficient m22 - m11), no current, disturbance off: pushed, the vehicle glides
     and stops as the damping says. The instance names its body: ubvms.xml, included here, is
     also attached by twin/physics/world.py, which adds its own instance. -->
<mujoco model="ubvms scene">
  <include file="ubvms.xml"/>
  <extension>
    <plugin plugin="ubvms.fluid">
      <instance name="fluid">
        <config key="body" value="hull"/>
        <config key="d11" value="53"/>
        <config key="d22" value="58"/>
        <config key="d33" value="3.1"/>
        <config key="a11r" value="0"/>
        <config key="a22r" value="3.8"/>
        <config key="a_iso" value="0"/>
        <config key="munk" value="3.8"/>
        <config key="disturbance" value="0"/>
      </instance>
    </plugin>
  </extension>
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
