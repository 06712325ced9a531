<mujoco model="acrobot">
  <!-- Two 1 m links; the shoulder is passive, the elbow has a torque motor. -->
  <option timestep="0.01" integrator="implicitfast">
    <flag contact="disable"/>
  </option>

  <default>
    <joint type="hinge" axis="0 1 0" damping="0.05"/>
    <geom type="capsule" size="0.05" mass="1"/>
  </default>

  <worldbody>
    <light name="light" pos="0 0 6"/>
    <geom name="floor" type="plane" pos="0 0 -0.1" size="3 3 0.1" contype="0" conaffinity="0" rgba="0.8 0.85 0.9 1"/>
    <site name="target" type="sphere" pos="0 0 4" size="0.1" rgba="0 0.8 0 0.4"/>
    <body name="upper_arm" pos="0 0 2">
      <joint name="shoulder"/>
      <geom name="upper_arm" fromto="0 0 0 0 0 1" rgba="0.3 0.5 0.8 1"/>
      <body name="lower_arm" pos="0 0 1">
        <joint name="elbow"/>
        <geom name="lower_arm" fromto="0 0 0 0 0 1" rgba="0.9 0.6 0.2 1"/>
        <site name="tip" pos="0 0 1" size="0.01"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="elbow" joint="elbow" gear="4" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
