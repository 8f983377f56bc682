<!--
  A truss node (paper §1.2, fig. 3), hand-written: the body that positions the
  receptacles. Its receptacles (mjcf/receptacle.xml) are added by the builder, one per
  strut meeting at the node, all present from the start (they are part of the node).
-->
<mujoco model="asal_node">
  <default>
    <default class="node">
      <geom contype="0" conaffinity="0" density="0" group="0"/>
    </default>
  </default>
  <asset>
    <material name="node_alu" rgba="0.40 0.41 0.43 1" specular="0.2" shininess="0.3"/>
  </asset>
  <worldbody>
    <body name="node" childclass="node">
      <geom name="hub" type="sphere" size="0.040" material="node_alu"/>
    </body>
  </worldbody>
</mujoco>
