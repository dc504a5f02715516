<!-- Insertion scene shared by every task: a grasped plug on a 6-DoF Cartesian impedance wrist above a board
     carrying sockets. Template placeholders are filled from the task's data by shield_data.sim_collect.tasks
     (string.Template). The board is static unless the task drives it (slide joints + intvelocity actuators).
     Body order matters: the board (with the target socket first) precedes the wrist. Units: SI. -->
<mujoco model="$model_name">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="$timestep" integrator="implicitfast" cone="elliptic" impratio="1" iterations="$iterations"
          ls_iterations="$ls_iterations" tolerance="1e-10"$ccd>
    <flag warmstart="enable"$flags/>
  </option>
  <size memory="$memory"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="$offwidth" offheight="$offheight"/>
  </visual>
$assets
  <default>
    <geom solref="$solref" solimp="$solimp" condim="4" friction="$friction 0.005 0.0001" margin="0"/>
    <default class="socket">
      <geom type="box" contype="0" conaffinity="1" rgba="0.25 0.25 0.28 1" group="1"/>
    </default>
    <default class="slide">
      <joint type="slide" armature="$lin_armature" damping="0" limited="false"/>
    </default>
    <default class="hinge">
      <joint type="hinge" armature="$rot_armature" damping="0" limited="false"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 0.5" dir="0 0 -1" castshadow="false"/>
    <geom name="floor" type="plane" size="0.3 0.3 0.01" pos="0 0 $floor_z" contype="0" conaffinity="0"
          rgba="0.8 0.8 0.8 1"/>
    <body name="board" pos="0 0 0">
$board_joints
      <body name="socket" pos="$socket_pos" quat="$socket_quat">
        <site name="socket_top" pos="0 0 0" size="0.001" rgba="0 1 0 1" group="4"/>
$socket_geoms
      </body>
$fixtures
    </body>
    <!-- The wrist frame is the nominal TCP position, axes along the base frame: joint displacements are
         offsets from it, and the rz joint carries the nominal yaw. -->
    <body name="wrist" pos="$wrist_pos" quat="1 0 0 0">
      <body name="plug" gravcomp="1">
        <joint name="x" class="slide" axis="1 0 0"/>
        <joint name="y" class="slide" axis="0 1 0"/>
        <joint name="z" class="slide" axis="0 0 1"/>
        <joint name="rz" class="hinge" axis="0 0 1"/>
        <joint name="ry" class="hinge" axis="0 1 0"/>
        <joint name="rx" class="hinge" axis="1 0 0"/>
        <inertial pos="0 0 $plug_com_z" mass="$plug_mass" diaginertia="1e-5 1e-5 1e-5"/>
$plug_geoms
        <site name="tcp" pos="0 0 0" size="0.0005" rgba="1 0 0 1" group="4"/>
        <site name="ft" pos="0 0 $ft_z" size="0.001" rgba="0 0 1 1" group="4"/>
        <camera name="wrist_cam" pos="$cam_pos" xyaxes="$cam_xyaxes" fovy="$cam_fovy"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <intvelocity name="ax" joint="x" kp="$kp_lin" kv="$kv_lin" actrange="-$act_lin $act_lin" forcerange="-$f_lin $f_lin"/>
    <intvelocity name="ay" joint="y" kp="$kp_lin" kv="$kv_lin" actrange="-$act_lin $act_lin" forcerange="-$f_lin $f_lin"/>
    <intvelocity name="az" joint="z" kp="$kp_lin" kv="$kv_lin" actrange="-$act_lin $act_lin" forcerange="-$f_lin $f_lin"/>
    <intvelocity name="arz" joint="rz" kp="$kp_rot" kv="$kv_rot" actrange="$act_rz_lo $act_rz_hi" forcerange="-$f_rot $f_rot"/>
    <intvelocity name="ary" joint="ry" kp="$kp_rot" kv="$kv_rot" actrange="-$act_rot $act_rot" forcerange="-$f_rot $f_rot"/>
    <intvelocity name="arx" joint="rx" kp="$kp_rot" kv="$kv_rot" actrange="-$act_rot $act_rot" forcerange="-$f_rot $f_rot"/>
$board_actuators
  </actuator>

  <sensor>
    <!-- History buffers of one control period: the env averages the F/T over its physics steps. -->
    <force name="ft_force" site="ft" nsample="$nstep"/>
    <torque name="ft_torque" site="ft" nsample="$nstep"/>
  </sensor>
</mujoco>
