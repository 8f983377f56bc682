"""The vision-guided approach VAP -> pose E (paper §5.1), one episode in pure JAX.

Each tick the robot moves to the commanded pose (with its positioning error),
both cameras take an image, and the controller updates its target estimates,
calls the operator or the target search when needed, applies the alignment
calculations and commands the next incremental step. The approach is exact
kinematics: nothing is integrated. Contact with a pre-installed strut is decided
geometrically at each pose the robot reaches and stops the robot
(``collision_approach``; ``collision_recovery`` says whether the operator aborts
to the VAP and re-initiates, paper §6).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from asal_batch import constants as C
from asal_batch import sensing as noise_model
from asal_batch.guidance import operator as O
from asal_batch.guidance.alignment import alignment
from asal_batch.guidance.collision import FAR_CLEARANCE, clearance
from asal_batch.guidance.failure import Failure
from asal_batch.guidance.frames import CAM_POS, CAM_ROT, IN, aim, camera_true, pitch_up, robot_true_pose, rotvec
from asal_batch.guidance.search import search_angles, search_pose, search_status, search_step
from asal_batch.sensing import camera as cam_model

#: Approach ticks available (VAP, incremental steps, images at E, search).
APPROACH_TICKS = 48


class ApproachState(NamedTuple):
    """Controller and bookkeeping state of the approach and search."""

    p_cmd: jnp.ndarray
    r_base: jnp.ndarray  # commanded orientation without the aiming pitch
    range_m: jnp.ndarray  # commanded tool range to the estimated goal
    mode: jnp.ndarray  # 0 approach, 1 search, 2 reached pose E, 3 failed
    est: jnp.ndarray  # (2, 3) groove estimates (install frame)
    have: jnp.ndarray  # (2,) estimate available
    wrong: jnp.ndarray  # (2,) estimate came from the far-side target
    search_side: jnp.ndarray  # side being searched for
    search_k: jnp.ndarray
    search_p0: jnp.ndarray  # (3,) tool position of the search base (where the search began)
    search_r0: jnp.ndarray  # (3, 3) its orientation without the aiming pitch
    search_roll_max: jnp.ndarray  # largest |roll| of a commanded search pose from its base [rad]
    search_yaw_max: jnp.ndarray  # largest |yaw| of a commanded search pose from its base [rad]
    failure: jnp.ndarray
    tick: jnp.ndarray
    approach_steps: jnp.ndarray
    search_steps: jnp.ndarray
    n_confirm: jnp.ndarray
    n_manual_id: jnp.ndarray
    robot_time: jnp.ndarray
    needed_search: jnp.ndarray
    search_found: jnp.ndarray  # a search ended with its target found
    n_images: jnp.ndarray
    n_within: jnp.ndarray  # (3,) estimates within +/-0.25 in per tool axis
    n_angle_bad: jnp.ndarray  # angle estimates more than 5 deg off
    id_fail_near: jnp.ndarray  # in view but not identified, range < 8 in
    id_fail_far: jnp.ndarray  # ... range >= 8 in
    n_in_view: jnp.ndarray
    collided: jnp.ndarray
    n_collision_stop: jnp.ndarray  # a collision stopped the approach or search (0 or 1)
    n_collision_abort: jnp.ndarray  # ... and the operator aborted to the VAP (an intervention)
    min_clearance: jnp.ndarray  # smallest end-effector-to-strut clearance at an image pose [m]


class ApproachConsts(NamedTuple):
    """Per-episode constants of the approach, derived from the configuration."""

    intr: cam_model.CameraIntrinsics
    n_search: jnp.ndarray
    step: jnp.ndarray
    image_time: jnp.ndarray
    e_range: float
    depth: float
    offset_gt: jnp.ndarray
    blurred: noise_model.NoiseModelParams
    two: jnp.ndarray


class TickPose(NamedTuple):
    """Where the robot really is for one approach image, and that image's lights."""

    r_cmd: jnp.ndarray
    p_true: jnp.ndarray
    r_true: jnp.ndarray
    at_vap: jnp.ndarray
    intensity: jnp.ndarray
    k_img: jnp.ndarray
    k_op: jnp.ndarray


def approach_consts(cfg, nparams, row) -> ApproachConsts:
    """The approach's constants for one install row and study point."""
    intr = cam_model.intrinsics(C.DEFAULT_LENS)._replace(f_px=cfg.f_px)
    _, _, n_search = search_step(cfg, jnp.zeros((), jnp.int32))
    # Tracking (paper §9): images processed while moving, in small steps, blurred.
    step = jnp.where(cfg.tracking, C.TRACKING_STEP_IN, cfg.approach_step_in) * IN
    blur = jnp.where(cfg.tracking, cfg.tracking_blur, 1.0)
    blurred = nparams.replace(pixel_sigma_px=nparams.pixel_sigma_px * blur,
                              pixel_sigma_range_px=nparams.pixel_sigma_range_px * blur)
    return ApproachConsts(
        intr=intr, n_search=n_search, step=step, image_time=jnp.where(cfg.tracking, 0.0, cfg.image_time),
        e_range=C.POSE_E_RANGE_IN * IN, depth=C.APPROACH_DEPTH_IN * IN,
        offset_gt=row.groove - row.target[:, 0],  # target -> groove, nominal rigid offset
        blurred=blurred, two=row.has_rec[0] & row.has_rec[1])


def approach_init(cfg, row) -> ApproachState:
    """The controller at the VAP, before the first image."""
    vap = row.vap
    r_base0 = vap[:3, :3] @ pitch_up(-aim(C.VAP_RANGE_IN * IN))
    # A VAP placed nearer or farther (a study factor) slides along the approach axis.
    vap_range = cfg.vap_range_in * IN
    p_vap = vap[:3, 3] - (vap_range - C.VAP_RANGE_IN * IN) * r_base0[:, 0]
    z = jnp.zeros((), jnp.int32)
    f0 = jnp.zeros((), jnp.float32)
    return ApproachState(
        p_cmd=p_vap, r_base=r_base0, range_m=jnp.asarray(vap_range, jnp.float32), mode=z,
        est=jnp.zeros((2, 3)), have=jnp.zeros(2, bool), wrong=jnp.zeros(2, bool), search_side=z, search_k=z,
        search_p0=p_vap, search_r0=r_base0, search_roll_max=f0, search_yaw_max=f0, failure=z, tick=z,
        approach_steps=z, search_steps=z, n_confirm=z, n_manual_id=z, robot_time=f0,
        needed_search=jnp.zeros((), bool), search_found=jnp.zeros((), bool), n_images=z,
        n_within=jnp.zeros(3, jnp.int32), n_angle_bad=z,
        id_fail_near=z, id_fail_far=z, n_in_view=z, collided=jnp.zeros((), bool), n_collision_stop=z,
        n_collision_abort=z, min_clearance=jnp.asarray(FAR_CLEARANCE, jnp.float32))


def approach_keys(params):
    """The PRNG keys of the approach ticks, (APPROACH_TICKS, 2)."""
    return jax.random.split(jax.random.fold_in(params.key, 11), APPROACH_TICKS)


def approach_active(st: ApproachState):
    """Whether the approach still takes images (not at pose E, not failed)."""
    return st.mode <= 1


def lighting_range(row, p_cmd, r_cmd):
    """The camera-to-target range the variable lights are set for at a commanded pose [m].

    Paper §7: "as the end-effector moves closer to the insertion position, the
    light intensity is reduced". The lamps ride with the cameras, so the schedule
    is set for the nominal distance from each camera (commanded pose, nominal
    mount) to its nominal target (the truss design), averaged over the targets
    the install has. The tool's range is not that distance: the cameras sit
    above and behind the tool frame, 6.6 in from the targets at pose E (5.75 in),
    and a schedule set for the tool's range left the targets at pose E at about
    0.75 of the exposure the VAP gives them.
    """
    cams = p_cmd + jnp.asarray(CAM_POS) @ r_cmd.T
    d = jnp.linalg.norm(row.target[:, 0] - cams, axis=-1)
    w = row.has_rec.astype(d.dtype)
    return jnp.sum(w * d) / jnp.maximum(jnp.sum(w), 1.0)


def tick_pose(cfg, params, row, st: ApproachState, key) -> TickPose:
    """The commanded pose of this tick, where the robot really puts the tool, the lights."""
    k_move, k_img, k_op = jax.random.split(key, 3)
    r_cmd = st.r_base @ pitch_up(aim(st.range_m))
    p_true, r_true = robot_true_pose(params, st.p_cmd, r_cmd, k_move, cfg.robot_move_sigma)
    # The VAP is reached by the planned gross motion, with its own arrival error.
    at_vap = st.tick == 0
    p_true = p_true + jnp.where(at_vap, params.vap_error[:3], 0.0)
    r_true = jnp.where(at_vap, rotvec(params.vap_error[3:]) @ r_true, r_true)
    intensity = jnp.where(cfg.variable_lighting, noise_model.variable_intensity(lighting_range(row, st.p_cmd, r_cmd)),
                          cfg.fixed_intensity) * params.intensity_scale
    return TickPose(r_cmd=r_cmd, p_true=p_true, r_true=r_true, at_vap=at_vap, intensity=intensity,
                    k_img=k_img, k_op=k_op)


def _image_side(cfg, nparams, intr, params, row, key, p_true, r_true, side, intensity):
    """One camera's image: identification among the own and the far-side target."""
    tgt = row.target[side]
    vib = cfg.vibration_sigma * jax.random.normal(jax.random.fold_in(key, 3), (3,))
    own_c = tgt[0] + params.target_offset[side] + vib
    opp = row.opposite[side]
    opp_c = opp[0] + params.target_offset[side] + vib
    cands = noise_model.TargetView(
        centre=jnp.stack([own_c, opp_c]), u=jnp.stack([tgt[1], opp[1]]),
        v=jnp.stack([tgt[2], opp[2]]), normal=jnp.stack([tgt[3], opp[3]]))
    pattern_ok = jnp.stack([jnp.asarray(True), cfg.pattern_paper & row.opposite_ok[side]])
    cpos, crot = camera_true(params, p_true, r_true, side)
    fab = jnp.stack([params.fab_bias[side], params.fab_bias[side]])
    shape = jnp.stack([params.fab_shape[side], params.fab_shape[side]])
    # The far-side target is given the own target's fabrication (its own is not drawn).
    dots = jnp.stack([params.dot_offsets[side], params.dot_offsets[side]])
    mask = jnp.stack([params.mask_shift[side], params.mask_shift[side]])
    # One draw per candidate: the own target's statistics come from the very
    # observation the identification chose from (same image, same noise).
    obs = noise_model.observe_candidates(nparams, key, cpos, crot, cands, intensity, intr, fab_bias=fab,
                                         shadow_scale=params.shadow_scale, fab_shape=shape, dot_offsets=dots,
                                         mask_shift=mask, lamps=params.lamps[side])
    sel = noise_model.choose_target(obs, cands, pattern_ok, p_true)
    own = jax.tree.map(lambda x: x[0], obs)
    return sel, own


def noise_sense(cfg, consts: ApproachConsts, params, row, pose: TickPose):
    """Both cameras' images through the statistical camera model (the batch sensor).

    Returns:
        ``(selections, own_observations)``, each with a leading side axis of 2:
        what identification chose, and the observation of the own target.
    """
    return jax.vmap(lambda s, k: _image_side(cfg, consts.blurred, consts.intr, params, row, k, pose.p_true,
                                             pose.r_true, s, pose.intensity))(
        jnp.arange(2), jax.random.split(pose.k_img, 2))


def _estimates(st: ApproachState, r_cmd, sels, found, offset_gt):
    """Groove estimates from the identified targets: camera frame -> tool frame
    (nominal mount) -> install frame (commanded pose). Returns ``(est, have, wrong)``."""
    tool = jnp.einsum("ij,sj->si", jnp.asarray(CAM_ROT), sels.obs.position) + jnp.asarray(CAM_POS)
    tgt_est = st.p_cmd + tool @ r_cmd.T
    groove_est = tgt_est + offset_gt
    wrong_now = sels.index == 1
    est = jnp.where(found[:, None], groove_est, st.est)
    have = st.have | found
    wrong = jnp.where(found, wrong_now, st.wrong)
    return est, have, wrong


def _estimator_statistics(st: ApproachState, owns, look) -> ApproachState:
    """Counts of the estimator's accuracy on the own target, whenever it was detected
    (outcome columns; the controller does not read them)."""
    own_ok = owns.detected & look
    err_tool = (owns.position - owns.true_position) @ CAM_ROT.T  # camera -> tool axes
    within = (jnp.abs(err_tool) <= C.POSE_ACCURACY_IN * IN) & own_ok[:, None]
    ang_err = jnp.abs(jnp.degrees(noise_model.wrap_angle(owns.angles - owns.true_angles)))
    ang_bad = (ang_err > C.ANGLE_ESTIMATE_BAD_DEG)[:, 1:].any(-1) & own_ok
    rng = jnp.linalg.norm(owns.true_position, axis=-1)
    miss = owns.in_view & ~owns.detected & look
    near = C.ID_FAIL_NEAR_RANGE_IN * IN
    return st._replace(
        n_images=st.n_images + jnp.sum(own_ok), n_within=st.n_within + jnp.sum(within, axis=0),
        n_angle_bad=st.n_angle_bad + jnp.sum(ang_bad), n_in_view=st.n_in_view + jnp.sum(owns.in_view & look),
        id_fail_near=st.id_fail_near + jnp.sum(miss & (rng < near)),
        id_fail_far=st.id_fail_far + jnp.sum(miss & (rng >= near)))


def _next_pose(cfg, consts: ApproachConsts, st: ApproachState, advance, start_search, search_move, r_goal,
               centre, centre_one):
    """The next commanded pose: an incremental step toward the aligned goal, the
    start of a search, or the next search step.

    Returns:
        ``(p_cmd, r_base, range_m, search_p0, search_r0)``: the commanded pose and
        the search base (set when a search starts, kept while it runs).
    """
    r_next = jnp.maximum(consts.e_range, st.range_m - consts.step)
    p_adv = centre - r_next * r_goal[:, 0] - consts.depth * r_goal[:, 2]
    # The search starts with the located end over its target: centre from that one target.
    # That pose is the search base; every search step is a rotation of it (paper §7).
    base_p = centre_one - st.range_m * st.r_base[:, 0] - consts.depth * st.r_base[:, 2]
    search_p0 = jnp.where(start_search, base_p, st.search_p0)
    search_r0 = jnp.where(start_search, st.r_base, st.search_r0)
    p_search, rs = search_pose(cfg, st.search_side, st.search_k, search_p0, search_r0, consts.n_search)
    p_cmd = jnp.where(advance, p_adv, st.p_cmd)
    r_base = jnp.where(advance, r_goal, st.r_base)
    range_m = jnp.where(advance, r_next, st.range_m)
    p_cmd = jnp.where(start_search, base_p, p_cmd)
    p_cmd = jnp.where(search_move, p_search, p_cmd)
    r_base = jnp.where(search_move, rs, r_base)
    return p_cmd, r_base, range_m, search_p0, search_r0


def _search_extent(st: ApproachState, search_move, r_base, search_r0):
    """The largest roll and yaw of a commanded search pose from its search base,
    read back from the commanded orientation (outcome columns).

    Returns:
        ``(roll_max, yaw_max)`` [rad].
    """
    roll, yaw = search_angles(search_r0, r_base)
    roll_max = jnp.where(search_move, jnp.maximum(st.search_roll_max, jnp.abs(roll)), st.search_roll_max)
    yaw_max = jnp.where(search_move, jnp.maximum(st.search_yaw_max, jnp.abs(yaw)), st.search_yaw_max)
    return roll_max, yaw_max


def _collision_stop(cfg, row, active, p_true, r_true):
    """Whether the end-effector or a camera housing touches a pre-installed strut at
    this image's pose, and what follows.

    Contact stops the robot: the approach ends with ``collision_approach``. With
    ``collision_recovery = "operator"`` the operator suspends the system and
    aborts the current operation (paper §6), an intervention; the runner then
    re-initiates vision guidance from the VAP as after any abort.

    Returns:
        ``(hit, operator_abort, clearance)``, the last the pose's smallest
        clearance to a pre-installed strut [m] (negative in contact).
    """
    gap = clearance(p_true, r_true, row.obstacles, row.obstacle_ok)
    hit = (gap < 0) & active
    return hit, hit & cfg.collision_operator, gap


def tick_decide(cfg, consts: ApproachConsts, params, row, st: ApproachState, pose: TickPose, sels, owns):
    """The controller's step after one image pair: estimates, operator, search, next move.

    Reads only what the sensors report (``sels``: identification and the pose
    estimate of the chosen target; the truth in ``owns`` feeds the statistics
    columns and the operator's overlay; the true pose decides a collision, which
    the robot's stop reports).

    Returns:
        The next :class:`ApproachState`.
    """
    _, n_search, _, image_time, e_range, _, offset_gt, _, two = consts
    r_cmd, p_true, r_true, at_vap, _, _, k_op = pose
    active = st.mode <= 1
    searching = st.mode == 1
    # Contact on arrival at this pose stops the robot before anything else is decided.
    hit, op_abort, gap = _collision_stop(cfg, row, active, p_true, r_true)
    look = row.has_rec & active & jnp.where(searching, jnp.arange(2) == st.search_side, True)
    found = sels.found & look
    est, have, wrong = _estimates(st, r_cmd, sels, found, offset_gt)
    st = _estimator_statistics(st, owns, look)
    n_have = jnp.sum(have & row.has_rec)
    n_expected = jnp.sum(row.has_rec)
    # Operator (paper §6, §7): confirmation at the VAP, overlay when nothing is identified.
    confirm, caught, have = O.confirm_at_vap(cfg, params, at_vap, two, n_have, have, wrong)
    at_e = active & ~searching & (st.range_m <= e_range + 1e-6)
    manual_est = O.overlay_estimates(cfg, consts.intr, owns, k_op, st.p_cmd, r_cmd, offset_gt)
    est, have, wrong, placed, n_have, fail_nf = O.manual_identification(
        row, owns, active, searching, at_e, found, caught, n_have, manual_est, est, have, wrong)
    # Search for a missing second target (paper §7), alignment (§4).
    start_search, missing, search_done, search_out = search_status(st, active, searching, two, have, n_have,
                                                                   n_search)
    r_goal, centre, centre_one = alignment(est, have, st.r_base)
    # Moves (none after a collision stop).
    reached = active & ~searching & (st.range_m <= e_range + 1e-6) & (n_have == n_expected) & ~fail_nf
    reached = (reached | (active & ~searching & ~two & (st.range_m <= e_range + 1e-6) & (n_have >= 1))) & ~hit
    start_search = start_search & ~hit
    advance = (active & ~reached & ~fail_nf & ~start_search & ~searching) | search_done
    advance = advance & ~hit
    search_move = searching & ~search_done & ~search_out & ~hit
    p_cmd, r_base, range_m, search_p0, search_r0 = _next_pose(cfg, consts, st, advance, start_search, search_move,
                                                              r_goal, centre, centre_one)
    roll_max, yaw_max = _search_extent(st, search_move, r_base, search_r0)
    mode = jnp.where(start_search, 1, st.mode)
    mode = jnp.where(search_done, 0, mode)
    mode = jnp.where(reached, 2, mode)
    failed = (fail_nf | search_out) & ~hit
    mode = jnp.where(failed | hit, 3, mode)
    failure = jnp.where(failed, int(Failure.TARGET_NOT_FOUND), st.failure)
    failure = jnp.where(hit, int(Failure.COLLISION_APPROACH), failure)
    moved = advance | start_search | search_move
    dist = jnp.linalg.norm(p_cmd - st.p_cmd)
    n_op = confirm.astype(jnp.int32) + jnp.any(placed).astype(jnp.int32) + op_abort.astype(jnp.int32)
    robot_time = st.robot_time + jnp.where(active, image_time, 0.0) + jnp.where(moved, dist / cfg.speed, 0.0) \
        + O.intervention_time(cfg, jax.random.fold_in(k_op, 7), n_op)
    return st._replace(
        p_cmd=p_cmd, r_base=r_base, range_m=range_m, mode=mode, est=est, have=have, wrong=wrong,
        search_side=jnp.where(start_search, missing, st.search_side),
        search_k=jnp.where(searching, st.search_k + 1, jnp.where(start_search, 0, st.search_k)),
        search_p0=search_p0, search_r0=search_r0, search_roll_max=roll_max, search_yaw_max=yaw_max,
        failure=failure, tick=st.tick + 1,
        approach_steps=st.approach_steps + advance.astype(jnp.int32),
        search_steps=st.search_steps + search_move.astype(jnp.int32),
        n_confirm=st.n_confirm + confirm.astype(jnp.int32),
        n_manual_id=st.n_manual_id + jnp.sum(placed).astype(jnp.int32),
        robot_time=robot_time, needed_search=st.needed_search | start_search,
        search_found=st.search_found | (search_done & ~hit),
        collided=st.collided | hit, n_collision_stop=st.n_collision_stop + hit.astype(jnp.int32),
        n_collision_abort=st.n_collision_abort + op_abort.astype(jnp.int32),
        min_clearance=jnp.where(active, jnp.minimum(st.min_clearance, gap), st.min_clearance))


def approach(cfg, nparams, row, params):
    """Vision-guided approach VAP -> pose E with the target search (one episode).

    Each tick: where the robot is (:func:`tick_pose`), what the cameras report
    (:func:`noise_sense`, the statistical model; the rendered ``vision`` sensor
    calls :func:`tick_pose` and :func:`tick_decide` around its own images), and
    the controller's decision (:func:`tick_decide`).

    Returns:
        The final :class:`ApproachState`.
    """
    consts = approach_consts(cfg, nparams, row)

    def tick(st: ApproachState, key):
        pose = tick_pose(cfg, params, row, st, key)
        sels, owns = noise_sense(cfg, consts, params, row, pose)
        return tick_decide(cfg, consts, params, row, st, pose, sels, owns), None

    st, _ = jax.lax.scan(tick, approach_init(cfg, row), approach_keys(params))
    return approach_finish(st)


def approach_finish(st: ApproachState) -> ApproachState:
    """An approach still under way when the ticks ran out failed on the step limit."""
    failure = jnp.where((st.mode <= 1) & (st.failure == 0), int(Failure.STEP_LIMIT), st.failure)
    return st._replace(failure=failure)
