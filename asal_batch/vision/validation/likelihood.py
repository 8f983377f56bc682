"""The likelihood of rendered-image results under the statistical camera model.

The batch runs draw pose estimates from the statistical camera model
(:mod:`asal_batch.sensing`); the calibration
(:mod:`asal_batch.vision.validation.fit`) fits its parameters to what the real
image pipeline (:mod:`asal_batch.vision.pipeline`) reports on rendered images
of the same scene, so that the thousands of cheap episodes inherit the
pipeline's accuracy and failure rates (validation is a comparison of two runs
that differ only in the sensor). This module is what that fit maximises: the
table it reads, the model's moments per image, the negative log-likelihood,
and the spread term.

Data
----
A table (pandas DataFrame), one row per rendered image, with the columns of
:data:`REQUIRED_COLUMNS` (SI units;
:func:`asal_batch.vision.validation.shooter.render_images` makes it, the
validation writes it as ``images.csv``): the true target centre ``p`` and axes
``u, v, n`` in the camera frame (OpenCV axes), the light intensity, the lens, the per-dot
fabrication offsets and mask shift the rendered target carried, whether the
pipeline reported a pose for the correct ("own") target, and its estimate.

Likelihood
----------
For image ``i`` let ``(b_i, (s_i, a_i, rho_i)) = fabrication_terms(dots_i,
mask_i)`` (:func:`asal_batch.sensing.fabrication_terms`), ``f_i`` the
focal length, ``z_i`` the depth and ``e_i = est_i - p_i`` the pipeline's error.
The parameters ``theta`` are those of
:class:`~asal_batch.sensing.NoiseModelParams`; the model quantities are
exactly those of :func:`~asal_batch.sensing.observe`:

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
  (:func:`~asal_batch.sensing.log_exposure`) and ``p_lit``, ``p_bleed``
  of :func:`~asal_batch.sensing.detection_probabilities` (the bleeding
  threshold scaled by ``(s_i / s_ref)^exposure_bleed_size_exponent``, ``s_i =
  f_i / |p_i|`` the image scale),
  ``p_fit`` of :func:`~asal_batch.sensing.fit_probability`.

Dot-level model (``dot_model = 1``): the mean is the planar pose
(:func:`~asal_batch.sensing.planar_pose`) of the exact images of the
fabricated dots plus the shadow, the per-axis std the centroid noise
(:func:`~asal_batch.sensing.dot_sigma`) times the pose's sensitivity to
it, ``p_fit`` is taken on the pose's reprojection error, and the position term
is a two-component mixture: with probability ``Phi(-gap / (s |grad gap|))``
(``gap`` the two IPPE branches' reprojection-error difference) the other
branch's centre is the mean. The dots' apparent plane lies
``dot_plane_offset_m`` behind them (the model is linear in that fraction of a
millimetre: the planar pose's derivative with respect to it is precomputed),
and the outlier probability of an image grows once its brightest dot passes
``dot_outlier_exposure`` (``dot_saturated_outlier_prob``). With ``exposure_model = 1`` the
exposures are each dot's lighting by the housing lamps
(:func:`~asal_batch.sensing.exposure_terms`): ``p_lit`` of the dimmest
dot, ``p_bleed`` of the closest pair and, independently, of the brightest dot
outgrowing the pipeline's size test (``exposure_oversize``); with
``bleed_reach_law = 1`` both thresholds scale with the dot's image size as the
bloom's reach (:func:`~asal_batch.sensing.bloom_threshold_factor`).

With ``y_i = 1`` when the pipeline reported a pose for the own target (a
wrong target, a bled or under-lit pattern, a rejected fit all give 0)::

    NLL(theta) = - sum_i [ y_i log P_i + (1 - y_i) log(1 - P_i) ]
                 - sum_{i: y_i = 1} sum_{k in x, y, z} log N_k(e_ik)

with ``N_k`` the normal density of mean ``mu_ik`` and std ``sigma_ik``, or, when
the outlier probability ``pi_i`` is fitted or nonzero, the mixture
``(1 - pi) N(mu, sigma^2) + pi N(mu, (outlier_scale sigma)^2)``. The three axes
are treated as independent (per-axis Gaussian terms). Probabilities are
clipped to [1e-6, 1 - 1e-6].

The spread term (:func:`spread_loss`) is the second part of the objective of
the spread stage (:mod:`asal_batch.vision.validation.fit`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from asal_batch import constants as C
from asal_batch import sensing as N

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
            the fabricated dots (:func:`~asal_batch.sensing.planar_pose`)
            (n, 3) [m] (camera frame), for the dot-level model.
        dot_gain: Its sensitivity to centroid noise per camera axis and
            image axis (:func:`~asal_batch.sensing.dot_pose_sensitivity`)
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
    intr: N.CameraIntrinsics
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
        ``acceptance.exact_model_misses`` draw from. (Inflating the branch term
        too would overstate the spread of ambiguous, sometimes over-exposed
        images by up to a factor ``k``.)

        Args:
            outlier_scale: ``NoiseModelParams.outlier_scale`` (an outlier's noise multiplier).
        """
        pi = self.p_outlier[:, None]
        q = self.p_alt[:, None]
        return jnp.sqrt(self.sigma**2 * (1.0 - pi + pi * outlier_scale**2)
                        + q * (1.0 - q) * (self.mean_alt - self.mean) ** 2)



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
    intr = N.CameraIntrinsics(f_px=jnp.asarray(f_px), cx=jnp.asarray(ones * (w - 1) / 2),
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
    """Moments of one image (camera frame); mirrors ``sensing.observe`` term by term."""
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
    # sensing.dot_level_position draws them.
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
    return nll_of_moments(params, image_moments(params, batch, use_shape), batch, mixture)


def nll_of_moments(params: N.NoiseModelParams, mo: Moments, batch: ImageBatch, mixture: bool) -> jnp.ndarray:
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


def log_spread_ratios(params: N.NoiseModelParams, mo: Moments, groups: SpreadGroups) -> jnp.ndarray:
    """log(sd_model / sd_pipeline) per group and camera axis (G, 3) (meaningless where not used)."""
    n_groups = groups.counts.shape[0]
    cnt = jnp.maximum(groups.counts, 1.0)[:, None]

    def group_mean(x):
        return jax.ops.segment_sum(x, groups.codes, n_groups + 1)[:n_groups] / cnt

    # acceptance.model_cell_spread per group, in JAX (grouped, differentiable):
    # mean predicted variance plus the variance of the predicted means.
    mean = mo.mixture_mean()
    var = group_mean(mo.predictive_sigma(params.outlier_scale) ** 2)
    var = var + jnp.maximum(group_mean(mean**2) - group_mean(mean) ** 2, 0.0)
    return 0.5 * jnp.log(jnp.maximum(var, N.float_tiny(var))) - groups.log_sd


def spread_of_moments(params: N.NoiseModelParams, mo: Moments, groups: SpreadGroups) -> jnp.ndarray:
    """:func:`spread_loss` from already computed moments."""
    r = log_spread_ratios(params, mo, groups)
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
    return spread_of_moments(params, image_moments(params, batch, use_shape), groups)


