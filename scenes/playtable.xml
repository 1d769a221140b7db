<!--
  The CALVIN-like playtable: the Panda (panda.xml) at CALVIN's robot base in front of the desk.
  Coordinates are world metres; CALVIN's desk frame is scaled by 0.8 (calvin_facts.md).

  One model serves all four scenes. Every fixture assembly (button, switch, sliding-door cabinet,
  drawer, LED, lightbulb) hangs from its own mocap body, so a scene's layout is data: each env sets
  `mocap_pos` at reset (rftf_jax/envs/layouts.py), which both MJX implementations honour. The
  positions written here are scene A's and are what a plain MjModel shows. Block sizes differ per
  scene too: `geom_size` of the three blocks is switched per env.

  Physics for MJX (mjx_notes.md):
  - every geom has contype = conaffinity = 0 and contacts come only from the <pair>s below, because
    MJX's JAX implementation has no real broadphase and pays for every candidate pair;
  - primitives only (boxes and one capsule): box-box and capsule-box are MJX-supported and cheap;
  - implicitfast + Newton with few iterations, as MuJoCo Playground's MJX Panda (which grasps), at
    dt = 1/180 s so a 30 Hz control step is exactly 6 substeps (CALVIN used 240 Hz in PyBullet);
  - pyramidal cones (elliptic cones cost more in MJX); grasps rely on friction 1.2 at the pads and a
    force-limited gripper servo rather than on high impratio.
-->
<mujoco model="calvin_playtable">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.00555555556" integrator="implicitfast" iterations="6" ls_iterations="8"
          cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <size memory="4M"/>
  <!-- MJX (JAX implementation) allocates solver rows for every potential contact of every pair, active
       or not: 26 box-box pairs x 4 points alone would be 104 contacts. These caps keep only the 16
       nearest box-box pairs and the 48 deepest contacts, more than a scene has at once (3 resting
       blocks x 4, a grasp 8, a stack 4, pads on a handle or the table 8). MuJoCo Warp ignores them. -->
  <custom>
    <numeric name="max_geom_pairs" data="16"/>
    <numeric name="max_contact_points" data="48"/>
  </custom>
  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>

  <default>
    <geom contype="0" conaffinity="0"/>
    <default class="desk">
      <geom type="box" group="2" rgba="0.55 0.42 0.3 1"/>
    </default>
    <default class="fixture">
      <geom type="box" group="2" rgba="0.8 0.8 0.8 1"/>
    </default>
    <!-- finger pad on block: stiff (solref at the 2-timestep floor), high impedance, and a 5 mm margin so that
         a pad's contacts stay in the solver through the jolt of a lift (without it one pad's contacts drop out
         for a substep and the other pad flings the block out) -->
    <default class="pad_grip">
      <pair friction="2 2 0.01 0.0001 0.0001" solref="0.011 1" solimp="0.95 0.995 0.001" margin="0.005"/>
    </default>
    <default class="block">
      <geom type="box" group="3" mass="0.08"/>
    </default>
  </default>

  <include file="panda.xml"/>

  <asset>
    <material name="floor_mat" rgba="0.3 0.3 0.32 1"/>
  </asset>

  <worldbody>
    <light name="top" pos="0 -0.3 2.0" dir="0 0.2 -1" diffuse="0.8 0.8 0.8"/>
    <geom name="floor" type="plane" size="2 2 0.05" material="floor_mat" group="2"/>
    <camera name="static" pos="1.3 -1.2 1.4" xyaxes="0.68 0.73 0 -0.35 0.33 0.88"/>

    <!-- desk: table top (collides with blocks and finger pads) and legs (visual) -->
    <body name="desk">
      <geom name="table_top" class="desk" pos="0 -0.025 0.44" size="0.45 0.185 0.02" group="3"/>
      <geom class="desk" pos="-0.42 -0.18 0.21" size="0.025 0.025 0.21"/>
      <geom class="desk" pos="0.42 -0.18 0.21" size="0.025 0.025 0.21"/>
      <geom class="desk" pos="-0.42 0.13 0.21" size="0.025 0.025 0.21"/>
      <geom class="desk" pos="0.42 0.13 0.21" size="0.025 0.025 0.21"/>
    </body>

    <!-- button with the green LED: pressing moves base__button down (+q); a preloaded spring returns it -->
    <body name="button_mount" mocap="true" pos="-0.28 -0.12 0.46">
      <geom class="fixture" pos="0 0 0.008" size="0.035 0.035 0.008" rgba="0.3 0.3 0.3 1"/>
      <body name="button">
        <joint name="base__button" type="slide" axis="0 0 -1" range="0 0.025" stiffness="120"
               springref="-0.01" damping="10" armature="0.01" solreflimit="0.005 1"/>
        <geom name="button_cap" class="fixture" pos="0 0 0.028" size="0.022 0.022 0.012" mass="0.02"
              rgba="0.1 0.6 0.1 1" group="3"/>
      </body>
    </body>

    <!-- switch that drives the lightbulb: a vertical slide along +z, held where it is left -->
    <body name="switch_mount" mocap="true" pos="0.3 0.0608 0.4952">
      <geom class="fixture" pos="0 0.005 0.055" size="0.01 0.005 0.075" rgba="0.3 0.3 0.3 1"/>
      <body name="switch" gravcomp="1">
        <joint name="base__switch" type="slide" axis="0 0 1" range="0 0.11" damping="8" armature="0.01"/>
        <geom name="switch_handle" class="fixture" pos="0 -0.015 0" size="0.015 0.015 0.012" mass="0.02"
              rgba="0.9 0.9 0.2 1" group="3"/>
      </body>
    </body>

    <!-- cabinet with the sliding door; blocks "in the slider" rest on its shelf board -->
    <body name="slider_mount" mocap="true" pos="-0.1 0.0752 0.5352">
      <geom name="slider_shelf" class="desk" pos="0.005 0.0148 -0.0702" size="0.25 0.06 0.005"
            rgba="0.5 0.38 0.27 1" group="3"/>
      <geom class="desk" pos="0.005 0.08 0.0" size="0.26 0.005 0.09"/>
      <geom class="desk" pos="0.005 0.0148 0.09" size="0.26 0.07 0.005"/>
      <geom class="desk" pos="-0.26 0.0148 0.0" size="0.005 0.07 0.09"/>
      <geom class="desk" pos="0.27 0.0148 0.0" size="0.005 0.07 0.09"/>
      <body name="slider_door" gravcomp="1">
        <joint name="base__slide" type="slide" axis="-1 0 0" range="0 0.35" damping="10" armature="0.05"/>
        <geom class="fixture" pos="0.13 -0.045 0" size="0.125 0.004 0.06" mass="0.3" rgba="0.7 0.6 0.5 0.8"/>
        <geom name="slider_handle" class="fixture" pos="0.13 -0.062 -0.01" size="0.012 0.012 0.025"
              mass="0.02" rgba="0.2 0.2 0.2 1" group="3"/>
      </body>
    </body>

    <!-- drawer under the table top, opening towards the robot (-y) -->
    <body name="drawer_mount" mocap="true" pos="0.1 0 0.32">
      <body name="drawer" gravcomp="1">
        <joint name="base__drawer" type="slide" axis="0 -1 0" range="0 0.275" damping="10" armature="0.05"/>
        <geom name="drawer_bottom" class="fixture" pos="0 -0.085 -0.045" size="0.1 0.135 0.005" mass="0.5"
              rgba="0.6 0.5 0.4 1" group="3"/>
        <geom class="fixture" pos="0 -0.225 0.0" size="0.105 0.005 0.05" mass="0.2" rgba="0.6 0.5 0.4 1"/>
        <geom class="fixture" pos="-0.1 -0.085 0.0" size="0.005 0.135 0.04" mass="0.1" rgba="0.6 0.5 0.4 1"/>
        <geom class="fixture" pos="0.1 -0.085 0.0" size="0.005 0.135 0.04" mass="0.1" rgba="0.6 0.5 0.4 1"/>
        <geom class="fixture" pos="0 0.05 0.0" size="0.1 0.005 0.04" mass="0.1" rgba="0.6 0.5 0.4 1"/>
        <geom name="drawer_handle" class="fixture" pos="0 -0.25 0.02" size="0.06 0.008 0.008" mass="0.02"
              rgba="0.2 0.2 0.2 1" group="3"/>
      </body>
    </body>

    <body name="led_mount" mocap="true" pos="-0.28 0.16 0.648">
      <geom name="led" class="fixture" size="0.015 0.015 0.01" rgba="0.1 0.3 0.1 1"/>
    </body>
    <body name="lightbulb_mount" mocap="true" pos="0.3 0.132 0.648">
      <geom name="lightbulb" class="fixture" type="sphere" size="0.025" rgba="0.4 0.4 0.3 1"/>
    </body>

    <!-- blocks (scene A sizes; half extents: length x, depth y, height z) -->
    <body name="block_red" pos="0.05 -0.1 0.48">
      <freejoint name="block_red_joint"/>
      <geom name="red_block" class="block" size="0.028 0.02 0.02" rgba="0.85 0.1 0.1 1"/>
    </body>
    <body name="block_blue" pos="0.2 -0.1 0.48">
      <freejoint name="block_blue_joint"/>
      <geom name="blue_block" class="block" size="0.04 0.02 0.02" rgba="0.1 0.2 0.85 1"/>
    </body>
    <body name="block_pink" pos="-0.1 -0.08 0.48">
      <freejoint name="block_pink_joint"/>
      <geom name="pink_block" class="block" size="0.02 0.02 0.02" rgba="0.95 0.45 0.7 1"/>
    </body>
  </worldbody>

  <!-- pair friction: sliding, torsional, rolling x2 -->
  <contact>
    <pair name="lpad_red" geom1="left_pad" geom2="red_block" class="pad_grip"/>
    <pair name="rpad_red" geom1="right_pad" geom2="red_block" class="pad_grip"/>
    <pair name="hand_red" geom1="hand_capsule" geom2="red_block" friction="0.7 0.7 0.005 0.0001 0.0001"/>
    <pair name="lpad_blue" geom1="left_pad" geom2="blue_block" class="pad_grip"/>
    <pair name="rpad_blue" geom1="right_pad" geom2="blue_block" class="pad_grip"/>
    <pair name="hand_blue" geom1="hand_capsule" geom2="blue_block" friction="0.7 0.7 0.005 0.0001 0.0001"/>
    <pair name="lpad_pink" geom1="left_pad" geom2="pink_block" class="pad_grip"/>
    <pair name="rpad_pink" geom1="right_pad" geom2="pink_block" class="pad_grip"/>
    <pair name="hand_pink" geom1="hand_capsule" geom2="pink_block" friction="0.7 0.7 0.005 0.0001 0.0001"/>

    <pair name="table_red" geom1="table_top" geom2="red_block" friction="0.7 0.7 0.005 0.0001 0.0001"/>
    <pair name="table_blue" geom1="table_top" geom2="blue_block" friction="0.7 0.7 0.005 0.0001 0.0001"/>
    <pair name="table_pink" geom1="table_top" geom2="pink_block" friction="0.7 0.7 0.005 0.0001 0.0001"/>
    <pair name="shelf_red" geom1="slider_shelf" geom2="red_block" friction="0.7 0.7 0.005 0.0001 0.0001"/>
    <pair name="shelf_blue" geom1="slider_shelf" geom2="blue_block" friction="0.7 0.7 0.005 0.0001 0.0001"/>
    <pair name="shelf_pink" geom1="slider_shelf" geom2="pink_block" friction="0.7 0.7 0.005 0.0001 0.0001"/>
    <pair name="drawer_red" geom1="drawer_bottom" geom2="red_block" friction="0.7 0.7 0.005 0.0001 0.0001"/>
    <pair name="drawer_blue" geom1="drawer_bottom" geom2="blue_block" friction="0.7 0.7 0.005 0.0001 0.0001"/>
    <pair name="drawer_pink" geom1="drawer_bottom" geom2="pink_block" friction="0.7 0.7 0.005 0.0001 0.0001"/>
    <pair name="red_blue" geom1="red_block" geom2="blue_block" friction="0.7 0.7 0.005 0.0001 0.0001"/>
    <pair name="red_pink" geom1="red_block" geom2="pink_block" friction="0.7 0.7 0.005 0.0001 0.0001"/>
    <pair name="blue_pink" geom1="blue_block" geom2="pink_block" friction="0.7 0.7 0.005 0.0001 0.0001"/>

    <pair geom1="left_pad" geom2="table_top"/>
    <pair geom1="right_pad" geom2="table_top"/>
    <pair geom1="left_pad" geom2="drawer_handle"/>
    <pair geom1="right_pad" geom2="drawer_handle"/>
    <pair geom1="left_pad" geom2="slider_handle"/>
    <pair geom1="right_pad" geom2="slider_handle"/>
    <pair geom1="left_pad" geom2="button_cap"/>
    <pair geom1="right_pad" geom2="button_cap"/>
    <pair geom1="hand_capsule" geom2="button_cap"/>
    <pair geom1="left_pad" geom2="switch_handle"/>
    <pair geom1="right_pad" geom2="switch_handle"/>
  </contact>

  <!-- who touches whom, for the task rules: one "found" contact sensor per block pair above -->
  <sensor>
    <contact name="c_lpad_red" geom1="left_pad" geom2="red_block" data="found" num="1"/>
    <contact name="c_rpad_red" geom1="right_pad" geom2="red_block" data="found" num="1"/>
    <contact name="c_hand_red" geom1="hand_capsule" geom2="red_block" data="found" num="1"/>
    <contact name="c_lpad_blue" geom1="left_pad" geom2="blue_block" data="found" num="1"/>
    <contact name="c_rpad_blue" geom1="right_pad" geom2="blue_block" data="found" num="1"/>
    <contact name="c_hand_blue" geom1="hand_capsule" geom2="blue_block" data="found" num="1"/>
    <contact name="c_lpad_pink" geom1="left_pad" geom2="pink_block" data="found" num="1"/>
    <contact name="c_rpad_pink" geom1="right_pad" geom2="pink_block" data="found" num="1"/>
    <contact name="c_hand_pink" geom1="hand_capsule" geom2="pink_block" data="found" num="1"/>
    <contact name="c_table_red" geom1="table_top" geom2="red_block" data="found" num="1"/>
    <contact name="c_table_blue" geom1="table_top" geom2="blue_block" data="found" num="1"/>
    <contact name="c_table_pink" geom1="table_top" geom2="pink_block" data="found" num="1"/>
    <contact name="c_shelf_red" geom1="slider_shelf" geom2="red_block" data="found" num="1"/>
    <contact name="c_shelf_blue" geom1="slider_shelf" geom2="blue_block" data="found" num="1"/>
    <contact name="c_shelf_pink" geom1="slider_shelf" geom2="pink_block" data="found" num="1"/>
    <contact name="c_drawer_red" geom1="drawer_bottom" geom2="red_block" data="found" num="1"/>
    <contact name="c_drawer_blue" geom1="drawer_bottom" geom2="blue_block" data="found" num="1"/>
    <contact name="c_drawer_pink" geom1="drawer_bottom" geom2="pink_block" data="found" num="1"/>
    <contact name="c_red_blue" geom1="red_block" geom2="blue_block" data="found" num="1"/>
    <contact name="c_red_pink" geom1="red_block" geom2="pink_block" data="found" num="1"/>
    <contact name="c_blue_pink" geom1="blue_block" geom2="pink_block" data="found" num="1"/>
  </sensor>
</mujoco>
