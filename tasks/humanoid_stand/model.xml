<!-- A 3D humanoid of capsules: free torso, 21 actuated hinges (abdomen 3, hips 3 + knee + ankle 2
     per leg, shoulders 2 + elbow per arm), torque motors. Proportions after DeepMind Control's
     humanoid. Shared by humanoid_stand and humanoid_walk. -->
<mujoco model="humanoid">
  <compiler angle="degree"/>
  <option timestep="0.005"/>

  <default>
    <motor ctrlrange="-1 1" ctrllimited="true"/>
    <default class="body">
      <geom type="capsule" condim="1" friction="0.7" solimp=".9 .99 .003" solref=".015 1"
            rgba="0.8 0.6 0.4 1"/>
      <joint type="hinge" damping=".2" stiffness="1" armature=".01" limited="true"
             solimplimit="0 .99 .01"/>
      <default class="big_joint">
        <joint damping="5" stiffness="10"/>
        <default class="big_stiff_joint">
          <joint stiffness="20"/>
        </default>
      </default>
      <default class="foot">
        <geom condim="3" friction="1.0" rgba="0.5 0.4 0.3 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <light name="sun" pos="0 0 6" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="30 30 0.1" condim="3" friction="1" rgba="0.75 0.8 0.85 1"/>
    <body name="torso" pos="0 0 1.3" childclass="body">
      <freejoint name="root"/>
      <geom name="torso" fromto="0 -.07 0 0 .07 0" size=".07"/>
      <geom name="upper_waist" fromto="-.01 -.06 -.12 -.01 .06 -.12" size=".06"/>
      <geom name="head" type="sphere" size=".09" pos="0 0 .19"/>
      <site name="head" pos="0 0 .19" size=".01"/>
      <site name="torso" pos="0 0 0" size=".01"/>
      <body name="lower_waist" pos="-.01 0 -.26">
        <geom name="lower_waist" fromto="0 -.06 0 0 .06 0" size=".06"/>
        <joint name="abdomen_z" pos="0 0 .065" axis="0 0 1" range="-45 45" class="big_stiff_joint"/>
        <joint name="abdomen_y" pos="0 0 .065" axis="0 1 0" range="-75 30" class="big_joint"/>
        <body name="pelvis" pos="0 0 -.165">
          <joint name="abdomen_x" pos="0 0 .1" axis="1 0 0" range="-35 35" class="big_joint"/>
          <geom name="butt" fromto="-.02 -.07 0 -.02 .07 0" size=".09"/>
          <site name="pelvis" pos="0 0 0" size=".01"/>
          <body name="right_thigh" pos="0 -.1 -.04">
            <joint name="right_hip_x" axis="1 0 0" range="-25 5" class="big_joint"/>
            <joint name="right_hip_z" axis="0 0 1" range="-60 35" class="big_joint"/>
            <joint name="right_hip_y" axis="0 1 0" range="-110 20" class="big_stiff_joint"/>
            <geom name="right_thigh" fromto="0 0 0 0 .01 -.34" size=".06"/>
            <body name="right_shin" pos="0 .01 -.403">
              <joint name="right_knee" pos="0 0 .02" axis="0 -1 0" range="-160 2"/>
              <geom name="right_shin" fromto="0 0 0 0 0 -.3" size=".049"/>
              <body name="right_foot" pos="0 0 -.39">
                <joint name="right_ankle_y" pos="0 0 .08" axis="0 1 0" range="-50 50" stiffness="6"/>
                <joint name="right_ankle_x" pos="0 0 .04" axis="1 0 .5" range="-50 50" stiffness="3"/>
                <geom name="right_right_foot" class="foot" fromto="-.07 -.02 0 .14 -.04 0" size=".027"/>
                <geom name="left_right_foot" class="foot" fromto="-.07 0 0 .14  .02 0" size=".027"/>
                <site name="right_foot" pos=".035 -.01 -.027" size=".01"/>
              </body>
            </body>
          </body>
          <body name="left_thigh" pos="0 .1 -.04">
            <joint name="left_hip_x" axis="-1 0 0" range="-25 5" class="big_joint"/>
            <joint name="left_hip_z" axis="0 0 -1" range="-60 35" class="big_joint"/>
            <joint name="left_hip_y" axis="0 1 0" range="-110 20" class="big_stiff_joint"/>
            <geom name="left_thigh" fromto="0 0 0 0 -.01 -.34" size=".06"/>
            <body name="left_shin" pos="0 -.01 -.403">
              <joint name="left_knee" pos="0 0 .02" axis="0 -1 0" range="-160 2"/>
              <geom name="left_shin" fromto="0 0 0 0 0 -.3" size=".049"/>
              <body name="left_foot" pos="0 0 -.39">
                <joint name="left_ankle_y" pos="0 0 .08" axis="0 1 0" range="-50 50" stiffness="6"/>
                <joint name="left_ankle_x" pos="0 0 .04" axis="1 0 .5" range="-50 50" stiffness="3"/>
                <geom name="left_left_foot" class="foot" fromto="-.07 .02 0 .14 .04 0" size=".027"/>
                <geom name="right_left_foot" class="foot" fromto="-.07 0 0 .14 -.02 0" size=".027"/>
                <site name="left_foot" pos=".035 .01 -.027" size=".01"/>
              </body>
            </body>
          </body>
        </body>
      </body>
      <body name="right_upper_arm" pos="0 -.17 .06">
        <joint name="right_shoulder1" axis="2 1 1" range="-85 60"/>
        <joint name="right_shoulder2" axis="0 -1 1" range="-85 60"/>
        <geom name="right_upper_arm" fromto="0 0 0 .16 -.16 -.16" size=".04 .16"/>
        <body name="right_lower_arm" pos=".18 -.18 -.18">
          <joint name="right_elbow" axis="0 -1 1" range="-90 50" stiffness="0"/>
          <geom name="right_lower_arm" fromto=".01 .01 .01 .17 .17 .17" size=".031"/>
          <geom name="right_hand" type="sphere" size=".04" pos=".18 .18 .18"/>
        </body>
      </body>
      <body name="left_upper_arm" pos="0 .17 .06">
        <joint name="left_shoulder1" axis="2 -1 1" range="-60 85"/>
        <joint name="left_shoulder2" axis="0 1 1" range="-60 85"/>
        <geom name="left_upper_arm" fromto="0 0 0 .16 .16 -.16" size=".04 .16"/>
        <body name="left_lower_arm" pos=".18 .18 -.18">
          <joint name="left_elbow" axis="0 -1 -1" range="-90 50" stiffness="0"/>
          <geom name="left_lower_arm" fromto=".01 -.01 .01 .17 -.17 .17" size=".031"/>
          <geom name="left_hand" type="sphere" size=".04" pos=".18 -.18 .18"/>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <exclude body1="torso" body2="lower_waist"/>
    <exclude body1="lower_waist" body2="pelvis"/>
  </contact>

  <actuator>
    <motor name="abdomen_y" gear="40" joint="abdomen_y"/>
    <motor name="abdomen_z" gear="40" joint="abdomen_z"/>
    <motor name="abdomen_x" gear="40" joint="abdomen_x"/>
    <motor name="right_hip_x" gear="40" joint="right_hip_x"/>
    <motor name="right_hip_z" gear="40" joint="right_hip_z"/>
    <motor name="right_hip_y" gear="120" joint="right_hip_y"/>
    <motor name="right_knee" gear="80" joint="right_knee"/>
    <motor name="right_ankle_x" gear="20" joint="right_ankle_x"/>
    <motor name="right_ankle_y" gear="20" joint="right_ankle_y"/>
    <motor name="left_hip_x" gear="40" joint="left_hip_x"/>
    <motor name="left_hip_z" gear="40" joint="left_hip_z"/>
    <motor name="left_hip_y" gear="120" joint="left_hip_y"/>
    <motor name="left_knee" gear="80" joint="left_knee"/>
    <motor name="left_ankle_x" gear="20" joint="left_ankle_x"/>
    <motor name="left_ankle_y" gear="20" joint="left_ankle_y"/>
    <motor name="right_shoulder1" gear="20" joint="right_shoulder1"/>
    <motor name="right_shoulder2" gear="20" joint="right_shoulder2"/>
    <motor name="right_elbow" gear="40" joint="right_elbow"/>
    <motor name="left_shoulder1" gear="20" joint="left_shoulder1"/>
    <motor name="left_shoulder2" gear="20" joint="left_shoulder2"/>
    <motor name="left_elbow" gear="40" joint="left_elbow"/>
  </actuator>
</mujoco>
