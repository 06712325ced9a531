<mujoco model="quadrotor task">
  <include file="model.xml"/>

  <custom>
    <numeric name="agent_planner" data="0"/>
    <numeric name="agent_horizon" data="0.5"/>
    <numeric name="agent_timestep" data="0.01"/>
    <numeric name="sampling_trajectories" data="32"/>
    <numeric name="sampling_spline_points" data="5"/>
    <numeric name="sampling_exploration" data="0.1"/>
    <!-- Task numerics: goal positions visited in turn (x y z, m) and how close counts (m). -->
    <numeric name="waypoints" data="1 0 1  0 1 1.5  -1 0 1  0 -1 1.2"/>
    <numeric name="goal_tolerance" data="0.2"/>
    <text name="task_transition" data="Loop|Hover"/>
  </custom>

  <sensor>
    <!-- Cost terms: user="norm weight weight_lo weight_hi [norm params]". -->
    <user name="Position" dim="3" user="0 25 0 100"/>
    <user name="Linear Velocity" dim="3" user="0 1.25 0 10"/>
    <user name="Angular Velocity" dim="3" user="0 1.25 0 10"/>
    <user name="Orientation" dim="3" user="0 1 0 10"/>
    <user name="Control" dim="4" user="0 0.001 0 0.1"/>
    <framepos name="trace0" objtype="body" objname="quadrotor"/>
    <framepos name="position" objtype="body" objname="quadrotor"/>
    <framequat name="orientation" objtype="body" objname="quadrotor"/>
    <framelinvel name="linear_velocity" objtype="body" objname="quadrotor"/>
    <gyro name="gyro" site="imu"/>
  </sensor>

  <keyframe>
    <key name="home" qpos="0 0 0.3 1 0 0 0" mpos="1 0 1" mquat="1 0 0 0" ctrl="2.207 2.207 2.207 2.207"/>
  </keyframe>
</mujoco>
