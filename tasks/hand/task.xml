<mujoco model="hand task">
  <include file="model.xml"/>

  <custom>
    <numeric name="agent_planner" data="0"/>
    <numeric name="agent_horizon" data="0.3"/>
    <numeric name="agent_timestep" data="0.01"/>
    <numeric name="sampling_trajectories" data="16"/>
    <numeric name="sampling_spline_points" data="3"/>
    <numeric name="sampling_exploration" data="0.3"/>
    <!-- Task numerics: the goal counts as reached within this angle (rad); the cube counts as
         dropped below this height (m). -->
    <numeric name="goal_tolerance" data="0.3"/>
    <numeric name="drop_height" data="0.15"/>
  </custom>

  <sensor>
    <!-- Cost terms: user="norm weight weight_lo weight_hi [norm params]". -->
    <user name="Cube Position" dim="3" user="1 20 0 100 0.02 2"/>
    <user name="Cube Orientation" dim="3" user="0 5 0 100"/>
    <user name="Cube Velocity" dim="3" user="0 5 0 100"/>
    <user name="Actuation" dim="12" user="0 0.01 0 10"/>
    <user name="Grasp" dim="12" user="0 0.01 0 10"/>
    <user name="Joint Vel." dim="12" user="0 0.0001 0 0.1"/>
    <framepos name="trace0" objtype="site" objname="east_tip"/>
    <framepos name="trace1" objtype="site" objname="north_tip"/>
    <framepos name="trace2" objtype="site" objname="west_tip"/>
    <framepos name="trace3" objtype="site" objname="south_tip"/>
    <framepos name="cube_position" objtype="body" objname="cube"/>
    <framequat name="cube_orientation" objtype="body" objname="cube"/>
    <framelinvel name="cube_velocity" objtype="body" objname="cube"/>
    <framepos name="palm_position" objtype="site" objname="palm_center"/>
  </sensor>

  <keyframe>
    <!-- The first goal: an eighth of a turn about the vertical. -->
    <key name="home" qpos="0 1.4 2.3  0 1.4 2.3  0 1.4 2.3  0 1.4 2.3  0 0 0.24 1 0 0 0"
         ctrl="0 1.4 2.3  0 1.4 2.3  0 1.4 2.3  0 1.4 2.3"
         mpos="0.12 0 0.26" mquat="0.92388 0 0 0.382683"/>
  </keyframe>
</mujoco>
