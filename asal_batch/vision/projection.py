"""Pinhole projection of world points on the host, through the camera model's one formula.

The rendered-image path works in float64 numpy; the camera model
(:func:`asal_batch.sensing.camera.project`) is written once, in JAX. Its
projection is evaluated here with 64-bit arrays enabled, so the pixels are
those of the float64 formula bit for bit (no float32 round trip).
"""

from __future__ import annotations

import jax
import numpy as np

from asal_batch import sensing as N


def project_world(points, cam_pos, cam_rot, intr: N.CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Pixels and depths of world points seen by a camera.

    Args:
        points: World points (..., 3) [m].
        cam_pos: Optical centre in world (3,) [m].
        cam_rot: Camera rotation (3, 3), columns = OpenCV camera axes in world.
        intr: Camera intrinsics (:func:`asal_batch.sensing.intrinsics`).

    Returns:
        ``(pixels, depth)``: (..., 2) ``(column, row)`` [px] and the points'
        camera-frame z (...,) [m]; points with ``z <= 0`` get meaningless pixels.
    """
    p_cam = (np.asarray(points) - cam_pos) @ cam_rot
    with jax.enable_x64(True):
        px = np.asarray(N.project(p_cam, intr))
    return px, p_cam[..., 2]
