<!-- Franka Emika Panda built from primitive geoms for MJX.

Kinematic chain, joint ranges and actuator gains follow MuJoCo Menagerie's
franka_emika_panda/panda.xml (body frames reproduced exactly); visuals are capsules.
Collision bits: robot geoms contype=1 conaffinity=0 (never collide with each other),
the table contype=0 conaffinity=1, task objects contype=1 conaffinity=1.
Only the hand and the two finger pads collide; the arm links are visual only.
A finger's visual box is 0.2 mm narrower than its pad on each side, so no two differently
coloured faces are coplanar (they would z-fight in the wrist camera).
Gravity compensation is on (gravcomp=1), as on the real arm's controller, so the
position servos track their targets without steady-state sag.
-->
<mujoco model="panda_prim">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="implicitfast" cone="pyramidal" solver="Newton"
          iterations="4" ls_iterations="6" impratio="1">
    <flag eulerdamp="disable"/>
  </option>

  <visual>
    <headlight ambient="0 0 0" diffuse="0.15 0.15 0.15" specular="0 0 0"/>
  </visual>

  <default>
    <default class="panda">
      <joint armature="0.1" damping="1" axis="0 0 1" range="-2.8973 2.8973"/>
      <geom contype="0" conaffinity="0" group="1" density="0" rgba="0.92 0.92 0.95 1"/>
      <position ctrlrange="-2.8973 2.8973" forcerange="-87 87" kp="4500" kv="450"/>
      <default class="joint_cap">
        <geom type="cylinder" rgba="0.22 0.22 0.25 1"/>
      </default>
      <default class="wrist_act">
        <position forcerange="-12 12" kp="2000" kv="200"/>
      </default>
      <default class="finger">
        <joint type="slide" axis="0 1 0" range="0 0.04" armature="0.01" damping="0.5"/>
        <geom type="box" rgba="0.45 0.45 0.48 1"/>
      </default>
      <default class="pad">
        <geom type="box" contype="1" conaffinity="0" condim="3" friction="1.5 0.01 0.001"
              solref="0.01 1" solimp="0.95 0.99 0.001" rgba="0.25 0.25 0.27 1" priority="1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="link0" childclass="panda">
      <inertial mass="0.63" pos="-0.041 0 0.05" diaginertia="0.0032 0.0039 0.0043"/>
      <geom name="base_plate" type="cylinder" size="0.11 0.01" pos="0 0 0.01" rgba="0.22 0.22 0.25 1"/>
      <geom name="link0_v" type="capsule" fromto="-0.04 0 0.06 0 0 0.19" size="0.07"/>
      <body name="link1" pos="0 0 0.333" gravcomp="1">
        <inertial mass="4.97" pos="0.0039 0.0021 -0.0476" diaginertia="0.024 0.024 0.0091"/>
        <joint name="joint1"/>
        <geom name="link1_v" type="capsule" fromto="0 0 -0.14 0 0 -0.03" size="0.065"/>
        <geom class="joint_cap" size="0.066 0.06" pos="0 0 0" quat="1 1 0 0"/>
        <body name="link2" quat="1 -1 0 0" gravcomp="1">
          <inertial mass="0.65" pos="-0.0031 -0.0287 0.0035" diaginertia="0.0080 0.0281 0.0260"/>
          <joint name="joint2" range="-1.7628 1.7628"/>
          <geom name="link2_v" type="capsule" fromto="0 0 0 0 -0.17 0" size="0.062"/>
          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0" gravcomp="1">
            <inertial mass="3.23" pos="0.0275 0.0393 -0.0665" diaginertia="0.037 0.036 0.011"/>
            <joint name="joint3"/>
            <geom name="link3_v" type="capsule" fromto="0 0 -0.15 0 0 -0.02" size="0.058"/>
            <geom name="link3_e" type="capsule" fromto="0 0 0 0.0825 0 0" size="0.055"/>
            <body name="link4" pos="0.0825 0 0" quat="1 1 0 0" gravcomp="1">
              <inertial mass="3.59" pos="-0.0532 0.1044 0.0275" diaginertia="0.026 0.019 0.028"/>
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <geom class="joint_cap" size="0.06 0.06" pos="0 0 0"/>
              <geom name="link4_v" type="capsule" fromto="0 0 0 -0.0825 0.13 0" size="0.055"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0" gravcomp="1">
                <inertial mass="1.23" pos="-0.012 0.041 -0.038" diaginertia="0.036 0.029 0.0086"/>
                <joint name="joint5"/>
                <geom name="link5_v" type="capsule" fromto="0 0 -0.24 0 0 -0.03" size="0.05"/>
                <body name="link6" quat="1 1 0 0" gravcomp="1">
                  <inertial mass="1.67" pos="0.060 -0.014 -0.011" diaginertia="0.0020 0.0040 0.0055"/>
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <geom class="joint_cap" size="0.05 0.055" pos="0 0 0"/>
                  <geom name="link6_v" type="capsule" fromto="0 0 0 0.088 0 0" size="0.045"/>
                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0" gravcomp="1">
                    <inertial mass="0.74" pos="0.0105 -0.0043 0.0616" diaginertia="0.0126 0.0101 0.0048"/>
                    <joint name="joint7"/>
                    <geom name="link7_v" class="joint_cap" size="0.045 0.04" pos="0 0 0.04"
                          rgba="0.35 0.35 0.38 1"/>
                    <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834" gravcomp="1">
                      <inertial mass="0.73" pos="-0.01 0 0.03" diaginertia="0.001 0.0025 0.0017"/>
                      <geom name="hand_c" type="box" size="0.025 0.095 0.028" pos="0 0 0.03"
                            contype="1" conaffinity="0" rgba="0.95 0.95 0.97 1"/>
                      <site name="ee" pos="0 0 0.1034" size="0.005" group="3" rgba="1 0 1 1"/>
                      <camera name="wrist" pos="0.075 0 0.035" xyaxes="0 1 0 0.906 0 0.423" fovy="58"/>
                      <geom name="wrist_cam_v" type="box" size="0.02 0.02 0.012" pos="0.06 0 0.012"
                            rgba="0.22 0.22 0.25 1"/>
                      <body name="left_finger" pos="0 0 0.0584" gravcomp="1">
                        <inertial mass="0.015" pos="0 0 0.02" diaginertia="2.4e-6 2.4e-6 7.5e-7"/>
                        <joint name="finger_joint1" class="finger"/>
                        <geom name="left_finger_v" class="finger" size="0.0088 0.006 0.022" pos="0 0.008 0.02"/>
                        <geom name="left_pad" class="pad" size="0.009 0.004 0.011" pos="0 0.004 0.045"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1" gravcomp="1">
                        <inertial mass="0.015" pos="0 0 0.02" diaginertia="2.4e-6 2.4e-6 7.5e-7"/>
                        <joint name="finger_joint2" class="finger"/>
                        <geom name="right_finger_v" class="finger" size="0.0088 0.006 0.022" pos="0 0.008 0.02"/>
                        <geom name="right_pad" class="pad" size="0.009 0.004 0.011" pos="0 0.004 0.045"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <tendon>
    <fixed name="split">
      <joint joint="finger_joint1" coef="0.5"/>
      <joint joint="finger_joint2" coef="0.5"/>
    </fixed>
  </tendon>

  <equality>
    <joint joint1="finger_joint1" joint2="finger_joint2" solimp="0.95 0.99 0.001" solref="0.005 1"/>
  </equality>

  <actuator>
    <position class="panda" name="actuator1" joint="joint1"/>
    <position class="panda" name="actuator2" joint="joint2" ctrlrange="-1.7628 1.7628"/>
    <position class="panda" name="actuator3" joint="joint3"/>
    <position class="panda" name="actuator4" joint="joint4" ctrlrange="-3.0718 -0.0698"/>
    <position class="wrist_act" name="actuator5" joint="joint5"/>
    <position class="wrist_act" name="actuator6" joint="joint6" ctrlrange="-0.0175 3.7525"/>
    <position class="wrist_act" name="actuator7" joint="joint7"/>
    <!-- gripper: ctrl = opening of each finger in metres (0 closed, 0.04 open) -->
    <position class="panda" name="actuator8" tendon="split" ctrlrange="0 0.04" forcerange="-40 40"
              kp="1000" kv="40"/>
  </actuator>
</mujoco>
