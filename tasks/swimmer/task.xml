<mujoco model="swimmer task">
  <include file="model.xml"/>

  <custom>
    <numeric name="agent_planner" data="2"/>
    <numeric name="agent_horizon" data="0.7"/>
    <!-- 0.02 s knots and derivatives at every other knot: faster than real time on 2 cores. -->
    <numeric name="agent_timestep" data="0.02"/>
    <numeric name="ilqg_derivative_skip" data="1"/>
    <numeric name="ilqg_num_rollouts" data="4"/>
    <!-- For the sampling planners (and iLQS's sampling half): at the default 0.1 the swimmer
         hovered short of its first target on half the seeds (iLQS on 2 in 10); 0.2 reaches it
         on 10 in 10 (iLQS 20 in 20). -->
    <numeric name="sampling_exploration" data="0.2"/>
    <!-- The target moves once the nose is this close (m). -->
    <numeric name="residual_Target radius" data="0.05 0.01 0.2"/>
  </custom>

  <sensor>
    <!-- Cost terms: user="norm weight weight_lo weight_hi [norm params]". -->
    <user name="Control" dim="5" user="0 0.1 0 1"/>
    <user name="Distance" dim="2" user="2 10 0 100 0.02"/>
    <framepos name="trace0" objtype="site" objname="nose"/>
    <framepos name="nose" objtype="site" objname="nose"/>
    <framepos name="target" objtype="body" objname="target"/>
  </sensor>

  <keyframe>
    <key name="home" qpos="0 0 0 0 0 0 0 0" mpos="0.3 0.15 0"/>
  </keyframe>
</mujoco>
