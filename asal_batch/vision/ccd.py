"""CCD camera model: a rendered frame to the 8-bit grey image of the 1996 camera.

The MuJoCo render is an ideal, noise-free, linear colour picture. The ASAL
camera (paper §1.2: a miniature CCD video camera and five lights in one housing)
gave a monochrome 8-bit frame that differs in the ways that matter to the pose
estimator:

* optics and pixel aperture blur the image a little (``psf_sigma_px``);
* the exposure (light intensity and range, already in the render, times the
  camera ``gain``) fills each pixel's well, which saturates at full well;
* a pixel driven past full well **blooms**: its excess charge spills into its
  neighbours, more along the CCD columns than across them, and the further the
  more it is over-exposed. This is how "lights sufficiently bright to
  illuminate the target at 12 in. saturate the camera CCD pixel elements and
  cause the target dots to blur and bleed together at 5.75 in." (paper §7);
* photon shot noise and read noise, then 8-bit quantisation.

Input is either an 8-bit RGB render (clamped at white, so over-exposure beyond
1.0 is lost and blooming is underestimated) or the float radiance of
:func:`asal_batch.vision.render.render_radiance`, which keeps values above white.

Units: radiance 1.0 is what the renderer shows as 255; charge is in units of
the full well (1.0 = saturated).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import cv2
import numpy as np

from asal_batch import constants as C

#: Weights from linear RGB to luminance (ITU-R BT.601, what a monochrome CCD
#: behind no colour filter approximates for a grey-white scene).
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)


@dataclasses.dataclass(frozen=True)
class CCDParams:
    """Every parameter of the CCD model, with its default and the reason for it.

    All are choices: the paper gives no camera data beyond "miniature CCD video
    camera" (§1.2) and the §7 observation the bloom parameters reproduce.

    Attributes:
        gain: Charge per unit render radiance [full wells]. choice: 0.85, so
            that at the VAP (12 in) with the fixed light level (intensity 1.0)
            the brightest dots of install 5 (radiance ~1.0-1.07 at the left
            camera) sit at ~0.9 of full well: the operator's natural setting,
            as bright as possible without saturating where the lights were set.
        psf_sigma_px: Std of the Gaussian blur of optics and pixel aperture
            [px]. choice: 0.7 px, a sharp but not diffraction-limited
            miniature 12 mm lens on 13.75 um pixels.
        bloom_px_per_fullwell: How far saturated charge spreads, per full well
            of excess [px]: a pixel exposed to ``k`` full wells (``k > 1``)
            saturates the pixels within ``(k - 1) * bloom_px_per_fullwell``
            (across the columns; ``bloom_column_stretch`` times that along
            them). A lumped model of blooming plus the halo and smear of the
            video chain, not a charge-conserving simulation. choice: 20 px, set
            from §7: with ``gain`` above, the fixed 12-in level leaves the dots
            unsaturated at 12 in, grows them by a few pixels at 8-9 in (gaps
            between dots stay open) and by ~20 px at 5.75 in, where the 36 px
            gap between the key dot and its corner dot closes.
        bloom_step_fullwell: Exposure resolution of the bloom [full wells]:
            the excess is quantised to levels this far apart, one dilation per
            level. choice: 0.1 (2 px steps at the default spread).
        bloom_column_stretch: Bloom reach along the CCD columns (image y)
            relative to across them. choice: 1.5; charge flows along the
            vertical transfer channel more easily than over the channel
            stops (the vertical streak of a blooming CCD), but the dots here are
            saturated over many columns, so the spread is also lateral.
        full_well_e: Full-well capacity [electrons]. choice: 20 000 e-, a
            mid-1990s 2/3-inch interline CCD (13.75 um pixels at 640 x 480).
        read_noise_e: Read noise of sensor, video chain and frame grabber
            [electrons rms]. choice: 60 e- (0.77 DN at 8 bits), an 8-bit
            digitised analogue video signal is limited by its chain, not the CCD.
        black_level_dn: Black pedestal of the digitiser [DN]. choice: 0, the
            pose estimator thresholds far above it; noise below 0 clips.
        shot_noise: Draw photon shot noise (Poisson in electrons). choice:
            True; False leaves read noise only (for tests of the optics alone).
    """

    gain: float = 0.85
    psf_sigma_px: float = 0.7
    bloom_px_per_fullwell: float = C.CCD_BLOOM_PX_PER_FULLWELL
    bloom_step_fullwell: float = 0.1
    bloom_column_stretch: float = C.CCD_BLOOM_COLUMN_STRETCH
    full_well_e: float = 20_000.0
    read_noise_e: float = 60.0
    black_level_dn: float = 0.0
    shot_noise: bool = True

    def replace(self, **changes: Any) -> CCDParams:
        """Copy with some fields changed (frozen: never mutated in place)."""
        return dataclasses.replace(self, **changes)


def to_linear_grey(frame: np.ndarray) -> np.ndarray:
    """Linear grey radiance of a frame (1.0 = 8-bit white).

    MuJoCo writes its shading to the framebuffer without a gamma curve, so an
    8-bit render value is proportional to the rendered radiance: dividing by
    255 linearises it.

    Args:
        frame: (H, W, 3) uint8 RGB render, (H, W, 3) float radiance
            (:func:`asal_batch.vision.render.render_radiance`), or (H, W) grey of either.

    Returns:
        (H, W) float32 grey radiance.

    Raises:
        ValueError: For an array that is not (H, W) or (H, W, 3).
    """
    a = np.asarray(frame)
    scale = 1.0 / 255.0 if a.dtype == np.uint8 else 1.0
    a = a.astype(np.float32) * np.float32(scale)
    if a.ndim == 3 and a.shape[2] == 3:
        return a @ _LUMA
    if a.ndim == 2:
        return a
    raise ValueError(f"expected an (H, W) or (H, W, 3) image, got shape {a.shape}")


def bloom(charge: np.ndarray, params: CCDParams) -> np.ndarray:
    """Spread over-full-well charge and clip at full well.

    Level by level (``1 + n * step`` full wells, n = 1, 2, ...), the pixels
    exposed above the level saturate an elliptical neighbourhood whose radius
    grows with the level, so the bloom reaches further the more a dot is
    over-exposed; overlapping blooms of neighbouring dots merge them.

    Args:
        charge: (H, W) charge [full wells], may exceed 1.
        params: CCD parameters.

    Returns:
        (H, W) charge clipped to [0, 1], bloomed pixels at 1.
    """

    q = np.asarray(charge, dtype=np.float32)
    out = np.clip(q, 0.0, 1.0)
    peak = float(q.max()) if q.size else 0.0
    step = params.bloom_step_fullwell
    if peak <= 1.0 or params.bloom_px_per_fullwell <= 0.0 or step <= 0.0:
        return out
    n_levels = int(np.floor((peak - 1.0) / step))
    bloomed = np.zeros(q.shape, dtype=np.uint8)
    for n in range(1, n_levels + 1):
        level = q >= 1.0 + n * step
        if not level.any():
            break
        rx = n * step * params.bloom_px_per_fullwell
        ry = rx * params.bloom_column_stretch
        kx, ky = round(rx), round(ry)
        if kx == 0 and ky == 0:
            bloomed |= level.astype(np.uint8)
            continue
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * kx + 1, 2 * ky + 1))
        bloomed |= cv2.dilate(level.astype(np.uint8), kernel)
    out[bloomed.astype(bool)] = 1.0
    return out


def expose(frame: np.ndarray, params: CCDParams = CCDParams(), rng: np.random.Generator | None = None,
           seed: int | None = 0) -> np.ndarray:
    """The 8-bit grey image the CCD camera gives for a rendered frame.

    Args:
        frame: Rendered frame, see :func:`to_linear_grey`.
        params: CCD parameters.
        rng: Random generator for the noise; built from ``seed`` when None.
        seed: Seed used when ``rng`` is None (fixed default: reproducible
            images unless the caller asks for fresh noise).

    Returns:
        (H, W) uint8 grey image.
    """

    rng = np.random.default_rng(seed) if rng is None else rng
    grey = to_linear_grey(frame)
    if params.psf_sigma_px > 0:
        grey = cv2.GaussianBlur(grey, (0, 0), params.psf_sigma_px, borderType=cv2.BORDER_REPLICATE)
    charge = bloom(np.maximum(params.gain * grey, 0.0), params)
    electrons = charge.astype(np.float64) * params.full_well_e
    if params.shot_noise:
        electrons = rng.poisson(electrons).astype(np.float64)
    if params.read_noise_e > 0:
        electrons = electrons + rng.normal(0.0, params.read_noise_e, electrons.shape)
    # The video white level is the full well: the digitiser maps it to 255.
    dn = electrons * (255.0 / params.full_well_e) + params.black_level_dn
    return np.clip(np.rint(dn), 0, 255).astype(np.uint8)


def saturated_fraction(image: np.ndarray, level: int = 254) -> float:
    """Fraction of pixels of an 8-bit image at or above ``level`` (diagnostics)."""
    a = np.asarray(image)
    return float(np.mean(a >= level)) if a.size else 0.0
