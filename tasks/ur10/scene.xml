<mujoco model="ur10 reacher scene">
  <include file="ur10.xml"/>

  <!-- implicitfast integrates the servos' damping implicitly, so stiff gains stay stable. -->
  <option timestep="0.005" integrator="implicitfast"/>

  <!-- Cheap rendering: no shadow map, no multisampling, coarse tessellation; the headlight does most of the lighting. -->
  <visual>
    <quality shadowsize="0" offsamples="0" numslices="16" numstacks="6" numquads="1"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
  </visual>

  <asset>
    <material name="floor" rgba="0.18 0.18 0.2 1" reflectance="0"/>
  </asset>

  <worldbody>
    <light name="key" pos="0 -2 3" dir="0 0.55 -0.83" directional="true" castshadow="false" diffuse="0.6 0.6 0.6"/>
    <geom name="floor" type="plane" size="3 3 0.05" material="floor" contype="0" conaffinity="1"/>
    <!-- Side view along the shoulder axis (world y), so joints 2 and 3 move the arm in the image plane. -->
    <camera name="side" mode="fixed" pos="0.36 -3.3 0.72" xyaxes="1 0 0 0 0 1" fovy="28"/>
  </worldbody>
</mujoco>
