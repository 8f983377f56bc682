"""Parameters of the statistical camera model: :class:`NoiseModelParams`."""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import jax
import numpy as np

from asal_batch import constants as C


@dataclasses.dataclass(frozen=True)
class NoiseModelParams:
    """Every parameter of the statistical camera model, with its default.

    A frozen dataclass registered as a JAX pytree whose leaves are all floats,
    so a parameter set can be traced, vmapped over (a sweep of parameter
    values) and differentiated (maximum-likelihood calibration against
    rendered images writes a file with :meth:`save_json`). Flags (``dot_model``,
    ``exposure_model``, ``bleed_reach_law``) are floats too, so a parameter set
    stays a pytree of floats (traced, vmapped, flat JSON) and a flag can change
    without a new trace.

    Each field is documented where it is declared. "§N" is the paper's
    section; "choice" is ours, with the reason. The fields serve, by term:

    * position noise: ``pixel_sigma_*`` (target level), ``outlier_*`` (both
      position models);
    * fabrication: ``fab_gain`` (the target-level bias), the shape gains
      ``fab_scale_gain``, ``fab_aniso_gain``, ``fab_noise_*``,
      ``fab_residual_*`` (target level, used only when ``observe`` is given
      ``fab_shape``), and the fit rejection of both models,
      ``fab_fit_limit_px``, ``fab_fit_width``;
    * shadows: ``shadow_gain``;
    * lighting and bleeding: ``exposure_*``, ``beam_exponent``,
      ``bleed_reach_law``, ``bleed_blur_px``;
    * field of view: ``border_margin_px``, ``max_view_angle_deg``;
    * angles: ``angle_sigma_deg``, ``flip_prob``;
    * the dot-level position model: ``dot_*``.

    The declaration order is the order of :meth:`field_names` and of the
    pytree leaves.
    """

    #: Std of the target-centre image position per axis [px], from the dot
    #: centroids. choice: 0.5 px per dot centroid (a thresholded blob of ~18 px
    #: diameter at 12 in, 1990s frame grabber) averaged over the five dots,
    #: 0.5 / sqrt(5) ~ 0.22, rounded to 0.25. Gives 0.0034 in lateral std at
    #: 12 in with the 12 mm lens.
    pixel_sigma_px: float = 0.25
    #: Std of the apparent pattern scale [px] in
    #: ``sigma_r = pixel_sigma_range_px * z^2 / (f_px * TARGET_EXTENT)``.
    #: choice, set from §3 ("consistently within +/-0.25 in along all three
    #: axes"): 0.35 px gives sigma_r = 0.073 in at 12 in (12 mm lens), so
    #: 99.94 % of range errors lie within 0.25 in (3.4 sigma), and 0.146 in
    #: with the 6 mm lens (91 % within 0.25 in) -- the 12 mm lens is the more
    #: accurate one (§3). Larger than ``pixel_sigma_px`` because scale is a
    #: difference of dot positions and is hurt by blur and blooming.
    pixel_sigma_range_px: float = 0.35
    #: Probability that a translation estimate is a gross outlier (noise scaled
    #: by ``outlier_scale``). choice: 0.0, the paper reports the translations
    #: "consistently" within bounds; kept so a calibration can fit a heavy tail.
    outlier_prob: float = 0.0
    #: Noise multiplier of an outlier. choice: 5.0 (used only when
    #: ``outlier_prob`` > 0).
    outlier_scale: float = 5.0
    #: Gain from the effective fabrication bias (dot-location errors, mask
    #: shift; §3, §7) to the pose estimate. choice: 1.0, a rigid shift of the
    #: dot pattern on the plate moves the estimated target centre by the same
    #: amount.
    fab_gain: float = 1.0
    #: Apparent centroid shift per unit tan(incidence angle) of the light [m]
    #: (§3: off-axis lighting shadows shift dot centroids). The mask around
    #: each dot has a thickness t; light arriving at incidence theta shades a
    #: crescent of width t*tan(theta) on the side facing the light, moving the
    #: lit centroid by ~t*tan(theta)/2 AWAY from the light ring centre (taken
    #: at the optical centre: the lights ring the lens). choice: 0.01 in (a
    #: 0.02 in mask-plus-adhesive laminate, fig. 23); scale it per study with
    #: ``shadow_scale``.
    shadow_gain: float = 0.01 * C.INCH
    #: Exposure below which dots are too dim to threshold (under-lit, §7 third
    #: problem). choice: 0.35, so that at 12 in a pattern at the edge of the
    #: 12 mm image (centre 3.55 in off axis, E = 0.72) is found with p_lit =
    #: 0.997 (0.989 in the corner), while at the edge of the 6 mm image (7.9 in
    #: off axis, E = 0.24) it is lit with p_lit = 0.04: the wide lens sees
    #: farther but under-lights there (§7: a target "not sufficiently
    #: illuminated").
    exposure_min: float = 0.35
    #: Logistic width of the under-lit transition in log-exposure. choice: 0.12
    #: (p_lit = 0.9998 at E = 1).
    exposure_min_width: float = 0.12
    #: Exposure above which saturated dots bloom and bleed together (§7 second
    #: problem). choice: (12 / 7.5)^2 = 2.56, i.e. the fixed 12-in level bleeds
    #: at 7.5 in with 50 % probability, so that with fixed lighting failures
    #: sit almost all below 8 in and are nearly certain at 5.75 in (E = 4.36),
    #: as §7 describes.
    exposure_bleed: float = (C.VAP_RANGE_IN / 7.5) ** 2
    #: Logistic width of the bleeding transition in log-exposure. choice: 0.1
    #: (saturation sets in over about +/-10 % exposure: p_bleed = 1e-4 at E = 1,
    #: 0.995 at 5.75 in).
    exposure_bleed_width: float = 0.1
    #: Exponent n of the beam falloff cos(theta_off)^n of the lights, theta_off
    #: the angle off the camera axis. choice: 6, a half-power half-angle of
    #: ~28 deg for small housing lamps.
    beam_exponent: float = 6.0
    #: Clearance between each dot's image and the image border [px] for the
    #: target to count as in view (the dot's own image radius f*r_dot/z is
    #: added). choice: 2 px, a blob cut by the border has a biased centroid and
    #: the pattern test rejects it.
    border_margin_px: float = 2.0
    #: Largest angle between the target normal and the line of sight at which
    #: the pattern is still found [deg]. choice: 60 deg, retro-reflective tape
    #: returns little light beyond it and the dots become thin ellipses.
    max_view_angle_deg: float = 60.0
    #: Std of the noise on each estimated angle (roll, pitch, yaw) [deg].
    #: choice: 15 deg, "almost random" (§3, figs. 13-15): about 74 % of
    #: estimates are more than 5 deg off.
    angle_sigma_deg: float = 15.0
    #: Probability that the planar pose ambiguity picks the wrong branch
    #: (normal mirrored about the line of sight: pitch and yaw flip relative to
    #: the line of sight). choice: 0.5, a planar target seen nearly face-on
    #: gives no information on the branch.
    flip_prob: float = 0.5
    #: Extra range dependence of the lateral noise: ``sigma_lat`` is multiplied
    #: by ``(z / r_ref)^k`` (``r_ref`` the VAP range). choice: 0.0 (the pinhole
    #: law); a calibration against rendered images may fit it (centroid noise
    #: in pixels grows as the dots shrink with range).
    pixel_sigma_exponent: float = 0.0
    #: The same for the range noise ``sigma_r``. choice: 0.0.
    pixel_sigma_range_exponent: float = 0.0
    #: Range error per unit isotropic scale error ``s`` of the dot pattern
    #: (``fab_shape[0]``): the estimate is scaled by ``1 - fab_scale_gain * s -
    #: fab_aniso_gain * a``. choice: 0.0 by default, because the default range
    #: noise (``pixel_sigma_range_px``) already stands for every range error,
    #: fabrication included; the calibration on renders fits it near 1 (depth
    #: from apparent size) together with a much smaller pixel noise.
    fab_scale_gain: float = 0.0
    #: Range bias per unit anisotropic stretch ``a`` (``fab_shape[1]``, >= 0).
    #: choice: 0.0 (calibrated on renders: 0.3-0.5).
    fab_aniso_gain: float = 0.0
    #: Image RMS of the dot errors no planar pose explains (``fab_shape[2] * f
    #: / z``; the planar pose's reprojection error in the dot-level model) [px]
    #: at which the pipeline rejects the pattern half the time (its
    #: reprojection limit, 1.5 px in the pipeline). choice: 1e6 px, never
    #: (calibrated on renders: about 2-3 px at target level).
    fab_fit_limit_px: float = 1.0e6
    #: Logistic width of that rejection in log residual. choice: 0.15.
    fab_fit_width: float = 0.15
    #: Lateral std added per metre of the unexplained dot residual ``rho``
    #: (``fab_shape[2]``): the part of the dot errors no similarity explains
    #: still moves the planar pose's centre a little. choice: 0.0 (renders:
    #: about 0.25).
    fab_noise_lateral_gain: float = 0.0
    #: Relative range std added per unit ``rho / extent``. choice: 0.0
    #: (renders: about 0.3).
    fab_noise_range_gain: float = 0.0
    #: Range bias per unit ``rho / extent``: a pattern distorted in a way no
    #: planar pose explains tends to be fitted closer (the estimate is scaled
    #: by an extra ``1 - gain * rho / extent``). choice: 0.0 (renders: about
    #: 0.1).
    fab_residual_range_gain: float = 0.0
    #: Dependence of the bleeding threshold on the pattern's image size (with
    #: ``bleed_reach_law`` = 0): ``exposure_bleed`` is multiplied by ``(s /
    #: s_ref)^k`` with ``s = f / r`` [px/m] and ``s_ref`` the 12 mm lens at the
    #: VAP. Bloom of a given exposure reaches a fixed number of pixels, so dots
    #: imaged smaller (farther, or a shorter lens) merge at a lower exposure.
    #: choice: 0.0, a threshold independent of the image size
    #: (``studies/noise_params_calibrated.json`` has the value fitted on the
    #: renders).
    exposure_bleed_size_exponent: float = 0.0
    #: Range bias per unit ``(rho / extent)^2`` (the estimate is scaled by an
    #: extra ``1 - gain * (rho / extent)^2``): the pipeline's range bias grows
    #: faster than linearly with the unexplained residual (on renders at dot
    #: sigma 0.03 in the range bias is 0.05-0.15 in more negative than the
    #: linear term alone gives; calibrated there: about 6.5, with the linear
    #: gain then near 0). choice: 0.0, off.
    fab_residual_range_quad_gain: float = 0.0
    #: 1.0 selects the dot-level position model, 0.0 the target-level one. The
    #: dot-level model (:mod:`asal_batch.sensing.dot_model`) projects each
    #: fabricated dot (``dot_offsets``, ``mask_shift`` given to ``observe``)
    #: through the true camera pose, adds centroid noise of ``dot_sigma_px``
    #: per dot and axis, and solves the planar pose the way the pipeline does
    #: (:func:`asal_batch.sensing.planar_pose.planar_pose`): fabrication and
    #: pixel noise then reach the estimate through the estimator itself, and
    #: the fit is rejected on its reprojection error against
    #: ``fab_fit_limit_px``. The target-level terms (``pixel_sigma_*``,
    #: ``fab_gain``, the shape gains) are then unused. choice: 0.0, the
    #: target-level model; the calibrated file of ``asal-batch validate`` sets
    #: it.
    dot_model: float = 0.0
    #: Centroid noise of one dot per image axis [px] at exposure 1 and the
    #: 12 mm lens at the VAP (dot-level model). choice: 0.05 px, a few
    #: hundredths of a pixel: the blobs span hundreds of pixels and the CCD
    #: noise averages out (the calibrated file has the value fitted on the
    #: renders).
    dot_sigma_px: float = 0.05
    #: ``dot_sigma_px`` is multiplied by ``E^k`` (``E`` the exposure of the
    #: target's centre). choice: 0.0.
    dot_sigma_exposure_exponent: float = 0.0
    #: ``dot_sigma_px`` is multiplied by ``(s / s_ref)^k`` (``s`` the image
    #: scale, as for bleeding). choice: 0.0.
    dot_sigma_scale_exponent: float = 0.0
    #: Extra centroid noise of saturated dots [px], added in quadrature with
    #: weight ``sigmoid((log E_peak - log dot_saturation_exposure) /
    #: dot_saturation_width)`` (``E_peak`` the brightest dot's exposure): a
    #: clipped dot's centroid comes from the edge of its plateau, not its
    #: intensity profile. choice: 0.0.
    dot_saturated_sigma_px: float = 0.0
    #: Exposure at which that noise is half on. choice: 1.0.
    dot_saturation_exposure: float = 1.0
    #: How far behind the dots' centres (along the target normal, away from the
    #: camera) their apparent pattern lies [m] (dot-level model). The dots
    #: stand proud of the mask and are lit from the camera ring: their visible
    #: faces, their side walls and the brightness gradient across each dot
    #: move the intensity centroids, which scales the pattern about the point
    #: of the target nearest the lights. That reads as a small range error and
    #: a lateral one towards that point, growing at close range. choice: 0.0
    #: (the renders give about 6e-5 m, the size of the 0.003 in relief).
    dot_plane_offset_m: float = 0.0
    #: Extra probability, for over-exposed images, that the centroids are
    #: outliers (noise times ``outlier_scale``): where the plateau of a clipped
    #: dot starts to bloom, its edge moves by a pixel on one side only. Added
    #: to ``outlier_prob`` once the brightest dot passes
    #: ``dot_outlier_exposure`` (logistic of width
    #: :data:`asal_batch.sensing.dot_model.DOT_OUTLIER_WIDTH`). choice: 0.0.
    dot_saturated_outlier_prob: float = 0.0
    #: Which exposure the lighting terms use. 0: one exposure per target,
    #: ``intensity * (r_ref / r)^2 * cos(theta_off)^beam_exponent`` at its
    #: centre (:func:`asal_batch.sensing.exposure.log_exposure`). 1: the
    #: housing's five spotlights and the room light lighting each dot
    #: (:func:`asal_batch.sensing.exposure.dot_log_exposures`, the lights of
    #: :mod:`asal_batch.constants`): the dimmest dot sets whether the target
    #: is lit, the closest pair of dots whether it bleeds (both must bloom
    #: across their gap), the brightest dot the saturated-dot terms and the
    #: centre the centroid noise. A target off the lights' axis is lit
    #: unevenly, so its two sides bleed at different ranges. choice: 0.0, one
    #: exposure per target; the calibrated file sets 1.
    exposure_model: float = 0.0
    #: Logistic width of the saturated-dot noise's onset in log exposure.
    #: choice: 0.1, as the bleed transition.
    dot_saturation_width: float = 0.1
    #: The saturated-dot noise along the CCD columns (image y) over that across
    #: them: an over-full well spills along its column first
    #: (``CCDParams.bloom_column_stretch``). choice: 1.0.
    dot_saturated_column_ratio: float = 1.0
    #: Exposure of the brightest dot above which the saturated-image outliers
    #: start. choice: 1.0.
    dot_outlier_exposure: float = 1.0
    #: RMS common radial move of the dots once the brightest dot blooms [px]: a
    #: change of the pattern's image scale, which the planar pose reads as
    #: range. The CCD's bloom levels are discrete, and a level fills a whole
    #: ellipse at once from a dot's brighter side, so dots lit alike move
    #: together rather than independently, and independent centroid noise
    #: hardly changes the scale. Weighted by
    #: :func:`asal_batch.sensing.dot_model.dot_bloom_common_weight`. choice:
    #: 0.0324 px, measured, not fitted: the bloom's common modes of the renders
    #: (:func:`asal_batch.vision.validation.bloom.bloom_common_modes`) at
    #: brightest-dot exposures 0.98-1.04 on the fit ranges (12 and 9 in, both
    #: lenses and cameras, 12 poses each, seed 1, 480 images; 0.035 at the
    #: held-out 10.5 in). The rendered table cannot pin it: few of its fit
    #: images are in that band.
    dot_bloom_common_radial_px: float = 0.0324
    #: RMS common move of the dots along image x once the brightest dot blooms
    #: [px] (a lateral error). choice: 0.0258 px, measured as
    #: ``dot_bloom_common_radial_px`` (0.026 at 10.5 in).
    dot_bloom_common_x_px: float = 0.0258
    #: The same along image y, the CCD columns, where the bloom reaches
    #: farther. choice: 0.042 px, measured as ``dot_bloom_common_radial_px``
    #: (0.048 at 10.5 in).
    dot_bloom_common_y_px: float = 0.042
    #: Brightest-dot exposure at which those common moves start. choice: 0.977,
    #: where the renders' dots start to move: a dot's brightest pixel is 1.13
    #: times its model exposure and the CCD model blooms from 1.1 full wells.
    dot_bloom_common_exposure: float = 0.977
    #: Exposure of the brightest dot above which its bloom makes it too big for
    #: the pattern (the pipeline's dot-size test,
    #: ``PipelineParams.dot_size_range``, rejects a blob more than 2.5 times
    #: the dot's expected diameter) and the image counts as bled, even while
    #: the closest pair is still apart. The exposure of the reference image
    #: scale (the 12 mm lens at the VAP); at other scales it follows the
    #: bloom's reach (:func:`asal_batch.sensing.exposure.bloom_threshold_factor`
    #: with :data:`asal_batch.sensing.exposure.OVERSIZE_REACH_RADII`), with the
    #: width ``exposure_bleed_width`` of the bleeding threshold. It matters
    #: where a target is lit unevenly: the rendered left target of install 5,
    #: off the lamps' axis, has its brightest dot 1.17 times brighter than the
    #: dimmer of its closest pair, and fails by an oversized dot at ranges
    #: where its pair has not merged. choice: 1e6 (off).
    exposure_oversize: float = 1.0e6
    #: How the bleeding threshold ``exposure_bleed`` scales with the image. 0:
    #: as ``(s / s_ref)^exposure_bleed_size_exponent``. 1: as the bloom's reach
    #: (:func:`asal_batch.sensing.exposure.bloom_threshold_factor` with
    #: :data:`asal_batch.sensing.exposure.PAIR_REACH_RADII`), the law the
    #: oversized-dot threshold always follows, with nothing fitted. choice:
    #: 0.0, the power law; the calibrated file sets 1 (in
    #: leave-one-range-out cross-validation on the renders it predicted the
    #: left-out detections better than the fitted power law).
    bleed_reach_law: float = 0.0
    #: The blur margin of the bloom-reach law [px]: the bloom spreads from a
    #: dot's over-full core, which lies inside its blurred edge, so a failure
    #: needs ``reach_radii * r + bleed_blur_px`` pixels of reach
    #: (:func:`asal_batch.sensing.exposure.bloom_threshold_factor`). A margin
    #: fixed in pixels weighs more for dots imaged small: the 6 mm lens's dots,
    #: half the 12 mm's size, bleed at a higher exposure than the reach alone
    #: says. Used with ``bleed_reach_law`` = 1 by both bleeding thresholds; a
    #: fit keeps it below one full well of bloom
    #: (:data:`~asal_batch.sensing.exposure.BLOOM_PX_PER_FULLWELL`). choice:
    #: 0.0, no margin; the calibrated file has the value fitted on the renders
    #: (4.18 px).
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
