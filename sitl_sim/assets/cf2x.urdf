<?xml version="1.0"?>
<!-- Crazyflie 2.x, X configuration: a simple rigid body for sitl_sim.
     Mass and inertia from gym-pybullet-drones cf2x.urdf (Förster 2015); collision cylinder
     radius 0.06 m, length 0.025 m as there. Propulsion constants live in sitl_sim/params.py. -->
<robot name="cf2x">
  <link name="base_link">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0"/>
      <mass value="0.027"/>
      <inertia ixx="1.4e-5" ixy="0.0" ixz="0.0" iyy="1.4e-5" iyz="0.0" izz="2.17e-5"/>
    </inertial>
    <visual>
      <origin rpy="0 0 0" xyz="0 0 0"/>
      <geometry><box size="0.08 0.08 0.02"/></geometry>
    </visual>
    <collision>
      <origin rpy="0 0 0" xyz="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.025"/></geometry>
    </collision>
  </link>
</robot>
