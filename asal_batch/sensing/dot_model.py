"""The dot-level position model: what the pipeline's planar pose makes of the dots.

With ``NoiseModelParams.dot_model`` = 1 the position estimate is not drawn
around the true centre: each fabricated dot (``dot_offsets``, ``mask_shift``)
is projected through the true camera pose (:func:`dot_image_points`), given
centroid noise (:func:`dot_sigma`, with the saturated-dot terms and the bloom's
common moves), and the planar pose is solved as the pipeline solves it
(:func:`asal_batch.sensing.planar_pose.planar_pose`). Fabrication and pixel
noise then reach the estimate through the estimator itself, and the fit is
rejected on its reprojection error (:func:`dot_level_position`).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from asal_batch.sensing.camera import project
from asal_batch.sensing.exposure import log_image_scale
from asal_batch.sensing.fabrication import fit_probability_px
from asal_batch.sensing.numerics import float_tiny
from asal_batch.sensing.params import NoiseModelParams
from asal_batch.sensing.planar_pose import planar_pose
from asal_batch.sensing.target import DOT_UV, TARGET_EXTENT, normal_towards_camera, pattern_points

#: Logistic width in log exposure of the onset of saturated-image outliers
#: (``dot_saturated_outlier_prob``). choice: 0.02. The renders' onset is sharp:
#: of the 651 fit images whose brightest dot's exposure is 0.85-0.95 none is a
#: 5-sigma centroid outlier; of those at 0.95-1.0, 17 % are.
DOT_OUTLIER_WIDTH = 0.02
#: Logistic width in log exposure of the onset of the bloom's common dot
#: moves (``dot_bloom_common_*``). choice: 0.005: in the renders they are 0
#: at a brightest-dot exposure of 0.97 and full at 0.98
#: (:func:`asal_batch.vision.validation.bloom.bloom_centroid_shifts`).
DOT_BLOOM_COMMON_WIDTH = 0.005
#: Brightest-dot exposure of the CCD model's second bloom level, where the
#: common moves grow: 1.2 full wells over the 1.13 of a dot's brightest pixel
#: to its model exposure (measured on every dot of both cameras, 12 mm lens
#: at 10.5 in). choice: 1.065.
DOT_BLOOM_SECOND_EXPOSURE = 1.065
#: How much larger the common moves are from the second bloom level on. choice:
#: 3.2, measured: with :func:`asal_batch.vision.validation.bloom.bloom_common_modes`
#: on the fit ranges (12 and 9 in, both lenses and cameras, 12 poses each, seed 1) the RMS
#: moves at brightest-dot exposures 1.07-1.2 over those at 0.98-1.04 were 3.22
#: (radial), 3.51 (x) and 3.15 (y).
DOT_BLOOM_SECOND_GAIN = 3.2

#: fold_in constants of the dot-level model's draws.
_DOT_NOISE_STREAM = 0x646F7430
_DOT_FIT_STREAM = 0x646F7431
_DOT_OUTLIER_STREAM = 0x646F7432
_DOT_COMMON_STREAM = 0x646F7433



def dot_image_points(p_c, u_c, v_c, dot_offsets=None, mask_shift=None):
    """Normalised image coordinates ``(x / z, y / z)`` of a target's dot centres.

    Args:
        p_c: Target centre in the camera frame (3,) [m].
        u_c: Target u axis in the camera frame (3,).
        v_c: Target v axis in the camera frame (3,).
        dot_offsets: (n_dots, 2) placement errors of the dots in (u, v) [m]
            (:data:`~asal_batch.sensing.target.DOT_UV` order); zeros if None.
        mask_shift: (2,) shift of the whole mask in (u, v) [m]; zeros if None.

    Returns:
        (n_dots, 2) normalised image points (pixels = f * these + principal
        point; :func:`asal_batch.sensing.camera.project` without intrinsics).
    """
    p_c = jnp.asarray(p_c)
    dtype = jnp.result_type(p_c, jnp.float32)
    uv = jnp.asarray(DOT_UV, dtype)
    if dot_offsets is not None:
        uv = uv + jnp.asarray(dot_offsets, dtype)
    if mask_shift is not None:
        uv = uv + jnp.asarray(mask_shift, dtype)
    return project(pattern_points(p_c, jnp.asarray(u_c, dtype), jnp.asarray(v_c, dtype), uv))



def dot_sigma(params: NoiseModelParams, log_e, log_size, log_e_peak=None):
    """Centroid noise of one dot per image axis [px] (dot-level model).

    Args:
        params: Model parameters.
        log_e: log exposure of the target image (:func:`exposure_terms`).
        log_size: ``log(s / s_ref)`` of its image scale (:func:`log_image_scale`).
        log_e_peak: log exposure of its brightest dot (the saturated-dot
            term); None: ``log_e``.

    Returns:
        (..., 2): along image x and y, ``dot_sigma_px * E^a * (s / s_ref)^b``
        in quadrature with the saturated-dot noise (times
        ``dot_saturated_column_ratio`` along y).
    """
    core = params.dot_sigma_px * jnp.exp(params.dot_sigma_exposure_exponent * log_e
                                         + params.dot_sigma_scale_exponent * log_size)
    # Saturated dots: the centroid comes from the clipped plateau's edge, which
    # blooms along the CCD columns (image y) more than across them.
    peak = log_e if log_e_peak is None else log_e_peak
    sat = dot_saturation(params, peak) * params.dot_saturated_sigma_px**2
    ratio = params.dot_saturated_column_ratio
    return jnp.stack([jnp.sqrt(core**2 + sat), jnp.sqrt(core**2 + sat * ratio**2)], axis=-1)


def dot_saturation(params: NoiseModelParams, log_e):
    """Weight of the saturated-dot terms of an image (dot-level model), in [0, 1].

    Args:
        params: Model parameters.
        log_e: log exposure of the brightest dot of the image (:func:`exposure_terms`).

    Returns:
        ``sigmoid((log E - log dot_saturation_exposure) / dot_saturation_width)``.
    """
    return jax.nn.sigmoid((log_e - jnp.log(params.dot_saturation_exposure)) / params.dot_saturation_width)


def dot_bloom_common_weight(params: NoiseModelParams, log_e_peak):
    """Weight of the bloom's common dot moves of an image (dot-level model).

    Args:
        params: Model parameters.
        log_e_peak: log exposure of the brightest dot of the image (:func:`exposure_terms`).

    Returns:
        ``w1 + (DOT_BLOOM_SECOND_GAIN - 1) w2``: ``w1`` a logistic of width
        :data:`DOT_BLOOM_COMMON_WIDTH` in log exposure about
        ``dot_bloom_common_exposure`` (the CCD's first bloom level), ``w2``
        the same about :data:`DOT_BLOOM_SECOND_EXPOSURE` (its second).
    """
    w1 = jax.nn.sigmoid((log_e_peak - jnp.log(params.dot_bloom_common_exposure)) / DOT_BLOOM_COMMON_WIDTH)
    w2 = jax.nn.sigmoid((log_e_peak - math.log(DOT_BLOOM_SECOND_EXPOSURE)) / DOT_BLOOM_COMMON_WIDTH)
    return w1 + (DOT_BLOOM_SECOND_GAIN - 1.0) * w2


def dot_bloom_common_sigma(params: NoiseModelParams, log_e_peak, depth, f_px):
    """The bloom's common dot moves of an image, in normalised image units.

    Args:
        params: Model parameters.
        log_e_peak: log exposure of its brightest dot.
        depth: Target depth along the optical axis [m].
        f_px: Focal length [px].

    Returns:
        (..., 3): the std of the pattern's relative scale change (the
        radial move over the dots' RMS image radius) and of its common
        shift along image x and y (normalised: px / f).
    """
    w = dot_bloom_common_weight(params, log_e_peak)
    radius_px = TARGET_EXTENT * f_px / jnp.maximum(jnp.abs(depth), float_tiny(jnp.asarray(depth)))
    return jnp.stack([w * params.dot_bloom_common_radial_px / radius_px,
                      w * params.dot_bloom_common_x_px / f_px, w * params.dot_bloom_common_y_px / f_px], axis=-1)


def dot_outlier_probability(params: NoiseModelParams, log_e):
    """Probability that an image's centroids are outliers (dot-level model).

    Args:
        params: Model parameters.
        log_e: log exposure of the brightest dot of the image (:func:`exposure_terms`).

    Returns:
        ``outlier_prob + dot_saturated_outlier_prob * sigmoid((log E -
        log dot_outlier_exposure) / DOT_OUTLIER_WIDTH)``, at most 1.
    """
    gate = jax.nn.sigmoid((log_e - jnp.log(params.dot_outlier_exposure)) / DOT_OUTLIER_WIDTH)
    p = params.outlier_prob + params.dot_saturated_outlier_prob * gate
    return jnp.clip(p, 0.0, 1.0)


def apparent_dot_centre(offset, centre_c, u_c, v_c):
    """Centre of the dots' apparent plane (:attr:`NoiseModelParams.dot_plane_offset_m`).

    Args:
        offset: How far the apparent plane lies behind the dots, away from
            the camera [m] (``params.dot_plane_offset_m``).
        centre_c: Target centre in the camera frame (3,) [m].
        u_c: Target u axis in the camera frame (3,).
        v_c: Target v axis in the camera frame (3,).

    Returns:
        The centre moved ``offset`` along the target normal, away from the
        camera (3,) [m].
    """
    centre_c = jnp.asarray(centre_c)
    towards = normal_towards_camera(centre_c, jnp.asarray(u_c, centre_c.dtype), jnp.asarray(v_c, centre_c.dtype))
    return centre_c - offset * towards


def dot_pose_sensitivity(img):
    """Per-axis gain from dot centroid noise to the planar pose's position.

    Args:
        img: (n_dots, 2) normalised image points (:func:`dot_image_points`).

    Returns:
        (3, 2) ``sqrt(sum_j (d position_k / d img_ja)^2)`` for image axis
        ``a`` in (x, y) [m per normalised unit]: with the per-axis centroid
        noise ``s_a`` (normalised, i.e. ``dot_sigma / f``) the position's std
        per camera axis is ``sqrt(sum_a (s_a g_ka)^2)`` (:func:`dot_position_sigma`).
    """
    return dot_pose_gains(img)[0]


def dot_pose_gains(img):
    """The planar pose's position by its image points, reduced to the model's gains.

    One Jacobian of the kept IPPE branch's position (3, n_dots, 2) gives all
    three.

    Args:
        img: (n_dots, 2) normalised image points (:func:`dot_image_points`).

    Returns:
        ``(sensitivity, scale_gain, shift_gain)``: :func:`dot_pose_sensitivity`
        (3, 2); the derivative by a relative scale change of the points
        about their mean (3,) [m]; and by a common shift of the points along
        image x and y (3, 2) [m per normalised unit] (the bloom's common
        moves, :func:`dot_bloom_common_sigma`).
    """
    img = jnp.asarray(img)
    jac = jax.jacfwd(lambda q: planar_pose(q)[0])(img)
    scale_gain = jnp.einsum("kja,ja->k", jac, img - jnp.mean(img, axis=0))
    return jnp.sqrt(jnp.sum(jac * jac, axis=1)), scale_gain, jnp.sum(jac, axis=1)


def dot_position_sigma(sig_norm, gain):
    """Per-camera-axis std of the planar pose from per-image-axis centroid noise.

    Args:
        sig_norm: (..., 2) centroid noise along image x and y, normalised units.
        gain: (..., 3, 2) sensitivities (:func:`dot_pose_sensitivity`).

    Returns:
        (..., 3) std [m].
    """
    return jnp.sqrt(jnp.sum((sig_norm[..., None, :] * gain) ** 2, axis=-1))


def dot_level_position(params: NoiseModelParams, key, centre_c, u_c, v_c, dot_offsets, mask_shift, log_e,
                       f_px, log_e_peak=None):
    """The dot-level model's position estimate of one target (camera frame, shadows excluded).

    Args:
        params: Model parameters.
        key: PRNG key of this image (the model's draws fold fixed constants off it).
        centre_c: True target centre in the camera frame (3,) [m].
        u_c: Target u axis in the camera frame (3,).
        v_c: Target v axis in the camera frame (3,).
        dot_offsets: (n_dots, 2) dot placement errors in (u, v) [m], or None.
        mask_shift: (2,) mask shift in (u, v) [m], or None.
        log_e: log exposure of the image.
        f_px: Focal length [px].
        log_e_peak: log exposure of its brightest dot; None: ``log_e``.

    Returns:
        ``(position, sigma, fit_ok)``: the estimate (3,) [m], the std its
        centroid noise gives per camera axis (3,) [m] (outliers, drawn with
        ``outlier_prob`` and scaled by ``outlier_scale``, excluded), and whether the
        pipeline would keep the fit (its reprojection error drawn against
        ``fab_fit_limit_px``).
    """
    img = dot_image_points(apparent_dot_centre(params.dot_plane_offset_m, centre_c, u_c, v_c), u_c, v_c,
                           dot_offsets, mask_shift)
    dtype = img.dtype
    log_e_peak = log_e if log_e_peak is None else log_e_peak
    sig = dot_sigma(params, log_e, log_image_scale(centre_c, f_px), log_e_peak) / f_px  # (x, y)
    eps = jax.random.normal(jax.random.fold_in(key, _DOT_NOISE_STREAM), img.shape, dtype)
    # Heavy tail: some images' centroids are much worse (blooming onset, a dot
    # partly hidden).
    p_out = dot_outlier_probability(params, log_e_peak)
    outlier = jax.random.uniform(jax.random.fold_in(key, _DOT_OUTLIER_STREAM), dtype=dtype) < p_out
    # The bloom moves the dots together: a scale change about their centre and
    # a common shift (an outlier scales them with the rest of its noise).
    common = dot_bloom_common_sigma(params, log_e_peak, centre_c[2], f_px)
    eps_c = jax.random.normal(jax.random.fold_in(key, _DOT_COMMON_STREAM), (3,), dtype) * common
    centre = jnp.mean(img, axis=0)
    moved = eps_c[0] * (img - centre) + eps_c[1:]
    position, rms = planar_pose(img + jnp.where(outlier, params.outlier_scale, 1.0) * (sig * eps + moved))
    # Their std: a common shift moves the position by depth times it, a scale
    # change the range by the depth times it (small-angle, for the report).
    depth = jnp.abs(centre_c[2])
    sigma = jnp.sqrt(dot_position_sigma(sig, dot_pose_sensitivity(img)) ** 2
                     + (depth * jnp.stack([common[1], common[2], common[0]])) ** 2)
    p_fit = fit_probability_px(params, rms * f_px)
    fit_ok = jax.random.uniform(jax.random.fold_in(key, _DOT_FIT_STREAM), dtype=dtype) < p_fit
    return position, sigma, fit_ok
