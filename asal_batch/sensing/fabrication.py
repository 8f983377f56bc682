"""Target fabrication errors and what a planar pose estimate makes of them (paper §3, §7).

A target's dots sit off their nominal places (hand-laid tape, §3) and the
whole laminated mask may shift (§7, fig. 23). Those errors do more than shift
the pattern (found on rendered images, :mod:`asal_batch.vision.validation`).
Their isotropic scale part ``s`` reads as a range error (depth from size);
their anisotropic part ``a >= 0`` biases the range short, because a planar
pose explains a pattern shrunk along one axis by a tilt but one stretched
only by coming closer; and what no planar pose explains (the residual, RMS
``rho``) makes the pipeline reject the pattern once ``rho * f / z`` approaches
its reprojection limit (``fab_fit_limit_px``).

:func:`fabrication_terms` turns per-dot offsets into the target-level
model's inputs ``fab_bias`` and ``fab_shape = (s, a, rho)``;
:func:`fit_probability_px` is the pipeline's acceptance of a pose fit, which
both position models use.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from asal_batch.sensing.numerics import float_tiny
from asal_batch.sensing.params import NoiseModelParams
from asal_batch.sensing.target import DOT_UV


def fabrication_terms(dot_offsets, mask_shift=None):
    """Effective fabrication inputs of :func:`~asal_batch.sensing.observe.observe` from per-dot errors.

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
            :data:`~asal_batch.sensing.target.DOT_UV` order.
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
