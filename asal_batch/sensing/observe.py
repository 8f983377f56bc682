"""The statistical camera model of the ASAL pose estimator: one image of one target.

One call of :func:`observe` stands for one camera image of one target: it
decides whether the pose estimator would report the target (field of view,
lighting, saturation) and, if so, what it would report, drawn from a
distribution whose shape follows the paper and a camera's physics:

* Field of view (§3, §8): the whole dot pattern must project inside the image,
  with a margin, and face the camera within a maximum viewing angle
  (:func:`visibility`).
* Lighting (§6, §7): under-lit targets are missed, over-lit ones bleed
  (:mod:`asal_batch.sensing.exposure`); a failed lamp of the housing takes
  its light away (``lamps``).
* Translation (§3): very good, within +/-0.25 in on all axes at the VAP. The
  estimate is truth + fabrication bias (§3, §7: dot-location errors, a shifted
  mask) + shadow bias (§3: off-axis lighting shifts the dot centroids) + noise
  that grows with range, drawn by the target-level model
  (:mod:`asal_batch.sensing.target_level`, with the fabrication shape terms of
  :mod:`asal_batch.sensing.fabrication` when given ``fab_shape``), or solved
  from the fabricated dots by the dot-level model
  (:mod:`asal_batch.sensing.dot_model`) when ``params.dot_model`` = 1.
* Angles (§3, figs. 13-15): "far beyond expected bounds ... almost random". A
  planar target seen nearly face-on has a two-fold pose ambiguity (the normal
  mirrored about the line of sight); the model picks the wrong branch with a
  probability and adds large noise.
* Identification (§7): :func:`select_target` picks, among the detected
  candidates that pass pattern identification, the one whose true centre is
  closest to the end-effector midpoint (the paper's database rule), and so
  reproduces the wrong-target hazard when only the opposite-side target shows.

Every parameter lives in :class:`~asal_batch.sensing.params.NoiseModelParams`.
Everything is pure JAX, written for one image, jit- and vmap-safe (no Python
branching on traced values); keys are split with names inside.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from asal_batch.sensing.camera import CameraIntrinsics, project, vector_to_camera, world_to_camera
from asal_batch.sensing.dot_model import dot_level_position
from asal_batch.sensing.exposure import detection_probabilities, exposure_terms, log_image_scale
from asal_batch.sensing.numerics import float_tiny
from asal_batch.sensing.params import NoiseModelParams
from asal_batch.sensing.target import (
    DOT_RADIUS,
    DOT_UV,
    TargetView,
    pattern_points,
    target_angles,
    wrap_angle,
)
from asal_batch.sensing.target_level import apparent_extent, apply_fabrication_shape, target_level_position


# ---------------------------------------------------------------------------
# Outputs
# ---------------------------------------------------------------------------
class ImageObservation(NamedTuple):
    """What the pose estimator reports for one target in one image.

    ``position`` and ``angles`` are always finite but mean something only where
    ``detected``; the consumer gates on it (as the ``vision`` sensor's consumer
    would on "no pose"). The ``true_*`` fields and probabilities are for
    analysis and likelihood fitting; a controller must not read them.

    Attributes:
        in_view: Target in front of the camera, facing it within the maximum
            viewing angle, every dot inside the image with the margin.
        exposure: Exposure of the target image (1.0 = the VAP at fixed light).
        lit: Drawn: bright enough to threshold (probability ``p_lit``).
        bled: Drawn: saturated, dots bled together (probability ``p_bleed``).
        detected: ``in_view & lit & ~bled``.
        position: Estimated target centre in the camera frame (3,) [m].
        angles: Estimated (roll, pitch, yaw) of the target (3,) [rad], see
            :func:`target_angles`.
        p_lit: Probability of ``lit``.
        p_bleed: Probability of ``bled``.
        true_position: True target centre in the camera frame (3,) [m].
        true_angles: True (roll, pitch, yaw) (3,) [rad].
        position_sigma: Model std of the translation noise along camera
            (x, y, z) (3,) [m], biases and outliers excluded.
    """

    in_view: jnp.ndarray
    exposure: jnp.ndarray
    lit: jnp.ndarray
    bled: jnp.ndarray
    detected: jnp.ndarray
    position: jnp.ndarray
    angles: jnp.ndarray
    p_lit: jnp.ndarray
    p_bleed: jnp.ndarray
    true_position: jnp.ndarray
    true_angles: jnp.ndarray
    position_sigma: jnp.ndarray


class Selection(NamedTuple):
    """Outcome of target identification in one image (paper §7).

    Attributes:
        found: At least one candidate was detected and passed identification.
        index: Chosen candidate (int32), -1 if none.
        n_found: Number of candidates detected AND passing identification
            (the targets the system "located"), int32.
        n_detected: Number of candidates detected at all, int32.
        obs: Observation of the chosen candidate (of candidate 0 with
            ``detected`` False when none was found).
    """

    found: jnp.ndarray
    index: jnp.ndarray
    n_found: jnp.ndarray
    n_detected: jnp.ndarray
    obs: ImageObservation


# ---------------------------------------------------------------------------
# Field of view
# ---------------------------------------------------------------------------
def visibility(params: NoiseModelParams, centre_c, u_c, v_c, n_c, intr: CameraIntrinsics):
    """Whether a target is in view: in front, facing, all dots inside the image.

    Args:
        params: Model parameters.
        centre_c: Target centre in the camera frame (3,) [m].
        u_c: Target u axis in the camera frame (3,).
        v_c: Target v axis in the camera frame (3,).
        n_c: Target normal in the camera frame (3,).
        intr: Camera intrinsics.

    Returns:
        ``(in_view, cos_view)``: bool, and the cosine of the angle between the
        normal and the direction from the target to the camera.
    """
    dots = pattern_points(centre_c, u_c, v_c, jnp.asarray(DOT_UV, dtype=centre_c.dtype))  # (n_dots, 3)
    z = dots[:, 2]
    in_front = jnp.all(z > 0.0)
    # Points behind the camera get a stand-in depth so no inf/NaN reaches the
    # comparisons (or gradients); in_front masks their result anyway.
    z_safe = jnp.where(z > 0.0, z, jnp.ones_like(z))
    px = project(dots.at[:, 2].set(z_safe), intr)
    margin = intr.f_px * DOT_RADIUS / z_safe + params.border_margin_px
    # The image spans [-0.5, W - 0.5] in pixel-centre coordinates.
    inside = (
        (px[:, 0] >= margin - 0.5)
        & (px[:, 0] <= intr.width - 0.5 - margin)
        & (px[:, 1] >= margin - 0.5)
        & (px[:, 1] <= intr.height - 0.5 - margin)
    )
    r = jnp.maximum(jnp.linalg.norm(centre_c), float_tiny(centre_c))
    cos_view = -jnp.dot(n_c, centre_c) / r
    facing = cos_view >= jnp.cos(jnp.deg2rad(params.max_view_angle_deg))
    return in_front & facing & jnp.all(inside), cos_view


# ---------------------------------------------------------------------------
# The sensor
# ---------------------------------------------------------------------------
def _target_in_camera(target: TargetView, cam_pos, cam_rot) -> TargetView:
    """The target's centre and axes expressed in the camera frame."""
    return TargetView(
        world_to_camera(target.centre, cam_pos, cam_rot),
        vector_to_camera(target.u, cam_rot),
        vector_to_camera(target.v, cam_rot),
        vector_to_camera(target.normal, cam_rot),
    )


def _lighting(params: NoiseModelParams, k_lit, k_bleed, tc: TargetView, intensity, f_px, dtype, lamps=None):
    """Exposures of the image (with the housing's working lamps) and the draws of lit and bled.

    Returns:
        ``(expo, p_lit, p_bleed, lit, bled)``; ``expo`` the :class:`~asal_batch.sensing.exposure.Exposures`.
    """
    expo = exposure_terms(params, tc.centre, tc.u, tc.v, intensity, lamps)
    # With the default exponent the size term is 0 * finite: a threshold independent of the image scale.
    p_lit, p_bleed = detection_probabilities(params, expo.lit, log_image_scale(tc.centre, f_px), expo.bleed,
                                             expo.peak)
    lit = jax.random.uniform(k_lit, dtype=dtype) < p_lit
    bled = jax.random.uniform(k_bleed, dtype=dtype) < p_bleed
    return expo, p_lit, p_bleed, lit, bled


def _shadow_bias(params: NoiseModelParams, cam_pos, tw: TargetView, shadow_scale, dtype):
    """Apparent shift of the dot centroids by the shadows of the mask, in world [m].

    The shift is ``shadow_gain * tan(incidence)`` away from the light ring
    centre (the optical centre). ``tan(inc) * unit(in-plane direction)``
    equals the in-plane part of (target - light) divided by its normal part,
    so no unit vector of a possibly zero in-plane direction is formed. The
    normal part is floored at the maximum viewing angle: beyond it the target
    is out of view anyway.
    """
    tiny = float_tiny(dtype)
    to_light = cam_pos - tw.centre
    along_n = jnp.dot(to_light, tw.normal)
    in_plane_away = -(to_light - along_n * tw.normal)
    cos_floor = jnp.cos(jnp.deg2rad(params.max_view_angle_deg))
    denom = jnp.maximum(along_n, jnp.maximum(jnp.linalg.norm(to_light) * cos_floor, tiny))
    return params.shadow_gain * shadow_scale * in_plane_away / denom


def _estimated_angles(params: NoiseModelParams, k_flip, k_angle, tc: TargetView, dtype):
    """True and estimated (roll, pitch, yaw) of the target [rad].

    The estimate takes the planar two-fold ambiguity (the normal mirrored
    about the line of sight, with probability ``flip_prob``) and noise of
    ``angle_sigma_deg``.
    """
    r = jnp.maximum(jnp.linalg.norm(tc.centre), float_tiny(dtype))
    ray = tc.centre / r
    true_angles = target_angles(tc.normal, tc.u)
    n_mirror = 2.0 * jnp.dot(tc.normal, ray) * ray - tc.normal
    flip = jax.random.uniform(k_flip, dtype=dtype) < params.flip_prob
    n_seen = jnp.where(flip, n_mirror, tc.normal)
    angle_noise = jax.random.normal(k_angle, (3,), dtype) * jnp.deg2rad(params.angle_sigma_deg)
    return true_angles, wrap_angle(target_angles(n_seen, tc.u) + angle_noise)


def _target_level_estimate(params: NoiseModelParams, key, k_pix, k_outlier, tw: TargetView, tc: TargetView,
                           cam_rot, fab_bias, shadow_w, cos_view, fab_shape, f_px, dtype):
    """The target-level position model on the biased centre.

    Returns:
        ``(position, position_sigma, fit_ok)``; ``fit_ok`` None without ``fab_shape``.
    """
    fab = jnp.zeros(3, dtype) if fab_bias is None else jnp.asarray(fab_bias, dtype)
    # Biases, in world then in camera.
    fab_w = params.fab_gain * (fab[0] * tw.u + fab[1] * tw.v + fab[2] * tw.normal)
    mean_c = tc.centre + vector_to_camera(fab_w + shadow_w, cam_rot)
    extent = apparent_extent(params, cos_view, dtype)
    position, position_sigma = target_level_position(params, k_pix, k_outlier, mean_c, extent, f_px, dtype)
    if fab_shape is None:  # static: without shape terms none of their draws are made
        return position, position_sigma, None
    return apply_fabrication_shape(params, key, position, position_sigma, fab_shape, extent, jnp.abs(mean_c[2]),
                                   f_px, dtype)


def observe(params: NoiseModelParams, key, cam_pos, cam_rot, target: TargetView, intensity, intr: CameraIntrinsics,
            fab_bias=None, shadow_scale=1.0, fab_shape=None, dot_offsets=None, mask_shift=None,
            lamps=None) -> ImageObservation:
    """Simulate the pose estimator on one image of one target.

    Args:
        params: Model parameters.
        key: PRNG key of this image.
        cam_pos: Camera optical centre in world (3,) [m].
        cam_rot: Camera rotation (3, 3), columns = OpenCV camera axes in world.
        target: The target's true pose in world (each field (3,)).
        intensity: Relative light intensity (1.0 = fixed level suiting 12 in;
            see :func:`~asal_batch.sensing.exposure.variable_intensity`).
        intr: Camera intrinsics.
        fab_bias: Effective fabrication bias of this target (dot-location
            errors, mask shift) in the target frame (u, v, normal) (3,) [m];
            zeros if None.
        shadow_scale: Multiplier of the shadow bias (1.0 = default model;
            0 switches shadows off).
        fab_shape: Fabrication shape terms ``(s, a, rho)`` of this target
            (3,) (:func:`~asal_batch.sensing.fabrication.fabrication_terms`),
            for the target-level model
            (:func:`~asal_batch.sensing.target_level.apply_fabrication_shape`):
            noise growing with ``rho``, range biases, and rejection of the
            pattern with probability ``1 - fit_probability(rho)``. None (the
            default) leaves all of it out.
        dot_offsets: Per-dot placement errors of this target (n_dots, 2) in
            (u, v) [m], for the dot-level model (``params.dot_model`` = 1, see
            :func:`~asal_batch.sensing.dot_model.dot_level_position`); None:
            that model sees a perfect target. With ``dot_model`` = 0 they are
            not used.
        mask_shift: Mask shift of this target (2,) in (u, v) [m], for the
            dot-level model; None: none.
        lamps: Output of each lamp of the camera's housing
            (``LIGHTS_PER_HOUSING``,), 1 working, 0 failed (paper §6: the
            illumination system can fail); None: all working. A failed lamp
            removes its light from the exposure
            (:func:`~asal_batch.sensing.exposure.exposure_terms`), so a dark
            housing leaves the target under-lit and unidentified.

    Returns:
        The :class:`ImageObservation`.
    """
    k_lit, k_bleed, k_pix, k_outlier, k_flip, k_angle = jax.random.split(key, 6)
    dtype = jnp.result_type(jnp.asarray(cam_pos), jnp.float32)
    cam_pos = jnp.asarray(cam_pos, dtype)
    cam_rot = jnp.asarray(cam_rot, dtype)
    tw = TargetView(*(jnp.asarray(x, dtype) for x in target))

    tc = _target_in_camera(tw, cam_pos, cam_rot)
    in_view, cos_view = visibility(params, tc.centre, tc.u, tc.v, tc.normal, intr)
    expo, p_lit, p_bleed, lit, bled = _lighting(params, k_lit, k_bleed, tc, intensity, intr.f_px, dtype, lamps)
    detected_optics = in_view & lit & ~bled
    shadow_w = _shadow_bias(params, cam_pos, tw, shadow_scale, dtype)
    position, position_sigma, fit_ok = _target_level_estimate(
        params, key, k_pix, k_outlier, tw, tc, cam_rot, fab_bias, shadow_w, cos_view, fab_shape, intr.f_px, dtype)
    detected = detected_optics if fit_ok is None else detected_optics & fit_ok

    # Dot-level model: switched by the (traced) flag, so a parameter set can
    # switch it without a new trace. A lax.cond, so that with dot_model = 0 its
    # planar-pose solve is not run at all (under a vmap over parameter sets it
    # becomes a select of both); the target-level outputs are then untouched.
    def dot_level(_):
        pos_d, sigma_d, fit_d = dot_level_position(params, key, tc.centre, tc.u, tc.v, dot_offsets, mask_shift,
                                                   expo.centre, intr.f_px, expo.peak)
        return pos_d + vector_to_camera(shadow_w, cam_rot), sigma_d, detected_optics & fit_d

    position, position_sigma, detected = jax.lax.cond(
        params.dot_model > 0.5, dot_level, lambda _: (position, position_sigma, detected), None)

    true_angles, angles = _estimated_angles(params, k_flip, k_angle, tc, dtype)
    return ImageObservation(in_view=in_view, exposure=jnp.exp(expo.centre), lit=lit, bled=bled, detected=detected,
                            position=position, angles=angles, p_lit=p_lit, p_bleed=p_bleed,
                            true_position=tc.centre, true_angles=true_angles, position_sigma=position_sigma)


# ---------------------------------------------------------------------------
# Target identification
# ---------------------------------------------------------------------------
def select_target(
    params: NoiseModelParams,
    key,
    cam_pos,
    cam_rot,
    candidates: TargetView,
    pattern_ok,
    intensity,
    intr: CameraIntrinsics,
    ee_midpoint,
    fab_bias=None,
    shadow_scale=1.0,
    fab_shape=None,
    dot_offsets=None,
    mask_shift=None,
    lamps=None,
) -> Selection:
    """Target identification among candidate targets in one image (paper §7).

    Each candidate is observed independently; among those detected whose
    pattern identification passes, the one whose TRUE centre is closest to the
    end-effector midpoint is chosen (the paper picks by the database location,
    which is the same target). If the correct target is not detected but an
    opposite-side one passes, the opposite one is chosen: the paper's
    wrong-target hazard, kept on purpose.

    Args:
        params: Model parameters.
        key: PRNG key of this image.
        cam_pos: Camera optical centre in world (3,) [m].
        cam_rot: Camera rotation (3, 3), columns = OpenCV camera axes in world.
        candidates: Candidate targets, each field (K, 3).
        pattern_ok: (K,) bool, whether each candidate's pattern passes the
            identification (the caller decides: with the paper's symmetric
            pattern both receptacles of a node pass, with the keyed pattern
            only the correctly oriented one).
        intensity: Relative light intensity of this image.
        intr: Camera intrinsics.
        ee_midpoint: End-effector midpoint in world (3,) [m].
        fab_bias: Per-candidate fabrication bias (K, 3) [m], zeros if None.
        shadow_scale: Multiplier of the shadow bias.
        fab_shape: Per-candidate fabrication shape terms (K, 3) (see
            :func:`observe`); None leaves them out.
        dot_offsets: Per-candidate dot placement errors (K, n_dots, 2) [m]
            for the dot-level model; None: perfect targets.
        mask_shift: Per-candidate mask shifts (K, 2) [m]; None: none.
        lamps: Output of each lamp of the camera's housing (``LIGHTS_PER_HOUSING``,); None: all working.

    Returns:
        The :class:`Selection`.
    """
    obs = observe_candidates(params, key, cam_pos, cam_rot, candidates, intensity, intr, fab_bias, shadow_scale,
                             fab_shape, dot_offsets, mask_shift, lamps)
    return choose_target(obs, candidates, pattern_ok, ee_midpoint)


def observe_candidates(params: NoiseModelParams, key, cam_pos, cam_rot, candidates: TargetView, intensity,
                       intr: CameraIntrinsics, fab_bias=None, shadow_scale=1.0, fab_shape=None, dot_offsets=None,
                       mask_shift=None, lamps=None) -> ImageObservation:
    """:func:`observe` of every candidate target of one image (the first half of :func:`select_target`).

    Args:
        params: Model parameters.
        key: PRNG key of this image (split once per candidate).
        cam_pos: Camera optical centre in world (3,) [m].
        cam_rot: Camera rotation (3, 3).
        candidates: Candidate targets, each field (K, 3).
        intensity: Relative light intensity of this image.
        intr: Camera intrinsics.
        fab_bias: Per-candidate fabrication bias (K, 3) [m], zeros if None.
        shadow_scale: Multiplier of the shadow bias.
        fab_shape: Per-candidate fabrication shape terms (K, 3); None leaves them out.
        dot_offsets: Per-candidate dot placement errors (K, n_dots, 2) [m]; None: perfect.
        mask_shift: Per-candidate mask shifts (K, 2) [m]; None: none.
        lamps: Output of each lamp of the camera's housing (``LIGHTS_PER_HOUSING``,), the same for
            every candidate of the image; None: all working.

    Returns:
        The :class:`ImageObservation` of each candidate (leading axis K).
    """
    n_cand = candidates.centre.shape[0]
    dtype = jnp.result_type(jnp.asarray(cam_pos), jnp.float32)
    fab = jnp.zeros((n_cand, 3), dtype) if fab_bias is None else jnp.asarray(fab_bias, dtype)
    k_cands = jax.random.split(key, n_cand)
    dots = jnp.zeros((n_cand,) + DOT_UV.shape, dtype) if dot_offsets is None else jnp.asarray(dot_offsets, dtype)
    mask = jnp.zeros((n_cand, 2), dtype) if mask_shift is None else jnp.asarray(mask_shift, dtype)

    def one(k, cand, fab_k, shape_k, dots_k, mask_k):
        return observe(params, k, cam_pos, cam_rot, cand, intensity, intr, fab_k, shadow_scale, shape_k,
                       dots_k, mask_k, lamps)

    if fab_shape is None:
        obs = jax.vmap(lambda k, c, f, d, m: one(k, c, f, None, d, m))(k_cands, candidates, fab, dots, mask)
    else:
        obs = jax.vmap(one)(k_cands, candidates, fab, jnp.asarray(fab_shape, dtype), dots, mask)
    return obs


def choose_target(obs: ImageObservation, candidates: TargetView, pattern_ok, ee_midpoint) -> Selection:
    """The identification step of :func:`select_target` on already drawn observations.

    Args:
        obs: Each candidate's observation (:func:`observe_candidates`).
        candidates: The candidate targets, each field (K, 3).
        pattern_ok: (K,) bool, whether each candidate's pattern passes identification.
        ee_midpoint: End-effector midpoint in world (3,) [m].

    Returns:
        The :class:`Selection`.
    """
    dtype = obs.position.dtype
    eligible = obs.detected & jnp.asarray(pattern_ok, bool)
    dist = jnp.linalg.norm(jnp.asarray(candidates.centre, dtype) - jnp.asarray(ee_midpoint, dtype), axis=-1)
    best = jnp.argmin(jnp.where(eligible, dist, jnp.inf))
    found = jnp.any(eligible)
    index = jnp.where(found, best, -1).astype(jnp.int32)
    chosen = jax.tree_util.tree_map(lambda a: a[best], obs)
    chosen = chosen._replace(detected=chosen.detected & found)
    return Selection(
        found=found,
        index=index,
        n_found=jnp.sum(eligible).astype(jnp.int32),
        n_detected=jnp.sum(obs.detected).astype(jnp.int32),
        obs=chosen,
    )
