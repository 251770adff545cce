<?xml version="1.0"?>
<!--
  DROID arm: Franka FR3 / Panda (7 revolute joints, flange link8) with a one-joint
  stand-in for the Robotiq 2F-85 gripper. Kinematic description only: primitive
  visual and collision shapes, no inertial data.

  This file is a template read by ctrl_world_ros.robot.description.RobotDescription,
  which fills in the dollar-brace placeholders (Python string.Template syntax):
  the robot name, the joint and link name prefix, and per-joint position, velocity
  and effort limits of the chosen model. Use RobotDescription.urdf() or
  RobotDescription.write_urdf() rather than this file directly.

  Joint origins are Franka's published kinematic parameters (identical for FR3 and
  Panda). Units: metres, radians, rad/s, m/s, N m, N.

  Gripper stand-in: the prismatic finger joint is the opening of one finger from the
  centre line, 0 (closed) .. 0.0425 m (open; the 2F-85 has an 85 mm stroke). The
  DROID gripper position g (0 open .. 1 closed) maps to finger_joint = (1 - g) * 0.0425.
  The second finger mimics the first.
-->
<robot name="${robot_name}">

  <link name="${prefix}link0">
    <visual>
      <origin xyz="0 0 0.07" rpy="0 0 0"/>
      <geometry><cylinder radius="0.07" length="0.14"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 0.07" rpy="0 0 0"/>
      <geometry><cylinder radius="0.07" length="0.14"/></geometry>
    </collision>
  </link>

  <link name="${prefix}link1">
    <visual>
      <origin xyz="0 0 -0.095" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.19"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 -0.095" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.19"/></geometry>
    </collision>
  </link>

  <link name="${prefix}link2">
    <visual>
      <origin xyz="0 -0.1 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.06" length="0.2"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 -0.1 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.06" length="0.2"/></geometry>
    </collision>
  </link>

  <link name="${prefix}link3">
    <visual>
      <origin xyz="0 0 -0.058" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.116"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 -0.058" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.116"/></geometry>
    </collision>
  </link>

  <link name="${prefix}link4">
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.12"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.06" length="0.12"/></geometry>
    </collision>
  </link>

  <link name="${prefix}link5">
    <visual>
      <origin xyz="0 0 -0.19" rpy="0 0 0"/>
      <geometry><cylinder radius="0.055" length="0.3"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 -0.19" rpy="0 0 0"/>
      <geometry><cylinder radius="0.055" length="0.3"/></geometry>
    </collision>
  </link>

  <link name="${prefix}link6">
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.1"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.1"/></geometry>
    </collision>
  </link>

  <link name="${prefix}link7">
    <visual>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.1"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.1"/></geometry>
    </collision>
  </link>

  <!-- The flange: DROID's cartesian_position is the pose of this link. -->
  <link name="${prefix}link8">
    <visual>
      <origin xyz="0 0 -0.005" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.01"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 -0.005" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.01"/></geometry>
    </collision>
  </link>

  <link name="${prefix}hand">
    <visual>
      <origin xyz="0 0 0.06" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.12"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 0.06" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.12"/></geometry>
    </collision>
  </link>

  <link name="${prefix}left_finger">
    <visual>
      <origin xyz="0 0.005 0.025" rpy="0 0 0"/>
      <geometry><box size="0.02 0.01 0.05"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0.005 0.025" rpy="0 0 0"/>
      <geometry><box size="0.02 0.01 0.05"/></geometry>
    </collision>
  </link>

  <link name="${prefix}right_finger">
    <visual>
      <origin xyz="0 -0.005 0.025" rpy="0 0 0"/>
      <geometry><box size="0.02 0.01 0.05"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 -0.005 0.025" rpy="0 0 0"/>
      <geometry><box size="0.02 0.01 0.05"/></geometry>
    </collision>
  </link>

  <joint name="${prefix}joint1" type="revolute">
    <parent link="${prefix}link0"/>
    <child link="${prefix}link1"/>
    <origin xyz="0 0 0.333" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="${joint1_lower}" upper="${joint1_upper}"
           velocity="${joint1_velocity}" effort="${joint1_effort}"/>
  </joint>

  <joint name="${prefix}joint2" type="revolute">
    <parent link="${prefix}link1"/>
    <child link="${prefix}link2"/>
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="${joint2_lower}" upper="${joint2_upper}"
           velocity="${joint2_velocity}" effort="${joint2_effort}"/>
  </joint>

  <joint name="${prefix}joint3" type="revolute">
    <parent link="${prefix}link2"/>
    <child link="${prefix}link3"/>
    <origin xyz="0 -0.316 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="${joint3_lower}" upper="${joint3_upper}"
           velocity="${joint3_velocity}" effort="${joint3_effort}"/>
  </joint>

  <joint name="${prefix}joint4" type="revolute">
    <parent link="${prefix}link3"/>
    <child link="${prefix}link4"/>
    <origin xyz="0.0825 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="${joint4_lower}" upper="${joint4_upper}"
           velocity="${joint4_velocity}" effort="${joint4_effort}"/>
  </joint>

  <joint name="${prefix}joint5" type="revolute">
    <parent link="${prefix}link4"/>
    <child link="${prefix}link5"/>
    <origin xyz="-0.0825 0.384 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="${joint5_lower}" upper="${joint5_upper}"
           velocity="${joint5_velocity}" effort="${joint5_effort}"/>
  </joint>

  <joint name="${prefix}joint6" type="revolute">
    <parent link="${prefix}link5"/>
    <child link="${prefix}link6"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="${joint6_lower}" upper="${joint6_upper}"
           velocity="${joint6_velocity}" effort="${joint6_effort}"/>
  </joint>

  <joint name="${prefix}joint7" type="revolute">
    <parent link="${prefix}link6"/>
    <child link="${prefix}link7"/>
    <origin xyz="0.088 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="${joint7_lower}" upper="${joint7_upper}"
           velocity="${joint7_velocity}" effort="${joint7_effort}"/>
  </joint>

  <joint name="${prefix}joint8" type="fixed">
    <parent link="${prefix}link7"/>
    <child link="${prefix}link8"/>
    <origin xyz="0 0 0.107" rpy="0 0 0"/>
  </joint>

  <joint name="${prefix}hand_joint" type="fixed">
    <parent link="${prefix}link8"/>
    <child link="${prefix}hand"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>

  <joint name="${prefix}finger_joint" type="prismatic">
    <parent link="${prefix}hand"/>
    <child link="${prefix}left_finger"/>
    <origin xyz="0 0 0.12" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="${finger_upper}" velocity="${finger_velocity}"
           effort="${finger_effort}"/>
  </joint>

  <joint name="${prefix}finger_joint_mimic" type="prismatic">
    <parent link="${prefix}hand"/>
    <child link="${prefix}right_finger"/>
    <origin xyz="0 0 0.12" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0" upper="${finger_upper}" velocity="${finger_velocity}"
           effort="${finger_effort}"/>
    <mimic joint="${prefix}finger_joint" multiplier="1" offset="0"/>
  </joint>

</robot>
