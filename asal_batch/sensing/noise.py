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


def _tiny(x) -> jnp.ndarray:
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
    tiny = _tiny(p)
    r = jnp.maximum(jnp.linalg.norm(p, axis=-1), tiny)
    cos_off = jnp.maximum(p[..., 2] / r, tiny)
    return (
        jnp.log(jnp.maximum(jnp.asarray(intensity, p.dtype), tiny))
        + 2.0 * jnp.log(LIGHT_REF_RANGE / r)
        + params.beam_exponent * jnp.log(cos_off)
    )


def detection_probabilities(params: NoiseModelParams, log_e):
    """Probabilities of being lit enough and of bleeding, from log-exposure.

    Args:
        params: Model parameters.
        log_e: log(exposure), any shape.

    Returns:
        ``(p_lit, p_bleed)``, logistic in log-exposure about ``exposure_min``
        and ``exposure_bleed`` with their widths.
    """
    p_lit = jax.nn.sigmoid((log_e - jnp.log(params.exposure_min)) / params.exposure_min_width)
    p_bleed = jax.nn.sigmoid((log_e - jnp.log(params.exposure_bleed)) / params.exposure_bleed_width)
    return p_lit, p_bleed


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


def _wrap(a):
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
    r = jnp.maximum(jnp.linalg.norm(centre_c), _tiny(centre_c))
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
    tiny = _tiny(cam_pos)

    centre_c = world_to_camera(centre_w, cam_pos, cam_rot)
    u_c = vector_to_camera(u_w, cam_rot)
    v_c = vector_to_camera(v_w, cam_rot)
    n_c = vector_to_camera(n_w, cam_rot)
    r = jnp.maximum(jnp.linalg.norm(centre_c), tiny)
    ray = centre_c / r

    in_view, cos_view = visibility(params, centre_c, u_c, v_c, n_c, intr)

    # -- lighting ---------------------------------------------------------------
    log_e = log_exposure(params, centre_c, intensity)
    p_lit, p_bleed = detection_probabilities(params, log_e)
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
    scale = jnp.where(
        jax.random.uniform(k_outlier, dtype=dtype) < params.outlier_prob, params.outlier_scale, 1.0
    )
    eps = jax.random.normal(k_pix, (3,), dtype) * scale
    lateral = jnp.stack([sigma_lat * eps[0], sigma_lat * eps[1], jnp.zeros((), dtype)])
    position = (mean_c + lateral) * (1.0 + rel_sigma_z * eps[2])
    position_sigma = jnp.stack([sigma_lat, sigma_lat, rel_sigma_z * depth])

    # -- angles ---------------------------------------------------------------
    true_angles = target_angles(n_c, u_c)
    # Planar two-fold ambiguity: the normal mirrored about the line of sight.
    n_mirror = 2.0 * jnp.dot(n_c, ray) * ray - n_c
    flip = jax.random.uniform(k_flip, dtype=dtype) < params.flip_prob
    n_seen = jnp.where(flip, n_mirror, n_c)
    angle_noise = jax.random.normal(k_angle, (3,), dtype) * jnp.deg2rad(params.angle_sigma_deg)
    angles = _wrap(target_angles(n_seen, u_c) + angle_noise)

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

    Returns:
        The :class:`Selection`.
    """
    n_cand = candidates.centre.shape[0]
    dtype = jnp.result_type(jnp.asarray(cam_pos), jnp.float32)
    fab = jnp.zeros((n_cand, 3), dtype) if fab_bias is None else jnp.asarray(fab_bias, dtype)
    k_cands = jax.random.split(key, n_cand)
    obs = jax.vmap(observe, in_axes=(None, 0, None, None, 0, None, None, 0, None))(
        params, k_cands, cam_pos, cam_rot, candidates, intensity, intr, fab, shadow_scale
    )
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
