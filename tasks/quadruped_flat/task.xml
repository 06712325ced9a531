<mujoco model="quadruped flat task">
  <include file="model.xml"/>

  <custom>
    <numeric name="agent_planner" data="0"/>
    <numeric name="agent_horizon" data="0.35"/>
    <numeric name="agent_timestep" data="0.01"/>
    <numeric name="sampling_trajectories" data="16"/>
    <numeric name="sampling_spline_points" data="3"/>
    <numeric name="sampling_exploration" data="0.1"/>
    <numeric name="residual_Height Goal" data="0.25 0.1 0.4"/>
    <!-- Task numerics: the goal loop (x y, m), its height (m) and how close counts (m). -->
    <numeric name="loop" data="1.5 0  1.5 1.5  0 1.5  0 0"/>
    <numeric name="goal_height" data="0.27"/>
    <numeric name="goal_tolerance" data="0.25"/>
    <text name="task_transition" data="Loop|Stay"/>
  </custom>

  <sensor>
    <!-- Cost terms: user="norm weight weight_lo weight_hi [norm params]". -->
    <user name="Upright" dim="2" user="6 1 0 10 0.05"/>
    <user name="Height" dim="1" user="6 4 0 10 0.04"/>
    <user name="Position" dim="2" user="2 1 0 10 0.1"/>
    <user name="Heading" dim="2" user="0 0.5 0 10"/>
    <user name="Posture" dim="12" user="0 0.02 0 1"/>
    <user name="Effort" dim="12" user="0 0.03 0 1"/>
    <framepos name="trace0" objtype="site" objname="trunk"/>
    <framepos name="trunk_position" objtype="site" objname="trunk"/>
    <framezaxis name="trunk_zaxis" objtype="site" objname="trunk"/>
    <framexaxis name="trunk_xaxis" objtype="site" objname="trunk"/>
    <framepos name="front_left_foot_position" objtype="site" objname="front_left_foot"/>
    <framepos name="front_right_foot_position" objtype="site" objname="front_right_foot"/>
    <framepos name="rear_left_foot_position" objtype="site" objname="rear_left_foot"/>
    <framepos name="rear_right_foot_position" objtype="site" objname="rear_right_foot"/>
    <!-- The feet's plans, drawn by the viewer and videos (the trunk's is inside the trunk). -->
    <framepos name="trace1" objtype="site" objname="front_left_foot"/>
    <framepos name="trace2" objtype="site" objname="front_right_foot"/>
    <framepos name="trace3" objtype="site" objname="rear_left_foot"/>
    <framepos name="trace4" objtype="site" objname="rear_right_foot"/>
  </sensor>

  <keyframe>
    <key name="home" qpos="0 0 0.27 1 0 0 0  0 0.9 -1.8  0 0.9 -1.8  0 0.9 -1.8  0 0.9 -1.8"
         ctrl="0 0.9 -1.8  0 0.9 -1.8  0 0.9 -1.8  0 0.9 -1.8" mpos="1.5 0 0.27"/>
  </keyframe>
</mujoco>
