<!-- The task file: includes the robot unchanged, adds a target, the cost terms and settings. -->
<mujoco model="reacher task">
  <include file="robot.xml"/>

  <worldbody>
    <body name="target" mocap="true" pos="0.25 0.15 0.05">
      <geom name="target" type="sphere" size="0.02" contype="0" conaffinity="0" rgba="0.2 0.8 0.2 0.5"/>
    </body>
  </worldbody>

  <size nuserdata="1"/>

  <custom>
    <numeric name="agent_planner" data="0"/>          <!-- predictive sampling -->
    <numeric name="agent_horizon" data="0.5"/>        <!-- s -->
    <numeric name="agent_timestep" data="0.01"/>      <!-- s -->
    <numeric name="sampling_trajectories" data="16"/>
    <numeric name="sampling_exploration" data="0.2"/>
    <numeric name="residual_Reach radius" data="0.02 0.005 0.1"/>   <!-- value lo hi, m -->
  </custom>

  <sensor>
    <!-- Cost terms first: user="norm weight weight_lo weight_hi [norm params]". -->
    <user name="Distance" dim="2" user="2 10 0 100 0.02"/>   <!-- L2 norm, p = 0.02 -->
    <user name="Velocity" dim="2" user="0 0.05 0 1"/>
    <user name="Control" dim="2" user="0 0.01 0 1"/>
    <!-- Then what the residual reads, and trace0 (drawn along plans). -->
    <framepos name="trace0" objtype="site" objname="fingertip"/>
    <framepos name="fingertip_position" objtype="site" objname="fingertip"/>
  </sensor>

  <keyframe>
    <key name="home" qpos="0.3 0.5" mpos="0.25 0.15 0.05"/>
  </keyframe>
</mujoco>
