<!--
  One receptacle with its vision target, hand-written (paper §1.2, figs. 3, 9, 10, 23).

  Local frame: origin at the NODE centre; +y along the receptacle axis from the node
  into the strut; +x the install's approach direction (tool X at the goal), so the
  robot is at -x; z = x cross y (the insertion-plane normal, up to sign).
  The builder copies this body's geoms onto the node body (prefixing names with the
  receptacle id) and adds the retro-reflective dots from constants.TARGET_DOTS_IN.

  Receptacle: 1.25 in body, vee groove centred 0.110 m from the node centre, 0.5 in
  wide, 0.75 in diameter at its base (the finger capture surface), joint face at 0.150 m.
  Target: aluminium backing, black mask rolled back over it (fig. 23), 2 x 2 in, face
  0.75 in in front of the receptacle axis (toward the robot), centred 0.070 m from the
  node centre along the axis; the dots sit on the mask face.
-->
<mujoco model="asal_receptacle">
  <default>
    <default class="rec">
      <geom contype="0" conaffinity="0" density="0" group="0"/>
    </default>
  </default>
  <asset>
    <material name="rec_alu" rgba="0.42 0.43 0.45 1" specular="0.2" shininess="0.3"/>
    <material name="rec_groove" rgba="0.36 0.36 0.38 1" specular="0.4" shininess="0.5"/>
    <material name="tgt_backing" rgba="0.45 0.46 0.48 1" specular="0.6" shininess="0.7"/>
    <material name="tgt_mask" rgba="0.015 0.015 0.015 1" specular="0.0" shininess="0.0" reflectance="0"/>
    <material name="tgt_dot" rgba="1 1 1 1" specular="0.0" shininess="0.0" emission="0.0"/>
  </asset>
  <worldbody>
    <body name="receptacle" childclass="rec">
      <geom name="base" type="cylinder" fromto="0 0.040 0 0 0.10365 0" size="0.015875" material="rec_alu"/>
      <geom name="groove" type="cylinder" fromto="0 0.10365 0 0 0.11635 0" size="0.009525" material="rec_groove"/>
      <!-- Collision proxy of the groove for the finger contacts: a sphere with the groove
           base radius has, in the fingers' plane, the circular cross-section the fingers
           slide on (paper §3), and sphere-box contacts run in MJX (cylinder-box do not). -->
      <geom name="groove_proxy" type="sphere" pos="0 0.110 0" size="0.009525" group="3" rgba="1 0.5 0 0.3"/>
      <geom name="joint" type="cylinder" fromto="0 0.11635 0 0 0.150 0" size="0.015875" material="rec_alu"/>
      <geom name="backing" type="box" pos="-0.017272 0.070 0" size="0.00127 0.0254 0.0254" material="tgt_backing"/>
      <geom name="mask" type="box" pos="-0.018796 0.070 0" size="0.000254 0.0256 0.0256" material="tgt_mask"/>
    </body>
  </worldbody>
</mujoco>
