"""The fittable parameters of the statistical camera model: transforms, starts, groups, identification.

A calibration (:mod:`asal_batch.vision.validation.fit`) fits the parameters
of :class:`~asal_batch.sensing.NoiseModelParams` that the data identify
(:func:`identifiable_parameters`; the others stay at their start values).
Positive parameters are fitted as logs, the logistic widths as the log of
their excess over a floor (:func:`width_floor`), the range exponents as they
are, the outlier probabilities as logits, a length of a fraction of a
millimetre (``dot_plane_offset_m``) in millimetres, the blur margin of the
bloom-reach law as a logistic below :data:`BLEED_BLUR_MAX_PX`
(:func:`to_free`, :func:`from_free`). Parameters whose default switches a
term off (a gain of 0, a rejection limit of 1e6 px) start from a value where
the likelihood has a gradient (:data:`FIT_START`, :func:`start_params`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from asal_batch import constants as C
from asal_batch import sensing as N
from asal_batch.vision.validation.likelihood import N_DOTS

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


#: Largest blur margin of the bloom-reach law a fit may reach [px]
#: (``NoiseModelParams.bleed_blur_px``, a logistic transform). choice: the
#: bloom of one full well of excess charge (``BLOOM_PX_PER_FULLWELL``, 20 px):
#: a blurred edge wider than that is not a blur. On a table with one lens and
#: few bled images the margin is barely identified, and unbounded it runs to
#: 1749 px (``asal-batch validate --quick``), a law with no size dependence.
BLEED_BLUR_MAX_PX = float(N.BLOOM_PX_PER_FULLWELL)


def to_free(name: str, value: float) -> float:
    """A parameter's value in the free coordinate Adam moves (:data:`TRANSFORMS`).

    Args:
        name: Parameter name (a key of :data:`TRANSFORMS`).
        value: Its value in the model's units.

    Returns:
        The free coordinate (the inverse of :func:`from_free`).
    """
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


def from_free(name: str, x):
    """A parameter's model value from its free coordinate (:data:`TRANSFORMS`; traceable).

    Args:
        name: Parameter name (a key of :data:`TRANSFORMS`).
        x: The free coordinate (a JAX scalar).

    Returns:
        The value in the model's units.
    """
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


#: The bloom's common dot moves: measured on the fit ranges by
#: :func:`asal_batch.vision.validation.bloom.bloom_common_modes`, not fitted
#: to the table (its fit images hardly sample the exposures where they start).
BLOOM_COMMON_PARAMETERS = ("dot_bloom_common_radial_px", "dot_bloom_common_x_px", "dot_bloom_common_y_px",
                           "dot_bloom_common_exposure")
#: Parameters of the dot-level model only (``dot_model`` = 1).
DOT_PARAMETERS = ("dot_sigma_px", "dot_sigma_exposure_exponent", "dot_sigma_scale_exponent",
                  "dot_saturated_sigma_px", "dot_saturation_exposure", "dot_plane_offset_m",
                  "dot_saturated_outlier_prob", "dot_saturated_column_ratio", "dot_outlier_exposure",
                  "exposure_oversize", "bleed_blur_px") + BLOOM_COMMON_PARAMETERS
#: Parameters the dot-level fit adds that a target-level fit keeps (the
#: heavy tail of partly hidden dots, which a target-level fit leaves out).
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

#: Parameters the spread stage refines: the centroid noise and the outlier
#: rates, everything that sets the spread and nothing that sets the mean or
#: the detection.
SPREAD_PARAMETERS = ("dot_sigma_px", "dot_sigma_exposure_exponent", "dot_sigma_scale_exponent",
                     "dot_saturated_sigma_px", "dot_saturation_exposure", "dot_saturated_column_ratio",
                     "outlier_prob", "dot_saturated_outlier_prob", "dot_outlier_exposure")

# ---------------------------------------------------------------------------
# Which parameters the data identify
# ---------------------------------------------------------------------------
class _TableFacts(NamedTuple):
    """What the identification rules count on a calibration table (per image unless noted)."""

    det: np.ndarray  # pose of the own target
    status: np.ndarray  # pipeline status
    wrong: np.ndarray  # a wrong target reported
    has_dots: np.ndarray  # dot offsets drawn
    has_fab: np.ndarray  # dot offsets or a mask shift drawn
    n_det: int
    depth_ratio: float  # largest / smallest depth of the detected images
    log_scale: np.ndarray  # log image scale (focal length / distance)
    log_e: np.ndarray  # the default model's log exposure


def _table_facts(df) -> _TableFacts:
    """The counts and spans of a table that :func:`identifiable_parameters` decides on."""
    det = df["detected"].to_numpy().astype(bool)
    status = df["status"].astype(str).to_numpy() if "status" in df.columns else np.where(det, "ok", "no_target")
    wrong = df["wrong_target"].to_numpy().astype(bool) if "wrong_target" in df.columns else np.zeros(len(df), bool)
    dots = df[[f"dot{j}_d{a}_m" for j in range(N_DOTS) for a in "uv"]].to_numpy(dtype=float)
    mask = df[["mask_du_m", "mask_dv_m"]].to_numpy(dtype=float)
    has_dots = np.any(dots != 0.0, axis=1)
    n_det = int(det.sum())
    z = df["true_z_m"].to_numpy(dtype=float)[det]
    p_true = jnp.asarray(df[["true_x_m", "true_y_m", "true_z_m"]].to_numpy(dtype=float), jnp.float32)
    f_px = np.array([C.focal_px(str(lens)) for lens in df["lens"]])
    log_scale = np.asarray(N.log_image_scale(p_true, jnp.asarray(f_px, jnp.float32)))
    log_e = np.asarray(N.log_exposure(N.NoiseModelParams(), p_true,
                                      jnp.asarray(df["intensity"].to_numpy(dtype=float), jnp.float32)))
    return _TableFacts(det=det, status=status, wrong=wrong, has_dots=has_dots,
                       has_fab=has_dots | np.any(mask != 0.0, axis=1), n_det=n_det,
                       depth_ratio=float(z.max() / z.min()) if n_det else 1.0, log_scale=log_scale, log_e=log_e)


@dataclasses.dataclass
class _Choice:
    """The parameters chosen so far (in order) and a reason for every parameter decided."""

    names: list[str] = dataclasses.field(default_factory=list)
    reasons: dict[str, str] = dataclasses.field(default_factory=dict)

    def decide(self, name: str, ok: bool, why_yes: str, why_no: str) -> None:
        """Fit ``name`` when ``ok``; record why or why not."""
        self.reasons[name] = why_yes if ok else why_no
        if ok:
            self.names.append(name)


def _decide_target_level(ch: _Choice, t: _TableFacts) -> None:
    """The target-level model's pixel noise, its range exponents and the fabrication gains."""
    n_det, ratio = t.n_det, t.depth_ratio
    ch.decide("pixel_sigma_px", n_det >= 10, f"{n_det} poses of the own target", f"only {n_det} poses")
    ch.decide("pixel_sigma_range_px", n_det >= 10, f"{n_det} poses of the own target", f"only {n_det} poses")
    for nm in ("pixel_sigma_exponent", "pixel_sigma_range_exponent"):
        ch.decide(nm, n_det >= 10 and ratio >= 1.3, f"depths span a ratio of {ratio:.2f}",
                  f"depth ratio {ratio:.2f} < 1.3 (range dependence not identified)")
    n_fab = int(np.sum(t.det & t.has_fab))
    n_dot = int(np.sum(t.det & t.has_dots))
    ch.decide("fab_gain", n_fab >= 10, f"{n_fab} detected images with fabrication errors",
              f"only {n_fab} detected images with fabrication errors")
    for nm in ("fab_scale_gain", "fab_aniso_gain", "fab_noise_lateral_gain", "fab_noise_range_gain",
               "fab_residual_range_gain", "fab_residual_range_quad_gain"):
        ch.decide(nm, n_dot >= 10, f"{n_dot} detected images with dot offsets",
                  f"only {n_dot} detected images with dot offsets")


def _decide_fit_rejection(ch: _Choice, t: _TableFacts, min_events: int, min_width_events: int) -> None:
    """The fit-rejection limit and width, from the fits the pipeline rejected among offset dots."""
    rejected = t.has_dots & ~t.det & ((t.status == "too_few_dots") | t.wrong)
    acc = t.has_dots & t.det
    n_rej, n_acc = int(rejected.sum()), int(acc.sum())
    ch.decide("fab_fit_limit_px", n_rej >= min_events and n_acc >= min_events,
              f"{n_rej} fits rejected, {n_acc} accepted", f"{n_rej} fits rejected (< {min_events})")
    ch.decide("fab_fit_width", n_rej >= min_width_events and n_acc >= min_width_events,
              f"{n_rej} fits rejected, {n_acc} accepted", f"{n_rej} fits rejected (< {min_width_events})")


def _decide_bleeding(ch: _Choice, t: _TableFacts, min_events: int, min_width_events: int) -> None:
    """The bleeding threshold, its width and image-scale exponent, from the bled images."""
    n_det = t.n_det
    bled = t.status == "bled"
    n_bled = int(np.sum(bled))
    fit_bleed = n_bled >= min_events and n_det >= min_events
    ch.decide("exposure_bleed", fit_bleed, f"{n_bled} bled images", f"{n_bled} bled images (< {min_events})")
    # The brightest dot differs from the closest pair only with per-dot
    # lighting: fitted by the dot-level calibration (DOT_PARAMETERS).
    ch.decide("exposure_oversize", fit_bleed and n_bled >= min_width_events, f"{n_bled} bled images",
              f"{n_bled} bled images (< {min_width_events})")
    ch.decide("exposure_bleed_width", n_bled >= min_width_events and n_det >= min_width_events,
              f"{n_bled} bled images", f"{n_bled} bled images (< {min_width_events})")
    span = float(np.exp(t.log_scale[bled].max() - t.log_scale[bled].min())) if n_bled else 1.0
    ch.decide("exposure_bleed_size_exponent", fit_bleed and n_bled >= min_width_events and span >= 1.3,
              f"bled images span an image-scale ratio of {span:.2f}",
              f"bled images span an image-scale ratio of {span:.2f} (< 1.3, or too few)")


def _decide_under_lit(ch: _Choice, t: _TableFacts, min_events: int, min_width_events: int) -> None:
    """The lit threshold and its width, from the under-lit images (or the dimmest detected ones)."""
    n_det = t.n_det
    n_dark = int(np.sum((t.status == "no_target") & ~t.wrong))
    # With no under-lit image the data still bound the threshold from above: the
    # dimmest detected images (exposure below twice the default threshold) say it
    # lies below them, and the fit moves it there instead of keeping a default the
    # images contradict.
    n_dim = int(np.sum(t.det & (t.log_e < math.log(2.0 * N.NoiseModelParams().exposure_min))))
    ch.decide("exposure_min", (n_dark >= min_events or n_dim >= min_width_events) and n_det >= min_events,
              f"{n_dark} under-lit images, {n_dim} detected at exposure < {2 * N.NoiseModelParams().exposure_min:g}",
              f"{n_dark} under-lit (no_target) images (< {min_events}) and {n_dim} dim detections")
    ch.decide("exposure_min_width", n_dark >= min_width_events and n_det >= min_width_events,
              f"{n_dark} under-lit images", f"{n_dark} under-lit images (< {min_width_events})")


def _decide_dot_level(ch: _Choice, t: _TableFacts, df) -> None:
    """The dot-level model's centroid noise, saturation, apparent plane and heavy tail."""
    det, n_ok, ratio = t.det, t.n_det, t.depth_ratio
    ch.decide("dot_sigma_px", n_ok >= 10, f"{n_ok} poses of the own target", f"only {n_ok} poses")
    e_span = float(np.exp(t.log_e[det].max() - t.log_e[det].min())) if n_ok else 1.0
    ch.decide("dot_sigma_exposure_exponent", n_ok >= 10 and e_span >= 1.3,
              f"detected exposures span a ratio of {e_span:.2f}", f"exposure ratio {e_span:.2f} < 1.3")
    s_span = float(np.exp(t.log_scale[det].max() - t.log_scale[det].min())) if n_ok else 1.0
    ch.decide("dot_sigma_scale_exponent", n_ok >= 10 and s_span >= 1.3,
              f"detected image scales span a ratio of {s_span:.2f}", f"image-scale ratio {s_span:.2f} < 1.3")
    sat = df["saturated"].to_numpy().astype(bool) if "saturated" in df.columns else np.zeros(len(df), bool)
    n_sat, n_uns = int(np.sum(det & sat)), int(np.sum(det & ~sat))
    for nm in ("dot_saturated_sigma_px", "dot_saturation_exposure", "dot_saturated_outlier_prob",
               "dot_saturated_column_ratio", "dot_outlier_exposure"):
        ch.decide(nm, n_sat >= 10 and n_uns >= 10, f"{n_sat} saturated and {n_uns} unsaturated poses",
                  f"{n_sat} saturated, {n_uns} unsaturated poses (< 10)")
    # The apparent dot plane shows as a bias that grows at close range.
    ch.decide("dot_plane_offset_m", n_ok >= 10 and ratio >= 1.3, f"depths span a ratio of {ratio:.2f}",
              f"depth ratio {ratio:.2f} < 1.3 (or too few poses)")
    ch.decide("outlier_prob", n_ok >= 100, f"{n_ok} poses: partly hidden dots give a heavy tail",
              f"only {n_ok} poses (< 100) for a heavy tail")


def _kept_reasons(reasons: dict[str, str]) -> None:
    """Why the parameters no table identifies are kept."""
    reasons["shadow_gain"] = "kept: renders carry no shadow of a mask thickness"
    reasons["beam_exponent"] = "kept: pose perturbations too small to identify the off-axis falloff"
    reasons["outlier_scale"] = ("kept: a free scale chases the few worst images, and the spread "
                                "criterion is a std that one huge outlier can double")
    reasons["dot_saturation_width"] = "kept: the onset is set by the saturation exposure"
    for nm in BLOOM_COMMON_PARAMETERS:
        reasons[nm] = ("kept: measured by bloom.bloom_common_modes (few table images at the "
                       "bloom onset)")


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
    t = _table_facts(df)
    ch = _Choice()
    _decide_target_level(ch, t)
    _decide_fit_rejection(ch, t, min_events, min_width_events)
    _decide_bleeding(ch, t, min_events, min_width_events)
    _decide_under_lit(ch, t, min_events, min_width_events)
    _decide_dot_level(ch, t, df)
    _kept_reasons(ch.reasons)
    return ch.names, ch.reasons
