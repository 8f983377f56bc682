"""Statistical camera model of the ASAL pose estimator (the ``noise`` sensor).

One call of :func:`observe` stands for one camera image of one target: it
decides whether the pose estimator would report the target (field of view,
lighting, saturation) and, if so, what it would report, drawn from a
distribution whose shape follows the paper and a camera's physics:

* Field of view (§3, §8): the whole dot pattern must project inside the image,
  with a margin, and face the camera within a maximum viewing angle.
* Lighting (§7): the five lights in the camera housing give an exposure
  ``E = intensity * (r_ref / r)^2 * cos(theta_off)^n_beam``; ``r_ref`` is the
  VAP range (12 in), where intensity 1.0 is the fixed level that suits it.
  Under-lit targets (``E`` low, e.g. far off the beam axis) are missed; over-lit
  ones saturate the CCD and the dots bleed together, which fails the
  identification. With one fixed level that suits 12 in, bleeding sets in as the
  range closes and is nearly certain at 5.75 in; :func:`variable_intensity`
  (the paper's fix) keeps ``E`` near 1.
* Translation (§3): very good, within +/-0.25 in on all axes at the VAP. The
  estimate is truth + fabrication bias (§3, §7: dot-location errors, a shifted
  mask) + shadow bias (§3: off-axis lighting shifts the dot centroids) + noise
  that grows with range as a camera's does: lateral ``sigma = s_px * z / f``
  and range ``sigma = s_range_px * z^2 / (f * extent)`` (depth from apparent
  size). Halving the focal length (6 mm lens) doubles both.
* Fabrication shape (§3, §7; found on rendered images, see
  :mod:`asal_batch.vision.validation.validate`): dot-location errors do more than shift the
  pattern. Their isotropic scale part ``s`` reads as a range error
  (depth from size: the estimate scales by ``1 - fab_scale_gain * s``); their
  anisotropic part ``a >= 0`` biases the range short, because a planar pose
  explains a pattern shrunk along one axis by a tilt but one stretched only by
  coming closer (``- fab_aniso_gain * a``); and what no planar pose explains
  (the residual, RMS ``rho``) makes the pipeline reject the pattern once
  ``rho * f / z`` approaches its reprojection limit (``fab_fit_limit_px``).
  :func:`fabrication_terms` turns per-dot offsets into ``fab_bias`` and these
  ``fab_shape = (s, a, rho)`` terms; :func:`observe` applies them only when
  given ``fab_shape``, so callers that pass none get the original model.
* Angles (§3, figs. 13-15): "far beyond expected bounds ... almost random". A
  planar target seen nearly face-on has a two-fold pose ambiguity (the normal
  mirrored about the line of sight); the model picks the wrong branch with a
  probability and adds large noise.
* Identification (§7): :func:`select_target` picks, among the detected
  candidates that pass pattern identification, the one whose true centre is
  closest to the end-effector midpoint (the paper's database rule), and so
  reproduces the wrong-target hazard when only the opposite-side target shows.

Every parameter lives in :class:`NoiseModelParams`. Everything is pure JAX,
written for one image, jit- and vmap-safe (no Python branching on traced
values); keys are split with names inside.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asal_batch import constants as C
from asal_batch.sensing.camera import CameraIntrinsics, project, vector_to_camera, world_to_camera

# ---------------------------------------------------------------------------
# Quantities derived from constants.py (not parameters: they are the hardware)
# ---------------------------------------------------------------------------
#: Dot centres in target coordinates (u, v) [m], shape (n_dots, 2).
DOT_UV = np.asarray(C.TARGET_DOTS_IN, dtype=np.float64) * C.INCH
#: Dot radius [m]; sets how far a dot's image reaches beyond its centre.
DOT_RADIUS = 0.5 * C.TARGET_DOT_DIAMETER_IN * C.INCH
#: Reference range of the lighting: the VAP, where intensity 1.0 suits [m].
LIGHT_REF_RANGE = C.VAP_RANGE_IN * C.INCH
#: Lever arm of depth-from-size: RMS distance of the dot centres from their
#: centroid [m]. A least-squares scale fit over N dots with per-dot centroid
#: noise s has relative scale error s / (sqrt(N) * f * extent / z), which is why
#: ``pixel_sigma_range_px`` is a per-estimate (already sqrt(N)-reduced) sigma.
TARGET_EXTENT = float(np.sqrt(np.mean(np.sum((DOT_UV - DOT_UV.mean(axis=0)) ** 2, axis=1))))


#: Reference image scale of the bleeding threshold: f / r of the 12 mm lens at
#: the VAP [px/m] (see ``exposure_bleed_size_exponent``).
SIZE_REF = C.focal_px(C.DEFAULT_LENS) / LIGHT_REF_RANGE
#: The closest pair of dots (indices into :data:`DOT_UV`): the first to bleed
#: together when over-exposed dots bloom (the key dot and its nearest corner).
BLEED_PAIR = tuple(int(i) for i in min(
    ((i, j) for i in range(len(DOT_UV)) for j in range(i + 1, len(DOT_UV))),
    key=lambda ij: float(np.linalg.norm(DOT_UV[ij[0]] - DOT_UV[ij[1]]))))
#: Edge-to-edge gap of the closest pair of dots [m].
BLEED_GAP = float(np.linalg.norm(DOT_UV[BLEED_PAIR[0]] - DOT_UV[BLEED_PAIR[1]])) - 2.0 * DOT_RADIUS
#: Housing lights in the camera frame (OpenCV axes): a ring of radius
#: ``LIGHT_RING_RADIUS_IN`` in the lens plane, every lamp pointing along the
#: optical axis (asal_batch.vision.scene puts them there).
_RING_ANGLES = 2.0 * np.pi * np.arange(C.LIGHTS_PER_HOUSING) / C.LIGHTS_PER_HOUSING
HOUSING_LIGHTS_CAM = C.LIGHT_RING_RADIUS_IN * C.INCH * np.stack(
    [-np.cos(_RING_ANGLES), -np.sin(_RING_ANGLES), np.zeros_like(_RING_ANGLES)], axis=1)
#: fold_in constants of the fabrication-shape draws (see :func:`observe`).
_FAB_NOISE_STREAM = 0x66616230
_FAB_FIT_STREAM = 0x66616231
#: Logistic width in log exposure of the onset of saturated-image outliers
#: (``dot_saturated_outlier_prob``). choice: 0.02. The renders' onset is sharp:
#: of the 651 fit images whose brightest dot's exposure is 0.85-0.95 none is a
#: 5-sigma centroid outlier; of those at 0.95-1.0, 17 % are.
DOT_OUTLIER_WIDTH = 0.02
#: Logistic width in log exposure of the onset of the bloom's common dot
#: moves (``dot_bloom_common_*``). choice: 0.005: in the renders they are 0
#: at a brightest-dot exposure of 0.97 and full at 0.98
#: (``validate.bloom_centroid_shifts``).
DOT_BLOOM_COMMON_WIDTH = 0.005
#: Brightest-dot exposure of the CCD model's second bloom level, where the
#: common moves grow: 1.2 full wells over the 1.13 of a dot's brightest pixel
#: to its model exposure (measured on every dot of both cameras, 12 mm lens
#: at 10.5 in). choice: 1.065.
DOT_BLOOM_SECOND_EXPOSURE = 1.065
#: How much larger the common moves are from the second bloom level on. choice:
#: 3.2, measured: with :func:`validate.bloom_common_modes` on the fit ranges
#: (12 and 9 in, both lenses and cameras, 12 poses each, seed 1) the RMS
#: moves at brightest-dot exposures 1.07-1.2 over those at 0.98-1.04 were 3.22
#: (radial), 3.51 (x) and 3.15 (y).
DOT_BLOOM_SECOND_GAIN = 3.2
#: Bloom reach per full well of excess charge [px], and its stretch along the
#: CCD columns: those of the camera model the renders go through.
BLOOM_PX_PER_FULLWELL = float(C.CCD_BLOOM_PX_PER_FULLWELL)
BLOOM_COLUMN_STRETCH = float(C.CCD_BLOOM_COLUMN_STRETCH)
#: Bloom reach (across the columns), in dot radii, at which a dot fails the
#: pipeline's size test: the blob's equivalent diameter passes ``g`` =
#: ``PipelineParams.dot_size_range[1]`` (2.5) dot diameters when ``(1 + x)
#: (1 + k x) = g^2``, ``k`` the column stretch: x = 1.21.
_SIZE_LIMIT = float(C.PIPELINE_DOT_SIZE_RANGE[1])
OVERSIZE_REACH_RADII = float((-(1.0 + BLOOM_COLUMN_STRETCH)
                              + math.sqrt((1.0 + BLOOM_COLUMN_STRETCH) ** 2
                                          - 4.0 * BLOOM_COLUMN_STRETCH * (1.0 - _SIZE_LIMIT**2)))
                             / (2.0 * BLOOM_COLUMN_STRETCH))
#: Bloom reach (across the columns), in dot radii, at which the closest pair
#: merges: both blooms must cover half the gap (``BLEED_GAP / 2`` = 0.95
#: radii) along the pair's direction, where the elliptical bloom reaches
#: 1.11 times farther than across the columns (the pair lies 35 deg off the
#: target's u axis, which the cameras see along the image rows): 0.86.
_PAIR_DIR = (DOT_UV[BLEED_PAIR[1]] - DOT_UV[BLEED_PAIR[0]]) / np.linalg.norm(DOT_UV[BLEED_PAIR[1]] - DOT_UV[BLEED_PAIR[0]])
PAIR_REACH_RADII = float(BLEED_GAP / (2.0 * DOT_RADIUS)
                         * math.sqrt(_PAIR_DIR[0] ** 2 + (_PAIR_DIR[1] / BLOOM_COLUMN_STRETCH) ** 2))
#: fold_in constants of the dot-level model's draws.
_DOT_NOISE_STREAM = 0x646F7430
_DOT_FIT_STREAM = 0x646F7431
_DOT_OUTLIER_STREAM = 0x646F7432
_DOT_COMMON_STREAM = 0x646F7433


def float_tiny(x) -> jnp.ndarray:
    """Smallest positive normal float of ``x``'s dtype, for log/divide guards."""
    return jnp.asarray(jnp.finfo(jnp.result_type(x, jnp.float32)).tiny)


# ---------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class NoiseModelParams:
    """Every parameter of the statistical camera model, with its default.

    A frozen dataclass registered as a JAX pytree whose leaves are all floats,
    so a parameter set can be traced, vmapped over (a sweep of parameter
    values) and differentiated (maximum-likelihood calibration against
    rendered images writes a file with :meth:`save_json`).

    Sources: "§N" is the paper's section; "choice" is ours, with the reason.

    Attributes:
        pixel_sigma_px: Std of the target-centre image position per axis [px],
            from the dot centroids. choice: 0.5 px per dot centroid (a
            thresholded blob of ~18 px diameter at 12 in, 1990s frame grabber)
            averaged over the five dots, 0.5 / sqrt(5) ~ 0.22, rounded to 0.25.
            Gives 0.0034 in lateral std at 12 in with the 12 mm lens.
        pixel_sigma_range_px: Std of the apparent pattern scale [px] in
            ``sigma_r = pixel_sigma_range_px * z^2 / (f_px * TARGET_EXTENT)``.
            choice, set from §3 ("consistently within +/-0.25 in along all three
            axes"): 0.35 px gives sigma_r = 0.073 in at 12 in (12 mm lens), so
            99.94 % of range errors lie within 0.25 in (3.4 sigma), and 0.146 in
            with the 6 mm lens (91 % within 0.25 in) -- the 12 mm lens is the
            more accurate one (§3). Larger than ``pixel_sigma_px`` because scale
            is a difference of dot positions and is hurt by blur and blooming.
        outlier_prob: Probability that a translation estimate is a gross
            outlier (noise scaled by ``outlier_scale``). choice: 0.0, the paper
            reports the translations "consistently" within bounds; kept so a
            calibration can fit a heavy tail.
        outlier_scale: Noise multiplier of an outlier. choice: 5.0 (used only
            when ``outlier_prob`` > 0).
        fab_gain: Gain from the effective fabrication bias (dot-location
            errors, mask shift; §3, §7) to the pose estimate. choice: 1.0, a
            rigid shift of the dot pattern on the plate moves the estimated
            target centre by the same amount.
        shadow_gain: Apparent centroid shift per unit tan(incidence angle) of
            the light [m] (§3: off-axis lighting shadows shift dot centroids).
            The mask around each dot has a thickness t; light arriving at
            incidence theta shades a crescent of width t*tan(theta) on the side
            facing the light, moving the lit centroid by ~t*tan(theta)/2 AWAY
            from the light ring centre (taken at the optical centre: the lights
            ring the lens). choice: 0.01 in (a 0.02 in mask-plus-adhesive
            laminate, fig. 23); scale it per study with ``shadow_scale``.
        exposure_min: Exposure below which dots are too dim to threshold
            (under-lit, §7 third problem). choice: 0.35, so that at 12 in a
            pattern at the edge of the 12 mm image (centre 3.55 in off axis,
            E = 0.72) is found with p_lit = 0.997 (0.989 in the corner), while
            at the edge of the 6 mm image (7.9 in off axis, E = 0.24) it is lit
            with p_lit = 0.04: the wide lens sees farther but under-lights
            there (§7: a target "not sufficiently illuminated").
        exposure_min_width: Logistic width of the under-lit transition in
            log-exposure. choice: 0.12 (p_lit = 0.9998 at E = 1).
        exposure_bleed: Exposure above which saturated dots bloom and bleed
            together (§7 second problem). choice: (12 / 7.5)^2 = 2.56, i.e. the
            fixed 12-in level bleeds at 7.5 in with 50 % probability, so that
            with fixed lighting failures sit almost all below 8 in and are
            nearly certain at 5.75 in (E = 4.36), as §7 describes.
        exposure_bleed_width: Logistic width of the bleeding transition in
            log-exposure. choice: 0.1 (saturation sets in over about +/-10 %
            exposure: p_bleed = 1e-4 at E = 1, 0.995 at 5.75 in).
        beam_exponent: Exponent n of the beam falloff cos(theta_off)^n of the
            lights, theta_off the angle off the camera axis. choice: 6, a
            half-power half-angle of ~28 deg for small housing lamps.
        border_margin_px: Clearance between each dot's image and the image
            border [px] for the target to count as in view (the dot's own image
            radius f*r_dot/z is added). choice: 2 px, a blob cut by the border
            has a biased centroid and the pattern test rejects it.
        max_view_angle_deg: Largest angle between the target normal and the
            line of sight at which the pattern is still found [deg]. choice:
            60 deg, retro-reflective tape returns little light beyond it and
            the dots become thin ellipses.
        angle_sigma_deg: Std of the noise on each estimated angle (roll,
            pitch, yaw) [deg]. choice: 15 deg, "almost random" (§3, figs.
            13-15): about 74 % of estimates are more than 5 deg off.
        flip_prob: Probability that the planar pose ambiguity picks the wrong
            branch (normal mirrored about the line of sight: pitch and yaw
            flip relative to the line of sight). choice: 0.5, a planar target
            seen nearly face-on gives no information on the branch.
        pixel_sigma_exponent: Extra range dependence of the lateral noise:
            ``sigma_lat`` is multiplied by ``(z / r_ref)^k`` (``r_ref`` the VAP
            range). choice: 0.0 (the pinhole law above); a calibration
            against rendered images may fit it (centroid noise in pixels
            grows as the dots shrink with range).
        pixel_sigma_range_exponent: The same for the range noise
            ``sigma_r``. choice: 0.0.
        fab_scale_gain: Range error per unit isotropic scale error ``s`` of
            the dot pattern (``fab_shape[0]``): the estimate is scaled by
            ``1 - fab_scale_gain * s - fab_aniso_gain * a``. choice: 0.0 by
            default, because the default range noise (``pixel_sigma_range_px``)
            already stands for every range error, fabrication included; the
            calibration on renders fits it near 1 (depth from apparent size)
            together with a much smaller pixel noise (used only when
            ``fab_shape`` is given).
        fab_aniso_gain: Range bias per unit anisotropic stretch ``a``
            (``fab_shape[1]``, >= 0). choice: 0.0 (calibrated on renders:
            0.3-0.5). Used only when ``fab_shape`` is given.
        fab_fit_limit_px: Image RMS of the dot errors no planar pose
            explains (``fab_shape[2] * f / z``) [px] at which the pipeline
            rejects the pattern half the time (its reprojection limit).
            choice: 1e6 px, never (used only when ``fab_shape`` is given;
            calibrated on renders: about 2-3 px).
        fab_fit_width: Logistic width of that rejection in log residual.
            choice: 0.15.
        fab_noise_lateral_gain: Lateral std added per metre of the
            unexplained dot residual ``rho`` (``fab_shape[2]``): the part of
            the dot errors no similarity explains still moves the planar
            pose's centre a little. choice: 0.0 (renders: about 0.25). Used
            only when ``fab_shape`` is given.
        fab_noise_range_gain: Relative range std added per unit
            ``rho / extent``. choice: 0.0 (renders: about 0.3). Used only
            when ``fab_shape`` is given.
        fab_residual_range_gain: Range bias per unit ``rho / extent``: a
            pattern distorted in a way no planar pose explains tends to be
            fitted closer (the estimate is scaled by an extra
            ``1 - gain * rho / extent``). choice: 0.0 (renders: about 0.1).
            Used only when ``fab_shape`` is given.
        fab_residual_range_quad_gain: Range bias per unit ``(rho / extent)^2``
            (the estimate is scaled by an extra ``1 - gain * (rho /
            extent)^2``): the pipeline's range bias grows faster than
            linearly with the unexplained residual (found on renders: at
            dot sigma 0.03 in the range bias is 0.05-0.15 in more negative
            than the linear term alone gives; calibrated there: about 6.5,
            with the linear gain then near 0). choice: 0.0, off. Used only
            when ``fab_shape`` is given.
        exposure_bleed_size_exponent: Dependence of the bleeding threshold
            on the pattern's image size: ``exposure_bleed`` is multiplied by
            ``(s / s_ref)^k`` with ``s = f / r`` [px/m] and ``s_ref`` the
            12 mm lens at the VAP. Bloom of a given exposure reaches a fixed
            number of pixels, so dots imaged smaller (farther, or a shorter
            lens) merge at a lower exposure. choice: 0.0, the threshold as
            before (``studies/noise_params_calibrated.json`` has the value
            fitted on the renders).
        dot_model: 1.0 selects the dot-level position model, 0.0 (the
            default) the target-level one above. The dot-level model projects
            each fabricated dot (``dot_offsets``, ``mask_shift`` given to
            :func:`observe`) through the true camera pose, adds centroid noise
            of ``dot_sigma_px`` per dot and axis, and solves the planar pose
            the way the pipeline does (:func:`planar_pose`): fabrication and
            pixel noise then reach the estimate through the estimator itself,
            and the fit is rejected on its reprojection error against
            ``fab_fit_limit_px`` (the pipeline's limit is 1.5 px). The
            target-level terms (``pixel_sigma_*``, ``fab_gain``, the shape
            gains) are then unused. A float, not a bool, so a parameter set
            stays a pytree of floats (traced, vmapped, flat JSON). choice:
            0.0, so default runs are as before; the calibrated file of
            ``asal-batch validate`` sets it.
        dot_sigma_px: Centroid noise of one dot per image axis [px] at
            exposure 1 and the 12 mm lens at the VAP (dot-level model).
            choice: 0.05 px, a few hundredths of a pixel: the blobs span
            hundreds of pixels and the CCD noise averages out (the calibrated
            file has the value fitted on the renders).
        dot_sigma_exposure_exponent: ``dot_sigma_px`` is multiplied by
            ``E^k`` (``E`` the exposure of :func:`log_exposure`). choice: 0.0.
        dot_sigma_scale_exponent: ``dot_sigma_px`` is multiplied by
            ``(s / s_ref)^k`` (``s`` the image scale, as for bleeding).
            choice: 0.0.
        dot_saturated_sigma_px: Extra centroid noise of saturated dots [px],
            added in quadrature with weight ``sigmoid((log E_peak - log
            dot_saturation_exposure) / dot_saturation_width)`` (``E_peak`` the
            brightest dot's exposure): a clipped dot's
            centroid comes from the edge of its plateau, not its intensity
            profile. choice: 0.0.
        dot_saturation_exposure: Exposure at which that noise is half on.
            choice: 1.0.
        dot_saturation_width: Logistic width of that onset in log exposure.
            choice: 0.1, as the bleed transition.
        dot_saturated_column_ratio: The saturated-dot noise along the CCD
            columns (image y) over that across them: an over-full well spills
            along its column first (``CCDParams.bloom_column_stretch``).
            choice: 1.0.
        dot_plane_offset_m: How far behind the dots' centres (along the
            target normal, away from the camera) their apparent pattern lies
            [m] (dot-level model). The dots stand proud of the mask and are
            lit from the camera ring: their visible faces, their side walls
            and the brightness gradient across each dot move the intensity
            centroids, which scales the pattern about the point of the target
            nearest the lights. That reads as a small range error and a
            lateral one towards that point, growing at close range. choice:
            0.0 (the renders give about 6e-5 m, the size of the 0.003 in
            relief).
        dot_saturated_outlier_prob: Extra probability, for over-exposed
            images, that the centroids are outliers (noise times
            ``outlier_scale``): where the plateau of a clipped dot starts to
            bloom, its edge moves by a pixel on one side only. Added to
            ``outlier_prob`` once the brightest dot passes
            ``dot_outlier_exposure`` (logistic of width
            :data:`DOT_OUTLIER_WIDTH`). choice: 0.0.
        dot_outlier_exposure: Exposure of the brightest dot above which those
            outliers start. choice: 1.0.
        dot_bloom_common_radial_px: RMS common radial move of the dots once
            the brightest dot blooms [px]: a change of the pattern's image
            scale, which the planar pose reads as range. The CCD's bloom
            levels are discrete, and a level fills a whole ellipse at once
            from a dot's brighter side, so dots lit alike move together
            rather than independently, and independent centroid noise hardly
            changes the scale. Weighted by :func:`dot_bloom_common_weight`.
            choice: 0.0324 px, measured, not fitted:
            :func:`validate.bloom_common_modes` over the renders at
            brightest-dot exposures 0.98-1.04 on the fit ranges (12 and 9
            in, both lenses and cameras, 12 poses each, seed 1, 480
            images; 0.035 at the held-out 10.5 in). The rendered table
            cannot pin it: few of its fit images are in that band.
        dot_bloom_common_x_px: RMS common move of the dots along image x
            once the brightest dot blooms [px] (a lateral error). choice:
            0.0258 px, measured as ``dot_bloom_common_radial_px`` (0.026 at
            10.5 in).
        dot_bloom_common_y_px: The same along image y, the CCD columns,
            where the bloom reaches farther. choice: 0.042 px, measured as
            ``dot_bloom_common_radial_px`` (0.048 at 10.5 in).
        dot_bloom_common_exposure: Brightest-dot exposure at which those
            common moves start. choice: 0.977, where the renders' dots start
            to move: a dot's brightest pixel is 1.13 times its model
            exposure and the CCD model blooms from 1.1 full wells.
        exposure_oversize: Exposure of the brightest dot above which its
            bloom makes it too big for the pattern (the pipeline's dot-size
            test, ``PipelineParams.dot_size_range``, rejects a blob more than
            2.5 times the dot's expected diameter) and the image counts as
            bled, even while the closest pair is still apart. The exposure
            of the reference image scale (the 12 mm lens at the VAP); at
            other scales it follows the bloom's reach
            (:func:`bloom_threshold_factor` with
            :data:`OVERSIZE_REACH_RADII`), with the width
            ``exposure_bleed_width`` of the bleeding threshold. It matters
            where a target is lit unevenly: the rendered left target of
            install 5, off the lamps' axis, has its brightest dot 1.17 times
            brighter than the dimmer of its closest pair, and fails by an
            oversized dot at ranges where its pair has not merged.
            choice: 1e6 (off).
        bleed_reach_law: How the bleeding threshold ``exposure_bleed``
            scales with the image. 0: as ``(s / s_ref)^exposure_bleed_size_exponent``.
            1: as the bloom's reach (:func:`bloom_threshold_factor` with
            :data:`PAIR_REACH_RADII`), the law the oversized-dot threshold
            always follows, with nothing fitted. A float flag, like
            ``dot_model``. choice: 0.0 (runs as before); the calibrated file
            sets 1 (in leave-one-range-out cross-validation on the renders
            it predicted the left-out detections better than the fitted
            power law).
        bleed_blur_px: The blur margin of the bloom-reach law [px]: the
            bloom spreads from a dot's over-full core, which lies inside its
            blurred edge, so a failure needs ``reach_radii * r +
            bleed_blur_px`` pixels of reach (:func:`bloom_threshold_factor`).
            A margin fixed in pixels weighs more for dots imaged small: the
            6 mm lens's dots, half the 12 mm's size, bleed at a higher
            exposure than the reach alone says. Used with
            ``bleed_reach_law`` = 1 by both bleeding thresholds; a fit keeps
            it below ``calibrate.BLEED_BLUR_MAX_PX``. choice: 0.0 (the law as
            before); the calibrated file has the value fitted on the renders
            (4.18 px).
        exposure_model: Which exposure the lighting terms use. 0: one
            exposure per target, ``intensity * (r_ref / r)^2 *
            cos(theta_off)^beam_exponent`` at its centre
            (:func:`log_exposure`). 1: the housing's five spotlights and the
            room light lighting each dot (:func:`dot_log_exposures`, the
            lights of :mod:`asal_batch.constants`): the dimmest dot sets
            whether the target is lit, the closest pair of dots whether it
            bleeds (both must bloom across their gap), the brightest dot the
            saturated-dot terms and the centre the centroid noise. A target
            off the lights' axis is lit unevenly, so its two sides bleed at
            different ranges. A float, like
            ``dot_model``. choice: 0.0 (runs as before); the calibrated file
            sets 1.
    """

    pixel_sigma_px: float = 0.25
    pixel_sigma_range_px: float = 0.35
    outlier_prob: float = 0.0
    outlier_scale: float = 5.0
    fab_gain: float = 1.0
    shadow_gain: float = 0.01 * C.INCH
    exposure_min: float = 0.35
    exposure_min_width: float = 0.12
    exposure_bleed: float = (12.0 / 7.5) ** 2
    exposure_bleed_width: float = 0.1
    beam_exponent: float = 6.0
    border_margin_px: float = 2.0
    max_view_angle_deg: float = 60.0
    angle_sigma_deg: float = 15.0
    flip_prob: float = 0.5
    pixel_sigma_exponent: float = 0.0
    pixel_sigma_range_exponent: float = 0.0
    fab_scale_gain: float = 0.0
    fab_aniso_gain: float = 0.0
    fab_fit_limit_px: float = 1.0e6
    fab_fit_width: float = 0.15
    fab_noise_lateral_gain: float = 0.0
    fab_noise_range_gain: float = 0.0
    fab_residual_range_gain: float = 0.0
    exposure_bleed_size_exponent: float = 0.0
    fab_residual_range_quad_gain: float = 0.0
    dot_model: float = 0.0
    dot_sigma_px: float = 0.05
    dot_sigma_exposure_exponent: float = 0.0
    dot_sigma_scale_exponent: float = 0.0
    dot_saturated_sigma_px: float = 0.0
    dot_saturation_exposure: float = 1.0
    dot_plane_offset_m: float = 0.0
    dot_saturated_outlier_prob: float = 0.0
    exposure_model: float = 0.0
    dot_saturation_width: float = 0.1
    dot_saturated_column_ratio: float = 1.0
    dot_outlier_exposure: float = 1.0
    dot_bloom_common_radial_px: float = 0.0324
    dot_bloom_common_x_px: float = 0.0258
    dot_bloom_common_y_px: float = 0.042
    dot_bloom_common_exposure: float = 0.977
    exposure_oversize: float = 1.0e6
    bleed_reach_law: float = 0.0
    bleed_blur_px: float = 0.0

    # -- immutable update and (de)serialisation -------------------------------
    def replace(self, **changes: Any) -> "NoiseModelParams":
        """Copy with some fields changed (frozen: never mutated in place).

        Args:
            **changes: Field names and their new values.

        Returns:
            A new parameter set.
        """
        return dataclasses.replace(self, **changes)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """Names of all parameters, in declaration order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python dictionary of the parameters (floats, or lists if batched).

        Returns:
            ``{name: value}`` for every parameter.
        """
        out: dict[str, Any] = {}
        for name in self.field_names():
            v = np.asarray(getattr(self, name))
            out[name] = float(v) if v.ndim == 0 else v.tolist()
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "NoiseModelParams":
        """Build a parameter set from a dictionary; missing keys keep defaults.

        Args:
            d: ``{name: number}``.

        Returns:
            The parameter set.

        Raises:
            ValueError: If ``d`` has a key that is not a parameter, or a value
                that is not a number.
        """
        known = set(cls.field_names())
        for k in d:
            if k not in known:
                raise ValueError(
                    f"unknown noise-model parameter {k!r}; known parameters: {sorted(known)}"
                )
        values = {}
        for k, v in d.items():
            try:
                values[k] = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"noise-model parameter {k!r} must be a number, got {v!r}") from None
        return cls(**values)

    def save_json(self, path: str | os.PathLike) -> None:
        """Write the parameters to a JSON file (flat ``{name: value}``).

        Args:
            path: Destination file.
        """
        with open(path, "w", encoding="utf-8") as fh:
            json.dump(self.to_dict(), fh, indent=2, sort_keys=True)
            fh.write("\n")

    @classmethod
    def load_json(cls, path: str | os.PathLike) -> "NoiseModelParams":
        """Read parameters written by :meth:`save_json` (or by a calibration).

        Args:
            path: JSON file holding a flat ``{name: value}`` object.

        Returns:
            The parameter set (missing keys keep defaults).

        Raises:
            ValueError: On an unknown key or a non-object file.
        """
        with open(path, encoding="utf-8") as fh:
            d = json.load(fh)
        if not isinstance(d, dict):
            raise ValueError(f"{os.fspath(path)!r}: expected a JSON object of parameters")
        return cls.from_dict(d)


jax.tree_util.register_dataclass(
    NoiseModelParams, data_fields=list(NoiseModelParams.field_names()), meta_fields=[]
)


# ---------------------------------------------------------------------------
# Inputs and outputs
# ---------------------------------------------------------------------------
class TargetView(NamedTuple):
    """A target's pose in world: face centre and its (u, v, normal) frame.

    Fields are world vectors of shape (..., 3) (leading batch dims allowed);
    ``normal`` is the outward face normal (toward the approaching robot) and
    ``v = normal x u``, as in :class:`asal_batch.truss.geometry.Receptacle`.
    """

    centre: jnp.ndarray
    u: jnp.ndarray
    v: jnp.ndarray
    normal: jnp.ndarray

    @classmethod
    def from_receptacle(cls, rec) -> "TargetView":
        """Target of a :class:`~asal_batch.truss.geometry.Receptacle` (undeflected)."""
        return cls(
            jnp.asarray(rec.target_centre),
            jnp.asarray(rec.target_u),
            jnp.asarray(rec.target_v),
            jnp.asarray(rec.target_normal),
        )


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
# Lighting (paper §7)
# ---------------------------------------------------------------------------
def variable_intensity(range_m, r_ref: float = LIGHT_REF_RANGE):
    """The paper's variable-intensity schedule: dim the lights as the range closes.

    Exposure falls as 1/r^2 (the lights ride with the camera), so scaling the
    intensity by (r / r_ref)^2 keeps a target on the axis at exposure 1 from the
    VAP down to pose E. Beyond ``r_ref`` the lights stay at the fixed 12-in
    level (choice: that level is taken as the lamps' full output).

    Args:
        range_m: Camera-to-target range the schedule is set for [m] (the
            controller's estimate or its nominal step range), any shape.
        r_ref: Range at which intensity 1.0 suits [m] (default: the VAP).

    Returns:
        Relative intensity in (0, 1], same shape as ``range_m``.
    """
    r = jnp.asarray(range_m)
    return jnp.minimum((r / r_ref) ** 2, 1.0)


def log_exposure(params: NoiseModelParams, p_cam, intensity):
    """Natural log of the exposure of a target image.

    ``E = intensity * (r_ref / r)^2 * cos(theta_off)^n_beam`` with ``r`` the
    camera-to-target distance and ``theta_off`` the angle of the target off the
    optical axis (the lights point along it). Computed in log space so that a
    target behind the camera gives a very negative, finite value.

    Args:
        params: Model parameters.
        p_cam: Target centre in the camera frame (..., 3) [m].
        intensity: Relative light intensity (1.0 = fixed level suiting 12 in).

    Returns:
        log(E), shape (...).
    """
    p = jnp.asarray(p_cam)
    tiny = float_tiny(p)
    r = jnp.maximum(jnp.linalg.norm(p, axis=-1), tiny)
    cos_off = jnp.maximum(p[..., 2] / r, tiny)
    return (
        jnp.log(jnp.maximum(jnp.asarray(intensity, p.dtype), tiny))
        + 2.0 * jnp.log(LIGHT_REF_RANGE / r)
        + params.beam_exponent * jnp.log(cos_off)
    )


def _dot_radiance(q, n_t, intensity):
    """Diffuse radiance of a white dot lit by the housing and the room (arbitrary units).

    The lighting of the render (:mod:`asal_batch.vision.scene`): each housing lamp a
    spotlight along the optical axis (``cos^LIGHT_EXPONENT`` inside
    ``LIGHT_CUTOFF_DEG``, attenuation ``LIGHT_ATTENUATION``) times the
    Lambert cosine; the room light a directional light from the camera plus
    an ambient term, not scaled by the housing intensity.

    Args:
        q: Dot centre(s) in the camera frame (..., 3) [m].
        n_t: Target normal towards the camera (..., 3).
        intensity: Relative housing light intensity.

    Returns:
        Radiance, shape (...).
    """
    lamps = jnp.asarray(HOUSING_LIGHTS_CAM, q.dtype)
    d = q[..., None, :] - lamps  # lamp -> dot, (..., lamps, 3)
    dist = jnp.maximum(jnp.linalg.norm(d, axis=-1), float_tiny(q))
    cos_spot = d[..., 2] / dist
    spot = jnp.where(cos_spot > math.cos(math.radians(C.LIGHT_CUTOFF_DEG)),
                     jnp.maximum(cos_spot, 0.0) ** C.LIGHT_EXPONENT, 0.0)
    a0, a1, a2 = C.LIGHT_ATTENUATION
    att = 1.0 / (a0 + a1 * dist + a2 * dist * dist)
    lambert = jnp.maximum(-jnp.sum(d * n_t[..., None, :], axis=-1) / dist, 0.0)
    housing = C.LIGHT_DIFFUSE_AT_UNIT_INTENSITY * jnp.sum(spot * att * lambert, axis=-1)
    room = C.ROOM_LIGHT_DIFFUSE * jnp.maximum(-n_t[..., 2], 0.0) + C.ROOM_LIGHT_AMBIENT
    return jnp.asarray(intensity, q.dtype) * housing + room


def _normal_towards_camera(centre_c, u_c, v_c):
    """The target normal ``u x v`` oriented towards the camera (at the camera-frame origin)."""
    n = jnp.cross(u_c, v_c)
    return jnp.where(jnp.dot(n, centre_c) > 0.0, -n, n)


def reference_radiance(dtype=jnp.float32):
    """Radiance of exposure 1: a dot facing the camera on its axis at the VAP range, intensity 1."""
    return _dot_radiance(jnp.array([0.0, 0.0, LIGHT_REF_RANGE], dtype), jnp.array([0.0, 0.0, -1.0], dtype), 1.0)


def dot_log_exposures(centre_c, u_c, v_c, intensity):
    """log exposure of each dot under the housing and room lights (``exposure_model`` = 1).

    Normalised so that a target facing the camera on its axis at the VAP
    range, at intensity 1, has exposure 1 (as :func:`log_exposure`).

    Args:
        centre_c: Target centre in the camera frame (3,) [m].
        u_c: Target u axis in the camera frame (3,).
        v_c: Target v axis in the camera frame (3,).
        intensity: Relative housing light intensity.

    Returns:
        ``(log_e_dots, log_e_centre)``: (n_dots,) and ().
    """
    centre_c = jnp.asarray(centre_c)
    dtype = centre_c.dtype
    u_c, v_c = jnp.asarray(u_c, dtype), jnp.asarray(v_c, dtype)
    n_t = _normal_towards_camera(centre_c, u_c, v_c)
    uv = jnp.asarray(DOT_UV, dtype)
    q = centre_c + uv[:, 0:1] * u_c + uv[:, 1:2] * v_c
    ref = reference_radiance(dtype)
    tiny = float_tiny(centre_c)
    log_dots = jnp.log(jnp.maximum(_dot_radiance(q, jnp.broadcast_to(n_t, q.shape), intensity), tiny) / ref)
    log_centre = jnp.log(jnp.maximum(_dot_radiance(centre_c, n_t, intensity), tiny) / ref)
    return log_dots, log_centre


def exposure_terms(params: NoiseModelParams, centre_c, u_c, v_c, intensity):
    """The exposures the lighting terms use (see ``NoiseModelParams.exposure_model``).

    Args:
        params: Model parameters.
        centre_c: Target centre in the camera frame (3,) [m].
        u_c: Target u axis in the camera frame (3,).
        v_c: Target v axis in the camera frame (3,).
        intensity: Relative housing light intensity.

    Returns:
        :class:`Exposures` (log exposures): of the target (centroid noise),
        of its dimmest dot (lit), of the dimmer of its closest pair
        (bleeding) and of its brightest dot (saturated-dot terms). With
        ``exposure_model`` = 0 all four are :func:`log_exposure` of the centre.
    """
    simple = log_exposure(params, centre_c, intensity)

    def housing(_):
        log_dots, log_centre = dot_log_exposures(centre_c, u_c, v_c, intensity)
        bleed = jnp.minimum(log_dots[BLEED_PAIR[0]], log_dots[BLEED_PAIR[1]])
        return Exposures(log_centre, jnp.min(log_dots), bleed, jnp.max(log_dots))

    # lax.cond: the per-dot lighting is not computed for exposure_model = 0.
    return jax.lax.cond(params.exposure_model > 0.5, housing, lambda _: Exposures(simple, simple, simple, simple),
                        None)


class Exposures(NamedTuple):
    """The log exposures of one target image (:func:`exposure_terms`)."""

    centre: jnp.ndarray
    lit: jnp.ndarray
    bleed: jnp.ndarray
    peak: jnp.ndarray


def detection_probabilities(params: NoiseModelParams, log_e, log_size=None, log_e_bleed=None, log_e_peak=None):
    """Probabilities of being lit enough and of bleeding, from log-exposure.

    Args:
        params: Model parameters.
        log_e: log(exposure), any shape.
        log_size: ``log(s / s_ref)`` of the pattern's image scale (see
            :func:`log_image_scale`), or None: the bleeding threshold does not
            depend on it (as before ``exposure_bleed_size_exponent``).
        log_e_bleed: log exposure the bleeding term uses (the closest pair of
            dots, :func:`exposure_terms`); None: ``log_e``.
        log_e_peak: log exposure of the brightest dot, for the oversized-dot
            term (``exposure_oversize``); None: ``log_e_bleed``.

    Returns:
        ``(p_lit, p_bleed)``, logistic in log-exposure about ``exposure_min``
        and ``exposure_bleed`` with their widths; when ``log_size`` is given
        the bleeding threshold is scaled by ``(s / s_ref)^k``, or with
        ``bleed_reach_law`` = 1 by :func:`bloom_threshold_factor`.
        ``p_bleed`` also counts the brightest dot passing
        ``exposure_oversize`` (an independent failure).
    """
    p_lit = jax.nn.sigmoid((log_e - jnp.log(params.exposure_min)) / params.exposure_min_width)
    if log_size is None:
        size = size_over = 0.0
    else:
        power = params.exposure_bleed_size_exponent * log_size
        reach = jnp.log(bloom_threshold_factor(log_size, PAIR_REACH_RADII, params.bleed_blur_px))
        size = jnp.where(params.bleed_reach_law > 0.5, reach, power)
        size_over = jnp.log(bloom_threshold_factor(log_size, OVERSIZE_REACH_RADII, params.bleed_blur_px))
    log_e_bleed = log_e if log_e_bleed is None else log_e_bleed
    log_e_peak = log_e_bleed if log_e_peak is None else log_e_peak
    p_pair = jax.nn.sigmoid((log_e_bleed - jnp.log(params.exposure_bleed) - size) / params.exposure_bleed_width)
    p_over = jax.nn.sigmoid((log_e_peak - jnp.log(params.exposure_oversize) - size_over)
                            / params.exposure_bleed_width)
    p_bleed = 1.0 - (1.0 - p_pair) * (1.0 - p_over)
    return p_lit, p_bleed


def bloom_threshold_factor(log_size, reach_radii: float, blur_px=0.0):
    """How a bloom threshold scales with the image scale (1 at the reference scale).

    A saturated pixel's bloom reaches ``BLOOM_PX_PER_FULLWELL`` pixels per
    full well of excess charge, so a failure that needs the bloom to reach
    ``reach_radii`` dot image radii ``r`` sets in once ``(E / E_sat - 1) *
    BLOOM_PX_PER_FULLWELL`` exceeds ``reach_radii * r``: its threshold
    exposure goes as ``1 + reach_radii * r / BLOOM_PX_PER_FULLWELL``, here
    normalised to 1 at the reference scale (``r`` = ``DOT_RADIUS *
    SIZE_REF``, the 12 mm lens at the VAP). Dots imaged larger need more
    exposure, by less than in proportion. With a blur margin ``b`` the reach
    needed is ``reach_radii * r + b`` pixels (the bloom starts from the
    dot's over-full core, inside its blurred edge), and the factor is
    ``(1 + lam s / s_ref + b / B) / (1 + lam + b / B)``, ``B`` =
    ``BLOOM_PX_PER_FULLWELL``.

    Args:
        log_size: ``log(s / s_ref)`` (:func:`log_image_scale`), any shape.
        reach_radii: The reach the failure needs, in dot radii
            (:data:`PAIR_REACH_RADII`, :data:`OVERSIZE_REACH_RADII`).
        blur_px: The blur margin ``b`` [px]
            (:attr:`NoiseModelParams.bleed_blur_px`); 0: none.

    Returns:
        The factor, shape of ``log_size``.
    """
    lam = reach_radii * DOT_RADIUS * SIZE_REF / BLOOM_PX_PER_FULLWELL
    b = blur_px / BLOOM_PX_PER_FULLWELL
    return (1.0 + lam * jnp.exp(log_size) + b) / (1.0 + lam + b)


def log_image_scale(p_cam, f_px):
    """``log(s / s_ref)``: image scale ``s = f / r`` of a target against the 12 mm lens at the VAP.

    Args:
        p_cam: Target centre in the camera frame (..., 3) [m].
        f_px: Focal length [px].

    Returns:
        Log scale ratio, shape (...).
    """
    p = jnp.asarray(p_cam)
    r = jnp.maximum(jnp.linalg.norm(p, axis=-1), float_tiny(p))
    return jnp.log(f_px / (r * SIZE_REF))


def fit_probability(params: NoiseModelParams, fab_residual, depth, f_px):
    """Probability that the pipeline accepts a pattern despite its fabrication.

    Args:
        params: Model parameters.
        fab_residual: RMS of the dot-location errors no planar pose explains
            (``fab_shape[2]``, see :func:`fabrication_terms`) [m], any shape.
        depth: Target depth in the camera frame [m].
        f_px: Focal length [px].

    Returns:
        Logistic in the log of the image residual ``fab_residual * f / depth``
        about ``fab_fit_limit_px``: 1 for a perfect target.
    """
    res = jnp.asarray(fab_residual)
    tiny = float_tiny(res)
    res_px = res * f_px / jnp.maximum(jnp.asarray(depth, res.dtype), tiny)
    return fit_probability_px(params, res_px)


def fit_probability_px(params: NoiseModelParams, residual_px):
    """Probability that the pipeline accepts a pose fit of a given image residual.

    Args:
        params: Model parameters.
        residual_px: Image residual [px] (the RMS reprojection error of the
            planar pose, or the target-level model's ``rho * f / depth``).

    Returns:
        Logistic in the log residual about ``fab_fit_limit_px`` with width
        ``fab_fit_width``.
    """
    res = jnp.asarray(residual_px)
    tiny = float_tiny(res)
    z = (jnp.log(params.fab_fit_limit_px) - jnp.log(jnp.maximum(res, tiny))) / params.fab_fit_width
    return jax.nn.sigmoid(z)


def fabrication_terms(dot_offsets, mask_shift=None):
    """Effective fabrication inputs of :func:`observe` from per-dot errors.

    A target's dots sit off their nominal (u, v) places by ``dot_offsets``
    (hand-laid tape, paper §3) and the whole laminated mask may shift by
    ``mask_shift`` (paper §7, fig. 23). What a planar pose estimate makes of
    that, to first order about the pattern centroid ``c_i``:

    * ``fab_bias`` (u, v, 0): the mean dot offset plus the mask shift (a rigid
      shift moves the estimated centre with it);
    * ``fab_shape[0]`` = ``s``, the least-squares isotropic scale of the
      offsets ``d_i`` (offset minus mean): ``sum(c_i . d_i) / sum |c_i|^2``;
    * ``fab_shape[1]`` = ``a = |s_u - s_v| / 2`` with ``s_u``, ``s_v`` the
      per-axis scales ``sum(c_iu d_iu) / sum c_iu^2`` (and v);
    * ``fab_shape[2]`` = ``rho``, the RMS over dots of what the best
      similarity (shift, in-plane rotation, scale) leaves of ``d_i`` [m].

    Pure JAX, broadcasting over leading dimensions (vmap- and jit-safe), so a
    batch run can draw per-dot offsets and call it per target.

    Args:
        dot_offsets: (..., n_dots, 2) offsets of the dots in (u, v) [m],
            :data:`DOT_UV` order.
        mask_shift: (..., 2) rigid shift of the pattern in (u, v) [m]; zeros
            if None.

    Returns:
        ``(fab_bias, fab_shape)``, each (..., 3).
    """
    d_all = jnp.asarray(dot_offsets)
    dtype = jnp.result_type(d_all, jnp.float32)
    d_all = d_all.astype(dtype)
    c = jnp.asarray(DOT_UV - DOT_UV.mean(axis=0), dtype)  # (n, 2)
    mean = jnp.mean(d_all, axis=-2)
    shift = mean if mask_shift is None else mean + jnp.asarray(mask_shift, dtype)
    d = d_all - mean[..., None, :]
    scale = jnp.sum(c * d, axis=(-2, -1)) / jnp.sum(c * c)
    s_uv = jnp.sum(c * d, axis=-2) / jnp.sum(c * c, axis=0)  # (..., 2)
    aniso = 0.5 * jnp.abs(s_uv[..., 0] - s_uv[..., 1])
    jc = jnp.stack([-c[:, 1], c[:, 0]], axis=-1)  # c turned 90 deg: in-plane rotation
    rot = jnp.sum(jc * d, axis=(-2, -1)) / jnp.sum(jc * jc)
    resid = d - scale[..., None, None] * c - rot[..., None, None] * jc
    rho = jnp.sqrt(jnp.mean(jnp.sum(resid * resid, axis=-1), axis=-1))
    fab_bias = jnp.concatenate([shift, jnp.zeros(shift.shape[:-1] + (1,), dtype)], axis=-1)
    return fab_bias, jnp.stack([scale, aniso, rho], axis=-1)


# ---------------------------------------------------------------------------
# The dot-level model: what the pipeline's planar pose solver makes of the dots
# ---------------------------------------------------------------------------
def dot_image_points(p_c, u_c, v_c, dot_offsets=None, mask_shift=None):
    """Normalised image coordinates ``(x / z, y / z)`` of a target's dot centres.

    Args:
        p_c: Target centre in the camera frame (3,) [m].
        u_c: Target u axis in the camera frame (3,).
        v_c: Target v axis in the camera frame (3,).
        dot_offsets: (n_dots, 2) placement errors of the dots in (u, v) [m]
            (:data:`DOT_UV` order); zeros if None.
        mask_shift: (2,) shift of the whole mask in (u, v) [m]; zeros if None.

    Returns:
        (n_dots, 2) normalised image points (pixels = f * these + principal point).
    """
    p_c = jnp.asarray(p_c)
    dtype = jnp.result_type(p_c, jnp.float32)
    uv = jnp.asarray(DOT_UV, dtype)
    if dot_offsets is not None:
        uv = uv + jnp.asarray(dot_offsets, dtype)
    if mask_shift is not None:
        uv = uv + jnp.asarray(mask_shift, dtype)
    pts = p_c + uv[:, 0:1] * jnp.asarray(u_c, dtype) + uv[:, 1:2] * jnp.asarray(v_c, dtype)
    return pts[:, :2] / pts[:, 2:3]


def _normalise_isotropic(d):
    """Hartley normalisation of 2-D points: ``(normalised points, T, T^-1)``."""
    n = d.shape[0]
    m = jnp.mean(d, axis=0)
    c = d - m
    beta = jnp.sqrt(2.0 * n / jnp.maximum(jnp.sum(c * c), float_tiny(d)))
    one, zero = jnp.ones((), d.dtype), jnp.zeros((), d.dtype)
    t = jnp.array([[1.0 / beta, zero, m[0]], [zero, 1.0 / beta, m[1]], [zero, zero, one]])
    ti = jnp.array([[beta, zero, -beta * m[0]], [zero, beta, -beta * m[1]], [zero, zero, one]])
    return c * beta, t, ti


def _homography(obj, img):
    """Planar homography from model (u, v) to normalised image points.

    The direct least-squares estimate of Harker and O'Leary on isotropically
    normalised data, the estimator OpenCV's IPPE uses: the last row of H is the
    eigenvector of the smallest eigenvalue of a reduced 3x3 system, the rest
    follows linearly. Returns H with ``H[2, 2] = 1``.
    """
    a, _, tai = _normalise_isotropic(obj)
    b, tb, _ = _normalise_isotropic(img)
    c1, c2 = -b[:, 0] * a[:, 0], -b[:, 0] * a[:, 1]
    c3, c4 = -b[:, 1] * a[:, 0], -b[:, 1] * a[:, 1]
    m1, m2, m3, m4 = jnp.mean(c1), jnp.mean(c2), jnp.mean(c3), jnp.mean(c4)
    mx = jnp.stack([c1 - m1, c2 - m2, -b[:, 0]], axis=-1)
    my = jnp.stack([c3 - m3, c4 - m4, -b[:, 1]], axis=-1)
    pp = jnp.linalg.solve(a.T @ a, a.T)  # (2, n)
    bx, by = pp @ mx, pp @ my  # (2, 3)
    d = jnp.concatenate([mx - a @ bx, my - a @ by], axis=0)
    _, vecs = jnp.linalg.eigh(d.T @ d)
    h789 = vecs[:, 0]  # smallest eigenvalue first
    h12, h45 = -bx @ h789, -by @ h789
    h3 = -(m1 * h789[0] + m2 * h789[1])
    h6 = -(m3 * h789[0] + m4 * h789[1])
    h = jnp.array([[h12[0], h12[1], h3], [h45[0], h45[1], h6], [h789[0], h789[1], h789[2]]])
    h = tb @ h @ tai
    return h / h[2, 2]


def _rotate_to_z(a):
    """Rotation taking the unit vector along ``a`` to +z (the sphere's shortest turn)."""
    a = a / jnp.linalg.norm(a)
    ax, ay, az = a[0], a[1], a[2]
    d = 1.0 / (1.0 + az)  # a points toward +z here (a ray in front of the camera)
    return jnp.array([[1.0 - ax * ax * d, -ax * ay * d, -ax],
                      [-ax * ay * d, 1.0 - ay * ay * d, -ay],
                      [ax, ay, 1.0 - (ax * ax + ay * ay) * d]])


def _ippe_rotations(jac, v):
    """The two rotations IPPE reads off the homography's Jacobian at the model origin.

    Infinitesimal plane-based pose estimation (Collins and Bartoli 2014): with
    ``jac`` the 2x2 Jacobian of the homography at the origin and ``v`` the
    origin's normalised image point, the first two columns of the rotation
    follow in closed form up to the sign of their z components, which is the
    planar two-fold ambiguity.
    """
    rv = _rotate_to_z(jnp.array([v[0], v[1], jnp.ones((), v.dtype)])).T
    b = jnp.array([[rv[0, 0] - v[0] * rv[2, 0], rv[0, 1] - v[0] * rv[2, 1]],
                   [rv[1, 0] - v[1] * rv[2, 0], rv[1, 1] - v[1] * rv[2, 1]]])
    a = jnp.linalg.solve(b, jac)
    ata = a @ a.T
    gamma = jnp.sqrt(0.5 * (ata[0, 0] + ata[1, 1]
                            + jnp.sqrt((ata[0, 0] - ata[1, 1]) ** 2 + 4.0 * ata[0, 1] ** 2)))
    r = a / gamma
    tiny = float_tiny(r)
    b0 = jnp.sqrt(jnp.maximum(1.0 - r[0, 0] ** 2 - r[1, 0] ** 2, tiny))
    b1 = jnp.sqrt(jnp.maximum(1.0 - r[0, 1] ** 2 - r[1, 1] ** 2, tiny))
    b1 = jnp.where(-r[0, 0] * r[0, 1] - r[1, 0] * r[1, 1] < 0.0, -b1, b1)
    det = r[0, 0] * r[1, 1] - r[0, 1] * r[1, 0]

    def full(s):
        c0 = jnp.array([r[0, 0], r[1, 0], s * b0])
        c1 = jnp.array([r[0, 1], r[1, 1], s * b1])
        c2 = jnp.array([s * (b1 * r[1, 0] - b0 * r[1, 1]), s * (b0 * r[0, 1] - b1 * r[0, 0]), det])
        return rv @ jnp.stack([c0, c1, c2], axis=-1)

    return full(1.0), full(-1.0)


def _plane_translation(obj, img, rot):
    """Least-squares translation of a planar pose given its rotation (linear in t)."""
    n = obj.shape[0]
    pr = obj[:, 0:1] * rot[:, 0] + obj[:, 1:2] * rot[:, 1]  # (n, 3) rotated model points
    zeros, ones = jnp.zeros(n, obj.dtype), jnp.ones(n, obj.dtype)
    rows = jnp.concatenate([jnp.stack([ones, zeros, -img[:, 0]], axis=-1),
                            jnp.stack([zeros, ones, -img[:, 1]], axis=-1)], axis=0)
    rhs = jnp.concatenate([img[:, 0] * pr[:, 2] - pr[:, 0], img[:, 1] * pr[:, 2] - pr[:, 1]])
    return jnp.linalg.solve(rows.T @ rows, rows.T @ rhs)


def planar_pose_branches(img):
    """Both IPPE poses of the nominal dot pattern (see :func:`planar_pose`).

    Args:
        img: (n_dots, 2) normalised image points of the dots.

    Returns:
        ``(t_a, e_a, t_b, e_b)``: each branch's target centre in the camera
        frame (3,) [m] and RMS reprojection error (normalised units). The
        pipeline keeps the branch of the smaller error; when the two errors
        are close (a fabricated pattern seen nearly face-on) centroid noise
        decides, and the kept position jumps by the branches' separation.
    """
    img = jnp.asarray(img)
    dtype = jnp.result_type(img, jnp.float32)
    img = img.astype(dtype)
    uv = jnp.asarray(DOT_UV, dtype)
    centroid = jnp.mean(uv, axis=0)
    obj = uv - centroid
    h = _homography(obj, img)
    jac = jnp.array([[h[0, 0] - h[2, 0] * h[0, 2], h[0, 1] - h[2, 1] * h[0, 2]],
                     [h[1, 0] - h[2, 0] * h[1, 2], h[1, 1] - h[2, 1] * h[1, 2]]])
    n = obj.shape[0]

    def solve(rot):
        t = _plane_translation(obj, img, rot)
        pts = obj[:, 0:1] * rot[:, 0] + obj[:, 1:2] * rot[:, 1] + t
        e = pts[:, :2] / pts[:, 2:3] - img
        # Back to the model frame: the canonical origin is the dot centroid.
        return t - rot[:, :2] @ centroid, jnp.sqrt(jnp.sum(e * e) / (2.0 * n))

    ra, rb = _ippe_rotations(jac, h[:2, 2])
    ta, ea = solve(ra)
    tb, eb = solve(rb)
    return ta, ea, tb, eb


def planar_pose(img):
    """The pipeline's planar pose of the nominal dot pattern from normalised image points.

    A pure-JAX transcription of the estimator :mod:`asal_batch.vision.pipeline`
    calls (``cv2.solvePnPGeneric`` with ``SOLVEPNP_IPPE``): the model is
    centred on its dot centroid, the homography estimated (:func:`_homography`),
    both IPPE rotations read off it, each given its least-squares translation,
    and the pose of the smaller reprojection error kept. Fed the exact images
    of a fabricated target's dots it returns what the pipeline would report
    from perfect centroids, so fabrication errors become pose errors the way
    the real estimator turns them, without a rendered image.

    Args:
        img: (n_dots, 2) normalised image points of the dots, :data:`DOT_UV` order.

    Returns:
        ``(position, rms)``: the target centre (the model origin) in the camera
        frame (3,) [m] and the RMS reprojection error of the kept pose in
        normalised units, as OpenCV reports it (``sqrt(sum |e_i|^2 / (2 n))``;
        multiply by f for pixels).
    """
    ta, ea, tb, eb = planar_pose_branches(img)
    first = ea <= eb
    return jnp.where(first, ta, tb), jnp.where(first, ea, eb)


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
    towards = _normal_towards_camera(centre_c, jnp.asarray(u_c, centre_c.dtype), jnp.asarray(v_c, centre_c.dtype))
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
        log_e_peak: log exposure of its brightest dot; None: ``log_e``.
        f_px: Focal length [px].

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


# ---------------------------------------------------------------------------
# Geometry helpers
# ---------------------------------------------------------------------------
def target_angles(n_cam, u_cam):
    """(roll, pitch, yaw) of a target in the camera frame [rad].

    Zero when the target faces the camera squarely (normal along -z) with u
    along the image x axis. The names follow the tool frame the camera is
    mounted in (paper §3: roll about the range axis = camera z, pitch about
    the end-effector length = camera x, yaw about the plane normal = camera y).

    Args:
        n_cam: Target normal in the camera frame (..., 3).
        u_cam: Target u axis in the camera frame (..., 3).

    Returns:
        Angles (..., 3): roll = in-image angle of u (atan2(u_y, u_x)); pitch =
        tilt of the normal about camera x (atan2(n_y, -n_z)); yaw = tilt about
        camera y (atan2(-n_x, -n_z)).
    """
    roll = jnp.arctan2(u_cam[..., 1], u_cam[..., 0])
    pitch = jnp.arctan2(n_cam[..., 1], -n_cam[..., 2])
    yaw = jnp.arctan2(-n_cam[..., 0], -n_cam[..., 2])
    return jnp.stack([roll, pitch, yaw], axis=-1)


def wrap_angle(a):
    """Wrap angles to (-pi, pi]."""
    return jnp.arctan2(jnp.sin(a), jnp.cos(a))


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
    uv = jnp.asarray(DOT_UV, dtype=centre_c.dtype)
    dots = centre_c + uv[:, :1] * u_c + uv[:, 1:] * v_c  # (n_dots, 3)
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
def observe(
    params: NoiseModelParams,
    key,
    cam_pos,
    cam_rot,
    target: TargetView,
    intensity,
    intr: CameraIntrinsics,
    fab_bias=None,
    shadow_scale=1.0,
    fab_shape=None,
    dot_offsets=None,
    mask_shift=None,
) -> ImageObservation:
    """Simulate the pose estimator on one image of one target.

    Args:
        params: Model parameters.
        key: PRNG key of this image.
        cam_pos: Camera optical centre in world (3,) [m].
        cam_rot: Camera rotation (3, 3), columns = OpenCV camera axes in world.
        target: The target's true pose in world (each field (3,)).
        intensity: Relative light intensity (1.0 = fixed level suiting 12 in;
            see :func:`variable_intensity`).
        intr: Camera intrinsics.
        fab_bias: Effective fabrication bias of this target (dot-location
            errors, mask shift) in the target frame (u, v, normal) (3,) [m];
            zeros if None.
        shadow_scale: Multiplier of the shadow bias (1.0 = default model;
            0 switches shadows off).
        fab_shape: Fabrication shape terms ``(s, a, rho)`` of this target
            (3,) (:func:`fabrication_terms`): add noise growing with ``rho``
            (``fab_noise_*_gain``), scale the estimate by ``1 - fab_scale_gain
            * s - fab_aniso_gain * a - fab_residual_range_gain * rho / extent
            - fab_residual_range_quad_gain * (rho / extent)^2``
            and reject the
            pattern with probability ``1 - fit_probability(rho)``. None (the
            default) leaves all of it out: the model as it was before them.
        dot_offsets: Per-dot placement errors of this target (n_dots, 2) in
            (u, v) [m], for the dot-level model (``params.dot_model`` = 1,
            see :func:`dot_level_position`); None: that model sees a perfect
            target. With ``dot_model`` = 0 they are not used.
        mask_shift: Mask shift of this target (2,) in (u, v) [m], for the
            dot-level model; None: none.

    Returns:
        The :class:`ImageObservation`.
    """
    k_lit, k_bleed, k_pix, k_outlier, k_flip, k_angle = jax.random.split(key, 6)
    dtype = jnp.result_type(jnp.asarray(cam_pos), jnp.float32)
    cam_pos = jnp.asarray(cam_pos, dtype)
    cam_rot = jnp.asarray(cam_rot, dtype)
    centre_w = jnp.asarray(target.centre, dtype)
    u_w = jnp.asarray(target.u, dtype)
    v_w = jnp.asarray(target.v, dtype)
    n_w = jnp.asarray(target.normal, dtype)
    fab = jnp.zeros(3, dtype) if fab_bias is None else jnp.asarray(fab_bias, dtype)
    tiny = float_tiny(cam_pos)

    centre_c = world_to_camera(centre_w, cam_pos, cam_rot)
    u_c = vector_to_camera(u_w, cam_rot)
    v_c = vector_to_camera(v_w, cam_rot)
    n_c = vector_to_camera(n_w, cam_rot)
    r = jnp.maximum(jnp.linalg.norm(centre_c), tiny)
    ray = centre_c / r

    in_view, cos_view = visibility(params, centre_c, u_c, v_c, n_c, intr)

    # -- lighting ---------------------------------------------------------------
    expo = exposure_terms(params, centre_c, u_c, v_c, intensity)
    log_e = expo.centre
    # The size term is 0 * finite with the default exponent: p_bleed unchanged.
    p_lit, p_bleed = detection_probabilities(params, expo.lit, log_image_scale(centre_c, intr.f_px), expo.bleed,
                                             expo.peak)
    lit = jax.random.uniform(k_lit, dtype=dtype) < p_lit
    bled = jax.random.uniform(k_bleed, dtype=dtype) < p_bleed
    detected = in_view & lit & ~bled

    # -- biases (world frame, then camera) ------------------------------------
    fab_w = params.fab_gain * (fab[0] * u_w + fab[1] * v_w + fab[2] * n_w)
    # Shadow: shift ~ gain * tan(incidence) away from the light ring centre
    # (the optical centre). tan(inc) * unit(in-plane dir) equals the in-plane
    # part of (target - light) divided by its normal part, so no unit vector of
    # a possibly zero in-plane direction is formed. The normal part is floored
    # at the maximum viewing angle: beyond it the target is out of view anyway.
    to_light = cam_pos - centre_w
    along_n = jnp.dot(to_light, n_w)
    in_plane_away = -(to_light - along_n * n_w)
    cos_floor = jnp.cos(jnp.deg2rad(params.max_view_angle_deg))
    denom = jnp.maximum(along_n, jnp.maximum(jnp.linalg.norm(to_light) * cos_floor, tiny))
    shadow_w = params.shadow_gain * shadow_scale * in_plane_away / denom
    mean_c = centre_c + vector_to_camera(fab_w + shadow_w, cam_rot)

    # -- camera noise -------------------------------------------------------------
    # Lateral: pixel noise on the centre's image, scaled by depth / f. Range:
    # relative scale error of the pattern, sigma_z / z = s_r * z / (f * extent),
    # applied to the whole vector (depth error slides the point along its ray).
    # The extent shrinks with foreshortening (apparent area ~ cos(view)).
    depth = jnp.abs(mean_c[2])
    sigma_lat = params.pixel_sigma_px * depth / intr.f_px
    extent = TARGET_EXTENT * jnp.sqrt(jnp.clip(cos_view, jnp.maximum(cos_floor, tiny), 1.0))
    rel_sigma_z = params.pixel_sigma_range_px * depth / (intr.f_px * extent)
    # Extra power of range (exponents 0 by default: a factor of exactly 1).
    depth_rel = jnp.maximum(depth, tiny) / LIGHT_REF_RANGE
    sigma_lat = sigma_lat * depth_rel ** params.pixel_sigma_exponent
    rel_sigma_z = rel_sigma_z * depth_rel ** params.pixel_sigma_range_exponent
    scale = jnp.where(
        jax.random.uniform(k_outlier, dtype=dtype) < params.outlier_prob, params.outlier_scale, 1.0
    )
    eps = jax.random.normal(k_pix, (3,), dtype) * scale
    lateral = jnp.stack([sigma_lat * eps[0], sigma_lat * eps[1], jnp.zeros((), dtype)])
    position = (mean_c + lateral) * (1.0 + rel_sigma_z * eps[2])
    position_sigma = jnp.stack([sigma_lat, sigma_lat, rel_sigma_z * depth])
    detected_optics = detected
    if fab_shape is not None:
        # Static branch: without shape terms the original model is untouched
        # (same draws, same numbers). Their draws take keys folded off the
        # image key with large constants: with threefry_partitionable (JAX's
        # default) fold_in(key, i) equals split(key, n)[i], so small i would
        # replay the bleed and pixel-noise draws above.
        shape = jnp.asarray(fab_shape, dtype)
        eps_f = jax.random.normal(jax.random.fold_in(key, _FAB_NOISE_STREAM), (3,), dtype)
        lat_f = params.fab_noise_lateral_gain * shape[2]
        rel_f = params.fab_noise_range_gain * shape[2] / extent
        position = (position + jnp.stack([lat_f * eps_f[0], lat_f * eps_f[1], jnp.zeros((), dtype)])) * (
            1.0 + rel_f * eps_f[2]
        )
        position = position * (
            1.0 - params.fab_scale_gain * shape[0] - params.fab_aniso_gain * shape[1]
            - params.fab_residual_range_gain * shape[2] / extent
            - params.fab_residual_range_quad_gain * (shape[2] / extent) ** 2
        )
        position_sigma = jnp.sqrt(position_sigma**2 + jnp.stack([lat_f, lat_f, rel_f * depth]) ** 2)
        p_fit = fit_probability(params, shape[2], depth, intr.f_px)
        fit_ok = jax.random.uniform(jax.random.fold_in(key, _FAB_FIT_STREAM), dtype=dtype) < p_fit
        detected = detected & fit_ok
    # Dot-level model: switched by the (traced) flag, so a parameter set can
    # switch it without a new trace. A lax.cond, so that with dot_model = 0 its
    # planar-pose solve is not run at all (under a vmap over parameter sets it
    # becomes a select of both); the outputs above are then untouched.
    def dot_level(_):
        pos_d, sigma_d, fit_d = dot_level_position(params, key, centre_c, u_c, v_c, dot_offsets, mask_shift,
                                                   log_e, intr.f_px, expo.peak)
        return pos_d + vector_to_camera(shadow_w, cam_rot), sigma_d, detected_optics & fit_d

    position, position_sigma, detected = jax.lax.cond(
        params.dot_model > 0.5, dot_level, lambda _: (position, position_sigma, detected), None)

    # -- angles ---------------------------------------------------------------
    true_angles = target_angles(n_c, u_c)
    # Planar two-fold ambiguity: the normal mirrored about the line of sight.
    n_mirror = 2.0 * jnp.dot(n_c, ray) * ray - n_c
    flip = jax.random.uniform(k_flip, dtype=dtype) < params.flip_prob
    n_seen = jnp.where(flip, n_mirror, n_c)
    angle_noise = jax.random.normal(k_angle, (3,), dtype) * jnp.deg2rad(params.angle_sigma_deg)
    angles = wrap_angle(target_angles(n_seen, u_c) + angle_noise)

    return ImageObservation(
        in_view=in_view,
        exposure=jnp.exp(log_e),
        lit=lit,
        bled=bled,
        detected=detected,
        position=position,
        angles=angles,
        p_lit=p_lit,
        p_bleed=p_bleed,
        true_position=centre_c,
        true_angles=true_angles,
        position_sigma=position_sigma,
    )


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

    Returns:
        The :class:`Selection`.
    """
    obs = observe_candidates(params, key, cam_pos, cam_rot, candidates, intensity, intr, fab_bias, shadow_scale,
                             fab_shape, dot_offsets, mask_shift)
    return choose_target(obs, candidates, pattern_ok, ee_midpoint)


def observe_candidates(params: NoiseModelParams, key, cam_pos, cam_rot, candidates: TargetView, intensity,
                       intr: CameraIntrinsics, fab_bias=None, shadow_scale=1.0, fab_shape=None, dot_offsets=None,
                       mask_shift=None) -> ImageObservation:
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
                       dots_k, mask_k)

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
