<mujoco model="acrobot task">
  <include file="model.xml"/>

  <custom>
    <numeric name="agent_planner" data="0"/>
    <numeric name="agent_horizon" data="2.0"/>
    <numeric name="agent_timestep" data="0.01"/>
    <numeric name="sampling_trajectories" data="32"/>
    <numeric name="sampling_spline_points" data="10"/>
    <numeric name="sampling_exploration" data="0.2"/>
  </custom>

  <sensor>
    <!-- Cost terms: user="norm weight weight_lo weight_hi [norm params]". -->
    <user name="Distance" dim="2" user="0 50 0 100"/>
    <user name="Velocity" dim="2" user="0 1 0 10"/>
    <user name="Control" dim="1" user="0 0.05 0 1"/>
    <framepos name="trace0" objtype="site" objname="tip"/>
    <framepos name="tip" objtype="site" objname="tip"/>
    <framepos name="target" objtype="site" objname="target"/>
  </sensor>

  <keyframe>
    <!-- Hanging straight down, at rest. -->
    <key name="home" qpos="3.141592653589793 0"/>
  </keyframe>
</mujoco>
