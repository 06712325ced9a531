<!-- A 7-DoF arm with the kinematics of a Franka Emika Panda (capsule links, gravity-compensated,
     joint-position actuators) and a parallel gripper (two coupled fingers, one actuator), on a
     table with a box to move. -->
<mujoco model="panda">
  <compiler angle="radian" autolimits="true"/>
  <!-- Elliptic cones and a high impratio: grasped objects do not creep out of the fingers. -->
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>

  <default>
    <geom contype="1" conaffinity="1" friction="1 0.005 0.0001" solref="0.01 1"/>
    <joint damping="20" armature="0.5"/>
    <default class="link">
      <geom type="capsule" rgba="0.92 0.92 0.95 1" contype="0" conaffinity="0"/>
    </default>
    <default class="big">
      <position kp="400" forcerange="-87 87"/>
    </default>
    <default class="small">
      <position kp="200" forcerange="-12 12"/>
    </default>
    <default class="finger">
      <geom type="box" size="0.008 0.004 0.024" rgba="0.2 0.2 0.2 1" friction="2 0.01 0.001"
            condim="4"/>
      <joint type="slide" axis="0 1 0" range="0 0.04" damping="5" armature="0.01"/>
    </default>
  </default>

  <worldbody>
    <light name="sun" pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.1" rgba="0.75 0.8 0.85 1"/>
    <geom name="table" type="box" size="0.4 0.5 0.2" pos="0.5 0 0.2" rgba="0.6 0.45 0.3 1"/>
    <body name="link0" pos="0 0 0.4">
      <geom name="link0" class="link" fromto="0 0 0 0 0 0.14" size="0.06"/>
      <body name="link1" pos="0 0 0.333" gravcomp="1">
        <joint name="joint1" axis="0 0 1" range="-2.8973 2.8973"/>
        <geom name="link1" class="link" fromto="0 0 -0.19 0 0 0" size="0.06"/>
        <body name="link2" quat="0.707107 -0.707107 0 0" gravcomp="1">
          <joint name="joint2" axis="0 0 1" range="-1.7628 1.7628"/>
          <geom name="link2" class="link" fromto="0 0 0 0 -0.19 0" size="0.06"/>
          <body name="link3" pos="0 -0.316 0" quat="0.707107 0.707107 0 0" gravcomp="1">
            <joint name="joint3" axis="0 0 1" range="-2.8973 2.8973"/>
            <geom name="link3" class="link" fromto="0 0 -0.12 0 0 0" size="0.055"/>
            <body name="link4" pos="0.0825 0 0" quat="0.707107 0.707107 0 0" gravcomp="1">
              <joint name="joint4" axis="0 0 1" range="-3.0718 -0.0698"/>
              <geom name="link4" class="link" fromto="0 0 0 -0.0825 0.12 0" size="0.055"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="0.707107 -0.707107 0 0" gravcomp="1">
                <joint name="joint5" axis="0 0 1" range="-2.8973 2.8973"/>
                <geom name="link5" class="link" fromto="0 0 -0.26 0 0 0" size="0.05"/>
                <body name="link6" quat="0.707107 0.707107 0 0" gravcomp="1">
                  <joint name="joint6" axis="0 0 1" range="-0.0175 3.7525"/>
                  <geom name="link6" class="link" fromto="0 0 0 0.088 0 0" size="0.045"/>
                  <body name="link7" pos="0.088 0 0" quat="0.707107 0.707107 0 0" gravcomp="1">
                    <joint name="joint7" axis="0 0 1" range="-2.8973 2.8973"/>
                    <geom name="link7" class="link" fromto="0 0 0 0 0 0.107" size="0.04"/>
                    <body name="hand" pos="0 0 0.107" quat="0.92388 0 0 -0.382683" gravcomp="1">
                      <geom name="hand" type="box" size="0.02 0.09 0.025" pos="0 0 0.03" rgba="0.9 0.9 0.9 1"
                            contype="0" conaffinity="0"/>
                      <site name="grasp" pos="0 0 0.105" size="0.01"/>
                      <body name="left_finger" pos="0 0 0.0584" gravcomp="1">
                        <joint name="left_finger" class="finger"/>
                        <geom name="left_finger" class="finger" pos="0 0.008 0.04"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" gravcomp="1">
                        <joint name="right_finger" class="finger" axis="0 -1 0"/>
                        <geom name="right_finger" class="finger" pos="0 -0.008 0.04"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="box" pos="0.5 0 0.425">
      <freejoint name="box"/>
      <geom name="box" type="box" size="0.02 0.02 0.025" mass="0.2" rgba="0.8 0.2 0.2 1"
            friction="1.5 0.01 0.001" condim="4"/>
    </body>
    <body name="goal" mocap="true" pos="0.5 0.3 0.6">
      <geom name="goal" type="box" size="0.02 0.02 0.025" contype="0" conaffinity="0" rgba="0.2 0.9 0.2 0.4"/>
    </body>
  </worldbody>

  <equality>
    <joint name="fingers" joint1="left_finger" joint2="right_finger" polycoef="0 1 0 0 0"/>
  </equality>

  <actuator>
    <position name="joint1" joint="joint1" class="big" ctrlrange="-2.8973 2.8973"/>
    <position name="joint2" joint="joint2" class="big" ctrlrange="-1.7628 1.7628"/>
    <position name="joint3" joint="joint3" class="big" ctrlrange="-2.8973 2.8973"/>
    <position name="joint4" joint="joint4" class="big" ctrlrange="-3.0718 -0.0698"/>
    <position name="joint5" joint="joint5" class="small" ctrlrange="-2.8973 2.8973"/>
    <position name="joint6" joint="joint6" class="small" ctrlrange="-0.0175 3.7525"/>
    <position name="joint7" joint="joint7" class="small" ctrlrange="-2.8973 2.8973"/>
    <position name="gripper" joint="left_finger" kp="300" ctrlrange="0 0.04" forcerange="-10 10"/>
  </actuator>
</mujoco>
