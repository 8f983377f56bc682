"""The grasp-phase physics model shared by the MJX and the native plant.

What is integrated physics and what is exact kinematics (the design decision):

* The approach from the VAP to pose E and the target search touch nothing: the
  robot is position controlled and the structure is static, so they are exact
  kinematics in JAX (no integration), which is what makes thousands of episodes
  cheap.
* The grasp sequence is integrated physics. Each receptacle sits on a compliant
  pivot (two hinges about its attached end plus a stiff slide along the arm,
  stiffness from the frame model's compliance, as in :mod:`asal_batch.vision.scene`);
  the end-effector hangs from the robot wrist by a compliant roll joint (the
  wrist rolls under load, paper §3); a captured receptacle is held at its
  finger pair's capture centre by a ``connect`` equality switched on with
  ``eq_active`` when the fingers close. Pulling or pushing a captured movable
  receptacle sweeps it along its arc (fig. 19), loads the wrist and rolls it,
  and the wrist force-torque sensor reads the load the controller relieves.
* Gravity is off in this model: the static sag is already in the receptacles'
  true positions (spring rest positions), and the end-effector is gravity
  compensated by the robot. The wrist is a heavy free body whose pose is written
  every physics step (MJX 3.17 does not move children of mocap bodies, so a mocap
  wrist cannot carry the end-effector there).
* Finger-receptacle contact is integrated in its own model, at each close: the
  fingers with their chamfered prongs closing on the receptacle's vee groove on
  its compliant mount (:mod:`asal_batch.plants.capture`, explicit contact pairs).
  The C-engine plant runs that contact rollout at the offset each pair closes
  at; the MJX plant reads the capture zone the same physics measured
  (:mod:`asal_batch.plants.capture_table`), since a contact rollout per slot under
  ``vmap`` would cost every episode every slot. A seated receptacle is then held
  at its pair's capture centre by the ``connect`` equality, so a receptacle the
  close had to drag loads the structure and the wrist sensor reads it.
  Collisions with pre-installed struts are detected geometrically (capsule
  distances), not resolved.

Per-episode quantities (pivot positions and axes, stiffnesses, rest positions,
constraint anchors, wrist stiffness) are model fields batched along axis 0, so a
whole study compiles once.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np

from asal_batch import constants as C

#: Physics time step [s] and steps per robot move. choice: 10 ms steps keep the
#: stiffest explicit spring stable (armature caps its frequency, below); 30 steps
#: (0.3 s) per move: the wrist moves in the first third, the joints settle in the rest.
TIMESTEP = 0.01
SUBSTEPS = 30
#: Constraint solver: 16 iterations with a tight tolerance. choice: with 8, the
#: C engine's solve stopped short under large wrist loads and its force-torque
#: reading differed from MJX's by 2 %, enough to move a relieved end 0.02 in.
SOLVER_ITERATIONS = 16
#: Highest natural frequency allowed to a joint [rad/s]; stiffer joints get armature.
#: choice: with the 10 ms step (``TIMESTEP``), 0.2 rad per step.
MAX_OMEGA = 20.0
#: Critical damping ratio of every compliant joint. choice: settles without ringing.
DAMPING_RATIO = 1.0
#: Capture constraint solref (time constant [s], damping ratio). choice: the time
#: constant is MuJoCo's stable minimum of two steps; a stiffer (mass-independent)
#: constraint went unstable against the 5.4 kg m^2 end-effector roll inertia.
CAPTURE_SOLREF = (2 * TIMESTEP, 1.0)

#: Template placeholders of the receptacle bodies along Y [m]: pivot position,
#: arm to the centre of mass and to the groove site. Every episode overwrites them
#: (``body_pos``, ``body_ipos``, ``site_pos``), but they stay part of the model:
#: MuJoCo derives ``body_invweight0`` (which scales the capture constraints'
#: regularisation) from the compiled template.
TEMPLATE_PIVOT_Y, TEMPLATE_ARM_Y, TEMPLATE_GROOVE_Y = 2.0, 1.1, 1.11
#: Rotational inertia of each receptacle body about its centre of mass [kg m^2].
#: choice: small; the pivot's mass (``constants.PIVOT_NODE_MASS``) sits at the arm's end.
RECEPTACLE_BODY_INERTIA = 0.01
#: Mass [kg] and inertia [kg m^2] of the wrist body. choice: heavy enough that the
#: end-effector's loads do not move it between the pose writes of each step.
WRIST_MASS = 1.0e6

JOINTS = ("l_hinge0", "l_hinge1", "l_slide", "r_hinge0", "r_hinge1", "r_slide", "ee_roll")


def template_xml() -> str:
    """MJCF of the grasp-phase model (per-episode fields are set afterwards)."""
    half = C.END_EFFECTOR_LENGTH / 2
    ri, ee_i, ee_ax = RECEPTACLE_BODY_INERTIA, C.EE_ROLL_INERTIA, C.EE_AXIAL_INERTIA
    rec = ""
    for s, y in (("l", 1.0), ("r", -1.0)):
        rec += f"""
  <body name="rec_{s}" pos="0 {y * TEMPLATE_PIVOT_Y:.3f} 0">
   <joint name="{s}_hinge0" type="hinge" axis="1 0 0"/>
   <joint name="{s}_hinge1" type="hinge" axis="0 0 1"/>
   <joint name="{s}_slide" type="slide" axis="0 1 0"/>
   <inertial pos="0 {-y * TEMPLATE_ARM_Y:.3f} 0" mass="{C.PIVOT_NODE_MASS}" diaginertia="{ri} {ri} {ri}"/>
   <site name="groove_{s}" pos="0 {-y * TEMPLATE_GROOVE_Y:.3f} 0" size="0.005"/>
  </body>"""
    xml = f"""<mujoco model="asal_grasp_batch">
 <option timestep="{TIMESTEP}" gravity="0 0 0" integrator="implicitfast" iterations="{SOLVER_ITERATIONS}" ls_iterations="{SOLVER_ITERATIONS}" tolerance="1e-12"/>
 <worldbody>
  <body name="wrist">
   <freejoint name="robot"/>
   <inertial pos="0 0 0" mass="{WRIST_MASS}" diaginertia="{WRIST_MASS} {WRIST_MASS} {WRIST_MASS}"/>
   <body name="ee">
    <joint name="ee_roll" type="hinge" axis="1 0 0"/>
    <inertial pos="0 0 0" mass="{C.EE_MASS}" diaginertia="{ee_i} {ee_ax} {ee_i}"/>
    <site name="wrist_ft" pos="{-C.WRIST_FT_SETBACK} 0 0" size="0.01"/>
    <site name="finger_l" pos="0 {half:.6f} 0" size="0.005"/>
    <site name="finger_r" pos="0 {-half:.6f} 0" size="0.005"/>
   </body>
  </body>{rec}
 </worldbody>
 <equality>
  <connect name="capture_l" body1="ee" body2="rec_l" anchor="0 {half:.6f} 0" active="false"
           solref="{CAPTURE_SOLREF[0]} {CAPTURE_SOLREF[1]}"/>
  <connect name="capture_r" body1="ee" body2="rec_r" anchor="0 {-half:.6f} 0" active="false"
           solref="{CAPTURE_SOLREF[0]} {CAPTURE_SOLREF[1]}"/>
 </equality>
 <sensor>
  <force name="wrist_force" site="wrist_ft"/>
  <torque name="wrist_torque" site="wrist_ft"/>
 </sensor>
</mujoco>"""
    return xml


def compile_template():
    """A freshly compiled template ``mujoco.MjModel`` (callers may modify it)."""

    return mujoco.MjModel.from_xml_string(template_xml())


@functools.lru_cache(maxsize=1)
def _template():
    return compile_template()


def episode_fields(table, install: np.ndarray, groove_offset: np.ndarray, ee_roll_stiffness: np.ndarray) -> dict:
    """Per-episode model fields (numpy, leading batch axis) for the template.

    Args:
        table: :class:`~asal_batch.episode.InstallTable` (numpy).
        install: (B,) install rows.
        groove_offset: (B, 2, 3) true groove displacement from nominal [m].
        ee_roll_stiffness: (B,) wrist roll stiffness [N m/rad].

    Returns:
        Dict of MjModel field name -> (B, ...) array, and ``qpos0`` (B, nq): the
        spring rest positions that put each groove at its true position.
    """
    install = np.asarray(install)
    B = len(install)
    pivot = table.pivot[install]  # (B, 2, 3)
    axes = table.pivot_axes[install]  # (B, 2, 3, 3)
    stiff = table.stiffness[install]  # (B, 2, 3)
    groove = table.groove[install]  # (B, 2, 3) nominal
    arm = groove - pivot
    R = np.linalg.norm(arm, axis=-1)  # (B, 2)
    q_rest = _spring_rest(axes, arm, groove_offset)
    arm_extra, damping = _pivot_dynamics(stiff, R)
    # Joint order (body tree): robot free joint, ee_roll, l_hinge0/1, l_slide, r_*.
    jnt_axis = np.zeros((B, 8, 3))
    jnt_axis[:, 0] = [0, 0, 1]
    jnt_axis[:, 1] = [1, 0, 0]
    jnt_stiff = np.zeros((B, 8))
    jnt_stiff[:, 1] = ee_roll_stiffness
    dof_damping = np.zeros((B, 13))
    dof_armature = np.zeros((B, 13))
    dof_damping[:, 6] = 2 * DAMPING_RATIO * np.sqrt(ee_roll_stiffness * C.EE_ROLL_INERTIA)
    qpos_spring = np.zeros((B, 7 + 7))
    qpos_spring[:, 3] = 1.0
    for s in range(2):
        for j in range(3):
            jid = 2 + 3 * s + j
            jnt_axis[:, jid] = axes[:, s, j]
            jnt_stiff[:, jid] = stiff[:, s, j]
            dof_damping[:, 7 + 3 * s + j] = damping[:, s, j]
            dof_armature[:, 7 + 3 * s + j] = arm_extra[:, s, j]
            qpos_spring[:, 8 + 3 * s + j] = q_rest[:, s, j]
    body_pos = np.zeros((B, 5, 3))
    body_pos[:, 3] = pivot[:, 0]
    body_pos[:, 4] = pivot[:, 1]
    body_ipos = np.zeros((B, 5, 3))
    body_ipos[:, 3] = arm[:, 0]
    body_ipos[:, 4] = arm[:, 1]
    site_pos = np.zeros((B, 5, 3))
    site_pos[:, 0] = [-C.WRIST_FT_SETBACK, 0, 0]
    site_pos[:, 1] = [0, C.END_EFFECTOR_LENGTH / 2, 0]
    site_pos[:, 2] = [0, -C.END_EFFECTOR_LENGTH / 2, 0]
    site_pos[:, 3] = arm[:, 0]
    site_pos[:, 4] = arm[:, 1]
    eq_data = np.zeros((B, 2, _template().eq_data.shape[1]))
    eq_data[:, 0, :3] = [0, C.END_EFFECTOR_LENGTH / 2, 0]
    eq_data[:, 0, 3:6] = arm[:, 0]
    eq_data[:, 1, :3] = [0, -C.END_EFFECTOR_LENGTH / 2, 0]
    eq_data[:, 1, 3:6] = arm[:, 1]
    qpos0 = qpos_spring.copy()
    return {
        "body_pos": body_pos, "body_ipos": body_ipos, "site_pos": site_pos, "jnt_axis": jnt_axis,
        "jnt_stiffness": jnt_stiff, "dof_damping": dof_damping, "dof_armature": dof_armature,
        "qpos_spring": qpos_spring, "eq_data": eq_data, "qpos0": qpos0,
    }


def _spring_rest(axes: np.ndarray, arm: np.ndarray, groove_offset: np.ndarray) -> np.ndarray:
    """Pivot joint values (B, 2, 3) that put each groove at its true position."""
    # Joint rest positions (small-angle): tangents scaled by the arm for the hinges.
    tang = np.stack([np.cross(axes[:, :, 0], arm), np.cross(axes[:, :, 1], arm), axes[:, :, 2]], axis=-1)  # (B,2,3,3)
    q_rest = np.linalg.solve(tang, groove_offset[..., None])[..., 0]  # (B, 2, 3)
    # Newton on MuJoCo's exact joint chain (hinge0, then hinge1, then the slide along
    # the rotated arm axis): the small-angle guess misses the arc's drop by ~1 mm.
    target = arm + groove_offset
    for _ in range(4):
        res = _chain(axes, arm, q_rest) - target
        jac = np.stack([(_chain(axes, arm, q_rest + 1e-7 * np.eye(3)[j]) - target - res) / 1e-7
                        for j in range(3)], axis=-1)
        q_rest = q_rest - np.linalg.solve(jac, res[..., None])[..., 0]
    return q_rest


def _pivot_dynamics(stiff: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Armature and damping (B, 2, 3) of the pivot joints.

    The hinges swing the pivot mass on its arm ``R``, the slide moves it; a joint
    whose natural frequency would exceed ``MAX_OMEGA`` gets the armature that caps
    it, and every joint is damped at ``DAMPING_RATIO``.
    """
    inertia_hinge = C.PIVOT_NODE_MASS * R**2
    mass = np.stack([inertia_hinge, inertia_hinge, np.full_like(R, C.PIVOT_NODE_MASS)], axis=-1)  # (B,2,3)
    arm_extra = np.maximum(stiff / MAX_OMEGA**2 - mass, 0.0)
    damping = 2 * DAMPING_RATIO * np.sqrt(stiff * (mass + arm_extra))
    return arm_extra, damping


def _rot(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices about unit axes (..., 3) by angles (...) (Rodrigues)."""
    k = axis
    kx = np.zeros(axis.shape[:-1] + (3, 3))
    kx[..., 0, 1], kx[..., 0, 2] = -k[..., 2], k[..., 1]
    kx[..., 1, 0], kx[..., 1, 2] = k[..., 2], -k[..., 0]
    kx[..., 2, 0], kx[..., 2, 1] = -k[..., 1], k[..., 0]
    a = angle[..., None, None]
    return np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * (kx @ kx)


def _chain(axes: np.ndarray, arm: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Groove position relative to the pivot for joint values q (..., 3)."""
    r0 = _rot(axes[..., 0, :], q[..., 0])
    r1 = _rot(axes[..., 1, :], q[..., 1])
    rot = r0 @ r1
    return np.einsum("...ij,...j->...i", rot, arm + q[..., 2:3] * axes[..., 2, :])


MODEL_FIELDS = ("body_pos", "body_ipos", "site_pos", "jnt_axis", "jnt_stiffness", "dof_damping",
                "dof_armature", "qpos_spring", "eq_data")
