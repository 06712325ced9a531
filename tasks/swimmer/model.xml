<mujoco model="swimmer">
  <!-- Six 0.1 m capsule links in a dense fluid (MuJoCo's ellipsoid fluid model), moving
       in the horizontal plane: the head slides in x, y and turns about z; five hinges, each with
       a motor, bend the body. -->
  <option timestep="0.01" integrator="implicit" density="3000" gravity="0 0 0">
    <flag contact="disable"/>
  </option>

  <default>
    <geom type="capsule" size="0.01" density="1000" fluidshape="ellipsoid" rgba="0.3 0.5 0.8 1"/>
    <joint damping="1e-4"/>
    <motor gear="5e-2" ctrllimited="true" ctrlrange="-1 1"/>
  </default>

  <worldbody>
    <light name="light" pos="0 0 2"/>
    <geom name="floor" type="plane" pos="0 0 -0.05" size="2 2 0.1" rgba="0.8 0.85 0.9 1" fluidshape="none"/>
    <body name="target" mocap="true" pos="0.3 0.15 0">
      <geom name="target" type="sphere" size="0.02" contype="0" conaffinity="0" rgba="0 0.8 0 0.5" fluidshape="none"/>
    </body>
    <body name="head" pos="0 0 0">
      <joint name="root_x" type="slide" axis="1 0 0"/>
      <joint name="root_y" type="slide" axis="0 1 0"/>
      <joint name="root_z" type="hinge" axis="0 0 1"/>
      <geom name="head" fromto="0 0 0 -0.1 0 0" rgba="0.9 0.6 0.2 1"/>
      <site name="nose" pos="0.01 0 0" size="0.005"/>
            <body name="link1" pos="-0.1 0 0">
              <joint name="joint1" type="hinge" axis="0 0 1" range="-100 100" limited="true"/>
              <geom name="link1" fromto="0 0 0 -0.1 0 0"/>
                <body name="link2" pos="-0.1 0 0">
                  <joint name="joint2" type="hinge" axis="0 0 1" range="-100 100" limited="true"/>
                  <geom name="link2" fromto="0 0 0 -0.1 0 0"/>
                    <body name="link3" pos="-0.1 0 0">
                      <joint name="joint3" type="hinge" axis="0 0 1" range="-100 100" limited="true"/>
                      <geom name="link3" fromto="0 0 0 -0.1 0 0"/>
                        <body name="link4" pos="-0.1 0 0">
                          <joint name="joint4" type="hinge" axis="0 0 1" range="-100 100" limited="true"/>
                          <geom name="link4" fromto="0 0 0 -0.1 0 0"/>
                            <body name="link5" pos="-0.1 0 0">
                              <joint name="joint5" type="hinge" axis="0 0 1" range="-100 100" limited="true"/>
                              <geom name="link5" fromto="0 0 0 -0.1 0 0"/>
                            </body>
                        </body>
                    </body>
                </body>
            </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="joint1" joint="joint1"/>
    <motor name="joint2" joint="joint2"/>
    <motor name="joint3" joint="joint3"/>
    <motor name="joint4" joint="joint4"/>
    <motor name="joint5" joint="joint5"/>
  </actuator>
</mujoco>
