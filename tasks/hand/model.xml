<!-- A four-finger hand, palm up, holding a cube: each finger has a yaw joint at its base (sweeping
     sideways), a flexion joint (raising it) and a curl joint, all position-controlled (12
     actuators). A mocap ghost cube shows the goal orientation. -->
<mujoco model="hand">
  <compiler angle="radian"/>
  <option timestep="0.005" cone="elliptic" impratio="10"/>
  <size nuserdata="2"/>

  <default>
    <geom friction="1 0.01 0.001" condim="4" rgba="0.8 0.65 0.55 1"/>
    <joint damping="0.05" armature="0.002"/>
    <position kp="2" forcerange="-1.5 1.5"/>
    <default class="yaw">
      <joint axis="0 0 1" range="-0.6 0.6"/>
      <position ctrlrange="-0.6 0.6"/>
    </default>
    <default class="flex">
      <!-- Positive flexion raises the finger out of the palm's plane. -->
      <joint axis="0 -1 0" range="-0.2 1.6"/>
      <position ctrlrange="-0.2 1.6"/>
    </default>
    <default class="curl">
      <joint axis="0 -1 0" range="0 2.4"/>
      <position ctrlrange="0 2.4"/>
    </default>
  </default>

  <worldbody>
    <light name="sun" pos="0 0 1.5" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="1 1 0.1" rgba="0.75 0.8 0.85 1"/>
    <body name="palm" pos="0 0 0.2">
      <geom name="palm" type="box" size="0.055 0.055 0.01" rgba="0.7 0.55 0.45 1" friction="0.2 0.005 0.0001"/>
      <site name="palm_center" pos="0 0 0.03" size="0.005"/>
      <body name="east_base" pos="0.055 0 0.01" euler="0 0 0">
        <joint name="east_yaw" class="yaw"/>
        <geom name="east_knuckle" type="sphere" size="0.012" rgba="0.7 0.55 0.45 1"/>
        <body name="east_proximal">
          <joint name="east_flex" class="flex"/>
          <geom name="east_proximal" type="capsule" fromto="0 0 0 0.045 0 0" size="0.01"/>
          <body name="east_distal" pos="0.045 0 0">
            <joint name="east_curl" class="curl"/>
            <geom name="east_distal" type="capsule" fromto="0 0 0 0.035 0 0" size="0.009"/>
            <site name="east_tip" pos="0.035 0 0" size="0.005"/>
          </body>
        </body>
      </body>
      <body name="north_base" pos="0 0.055 0.01" euler="0 0 90">
        <joint name="north_yaw" class="yaw"/>
        <geom name="north_knuckle" type="sphere" size="0.012" rgba="0.7 0.55 0.45 1"/>
        <body name="north_proximal">
          <joint name="north_flex" class="flex"/>
          <geom name="north_proximal" type="capsule" fromto="0 0 0 0.045 0 0" size="0.01"/>
          <body name="north_distal" pos="0.045 0 0">
            <joint name="north_curl" class="curl"/>
            <geom name="north_distal" type="capsule" fromto="0 0 0 0.035 0 0" size="0.009"/>
            <site name="north_tip" pos="0.035 0 0" size="0.005"/>
          </body>
        </body>
      </body>
      <body name="west_base" pos="-0.055 0 0.01" euler="0 0 180">
        <joint name="west_yaw" class="yaw"/>
        <geom name="west_knuckle" type="sphere" size="0.012" rgba="0.7 0.55 0.45 1"/>
        <body name="west_proximal">
          <joint name="west_flex" class="flex"/>
          <geom name="west_proximal" type="capsule" fromto="0 0 0 0.045 0 0" size="0.01"/>
          <body name="west_distal" pos="0.045 0 0">
            <joint name="west_curl" class="curl"/>
            <geom name="west_distal" type="capsule" fromto="0 0 0 0.035 0 0" size="0.009"/>
            <site name="west_tip" pos="0.035 0 0" size="0.005"/>
          </body>
        </body>
      </body>
      <body name="south_base" pos="0 -0.055 0.01" euler="0 0 270">
        <joint name="south_yaw" class="yaw"/>
        <geom name="south_knuckle" type="sphere" size="0.012" rgba="0.7 0.55 0.45 1"/>
        <body name="south_proximal">
          <joint name="south_flex" class="flex"/>
          <geom name="south_proximal" type="capsule" fromto="0 0 0 0.045 0 0" size="0.01"/>
          <body name="south_distal" pos="0.045 0 0">
            <joint name="south_curl" class="curl"/>
            <geom name="south_distal" type="capsule" fromto="0 0 0 0.035 0 0" size="0.009"/>
            <site name="south_tip" pos="0.035 0 0" size="0.005"/>
          </body>
        </body>
      </body>
    </body>
    <body name="cube" pos="0 0 0.24">
      <freejoint name="cube"/>
      <geom name="cube" type="box" size="0.03 0.03 0.03" mass="0.1" rgba="0.9 0.3 0.2 1"/>
      <geom name="cube_marker" type="box" size="0.031 0.01 0.01" pos="0 0 0.02" mass="0"
            rgba="1 1 1 1" contype="0" conaffinity="0"/>
    </body>
    <body name="goal" mocap="true" pos="0.12 0 0.26">
      <geom name="goal" type="box" size="0.03 0.03 0.03" contype="0" conaffinity="0" rgba="0.2 0.9 0.2 0.4"/>
      <geom name="goal_marker" type="box" size="0.031 0.01 0.01" pos="0 0 0.02" contype="0"
            conaffinity="0" rgba="1 1 1 0.6"/>
    </body>
  </worldbody>

  <contact>
    <!-- The fingers rest on the palm's rim: they may not jam against it. -->
    <exclude body1="palm" body2="east_proximal"/>
    <exclude body1="palm" body2="east_distal"/>
    <exclude body1="palm" body2="north_proximal"/>
    <exclude body1="palm" body2="north_distal"/>
    <exclude body1="palm" body2="west_proximal"/>
    <exclude body1="palm" body2="west_distal"/>
    <exclude body1="palm" body2="south_proximal"/>
    <exclude body1="palm" body2="south_distal"/>
  </contact>

  <actuator>
    <position name="east_yaw" joint="east_yaw" class="yaw"/>
    <position name="east_flex" joint="east_flex" class="flex"/>
    <position name="east_curl" joint="east_curl" class="curl"/>
    <position name="north_yaw" joint="north_yaw" class="yaw"/>
    <position name="north_flex" joint="north_flex" class="flex"/>
    <position name="north_curl" joint="north_curl" class="curl"/>
    <position name="west_yaw" joint="west_yaw" class="yaw"/>
    <position name="west_flex" joint="west_flex" class="flex"/>
    <position name="west_curl" joint="west_curl" class="curl"/>
    <position name="south_yaw" joint="south_yaw" class="yaw"/>
    <position name="south_flex" joint="south_flex" class="flex"/>
    <position name="south_curl" joint="south_curl" class="curl"/>
  </actuator>
</mujoco>
