<?xml version="1.0"?>
<!-- A small 3D point-foot biped written as a URDF (not from a hybridstab TOML): a pelvis
     with a battery box on a fixed joint, two three-joint legs (hip roll, hip pitch, knee)
     named LHipRoll ... RKnee, sole frames on fixed joints below the shanks, and one-joint
     arms that an import freezes. The hip frames are turned 90 degrees about z (the roll axis
     is given in that frame), the thigh frames pitched by 0.1 rad, the shank inertia given
     in a rotated inertial frame. The right side is the left's mirror image about x-z: xyz
     y, rpy roll and yaw, and roll axes' y negated, pitch axes +y on both sides (as on real
     robots), inertias M I M with M = diag(1, -1, 1). Total mass 24.7 kg. -->
<robot name="biped3d">
  <link name="pelvis">
    <inertial>
      <origin xyz="0.02 0 0.1" rpy="0 0 0"/>
      <mass value="9.0"/>
      <inertia ixx="0.12" ixy="0" ixz="0.006" iyy="0.09" iyz="0" izz="0.07"/>
    </inertial>
  </link>
  <!-- merged into the pelvis -->
  <link name="battery">
    <inertial>
      <origin xyz="0.0 0 0.03" rpy="0 0 0"/>
      <mass value="2.5"/>
      <inertia ixx="0.006" ixy="0" ixz="0.0005" iyy="0.004" iyz="0" izz="0.005"/>
    </inertial>
  </link>
  <joint name="battery_mount" type="fixed">
    <parent link="pelvis"/>
    <child link="battery"/>
    <origin xyz="-0.08 0 0.15" rpy="0 0.25 0"/>
  </joint>
  <!-- between the roll and pitch axes: no <inertial> -->
  <link name="r_hip"/>
  <link name="r_thigh">
    <inertial>
      <origin xyz="0.012 -0.015 -0.17" rpy="0 0 0"/>
      <mass value="3.2"/>
      <inertia ixx="0.045" ixy="-0.0012" ixz="-0.0021" iyy="0.043" iyz="-0.0031" izz="0.0085"/>
    </inertial>
  </link>
  <link name="r_shank">
    <inertial>
      <origin xyz="0.006 0.011 -0.16" rpy="-0.1 0.05 -0.2"/>
      <mass value="1.9"/>
      <inertia ixx="0.026" ixy="0.0006" ixz="0.0011" iyy="0.025" iyz="-0.0008" izz="0.0032"/>
    </inertial>
  </link>
  <!-- contact frame -->
  <link name="r_sole"/>
  <joint name="RHipRoll" type="revolute">
    <parent link="pelvis"/>
    <child link="r_hip"/>
    <origin xyz="0.01 -0.09 -0.06" rpy="0 0 -1.5707963267948966"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.5" upper="0.35" effort="85" velocity="8"/>
  </joint>
  <joint name="RHipPitch" type="revolute">
    <parent link="r_hip"/>
    <child link="r_thigh"/>
    <origin xyz="0 0 -0.035" rpy="0 0.1 1.5707963267948966"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.4" upper="0.9" effort="120" velocity="9"/>
  </joint>
  <joint name="RKnee" type="revolute">
    <parent link="r_thigh"/>
    <child link="r_shank"/>
    <origin xyz="0.0 0.0 -0.36" rpy="0 -0.1 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="2.3" effort="150" velocity="10"/>
  </joint>
  <joint name="r_sole_fixed" type="fixed">
    <parent link="r_shank"/>
    <child link="r_sole"/>
    <origin xyz="0.02 -0.004 -0.38" rpy="0 0.3 0"/>
  </joint>
  <link name="r_upper_arm">
    <inertial>
      <origin xyz="0.01 -0.02 -0.22" rpy="0 0 0"/>
      <mass value="1.5"/>
      <inertia ixx="0.021" ixy="-0.0004" ixz="0.0006" iyy="0.022" iyz="0.0009" izz="0.0016"/>
    </inertial>
  </link>
  <joint name="RShoulder" type="revolute">
    <parent link="pelvis"/>
    <child link="r_upper_arm"/>
    <origin xyz="0.0 -0.16 0.3" rpy="-0.15 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" effort="30" velocity="6"/>
  </joint>
  <!-- between the roll and pitch axes: no <inertial> -->
  <link name="l_hip"/>
  <link name="l_thigh">
    <inertial>
      <origin xyz="0.012 0.015 -0.17" rpy="0 0 0"/>
      <mass value="3.2"/>
      <inertia ixx="0.045" ixy="0.0012" ixz="-0.0021" iyy="0.043" iyz="0.0031" izz="0.0085"/>
    </inertial>
  </link>
  <link name="l_shank">
    <inertial>
      <origin xyz="0.006 -0.011 -0.16" rpy="0.1 0.05 0.2"/>
      <mass value="1.9"/>
      <inertia ixx="0.026" ixy="-0.0006" ixz="0.0011" iyy="0.025" iyz="0.0008" izz="0.0032"/>
    </inertial>
  </link>
  <!-- contact frame -->
  <link name="l_sole"/>
  <joint name="LHipRoll" type="revolute">
    <parent link="pelvis"/>
    <child link="l_hip"/>
    <origin xyz="0.01 0.09 -0.06" rpy="0 0 1.5707963267948966"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-0.35" upper="0.5" effort="85" velocity="8"/>
  </joint>
  <joint name="LHipPitch" type="revolute">
    <parent link="l_hip"/>
    <child link="l_thigh"/>
    <origin xyz="0 0 -0.035" rpy="0 0.1 -1.5707963267948966"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.4" upper="0.9" effort="120" velocity="9"/>
  </joint>
  <joint name="LKnee" type="revolute">
    <parent link="l_thigh"/>
    <child link="l_shank"/>
    <origin xyz="0.0 0.0 -0.36" rpy="0 -0.1 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="2.3" effort="150" velocity="10"/>
  </joint>
  <joint name="l_sole_fixed" type="fixed">
    <parent link="l_shank"/>
    <child link="l_sole"/>
    <origin xyz="0.02 0.004 -0.38" rpy="0 0.3 0"/>
  </joint>
  <link name="l_upper_arm">
    <inertial>
      <origin xyz="0.01 0.02 -0.22" rpy="0 0 0"/>
      <mass value="1.5"/>
      <inertia ixx="0.021" ixy="0.0004" ixz="0.0006" iyy="0.022" iyz="-0.0009" izz="0.0016"/>
    </inertial>
  </link>
  <joint name="LShoulder" type="revolute">
    <parent link="pelvis"/>
    <child link="l_upper_arm"/>
    <origin xyz="0.0 0.16 0.3" rpy="0.15 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" effort="30" velocity="6"/>
  </joint>
</robot>
