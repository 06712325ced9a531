<!-- A 12-actuator quadruped with the proportions of a Unitree A1 (about 12 kg): hip abduction,
     hip and knee per leg, position-controlled joints (the action is the joint angle target).
     Shared by quadruped_flat and quadruped_hill. -->
<mujoco model="quadruped">
  <compiler angle="radian"/>
  <option timestep="0.005"/>
  <size nuserdata="2"/>

  <default>
    <geom friction="0.8 0.02 0.01" condim="3" rgba="0.3 0.3 0.35 1"/>
    <joint damping="1" armature="0.01"/>
    <position kp="60" forcerange="-33.5 33.5"/>
    <default class="abduction">
      <joint axis="1 0 0" range="-0.8 0.8"/>
      <position ctrlrange="-0.8 0.8"/>
    </default>
    <default class="hip">
      <joint axis="0 1 0" range="-1.0 2.9"/>
      <position ctrlrange="-1.0 2.9"/>
    </default>
    <default class="knee">
      <joint axis="0 1 0" range="-2.7 -0.9"/>
      <position ctrlrange="-2.7 -0.9"/>
    </default>
    <default class="foot">
      <geom type="sphere" size="0.02" mass="0.06" friction="1.0 0.02 0.01" rgba="0.1 0.1 0.1 1"/>
    </default>
  </default>

  <worldbody>
    <light name="sun" pos="0 0 5" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="20 20 0.1" rgba="0.75 0.8 0.85 1"/>
    <body name="trunk" pos="0 0 0.3">
      <freejoint name="root"/>
      <geom name="trunk" type="box" size="0.134 0.097 0.057" mass="6.0" rgba="0.8 0.5 0.2 1"/>
      <geom name="head" type="box" size="0.03 0.05 0.03" pos="0.15 0 0.01" mass="0.2"/>
      <site name="trunk" pos="0 0 0" size="0.01"/>
      <site name="imu" pos="0 0 0" size="0.01"/>
      <body name="front_left_hip" pos="0.183 0.047 0">
        <joint name="front_left_abduction" class="abduction"/>
        <geom name="front_left_hip" type="cylinder" size="0.046 0.02" pos="0 0.045 0" zaxis="0 1 0" mass="0.7"/>
        <body name="front_left_thigh" pos="0 0.085 0">
          <joint name="front_left_hip" class="hip"/>
          <geom name="front_left_thigh" type="capsule" fromto="0 0 0 0 0 -0.2" size="0.022" mass="1.0"/>
          <body name="front_left_calf" pos="0 0 -0.2">
            <joint name="front_left_knee" class="knee"/>
            <geom name="front_left_calf" type="capsule" fromto="0 0 0 0 0 -0.2" size="0.014" mass="0.17"/>
            <geom name="front_left_foot" class="foot" pos="0 0 -0.2"/>
            <site name="front_left_foot" pos="0 0 -0.2" size="0.01"/>
          </body>
        </body>
      </body>
      <body name="front_right_hip" pos="0.183 -0.047 0">
        <joint name="front_right_abduction" class="abduction"/>
        <geom name="front_right_hip" type="cylinder" size="0.046 0.02" pos="0 -0.045 0" zaxis="0 1 0" mass="0.7"/>
        <body name="front_right_thigh" pos="0 -0.085 0">
          <joint name="front_right_hip" class="hip"/>
          <geom name="front_right_thigh" type="capsule" fromto="0 0 0 0 0 -0.2" size="0.022" mass="1.0"/>
          <body name="front_right_calf" pos="0 0 -0.2">
            <joint name="front_right_knee" class="knee"/>
            <geom name="front_right_calf" type="capsule" fromto="0 0 0 0 0 -0.2" size="0.014" mass="0.17"/>
            <geom name="front_right_foot" class="foot" pos="0 0 -0.2"/>
            <site name="front_right_foot" pos="0 0 -0.2" size="0.01"/>
          </body>
        </body>
      </body>
      <body name="rear_left_hip" pos="-0.183 0.047 0">
        <joint name="rear_left_abduction" class="abduction"/>
        <geom name="rear_left_hip" type="cylinder" size="0.046 0.02" pos="0 0.045 0" zaxis="0 1 0" mass="0.7"/>
        <body name="rear_left_thigh" pos="0 0.085 0">
          <joint name="rear_left_hip" class="hip"/>
          <geom name="rear_left_thigh" type="capsule" fromto="0 0 0 0 0 -0.2" size="0.022" mass="1.0"/>
          <body name="rear_left_calf" pos="0 0 -0.2">
            <joint name="rear_left_knee" class="knee"/>
            <geom name="rear_left_calf" type="capsule" fromto="0 0 0 0 0 -0.2" size="0.014" mass="0.17"/>
            <geom name="rear_left_foot" class="foot" pos="0 0 -0.2"/>
            <site name="rear_left_foot" pos="0 0 -0.2" size="0.01"/>
          </body>
        </body>
      </body>
      <body name="rear_right_hip" pos="-0.183 -0.047 0">
        <joint name="rear_right_abduction" class="abduction"/>
        <geom name="rear_right_hip" type="cylinder" size="0.046 0.02" pos="0 -0.045 0" zaxis="0 1 0" mass="0.7"/>
        <body name="rear_right_thigh" pos="0 -0.085 0">
          <joint name="rear_right_hip" class="hip"/>
          <geom name="rear_right_thigh" type="capsule" fromto="0 0 0 0 0 -0.2" size="0.022" mass="1.0"/>
          <body name="rear_right_calf" pos="0 0 -0.2">
            <joint name="rear_right_knee" class="knee"/>
            <geom name="rear_right_calf" type="capsule" fromto="0 0 0 0 0 -0.2" size="0.014" mass="0.17"/>
            <geom name="rear_right_foot" class="foot" pos="0 0 -0.2"/>
            <site name="rear_right_foot" pos="0 0 -0.2" size="0.01"/>
          </body>
        </body>
      </body>
    </body>
    <body name="goal" mocap="true" pos="1.5 0 0.27">
      <geom name="goal" type="sphere" size="0.05" contype="0" conaffinity="0" rgba="0.2 0.9 0.2 0.5"/>
    </body>
  </worldbody>

  <actuator>
    <position name="front_left_abduction" joint="front_left_abduction" class="abduction"/>
    <position name="front_left_hip" joint="front_left_hip" class="hip"/>
    <position name="front_left_knee" joint="front_left_knee" class="knee"/>
    <position name="front_right_abduction" joint="front_right_abduction" class="abduction"/>
    <position name="front_right_hip" joint="front_right_hip" class="hip"/>
    <position name="front_right_knee" joint="front_right_knee" class="knee"/>
    <position name="rear_left_abduction" joint="rear_left_abduction" class="abduction"/>
    <position name="rear_left_hip" joint="rear_left_hip" class="hip"/>
    <position name="rear_left_knee" joint="rear_left_knee" class="knee"/>
    <position name="rear_right_abduction" joint="rear_right_abduction" class="abduction"/>
    <position name="rear_right_hip" joint="rear_right_hip" class="hip"/>
    <position name="rear_right_knee" joint="rear_right_knee" class="knee"/>
  </actuator>
</mujoco>
