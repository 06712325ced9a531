<mujoco model="walker task">
  <include file="model.xml"/>

  <custom>
    <numeric name="agent_planner" data="2"/>
    <numeric name="agent_horizon" data="0.8"/>
    <numeric name="agent_timestep" data="0.01"/>
    <numeric name="ilqg_num_rollouts" data="4"/>
    <numeric name="residual_Height Goal" data="1.2 0.5 1.2"/>
    <numeric name="residual_Speed Goal" data="0 -5 5"/>
  </custom>

  <sensor>
    <!-- Cost terms: user="norm weight weight_lo weight_hi [norm params]". -->
    <user name="Control" dim="6" user="0 0.1 0 1"/>
    <user name="Height" dim="1" user="0 10 0 100"/>
    <user name="Rotation" dim="1" user="0 10 0 30"/>
    <user name="Speed" dim="1" user="0 1 0 10"/>
    <framepos name="trace0" objtype="site" objname="torso"/>
    <framepos name="torso_position" objtype="site" objname="torso"/>
    <framezaxis name="torso_zaxis" objtype="site" objname="torso"/>
    <subtreelinvel name="torso_subtreelinvel" body="torso"/>
  </sensor>

  <keyframe>
    <key name="home" qpos="0 0 0 0 0 0 0 0 0"/>
  </keyframe>
</mujoco>
