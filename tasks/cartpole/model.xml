<mujoco model="cartpole">
  <!-- A 1 kg cart on a rail and a 1 m, 0.1 kg pole on a hinge; hinge angle 0 is upright. -->
  <option timestep="0.002" integrator="implicitfast">
    <flag contact="disable"/>
  </option>

  <worldbody>
    <light name="light" pos="0 0 6"/>
    <geom name="floor" type="plane" pos="0 0 -0.05" size="4 4 0.1" rgba="0.8 0.85 0.9 1"/>
    <geom name="rail" type="capsule" fromto="-3 0 1 3 0 1" size="0.02" rgba="0.5 0.5 0.5 1"/>
    <body name="cart" pos="0 0 1">
      <joint name="slider" type="slide" axis="1 0 0" limited="true" range="-2.8 2.8" damping="0.05"/>
      <geom name="cart" type="box" size="0.2 0.15 0.1" mass="1" rgba="0.3 0.5 0.8 1"/>
      <body name="pole">
        <joint name="hinge" type="hinge" axis="0 1 0" damping="0.005"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 1" size="0.045" mass="0.1" rgba="0.9 0.6 0.2 1"/>
        <site name="tip" pos="0 0 1" size="0.01"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="slide" joint="slider" gear="10" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
