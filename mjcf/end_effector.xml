<!--
  ASAL strut end-effector (paper §1, §3, figs. 2, 9, 12), hand-written.

  Frame: the body frame IS the tool frame (paper §3): origin between the receptacle
  fingers at the centre of the end-effector's Y axis; X = range toward the structure,
  Y = along the end-effector (+Y is the robot's left end), Z = normal to the insertion
  plane, fingers' tip-to-tip clearance along Z.

  Units are metres; the inch figures in comments are the paper's. The numbers here
  must equal asal_batch/constants.py; tests/test_mjcf.py measures the compiled model
  against FACTS.md (within 0.01 in), so a drift is caught.

  The scene builder (asal_batch/scene.py) sets from constants what is a tunable choice
  rather than geometry: the wrist roll stiffness/damping, the camera fovy (lens), the
  light intensities, and it may strip the finger joints for the fast MJX plant.

  Capture zone per finger pair (fig. 9):
    jaw length along X 1.25 in: x in [-0.625, +0.625] in (palm face at -0.625 in)
    tip-to-tip clearance 1.75 in: jaw inner faces at z = +/-0.875 in
    chamfered tips: 45 deg lead-ins with 0.3 in legs from each jaw tip corner
    blade thickness along Y 0.2 in (enters the receptacle's 0.5 in vee groove)
    stroke 0.5 in per finger: closed, the inner faces clamp the 0.75 in groove base
-->
<mujoco model="asal_end_effector">
  <default>
    <default class="ee">
      <geom contype="0" conaffinity="0" density="0" group="1"/>
      <default class="finger">
        <geom type="box" material="ee_finger" density="7800"/>
        <joint type="slide" axis="0 0 1" damping="50" limited="true"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="ee_alu" rgba="0.62 0.64 0.66 1" specular="0.3" shininess="0.4"/>
    <material name="ee_finger" rgba="0.78 0.78 0.80 1" specular="0.5" shininess="0.6"/>
    <material name="ee_housing" rgba="0.08 0.08 0.09 1" specular="0.1"/>
    <material name="ee_lens" rgba="0.02 0.02 0.05 1" specular="0.9" shininess="0.9"/>
    <material name="strut_gr" rgba="0.18 0.18 0.20 1" specular="0.2"/>
  </asset>

  <worldbody>
    <!-- The robot wrist (a mocap body in the scene: the position-controlled industrial
         robot) carries the end-effector through a compliant roll joint: the wrist rolls
         under load when a captured strut is pulled (paper §3, §5.2). -->
    <body name="ee" childclass="ee" gravcomp="1">
      <joint name="ee_roll" type="hinge" axis="1 0 0" pos="0 0 0" stiffness="2000" damping="200"/>
      <inertial pos="-0.06 0 0" mass="20" diaginertia="5.4 0.05 5.4"/>
      <!-- Wrist force-torque sensor site: on the end-effector, jointed to the wrist, at
           the flange 6 in behind the tool frame (the sensor reads ee <-> wrist). -->
      <site name="wrist_ft" pos="-0.1524 0 0" size="0.01" group="3"/>

      <!-- Main beam between the finger pairs, behind the palms. -->
      <geom name="ee_beam" type="box" pos="-0.060325 0 0" size="0.0381 0.8826 0.0254" material="ee_alu"/>
      <!-- Wrist flange plate. -->
      <geom name="ee_flange" type="cylinder" fromto="-0.1524 0 0 -0.0985 0 0" size="0.05" material="ee_alu"/>
      <!-- Strut holders: clamp the carried strut's alignment and grasp adapters. -->
      <geom name="strut_holder_l" type="box" pos="-0.0159 0.40 0" size="0.0064 0.02 0.0127" material="ee_alu"/>
      <geom name="strut_holder_r" type="box" pos="-0.0159 -0.40 0" size="0.0064 0.02 0.0127" material="ee_alu"/>
      <!-- The carried strut: 1 in tube between the joint halves, on the capture line. -->
      <geom name="carried_strut" type="capsule" fromto="0 -0.85 0 0 0.85 0" size="0.0127" material="strut_gr"/>

      <!-- ===== left finger pair (+Y end) ===== -->
      <geom name="palm_l" type="box" pos="-0.01905 0.89 0" size="0.003175 0.00762 0.03048" material="ee_alu"/>
      <body name="finger_l_upper" pos="0 0.89 0" childclass="finger" gravcomp="1">
        <joint name="finger_l_upper" range="-0.0127 0"/>
        <geom name="jaw_l_upper" pos="0 0 0.026035" size="0.015875 0.00254 0.00381"/>
        <geom name="chamfer_l_upper" pos="0.019505 0 0.026215" size="0.0053882 0.00254 0.000254" euler="0 -45 0"/>
      </body>
      <body name="finger_l_lower" pos="0 0.89 0" childclass="finger" gravcomp="1">
        <joint name="finger_l_lower" range="0 0.0127"/>
        <geom name="jaw_l_lower" pos="0 0 -0.026035" size="0.015875 0.00254 0.00381"/>
        <geom name="chamfer_l_lower" pos="0.019505 0 -0.026215" size="0.0053882 0.00254 0.000254" euler="0 45 0"/>
      </body>
      <!-- Receptacle-presence cross-fire sensor (fig. 9): emitter on the lower jaw face,
           receiver on the upper, the beam crossing the throat at the capture centre. -->
      <site name="xfire_l_emit" pos="0 0.89 -0.022225" size="0.002" rgba="1 0 0 1" group="3"/>
      <site name="xfire_l_recv" pos="0 0.89 0.022225" size="0.002" rgba="0 1 0 1" group="3"/>

      <!-- ===== right finger pair (-Y end) ===== -->
      <geom name="palm_r" type="box" pos="-0.01905 -0.89 0" size="0.003175 0.00762 0.03048" material="ee_alu"/>
      <body name="finger_r_upper" pos="0 -0.89 0" childclass="finger" gravcomp="1">
        <joint name="finger_r_upper" range="-0.0127 0"/>
        <geom name="jaw_r_upper" pos="0 0 0.026035" size="0.015875 0.00254 0.00381"/>
        <geom name="chamfer_r_upper" pos="0.019505 0 0.026215" size="0.0053882 0.00254 0.000254" euler="0 -45 0"/>
      </body>
      <body name="finger_r_lower" pos="0 -0.89 0" childclass="finger" gravcomp="1">
        <joint name="finger_r_lower" range="0 0.0127"/>
        <geom name="jaw_r_lower" pos="0 0 -0.026035" size="0.015875 0.00254 0.00381"/>
        <geom name="chamfer_r_lower" pos="0.019505 0 -0.026215" size="0.0053882 0.00254 0.000254" euler="0 45 0"/>
      </body>
      <site name="xfire_r_emit" pos="0 -0.89 -0.022225" size="0.002" rgba="1 0 0 1" group="3"/>
      <site name="xfire_r_recv" pos="0 -0.89 0.022225" size="0.002" rgba="0 1 0 1" group="3"/>

      <!-- ===== camera housings, above the centreline (paper §1.2, §7) =====
           Camera optical centre 2.3 in above the tool centreline (3.8 in approach depth
           minus the VAP's 1.5 in from the insertion plane) and 0.75 in behind the tool
           origin; straight in front of its target at the goal (y = 0.89 + 0.04 m).
           MuJoCo cameras look along their -z: xyaxes put image right = -Y, up = +Z, so
           the camera looks along +X. Five lights ring the lens (builder sets them). -->
      <geom name="housing_l" type="box" pos="-0.0381 0.93 0.05842" size="0.01905 0.0254 0.0127" material="ee_housing"/>
      <geom name="lens_l" type="cylinder" fromto="-0.0196 0.93 0.05842 -0.0191 0.93 0.05842" size="0.006" material="ee_lens"/>
      <camera name="cam_l" pos="-0.01905 0.93 0.05842" xyaxes="0 -1 0 0 0 1" fovy="30.75"/>
      <site name="cam_l" pos="-0.01905 0.93 0.05842" size="0.003" group="3"/>

      <geom name="housing_r" type="box" pos="-0.0381 -0.93 0.05842" size="0.01905 0.0254 0.0127" material="ee_housing"/>
      <geom name="lens_r" type="cylinder" fromto="-0.0196 -0.93 0.05842 -0.0191 -0.93 0.05842" size="0.006" material="ee_lens"/>
      <camera name="cam_r" pos="-0.01905 -0.93 0.05842" xyaxes="0 -1 0 0 0 1" fovy="30.75"/>
      <site name="cam_r" pos="-0.01905 -0.93 0.05842" size="0.003" group="3"/>
    </body>
  </worldbody>
</mujoco>
