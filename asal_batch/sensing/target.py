"""The target's dot pattern and pose conventions (paper §3, §7), pure JAX.

A target is a plate of retro-reflective dots (``constants.TARGET_DOTS_IN``)
whose pose is given by its face centre and its (u, v, normal) frame. This
module holds the pattern's geometry, derived once from the hardware in
:mod:`asal_batch.constants`, the points of the pattern in the camera frame,
and the (roll, pitch, yaw) convention the pose estimator reports angles in.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from asal_batch import constants as C

#: Dot centres in target coordinates (u, v) [m], shape (n_dots, 2).
DOT_UV = np.asarray(C.TARGET_DOTS_IN, dtype=np.float64) * C.INCH
#: Dot radius [m]; sets how far a dot's image reaches beyond its centre.
DOT_RADIUS = 0.5 * C.TARGET_DOT_DIAMETER_IN * C.INCH
#: Lever arm of depth-from-size: RMS distance of the dot centres from their
#: centroid [m]. A least-squares scale fit over N dots with per-dot centroid
#: noise s has relative scale error s / (sqrt(N) * f * extent / z), which is why
#: ``pixel_sigma_range_px`` is a per-estimate (already sqrt(N)-reduced) sigma.
TARGET_EXTENT = float(np.sqrt(np.mean(np.sum((DOT_UV - DOT_UV.mean(axis=0)) ** 2, axis=1))))
#: The closest pair of dots (indices into :data:`DOT_UV`): the first to bleed
#: together when over-exposed dots bloom (the key dot and its nearest corner).
BLEED_PAIR = tuple(int(i) for i in min(
    ((i, j) for i in range(len(DOT_UV)) for j in range(i + 1, len(DOT_UV))),
    key=lambda ij: float(np.linalg.norm(DOT_UV[ij[0]] - DOT_UV[ij[1]]))))
#: Edge-to-edge gap of the closest pair of dots [m].
BLEED_GAP = float(np.linalg.norm(DOT_UV[BLEED_PAIR[0]] - DOT_UV[BLEED_PAIR[1]])) - 2.0 * DOT_RADIUS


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


def pattern_points(centre, u, v, uv):
    """Points of a target's plane at plate coordinates ``uv``: ``centre + uv_u * u + uv_v * v``.

    Args:
        centre: Target centre (3,) [m], in any frame.
        u: Target u axis (3,), in the same frame.
        v: Target v axis (3,), in the same frame.
        uv: (n, 2) plate coordinates (u, v) [m], e.g. :data:`DOT_UV`.

    Returns:
        (n, 3) points in the frame of ``centre`` [m].
    """
    return centre + uv[:, 0:1] * u + uv[:, 1:2] * v


def normal_towards_camera(centre_c, u_c, v_c):
    """The target normal ``u x v`` oriented towards the camera (at the camera-frame origin).

    Args:
        centre_c: Target centre in the camera frame (3,) [m].
        u_c: Target u axis in the camera frame (3,).
        v_c: Target v axis in the camera frame (3,).

    Returns:
        Unit normal (3,) pointing from the plate to the camera's side.
    """
    n = jnp.cross(u_c, v_c)
    return jnp.where(jnp.dot(n, centre_c) > 0.0, -n, n)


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


def wrap_angle(a):
    """Wrap angles to (-pi, pi].

    Args:
        a: Angles [rad], any shape.

    Returns:
        The same angles in (-pi, pi].
    """
    return jnp.arctan2(jnp.sin(a), jnp.cos(a))
