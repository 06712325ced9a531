<!-- A quadrotor: a 0.9 kg X-frame body, four rotors pushing along the body z axis with a reaction
     torque about it (alternating spin directions), and a mocap goal. -->
<mujoco model="quadrotor">
  <compiler angle="radian"/>
  <option timestep="0.005" density="1.225" viscosity="1.8e-5"/>
  <size nuserdata="2"/>

  <default>
    <geom contype="1" conaffinity="1" friction="0.8 0.02 0.01"/>
    <default class="rotor">
      <geom type="cylinder" size="0.06 0.005" mass="0.025" rgba="0.3 0.3 0.3 0.6"
            contype="0" conaffinity="0"/>
    </default>
    <default class="arm">
      <geom type="capsule" size="0.01" mass="0.05" rgba="0.2 0.2 0.2 1"/>
    </default>
    <default class="goal">
      <geom contype="0" conaffinity="0" rgba="0.2 0.9 0.2 0.4"/>
    </default>
  </default>

  <worldbody>
    <light name="sun" pos="0 0 5" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="6 6 0.1" rgba="0.8 0.85 0.9 1"/>
    <body name="quadrotor" pos="0 0 0.3">
      <freejoint name="root"/>
      <!-- Mass and inertia of the whole airframe (battery, motors, props), so the geoms'
           own masses are ignored. -->
      <inertial pos="0 0 0" mass="0.9" diaginertia="0.008 0.008 0.014"/>
      <geom name="core" type="box" size="0.07 0.07 0.025" mass="0.6" rgba="0.1 0.3 0.8 1"/>
      <geom name="arm_front_left" class="arm" fromto="0 0 0 0.15 0.15 0"/>
      <geom name="arm_front_right" class="arm" fromto="0 0 0 0.15 -0.15 0"/>
      <geom name="arm_back_right" class="arm" fromto="0 0 0 -0.15 -0.15 0"/>
      <geom name="arm_back_left" class="arm" fromto="0 0 0 -0.15 0.15 0"/>
      <geom name="rotor_front_left" class="rotor" pos="0.15 0.15 0.02"/>
      <geom name="rotor_front_right" class="rotor" pos="0.15 -0.15 0.02"/>
      <geom name="rotor_back_right" class="rotor" pos="-0.15 -0.15 0.02"/>
      <geom name="rotor_back_left" class="rotor" pos="-0.15 0.15 0.02"/>
      <site name="imu" pos="0 0 0"/>
      <site name="thrust_front_left" pos="0.15 0.15 0.02"/>
      <site name="thrust_front_right" pos="0.15 -0.15 0.02"/>
      <site name="thrust_back_right" pos="-0.15 -0.15 0.02"/>
      <site name="thrust_back_left" pos="-0.15 0.15 0.02"/>
    </body>
    <body name="goal" mocap="true" pos="1 0 1">
      <geom name="goal" class="goal" type="sphere" size="0.06"/>
      <geom name="goal_x" class="goal" type="capsule" fromto="0 0 0 0.15 0 0" size="0.01"/>
    </body>
  </worldbody>

  <actuator>
    <!-- Thrust (N) along the body z axis; reaction torque 0.0201 N m per N about it. -->
    <motor name="thrust_front_left" site="thrust_front_left" gear="0 0 1 0 0 -0.0201" ctrlrange="0 5"/>
    <motor name="thrust_front_right" site="thrust_front_right" gear="0 0 1 0 0 0.0201" ctrlrange="0 5"/>
    <motor name="thrust_back_right" site="thrust_back_right" gear="0 0 1 0 0 -0.0201" ctrlrange="0 5"/>
    <motor name="thrust_back_left" site="thrust_back_left" gear="0 0 1 0 0 0.0201" ctrlrange="0 5"/>
  </actuator>
</mujoco>
