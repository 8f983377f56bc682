"""The target-level position model: noise drawn around the biased target centre (paper §3).

With ``NoiseModelParams.dot_model`` = 0 the estimate is the true centre plus
the fabrication and shadow biases (``observe`` adds them), plus noise that
grows with range as a camera's does: lateral ``sigma = s_px * z / f`` and
range ``sigma = s_range_px * z^2 / (f * extent)`` (depth from apparent size).
Halving the focal length (6 mm lens) doubles both. Given the fabrication
shape terms ``(s, a, rho)`` of
:func:`asal_batch.sensing.fabrication.fabrication_terms`, the estimate is also
scaled by the range biases they cause, given extra noise growing with ``rho``,
and the pattern may be rejected (:func:`apply_fabrication_shape`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from asal_batch.sensing.exposure import LIGHT_REF_RANGE
from asal_batch.sensing.fabrication import fit_probability
from asal_batch.sensing.numerics import float_tiny
from asal_batch.sensing.params import NoiseModelParams
from asal_batch.sensing.target import TARGET_EXTENT

#: fold_in constants of the fabrication-shape draws. Large on purpose: with
#: threefry_partitionable (JAX's default) ``fold_in(key, i)`` equals
#: ``split(key, n)[i]``, so small ``i`` would replay the draws ``observe``
#: makes from ``split(key, 6)``.
_FAB_NOISE_STREAM = 0x66616230
_FAB_FIT_STREAM = 0x66616231


def apparent_extent(params: NoiseModelParams, cos_view, dtype):
    """Lever arm of depth-from-size of a target seen at an angle [m].

    Args:
        params: Model parameters (``max_view_angle_deg`` floors the cosine).
        cos_view: Cosine of the angle between the target normal and the line
            of sight.
        dtype: Float dtype of the image.

    Returns:
        ``TARGET_EXTENT * sqrt(cos_view)``: the apparent area shrinks as
        ``cos_view`` with foreshortening.
    """
    cos_floor = jnp.cos(jnp.deg2rad(params.max_view_angle_deg))
    return TARGET_EXTENT * jnp.sqrt(jnp.clip(cos_view, jnp.maximum(cos_floor, float_tiny(dtype)), 1.0))


def target_level_position(params: NoiseModelParams, k_pix, k_outlier, mean_c, extent, f_px, dtype):
    """Camera noise on the biased target centre (target-level model, no fabrication shape).

    Lateral: pixel noise on the centre's image, scaled by depth / f. Range:
    relative scale error of the pattern, ``sigma_z / z = s_r * z / (f *
    extent)``, applied to the whole vector (a depth error slides the point
    along its ray). An outlier (probability ``outlier_prob``) scales the
    noise by ``outlier_scale``.

    Args:
        params: Model parameters.
        k_pix: PRNG key of the pixel noise.
        k_outlier: PRNG key of the outlier draw.
        mean_c: Biased target centre in the camera frame (3,) [m].
        extent: Apparent lever arm of depth-from-size (:func:`apparent_extent`) [m].
        f_px: Focal length [px].
        dtype: Float dtype of the image.

    Returns:
        ``(position, position_sigma)``: the estimate (3,) [m] and the model
        std along camera (x, y, z) (3,) [m].
    """
    tiny = float_tiny(dtype)
    depth = jnp.abs(mean_c[2])
    sigma_lat = params.pixel_sigma_px * depth / f_px
    rel_sigma_z = params.pixel_sigma_range_px * depth / (f_px * extent)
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
    return position, position_sigma


def apply_fabrication_shape(params: NoiseModelParams, key, position, position_sigma, fab_shape, extent, depth,
                            f_px, dtype):
    """The fabrication shape terms ``(s, a, rho)`` on a target-level estimate.

    Adds noise growing with ``rho`` (``fab_noise_*_gain``), scales the estimate
    by ``1 - fab_scale_gain * s - fab_aniso_gain * a - fab_residual_range_gain
    * rho / extent - fab_residual_range_quad_gain * (rho / extent)^2`` and
    draws whether the pipeline keeps the pattern
    (:func:`~asal_batch.sensing.fabrication.fit_probability` of ``rho``).

    Args:
        params: Model parameters.
        key: PRNG key of this image (the draws fold fixed constants off it).
        position: Target-level estimate (3,) [m].
        position_sigma: Its model std (3,) [m].
        fab_shape: ``(s, a, rho)`` of this target (3,).
        extent: Apparent lever arm of depth-from-size (:func:`apparent_extent`) [m].
        depth: Depth of the biased target centre [m].
        f_px: Focal length [px].
        dtype: Float dtype of the image.

    Returns:
        ``(position, position_sigma, fit_ok)``.
    """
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
    p_fit = fit_probability(params, shape[2], depth, f_px)
    fit_ok = jax.random.uniform(jax.random.fold_in(key, _FAB_FIT_STREAM), dtype=dtype) < p_fit
    return position, position_sigma, fit_ok
