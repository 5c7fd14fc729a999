<robot name="panda">
  <link name="panda_link0">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0.05" />
      <mass value="2.9" />
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link0_000.obj" />
      </geometry>
    </collision>
  </link>
  <link name="panda_link1">
    <inertial>
      <origin rpy="0 0 0" xyz="0 -0.04 -0.05" />
      <mass value="2.7" />
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link1_000.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link1_001.obj" />
      </geometry>
    </collision>
  </link>
  <joint name="panda_joint1" type="revolute">
    <safety_controller k_position="100.0" k_velocity="40.0" soft_lower_limit="-2.8973" soft_upper_limit="2.8973" />
    <origin rpy="0 0 0" xyz="0 0 0.333" />
    <parent link="panda_link0" />
    <child link="panda_link1" />
    <axis xyz="0 0 1" />
    <limit effort="87" lower="-2.9671" upper="2.9671" velocity="2.1750" />
  </joint>
  <link name="panda_link2">
    <inertial>
      <origin rpy="0 0 0" xyz="0 -0.04 0.06" />
      <mass value="2.73" />
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link2_000.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link2_001.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link2_002.obj" />
      </geometry>
    </collision>
  </link>
  <joint name="panda_joint2" type="revolute">
    <safety_controller k_position="100.0" k_velocity="40.0" soft_lower_limit="-1.7628" soft_upper_limit="1.7628" />
    <origin rpy="-1.57079632679 0 0" xyz="0 0 0" />
    <parent link="panda_link1" />
    <child link="panda_link2" />
    <axis xyz="0 0 1" />
    <limit effort="87" lower="-1.8326" upper="1.8326" velocity="2.1750" />
  </joint>
  <link name="panda_link3">
    <inertial>
      <origin rpy="0 0 0" xyz="0.01 0.01 -0.05" />
      <mass value="2.04" />
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link3_000.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link3_001.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link3_002.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link3_003.obj" />
      </geometry>
    </collision>
  </link>
  <joint name="panda_joint3" type="revolute">
    <safety_controller k_position="100.0" k_velocity="40.0" soft_lower_limit="-2.8973" soft_upper_limit="2.8973" />
    <origin rpy="1.57079632679 0 0" xyz="0 -0.316 0" />
    <parent link="panda_link2" />
    <child link="panda_link3" />
    <axis xyz="0 0 1" />
    <limit effort="87" lower="-2.9671" upper="2.9671" velocity="2.1750" />
  </joint>
  <link name="panda_link4">
    <inertial>
      <origin rpy="0 0 0" xyz="-0.03 0.03 0.02" />
      <mass value="2.08" />
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link4_000.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link4_001.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link4_002.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link4_003.obj" />
      </geometry>
    </collision>
  </link>
  <joint name="panda_joint4" type="revolute">
    <safety_controller k_position="100.0" k_velocity="40.0" soft_lower_limit="-3.0718" soft_upper_limit="-0.0698" />
    <origin rpy="1.57079632679 0 0" xyz="0.0825 0 0" />
    <parent link="panda_link3" />
    <child link="panda_link4" />
    <axis xyz="0 0 1" />
    <limit effort="87" lower="-3.1416" upper="0.0" velocity="2.1750" />
  </joint>
  <link name="panda_link5">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0.04 -0.12" />
      <mass value="3" />
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link5_000.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link5_001.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link5_002.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link5_003.obj" />
      </geometry>
    </collision>
  </link>
  <joint name="panda_joint5" type="revolute">
    <safety_controller k_position="100.0" k_velocity="40.0" soft_lower_limit="-2.8973" soft_upper_limit="2.8973" />
    <origin rpy="-1.57079632679 0 0" xyz="-0.0825 0.384 0" />
    <parent link="panda_link4" />
    <child link="panda_link5" />
    <axis xyz="0 0 1" />
    <limit effort="12" lower="-2.9671" upper="2.9671" velocity="2.6100" />
  </joint>
  <link name="panda_link6">
    <inertial>
      <origin rpy="0 0 0" xyz="0.04 0 0" />
      <mass value="1.3" />
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_000.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_001.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_002.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_003.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_004.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_005.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_006.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_007.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_008.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_009.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_010.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_011.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_012.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_013.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_014.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_015.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_016.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_017.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_018.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_019.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_020.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_021.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_022.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_023.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link6_024.obj" />
      </geometry>
    </collision>
  </link>
  <joint name="panda_joint6" type="revolute">
    <safety_controller k_position="100.0" k_velocity="40.0" soft_lower_limit="-0.0175" soft_upper_limit="3.7525" />
    <origin rpy="1.57079632679 0 0" xyz="0 0 0" />
    <parent link="panda_link5" />
    <child link="panda_link6" />
    <axis xyz="0 0 1" />
    <limit effort="12" lower="-0.0873" upper="3.8223" velocity="2.6100" />
  </joint>
  <link name="panda_link7">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0.08" />
      <mass value=".2" />
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="collision/panda_link7_000.obj" />
      </geometry>
    </collision>
  </link>
  <joint name="panda_joint7" type="revolute">
    <safety_controller k_position="100.0" k_velocity="40.0" soft_lower_limit="-2.8973" soft_upper_limit="2.8973" />
    <origin rpy="1.57079632679 0 0" xyz="0.088 0 0" />
    <parent link="panda_link6" />
    <child link="panda_link7" />
    <axis xyz="0 0 1" />
    <limit effort="12" lower="-2.9671" upper="2.9671" velocity="2.6100" />
  </joint>
  <link name="panda_link8">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0" />
      <mass value="0.0" />
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1" />
    </inertial>
  </link>
  <joint name="panda_joint8" type="fixed">
    <origin rpy="0 0 0" xyz="0 0 0.107" />
    <parent link="panda_link7" />
    <child link="panda_link8" />
    <axis xyz="0 0 0" />
  </joint>
  <joint name="panda_hand_joint" type="fixed">
    <parent link="panda_link8" />
    <child link="panda_hand" />
    <origin rpy="0 0 -0.785398163397" xyz="0 0 0" />
  </joint>
  <link name="panda_hand">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0.04" />
      <mass value=".81" />
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_000.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_001.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_002.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_003.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_004.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_005.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_006.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_007.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_008.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_009.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_010.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_011.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_012.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_013.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_014.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_015.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_016.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_017.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_018.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_019.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_020.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_021.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_022.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_023.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_024.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_025.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_026.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_027.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_028.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_029.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_030.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_031.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_032.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_033.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_034.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_035.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_036.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_037.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_038.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_039.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_040.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_041.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_042.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_043.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_044.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_045.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_046.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_047.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_048.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_049.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_050.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_051.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_052.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_053.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_054.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_055.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_056.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_057.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_058.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_059.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_060.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_061.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_062.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_063.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_064.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_065.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_066.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_067.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_068.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_069.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_070.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_071.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_072.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_073.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_074.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_075.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_076.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_077.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_078.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_079.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_080.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_081.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_082.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_083.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_084.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_085.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_086.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_087.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_088.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_089.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_090.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_091.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_092.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_093.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_094.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_095.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_096.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_097.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_098.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_099.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_100.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_101.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_102.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_103.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_104.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_105.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_106.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_hand_107.obj" />
      </geometry>
    </collision>
  </link>
  <link name="panda_leftfinger">
    <contact>
      <friction_anchor />
      <stiffness value="30000.0" />
      <damping value="1000.0" />
      <spinning_friction value="0.1" />
      <lateral_friction value="1.0" />
    </contact>
    <inertial>
      <origin rpy="0 0 0" xyz="0 0.01 0.02" />
      <mass value="0.1" />
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1" />
    </inertial>
    <collision>
      <geometry>
        <mesh filename="collision/panda_leftfinger_000.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_leftfinger_001.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_leftfinger_002.obj" />
      </geometry>
    </collision>
    <collision>
      <geometry>
        <mesh filename="collision/panda_leftfinger_003.obj" />
      </geometry>
    </collision>
  </link>
  <link name="panda_rightfinger">
    <contact>
      <friction_anchor />
      <stiffness value="30000.0" />
      <damping value="1000.0" />
      <spinning_friction value="0.1" />
      <lateral_friction value="1.0" />
    </contact>
    <inertial>
      <origin rpy="0 0 0" xyz="0 -0.01 0.02" />
      <mass value="0.1" />
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1" />
    </inertial>
    <collision>
      <origin rpy="0 0 3.14159265359" xyz="0 0 0" />
      <geometry>
        <mesh filename="collision/panda_rightfinger_000.obj" />
      </geometry>
    </collision>
    <collision>
      <origin rpy="0 0 3.14159265359" xyz="0 0 0" />
      <geometry>
        <mesh filename="collision/panda_rightfinger_001.obj" />
      </geometry>
    </collision>
    <collision>
      <origin rpy="0 0 3.14159265359" xyz="0 0 0" />
      <geometry>
        <mesh filename="collision/panda_rightfinger_002.obj" />
      </geometry>
    </collision>
    <collision>
      <origin rpy="0 0 3.14159265359" xyz="0 0 0" />
      <geometry>
        <mesh filename="collision/panda_rightfinger_003.obj" />
      </geometry>
    </collision>
  </link>
  <joint name="panda_finger_joint1" type="prismatic">
    <parent link="panda_hand" />
    <child link="panda_leftfinger" />
    <origin rpy="0 0 0" xyz="0 0 0.0584" />
    <axis xyz="0 1 0" />
    <limit effort="20" lower="0.0" upper="0.04" velocity="0.2" />
  </joint>
  <joint name="panda_finger_joint2" type="prismatic">
    <parent link="panda_hand" />
    <child link="panda_rightfinger" />
    <origin rpy="0 0 0" xyz="0 0 0.0584" />
    <axis xyz="0 -1 0" />
    <limit effort="20" lower="0.0" upper="0.04" velocity="0.2" />
    <mimic joint="panda_finger_joint1" />
  </joint>
  <link name="panda_grasptarget">
    <inertial>
      <origin rpy="0 0 0" xyz="0 0 0" />
      <mass value="0.0" />
      <inertia ixx="0.1" ixy="0" ixz="0" iyy="0.1" iyz="0" izz="0.1" />
    </inertial>
  </link>
  <joint name="panda_grasptarget_hand" type="fixed">
    <parent link="panda_hand" />
    <child link="panda_grasptarget" />
    <origin rpy="0 0 0" xyz="0 0 0.105" />
  </joint>
</robot>