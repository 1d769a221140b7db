<!--
  Franka Emika Panda, written from Franka's published data (see docs/scenes.md):
  - kinematics: Craig DH (a, d, alpha); body i sits at (a_{i-1}, -d_i sin alpha_{i-1}, d_i cos alpha_{i-1})
    rotated by alpha_{i-1} about x, and every joint turns about its local z;
  - joint limits from CALVIN's robot (calvin_facts.md), torque limits 87 N m (J1-4) and 12 N m (J5-7);
  - link masses identified by Gaz et al. (franka_ros); inertias come from the capsules below (an
    approximation of Franka's own collision capsules), so mass placement is approximate.
  The arm links do not collide (as in MuJoCo Playground's MJX Panda): only the hand capsule and the two
  finger pads take part in contacts, through explicit <pair>s in playtable.xml.
  Every link has gravity compensation (gravcomp="1") so that the position servos track the IK targets
  without steady-state sag; a real Panda's controller compensates gravity in the same way.
-->
<mujoco model="panda">
  <default>
    <default class="panda">
      <joint armature="0.1" limited="true"/>
      <geom type="capsule" contype="0" conaffinity="0" group="2" rgba="0.92 0.92 0.95 1"/>
      <default class="panda_big">
        <joint damping="5"/>
        <position forcerange="-87 87" forcelimited="true"/>
      </default>
      <default class="panda_small">
        <joint damping="1"/>
        <position forcerange="-12 12" forcelimited="true"/>
      </default>
      <default class="finger">
        <joint type="slide" range="0 0.04" damping="10" armature="0.01"/>
        <geom type="box" rgba="0.25 0.25 0.25 1"/>
      </default>
      <default class="collision">
        <geom group="3" rgba="0.9 0.5 0.1 0.6"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="panda_link0" pos="-0.34 -0.46 0.24" childclass="panda">
      <geom fromto="0 0 0.02 0 0 0.14" size="0.07" mass="0.630"/>
      <body name="panda_link1" pos="0 0 0.333" gravcomp="1">
        <joint name="panda_joint1" class="panda_big" range="-2.8973 2.8973"/>
        <geom fromto="0 0 -0.20 0 0 -0.05" size="0.06" mass="4.971"/>
        <body name="panda_link2" quat="0.70710678 -0.70710678 0 0" gravcomp="1">
          <joint name="panda_joint2" class="panda_big" range="-1.7628 1.7628"/>
          <geom fromto="0 0 0 0 -0.15 0" size="0.06" mass="0.647"/>
          <body name="panda_link3" pos="0 -0.316 0" quat="0.70710678 0.70710678 0 0" gravcomp="1">
            <joint name="panda_joint3" class="panda_big" range="-2.8973 2.8973"/>
            <geom fromto="0 0 -0.15 0 0 0" size="0.06" mass="3.229"/>
            <body name="panda_link4" pos="0.0825 0 0" quat="0.70710678 0.70710678 0 0" gravcomp="1">
              <joint name="panda_joint4" class="panda_big" range="-3.0718 -0.0698"/>
              <geom fromto="0 0 0 -0.0825 0.12 0" size="0.06" mass="3.588"/>
              <body name="panda_link5" pos="-0.0825 0.384 0" quat="0.70710678 -0.70710678 0 0" gravcomp="1">
                <joint name="panda_joint5" class="panda_small" range="-2.8973 2.8973"/>
                <geom fromto="0 0 -0.26 0 0 -0.16" size="0.06" mass="0.926"/>
                <geom fromto="0 0.08 -0.14 0 0.08 0" size="0.025" mass="0.300"/>
                <body name="panda_link6" quat="0.70710678 0.70710678 0 0" gravcomp="1">
                  <joint name="panda_joint6" class="panda_small" range="-0.0175 3.7525"/>
                  <geom fromto="0.04 0 0 0.09 0 0" size="0.05" mass="1.667"/>
                  <body name="panda_link7" pos="0.088 0 0" quat="0.70710678 0.70710678 0 0" gravcomp="1">
                    <joint name="panda_joint7" class="panda_small" range="-2.8973 2.8973"/>
                    <geom fromto="0 0 -0.03 0 0 0.09" size="0.04" mass="0.736"/>
                    <!-- flange at 0.107 along z; the hand is turned -45 deg about the flange's z -->
                    <body name="panda_hand" pos="0 0 0.107" quat="0.92387953 0 0 -0.38268343" gravcomp="1">
                      <geom name="hand_visual" type="box" pos="0 0 0.03" size="0.02 0.1 0.025" mass="0.73"/>
                      <geom name="hand_capsule" class="collision" fromto="0 -0.09 0.03 0 0.09 0.03" size="0.03" mass="0"/>
                      <site name="tcp" pos="0 0 0.1034" size="0.006" rgba="1 0 0 1" group="4"/>
                      <body name="panda_leftfinger" pos="0 0 0.0584" gravcomp="1">
                        <joint name="panda_finger_joint1" class="finger" axis="0 1 0"/>
                        <geom type="box" pos="0 0.012 0.025" size="0.01 0.008 0.025" mass="0.010"/>
                        <geom name="left_pad" class="collision" type="box" pos="0 0.004 0.045" size="0.009 0.004 0.0115" mass="0.005"/>
                      </body>
                      <body name="panda_rightfinger" pos="0 0 0.0584" gravcomp="1">
                        <joint name="panda_finger_joint2" class="finger" axis="0 -1 0"/>
                        <geom type="box" pos="0 -0.012 0.025" size="0.01 0.008 0.025" mass="0.010"/>
                        <geom name="right_pad" class="collision" type="box" pos="0 -0.004 0.045" size="0.009 0.004 0.0115" mass="0.005"/>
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

  <equality>
    <!-- the two fingers move together, as on the real gripper -->
    <joint joint1="panda_finger_joint1" joint2="panda_finger_joint2" polycoef="0 1 0 0 0"
           solref="0.01 1" solimp="0.95 0.99 0.001"/>
  </equality>

  <tendon>
    <!-- the mean finger travel: the gripper servo pulls both fingers equally -->
    <fixed name="finger_split">
      <joint joint="panda_finger_joint1" coef="0.5"/>
      <joint joint="panda_finger_joint2" coef="0.5"/>
    </fixed>
  </tendon>

  <actuator>
    <position name="act_joint1" class="panda_big" joint="panda_joint1" kp="6000" kv="150" ctrlrange="-2.8973 2.8973"/>
    <position name="act_joint2" class="panda_big" joint="panda_joint2" kp="6000" kv="150" ctrlrange="-1.7628 1.7628"/>
    <position name="act_joint3" class="panda_big" joint="panda_joint3" kp="4000" kv="80" ctrlrange="-2.8973 2.8973"/>
    <position name="act_joint4" class="panda_big" joint="panda_joint4" kp="4000" kv="80" ctrlrange="-3.0718 -0.0698"/>
    <position name="act_joint5" class="panda_small" joint="panda_joint5" kp="2000" kv="30" ctrlrange="-2.8973 2.8973"/>
    <position name="act_joint6" class="panda_small" joint="panda_joint6" kp="2000" kv="30" ctrlrange="-0.0175 3.7525"/>
    <position name="act_joint7" class="panda_small" joint="panda_joint7" kp="2000" kv="30" ctrlrange="-2.8973 2.8973"/>
    <!-- target finger travel 0 (closed) .. 0.04 m (open); the force limit bounds the grip force -->
    <position name="act_gripper" tendon="finger_split" kp="1600" kv="640" ctrlrange="0 0.04"
              forcerange="-80 80" forcelimited="true"/>
  </actuator>
</mujoco>
