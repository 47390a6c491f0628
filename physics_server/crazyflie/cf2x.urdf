<?xml version="1.0"?>
<!-- Crazyflie 2.x, X configuration, written for csjepa-swarm from the published figures
     (Bitcraze data sheet; Foerster 2015 system identification). One rigid base link: the rotors are
     modelled as forces (physics_server/crazyflie/world.py), so they need no links of their own.
     The <properties> element is ignored by PyBullet; it records the rotor figures next to the body
     and tests/test_crazyflie.py checks it against physics_server/crazyflie/params.py. -->
<robot name="cf2x">
  <properties arm="0.0397" kf="3.16e-10" km="7.94e-12" thrust2weight="2.25"
              drag_coeff_xy="9.1785e-7" drag_coeff_z="10.311e-7"/>
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.027"/>
      <inertia ixx="1.4e-5" ixy="0.0" ixz="0.0" iyy="1.4e-5" iyz="0.0" izz="2.17e-5"/>
    </inertial>
    <!-- body -->
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="0.03 0.03 0.01"/></geometry>
      <material name="grey"><color rgba="0.5 0.5 0.5 1"/></material>
    </visual>
    <!-- arms -->
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0.785398"/>
      <geometry><box size="0.0794 0.004 0.003"/></geometry>
      <material name="dark"><color rgba="0.2 0.2 0.2 1"/></material>
    </visual>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 -0.785398"/>
      <geometry><box size="0.0794 0.004 0.003"/></geometry>
      <material name="dark"><color rgba="0.2 0.2 0.2 1"/></material>
    </visual>
    <!-- propeller disks at (+-arm/sqrt2, +-arm/sqrt2) -->
    <visual>
      <origin xyz="0.028072 -0.028072 0.006" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0231" length="0.001"/></geometry>
      <material name="red"><color rgba="0.8 0.1 0.1 0.6"/></material>
    </visual>
    <visual>
      <origin xyz="-0.028072 -0.028072 0.006" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0231" length="0.001"/></geometry>
      <material name="blue"><color rgba="0.1 0.1 0.8 0.6"/></material>
    </visual>
    <visual>
      <origin xyz="-0.028072 0.028072 0.006" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0231" length="0.001"/></geometry>
      <material name="blue"><color rgba="0.1 0.1 0.8 0.6"/></material>
    </visual>
    <visual>
      <origin xyz="0.028072 0.028072 0.006" rpy="0 0 0"/>
      <geometry><cylinder radius="0.0231" length="0.001"/></geometry>
      <material name="red"><color rgba="0.8 0.1 0.1 0.6"/></material>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.025"/></geometry>
    </collision>
  </link>
</robot>
