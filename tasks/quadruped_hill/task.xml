<mujoco model="quadruped hill task">
  <include file="../quadruped_flat/model.xml"/>

  <worldbody>
    <!-- Primitive hills: ellipsoids sunk into the floor, the goals on and between them. -->
    <geom name="hill_1" type="ellipsoid" size="1.0 1.0 0.3" pos="1.6 0 -0.12" rgba="0.55 0.65 0.45 1"/>
    <geom name="hill_2" type="ellipsoid" size="0.9 1.2 0.25" pos="2.0 2.0 -0.1" rgba="0.55 0.65 0.45 1"/>
    <geom name="hill_3" type="ellipsoid" size="1.2 0.8 0.2" pos="-0.2 2.2 -0.08" rgba="0.55 0.65 0.45 1"/>
  </worldbody>

  <custom>
    <numeric name="agent_planner" data="0"/>
    <numeric name="agent_horizon" data="0.35"/>
    <numeric name="agent_timestep" data="0.01"/>
    <numeric name="sampling_trajectories" data="32"/>
    <numeric name="sampling_spline_points" data="4"/>
    <numeric name="sampling_exploration" data="0.1"/>
    <numeric name="residual_Height Goal" data="0.25 0.1 0.4"/>
    <!-- Task numerics: waypoints in turn (x y z, m; on and between the hills), how close counts. -->
    <numeric name="waypoints" data="1.0 0 0.4  1.6 0 0.45  2.0 1.2 0.4  2.0 2.0 0.42  0.6 2.2 0.35  -0.2 2.2 0.39  0 0 0.27"/>
    <numeric name="goal_tolerance" data="0.25"/>
    <text name="task_transition" data="Loop|Stay"/>
  </custom>

  <sensor>
    <!-- Cost terms: user="norm weight weight_lo weight_hi [norm params]". -->
    <user name="Upright" dim="2" user="6 1 0 10 0.05"/>
    <user name="Height" dim="1" user="6 2 0 10 0.04"/>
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
         ctrl="0 0.9 -1.8  0 0.9 -1.8  0 0.9 -1.8  0 0.9 -1.8" mpos="1.0 0 0.4"/>
  </keyframe>
</mujoco>
