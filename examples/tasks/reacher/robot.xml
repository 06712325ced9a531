<!-- Stands for a robot description you already have (from your CAD export, a model zoo, ...):
     a planar two-link arm with torque motors and a fingertip site. It knows nothing of recede. -->
<mujoco model="two-link arm">
  <compiler angle="radian"/>
  <option timestep="0.005"/>
  <worldbody>
    <light name="top" pos="0 0 2"/>
    <geom name="ground" type="plane" size="1 1 0.1" rgba="0.9 0.9 0.9 1"/>
    <body name="upper_arm" pos="0 0 0.05">
      <joint name="shoulder" type="hinge" axis="0 0 1" damping="0.05"/>
      <geom name="upper_arm" type="capsule" fromto="0 0 0 0.2 0 0" size="0.02"/>
      <body name="forearm" pos="0.2 0 0">
        <joint name="elbow" type="hinge" axis="0 0 1" range="-2.6 2.6" damping="0.05"/>
        <geom name="forearm" type="capsule" fromto="0 0 0 0.2 0 0" size="0.02"/>
        <site name="fingertip" pos="0.2 0 0" size="0.01"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder" joint="shoulder" gear="1" ctrlrange="-1 1"/>
    <motor name="elbow" joint="elbow" gear="1" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
