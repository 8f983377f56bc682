"""Numeric guards shared by the camera model's modules."""

from __future__ import annotations

import jax.numpy as jnp


def float_tiny(x) -> jnp.ndarray:
    """Smallest positive normal float of ``x``'s dtype, for log/divide guards.

    Args:
        x: An array, scalar or dtype whose dtype (at least float32) sets the float.

    Returns:
        The 0-d array ``finfo(dtype).tiny``.
    """
    return jnp.asarray(jnp.finfo(jnp.result_type(x, jnp.float32)).tiny)
