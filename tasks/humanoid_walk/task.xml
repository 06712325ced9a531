<mujoco model="humanoid walk task">
  <include file="../humanoid_stand/model.xml"/>

  <custom>
    <!-- iLQG, as MJPC's Humanoid Walk, on 0.01 s knots: at 0.015 s the planning model is too
         coarse for the contacts of stepping, and the humanoid stumbles. -->
    <numeric name="agent_planner" data="2"/>
    <numeric name="agent_horizon" data="0.35"/>
    <numeric name="agent_timestep" data="0.01"/>
    <numeric name="sampling_trajectories" data="64"/>
    <numeric name="sampling_spline_points" data="3"/>
    <numeric name="sampling_exploration" data="0.1"/>
    <numeric name="residual_Torso" data="1.3 1 1.7"/>
    <numeric name="residual_Speed" data="0.5 -3 3"/>
    <numeric name="residual_Heading" data="0 -3.14159 3.14159"/>
  </custom>

  <sensor>
    <!-- Cost terms: user="norm weight weight_lo weight_hi [norm params]". -->
    <user name="Height" dim="1" user="6 100 0 200 0.1"/>
    <user name="Balance" dim="2" user="2 100 0 200 0.1"/>
    <user name="Upright" dim="4" user="2 5 0 10 0.01"/>
    <user name="Heading" dim="2" user="0 1 0 10"/>
    <user name="Posture" dim="21" user="0 0.025 0 1"/>
    <user name="Velocity" dim="2" user="0 40 0 100"/>
    <user name="Move Feet" dim="2" user="7 1 0 10 0.5 3"/>
    <user name="Control" dim="21" user="3 0.025 0 1 0.3"/>
    <framepos name="trace0" objtype="site" objname="head"/>
    <framepos name="head_position" objtype="site" objname="head"/>
    <framepos name="torso_position" objtype="site" objname="torso"/>
    <framezaxis name="torso_zaxis" objtype="site" objname="torso"/>
    <framexaxis name="torso_xaxis" objtype="site" objname="torso"/>
    <framezaxis name="pelvis_zaxis" objtype="site" objname="pelvis"/>
    <framepos name="left_foot_position" objtype="site" objname="left_foot"/>
    <framepos name="right_foot_position" objtype="site" objname="right_foot"/>
    <subtreecom name="torso_subtreecom" body="torso"/>
    <subtreelinvel name="torso_subtreelinvel" body="torso"/>
    <framelinvel name="left_foot_velocity" objtype="site" objname="left_foot"/>
    <framelinvel name="right_foot_velocity" objtype="site" objname="right_foot"/>
  </sensor>

  <keyframe>
    <key name="home" qpos="0 0 1.283 1 0 0 0  0 0 0  0 0 0 0 0 0  0 0 0 0 0 0  0 0 0 0 0 0"/>
  </keyframe>
</mujoco>
