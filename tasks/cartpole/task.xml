<mujoco model="cartpole task">
  <include file="model.xml"/>

  <custom>
    <numeric name="agent_planner" data="0"/>
    <numeric name="agent_horizon" data="1.0"/>
    <numeric name="agent_timestep" data="0.01"/>
    <numeric name="sampling_trajectories" data="16"/>
    <numeric name="sampling_spline_points" data="10"/>
    <numeric name="sampling_exploration" data="0.5"/>
    <numeric name="residual_Goal" data="0 -1.5 1.5"/>
  </custom>

  <sensor>
    <!-- Cost terms: user="norm weight weight_lo weight_hi [norm params]". -->
    <user name="Vertical" dim="1" user="6 10 0 100 0.01"/>
    <user name="Centered" dim="1" user="6 3 0 100 0.1"/>
    <user name="Velocity" dim="1" user="0 0.1 0 1"/>
    <user name="Control" dim="1" user="0 0.1 0 1"/>
    <framepos name="trace0" objtype="site" objname="tip"/>
  </sensor>

  <keyframe>
    <!-- Hanging straight down, at rest. -->
    <key name="home" qpos="0 3.141592653589793"/>
  </keyframe>
</mujoco>
