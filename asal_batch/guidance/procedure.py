"""The paper's guidance procedure for one episode, in pure JAX (vmapped by callers).

Approach and search (paper §4, §5.1, §7) are exact kinematics; the grasp
sequence (§5.2, §6) is a fixed schedule of *slots*, one robot move each, whose
physics is stepped by a plant (MJX or the C engine) between the controller's
decisions. The controller only uses what the laboratory's sensors report:
pose estimates from the camera model, the cross-fire bits and the wrist
force-torque reading. The truth (true tool pose, receptacle positions) is used
only by the sensor model, the plant and the outcome bookkeeping.

All poses are in the install frame (the strut's nominal goal tool frame).
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asal_batch import constants as C
from asal_batch.sensing import camera as cam_model
from asal_batch import sensing as noise_model
from asal_batch.truss.geometry import aim_pitch

IN = C.INCH
H = C.END_EFFECTOR_LENGTH / 2
SIDE_SIGN = jnp.array([1.0, -1.0])  # left end at +Y, right end at -Y
#: Camera mounting in the tool frame (nominal): position and OpenCV axes.
CAM_POS = np.array([[-C.CAMERA_SETBACK_IN * IN, s * C.CAMERA_Y, C.CAMERA_HEIGHT_IN * IN] for s in (1.0, -1.0)])
CAM_ROT = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns: right=-Y, down=-Z, fwd=+X
#: Approach ticks available (VAP, incremental steps, images at E, search) and grasp slots.
APPROACH_TICKS = 48
GRASP_SLOTS = 9
#: Range closed per image in the tracking approach [in]. choice: images at video
#: rate while the robot moves; 0.5 in keeps the tick budget.
TRACKING_STEP_IN = 0.5
#: Gain of the force-torque roll relief (paper §5.2 gives no number): the wrist rolls
#: about the free end by this fraction of the twist q = -tau / k the sensor reports.
#: 0.5 unloads a captured end held by a stiff pivot: rolling about the free end moves
#: the wrist centre by half of what it moves the captured end (and a softer pivot
#: would want a little more).
RELIEF_GAIN = 0.5
#: The greater sequence's halfway relief (§5.2: "relieve loads induced by the
#: translation") relieves the twist of the whole translation: the pull's second half
#: twists the end-effector as much again, so the measured twist is doubled. choice,
#: from a check on installs 8-76 (16 episodes each): relieving only the measured
#: twist left a 0.3 to 0.59 in Z bias at the fixed receptacle when its fingers
#: closed; the anticipating relief leaves 0.05 in; no relief misses Z (fig. 19).
RELIEF_AHEAD_FACTOR = 2.0
#: Error of the operator's graphic overlay on the digitised image, per axis [in]. choice.
OPERATOR_OVERLAY_SIGMA_IN = 0.05


class Failure(enum.IntEnum):
    """Why an episode failed (0: it did not)."""

    NONE = 0
    TARGET_NOT_FOUND = 1
    WRONG_TARGET = 2
    CAPTURE_MISS_X = 3
    CAPTURE_MISS_Y = 4
    CAPTURE_MISS_Z = 5
    JOINT_MISALIGNMENT = 6
    COLLISION = 7
    ABORTED_BY_OPERATOR = 8
    STEP_LIMIT = 9


FAILURE_MESSAGES = {
    Failure.NONE: "installed",
    Failure.TARGET_NOT_FOUND: "target not found from the VAP, by the search or by the operator",
    Failure.WRONG_TARGET: "guided onto the target on the far side of the node",
    Failure.CAPTURE_MISS_X: "receptacle outside the X capture zone when the fingers closed",
    Failure.CAPTURE_MISS_Y: "receptacle outside the Y (vee-groove) capture zone when the fingers closed",
    Failure.CAPTURE_MISS_Z: "receptacle outside the Z capture zone when the fingers closed",
    Failure.JOINT_MISALIGNMENT: "strut and receptacle axes beyond the 2 deg joint mating tolerance",
    Failure.COLLISION: "end-effector struck a pre-installed strut",
    Failure.ABORTED_BY_OPERATOR: "operator aborted the installation",
    Failure.STEP_LIMIT: "procedure did not finish within its step limit",
}


# ----------------------------------------------------------------------------- math
def rotvec(w):
    """Rotation matrix of a rotation vector (Rodrigues)."""
    th = jnp.sqrt(jnp.sum(w * w) + 1e-30)
    k = w / th
    kx = jnp.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return jnp.eye(3) + jnp.sin(th) * kx + (1 - jnp.cos(th)) * (kx @ kx)


def rot_x(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(a):
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pitch_up(a):
    """Tool pitch raising the camera axis by ``a`` (see geometry.pitch_matrix)."""
    c, s = jnp.cos(a), jnp.sin(a)
    return jnp.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def aim(range_m):
    """Camera-aiming pitch [rad] at a tool range [m] (smooth fit of geometry.aim_pitch)."""
    # aim_pitch is a fixed-point solve in numpy; tabulate it for JAX.
    return jnp.interp(range_m, _AIM_R, _AIM_P)


_AIM_R = np.linspace(2.0, 20.0, 200) * IN
_AIM_P = np.array([aim_pitch(r / IN) for r in _AIM_R])


def robot_true_pose(params, p_cmd, r_cmd, key, move_sigma):
    """Where the robot really puts the tool for a commanded pose.

    The absolute positioning error is a rigid error of the robot's frame (bias per
    episode) plus fresh repeatability noise each move.
    """
    rb = rotvec(params.robot_bias[3:])
    p = rb @ p_cmd + params.robot_bias[:3] + move_sigma * jax.random.normal(key, (3,))
    return p, rb @ r_cmd


def camera_true(params, p_tool, r_tool, side):
    """True camera pose: the tool pose times the nominal mount times its error."""
    mount = params.cam_mount[side]
    pos = p_tool + r_tool @ (jnp.asarray(CAM_POS)[side] + mount[:3])
    rot = r_tool @ rotvec(mount[3:]) @ CAM_ROT
    return pos, rot


def segment_distance(p1, q1, p2, q2):
    """Shortest distance between segments p1-q1 and p2-q2."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, f = d1 @ d1, d2 @ d2, d2 @ r
    c, b = d1 @ r, d1 @ d2
    den = a * e - b * b + 1e-12
    s = jnp.clip((b * f - c * e) / den, 0.0, 1.0)
    t = jnp.clip((b * s + f) / (e + 1e-12), 0.0, 1.0)
    s = jnp.clip((b * t - c) / (a + 1e-12), 0.0, 1.0)
    return jnp.linalg.norm((p1 + s * d1) - (p2 + t * d2))


#: End-effector collision proxies in the tool frame: capsules (start, end) with radii.
#: The main beam (a 3 x 2 in box, mjcf/end_effector.xml) is two capsules of its half
#: height side by side, which hugs the box within its rounded edges; each camera
#: housing (3 x 2 x 1 in) is one capsule along X.
_BEAM_X, _BEAM_Y, _BEAM_HZ = -0.060325, 0.8826 - 0.0254, 0.0254
_CAM_Z = C.CAMERA_HEIGHT_IN * IN
EE_PROXIES = np.array([
    [[_BEAM_X - 0.0127, -_BEAM_Y, 0.0], [_BEAM_X - 0.0127, _BEAM_Y, 0.0]],
    [[_BEAM_X + 0.0127, -_BEAM_Y, 0.0], [_BEAM_X + 0.0127, _BEAM_Y, 0.0]],
    [[-0.0508, C.CAMERA_Y, _CAM_Z], [-0.0254, C.CAMERA_Y, _CAM_Z]],
    [[-0.0508, -C.CAMERA_Y, _CAM_Z], [-0.0254, -C.CAMERA_Y, _CAM_Z]],
])
EE_PROXY_RADIUS = np.array([_BEAM_HZ, _BEAM_HZ, 0.0127, 0.0127])
STRUT_RADIUS = 0.5 * IN


def collides(p_tool, r_tool, obstacles, obstacle_ok):
    """Whether the end-effector's proxies touch any pre-installed strut."""
    ends = jnp.einsum("ij,kej->kei", r_tool, EE_PROXIES) + p_tool  # (n_proxies, 2, 3)

    def one(ob):
        return jax.vmap(lambda e: segment_distance(e[0], e[1], ob[0], ob[1]))(ends)

    dist = jax.vmap(one)(obstacles)  # (n_obs, n_proxies)
    hit = dist < (EE_PROXY_RADIUS + STRUT_RADIUS)[None]
    return jnp.any(hit & obstacle_ok[:, None])


# ----------------------------------------------------------------------------- approach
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
    failure: jnp.ndarray
    tick: jnp.ndarray
    approach_steps: jnp.ndarray
    search_steps: jnp.ndarray
    n_confirm: jnp.ndarray
    n_manual_id: jnp.ndarray
    robot_time: jnp.ndarray
    needed_search: jnp.ndarray
    n_images: jnp.ndarray
    n_within: jnp.ndarray  # (3,) estimates within +/-0.25 in per tool axis
    n_angle_bad: jnp.ndarray  # angle estimates more than 5 deg off
    id_fail_near: jnp.ndarray  # in view but not identified, range < 8 in
    id_fail_far: jnp.ndarray  # ... range >= 8 in
    n_in_view: jnp.ndarray
    collided: jnp.ndarray


def search_step(cfg, k):
    """(roll, yaw) [rad] of search step ``k`` and the number of steps (paper §7):
    roll +1..+3, then -1..-3 deg at yaw 0; yaw outward one step and repeat, until
    the yaw limit. Computed from traced limits, so sweeping them does not recompile."""
    n_roll = jnp.maximum(jnp.floor(cfg.search_roll_limit_deg / cfg.search_roll_step_deg + 1e-6), 1.0)
    n_yaw = jnp.floor(cfg.search_yaw_limit_deg / cfg.search_yaw_step_deg + 1e-6) + 1.0
    per_level = 2.0 * n_roll
    kf = k.astype(jnp.float32)
    level = jnp.floor(kf / per_level)
    idx = kf - level * per_level
    sign = jnp.where(idx < n_roll, 1.0, -1.0)
    roll = (jnp.mod(idx, n_roll) + 1.0) * cfg.search_roll_step_deg * sign
    yaw = level * cfg.search_yaw_step_deg
    return jnp.radians(roll), jnp.radians(yaw), (n_yaw * per_level).astype(jnp.int32)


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
                                         mask_shift=mask)
    sel = noise_model.choose_target(obs, cands, pattern_ok, p_true)
    own = jax.tree.map(lambda x: x[0], obs)
    return sel, own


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
    step = jnp.where(cfg.tracking, TRACKING_STEP_IN, cfg.approach_step_in) * IN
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
        failure=z, tick=z, approach_steps=z, search_steps=z, n_confirm=z, n_manual_id=z, robot_time=f0,
        needed_search=jnp.zeros((), bool), n_images=z, n_within=jnp.zeros(3, jnp.int32), n_angle_bad=z,
        id_fail_near=z, id_fail_far=z, n_in_view=z, collided=jnp.zeros((), bool))


def approach_keys(params):
    """The PRNG keys of the approach ticks, (APPROACH_TICKS, 2)."""
    return jax.random.split(jax.random.fold_in(params.key, 11), APPROACH_TICKS)


def approach_active(st: ApproachState):
    """Whether the approach still takes images (not at pose E, not failed)."""
    return st.mode <= 1


def tick_pose(cfg, params, st: ApproachState, key) -> TickPose:
    """The commanded pose of this tick, where the robot really puts the tool, the lights."""
    k_move, k_img, k_op = jax.random.split(key, 3)
    r_cmd = st.r_base @ pitch_up(aim(st.range_m))
    p_true, r_true = robot_true_pose(params, st.p_cmd, r_cmd, k_move, cfg.robot_move_sigma)
    # The VAP is reached by the planned gross motion, with its own arrival error.
    at_vap = st.tick == 0
    p_true = p_true + jnp.where(at_vap, params.vap_error[:3], 0.0)
    r_true = jnp.where(at_vap, rotvec(params.vap_error[3:]) @ r_true, r_true)
    intensity = jnp.where(cfg.variable_lighting, noise_model.variable_intensity(st.range_m),
                          cfg.fixed_intensity) * params.intensity_scale
    return TickPose(r_cmd=r_cmd, p_true=p_true, r_true=r_true, at_vap=at_vap, intensity=intensity,
                    k_img=k_img, k_op=k_op)


def noise_sense(cfg, consts: ApproachConsts, params, row, pose: TickPose):
    """Both cameras' images through the statistical camera model (the batch sensor).

    Returns:
        ``(selections, own_observations)``, each with a leading side axis of 2:
        what identification chose, and the observation of the own target.
    """
    return jax.vmap(lambda s, k: _image_side(cfg, consts.blurred, consts.intr, params, row, k, pose.p_true,
                                             pose.r_true, s, pose.intensity))(
        jnp.arange(2), jax.random.split(pose.k_img, 2))


def tick_decide(cfg, consts: ApproachConsts, params, row, st: ApproachState, pose: TickPose, sels, owns):
    """The controller's step after one image pair: estimates, operator, search, next move.

    Reads only what the sensors report (``sels``: identification and the pose
    estimate of the chosen target; the truth in ``owns`` feeds the statistics
    columns, the operator's overlay and the collision bookkeeping).

    Returns:
        The next :class:`ApproachState`.
    """
    _, n_search, step, image_time, e_range, depth, offset_gt, _, two = consts
    r_cmd, p_true, r_true, at_vap, _, _, k_op = pose
    active = st.mode <= 1
    searching = st.mode == 1
    look = row.has_rec & active & jnp.where(searching, jnp.arange(2) == st.search_side, True)
    found = sels.found & look
    # Estimates: camera frame -> tool frame (nominal mount) -> install frame (commanded pose).
    tool = jnp.einsum("ij,sj->si", jnp.asarray(CAM_ROT), sels.obs.position) + jnp.asarray(CAM_POS)
    tgt_est = st.p_cmd + tool @ r_cmd.T
    groove_est = tgt_est + offset_gt
    wrong_now = sels.index == 1
    est = jnp.where(found[:, None], groove_est, st.est)
    have = st.have | found
    wrong = jnp.where(found, wrong_now, st.wrong)
    # Statistics of the estimator (own target, whenever it was detected).
    own_ok = owns.detected & look
    err_tool = (owns.position - owns.true_position) @ CAM_ROT.T  # camera -> tool axes
    within = (jnp.abs(err_tool) <= 0.25 * IN) & own_ok[:, None]
    ang_bad = (jnp.abs(jnp.degrees(noise_model.wrap_angle(owns.angles - owns.true_angles))) > 5.0)[:, 1:].any(-1) & own_ok
    rng = jnp.linalg.norm(owns.true_position, axis=-1)
    miss = owns.in_view & ~owns.detected & look
    st = st._replace(
        n_images=st.n_images + jnp.sum(own_ok), n_within=st.n_within + jnp.sum(within, axis=0),
        n_angle_bad=st.n_angle_bad + jnp.sum(ang_bad), n_in_view=st.n_in_view + jnp.sum(owns.in_view & look),
        id_fail_near=st.id_fail_near + jnp.sum(miss & (rng < 8 * IN)),
        id_fail_far=st.id_fail_far + jnp.sum(miss & (rng >= 8 * IN)))
    n_have = jnp.sum(have & row.has_rec)
    n_expected = jnp.sum(row.has_rec)
    # --- operator at the VAP: one of two expected targets located (paper §7) ------
    confirm = at_vap & two & (n_have == 1)
    caught = confirm & jnp.any(wrong & have) & (params.operator_u[0] < cfg.operator_confirm_catch)
    # A caught wrong target is dropped; the operator's overlay re-identifies it below.
    have = jnp.where(caught, have & ~wrong, have)
    # --- nothing located: remote manual mode, operator overlay on the image (§6) ----
    none = active & (n_have == 0) & ~searching
    overlay_ok = owns.in_view & row.has_rec
    # At pose E the targets are processed a final time and stored (paper §5.1): a
    # target not identified in that image is placed by the operator's overlay.
    at_e = active & ~searching & (st.range_m <= e_range + 1e-6)
    stale = at_e & row.has_rec & ~found
    manual = none | caught | stale
    # The overlay is placed on the camera image: a measurement in the camera frame
    # like the pose estimator's, converted the same way (paper §6).
    op_cam = owns.true_position + OPERATOR_OVERLAY_SIGMA_IN * IN * jax.random.normal(k_op, (2, 3))
    op_tool = jnp.einsum("ij,sj->si", jnp.asarray(CAM_ROT), op_cam) + jnp.asarray(CAM_POS)
    manual_est = st.p_cmd + op_tool @ r_cmd.T + offset_gt
    placed = (manual & overlay_ok & (row.has_rec & (~found | caught)))
    est = jnp.where(placed[:, None], manual_est, est)
    have = jnp.where(stale, placed, have)
    have = jnp.where(manual & ~stale, have | overlay_ok, have)
    wrong = jnp.where(placed, False, wrong)
    n_have = jnp.sum(have & row.has_rec)
    fail_nf = (jnp.any(manual) & (n_have == 0)) | jnp.any(stale & ~placed)
    # --- search for a missing second target (paper §7) ----------------------------
    start_search = active & ~searching & two & (n_have == 1)
    missing = jnp.argmin(have.astype(jnp.int32))
    search_done = searching & have[st.search_side]
    search_out = searching & ~have[st.search_side] & (st.search_k >= n_search)
    # --- alignment (paper §4) -----------------------------------------------------------
    g = est
    d = g[0] - g[1]
    sep = jnp.linalg.norm(d) + 1e-9
    d_tool = st.r_base.T @ d
    yaw = jnp.arctan2(-d_tool[0], sep)
    roll = jnp.arctan2(d_tool[2], sep)
    both = have[0] & have[1]
    r_goal = jnp.where(both, st.r_base @ rot_z(yaw) @ rot_x(roll), st.r_base)
    s_one = jnp.argmax(have.astype(jnp.int32))
    centre_one = g[s_one] - SIDE_SIGN[s_one] * H * st.r_base[:, 1]
    centre = jnp.where(both, 0.5 * (g[0] + g[1]), centre_one)
    # --- moves ---------------------------------------------------------------------------
    reached = active & ~searching & (st.range_m <= e_range + 1e-6) & (n_have == n_expected) & ~fail_nf
    reached = reached | (active & ~searching & ~two & (st.range_m <= e_range + 1e-6) & (n_have >= 1))
    advance = active & ~reached & ~fail_nf & ~start_search & ~searching
    advance = advance | search_done
    r_next = jnp.maximum(e_range, st.range_m - step)
    p_adv = centre - r_next * r_goal[:, 0] - depth * r_goal[:, 2]
    # Search pose k: roll (about X) and yaw outward (about Z) about the located end.
    k = jnp.minimum(st.search_k, n_search - 1)
    s_loc = 1 - st.search_side
    roll_k, yaw_k, _ = search_step(cfg, k)
    yaw_k = yaw_k * SIDE_SIGN[st.search_side]
    end_loc = st.p_cmd + st.r_base[:, 1] * SIDE_SIGN[s_loc] * H
    rs = st.r_base @ rot_z(yaw_k) @ rot_x(roll_k)
    p_search = end_loc + rs @ (-SIDE_SIGN[s_loc] * H * jnp.array([0.0, 1.0, 0.0]))
    # The search starts with the located end over its target: centre from that one target.
    search_base_p = centre_one - st.range_m * st.r_base[:, 0] - depth * st.r_base[:, 2]
    p_cmd = jnp.where(advance, p_adv, st.p_cmd)
    r_base = jnp.where(advance, r_goal, st.r_base)
    range_m = jnp.where(advance, r_next, st.range_m)
    p_cmd = jnp.where(start_search, search_base_p, p_cmd)
    p_cmd = jnp.where(searching & ~search_done, p_search, p_cmd)
    r_base = jnp.where(searching & ~search_done, rs, r_base)
    mode = st.mode
    mode = jnp.where(start_search, 1, mode)
    mode = jnp.where(search_done, 0, mode)
    mode = jnp.where(reached, 2, mode)
    mode = jnp.where(fail_nf | search_out, 3, mode)
    failure = jnp.where(fail_nf | search_out, int(Failure.TARGET_NOT_FOUND), st.failure)
    moved = advance | start_search | (searching & ~search_done)
    dist = jnp.linalg.norm(p_cmd - st.p_cmd)
    hit = collides(p_true, r_true, row.obstacles, row.obstacle_ok) & active
    robot_time = st.robot_time + jnp.where(active, image_time, 0.0) + jnp.where(moved, dist / cfg.speed, 0.0) \
        + cfg.operator_time * (confirm.astype(jnp.float32) + jnp.any(placed).astype(jnp.float32))
    return st._replace(
        p_cmd=p_cmd, r_base=r_base, range_m=range_m, mode=mode, est=est, have=have, wrong=wrong,
        search_side=jnp.where(start_search, missing, st.search_side),
        search_k=jnp.where(searching, st.search_k + 1, jnp.where(start_search, 0, st.search_k)),
        failure=failure, tick=st.tick + 1,
        approach_steps=st.approach_steps + advance.astype(jnp.int32),
        search_steps=st.search_steps + (searching & ~search_done).astype(jnp.int32),
        n_confirm=st.n_confirm + confirm.astype(jnp.int32),
        n_manual_id=st.n_manual_id + jnp.sum(placed).astype(jnp.int32),
        robot_time=robot_time, needed_search=st.needed_search | start_search,
        collided=st.collided | hit)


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
        pose = tick_pose(cfg, params, st, key)
        sels, owns = noise_sense(cfg, consts, params, row, pose)
        return tick_decide(cfg, consts, params, row, st, pose, sels, owns), None

    st, _ = jax.lax.scan(tick, approach_init(cfg, row), approach_keys(params))
    return approach_finish(st)


def approach_finish(st: ApproachState) -> ApproachState:
    """An approach still under way when the ticks ran out failed on the step limit."""
    failure = jnp.where((st.mode <= 1) & (st.failure == 0), int(Failure.STEP_LIMIT), st.failure)
    return st._replace(failure=failure)


# ----------------------------------------------------------------------------- grasp
#: Slot actions.
NONE, CLOSE_L, CLOSE_R, CLOSE_BOTH, RELIEVE, RELIEVE_AHEAD = 0, 1, 2, 3, 4, 5


def grasp_plan(cfg, row, ap: ApproachState):
    """Commanded poses (slots, 3) and (slots, 3, 3) and actions of the grasp sequence.

    Built from the stored estimates only (paper §5.2: the targets are no longer
    visible). Poses exclude the force-torque roll relief, added per slot.
    """
    Rg = ap.r_base  # pitch removed
    X, Y, Z = Rg[:, 0], Rg[:, 1], Rg[:, 2]
    e, d = C.POSE_E_RANGE_IN * IN, C.APPROACH_DEPTH_IN * IN
    g = ap.est
    scen = row.scenario
    m = jnp.where(row.movable >= 0, row.movable, 0)
    f = 1 - m
    sm, sf = SIDE_SIGN[m], SIDE_SIGN[f]
    mid = 0.5 * (g[0] + g[1])
    s_one = jnp.where(row.has_rec[0], 0, 1)
    c_single = g[s_one] - SIDE_SIGN[s_one] * H * Y
    c_final = g[f] - sf * H * Y
    c_m = g[m] - sm * H * Y
    eye = Rg

    def pose(p, R=None):
        return p, (eye if R is None else R)

    def stack(items):
        items = items + [items[-1]] * (GRASP_SLOTS - len(items))
        ps = jnp.stack([p for (p, _), _ in items])
        rs = jnp.stack([r for (_, r), _ in items])
        acts = jnp.array([a for _, a in items])
        return ps, rs, acts

    c_dir = jnp.where(scen == 0, c_single, mid)
    close_dir = jnp.where(scen == 0, jnp.where(s_one == 0, CLOSE_L, CLOSE_R), CLOSE_BOTH)
    direct = stack([(pose(c_dir - e * X - d * Z), NONE), (pose(c_dir - e * X), NONE), (pose(c_dir), -1),
                    (pose(c_dir), RELIEVE)])
    direct = (direct[0], direct[1], direct[2].at[2].set(close_dir))
    close_m = jnp.where(m == 0, CLOSE_L, CLOSE_R)
    close_f = jnp.where(f == 0, CLOSE_L, CLOSE_R)
    greater = stack([(pose(mid - e * X - d * Z), NONE), (pose(c_m - e * X - d * Z), NONE), (pose(c_m - e * X), NONE),
                     (pose(c_m), -1), (pose(c_m), RELIEVE), (pose(0.5 * (c_m + c_final)), RELIEVE_AHEAD),
                     (pose(c_final), -2), (pose(c_final), RELIEVE)])
    greater = (greater[0], greater[1], greater[2].at[3].set(close_m).at[6].set(close_f))
    # Separation less (fig. 22): seven maneuvers.
    th = sm * jnp.arcsin(d / (2 * H))  # roll about the fixed end lifts the movable end into the plane
    be = -sm * jnp.arcsin(e / (2 * H))  # yaw about the fixed end brings the movable fingers forward
    R2 = Rg @ rot_x(th)
    R3 = Rg @ rot_z(be) @ rot_x(th)
    R6 = Rg @ rot_z(be)
    g_m_final = g[f] + sm * 2 * H * Y
    local_m = jnp.array([0.0, 1.0, 0.0]) * sm * H
    less = stack([(pose(mid - e * X - d * Z), NONE), (pose(c_m - e * X - d * Z), NONE),
                  (pose(g[m] - e * X - R2 @ local_m, R2), NONE), (pose(g[m] - R3 @ local_m, R3), -1),
                  (pose(g[m] - R3 @ local_m, R3), RELIEVE), (pose(g_m_final - R3 @ local_m, R3), RELIEVE),
                  (pose(g_m_final - R6 @ local_m, R6), NONE), (pose(c_final), -2), (pose(c_final), RELIEVE)])
    less = (less[0], less[1], less[2].at[3].set(close_m).at[7].set(close_f))
    plans = [direct, direct, greater, less]
    out = jax.tree.map(lambda *xs: jnp.stack(xs), *plans)
    return jax.tree.map(lambda x: x[scen], out)


class GraspState(NamedTuple):
    """Controller and bookkeeping state of the grasp sequence."""

    slot: jnp.ndarray
    roll_offset: jnp.ndarray
    captured: jnp.ndarray  # (2,)
    done: jnp.ndarray
    failure: jnp.ndarray
    capture_err: jnp.ndarray  # (2, 3) [m] at each finger close
    n_assist: jnp.ndarray
    n_abort: jnp.ndarray
    peak_torque: jnp.ndarray
    robot_time: jnp.ndarray
    collided: jnp.ndarray
    misalign_deg: jnp.ndarray  # (2,) strut-to-receptacle axis angle after the last move


def grasp_init(ap: ApproachState) -> GraspState:
    """Grasp state after an approach (failed approaches are already done)."""
    return GraspState(slot=jnp.zeros((), jnp.int32), roll_offset=jnp.zeros(()), captured=jnp.zeros(2, bool),
                      done=ap.mode != 2, failure=ap.failure, capture_err=jnp.zeros((2, 3)),
                      n_assist=jnp.zeros((), jnp.int32), n_abort=jnp.zeros((), jnp.int32),
                      peak_torque=jnp.zeros(()), robot_time=jnp.zeros(()), collided=jnp.zeros((), bool),
                      misalign_deg=jnp.zeros(2))


def grasp_command(cfg, plan, gs: GraspState, row):
    """The commanded pose of the current slot, with the accumulated roll relief.

    The relief rolls the wrist about the end that is still free (the fixed
    receptacle's end): the captured end stays where the movable receptacle's arc
    holds it, and the free end comes back level with its stored target.
    """
    ps, rs, _ = plan
    k = jnp.minimum(gs.slot, GRASP_SLOTS - 1)
    free = 1 - jnp.maximum(row.movable, 0)
    end_local = SIDE_SIGN[free] * H * jnp.array([0.0, 1.0, 0.0])
    end = ps[k] + rs[k] @ end_local
    r = rs[k] @ rot_x(gs.roll_offset)
    return end - r @ end_local, r


def grasp_after_move(cfg, params, plan, row, gs: GraspState, sense, key):
    """Decide after the slot's move, from what the sensors report.

    Args:
        cfg: Static configuration.
        params: Episode parameters (operator draws).
        plan: From :func:`grasp_plan`.
        row: Install-table row.
        gs: Grasp state.
        sense: Dict from the plant after the move: ``rel`` (2, 3) true groove minus
            finger centre in the end-effector frame (for the cross-fire bits and
            the outcome), ``torque`` (3,) wrist torque in the sensor frame,
            ``clocking`` (2,) [rad] rotation of each receptacle about the strut axis
            against the end-effector (the joint-mating error), ``collided`` and
            ``move_time``.
        key: PRNG key.

    Returns:
        ``(grasp_state, activate)`` where ``activate`` (2,) switches on capture.
    """
    _, _, acts = plan
    k = jnp.minimum(gs.slot, GRASP_SLOTS - 1)
    act = jnp.where(gs.done, NONE, acts[k])
    rel = sense["rel"]
    margins = jnp.array([cfg.capture_margin_x_in, cfg.capture_margin_y_in, cfg.capture_margin_z_in]) * IN
    # Cross-fire beam (fig. 9): blocked by the receptacle body between the jaws.
    beam = (jnp.abs(rel[:, 0]) <= 0.5 * C.RECEPTACLE_OUTER_DIAMETER_IN * IN) & \
           (jnp.abs(rel[:, 2]) <= 0.5 * C.FINGER_TIP_CLEARANCE_IN * IN) & (jnp.abs(rel[:, 1]) <= 1.0 * IN)
    closing = jnp.array([(act == CLOSE_L) | (act == CLOSE_BOTH), (act == CLOSE_R) | (act == CLOSE_BOTH)])
    closing = closing & row.has_rec & ~gs.captured
    absent = closing & ~beam
    assist_ok = params.operator_u[1 + jnp.minimum(gs.slot, 4)] < cfg.operator_assist_success
    # Manual assistance (paper §6): the operator repositions the fingers onto the receptacle.
    assisted = absent & assist_ok
    rel_eff = jnp.where(assisted[:, None], 0.0, rel)
    inside = jnp.all(jnp.abs(rel_eff) <= margins, axis=-1)
    capture = closing & ~(absent & ~assist_ok) & inside
    missed = closing & ~(absent & ~assist_ok) & ~inside
    abort = jnp.any(absent & ~assist_ok)
    excess = jnp.abs(rel_eff) / margins
    miss_axis = jnp.argmax(jnp.where(missed[:, None], excess, -1.0).max(axis=0))
    failure = gs.failure
    failure = jnp.where(jnp.any(missed) & (failure == 0), int(Failure.CAPTURE_MISS_X) + miss_axis, failure)
    failure = jnp.where(abort & (failure == 0), int(Failure.ABORTED_BY_OPERATOR), failure)
    capture_err = jnp.where(closing[:, None], rel, gs.capture_err)
    # Roll relief with the wrist force-torque reading (paper §5.2).
    # The torque about X says how far the end-effector is twisted on the wrist
    # (q = -tau / k, with the controller's nominal roll stiffness); the wrist is rolled
    # about the free end by RELIEF_GAIN x q (twice that when relieving ahead).
    one_held = jnp.sum(gs.captured & row.has_rec) == 1
    relieve = ((act == RELIEVE) | (act == RELIEVE_AHEAD)) & cfg.relieve_roll & one_held
    twist = -sense["torque"][0] / cfg.ee_roll_stiffness
    gain = RELIEF_GAIN * jnp.where(act == RELIEVE_AHEAD, RELIEF_AHEAD_FACTOR, 1.0)
    roll_offset = gs.roll_offset + jnp.where(relieve, gain * twist, 0.0)
    captured = gs.captured | capture
    last = gs.slot >= GRASP_SLOTS - 1
    all_captured = jnp.all(captured | ~row.has_rec)
    # Joint mating check once every receptacle is held (paper §4: 2 deg about the strut axis).
    mis = jnp.degrees(sense["clocking"])
    mis_bad = jnp.any((mis > cfg.joint_tolerance_deg) & row.has_rec) & all_captured & last
    failure = jnp.where(mis_bad & (failure == 0), int(Failure.JOINT_MISALIGNMENT), failure)
    failure = jnp.where(last & ~all_captured & (failure == 0), int(Failure.STEP_LIMIT), failure)
    failure = jnp.where(sense["collided"] & (failure == 0), int(Failure.COLLISION), failure)
    done = gs.done | last | (failure != 0)
    step_time = jnp.where(gs.done, 0.0, sense["move_time"] + cfg.finger_time * jnp.any(closing)
                          + cfg.relieve_time * relieve + cfg.operator_time * jnp.any(absent))
    return gs._replace(
        slot=gs.slot + 1, roll_offset=roll_offset, captured=captured, done=done, failure=failure,
        capture_err=capture_err, n_assist=gs.n_assist + jnp.sum(assisted), n_abort=gs.n_abort + abort,
        peak_torque=jnp.maximum(gs.peak_torque, jnp.where(gs.done, 0.0, jnp.abs(sense["torque"][0]))),
        robot_time=gs.robot_time + step_time, collided=gs.collided | sense["collided"],
        misalign_deg=jnp.where(row.has_rec, mis, 0.0)), capture
