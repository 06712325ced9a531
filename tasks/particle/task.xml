<mujoco model="particle task">
  <include file="model.xml"/>

  <custom>
    <numeric name="agent_planner" data="0"/>
    <numeric name="agent_horizon" data="0.5"/>
    <numeric name="agent_timestep" data="0.01"/>
    <numeric name="sampling_trajectories" data="16"/>
    <numeric name="sampling_spline_points" data="5"/>
    <numeric name="sampling_exploration" data="0.2"/>
    <!-- The goal moves once the particle is this close (m) and this slow (m/s). -->
    <numeric name="residual_Goal tolerance" data="0.02 0.005 0.1"/>
    <numeric name="residual_Goal speed" data="0.05 0.01 1"/>
  </custom>

  <sensor>
    <!-- Cost terms: user="norm weight weight_lo weight_hi [norm params]". -->
    <user name="Position" dim="2" user="0 5 0 10"/>
    <user name="Velocity" dim="2" user="0 0.1 0 1"/>
    <user name="Control" dim="2" user="0 0.1 0 1"/>
    <framepos name="trace0" objtype="body" objname="pointmass"/>
    <framepos name="position" objtype="body" objname="pointmass"/>
  </sensor>

  <keyframe>
    <key name="home" qpos="-0.2 -0.15" mpos="0.2 0.15 0.01"/>
  </keyframe>
</mujoco>
