<mujoco model="particle">
  <!-- A 0.3 kg point mass on two slide joints in a 0.6 m square arena, no contacts. -->
  <option timestep="0.01">
    <flag contact="disable"/>
  </option>

  <default>
    <joint type="slide" damping="1" limited="true" range="-0.29 0.29"/>
    <motor gear="1" ctrllimited="true" ctrlrange="-1 1"/>
  </default>

  <worldbody>
    <light name="light" pos="0 0 1"/>
    <geom name="floor" type="plane" size="0.35 0.35 0.01" rgba="0.8 0.85 0.9 1"/>
    <body name="pointmass" pos="0 0 0.01">
      <joint name="root_x" axis="1 0 0"/>
      <joint name="root_y" axis="0 1 0"/>
      <geom name="pointmass" type="sphere" size="0.01" mass="0.3" rgba="0.2 0.4 0.9 1"/>
    </body>
    <body name="goal" mocap="true" pos="0.25 0 0.01">
      <geom name="goal" type="sphere" size="0.012" contype="0" conaffinity="0" rgba="0 0.8 0 0.5"/>
    </body>
  </worldbody>

  <actuator>
    <motor name="x_motor" joint="root_x"/>
    <motor name="y_motor" joint="root_y"/>
  </actuator>
</mujoco>
