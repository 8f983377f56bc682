"""Episode configuration, per-install tables and the batched episode parameters.

An *episode* is one installation attempt of one strut of the assembly script. Its
random inputs are drawn once, from (study seed, point, episode index), into an
:class:`EpisodeParams` pytree batched along axis 0, so a batch of thousands runs
under one ``jax.jit`` and any episode replays alone.

Frames: everything is expressed in the *install frame*, the strut's nominal goal
tool frame (:meth:`asal_batch.truss.geometry.Truss.insertion_frame`).

Every episode-level draw is also one coordinate of a latent vector ``u ~ N(0, I)``
(:mod:`asal_batch.latent`): :func:`sample_episode` is
:func:`sample_episode_from_latent` of :func:`latent_from_key`, so rare-event
samplers can propose and weight episodes while a seed still gives the same table.

:class:`EpisodeConfig` holds the distributions. Its defaults are the paper's
laboratory: each field says ``paper §N`` or ``choice`` (with the reason) in its
comment. It is static configuration (hashable, closed over by ``jit``), never
traced.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asal_batch import constants as C
from asal_batch import latent
from asal_batch.plants.capture import CaptureGeometry
from asal_batch.plants.capture_table import boundary_table
from asal_batch.sensing import fabrication_terms
from asal_batch.truss.deflection import pivot_compliance
from asal_batch.truss.script import AssemblyPlan, Scenario

IN = C.INCH
SCENARIO_CODE = {Scenario.SINGLE: 0, Scenario.DIRECT: 1, Scenario.GREATER: 2, Scenario.LESS: 3}
SCENARIO_NAMES = ("single", "direct", "greater", "less")
#: Obstacle capsules kept per install (the pre-installed struts at both nodes).
MAX_OBSTACLES = 12


#: ``[config]`` keys of earlier versions -> why they went and what replaces them (the
#: study loader's message for a file that still names one).
REMOVED_CONFIG_KEYS = {
    "mask_shift_sigma_in": "mask_shift_sigma_in was removed: the mask problem of paper §7 is an occasional large "
                           "misalignment, not a small shift on every target; write target_mask = \"laminated\" "
                           "(with mask_misalign_prob, mask_misalign_in), or target_mask = \"rolled\" (the default, "
                           "never shifts) for 0",
}
_CAPTURE_GONE = ("{key} was removed: the capture zone is no longer typed in, the contact physics of the fingers "
                 "and the receptacle decides it (paper §3). Set the hardware instead: finger_tip_clearance_in, "
                 "receptacle_diameter_in, finger_chamfer_in, vee_groove_width_in, finger_friction; "
                 "`asal-batch capture-zone STUDY.toml` measures the zone they give")
REMOVED_CONFIG_KEYS.update({f"capture_margin_{a}_in": _CAPTURE_GONE.format(key=f"capture_margin_{a}_in")
                            for a in "xyz"})


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Distributions and procedure settings of a study point (static, hashable).

    Lengths are metres unless the name ends in ``_in``; angles radians unless
    ``_deg``. Sigmas are standard deviations of zero-mean normal draws.
    """

    # --- structure -------------------------------------------------------------
    gravity_scale: float = 1.0  # paper §1.3: the laboratory is 1 g; 0 is orbit
    strut_length_sigma: float = 0.25e-3  # choice: machined 2 m struts, +/-0.5 mm (2 sigma)
    receptacle_misalign_sigma: float = 1.0e-3  # choice: hardware misalignment per receptacle (paper §1.1)
    receptacle_axis_sigma_deg: float = 0.3  # choice: receptacle clocking about its axis (hardware misalignment, §1.1)
    base_position_sigma: float = 2.0e-3  # choice: rotary/linear motion base positioning, per axis
    vibration_sigma: float = 0.1e-3  # choice: structure jitter at each image (paper §1.1 "random vibrations")
    # --- targets ---------------------------------------------------------------
    dot_position_sigma_in: float = 0.01  # choice: dot placement on the hand-laid tape, per dot and axis (paper §3)
    target_mask: str = "rolled"  # paper §7, fig. 23: "rolled" over the backing never shifts; "laminated" is knocked loose
    mask_misalign_prob: float = C.MASK_MISALIGN_PROB  # choice: per laminated target and episode, "occasional" (§7)
    mask_misalign_in: float = C.MASK_MISALIGN_IN  # choice: mean size of a misalignment [in], uniform +/-50 %, any direction
    target_pattern: str = "paper"  # "paper": opposite-side targets also match (§7); "keyed": our key dot tells them apart
    # --- lighting and camera ------------------------------------------------------
    lighting: str = "variable"  # paper §7: variable intensity; "fixed" for one level
    fixed_intensity: float = 1.0  # paper §7: the level that suits 12 in
    lamp_failure_prob: float = 0.0  # paper §6: the illumination can fail; choice: per lamp and episode, 0 = lamps work
    shadow_scale: float = 1.0  # paper §3: off-axis lighting shadows (1 = noise-model default)
    lens: str = C.DEFAULT_LENS  # paper §3: 12 mm chosen; "6mm" fits too
    camera_mount_sigma: float = 1.0e-3  # choice: hand-eye calibration of the 1996 cameras, ~0.04 in per axis
    camera_mount_rot_sigma_deg: float = 0.05  # choice
    # --- robot ---------------------------------------------------------------------
    robot_bias_sigma: float = 0.25 * IN  # choice: rigid part of the arm's absolute error (§1.3), per axis
    robot_bias_rot_sigma_deg: float = 0.25  # choice
    robot_field_sigma: float = C.ROBOT_FIELD_SIGMA_IN * IN  # choice: absolute error smooth over the workspace, per axis
    robot_field_length: float = C.ROBOT_FIELD_LENGTH_IN * IN  # choice: its correlation length
    robot_move_sigma: float = 0.005 * IN  # choice: repeatability, fresh each move
    vap_arrival_sigma: float = 0.1 * IN  # choice: end of the planned gross motion, per axis
    vap_arrival_rot_sigma_deg: float = 0.1  # choice: its orientation error, per axis
    ee_roll_stiffness: float = C.EE_ROLL_STIFFNESS  # choice (asal_batch.constants.EE_ROLL_STIFFNESS)
    ee_roll_stiffness_spread: float = 0.1  # choice: relative spread per episode
    # --- procedure -----------------------------------------------------------------
    approach: str = "incremental"  # paper §5.1; "tracking" is the §9 proposal
    approach_step_in: float = 2.0  # choice: range closed per incremental step
    vap_range_in: float = C.VAP_RANGE_IN  # paper §5.1, fig. 18: the VAP 12 in from the targets
    search_roll_step_deg: float = C.SEARCH_ROLL_STEP_DEG  # paper §7
    search_roll_limit_deg: float = C.SEARCH_ROLL_LIMIT_DEG  # paper §7
    search_yaw_step_deg: float = C.SEARCH_YAW_STEP_DEG  # paper §7
    search_yaw_limit_deg: float = C.SEARCH_YAW_LIMIT_DEG  # paper §7
    # --- receptacle capture: the hardware the contact physics closes on (paper §3, fig. 9) --
    finger_tip_clearance_in: float = C.FINGER_TIP_CLEARANCE_IN  # paper §3: 1.75 in between open finger tips
    receptacle_diameter_in: float = C.RECEPTACLE_GROOVE_DIAMETER_IN  # paper §3: 0.75 in at the vee groove
    finger_chamfer_in: float = C.CAPTURE_CHAMFER_LEG_IN  # choice: gives the paper's +/-0.3 in (constants)
    vee_groove_width_in: float = C.VEE_GROOVE_WIDTH_IN  # paper §3: 0.5 in, the +/-0.25 in Y capture
    finger_friction: float = C.CAPTURE_FINGER_FRICTION  # choice: dry aluminium on steel (constants)
    joint_tolerance_deg: float = C.JOINT_MATING_TOLERANCE_DEG  # paper §4
    relieve_roll: bool = True  # paper §5.2: relieve roll loads with force-torque
    collision_recovery: str = "operator"  # paper §6: "operator" suspends, aborts to the VAP, re-initiates; "abort" fails
    # --- operator (paper §6, §7) -------------------------------------------------------
    operator_confirm_catch: float = 0.9  # choice: operator spots a wrong target when asked to confirm
    operator_assist_success: float = 0.9  # choice: manual repositioning puts the fingers right
    operator_overlay_px: float = C.OPERATOR_OVERLAY_PX  # choice: overlay error on the image (§6), px
    operator_assist_residual_in: float = C.OPERATOR_ASSIST_RESIDUAL_IN  # choice: finger error after it (§6)
    operator_response_time: float = C.OPERATOR_RESPONSE_S  # choice: s, mean wait per request (§6)
    operator_retry: bool = True  # paper §6: after an abort the operator may re-run vision guidance
    max_attempts: int = 2  # choice: one retry from the VAP
    # --- robot time (choices, 1996 hardware) -----------------------------------------------
    speed: float = 1.0 * IN  # m/s: guarded speed near the structure
    turn_rate_deg: float = 2.0  # deg/s
    image_time: float = 1.5  # s per processed image pair
    finger_time: float = 2.0  # s per finger close or open
    relieve_time: float = 3.0  # s per force-torque relief
    operator_time: float = 60.0  # s per operator intervention
    vap_return_time: float = 30.0  # s to release, back out to the VAP after an abort
    tracking_blur: float = 1.5  # noise multiplier of images taken while moving

    def __post_init__(self):
        _check_config(self)

    def replace(self, **changes) -> "EpisodeConfig":
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)

    def knobs(self) -> "Knobs":
        """The configuration as traced arrays, so that every study point runs through
        the same compiled functions (one compile per batch shape, not per point)."""
        values = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool):
                values[f.name] = jnp.asarray(v)
            elif isinstance(v, (int, float)):
                values[f.name] = jnp.asarray(v, jnp.float32)
        values["variable_lighting"] = jnp.asarray(self.lighting == "variable")
        values["pattern_paper"] = jnp.asarray(self.target_pattern == "paper")
        values["mask_laminated"] = jnp.asarray(self.target_mask == "laminated")
        values["tracking"] = jnp.asarray(self.approach == "tracking")
        values["collision_operator"] = jnp.asarray(self.collision_recovery == "operator")
        values["f_px"] = jnp.asarray(C.focal_px(self.lens), jnp.float32)
        # The capture zone of this geometry's contact physics (a table the MJX plant reads).
        values["capture_radius"] = jnp.asarray(boundary_table(self.capture_geometry()))
        return Knobs(values)

    def capture_geometry(self) -> CaptureGeometry:
        """The finger pair and receptacle of this configuration, for the contact model."""
        return CaptureGeometry(tip_clearance_in=self.finger_tip_clearance_in,
                               groove_diameter_in=self.receptacle_diameter_in, chamfer_in=self.finger_chamfer_in,
                               groove_width_in=self.vee_groove_width_in, finger_friction=self.finger_friction)


@jax.tree_util.register_pytree_node_class
class Knobs:
    """An :class:`EpisodeConfig` as a pytree of arrays, read by attribute like the config."""

    def __init__(self, values: dict):
        self.__dict__["_v"] = dict(values)

    def __getattr__(self, name):
        try:
            return self.__dict__["_v"][name]
        except KeyError:
            raise AttributeError(name) from None

    def tree_flatten(self):
        keys = tuple(sorted(self._v))
        return [self._v[k] for k in keys], keys

    @classmethod
    def tree_unflatten(cls, keys, leaves):
        return cls(dict(zip(keys, leaves)))


def _check_capture_geometry(cfg: EpisodeConfig) -> None:
    """The finger pair must open around the receptacle and its seat hold the groove."""
    d, tip = cfg.receptacle_diameter_in, cfg.finger_tip_clearance_in
    if d >= tip:
        raise ValueError(f"receptacle_diameter_in = {d!r} must be below finger_tip_clearance_in = {tip!r} "
                         "(the open fingers pass around the receptacle)")
    if d >= C.FINGER_JAW_LENGTH_IN:
        raise ValueError(f"receptacle_diameter_in = {d!r} must be below the {C.FINGER_JAW_LENGTH_IN} in finger "
                         "seat it is clamped in")
    if d >= C.RECEPTACLE_OUTER_DIAMETER_IN:
        raise ValueError(f"receptacle_diameter_in = {d!r} must be below the receptacle's "
                         f"{C.RECEPTACLE_OUTER_DIAMETER_IN} in shoulders (it is the groove's diameter)")
    if cfg.vee_groove_width_in <= C.FINGER_THICKNESS_IN:
        raise ValueError(f"vee_groove_width_in = {cfg.vee_groove_width_in!r} must be wider than the "
                         f"{C.FINGER_THICKNESS_IN} in finger blade it seats")
    if cfg.finger_chamfer_in > C.CAPTURE_CHAMFER_MAX_IN:
        raise ValueError(f"finger_chamfer_in = {cfg.finger_chamfer_in!r} must be at most "
                         f"{C.CAPTURE_CHAMFER_MAX_IN} in (the prong it is cut into)")


def _check_config(cfg: EpisodeConfig) -> None:
    choices = {"target_pattern": ("paper", "keyed"), "lighting": ("variable", "fixed"),
               "target_mask": ("rolled", "laminated"),
               "lens": tuple(C.LENS_FOCAL_MM), "approach": ("incremental", "tracking"),
               "collision_recovery": ("operator", "abort")}
    for key, allowed in choices.items():
        if getattr(cfg, key) not in allowed:
            raise ValueError(f"{key} = {getattr(cfg, key)!r} is not allowed; choose one of {list(allowed)}")
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if f.name in choices or isinstance(v, bool):
            continue
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{f.name} = {v!r} must be a finite number")
        if v < 0:
            raise ValueError(f"{f.name} = {v!r} must be >= 0")
    for name in ("operator_confirm_catch", "operator_assist_success", "lamp_failure_prob", "mask_misalign_prob"):
        if getattr(cfg, name) > 1:
            raise ValueError(f"{name} = {getattr(cfg, name)!r} is a probability in [0, 1]")
    for name in ("approach_step_in", "speed", "turn_rate_deg", "search_roll_step_deg", "search_yaw_step_deg",
                 "robot_field_length", "finger_tip_clearance_in", "receptacle_diameter_in", "finger_chamfer_in",
                 "vee_groove_width_in"):
        if getattr(cfg, name) <= 0:
            raise ValueError(f"{name} = {getattr(cfg, name)!r} must be > 0")
    _check_capture_geometry(cfg)
    if cfg.mask_misalign_in > C.MASK_MISALIGN_MAX_IN:
        raise ValueError(f"mask_misalign_in = {cfg.mask_misalign_in!r} must be at most {C.MASK_MISALIGN_MAX_IN} in "
                         "(half the 2 in target plate: a mask moved farther is off its target)")
    if cfg.gravity_scale > C.GRAVITY_SCALE_MAX:
        raise ValueError(f"gravity_scale = {cfg.gravity_scale!r} must be at most {C.GRAVITY_SCALE_MAX} g "
                         "(the frame model is linear; 0 is orbit, 1 the laboratory)")
    lo, hi = C.VAP_RANGE_LIMITS_IN
    if not lo <= cfg.vap_range_in <= hi:
        raise ValueError(f"vap_range_in = {cfg.vap_range_in!r} must be from {lo} to {hi} in (pose E is "
                         f"{C.POSE_E_RANGE_IN} in; the approach tick budget ends the range at {hi} in)")
    if int(cfg.max_attempts) != cfg.max_attempts or not 1 <= cfg.max_attempts <= 5:
        raise ValueError(f"max_attempts = {cfg.max_attempts!r} must be an integer from 1 to 5")


class InstallTable(NamedTuple):
    """Per-install geometry of a plan, stacked along axis 0 (one row per install).

    Index 0/1 of the side axis is the left (+Y) / right (-Y) end of the
    end-effector. Positions are in each install's frame.
    """

    scenario: np.ndarray  # (n,) int: 0 single, 1 direct, 2 greater, 3 less
    has_rec: np.ndarray  # (n, 2) bool: a receptacle is captured at that end
    movable: np.ndarray  # (n,) int: side of the movable receptacle, -1 none
    groove: np.ndarray  # (n, 2, 3) nominal groove centres
    rec_axis: np.ndarray  # (n, 2, 3) receptacle axes (node into strut)
    target: np.ndarray  # (n, 2, 4, 3) nominal target centre, u, v, normal
    opposite: np.ndarray  # (n, 2, 4, 3) target of the receptacle on the far side of the node
    opposite_ok: np.ndarray  # (n, 2) bool: such a receptacle exists and faces the robot
    grav: np.ndarray  # (n, 2, 3) groove displacement at 1 g
    grav_target: np.ndarray  # (n, 2, 3) target displacement at 1 g
    influence: np.ndarray  # (n, 2, 3, n_struts) groove displacement per unit strut-length error
    pivot: np.ndarray  # (n, 2, 3) pivot of each receptacle's compliance
    pivot_axes: np.ndarray  # (n, 2, 3, 3) two hinge axes and the arm direction
    stiffness: np.ndarray  # (n, 2, 3) hinge [N m/rad] and slide [N/m] stiffness
    obstacles: np.ndarray  # (n, MAX_OBSTACLES, 2, 3) capsule end points of pre-installed struts
    obstacle_ok: np.ndarray  # (n, MAX_OBSTACLES) bool
    vap: np.ndarray  # (n, 4, 4) nominal VAP tool pose
    number: np.ndarray  # (n,) install numbers


def _far_side_target(truss, ins, node: int, rec, loc, rot):
    """The target of the receptacle on the far side of the node (paper §7, fig. 17).

    Returns:
        ``(target, ok)``: its centre, u, v and normal in the install frame, and
        whether such a receptacle exists and faces the robot (a placeholder out of
        view when none exists).
    """
    best, best_dot = None, -0.5
    for other in truss.struts_at(node):
        if other == ins.strut:
            continue
        r2 = truss.receptacle(other, node)
        d = float(np.dot(r2.axis, rec.axis))
        if d < best_dot:
            best, best_dot = r2, d
    if best is None:
        return [np.array([0.0, 0.0, C.ABSENT_TARGET_HEIGHT]), np.eye(3)[1], np.eye(3)[2], -np.eye(3)[0]], False
    # Mounted like ours: facing this install's approach if its own frame agrees.
    normal = best.target_normal @ rot
    return [loc(best.target_centre), best.target_u @ rot, best.target_v @ rot, normal], normal[0] < -0.5


def _rigid_pivot(groove: np.ndarray, axis: np.ndarray):
    """A rigidly held receptacle (a base node): a stiff short pivot just behind the groove.

    Returns:
        ``(pivot, axes)``: the pivot position and its two hinge axes and arm direction.
    """
    pivot = groove - C.RIGID_PIVOT_ARM * axis
    axes = np.array([np.cross(axis, [0.0, 0.0, 1.0]) / max(np.linalg.norm(np.cross(axis, [0, 0, 1.0])), 1e-9),
                     np.zeros(3), axis])
    axes[1] = np.cross(axes[0], axis)
    return pivot, axes


def _obstacles(truss, ins, loc):
    """Capsule end points (install frame) of the pre-installed struts at both nodes,
    between their joint faces and at their sagged node positions, and which are set."""
    obst = np.zeros((MAX_OBSTACLES, 2, 3))
    ook = np.zeros(MAX_OBSTACLES, bool)
    arms = set()
    if ins.movable_node is not None:
        # The movable receptacle's own supporting strut moves with it: not an obstacle.
        for sid in ins.preinstalled:
            st = truss.struts[sid]
            if ins.movable_node in (st.node_a, st.node_b):
                arms.add(sid)
    kept = [sid for sid in ins.preinstalled if sid not in arms][:MAX_OBSTACLES]
    for j, sid in enumerate(kept):
        st = truss.struts[sid]
        pa = truss.node_pos[st.node_a] + ins.deflection.nodes_gravity[st.node_a, :3]
        pb = truss.node_pos[st.node_b] + ins.deflection.nodes_gravity[st.node_b, :3]
        d = (pb - pa) / np.linalg.norm(pb - pa)
        obst[j] = [loc(pa + C.RECEPTACLE_JOINT_OFFSET * d), loc(pb - C.RECEPTACLE_JOINT_OFFSET * d)]
        ook[j] = True
    return obst, ook


def _install_row(truss, ins) -> dict:
    """One install's row of the :class:`InstallTable` (numpy values by field)."""
    origin, rot, left, right = truss.insertion_frame(ins.strut)

    def loc(p):
        return (np.asarray(p) - origin) @ rot

    has = np.array([left in ins.receptacle_nodes, right in ins.receptacle_nodes])
    groove = np.zeros((2, 3))
    axis = np.zeros((2, 3))
    target = np.zeros((2, 4, 3))
    opp = np.zeros((2, 4, 3))
    opp_ok = np.zeros(2, bool)
    grav = np.zeros((2, 3))
    gravt = np.zeros((2, 3))
    infl = np.zeros((2, 3, truss.n_struts))
    pivot = np.zeros((2, 3))
    paxes = np.tile(np.eye(3), (2, 1, 1))
    stiff = np.full((2, 3), C.RIGID_STIFFNESS)
    for s, node in enumerate((left, right)):
        rec = truss.receptacle(ins.strut, node)
        groove[s] = loc(rec.groove_centre)
        axis[s] = rec.axis @ rot
        target[s] = [loc(rec.target_centre), rec.target_u @ rot, rec.target_v @ rot, rec.target_normal @ rot]
        opp[s], opp_ok[s] = _far_side_target(truss, ins, node, rec, loc, rot)
        if not has[s]:
            continue
        k = ins.receptacle_nodes.index(node)
        grav[s] = ins.deflection.gravity[k] @ rot
        gravt[s] = ins.deflection.target_gravity[k] @ rot
        infl[s] = np.einsum("ij,ik->jk", rot, ins.deflection.influence[k])
        pc = pivot_compliance(truss, ins, k)
        if pc is not None:
            pivot[s] = loc(pc.pivot)
            paxes[s] = pc.axes @ rot
            stiff[s] = np.minimum(pc.stiffness, C.RIGID_STIFFNESS)
        else:
            pivot[s], paxes[s] = _rigid_pivot(groove[s], axis[s])
    obst, ook = _obstacles(truss, ins, loc)
    return dict(scenario=SCENARIO_CODE[ins.scenario], has_rec=has,
                movable=-1 if ins.movable_node is None else (0 if ins.movable_node == left else 1),
                groove=groove, rec_axis=axis, target=target, opposite=opp, opposite_ok=opp_ok, grav=grav,
                grav_target=gravt, influence=infl, pivot=pivot, pivot_axes=paxes, stiffness=stiff,
                obstacles=obst, obstacle_ok=ook, vap=truss.local_pose(ins.strut, ins.vap_pose),
                number=ins.number)


def build_install_table(plan: AssemblyPlan) -> InstallTable:
    """Stack the geometry the batch runs need for every install of a plan."""
    rows = {k: [] for k in InstallTable._fields}
    for ins in plan.installs:
        for k, v in _install_row(plan.truss, ins).items():
            rows[k].append(v)
    assert len(plan) == len(rows["number"])
    return InstallTable(**{k: np.asarray(v) for k, v in rows.items()})


class EpisodeParams(NamedTuple):
    """Every random input of one installation episode (batched along axis 0).

    Attributes:
        install: Row of the install table.
        episode: Episode index within its study point (for replay).
        groove_offset: True groove displacement from nominal, (2, 3) [m]: gravity
            sag x gravity_scale + strut-length errors through the influence matrix
            + receptacle misalignment + base positioning error.
        target_offset: True target displacement from nominal (2, 3) [m].
        axis_tilt: Receptacle misalignment (2, 2) [rad]: clocking about the strut
            axis (column 0, checked against the 2 deg joint tolerance) and a
            second component kept for the vision-validation scenes.
        fab_bias: Target fabrication bias in target coordinates (2, 3) [m]: the
            mean dot offset plus the mask shift (:func:`asal_batch.sensing.fabrication_terms`).
        fab_shape: What the dot scatter does to a planar pose beyond the shift,
            (2, 3): pattern scale, anisotropy and residual (``fabrication_terms``).
        dot_offsets: Each dot's placement error in (u, v), (2, 5, 2) [m].
        mask_shift: Shift of the whole mask in (u, v), (2, 2) [m]: zero but where
            a laminated mask was misaligned (paper §7).
        mask_misaligned: (2,) bool: that target's laminated mask was knocked loose.
        intensity_scale: Multiplier of the lighting schedule (1 = nominal).
        lamps: Output of each lamp of the two camera housings, (2,
            LIGHTS_PER_HOUSING): 1 working, 0 failed for the episode (paper §6).
        shadow_scale: Shadow-bias multiplier.
        robot_bias: Absolute positioning error of the arm, (6,) [m, rad]
            (translation, rotation vector), constant over the episode: a rigid
            error of the robot's frame, which relative guidance largely cancels.
        robot_field_freq: Wave vectors of the arm's smooth absolute error field,
            (ROBOT_FIELD_FEATURES, 3) [rad/m] (:func:`asal_batch.guidance.frames.robot_field`).
        robot_field_phase: Their phases (ROBOT_FIELD_FEATURES,) [rad].
        robot_field_amp: Their amplitudes per axis (ROBOT_FIELD_FEATURES, 3) [m].
        vap_error: Arrival error at the VAP, (6,) [m, rad].
        cam_mount: Camera mounting errors (2, 6) [m, rad].
        ee_roll_stiffness: Wrist roll stiffness of this episode [N m/rad].
        operator_u: Uniform draws of the operator's decisions (8,).
        key: PRNG key for per-image and per-move noise.
    """

    install: jnp.ndarray
    episode: jnp.ndarray
    groove_offset: jnp.ndarray
    target_offset: jnp.ndarray
    axis_tilt: jnp.ndarray
    fab_bias: jnp.ndarray
    fab_shape: jnp.ndarray
    dot_offsets: jnp.ndarray
    mask_shift: jnp.ndarray
    mask_misaligned: jnp.ndarray
    intensity_scale: jnp.ndarray
    lamps: jnp.ndarray
    shadow_scale: jnp.ndarray
    robot_bias: jnp.ndarray
    robot_field_freq: jnp.ndarray
    robot_field_phase: jnp.ndarray
    robot_field_amp: jnp.ndarray
    vap_error: jnp.ndarray
    cam_mount: jnp.ndarray
    ee_roll_stiffness: jnp.ndarray
    operator_u: jnp.ndarray
    key: jnp.ndarray


def episode_key(seed: int, point: int, episode: int):
    """The PRNG key of one episode: depends only on (seed, point, episode index)."""
    k = jax.random.fold_in(jax.random.PRNGKey(seed), point)
    return jax.random.fold_in(k, episode)


def episode_keys(seed: int, point: int, episodes):
    """The keys of a batch of episodes (:func:`episode_key` of each index, vmapped)."""
    base = jax.random.fold_in(jax.random.PRNGKey(seed), point)
    return jax.vmap(lambda e: jax.random.fold_in(base, e))(jnp.asarray(episodes, jnp.int32))


#: fold_in constants of the lamp and mask draws: new keys, so every earlier draw stays
#: as it was; large, so that they replay no ``split(key, n)[i]``.
_LAMP_STREAM = 0x6C616D70
_MASK_STREAM = 0x6D61736B


def _keyed_draws(key, n_struts: int) -> dict:
    """The episode's keyed draws, by latent block (:mod:`asal_batch.latent`).

    These are the keys and shapes the sampler has always drawn from, so a seed
    gives the episodes it gave before the latent layout: ``"normal"`` blocks as
    unit normals (their sigma is applied later), ``"uniform"`` blocks as the
    ``[0, 1)`` floats ``jax.random.uniform`` scales to its range.

    Args:
        key: The episode key (:func:`episode_key`).
        n_struts: Struts of the truss.

    Returns:
        ``{block name: draws of the block's shape}``.
    """
    ks = jax.random.split(key, 13)
    normal, uniform = jax.random.normal, jax.random.uniform
    k_hit, k_size, k_dir = jax.random.split(jax.random.fold_in(key, _MASK_STREAM), 3)
    n_feat = C.ROBOT_FIELD_FEATURES
    # ks[5] drew the removed every-target mask shift: unused, so that the others stay.
    return {
        "receptacle_misalign": normal(ks[1], (2, 3)),
        "base_position": normal(ks[2], (3,)),
        "receptacle_axis": normal(ks[3], (2, 2)),
        "dot_position": normal(ks[4], (2, len(C.TARGET_DOTS_IN), 2)),
        "lamp": uniform(jax.random.fold_in(key, _LAMP_STREAM), (2, C.LIGHTS_PER_HOUSING)),
        # uniform(k, minval=a, maxval=b) is a + (b - a) * uniform(k): the same [0, 1) floats.
        "mask_hit": uniform(k_hit, (2,)),
        "mask_size": uniform(k_size, (2,)),
        "mask_direction": uniform(k_dir, (2,)),
        "robot_bias": normal(ks[6], (3,)),
        "robot_bias_rot": normal(ks[7], (3,)),
        "vap_arrival": normal(ks[8], (3,)),
        "vap_arrival_rot": normal(ks[12], (3,)),
        "camera_mount": normal(ks[9], (2, 3)),
        "camera_mount_rot": normal(ks[10], (2, 3)),
        "ee_roll_stiffness": normal(ks[11], ()),
        "operator": uniform(jax.random.fold_in(key, 101), (8,)),
        # The robot error field came later: new keys, so the draws above stayed as they were.
        "robot_field_freq": normal(jax.random.fold_in(key, 1831), (n_feat, 3)),
        "robot_field_phase": uniform(jax.random.fold_in(key, 1832), (n_feat,)),
        "robot_field_amp": normal(jax.random.fold_in(key, 1833), (n_feat, 3)),
        "strut_length": normal(ks[0], (n_struts,)),
    }


def latent_from_key(table, key):
    """The latent vector of an episode's keyed draws (:mod:`asal_batch.latent`).

    Normal draws are the unit normals the keyed sampler scales by their sigma;
    uniform draws go through the normal quantile, ``u = Phi^-1(x)``
    (:func:`asal_batch.latent.normal_from_uniform`: clipped away from 0 and 1, and
    exact, so that ``Phi(u)`` gives ``x`` back bit for bit).
    ``sample_episode_from_latent(cfg, table, latent_from_key(table, key), key, ...)``
    is :func:`sample_episode`: the seeded episodes are ``u ~ N(0, I)``.

    Args:
        table: :class:`InstallTable` (JAX or numpy arrays; only the strut count is read).
        key: The episode key (:func:`episode_key`).

    Returns:
        ``(latent_dim(n_struts),)`` float32 standard normals.
    """
    n_struts = table.influence.shape[-1]
    draws = _keyed_draws(key, n_struts)
    uniform = [b for b in latent.layout(n_struts) if b.kind == "uniform"]
    # All uniforms through one quantile call: one copy of its search in the compiled sampler.
    z = latent.normal_from_uniform(jnp.concatenate([jnp.reshape(draws[b.name], (b.size,)) for b in uniform]))
    draws.update(_split(z, uniform))
    return latent.pack(draws, n_struts, xp=jnp).astype(jnp.float32)


def _split(flat, blocks) -> dict:
    """``{name: its part of flat}``: the blocks' coordinates laid end to end, in their shapes."""
    stops = np.cumsum([b.size for b in blocks])
    return {b.name: flat[stop - b.size:stop].reshape(b.shape) for b, stop in zip(blocks, stops)}


def latent_batch(table, seed: int, point: int, episodes):
    """The latent vectors of a batch of seeded episodes, ``(n, d)`` (:func:`latent_from_key`
    of each :func:`episode_keys` key): where a rare-event method can start from the
    same episodes a plain study runs."""
    return jax.vmap(lambda k: latent_from_key(table, k))(episode_keys(seed, point, episodes))


def _latent_draws(u, n_struts: int) -> dict:
    """The draws a latent vector stands for, by block: ``"normal"`` blocks as they are
    (unit normals), ``"uniform"`` blocks as ``Phi(u)`` (:func:`asal_batch.latent.uniform_from_normal`)
    mapped to ``[low, high)`` the way ``jax.random.uniform`` maps its floats."""
    lay = latent.layout(n_struts)
    draws = {b.name: latent.block(u, b.name) for b in lay}
    uniform = [b for b in lay if b.kind == "uniform"]
    # One CDF call for every uniform coordinate (one copy in the compiled sampler).
    p = _split(latent.uniform_from_normal(jnp.concatenate([jnp.ravel(draws[b.name]) for b in uniform])), uniform)
    for b in uniform:
        draws[b.name] = p[b.name] if (b.low, b.high) == (0.0, 1.0) else \
            jnp.maximum(b.low, p[b.name] * (b.high - b.low) + b.low)
    return draws


def _lamps_and_masks(cfg, draws, has_rec):
    """The episode's failed lamps (paper §6) and knocked-loose masks (paper §7).

    Each of the ``LIGHTS_PER_HOUSING`` lamps of each housing fails for the episode
    with ``lamp_failure_prob``. With the laminated mask each target present is
    misaligned with ``mask_misalign_prob``: a rigid shift in a direction uniform in
    the target plane, its size uniform in ``[1 - s, 1 + s] * mask_misalign_in``
    (``s`` = ``constants.MASK_MISALIGN_SPREAD``); the rolled-back mask never shifts.

    Args:
        cfg: Configuration (:class:`Knobs`).
        draws: The episode's uniforms by latent block (:func:`_latent_draws`):
            ``"lamp"`` (2, LIGHTS_PER_HOUSING) and ``"mask_hit"`` (2,) in [0, 1),
            ``"mask_size"`` (2,) in [-1, 1), ``"mask_direction"`` (2,) in [0, 2 pi).
        has_rec: (2,) bool, a target is present at that end.

    Returns:
        ``(lamps, misaligned, mask_shift)``: (2, LIGHTS_PER_HOUSING) lamp outputs,
        (2,) bool, (2, 2) shifts in (u, v) [m].
    """
    lamps = (draws["lamp"] >= cfg.lamp_failure_prob).astype(jnp.float32)
    misaligned = cfg.mask_laminated & has_rec & (draws["mask_hit"] < cfg.mask_misalign_prob)
    size = cfg.mask_misalign_in * IN * (1.0 + C.MASK_MISALIGN_SPREAD * draws["mask_size"])
    ang = draws["mask_direction"]
    shift = size[:, None] * jnp.stack([jnp.cos(ang), jnp.sin(ang)], axis=-1)
    return lamps, misaligned, jnp.where(misaligned[:, None], shift, 0.0)


def sample_episode_from_latent(cfg: EpisodeConfig, table, u, key, install, episode) -> EpisodeParams:
    """One episode's parameters from its latent vector (pure JAX; vmap for a batch).

    Every episode-level draw comes from ``u`` (:mod:`asal_batch.latent`): a
    ``"normal"`` block is scaled by its sigma, a ``"uniform"`` block goes through
    ``Phi`` to its range. What ``u`` does not hold comes from ``key``: the
    per-image sensor noise and the per-move robot repeatability (drawn during the
    approach and grasp from ``EpisodeParams.key``), and the operator's fresh
    decisions on a retry (:meth:`asal_batch.runner.Runner.run_batch`). A sampler
    that perturbs ``u`` keeps the key (the same noise, a deterministic ``g(u)``) or
    redraws it.

    With ``u = latent_from_key(table, key)`` in the same jit this is the keyed
    sampler bit for bit (:func:`sample_episode`). A ``u`` stored and passed to
    another jit gives the same uniforms and decisions, but the scaled normals only
    within float32 rounding (1-2 ulp: XLA fuses a keyed draw with its sigma
    differently from a multiply of a stored ``u``); the same ``u`` always gives the
    same episode.

    Args:
        cfg: Static configuration (or :class:`Knobs`).
        table: :class:`InstallTable` as JAX arrays.
        u: ``(latent_dim(n_struts),)`` latent vector.
        key: The episode key (:func:`episode_key`): the noise not in ``u``.
        install: Row of the install table (int).
        episode: Episode index (int), kept for the outcome record.

    Returns:
        The :class:`EpisodeParams` of the episode.

    Raises:
        ValueError: Where ``u`` does not fit the layout of the table's truss.
    """
    n_struts = table.influence.shape[-1]
    u = jnp.asarray(u, jnp.float32)
    if u.shape != (latent.latent_dim(n_struts),):
        raise ValueError(f"a latent vector of shape {u.shape} does not fit the layout of {n_struts} struts "
                         f"(d = {latent.latent_dim(n_struts)})")
    d = _latent_draws(u, n_struts)
    strut_err = cfg.strut_length_sigma * d["strut_length"]
    fab_pos = jnp.einsum("sij,j->si", table.influence[install], strut_err)
    mis = cfg.receptacle_misalign_sigma * d["receptacle_misalign"]
    base = cfg.base_position_sigma * d["base_position"]
    gs = cfg.gravity_scale
    offset = gs * table.grav[install] + fab_pos + mis + base
    has = table.has_rec[install][:, None]
    groove_offset = jnp.where(has, offset, 0.0)
    # The target rides on its receptacle: same rigid displacement (its own sag term).
    target_offset = jnp.where(has, gs * table.grav_target[install] + fab_pos + mis + base, 0.0)
    tilt = jnp.deg2rad(cfg.receptacle_axis_sigma_deg) * d["receptacle_axis"]
    # Each dot off its place (hand-laid tape, §3) and, rarely, a laminated mask knocked loose
    # (§7): what a planar pose estimate makes of them is a shift plus shape terms
    # (sensing.fabrication_terms).
    dots = cfg.dot_position_sigma_in * IN * d["dot_position"]
    lamps, misaligned, mask = _lamps_and_masks(cfg, d, table.has_rec[install])
    fab_bias, fab_shape = fabrication_terms(dots, mask)
    robot_bias = jnp.concatenate([cfg.robot_bias_sigma * d["robot_bias"],
                                  jnp.deg2rad(cfg.robot_bias_rot_sigma_deg) * d["robot_bias_rot"]])
    vap_error = jnp.concatenate([cfg.vap_arrival_sigma * d["vap_arrival"],
                                 jnp.deg2rad(cfg.vap_arrival_rot_sigma_deg) * d["vap_arrival_rot"]])
    cam = jnp.concatenate([cfg.camera_mount_sigma * d["camera_mount"],
                           jnp.deg2rad(cfg.camera_mount_rot_sigma_deg) * d["camera_mount_rot"]], axis=1)
    k_roll = cfg.ee_roll_stiffness * jnp.exp(cfg.ee_roll_stiffness_spread * d["ee_roll_stiffness"])
    # The arm's absolute error varying over the workspace: random Fourier features of a
    # Gaussian covariance (frames.robot_field).
    field_freq = d["robot_field_freq"] / cfg.robot_field_length
    field_amp = cfg.robot_field_sigma * d["robot_field_amp"]
    return EpisodeParams(
        install=jnp.asarray(install, jnp.int32), episode=jnp.asarray(episode, jnp.int32),
        groove_offset=groove_offset, target_offset=target_offset, axis_tilt=tilt, fab_bias=fab_bias,
        fab_shape=fab_shape, dot_offsets=dots, mask_shift=mask, mask_misaligned=misaligned,
        intensity_scale=jnp.ones(()), lamps=lamps, shadow_scale=jnp.asarray(cfg.shadow_scale, jnp.float32),
        robot_bias=robot_bias, robot_field_freq=field_freq, robot_field_phase=d["robot_field_phase"],
        robot_field_amp=field_amp, vap_error=vap_error, cam_mount=cam, ee_roll_stiffness=k_roll,
        operator_u=d["operator"], key=jax.random.fold_in(key, 7))


def sample_episode(cfg: EpisodeConfig, table, key, install, episode) -> EpisodeParams:
    """Draw one episode's parameters from its key (pure JAX; vmap over keys for a batch).

    The latent vector of the key's draws mapped back
    (:func:`sample_episode_from_latent` of :func:`latent_from_key`): a seeded
    episode is the latent sampler at ``u ~ N(0, I)``.

    Args:
        cfg: Static configuration.
        table: :class:`InstallTable` as JAX arrays.
        key: The episode key (:func:`episode_key`).
        install: Row of the install table (int).
        episode: Episode index (int), kept for the outcome record.

    Returns:
        The :class:`EpisodeParams` of the episode.
    """
    return sample_episode_from_latent(cfg, table, latent_from_key(table, key), key, install, episode)


def sample_batch(cfg: EpisodeConfig, table, seed: int, point: int, installs, episodes) -> EpisodeParams:
    """Draw a batch: one episode per (install row, episode index) pair."""
    installs = jnp.asarray(installs, jnp.int32)
    episodes = jnp.asarray(episodes, jnp.int32)
    keys = episode_keys(seed, point, episodes)
    return jax.vmap(lambda k, i, e: sample_episode(cfg, table, k, i, e))(keys, installs, episodes)


def sample_batch_from_latent(cfg: EpisodeConfig, table, u_batch, keys, installs, episodes) -> EpisodeParams:
    """A batch from latent vectors: one episode per (u, key, install row, episode index).

    Args:
        cfg: Configuration (or :class:`Knobs`).
        table: :class:`InstallTable` as JAX arrays.
        u_batch: ``(n, d)`` latent vectors.
        keys: ``(n,)`` episode keys, the noise not in ``u`` (:func:`episode_keys`).
        installs: ``(n,)`` install-table rows.
        episodes: ``(n,)`` episode indices (for the outcome record).

    Returns:
        Batched :class:`EpisodeParams`.
    """
    installs = jnp.asarray(installs, jnp.int32)
    episodes = jnp.asarray(episodes, jnp.int32)
    return jax.vmap(lambda u, k, i, e: sample_episode_from_latent(cfg, table, u, k, i, e))(
        jnp.asarray(u_batch, jnp.float32), keys, installs, episodes)
