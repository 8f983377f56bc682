"""Collision check of the end-effector against pre-installed struts (geometric).

Collisions are detected, not resolved: the end-effector's body is a few capsules
whose distance to each pre-installed strut's centreline segment is compared with
the sum of the radii.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from asal_batch import constants as C

#: End-effector collision proxies in the tool frame: capsules (start, end) with radii.
#: The main beam (a 3 x 2 in box) is two capsules of its half height side by side,
#: which hugs the box within its rounded edges; each camera housing is one capsule
#: along X at its camera (see ``constants.EE_HOUSING_PROXY_X``).
_BEAM_X = C.EE_BEAM_CENTRE_X
_BEAM_Y = C.EE_BEAM_HALF_LENGTH - C.EE_BEAM_HALF_HEIGHT
_BEAM_HZ = C.EE_BEAM_HALF_HEIGHT
_BEAM_DX = C.EE_BEAM_PROXY_OFFSET_X
_CAM_Z = C.CAMERA_HEIGHT_IN * C.INCH
_HX0, _HX1 = C.EE_HOUSING_PROXY_X
EE_PROXIES = np.array([
    [[_BEAM_X - _BEAM_DX, -_BEAM_Y, 0.0], [_BEAM_X - _BEAM_DX, _BEAM_Y, 0.0]],
    [[_BEAM_X + _BEAM_DX, -_BEAM_Y, 0.0], [_BEAM_X + _BEAM_DX, _BEAM_Y, 0.0]],
    [[_HX0, C.CAMERA_Y, _CAM_Z], [_HX1, C.CAMERA_Y, _CAM_Z]],
    [[_HX0, -C.CAMERA_Y, _CAM_Z], [_HX1, -C.CAMERA_Y, _CAM_Z]],
])
EE_PROXY_RADIUS = np.array([_BEAM_HZ, _BEAM_HZ, C.EE_HOUSING_PROXY_RADIUS, C.EE_HOUSING_PROXY_RADIUS])
#: Radius of a pre-installed strut's tube [m].
STRUT_RADIUS = C.STRUT_OUTER_DIAMETER / 2.0


def segment_distance(p1, q1, p2, q2):
    """Shortest distance between segments p1-q1 and p2-q2."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, f = d1 @ d1, d2 @ d2, d2 @ r
    c, b = d1 @ r, d1 @ d2
    den = a * e - b * b + 1e-12
    s = jnp.clip((b * f - c * e) / den, 0.0, 1.0)
    t = jnp.clip((b * s + f) / (e + 1e-12), 0.0, 1.0)
    s = jnp.clip((b * t - c) / (a + 1e-12), 0.0, 1.0)
    return jnp.linalg.norm((p1 + s * d1) - (p2 + t * d2))


#: Clearance reported when no pre-installed strut is near [m] (the limit state's
#: collision term is then 1 or more). choice: 1 m, far beyond any end-effector move.
FAR_CLEARANCE = 1.0


def clearance(p_tool, r_tool, obstacles, obstacle_ok):
    """Smallest surface distance [m] between the end-effector's proxies and any
    pre-installed strut: negative when they overlap (contact)."""
    ends = jnp.einsum("ij,kej->kei", r_tool, EE_PROXIES) + p_tool  # (n_proxies, 2, 3)

    def one(ob):
        return jax.vmap(lambda e: segment_distance(e[0], e[1], ob[0], ob[1]))(ends)

    gap = jax.vmap(one)(obstacles) - (EE_PROXY_RADIUS + STRUT_RADIUS)[None]  # (n_obs, n_proxies)
    return jnp.min(jnp.where(obstacle_ok[:, None], gap, FAR_CLEARANCE))


def collides(p_tool, r_tool, obstacles, obstacle_ok):
    """Whether the end-effector's proxies touch any pre-installed strut."""
    return clearance(p_tool, r_tool, obstacles, obstacle_ok) < 0
