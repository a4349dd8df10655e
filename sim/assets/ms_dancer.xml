<!--
  MS DanceR after Takeda, Hirata, Kosuge (2007) and Kosuge et al. (IROS 2003): an
  omnidirectional mobile base, an upper body, and a 6-axis force/torque sensor between them.

  Numbers (plausible for a ~1.6 m, ~100 kg robot; the papers give height and appearance only):
  * base: 70 kg cylinder, radius 0.30 m, height 0.30 m (omni wheels, motors, batteries sit low);
  * upper body: 30 kg capsule from 0.65 m to 1.55 m above the floor, radius 0.15 m (aluminium
    frame, arms and dress; top of the robot about 1.65 m);
  * the F/T sensor site "ft" at the base/upper-body interface, 0.60 m above the floor, axes
    aligned with the base (x forward towards the partner, z up);
  * the dance hold point "hold" on the upper body, 0.20 m in front, 1.40 m above the floor
    (where the leader's hands meet the robot's arms and back);
  * planar base joints x, y (world axes) and yaw, driven by velocity servos: kv = 5000 N s/m
    (time constant m/kv = 20 ms for 100 kg), force limit 800 N (four ~200 N omni-wheel drives);
    yaw kv = 400 N m s/rad, limit 200 N m.
  The upper body is a jointless child of the base: no constraint rows, the sensor reads the
  internal wrench between the two bodies. Contacts are off; timestep 1 ms (the 1 kHz control).
-->
<mujoco model="ms_dancer">
  <option timestep="0.001" integrator="Euler" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <body name="base" pos="0 0 0.15">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <geom name="base" type="cylinder" size="0.30 0.15" mass="70"/>
      <body name="upper" pos="0 0 0.45">
        <site name="ft" pos="0 0 0" size="0.02"/>
        <geom name="torso" type="capsule" fromto="0 0 0.20 0 0 1.10" size="0.15" mass="30"/>
        <site name="hold" pos="0.20 0 0.80" size="0.02"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <velocity name="vx" joint="x" kv="5000" forcelimited="true" forcerange="-800 800"/>
    <velocity name="vy" joint="y" kv="5000" forcelimited="true" forcerange="-800 800"/>
    <velocity name="vyaw" joint="yaw" kv="400" forcelimited="true" forcerange="-200 200"/>
  </actuator>
  <sensor>
    <force name="ft_force" site="ft"/>
    <torque name="ft_torque" site="ft"/>
  </sensor>
</mujoco>
