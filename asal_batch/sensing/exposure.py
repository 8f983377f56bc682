"""Lighting of a target image and what it decides: lit, bled (paper §7), pure JAX.

The five lights in the camera housing give an exposure ``E = intensity *
(r_ref / r)^2 * cos(theta_off)^n_beam``; ``r_ref`` is the VAP range (12 in),
where intensity 1.0 is the fixed level that suits it (:func:`log_exposure`),
or, with ``exposure_model`` = 1, the exposure of each dot under the housing's
spotlights and the room light (:func:`dot_log_exposures`). Under-lit targets
(``E`` low, e.g. far off the beam axis) are missed; over-lit ones saturate the
CCD and the dots bleed together, which fails the identification
(:func:`detection_probabilities`). With one fixed level that suits 12 in,
bleeding sets in as the range closes and is nearly certain at 5.75 in;
:func:`variable_intensity` (the paper's fix) keeps ``E`` near 1. How the
bleeding thresholds move with the pattern's image size follows the bloom's
reach (:func:`bloom_threshold_factor`).

A failed lamp (paper §6: identification failed "only when the illumination
system on the end-effector failed") removes its share of the housing's light:
every exposure function takes ``lamps``, the output of each of the housing's
``LIGHTS_PER_HOUSING`` lamps (1 working, 0 failed; None: all working). With
``exposure_model`` = 1 each lamp's own spotlight drops out of the dot's
radiance (the room light stays); the target-level exposure of
``exposure_model`` = 0 has no lamp geometry (the ring of 0.6 in radius is small
against the 5.75-12 in ranges), so there the intensity is scaled by the share
of the light that still shines (:func:`housing_share`). Both are written so
that with every lamp working the result is bit-identical to the model without
lamps (``tests/test_lamps_masks.py`` checks it for the default and the
calibrated parameters).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asal_batch import constants as C
from asal_batch.sensing.numerics import float_tiny
from asal_batch.sensing.params import NoiseModelParams
from asal_batch.sensing.target import (
    BLEED_GAP,
    BLEED_PAIR,
    DOT_RADIUS,
    DOT_UV,
    normal_towards_camera,
    pattern_points,
)

# ---------------------------------------------------------------------------
# Quantities derived from constants.py (not parameters: they are the hardware)
# ---------------------------------------------------------------------------
#: Reference range of the lighting: the VAP, where intensity 1.0 suits [m].
LIGHT_REF_RANGE = C.VAP_RANGE_IN * C.INCH
#: Reference image scale of the bleeding threshold: f / r of the 12 mm lens at
#: the VAP [px/m] (see ``NoiseModelParams.exposure_bleed_size_exponent``).
SIZE_REF = C.focal_px(C.DEFAULT_LENS) / LIGHT_REF_RANGE
#: Housing lights in the camera frame (OpenCV axes): a ring of radius
#: ``LIGHT_RING_RADIUS_IN`` in the lens plane, every lamp pointing along the
#: optical axis (:mod:`asal_batch.vision.scene` puts them there).
_RING_ANGLES = 2.0 * np.pi * np.arange(C.LIGHTS_PER_HOUSING) / C.LIGHTS_PER_HOUSING
HOUSING_LIGHTS_CAM = C.LIGHT_RING_RADIUS_IN * C.INCH * np.stack(
    [-np.cos(_RING_ANGLES), -np.sin(_RING_ANGLES), np.zeros_like(_RING_ANGLES)], axis=1)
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
_PAIR_VEC = DOT_UV[BLEED_PAIR[1]] - DOT_UV[BLEED_PAIR[0]]
_PAIR_DIR = _PAIR_VEC / np.linalg.norm(_PAIR_VEC)
PAIR_REACH_RADII = float(BLEED_GAP / (2.0 * DOT_RADIUS)
                         * math.sqrt(_PAIR_DIR[0] ** 2 + (_PAIR_DIR[1] / BLOOM_COLUMN_STRETCH) ** 2))


class Exposures(NamedTuple):
    """The log exposures of one target image (:func:`exposure_terms`).

    Attributes:
        centre: Of the target's centre (the centroid noise).
        lit: Of its dimmest dot (whether it is lit).
        bleed: Of the dimmer of its closest pair of dots (bleeding).
        peak: Of its brightest dot (the saturated-dot terms).
    """

    centre: jnp.ndarray
    lit: jnp.ndarray
    bleed: jnp.ndarray
    peak: jnp.ndarray


# ---------------------------------------------------------------------------
# Exposure
# ---------------------------------------------------------------------------
def lamp_loss(lamps, dtype=jnp.float32):
    """Share of each lamp's light that is lost: ``1 - lamps`` (0 where it works).

    Args:
        lamps: Output of each housing lamp (..., ``LIGHTS_PER_HOUSING``), 1 working,
            0 failed; None: all working.
        dtype: Float dtype of the result.

    Returns:
        The lost share per lamp, same shape, or None for ``lamps`` None.
    """
    if lamps is None:
        return None
    return 1.0 - jnp.asarray(lamps, dtype)


def housing_share(lamps, dtype=jnp.float32):
    """Share of the housing's light that still shines: ``1 - mean(1 - lamps)`` (1 if None).

    Written through the lost share so that with every lamp working the factor is
    exactly 1 (the exposures are then bit-identical to those without lamps).

    Args:
        lamps: Output of each housing lamp (..., ``LIGHTS_PER_HOUSING``); None: all working.
        dtype: Float dtype of the result.

    Returns:
        The share, shape (...), or the Python float 1.0 for ``lamps`` None.
    """
    if lamps is None:
        return 1.0
    return 1.0 - jnp.mean(lamp_loss(lamps, dtype), axis=-1)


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


def log_exposure(params: NoiseModelParams, p_cam, intensity, lamps=None):
    """Natural log of the exposure of a target image.

    ``E = intensity * share * (r_ref / r)^2 * cos(theta_off)^n_beam`` with
    ``r`` the camera-to-target distance, ``theta_off`` the angle of the target
    off the optical axis (the lights point along it) and ``share`` the housing's
    light that still shines (:func:`housing_share`: a failed lamp takes its
    fifth; the lamps are taken at the optical centre). Computed in log space so
    that a target behind the camera, or a dark housing, gives a very negative,
    finite value.

    Args:
        params: Model parameters.
        p_cam: Target centre in the camera frame (..., 3) [m].
        intensity: Relative light intensity (1.0 = fixed level suiting 12 in).
        lamps: Output of each housing lamp (``LIGHTS_PER_HOUSING``,), 1 working,
            0 failed; None: all working.

    Returns:
        log(E), shape (...).
    """
    p = jnp.asarray(p_cam)
    tiny = float_tiny(p)
    r = jnp.maximum(jnp.linalg.norm(p, axis=-1), tiny)
    cos_off = jnp.maximum(p[..., 2] / r, tiny)
    light = jnp.asarray(intensity, p.dtype)
    if lamps is not None:
        light = light * housing_share(lamps, p.dtype)
    return (
        jnp.log(jnp.maximum(light, tiny))
        + 2.0 * jnp.log(LIGHT_REF_RANGE / r)
        + params.beam_exponent * jnp.log(cos_off)
    )


def _dot_radiance(q, n_t, intensity, lamps=None):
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
        lamps: Output of each housing lamp (``LIGHTS_PER_HOUSING``,); None: all working.

    Returns:
        Radiance, shape (...).
    """
    ring = jnp.asarray(HOUSING_LIGHTS_CAM, q.dtype)
    d = q[..., None, :] - ring  # lamp -> dot, (..., lamps, 3)
    dist = jnp.maximum(jnp.linalg.norm(d, axis=-1), float_tiny(q))
    cos_spot = d[..., 2] / dist
    spot = jnp.where(cos_spot > math.cos(math.radians(C.LIGHT_CUTOFF_DEG)),
                     jnp.maximum(cos_spot, 0.0) ** C.LIGHT_EXPONENT, 0.0)
    if lamps is not None:
        # Each lamp's beam times its output (a failed lamp's is 0). Applied to the beam
        # factor: scaling the finished products instead let XLA reorder the sum, and the
        # all-working model was then no longer bit-identical to the one without lamps.
        spot = spot * jnp.asarray(lamps, q.dtype)
    a0, a1, a2 = C.LIGHT_ATTENUATION
    att = 1.0 / (a0 + a1 * dist + a2 * dist * dist)
    lambert = jnp.maximum(-jnp.sum(d * n_t[..., None, :], axis=-1) / dist, 0.0)
    housing = C.LIGHT_DIFFUSE_AT_UNIT_INTENSITY * jnp.sum(spot * att * lambert, axis=-1)
    room = C.ROOM_LIGHT_DIFFUSE * jnp.maximum(-n_t[..., 2], 0.0) + C.ROOM_LIGHT_AMBIENT
    return jnp.asarray(intensity, q.dtype) * housing + room


def reference_radiance(dtype=jnp.float32):
    """Radiance of exposure 1: a dot facing the camera on its axis at the VAP range, intensity 1.

    Args:
        dtype: Float dtype of the result.

    Returns:
        The radiance (0-d), in :func:`dot_log_exposures`' units.
    """
    return _dot_radiance(jnp.array([0.0, 0.0, LIGHT_REF_RANGE], dtype), jnp.array([0.0, 0.0, -1.0], dtype), 1.0)


def dot_log_exposures(centre_c, u_c, v_c, intensity, lamps=None):
    """log exposure of each dot under the housing and room lights (``exposure_model`` = 1).

    Normalised so that a target facing the camera on its axis at the VAP
    range, at intensity 1, has exposure 1 (as :func:`log_exposure`).

    Args:
        centre_c: Target centre in the camera frame (3,) [m].
        u_c: Target u axis in the camera frame (3,).
        v_c: Target v axis in the camera frame (3,).
        intensity: Relative housing light intensity.
        lamps: Output of each housing lamp (``LIGHTS_PER_HOUSING``,), 1 working,
            0 failed; None: all working (the reference stays all working).

    Returns:
        ``(log_e_dots, log_e_centre)``: (n_dots,) and ().
    """
    centre_c = jnp.asarray(centre_c)
    dtype = centre_c.dtype
    u_c, v_c = jnp.asarray(u_c, dtype), jnp.asarray(v_c, dtype)
    n_t = normal_towards_camera(centre_c, u_c, v_c)
    q = pattern_points(centre_c, u_c, v_c, jnp.asarray(DOT_UV, dtype))
    ref = reference_radiance(dtype)
    tiny = float_tiny(centre_c)
    log_dots = jnp.log(jnp.maximum(_dot_radiance(q, jnp.broadcast_to(n_t, q.shape), intensity, lamps), tiny)
                       / ref)
    log_centre = jnp.log(jnp.maximum(_dot_radiance(centre_c, n_t, intensity, lamps), tiny) / ref)
    return log_dots, log_centre


def exposure_terms(params: NoiseModelParams, centre_c, u_c, v_c, intensity, lamps=None):
    """The exposures the lighting terms use (see ``NoiseModelParams.exposure_model``).

    Args:
        params: Model parameters.
        centre_c: Target centre in the camera frame (3,) [m].
        u_c: Target u axis in the camera frame (3,).
        v_c: Target v axis in the camera frame (3,).
        intensity: Relative housing light intensity.
        lamps: Output of each housing lamp (``LIGHTS_PER_HOUSING``,), 1 working,
            0 failed; None: all working. A failed lamp removes its spotlight
            (``exposure_model`` = 1) or its share of the intensity (0).

    Returns:
        :class:`Exposures` (log exposures): of the target (centroid noise),
        of its dimmest dot (lit), of the dimmer of its closest pair
        (bleeding) and of its brightest dot (saturated-dot terms). With
        ``exposure_model`` = 0 all four are :func:`log_exposure` of the centre.
    """
    simple = log_exposure(params, centre_c, intensity, lamps)

    def housing(_):
        log_dots, log_centre = dot_log_exposures(centre_c, u_c, v_c, intensity, lamps)
        bleed = jnp.minimum(log_dots[BLEED_PAIR[0]], log_dots[BLEED_PAIR[1]])
        return Exposures(log_centre, jnp.min(log_dots), bleed, jnp.max(log_dots))

    # lax.cond: the per-dot lighting is not computed for exposure_model = 0.
    return jax.lax.cond(params.exposure_model > 0.5, housing, lambda _: Exposures(simple, simple, simple, simple),
                        None)


# ---------------------------------------------------------------------------
# Lit and bled
# ---------------------------------------------------------------------------
def detection_probabilities(params: NoiseModelParams, log_e, log_size=None, log_e_bleed=None, log_e_peak=None):
    """Probabilities of being lit enough and of bleeding, from log-exposure.

    Args:
        params: Model parameters.
        log_e: log(exposure), any shape.
        log_size: ``log(s / s_ref)`` of the pattern's image scale (see
            :func:`log_image_scale`), or None: the bleeding thresholds do not
            depend on the image scale.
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
