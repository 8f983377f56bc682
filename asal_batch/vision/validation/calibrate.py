"""Maximum-likelihood calibration of the statistical camera model on rendered images.

The batch runs draw pose estimates from :mod:`asal_batch.sensing.noise`; this
module fits that model's parameters to what the real image pipeline
(:mod:`asal_batch.vision.pipeline`) reports on rendered images of the same
scene, so that the thousands of cheap episodes inherit the pipeline's accuracy
and failure rates (DESIGN.md: "validation is a comparison of two runs that
differ only in the sensor").

Data
----
A table (pandas DataFrame), one row per rendered image, with the columns of
:data:`REQUIRED_COLUMNS` (SI units; :mod:`asal_batch.vision.validation.validate` writes it as
``images.csv``): the true target centre ``p`` and axes ``u, v, n`` in the
camera frame (OpenCV axes), the light intensity, the lens, the per-dot
fabrication offsets and mask shift the rendered target carried, whether the
pipeline reported a pose for the correct ("own") target, and its estimate.

Likelihood
----------
For image ``i`` let ``(b_i, (s_i, a_i, rho_i)) = fabrication_terms(dots_i,
mask_i)`` (:func:`asal_batch.sensing.noise.fabrication_terms`), ``f_i`` the
focal length, ``z_i`` the depth and ``e_i = est_i - p_i`` the pipeline's error.
The parameters ``theta`` are those of
:class:`~asal_batch.sensing.noise.NoiseModelParams`; the model quantities are
exactly those of :func:`~asal_batch.sensing.noise.observe`:

* mean:  ``m_i = p_i + fab_gain * (b_iu u_i + b_iv v_i) + shadow_i``,
  ``g_i = fab_scale_gain * s_i + fab_aniso_gain * a_i +
  fab_residual_range_gain * rho_i / extent + fab_residual_range_quad_gain *
  (rho_i / extent)^2``, and the error mean
  ``mu_i = (1 - g_i) m_i - p_i``;
* spreads: ``sigma_lat = pixel_sigma_px * z / f * (z / r_ref)^alpha``,
  ``r = pixel_sigma_range_px * z / (f * extent) * (z / r_ref)^beta`` (relative,
  along the ray), ``lam = fab_noise_lateral_gain * rho``, ``q =
  fab_noise_range_gain * rho / extent``; per camera axis ``k``:
  ``sigma_ik^2 = (1 - g_i)^2 ([k < 2] (sigma_lat^2 + lam^2) + m_ik^2 (r^2 + q^2))``
  (the model's range noise scales the whole vector, so it reaches x and y by
  ``m_ik / z``; the small products of two noises are dropped);
* detection and identification:
  ``P_i = V_i * p_lit(E_i) * (1 - p_bleed(E_i)) * p_fit(rho_i f_i / z_i)`` with
  ``V_i`` the model's visibility (0/1), ``E_i`` its exposure
  (:func:`~asal_batch.sensing.noise.log_exposure`) and ``p_lit``, ``p_bleed``
  of :func:`~asal_batch.sensing.noise.detection_probabilities` (the bleeding
  threshold scaled by ``(s_i / s_ref)^exposure_bleed_size_exponent``, ``s_i =
  f_i / |p_i|`` the image scale),
  ``p_fit`` of :func:`~asal_batch.sensing.noise.fit_probability`.

Dot-level model (``dot_model = 1``): the mean is the planar pose
(:func:`~asal_batch.sensing.noise.planar_pose`) of the exact images of the
fabricated dots plus the shadow, the per-axis std the centroid noise
(:func:`~asal_batch.sensing.noise.dot_sigma`) times the pose's sensitivity to
it, ``p_fit`` is taken on the pose's reprojection error, and the position term
is a two-component mixture: with probability ``Phi(-gap / (s |grad gap|))``
(``gap`` the two IPPE branches' reprojection-error difference) the other
branch's centre is the mean. The dots' apparent plane lies
``dot_plane_offset_m`` behind them (the model is linear in that fraction of a
millimetre: the planar pose's derivative with respect to it is precomputed),
and the outlier probability of an image grows once its brightest dot passes
``dot_outlier_exposure`` (``dot_saturated_outlier_prob``). With ``exposure_model = 1`` the
exposures are each dot's lighting by the housing lamps
(:func:`~asal_batch.sensing.noise.exposure_terms`): ``p_lit`` of the dimmest
dot, ``p_bleed`` of the closest pair and, independently, of the brightest dot
outgrowing the pipeline's size test (``exposure_oversize``); with
``bleed_reach_law = 1`` both thresholds scale with the dot's image size as the
bloom's reach (:func:`~asal_batch.sensing.noise.bloom_threshold_factor`).

With ``y_i = 1`` when the pipeline reported a pose for the own target (a
wrong target, a bled or under-lit pattern, a rejected fit all give 0)::

    NLL(theta) = - sum_i [ y_i log P_i + (1 - y_i) log(1 - P_i) ]
                 - sum_{i: y_i = 1} sum_{k in x, y, z} log N_k(e_ik)

with ``N_k`` the normal density of mean ``mu_ik`` and std ``sigma_ik``, or, when
the outlier probability ``pi_i`` is fitted or nonzero, the mixture
``(1 - pi) N(mu, sigma^2) + pi N(mu, (outlier_scale sigma)^2)``. The three axes
are treated as independent (per-axis Gaussian terms). Probabilities are
clipped to [1e-6, 1 - 1e-6].

Fitting: Adam (optax) on the mean NLL per image, over the parameters the data
identify (:func:`identifiable_parameters`; the others stay at their start
values). Positive parameters are fitted as logs, the logistic widths as the
log of their excess over a floor (:func:`width_floor`), the range exponents as they
are, the outlier probabilities as logits, a length of a fraction of a
millimetre (``dot_plane_offset_m``) in millimetres. Parameters whose default switches a
term off (a gain of 0, a rejection limit of 1e6 px) start from a value where
the likelihood has a gradient (:data:`FIT_START`).

Spread stage (dot-level model, tables with cells): the likelihood's Gaussian
core with a 5x tail is only an approximation of the rendered centroid errors,
and under it the maximum-likelihood noise terms need not reproduce each
cell's error spread, which is what the batch runs' tolerance margins depend
on. A second Adam stage therefore refines the noise and outlier parameters
(:data:`SPREAD_PARAMETERS`) on ``NLL + w * L_spread`` with ``L_spread`` the
mean over cells ``c`` and axes ``k`` of ``(log sd_ck(theta) - log
sd_ck(pipeline))^2`` (:func:`spread_loss`; ``sd_ck(theta)`` as the
validation report computes it) and ``w`` = :data:`SPREAD_WEIGHT`, chosen by
cross-validation over the fit ranges (:func:`cross_validate_spread_weight`).
The NLL term keeps the stage on parameters the images make likely; the
held-out cells stay the check.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asal_batch import constants as C
from asal_batch import sensing as N
from asal_batch.sensing.camera import CameraIntrinsics

#: Dots per target.
N_DOTS = len(C.TARGET_DOTS_IN)
#: Columns a calibration table must have (SI units, camera frame = OpenCV axes).
REQUIRED_COLUMNS = (
    ["true_x_m", "true_y_m", "true_z_m"]
    + [f"{a}_cam_{k}" for a in ("u", "v", "n") for k in "xyz"]
    + ["intensity", "lens", "detected", "est_x_m", "est_y_m", "est_z_m"]
    + [f"dot{j}_d{a}_m" for j in range(N_DOTS) for a in "uv"]
    + ["mask_du_m", "mask_dv_m"]
)
#: Optional columns and their defaults.
OPTIONAL_COLUMNS = {"shadow_scale": 0.0}

#: Parameters a calibration may fit, and how each is parameterised.
TRANSFORMS = {
    "pixel_sigma_px": "log",
    "pixel_sigma_range_px": "log",
    "pixel_sigma_exponent": "real",
    "pixel_sigma_range_exponent": "real",
    "outlier_prob": "logit",
    "outlier_scale": "log",
    "fab_gain": "log",
    "shadow_gain": "log",
    "fab_scale_gain": "log",
    "fab_aniso_gain": "log",
    "fab_fit_limit_px": "log",
    "fab_fit_width": "width",
    "fab_noise_lateral_gain": "log",
    "fab_noise_range_gain": "log",
    "fab_residual_range_gain": "log",
    "fab_residual_range_quad_gain": "log",
    "exposure_min": "log",
    "exposure_min_width": "width",
    "exposure_bleed": "log",
    "exposure_oversize": "log",
    "exposure_bleed_width": "width",
    "exposure_bleed_size_exponent": "real",
    "bleed_blur_px": "blur",
    "beam_exponent": "log",
    "dot_sigma_px": "log",
    "dot_sigma_exposure_exponent": "real",
    "dot_sigma_scale_exponent": "real",
    "dot_saturated_sigma_px": "log",
    "dot_saturation_exposure": "log",
    "dot_saturation_width": "width",
    "dot_saturated_column_ratio": "log",
    "dot_outlier_exposure": "log",
    "dot_plane_offset_m": "mm",
    "dot_saturated_outlier_prob": "logit",
    "dot_bloom_common_radial_px": "log",
    "dot_bloom_common_x_px": "log",
    "dot_bloom_common_y_px": "log",
    "dot_bloom_common_exposure": "log",
}
#: Start values for parameters whose default switches their term off (a gain
#: of 0 has no log, a limit of 1e6 px has no gradient). choice: round values
#: of the size the renders show.
FIT_START = {
    "dot_saturated_sigma_px": 0.05,
    "bleed_blur_px": 2.0,
    "fab_scale_gain": 1.0,  # depth from apparent size: the scale error is a range error
    "fab_aniso_gain": 0.3,
    "fab_fit_limit_px": 3.0,
    "fab_noise_lateral_gain": 0.1,
    "fab_noise_range_gain": 0.1,
    "fab_residual_range_gain": 0.05,
    "fab_residual_range_quad_gain": 1.0,
    "outlier_prob": 0.01,
    "dot_saturated_outlier_prob": 0.05,
    "shadow_gain": 0.005 * C.INCH,
}
#: Start of ``exposure_oversize`` relative to the start's ``exposure_bleed``.
OVERSIZE_START_RATIO = 1.1
#: Smallest logistic width a fit may reach (in log exposure or log residual).
#: choice: 0.05. With few images in the transition the classes separate and
#: the maximum-likelihood width collapses to 0 (a step: overconfident between
#: the cells it saw); 5 % is about the exposure scatter a cell's pose
#: perturbations give.
WIDTH_FLOOR = 0.05
#: Widths with a floor of their own. choice: 0.02 for the bleeding and the
#: saturation onsets of the housing-light exposure (``exposure_model`` = 1):
#: those exposures are the lit dots' own, per image, so a cell's pose scatter
#: is already in them, and the CCD blooms at a sharp charge level (fitted on
#: the rendered grid: about 0.026).
WIDTH_FLOORS = {"exposure_bleed_width": 0.02, "dot_saturation_width": 0.02}


def width_floor(name: str) -> float:
    """Smallest value a fitted logistic width may reach (:data:`WIDTH_FLOORS`, else :data:`WIDTH_FLOOR`)."""
    return WIDTH_FLOORS.get(name, WIDTH_FLOOR)
#: Clip of the detection probability inside the Bernoulli terms.
P_CLIP = 1e-6


class ImageBatch(NamedTuple):
    """The per-image inputs of the likelihood, as arrays (leading dim = images).

    Attributes:
        p: True target centre in the camera frame (n, 3) [m].
        u: Target u axis in the camera frame (n, 3).
        v: Target v axis (n, 3).
        n: Target outward normal (n, 3).
        intensity: Light intensity (n,).
        intr: Intrinsics per image (fields (n,)).
        fab_bias: ``fabrication_terms`` bias (n, 3) [m] (target frame).
        fab_shape: ``fabrication_terms`` shape terms (n, 3).
        dot_position: The planar pose's position from the exact images of
            the fabricated dots (:func:`~asal_batch.sensing.noise.planar_pose`)
            (n, 3) [m] (camera frame), for the dot-level model.
        dot_gain: Its sensitivity to centroid noise per camera axis and
            image axis (:func:`~asal_batch.sensing.noise.dot_pose_sensitivity`)
            (n, 3, 2).
        dot_rms: Its RMS reprojection error, normalised units (n,).
        dot_alt: The other IPPE branch's position (n, 3) [m].
        dot_gap: The branches' reprojection-error difference (n,), normalised.
        dot_gap_gain: Norm of that difference's gradient in the image points
            (n,): with centroid noise ``s`` (normalised) the pipeline keeps the
            other branch with probability ``Phi(-gap / (s * gain))``.
        dot_offset_gain: Derivative of ``dot_position`` with respect to
            ``dot_plane_offset_m`` (n, 3) (the offset is a fraction of a
            millimetre: the model is linear in it).
        dot_alt_offset_gain: The same for ``dot_alt`` (n, 3).
        dot_scale_gain: Derivative of ``dot_position`` with respect to a
            relative scale change of the dots' image points about their mean
            (n, 3) [m] (the bloom's common radial move).
        dot_shift_gain: Its derivative with respect to a common shift of
            the points along image x and y (n, 3, 2) [m per normalised unit]
            (the bloom's common shift).
        shadow_scale: Shadow multiplier (n,).
        detected: 1.0 where the pipeline reported the own target (n,).
        err: Pipeline error ``est - p`` (n, 3) [m], 0 where not detected.
    """

    p: jnp.ndarray
    u: jnp.ndarray
    v: jnp.ndarray
    n: jnp.ndarray
    intensity: jnp.ndarray
    intr: CameraIntrinsics
    fab_bias: jnp.ndarray
    fab_shape: jnp.ndarray
    dot_position: jnp.ndarray
    dot_gain: jnp.ndarray
    dot_rms: jnp.ndarray
    dot_alt: jnp.ndarray
    dot_gap: jnp.ndarray
    dot_gap_gain: jnp.ndarray
    shadow_scale: jnp.ndarray
    detected: jnp.ndarray
    err: jnp.ndarray
    dot_offset_gain: jnp.ndarray
    dot_alt_offset_gain: jnp.ndarray
    dot_scale_gain: jnp.ndarray
    dot_shift_gain: jnp.ndarray


class Moments(NamedTuple):
    """The model's per-image prediction.

    Attributes:
        mean: Mean position error ``mu`` (n, 3) [m].
        sigma: Per-axis std ``sigma`` (n, 3) [m] (outliers excluded).
        p_detect: Detection and identification probability ``P`` (n,).
        in_view: Visibility ``V`` (n,) bool.
        p_lit: Lit probability (n,).
        p_bleed: Bleed probability (n,).
        p_fit: Fabrication fit-acceptance probability (n,).
        mean_alt: Mean error if the pipeline keeps the other IPPE branch (n, 3) [m].
        p_alt: Probability that it does (n,).
        p_outlier: Probability that the image's errors are outliers (noise
            times ``outlier_scale``) (n,).
    """

    mean: jnp.ndarray
    sigma: jnp.ndarray
    p_detect: jnp.ndarray
    in_view: jnp.ndarray
    p_lit: jnp.ndarray
    p_bleed: jnp.ndarray
    p_fit: jnp.ndarray
    mean_alt: jnp.ndarray
    p_alt: jnp.ndarray
    p_outlier: jnp.ndarray

    def mixture_mean(self):
        """Mean error over both IPPE branches (n, 3) [m]."""
        return self.mean + self.p_alt[:, None] * (self.mean_alt - self.mean)

    def mixture_sigma(self):
        """Per-axis std over both IPPE branches (n, 3) [m] (outliers excluded)."""
        q = self.p_alt[:, None]
        return jnp.sqrt(self.sigma**2 + q * (1.0 - q) * (self.mean_alt - self.mean) ** 2)

    def predictive_sigma(self, outlier_scale):
        """Per-axis std of the predicted error (n, 3) [m]: both branches and the outliers.

        The outliers scale the centroid noise, not the distance between the two
        IPPE branches, so only ``sigma`` is inflated by them: the variance is
        ``sigma^2 (1 - pi + pi k^2) + q (1 - q) (mean_alt - mean)^2``, that of
        the distribution the likelihood (:func:`nll`) and
        ``validate.exact_model_misses`` draw from. (Inflating the branch term
        too overstated the spread of ambiguous, sometimes over-exposed images
        by up to a factor ``k``.)

        Args:
            outlier_scale: ``NoiseModelParams.outlier_scale`` (an outlier's noise multiplier).
        """
        pi = self.p_outlier[:, None]
        q = self.p_alt[:, None]
        return jnp.sqrt(self.sigma**2 * (1.0 - pi + pi * outlier_scale**2)
                        + q * (1.0 - q) * (self.mean_alt - self.mean) ** 2)


@dataclasses.dataclass
class CalibrationResult:
    """Outcome of :func:`fit`.

    Attributes:
        params: The fitted parameter set (a new :class:`NoiseModelParams`).
        start: The parameter set the fit started from (after :data:`FIT_START`).
        names: Names of the fitted parameters.
        nll_start: Mean NLL per image at the start.
        nll_end: Mean NLL per image at the end.
        history: Mean NLL per Adam step (steps,).
        n_images: Images in the fit.
        n_detected: Of which with a pose of the own target.
        reasons: Why each parameter was fitted or kept (from
            :func:`identifiable_parameters`, when it chose).
        nll_ml: Mean NLL per image at the end of the maximum-likelihood
            stage (``nll_end`` when no spread stage ran).
        spread_start: Spread loss (:func:`spread_loss`) at the start; NaN
            without spread groups.
        spread_ml: Spread loss after the maximum-likelihood stage.
        spread_end: Spread loss at the end.
        spread_weight: Weight of the spread term in the last stage (0: none ran).
        spread_names: Parameters the spread stage refined.
    """

    params: N.NoiseModelParams
    start: N.NoiseModelParams
    names: tuple[str, ...]
    nll_start: float
    nll_end: float
    history: np.ndarray
    n_images: int
    n_detected: int
    reasons: dict[str, str] = dataclasses.field(default_factory=dict)
    nll_ml: float = float("nan")
    spread_start: float = float("nan")
    spread_ml: float = float("nan")
    spread_end: float = float("nan")
    spread_weight: float = 0.0
    spread_names: tuple[str, ...] = ()


# ---------------------------------------------------------------------------
# Table -> arrays
# ---------------------------------------------------------------------------
def check_table(df) -> None:
    """Raise ValueError naming the missing columns of a calibration table."""
    missing = [c for c in REQUIRED_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"calibration table lacks columns {missing}")


def batch_from_table(df) -> ImageBatch:
    """Arrays of the likelihood from a table of rendered-image results.

    Args:
        df: DataFrame with :data:`REQUIRED_COLUMNS` (see the module doc).

    Returns:
        The :class:`ImageBatch` (float32).
    """
    check_table(df)

    def cols(names):
        return jnp.asarray(df[list(names)].to_numpy(dtype=np.float64), jnp.float32)

    n_img = len(df)
    p = cols(["true_x_m", "true_y_m", "true_z_m"])
    u = cols([f"u_cam_{k}" for k in "xyz"])
    v = cols([f"v_cam_{k}" for k in "xyz"])
    nn = cols([f"n_cam_{k}" for k in "xyz"])
    dots = cols([f"dot{j}_d{a}_m" for j in range(N_DOTS) for a in "uv"]).reshape(n_img, N_DOTS, 2)
    mask = cols(["mask_du_m", "mask_dv_m"])
    fab_bias, fab_shape = N.fabrication_terms(dots, mask)
    # The dot-level model's geometry does not depend on the parameters: solved
    # once here, not at every step of the fit.
    (dot_position, dot_gain, dot_rms, dot_alt, dot_gap, dot_gap_gain, dot_offset_gain,
     dot_alt_offset_gain, dot_scale_gain, dot_shift_gain) = _dot_geometry(p, u, v, dots, mask)
    f_px = np.array([C.focal_px(str(lens)) for lens in df["lens"]], dtype=np.float32)
    w, h = float(C.IMAGE_WIDTH_PX), float(C.IMAGE_HEIGHT_PX)
    ones = np.ones(n_img, np.float32)
    intr = CameraIntrinsics(f_px=jnp.asarray(f_px), cx=jnp.asarray(ones * (w - 1) / 2),
                            cy=jnp.asarray(ones * (h - 1) / 2), width=jnp.asarray(ones * w),
                            height=jnp.asarray(ones * h))
    detected = df["detected"].to_numpy().astype(bool)
    est = df[["est_x_m", "est_y_m", "est_z_m"]].to_numpy(dtype=np.float64)
    err = np.where(detected[:, None], np.nan_to_num(est - np.asarray(p, np.float64)), 0.0)
    shadow = (df["shadow_scale"].to_numpy(dtype=np.float64) if "shadow_scale" in df.columns
              else np.full(n_img, OPTIONAL_COLUMNS["shadow_scale"]))
    return ImageBatch(
        p=p, u=u, v=v, n=nn, intensity=cols(["intensity"])[:, 0], intr=intr,
        fab_bias=fab_bias, fab_shape=fab_shape, dot_position=dot_position, dot_gain=dot_gain,
        dot_rms=dot_rms, dot_alt=dot_alt, dot_gap=dot_gap, dot_gap_gain=dot_gap_gain,
        shadow_scale=jnp.asarray(shadow, jnp.float32), dot_offset_gain=dot_offset_gain,
        dot_alt_offset_gain=dot_alt_offset_gain, dot_scale_gain=dot_scale_gain,
        dot_shift_gain=dot_shift_gain, detected=jnp.asarray(detected, jnp.float32), err=jnp.asarray(err, jnp.float32))


@jax.jit
def _dot_geometry(p, u, v, dots, mask):
    """Planar-pose position, noise sensitivity and residual of each image's exact dot images."""

    def one(p, u, v, d, m):
        img = N.dot_image_points(p, u, v, d, m)
        gap_fn = lambda q: jnp.abs(jnp.subtract(*N.planar_pose_branches(q)[1::2]))  # noqa: E731
        grad = jax.grad(gap_fn)(img)

        # Both branches, and their positions' derivative as the dots' apparent
        # plane moves back (dot_plane_offset_m), at offset 0.
        def branches(offset):
            c = N.apparent_dot_centre(offset, p, u, v)
            return N.planar_pose_branches(N.dot_image_points(c, u, v, d, m))

        (ta, ea, tb, eb), (da, _, db, _) = jax.jvp(branches, (jnp.zeros((), p.dtype),), (jnp.ones((), p.dtype),))
        first = ea <= eb
        sensitivity, scale_gain, shift_gain = N.dot_pose_gains(img)
        return (jnp.where(first, ta, tb), sensitivity, jnp.minimum(ea, eb),
                jnp.where(first, tb, ta), jnp.abs(ea - eb), jnp.sqrt(jnp.sum(grad * grad)),
                jnp.where(first, da, db), jnp.where(first, db, da), scale_gain, shift_gain)

    return jax.vmap(one)(p, u, v, dots, mask)


# ---------------------------------------------------------------------------
# The model's moments per image
# ---------------------------------------------------------------------------
def _one_image(params: N.NoiseModelParams, p, u, v, n, intensity, intr, fab_bias, fab_shape, dot_position,
               dot_gain, dot_rms, dot_alt, dot_gap, dot_gap_gain, shadow_scale, dot_offset_gain,
               dot_alt_offset_gain, dot_scale_gain, dot_shift_gain, use_shape: bool):
    """Moments of one image (camera frame); mirrors ``noise.observe`` term by term."""
    dtype = p.dtype
    tiny = N.float_tiny(p)
    in_view, cos_view = N.visibility(params, p, u, v, n, intr)
    expo = N.exposure_terms(params, p, u, v, intensity)
    log_e = expo.centre
    p_lit, p_bleed = N.detection_probabilities(params, expo.lit, N.log_image_scale(p, intr.f_px), expo.bleed,
                                               expo.peak)
    # Biases. The camera sits at the origin of its own frame.
    fab_c = params.fab_gain * (fab_bias[0] * u + fab_bias[1] * v + fab_bias[2] * n)
    to_light = -p
    along_n = jnp.dot(to_light, n)
    in_plane_away = -(to_light - along_n * n)
    cos_floor = jnp.cos(jnp.deg2rad(params.max_view_angle_deg))
    denom = jnp.maximum(along_n, jnp.maximum(jnp.linalg.norm(to_light) * cos_floor, tiny))
    shadow_c = params.shadow_gain * shadow_scale * in_plane_away / denom
    mean_c = p + fab_c + shadow_c
    # Spreads.
    depth = jnp.abs(mean_c[2])
    extent = N.TARGET_EXTENT * jnp.sqrt(jnp.clip(cos_view, jnp.maximum(cos_floor, tiny), 1.0))
    depth_rel = jnp.maximum(depth, tiny) / N.LIGHT_REF_RANGE
    sigma_lat = params.pixel_sigma_px * depth / intr.f_px * depth_rel ** params.pixel_sigma_exponent
    rel = (params.pixel_sigma_range_px * depth / (intr.f_px * extent)
           * depth_rel ** params.pixel_sigma_range_exponent)
    if use_shape:
        g = (params.fab_scale_gain * fab_shape[0] + params.fab_aniso_gain * fab_shape[1]
             + params.fab_residual_range_gain * fab_shape[2] / extent
             + params.fab_residual_range_quad_gain * (fab_shape[2] / extent) ** 2)
        lat_f = params.fab_noise_lateral_gain * fab_shape[2]
        rel_f = params.fab_noise_range_gain * fab_shape[2] / extent
        p_fit = N.fit_probability(params, fab_shape[2], depth, intr.f_px)
    else:
        g = jnp.zeros((), dtype)
        lat_f = jnp.zeros((), dtype)
        rel_f = jnp.zeros((), dtype)
        p_fit = jnp.ones((), dtype)
    lateral_var = jnp.stack([sigma_lat**2 + lat_f**2, sigma_lat**2 + lat_f**2, jnp.zeros((), dtype)])
    var = (1.0 - g) ** 2 * (lateral_var + mean_c**2 * (rel**2 + rel_f**2))
    mean_err = (1.0 - g) * mean_c - p
    sigma = jnp.sqrt(jnp.maximum(var, tiny))
    # Dot-level model (params.dot_model = 1): the planar pose of the fabricated
    # dots, centroid noise through the estimator's sensitivity, rejection on
    # the reprojection error.
    use_dots = params.dot_model > 0.5
    s_norm = N.dot_sigma(params, log_e, N.log_image_scale(p, intr.f_px), expo.peak) / intr.f_px
    sig_d = N.dot_position_sigma(s_norm, dot_gain)
    # The bloom's common moves (scale and shift of the whole pattern), as
    # noise.dot_level_position draws them.
    common = N.dot_bloom_common_sigma(params, expo.peak, p[2], intr.f_px)
    sig_d = jnp.sqrt(sig_d**2 + (dot_scale_gain * common[0]) ** 2 + (dot_shift_gain[:, 0] * common[1]) ** 2
                     + (dot_shift_gain[:, 1] * common[2]) ** 2)
    p_fit_d = N.fit_probability_px(params, dot_rms * intr.f_px)
    # The noise may make the other IPPE branch the smaller-error one.
    s_rms = jnp.sqrt(jnp.mean(s_norm**2))
    p_alt = jax.scipy.stats.norm.cdf(-dot_gap / jnp.maximum(s_rms * dot_gap_gain, tiny))
    offset = params.dot_plane_offset_m
    mean_alt = jnp.where(use_dots, dot_alt + offset * dot_alt_offset_gain + shadow_c - p, mean_err)
    p_alt = jnp.where(use_dots, p_alt, 0.0)
    mean_err = jnp.where(use_dots, dot_position + offset * dot_offset_gain + shadow_c - p, mean_err)
    p_out = jnp.where(use_dots, N.dot_outlier_probability(params, expo.peak), params.outlier_prob)
    sigma = jnp.where(use_dots, jnp.maximum(sig_d, tiny), sigma)
    p_fit = jnp.where(use_dots, p_fit_d, p_fit)
    p_det = in_view.astype(dtype) * p_lit * (1.0 - p_bleed) * p_fit
    return mean_err, sigma, p_det, in_view, p_lit, p_bleed, p_fit, mean_alt, p_alt, p_out


@functools.partial(jax.jit, static_argnames=("use_shape",))
def image_moments(params: N.NoiseModelParams, batch: ImageBatch, use_shape: bool = True) -> Moments:
    """The model's prediction for every image of a batch.

    Args:
        params: Model parameters.
        batch: The images (:func:`batch_from_table`).
        use_shape: Apply the fabrication shape terms (``fab_shape``), as a
            batch run that passes ``fab_shape`` to ``observe`` does. False
            gives the model as the batch runs use it without them.

    Returns:
        The :class:`Moments`.
    """
    one = functools.partial(_one_image, use_shape=use_shape)
    out = jax.vmap(one, in_axes=(None,) + (0,) * 19)(
        params, batch.p, batch.u, batch.v, batch.n, batch.intensity, batch.intr, batch.fab_bias,
        batch.fab_shape, batch.dot_position, batch.dot_gain, batch.dot_rms, batch.dot_alt, batch.dot_gap,
        batch.dot_gap_gain, batch.shadow_scale, batch.dot_offset_gain, batch.dot_alt_offset_gain,
        batch.dot_scale_gain, batch.dot_shift_gain)
    return Moments(*out)


def uses_outliers(params: N.NoiseModelParams) -> bool:
    """Whether a (concrete) parameter set switches the outlier mixture on."""
    return float(params.outlier_prob) != 0.0 or float(params.dot_saturated_outlier_prob) != 0.0


def negative_log_likelihood(params: N.NoiseModelParams, batch: ImageBatch, use_shape: bool = True,
                            mixture: bool | None = None) -> jnp.ndarray:
    """Mean negative log-likelihood per image (see the module doc).

    Args:
        params: Model parameters.
        batch: The images.
        use_shape: Apply the fabrication shape terms.
        mixture: Use the outlier mixture for the position terms; None: when
            ``params.outlier_prob`` or ``params.dot_saturated_outlier_prob``
            is not exactly 0 (decided on the concrete values, so pass it
            explicitly under a trace).

    Returns:
        Scalar mean NLL.
    """
    if mixture is None:
        mixture = uses_outliers(params)
    return _nll_of_moments(params, image_moments(params, batch, use_shape), batch, mixture)


def _nll_of_moments(params: N.NoiseModelParams, mo: Moments, batch: ImageBatch, mixture: bool) -> jnp.ndarray:
    """:func:`negative_log_likelihood` from already computed moments."""
    y = batch.detected
    p = jnp.clip(mo.p_detect, P_CLIP, 1.0 - P_CLIP)
    nll_det = -(y * jnp.log(p) + (1.0 - y) * jnp.log1p(-p))

    def log_density(mean):
        """Per-axis log density of the errors about ``mean`` (with the outlier mixture if on)."""
        z = (batch.err - mean) / mo.sigma
        log_n = -0.5 * z**2 - jnp.log(mo.sigma) - 0.5 * math.log(2.0 * math.pi)
        if mixture:
            k = params.outlier_scale
            log_out = -0.5 * (z / k) ** 2 - jnp.log(mo.sigma * k) - 0.5 * math.log(2.0 * math.pi)
            pi = jnp.clip(mo.p_outlier, P_CLIP, 1.0 - P_CLIP)[:, None]
            log_n = jnp.logaddexp(jnp.log1p(-pi) + log_n, jnp.log(pi) + log_out)
        return jnp.sum(log_n, axis=-1)

    # Dot-level model: the pipeline may keep the other IPPE branch (the three
    # axes jump together), a per-image two-component mixture over the joint density.
    log_main = log_density(mo.mean)
    q = jnp.clip(mo.p_alt, 0.0, 1.0 - P_CLIP)
    joint = jnp.logaddexp(jnp.log1p(-q) + log_main,
                          jnp.log(jnp.maximum(q, P_CLIP * P_CLIP)) + log_density(mo.mean_alt))
    joint = jnp.where(mo.p_alt > 0.0, joint, log_main)
    nll_pos = -joint * y
    return jnp.mean(nll_det + nll_pos)


# ---------------------------------------------------------------------------
# The spread term: per-cell error spreads the model must reproduce
# ---------------------------------------------------------------------------
#: Columns whose values make the groups (cells) of the spread term: a
#: validation cell and a camera side.
SPREAD_GROUP_COLUMNS = ("cell", "side")
#: Fewest poses of the own target a group needs to enter the spread term.
#: choice: 20, where a sample std is good to about 16 %.
SPREAD_MIN_IMAGES = 20
#: Weight of the spread term in the second stage of a dot-level calibration
#: (objective: mean NLL per image + weight * :func:`spread_loss`). choice:
#: 1000, by leave-one-fit-range-out cross-validation on the shipped rendered
#: grid (:func:`cross_validate_spread_weight` on its fit part, 6048 images at
#: 12, 9 and 5.75 in, rendered with the fitted take and the 2 px centroid
#: window): the left-out range's mean squared log spread ratio was 0.0159
#: with the likelihood alone, 0.0047 at 10, 0.0037 at 30, 0.0036 at 100,
#: 0.0038 at 300 and 0.0030 at 1000 (group-axes within 20 %: 177, 187, 191,
#: 191, 189, 191 of 195). (On the earlier two-take renders 30 was best.) Why
#: a second stage at all: the renders' centroid errors are not sensor noise
#: but deterministic, pose-dependent rendering errors (on perfect targets at
#: 7.5 and 10.5 in, re-exposing each render 4 times gave the CCD's shot and
#: read noise 0.4 to 12 % of the estimate's variance on the two-take renders,
#: and 6-31 % per axis and side with the fitted take, the window and
#: supersample 2, 12 mm lens at 7.5 in), so their distribution is not
#: the Gaussian core plus 5x tail the likelihood assumes, and the
#: maximum-likelihood noise terms missed the per-cell spreads by up to 49 %
#: on the perfect targets. The stage matches the sample spreads a cell
#: shows: where a rare tail is mostly absent from a cell's sample (a 5 %
#: tail in 30 poses), it trades that tail for the typical spread.
SPREAD_WEIGHT = 1000.0
#: Parameters the spread stage refines: the centroid noise and the outlier
#: rates, everything that sets the spread and nothing that sets the mean or
#: the detection.
SPREAD_PARAMETERS = ("dot_sigma_px", "dot_sigma_exposure_exponent", "dot_sigma_scale_exponent",
                     "dot_saturated_sigma_px", "dot_saturation_exposure", "dot_saturated_column_ratio",
                     "outlier_prob", "dot_saturated_outlier_prob", "dot_outlier_exposure")


class SpreadGroups(NamedTuple):
    """The groups of a table whose per-axis error spreads enter the spread term.

    Attributes:
        codes: Group of each image of the batch (n,) int; undetected images
            are in the extra group ``n_groups`` (dropped).
        counts: Poses of the own target per group (G,).
        use: Groups with at least :data:`SPREAD_MIN_IMAGES` of them (G,) bool.
        log_sd: log of the pipeline's per-axis error std (ddof 1) per group
            (G, 3) [log m] (0 where not used).
    """

    codes: jnp.ndarray
    counts: jnp.ndarray
    use: jnp.ndarray
    log_sd: jnp.ndarray


def spread_groups(table, batch: ImageBatch | None = None, columns: Sequence[str] = SPREAD_GROUP_COLUMNS,
                  min_images: int = SPREAD_MIN_IMAGES) -> SpreadGroups | None:
    """Group a table's images into cells for the spread term.

    Args:
        table: The calibration table (rows in the order of ``batch``).
        batch: ``batch_from_table(table)`` (built if None).
        columns: Columns whose values define a group.
        min_images: Fewest poses of the own target for a group to count.

    Returns:
        The :class:`SpreadGroups`, or None when the table lacks a grouping
        column or no group has ``min_images`` poses.
    """
    import pandas as pd

    if any(c not in table.columns for c in columns):
        return None
    batch = batch_from_table(table) if batch is None else batch
    det = np.asarray(batch.detected) > 0.5
    codes, uniq = pd.factorize(pd.Series(list(zip(*(table[c].to_numpy() for c in columns)))))
    n_groups = len(uniq)
    codes = np.where(det, codes, n_groups)
    counts = np.bincount(codes, minlength=n_groups + 1)[:n_groups]
    use = counts >= max(int(min_images), 2)
    if not use.any():
        return None
    err = np.asarray(batch.err, np.float64)
    log_sd = np.zeros((n_groups, 3))
    for g in np.flatnonzero(use):
        log_sd[g] = np.log(np.maximum(err[codes == g].std(axis=0, ddof=1), 1e-12))
    return SpreadGroups(jnp.asarray(codes), jnp.asarray(counts, jnp.float32), jnp.asarray(use),
                        jnp.asarray(log_sd, jnp.float32))


def _log_spread_ratios(params: N.NoiseModelParams, mo: Moments, groups: SpreadGroups) -> jnp.ndarray:
    """log(sd_model / sd_pipeline) per group and camera axis (G, 3) (meaningless where not used)."""
    n_groups = groups.counts.shape[0]
    cnt = jnp.maximum(groups.counts, 1.0)[:, None]

    def group_mean(x):
        return jax.ops.segment_sum(x, groups.codes, n_groups + 1)[:n_groups] / cnt

    # validate.model_cell_spread per group, in JAX (grouped, differentiable):
    # mean predicted variance plus the variance of the predicted means.
    mean = mo.mixture_mean()
    var = group_mean(mo.predictive_sigma(params.outlier_scale) ** 2)
    var = var + jnp.maximum(group_mean(mean**2) - group_mean(mean) ** 2, 0.0)
    return 0.5 * jnp.log(jnp.maximum(var, N.float_tiny(var))) - groups.log_sd


def _spread_of_moments(params: N.NoiseModelParams, mo: Moments, groups: SpreadGroups) -> jnp.ndarray:
    """:func:`spread_loss` from already computed moments."""
    r = _log_spread_ratios(params, mo, groups)
    return jnp.sum(jnp.where(groups.use[:, None], r**2, 0.0)) / (3.0 * jnp.sum(groups.use))


def spread_loss(params: N.NoiseModelParams, batch: ImageBatch, groups: SpreadGroups,
                use_shape: bool = True) -> jnp.ndarray:
    """Mean squared log ratio of the model's to the pipeline's error spread.

    Over the used groups and the three camera axes: ``mean (log sd_model -
    log sd_pipeline)^2``, the model's spread of a group being the square root
    of its mean predicted variance (both IPPE branches and the outliers) plus
    the variance of its predicted means, as the validation report computes it.

    Args:
        params: Model parameters.
        batch: The images.
        groups: Their groups (:func:`spread_groups`).
        use_shape: Apply the fabrication shape terms.

    Returns:
        Scalar loss.
    """
    return _spread_of_moments(params, image_moments(params, batch, use_shape), groups)


# ---------------------------------------------------------------------------
# Which parameters the data identify
# ---------------------------------------------------------------------------
def identifiable_parameters(df, min_events: int = 3, min_width_events: int = 10) -> tuple[list[str], dict[str, str]]:
    """Choose the parameters a table can identify, with the reason for each.

    Rules (counts over the table's images):

    * ``pixel_sigma_px``, ``pixel_sigma_range_px``: at least 10 poses of the
      own target; their range exponents when those span a depth ratio >= 1.3.
    * fabrication: ``fab_gain`` when some detected images carry dot offsets or
      mask shifts; ``fab_scale_gain``, ``fab_aniso_gain``,
      ``fab_noise_*_gain`` when at least 10 detected images carry dot offsets.
    * ``fab_fit_limit_px`` when, among images with dot offsets, at least
      ``min_events`` were rejected by the pipeline's fit (status
      ``too_few_dots`` or a wrong target) and as many accepted; its width
      with ``min_width_events`` of each.
    * ``exposure_bleed`` with ``min_events`` ``bled`` images (and as many
      detected), its width with ``min_width_events``, its image-scale
      exponent when the bled images span a scale ratio >= 1.3;
      ``exposure_min`` with ``min_events`` under-lit (``no_target``) images,
      or ``min_width_events`` detected images dimmer than twice its default
      (then the images bound it from above), its width with
      ``min_width_events`` under-lit images.
    * Kept fixed: ``shadow_gain`` (the renders carry no shadow of a mask
      thickness), ``beam_exponent`` (pose perturbations too small to move a
      target far off axis), ``outlier_*`` (no heavy tail to fit unless asked),
      angles, visibility margins.

    Args:
        df: Calibration table (needs ``status``, ``detected``, the fabrication
            columns and ``true_z_m``).
        min_events: Events needed to fit a threshold.
        min_width_events: Events needed to fit a transition width too.

    Returns:
        ``(names, reasons)``: the parameters to fit, and a reason for every
        fittable parameter (fitted or kept).
    """
    det = df["detected"].to_numpy().astype(bool)
    status = df["status"].astype(str).to_numpy() if "status" in df.columns else np.where(det, "ok", "no_target")
    wrong = df["wrong_target"].to_numpy().astype(bool) if "wrong_target" in df.columns else np.zeros(len(df), bool)
    dots = df[[f"dot{j}_d{a}_m" for j in range(N_DOTS) for a in "uv"]].to_numpy(dtype=float)
    mask = df[["mask_du_m", "mask_dv_m"]].to_numpy(dtype=float)
    has_dots = np.any(dots != 0.0, axis=1)
    has_fab = has_dots | np.any(mask != 0.0, axis=1)
    names: list[str] = []
    reasons: dict[str, str] = {}

    def decide(name, ok, why_yes, why_no):
        reasons[name] = why_yes if ok else why_no
        if ok:
            names.append(name)

    n_det = int(det.sum())
    decide("pixel_sigma_px", n_det >= 10, f"{n_det} poses of the own target", f"only {n_det} poses")
    decide("pixel_sigma_range_px", n_det >= 10, f"{n_det} poses of the own target", f"only {n_det} poses")
    z = df["true_z_m"].to_numpy(dtype=float)[det]
    ratio = float(z.max() / z.min()) if n_det else 1.0
    for nm in ("pixel_sigma_exponent", "pixel_sigma_range_exponent"):
        decide(nm, n_det >= 10 and ratio >= 1.3, f"depths span a ratio of {ratio:.2f}",
               f"depth ratio {ratio:.2f} < 1.3 (range dependence not identified)")
    n_fab = int(np.sum(det & has_fab))
    n_dot = int(np.sum(det & has_dots))
    decide("fab_gain", n_fab >= 10, f"{n_fab} detected images with fabrication errors",
           f"only {n_fab} detected images with fabrication errors")
    for nm in ("fab_scale_gain", "fab_aniso_gain", "fab_noise_lateral_gain", "fab_noise_range_gain",
               "fab_residual_range_gain", "fab_residual_range_quad_gain"):
        decide(nm, n_dot >= 10, f"{n_dot} detected images with dot offsets",
               f"only {n_dot} detected images with dot offsets")
    rejected = has_dots & ~det & ((status == "too_few_dots") | wrong)
    acc = has_dots & det
    n_rej, n_acc = int(rejected.sum()), int(acc.sum())
    decide("fab_fit_limit_px", n_rej >= min_events and n_acc >= min_events,
           f"{n_rej} fits rejected, {n_acc} accepted", f"{n_rej} fits rejected (< {min_events})")
    decide("fab_fit_width", n_rej >= min_width_events and n_acc >= min_width_events,
           f"{n_rej} fits rejected, {n_acc} accepted", f"{n_rej} fits rejected (< {min_width_events})")
    n_bled = int(np.sum(status == "bled"))
    fit_bleed = n_bled >= min_events and n_det >= min_events
    decide("exposure_bleed", fit_bleed, f"{n_bled} bled images", f"{n_bled} bled images (< {min_events})")
    # The brightest dot differs from the closest pair only with per-dot
    # lighting: fitted by the dot-level calibration (DOT_PARAMETERS).
    decide("exposure_oversize", fit_bleed and n_bled >= min_width_events, f"{n_bled} bled images",
           f"{n_bled} bled images (< {min_width_events})")
    decide("exposure_bleed_width", n_bled >= min_width_events and n_det >= min_width_events,
           f"{n_bled} bled images", f"{n_bled} bled images (< {min_width_events})")
    p_true = jnp.asarray(df[["true_x_m", "true_y_m", "true_z_m"]].to_numpy(dtype=float), jnp.float32)
    f_px = np.array([C.focal_px(str(lens)) for lens in df["lens"]])
    scale = np.asarray(N.log_image_scale(p_true, jnp.asarray(f_px, jnp.float32)))
    bled = status == "bled"
    span = float(np.exp(scale[bled].max() - scale[bled].min())) if n_bled else 1.0
    decide("exposure_bleed_size_exponent", fit_bleed and n_bled >= min_width_events and span >= 1.3,
           f"bled images span an image-scale ratio of {span:.2f}",
           f"bled images span an image-scale ratio of {span:.2f} (< 1.3, or too few)")
    n_dark = int(np.sum((status == "no_target") & ~wrong))
    # With no under-lit image the data still bound the threshold from above: the
    # dimmest detected images (exposure below twice the default threshold) say it
    # lies below them, and the fit moves it there instead of keeping a default the
    # images contradict.
    log_e = np.asarray(N.log_exposure(N.NoiseModelParams(), p_true,
                                      jnp.asarray(df["intensity"].to_numpy(dtype=float), jnp.float32)))
    n_dim = int(np.sum(det & (log_e < math.log(2.0 * N.NoiseModelParams().exposure_min))))
    decide("exposure_min", (n_dark >= min_events or n_dim >= min_width_events) and n_det >= min_events,
           f"{n_dark} under-lit images, {n_dim} detected at exposure < {2 * N.NoiseModelParams().exposure_min:g}",
           f"{n_dark} under-lit (no_target) images (< {min_events}) and {n_dim} dim detections")
    decide("exposure_min_width", n_dark >= min_width_events and n_det >= min_width_events,
           f"{n_dark} under-lit images", f"{n_dark} under-lit images (< {min_width_events})")
    n_ok = int(det.sum())
    decide("dot_sigma_px", n_ok >= 10, f"{n_ok} poses of the own target", f"only {n_ok} poses")
    e_span = float(np.exp(log_e[det].max() - log_e[det].min())) if n_ok else 1.0
    decide("dot_sigma_exposure_exponent", n_ok >= 10 and e_span >= 1.3,
           f"detected exposures span a ratio of {e_span:.2f}", f"exposure ratio {e_span:.2f} < 1.3")
    s_span = float(np.exp(scale[det].max() - scale[det].min())) if n_ok else 1.0
    decide("dot_sigma_scale_exponent", n_ok >= 10 and s_span >= 1.3,
           f"detected image scales span a ratio of {s_span:.2f}", f"image-scale ratio {s_span:.2f} < 1.3")
    sat = df["saturated"].to_numpy().astype(bool) if "saturated" in df.columns else np.zeros(len(df), bool)
    n_sat, n_uns = int(np.sum(det & sat)), int(np.sum(det & ~sat))
    for nm in ("dot_saturated_sigma_px", "dot_saturation_exposure", "dot_saturated_outlier_prob",
               "dot_saturated_column_ratio", "dot_outlier_exposure"):
        decide(nm, n_sat >= 10 and n_uns >= 10, f"{n_sat} saturated and {n_uns} unsaturated poses",
               f"{n_sat} saturated, {n_uns} unsaturated poses (< 10)")
    # The apparent dot plane shows as a bias that grows at close range.
    decide("dot_plane_offset_m", n_ok >= 10 and ratio >= 1.3, f"depths span a ratio of {ratio:.2f}",
           f"depth ratio {ratio:.2f} < 1.3 (or too few poses)")
    decide("outlier_prob", n_ok >= 100, f"{n_ok} poses: partly hidden dots give a heavy tail",
           f"only {n_ok} poses (< 100) for a heavy tail")
    reasons["shadow_gain"] = "kept: renders carry no shadow of a mask thickness"
    reasons["beam_exponent"] = "kept: pose perturbations too small to identify the off-axis falloff"
    reasons["outlier_scale"] = ("kept: a free scale chases the few worst images, and the spread "
                                "criterion is a std that one huge outlier can double")
    reasons["dot_saturation_width"] = "kept: the onset is set by the saturation exposure"
    for nm in BLOOM_COMMON_PARAMETERS:
        reasons[nm] = ("kept: measured by validate.bloom_common_modes (few table images at the "
                       "bloom onset)")
    return names, reasons


# ---------------------------------------------------------------------------
# The fit
# ---------------------------------------------------------------------------
#: Largest blur margin of the bloom-reach law a fit may reach [px]
#: (``NoiseModelParams.bleed_blur_px``, a logistic transform). choice: the
#: bloom of one full well of excess charge (``BLOOM_PX_PER_FULLWELL``, 20 px):
#: a blurred edge wider than that is not a blur. On a table with one lens and
#: few bled images the margin is barely identified, and unbounded it ran to
#: 1749 px (``asal-batch validate --quick``), a law with no size dependence.
BLEED_BLUR_MAX_PX = float(N.BLOOM_PX_PER_FULLWELL)


def _to_free(name: str, value: float) -> float:
    kind = TRANSFORMS[name]
    if kind == "log":
        return math.log(value)
    if kind == "blur":
        q = min(max(value / BLEED_BLUR_MAX_PX, 1e-6), 1.0 - 1e-6)
        return math.log(q / (1.0 - q))
    if kind == "width":
        floor = width_floor(name)
        return math.log(max(value - floor, 0.5 * floor))
    if kind == "logit":
        return math.log(value / (1.0 - value))
    if kind == "mm":
        return float(value) * 1e3
    return float(value)


def _from_free(name: str, x):
    kind = TRANSFORMS[name]
    if kind == "log":
        return jnp.exp(x)
    if kind == "blur":
        return BLEED_BLUR_MAX_PX * jax.nn.sigmoid(x)
    if kind == "width":
        return width_floor(name) + jnp.exp(x)
    if kind == "logit":
        return jax.nn.sigmoid(x)
    if kind == "mm":
        return x * 1e-3
    return x


def start_params(start: N.NoiseModelParams, names: Sequence[str]) -> N.NoiseModelParams:
    """Start values of a fit: ``start`` with switched-off terms moved to :data:`FIT_START`."""
    changes = {}
    for nm in names:
        val = float(getattr(start, nm))
        off = (TRANSFORMS[nm] in ("log", "logit", "width", "blur") and val <= 0.0) or (nm == "fab_fit_limit_px" and val >= 1e3)
        if off and nm in FIT_START:
            changes[nm] = FIT_START[nm]
        if nm == "exposure_oversize" and val >= 1e3:
            # A dot is too big once its bloom reaches past 1.21 of its radius
            # (the 2.5x size test with the 1.5x column stretch); the closest
            # pair merges at about 0.95 (its gap is 1.9 radii): ~10 % more exposure.
            changes[nm] = OVERSIZE_START_RATIO * float(start.exposure_bleed)
    return start.replace(**changes)


def fit(batch: ImageBatch, start: N.NoiseModelParams | None = None, names: Sequence[str] = (),
        steps: int = 1500, learning_rate: float = 0.05, use_shape: bool = True,
        spread: SpreadGroups | None = None, spread_weight: float = 0.0) -> CalibrationResult:
    """Fit parameters by maximum likelihood (Adam on the mean NLL), optionally with the spread term.

    Args:
        batch: The images (:func:`batch_from_table`).
        start: Parameters to start from (defaults if None); the unfitted
            ones stay at these values.
        names: Parameters to fit (keys of :data:`TRANSFORMS`).
        steps: Adam steps.
        learning_rate: Peak learning rate (cosine decay to a tenth).
        use_shape: Include the fabrication shape terms.
        spread: Groups of the spread term (:func:`spread_groups`); None: no
            spread term (and NaN spread losses in the result).
        spread_weight: The objective is ``NLL + spread_weight *
            spread_loss`` (0: maximum likelihood).

    Returns:
        The :class:`CalibrationResult`.

    Raises:
        ValueError: For a parameter that cannot be fitted.
    """
    import optax

    start = N.NoiseModelParams() if start is None else start
    names = tuple(names)
    for nm in names:
        if nm not in TRANSFORMS:
            raise ValueError(f"cannot fit {nm!r}; fittable: {sorted(TRANSFORMS)}")
    start = start_params(start, names)
    mixture = bool({"outlier_prob", "dot_saturated_outlier_prob"} & set(names)) or uses_outliers(start)
    fixed = start.to_dict()
    n_img = int(batch.p.shape[0])
    n_det = int(np.sum(np.asarray(batch.detected)))
    if not names:
        nll = float(negative_log_likelihood(start, batch, use_shape, mixture))
        sp = float(spread_loss(start, batch, spread, use_shape)) if spread is not None else float("nan")
        return CalibrationResult(start, start, names, nll, nll, np.zeros(0), n_img, n_det, nll_ml=nll,
                                 spread_start=sp, spread_ml=sp, spread_end=sp)

    def build(x):
        vals = {k: jnp.asarray(v, jnp.float32) for k, v in fixed.items()}
        for i, nm in enumerate(names):
            vals[nm] = _from_free(nm, x[i])
        return N.NoiseModelParams(**vals)

    with_spread = spread is not None and float(spread_weight) > 0.0

    def terms(x):
        p = build(x)
        mo = image_moments(p, batch, use_shape)
        nll = _nll_of_moments(p, mo, batch, mixture)
        sp = _spread_of_moments(p, mo, spread) if spread is not None else jnp.full((), jnp.nan)
        return nll, sp

    def loss(x):
        if not with_spread:
            return negative_log_likelihood(build(x), batch, use_shape, mixture)
        nll, sp = terms(x)
        return nll + spread_weight * sp

    x0 = jnp.asarray([_to_free(nm, float(getattr(start, nm))) for nm in names], jnp.float32)
    sched = optax.cosine_decay_schedule(learning_rate, max(steps, 1), alpha=0.1)
    opt = optax.adam(sched)

    @jax.jit
    def run(x):
        def step(carry, _):
            x, st = carry
            val, g = jax.value_and_grad(loss)(x)
            g = jnp.where(jnp.isfinite(g), g, 0.0)  # a stray inf in one step must not poison Adam
            upd, st = opt.update(g, st, x)
            return (optax.apply_updates(x, upd), st), val

        (x, _), hist = jax.lax.scan(step, (x, opt.init(x)), None, length=steps)
        return x, hist

    x, hist = run(x0)
    fitted = {nm: float(_from_free(nm, x[i])) for i, nm in enumerate(names)}
    params = start.replace(**fitted)
    evaluate = jax.jit(terms)
    (nll0, sp0), (nll1, sp1) = [tuple(float(t) for t in evaluate(v)) for v in (x0, x)]
    return CalibrationResult(params, start, names, nll0, nll1, np.asarray(hist), n_img, n_det,
                             nll_ml=nll0 if with_spread else nll1, spread_start=sp0,
                             spread_ml=sp0 if with_spread else sp1, spread_end=sp1,
                             spread_weight=float(spread_weight) if with_spread else 0.0,
                             spread_names=names if with_spread else ())


#: The bloom's common dot moves: measured on the fit ranges by
#: ``validate.bloom_common_modes``, not fitted to the table (its fit images
#: hardly sample the exposures where they start).
BLOOM_COMMON_PARAMETERS = ("dot_bloom_common_radial_px", "dot_bloom_common_x_px", "dot_bloom_common_y_px",
                           "dot_bloom_common_exposure")
#: Parameters of the dot-level model only (``dot_model`` = 1).
DOT_PARAMETERS = ("dot_sigma_px", "dot_sigma_exposure_exponent", "dot_sigma_scale_exponent",
                  "dot_saturated_sigma_px", "dot_saturation_exposure", "dot_plane_offset_m",
                  "dot_saturated_outlier_prob", "dot_saturated_column_ratio", "dot_outlier_exposure",
                  "exposure_oversize", "bleed_blur_px") + BLOOM_COMMON_PARAMETERS
#: Parameters the dot-level fit adds that a target-level fit keeps (the
#: heavy tail of partly hidden dots, which the target-level model never fitted).
DOT_TAIL_PARAMETERS = ("outlier_prob",)
#: Parameters the dot-level model does not use (its estimator does their work).
TARGET_LEVEL_PARAMETERS = ("pixel_sigma_px", "pixel_sigma_range_px", "pixel_sigma_exponent",
                           "pixel_sigma_range_exponent", "fab_gain", "fab_scale_gain", "fab_aniso_gain",
                           "fab_noise_lateral_gain", "fab_noise_range_gain", "fab_residual_range_gain",
                           "fab_residual_range_quad_gain")
#: Start of the fit-rejection limit of the dot-level model [px]: the pipeline's
#: own limit (``PipelineParams.max_reproj_px``), on the same residual.
DOT_FIT_LIMIT_START_PX = 1.5

#: Parameters that act only through the fabrication shape terms (``fab_shape``).
SHAPE_PARAMETERS = ("fab_scale_gain", "fab_aniso_gain", "fab_fit_limit_px", "fab_fit_width",
                    "fab_noise_lateral_gain", "fab_noise_range_gain", "fab_residual_range_gain",
                    "fab_residual_range_quad_gain")


def calibrate(table, out_json: str | os.PathLike | None = None, start: N.NoiseModelParams | None = None,
              names: Sequence[str] | None = None, steps: int = 1500,
              learning_rate: float = 0.05, use_shape: bool = True, dot_model: bool = False,
              batch: ImageBatch | None = None, spread_weight: float | None = None) -> CalibrationResult:
    """Calibrate the statistical camera model on a table of rendered-image results.

    Args:
        table: DataFrame, one row per image (:data:`REQUIRED_COLUMNS`).
        out_json: Write the fitted parameters here with
            :meth:`NoiseModelParams.save_json` (loadable by
            :meth:`NoiseModelParams.load_json`, i.e. by a study's
            ``noise_params`` file); nothing is written if None.
        start: Parameters to start from (defaults if None).
        names: Parameters to fit; None lets :func:`identifiable_parameters`
            choose from the table.
        steps: Adam steps.
        learning_rate: Peak learning rate.
        use_shape: Fit the model with the fabrication shape terms (for
            batch runs that pass ``fab_shape``). False fits the model as
            batch runs without them use it: the shape-only parameters
            (:data:`SHAPE_PARAMETERS`) are dropped and the pixel-noise terms
            absorb what fabrication does to the estimate.
        dot_model: Fit the dot-level model (``dot_model`` = 1 in the result:
            the planar pose of the fabricated dots with centroid noise): its
            parameters (:data:`DOT_PARAMETERS`) replace the target-level ones
            (:data:`TARGET_LEVEL_PARAMETERS`), with the outlier probability
            (:data:`DOT_TAIL_PARAMETERS`); the rejection limit starts at
            the pipeline's 1.5 px, and the exposure is the housing lamps'
            lighting of each dot (``exposure_model`` = 1).
        batch: ``batch_from_table(table)`` if already built (it solves every
            image's planar pose; two fits of one table can share it).
        spread_weight: Weight of the spread stage (dot-level model only):
            after the maximum-likelihood fit, the parameters of
            :data:`SPREAD_PARAMETERS` that were fitted are refined on ``NLL +
            spread_weight * spread_loss`` over the table's cells
            (:data:`SPREAD_GROUP_COLUMNS`; skipped for a table without them).
            None: :data:`SPREAD_WEIGHT` for the dot-level model; 0: maximum
            likelihood only.

    Returns:
        The :class:`CalibrationResult` (``params`` is the new parameter set).

    Raises:
        ValueError: For a negative ``spread_weight``.
    """
    if spread_weight is not None and float(spread_weight) < 0.0:
        raise ValueError(f"spread_weight must be >= 0, got {spread_weight}")
    reasons: dict[str, str] = {}
    if names is None:
        names, reasons = identifiable_parameters(table)
    start = N.NoiseModelParams() if start is None else start
    reasons["dot_model"] = ("set: the dot-level model is calibrated" if dot_model
                            else "set: the target-level model is calibrated")
    if dot_model:
        # The dot-level model lights each dot with the housing lamps (the
        # bleeding of the closest pair, the dimmest dot's lighting).
        start = start.replace(dot_model=1.0, exposure_model=1.0, bleed_reach_law=1.0)
        reasons["exposure_model"] = "set: each dot lit by the housing lamps and the room light"
        reasons["bleed_reach_law"] = "set: the bleeding threshold follows the bloom's reach"
        # The reach law's blur margin takes the exponent's place: it is
        # identified by the same bled images spanning the image scales.
        why = reasons.get("exposure_bleed_size_exponent", "no bled images")
        if "exposure_bleed_size_exponent" in names:
            names = [nm for nm in names if nm != "exposure_bleed_size_exponent"] + ["bleed_blur_px"]
            reasons["bleed_blur_px"] = "fitted (the blur margin of the bloom-reach law): " + why
        else:
            reasons["bleed_blur_px"] = "kept: " + why
        reasons["exposure_bleed_size_exponent"] = "kept: not used by the bloom-reach law"
        reasons["beam_exponent"] = "kept: not used by the housing-light exposure"
        names = [nm for nm in names if nm != "beam_exponent"]
        if float(start.fab_fit_limit_px) >= 1e3:
            start = start.replace(fab_fit_limit_px=DOT_FIT_LIMIT_START_PX)
        names = [nm for nm in names if nm not in TARGET_LEVEL_PARAMETERS]
        for nm in TARGET_LEVEL_PARAMETERS:
            reasons[nm] = "kept: not used by the dot-level model"

    else:
        start = start.replace(dot_model=0.0)
        names = [nm for nm in names if nm not in DOT_PARAMETERS + DOT_TAIL_PARAMETERS]
        for nm in DOT_PARAMETERS:
            reasons[nm] = "kept: used by the dot-level model only"
        for nm in DOT_TAIL_PARAMETERS:
            reasons[nm] = "kept: not asked for (no heavy tail fitted)"
    if not use_shape and not dot_model:
        names = [nm for nm in names if nm not in SHAPE_PARAMETERS]
        for nm in SHAPE_PARAMETERS:
            reasons[nm] = "kept: acts only through fab_shape (fit without it)"
    batch = batch_from_table(table) if batch is None else batch
    weight = (SPREAD_WEIGHT if dot_model else 0.0) if spread_weight is None else float(spread_weight)
    # The groups are also kept without a spread stage: the result reports the spread loss.
    groups = spread_groups(table, batch) if dot_model else None
    res = fit(batch, start, names, steps=steps, learning_rate=learning_rate, use_shape=use_shape, spread=groups)
    refine = [nm for nm in SPREAD_PARAMETERS if nm in res.names]
    if groups is not None and refine and weight > 0.0:
        res = refine_spread(res, batch, groups, weight, refine, steps=steps, learning_rate=learning_rate,
                            use_shape=use_shape)
    res.reasons = reasons
    if res.spread_weight > 0.0:
        for nm in res.spread_names:
            res.reasons[nm] = (res.reasons.get(nm, "fitted") + "; refined by the spread stage "
                               f"(weight {res.spread_weight:g})")
    if out_json is not None:
        res.params.save_json(out_json)
    return res


def refine_spread(res: CalibrationResult, batch: ImageBatch, groups: SpreadGroups, weight: float = SPREAD_WEIGHT,
                  names: Sequence[str] = SPREAD_PARAMETERS, steps: int = 1500, learning_rate: float = 0.05,
                  use_shape: bool = True) -> CalibrationResult:
    """The spread stage: refine a maximum-likelihood result on NLL + weight * spread loss.

    Args:
        res: The maximum-likelihood result (its ``params`` are the start).
        batch: Its images.
        groups: Their cells (:func:`spread_groups`).
        weight: Weight of the spread term.
        names: Parameters to refine.
        steps: Adam steps.
        learning_rate: Peak learning rate.
        use_shape: Include the fabrication shape terms.

    Returns:
        A result with the refined parameters; ``start``, ``names``,
        ``nll_start`` and ``spread_start`` are those of ``res`` (the whole
        calibration's), ``nll_ml`` and ``spread_ml`` its end values.
    """
    two = fit(batch, res.params, tuple(names), steps=steps, learning_rate=learning_rate, use_shape=use_shape,
              spread=groups, spread_weight=weight)
    return dataclasses.replace(
        two, start=res.start, names=res.names, nll_start=res.nll_start, nll_ml=res.nll_end,
        spread_start=res.spread_start, spread_ml=res.spread_end,
        history=np.concatenate([res.history, two.history]), reasons=dict(res.reasons))


def cross_validate_spread_weight(table, weights: Sequence[float], fold_column: str = "range_in",
                                 steps: int = 1500, learning_rate: float = 0.05, tolerance: float | None = None,
                                 start: N.NoiseModelParams | None = None, progress: bool = False):
    """Choose the spread stage's weight by leave-one-fold-out cross-validation.

    For each value of ``fold_column`` (by default each range of the fit
    part): the dot-level model is calibrated on the other values (the
    maximum-likelihood stage once, the spread stage once per weight) and the
    left-out part's spread loss is taken with the refined parameters.

    Args:
        table: The calibration table (the fit part of a validation grid).
        weights: Spread weights to try (0 is maximum likelihood alone).
        fold_column: Column whose values are the folds.
        steps: Adam steps of each stage.
        learning_rate: Peak learning rate.
        tolerance: A group-axis counts as matched when ``|sd_model /
            sd_pipeline - 1| <= tolerance``; None: the validation's
            criterion (``asal_batch.vision.validation.validate.SPREAD_TOLERANCE``).
        start: Parameters to start from (defaults if None).
        progress: Print a line per fold.

    Returns:
        DataFrame, one row per weight: ``weight``, ``cv_spread_loss`` (mean
        squared log spread ratio over the left-out groups and axes),
        ``matched`` and ``n`` (group-axes within ``tolerance``, of how many).

    Raises:
        ValueError: For fewer than two folds, a negative weight, or a table
            without spread groups.
    """
    import pandas as pd

    if tolerance is None:
        from asal_batch.vision.validation.validate import SPREAD_TOLERANCE as tolerance
    weights = [float(w) for w in weights]
    if any(w < 0.0 for w in weights):
        raise ValueError(f"spread weights must be >= 0, got {weights}")
    folds = sorted(table[fold_column].unique())
    if len(folds) < 2:
        raise ValueError(f"need at least two values of {fold_column!r} to cross-validate, got {folds}")
    sq = {w: [] for w in weights}
    for fold in folds:
        train, test = table[table[fold_column] != fold], table[table[fold_column] == fold]
        b_train, b_test = batch_from_table(train), batch_from_table(test)
        g_train, g_test = spread_groups(train, b_train), spread_groups(test, b_test)
        if g_train is None or g_test is None:
            raise ValueError(f"fold {fold_column} = {fold}: no spread groups (columns {SPREAD_GROUP_COLUMNS}, "
                             f">= {SPREAD_MIN_IMAGES} poses)")
        ml = calibrate(train, start=start, steps=steps, learning_rate=learning_rate, dot_model=True,
                       batch=b_train, spread_weight=0.0)
        refine = [nm for nm in SPREAD_PARAMETERS if nm in ml.names]
        for w in weights:
            p = (refine_spread(ml, b_train, g_train, w, refine, steps=steps, learning_rate=learning_rate).params
                 if w > 0.0 and refine else ml.params)
            r = np.asarray(_log_spread_ratios(p, image_moments(p, b_test), g_test))
            sq[w].append(r[np.asarray(g_test.use)].reshape(-1))
        if progress:
            print(f"cross-validation: fold {fold_column} = {fold} done", flush=True)
    rows = []
    for w in weights:
        r = np.concatenate(sq[w])
        rows.append({"weight": w, "cv_spread_loss": float(np.mean(r**2)),
                     "matched": int(np.sum(np.abs(np.exp(r) - 1.0) <= tolerance)), "n": int(r.size)})
    return pd.DataFrame(rows)


# ---------------------------------------------------------------------------
# Synthetic tables (tests, and a check of the likelihood against the sensor)
# ---------------------------------------------------------------------------
def synthetic_table(params: N.NoiseModelParams, ranges_in: Sequence[float], intensities: Sequence[float],
                    dot_sigmas_in: Sequence[float], n_per_cell: int, seed: int = 0, lens: str = "12mm",
                    pose_sigma_in: float = 0.3, tilt_sigma_deg: float = 5.0):
    """A calibration table drawn from the statistical model itself.

    Each cell (range x intensity x dot sigma) holds ``n_per_cell`` images of a
    target roughly facing a camera at the origin, with a random offset and
    tilt, random per-dot offsets of the cell's sigma, observed by
    :func:`~asal_batch.sensing.noise.observe` with ``fab_shape``. The same
    columns as a rendered table, so the calibration cannot tell them apart.

    Args:
        params: The "true" parameters.
        ranges_in: Target ranges [in].
        intensities: Light intensities.
        dot_sigmas_in: Per-dot offset sigmas [in].
        n_per_cell: Images per cell.
        seed: Seed of all draws.
        lens: Lens key.
        pose_sigma_in: Lateral target offset sigma [in].
        tilt_sigma_deg: Target tilt sigma [deg].

    Returns:
        DataFrame with :data:`REQUIRED_COLUMNS` plus ``status``, the cell
        factors ``range_in``, ``dot_sigma_in``, and ``cell`` (its name) and
        ``side`` (``"l"``), the spread stage's groups.
    """
    import pandas as pd

    from asal_batch.sensing.camera import intrinsics

    rng = np.random.default_rng(seed)
    intr = intrinsics(lens)
    cells = np.array([(r, i, d) for r in ranges_in for i in intensities for d in dot_sigmas_in], float)
    cell = np.repeat(np.arange(len(cells)), n_per_cell)
    r_in, inten, dsig = cells[cell, 0], cells[cell, 1], cells[cell, 2]
    n = len(cell)
    centre = np.stack([rng.normal(0, pose_sigma_in, n), rng.normal(0, pose_sigma_in, n), r_in], axis=1) * C.INCH
    tilt = np.radians(rng.normal(0, tilt_sigma_deg, (n, 2)))
    normal = np.stack([np.sin(tilt[:, 0]), np.sin(tilt[:, 1]), -np.ones(n)], axis=1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    u = np.array([1.0, 0.0, 0.0]) - normal[:, :1] * normal  # u in the plane, near +x
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(normal, u)
    offs = rng.normal(0.0, 1.0, (n, N_DOTS, 2)) * (dsig * C.INCH)[:, None, None]
    fb, fs = N.fabrication_terms(jnp.asarray(offs, jnp.float32))
    tv = N.TargetView(jnp.asarray(centre, jnp.float32), jnp.asarray(u, jnp.float32),
                      jnp.asarray(v, jnp.float32), jnp.asarray(normal, jnp.float32))
    keys = jax.random.split(jax.random.PRNGKey(seed), n)

    def observe(key, target, intensity, fab_bias, fab_shape, dots):
        # The per-dot offsets reach the dot-level model too (dot_model = 1).
        return N.observe(params, key, jnp.zeros(3), jnp.eye(3), target, intensity, intr, fab_bias, 0.0,
                         fab_shape, dot_offsets=dots)

    obs = jax.jit(jax.vmap(observe))(keys, tv, jnp.asarray(inten, jnp.float32), fb, fs,
                                     jnp.asarray(offs, jnp.float32))
    det = np.asarray(obs.detected)
    pos = np.asarray(obs.position, np.float64)
    bled = np.asarray(obs.bled)
    lit = np.asarray(obs.lit)
    names = np.array([f"r{r:05.2f} i{i:.2f} dot{d:.3f}" for r, i, d in cells])
    cols = {"cell": names[cell], "side": ["l"] * n,
            "range_in": r_in, "dot_sigma_in": dsig, "intensity": inten, "lens": [lens] * n,
            "true_x_m": centre[:, 0], "true_y_m": centre[:, 1], "true_z_m": centre[:, 2],
            "detected": det, "shadow_scale": np.zeros(n),
            "status": np.where(det, "ok", np.where(bled, "bled", np.where(~lit, "no_target", "too_few_dots"))),
            "mask_du_m": np.zeros(n), "mask_dv_m": np.zeros(n)}
    for a, vec in (("u", u), ("v", v), ("n", normal)):
        for j, ax in enumerate("xyz"):
            cols[f"{a}_cam_{ax}"] = vec[:, j]
    for j, ax in enumerate("xyz"):
        cols[f"est_{ax}_m"] = np.where(det, pos[:, j], np.nan)
    for j in range(N_DOTS):
        cols[f"dot{j}_du_m"], cols[f"dot{j}_dv_m"] = offs[:, j, 0], offs[:, j, 1]
    return pd.DataFrame(cols)
