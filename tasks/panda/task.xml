<mujoco model="panda task">
  <include file="model.xml"/>

  <custom>
    <!-- Gradient descent: the Grasp term's gradient closes the fingers, which sampling's noise
         (relative to each actuator's range) would take thousands of iterations to find. -->
    <numeric name="agent_planner" data="1"/>
    <numeric name="agent_horizon" data="0.5"/>
    <numeric name="agent_timestep" data="0.01"/>
    <numeric name="gradient_spline_points" data="5"/>
    <numeric name="sampling_trajectories" data="32"/>
    <numeric name="sampling_spline_points" data="5"/>
    <numeric name="sampling_exploration" data="0.04"/>
  </custom>

  <sensor>
    <!-- Cost terms: user="norm weight weight_lo weight_hi [norm params]". -->
    <user name="Reach" dim="3" user="2 4 0 10 0.005"/>
    <user name="Bring" dim="3" user="2 2 0 10 0.003"/>
    <user name="Orientation" dim="3" user="0 0.2 0 10"/>
    <user name="Grasp" dim="1" user="0 100 0 1000"/>
    <user name="Point Down" dim="3" user="0 3 0 10"/>
    <user name="Posture" dim="7" user="0 0.01 0 1"/>
    <user name="Joint Vel." dim="7" user="0 0.01 0 0.1"/>
    <framepos name="trace0" objtype="site" objname="grasp"/>
    <framepos name="trace1" objtype="body" objname="box"/>
    <framepos name="grasp_position" objtype="site" objname="grasp"/>
    <framepos name="box_position" objtype="body" objname="box"/>
    <framequat name="box_orientation" objtype="body" objname="box"/>
    <framezaxis name="grasp_zaxis" objtype="site" objname="grasp"/>
  </sensor>

  <keyframe>
    <key name="home" qpos="0 0.3 0 -2.2 0 2.5 0.785 0.04 0.04  0.5 0 0.425 1 0 0 0"
         ctrl="0 0.3 0 -2.2 0 2.5 0.785 0.04" mpos="0.5 0.3 0.6" mquat="1 0 0 0"/>
  </keyframe>
</mujoco>
