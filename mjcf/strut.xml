<!--
  An installed strut (paper §1.2), hand-written: a 1 in graphite-epoxy tube between
  the joint faces of its two receptacles (0.150 m from each node centre). The builder
  sets fromto for each pre-installed strut; the capsule is also the collision proxy
  for the end-effector's obstacle checks.
-->
<mujoco model="asal_strut">
  <asset>
    <material name="strut_gr" rgba="0.18 0.18 0.20 1" specular="0.2"/>
  </asset>
  <worldbody>
    <geom name="strut" type="capsule" size="0.0127" fromto="0 0 0 0 1 0" material="strut_gr"
          contype="0" conaffinity="0" density="0" group="0"/>
  </worldbody>
</mujoco>
