<mujoco model="humanoid stand task">
  <include file="model.xml"/>

  <custom>
    <numeric name="agent_planner" data="0"/>
    <numeric name="agent_horizon" data="0.35"/>
    <numeric name="agent_timestep" data="0.015"/>
    <numeric name="sampling_trajectories" data="48"/>
    <numeric name="sampling_spline_points" data="3"/>
    <numeric name="sampling_exploration" data="0.1"/>
    <numeric name="residual_Height Goal" data="1.4 0 1.5"/>
  </custom>

  <sensor>
    <!-- Cost terms: user="norm weight weight_lo weight_hi [norm params]". -->
    <user name="Height" dim="1" user="6 100 0 100 0.1"/>
    <user name="Balance" dim="1" user="6 50 0 100 0.1"/>
    <user name="CoM Vel." dim="2" user="0 10 0 100"/>
    <user name="Joint Vel." dim="21" user="0 0.01 0 0.1"/>
    <user name="Control" dim="21" user="3 0.025 0 0.1 0.3"/>
    <framepos name="trace0" objtype="site" objname="head"/>
    <framepos name="head_position" objtype="site" objname="head"/>
    <framepos name="left_foot_position" objtype="site" objname="left_foot"/>
    <framepos name="right_foot_position" objtype="site" objname="right_foot"/>
    <subtreecom name="torso_subtreecom" body="torso"/>
    <subtreelinvel name="torso_subtreelinvel" body="torso"/>
  </sensor>

  <keyframe>
    <key name="home" qpos="0 0 1.283 1 0 0 0  0 0 0  0 0 0 0 0 0  0 0 0 0 0 0  0 0 0 0 0 0"/>
  </keyframe>
</mujoco>
