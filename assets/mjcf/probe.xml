<!-- probe.xml: a small fixed scene for measuring raw mj_step throughput independent of the
     kitchen generator: holonomic base, lift, 4-joint arm, 2 slide fingers, a drawer, 3 free
     objects on a counter. Timestep 0.005 s = 20 substeps per 100 ms control tick. -->
<mujoco model="probe">
  <compiler autolimits="true" angle="radian"/>
  <option timestep="0.005" integrator="implicit" cone="pyramidal"/>
  <size njmax="400" nconmax="100"/>
  <default>
    <geom condim="3" friction="1.0 0.005 0.0001"/>
    <joint damping="1"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1" contype="1" conaffinity="1"/>
    <body name="counter" pos="1.0 0 0.45">
      <geom name="counter_top" type="box" size="0.3 0.8 0.45" rgba="0.6 0.5 0.4 1"/>
    </body>
    <body name="cabinet" pos="1.0 1.2 0.4">
      <geom type="box" size="0.3 0.3 0.02" pos="0 0 0.38"/>
      <body name="drawer" pos="0 0 0.2">
        <joint name="drawer_slide" type="slide" axis="-1 0 0" range="0 0.35" damping="5"/>
        <geom type="box" size="0.25 0.25 0.01" pos="0 0 -0.1" mass="1"/>
        <geom type="box" size="0.01 0.25 0.1" pos="-0.26 0 0" mass="0.3"/>
      </body>
    </body>
    <body name="base" pos="0 0 0.1">
      <joint name="base_x" type="slide" axis="1 0 0" damping="20"/>
      <joint name="base_y" type="slide" axis="0 1 0" damping="20"/>
      <joint name="base_yaw" type="hinge" axis="0 0 1" damping="20"/>
      <geom type="box" size="0.25 0.25 0.08" mass="30" contype="2" conaffinity="1"/>
      <body name="torso" pos="0 0 0.1">
        <joint name="lift" type="slide" axis="0 0 1" range="0 0.6" damping="50"/>
        <geom type="box" size="0.05 0.05 0.4" pos="0 0 0.4" mass="5" contype="0" conaffinity="0"/>
        <body name="shoulder" pos="0.1 0 0.8">
          <joint name="j1" type="hinge" axis="0 0 1" range="-2 2"/>
          <joint name="j2" type="hinge" axis="0 1 0" range="-2 2"/>
          <geom type="capsule" fromto="0 0 0 0.35 0 0" size="0.04" mass="1.5" contype="0" conaffinity="0"/>
          <body name="forearm" pos="0.35 0 0">
            <joint name="j3" type="hinge" axis="0 1 0" range="-2.5 2.5"/>
            <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.035" mass="1" contype="0" conaffinity="0"/>
            <body name="hand" pos="0.3 0 0">
              <joint name="j4" type="hinge" axis="1 0 0" range="-3 3"/>
              <geom type="box" size="0.03 0.05 0.02" mass="0.3" contype="4" conaffinity="8"/>
              <site name="ee" pos="0.08 0 0"/>
              <body name="finger_l" pos="0.06 0.03 0">
                <joint name="fl" type="slide" axis="0 1 0" range="0 0.04" damping="2"/>
                <geom type="box" size="0.03 0.005 0.02" friction="1.2 0.005 0.0001" mass="0.05" contype="4" conaffinity="8"/>
              </body>
              <body name="finger_r" pos="0.06 -0.03 0">
                <joint name="fr" type="slide" axis="0 -1 0" range="0 0.04" damping="2"/>
                <geom type="box" size="0.03 0.005 0.02" friction="1.2 0.005 0.0001" mass="0.05" contype="4" conaffinity="8"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="obj_box" pos="0.9 -0.3 0.95"><freejoint/><geom type="box" size="0.03 0.03 0.05" mass="0.2" contype="8" conaffinity="13"/></body>
    <body name="obj_can" pos="0.9 0 0.95"><freejoint/><geom type="cylinder" size="0.033 0.06" mass="0.2" contype="8" conaffinity="13"/></body>
    <body name="obj_ball" pos="0.9 0.3 0.94"><freejoint/><geom type="sphere" size="0.035" mass="0.1" contype="8" conaffinity="13"/></body>
  </worldbody>
  <actuator>
    <velocity name="base_x" joint="base_x" kv="400" ctrlrange="-1 1"/>
    <velocity name="base_y" joint="base_y" kv="400" ctrlrange="-1 1"/>
    <velocity name="base_yaw" joint="base_yaw" kv="200" ctrlrange="-1.5 1.5"/>
    <position name="lift" joint="lift" kp="2000" ctrlrange="0 0.6"/>
    <position name="j1" joint="j1" kp="200" ctrlrange="-2 2"/>
    <position name="j2" joint="j2" kp="300" ctrlrange="-2 2"/>
    <position name="j3" joint="j3" kp="200" ctrlrange="-2.5 2.5"/>
    <position name="j4" joint="j4" kp="50" ctrlrange="-3 3"/>
    <position name="fl" joint="fl" kp="300" ctrlrange="0 0.04" forcerange="-15 15"/>
    <position name="fr" joint="fr" kp="300" ctrlrange="0 0.04" forcerange="-15 15"/>
  </actuator>
</mujoco>
